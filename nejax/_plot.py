"""Figures of the paper's Section VI: robot positions, channel OSNRs, communication
graphs.

Conventions shared by every figure: one line style per scheme (solid: gradient play
without disturbance, dotted: gradient play with it, dashed: the internal-model agents),
colour-blind-safe colours (Okabe & Ito), one legend for the schemes and one for the
agents, mathtext labels with units. Figures are `matplotlib.figure.Figure`s (no pyplot
state), so they work headless and display inline in notebooks; `save_figure` writes
PNG (200 dpi) and PDF.
"""

from collections.abc import Mapping, Sequence
import os
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ._graph import Graph
from ._solution import Solution


# Okabe & Ito's palette, without yellow (too pale on white) and black (kept for x*).
PALETTE = ("#E69F00", "#56B4E9", "#009E73", "#0072B2", "#D55E00", "#CC79A7", "#999999")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "h", "<")
SCHEME_STYLES = {
    "disturbance_free": dict(linestyle="-", linewidth=1.3),
    "gradient_play": dict(linestyle=":", linewidth=1.8),
    "internal_model": dict(linestyle="--", linewidth=1.4),
}
SCHEME_LABELS = {
    "disturbance_free": "gradient play, $d = 0$",
    "gradient_play": "gradient play, disturbed",
    "internal_model": "internal model, disturbed",
}
SCHEME_COLORS = {
    "disturbance_free": "#009E73",
    "gradient_play": "#D55E00",
    "internal_model": "#0072B2",
}


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def agent_colors(n: int) -> list[str]:
    """`n` colours from the colour-blind-safe palette (cycled beyond its length)."""
    return [PALETTE[i % len(PALETTE)] for i in range(n)]


def save_figure(fig, out_dir: Union[str, os.PathLike], name: str) -> list[str]:
    """Write `name.png` (200 dpi) and `name.pdf` into `out_dir`; returns the names."""
    out = Path(out_dir)
    files = []
    engine = fig.get_layout_engine()
    try:
        for suffix, options in ((".png", dict(dpi=200)), (".pdf", {})):
            fig.savefig(out / f"{name}{suffix}", **options)
            files.append(f"{name}{suffix}")
            # The layout the first file computed holds for the second: not redone.
            fig.set_layout_engine("none")
    finally:
        fig.set_layout_engine(engine)
    return files


def _split_time(t_end: float, split_at: Optional[float]) -> Optional[float]:
    """Where to split a long time axis (the transient is shown on its own)."""
    if split_at is not None:
        return split_at if 0 < split_at < t_end else None
    return 10.0 if t_end > 40.0 else None


def plot_sensor(
    solutions: Mapping[str, Solution],
    *,
    title: Optional[str] = None,
    split_at: Optional[float] = None,
):
    """Robot positions over time, one row per coordinate, for several schemes.

    Line style per scheme, colour and marker per robot (markers are staggered, so that
    robots whose curves coincide, like robots 1 and 4 in the first coordinate of the
    paper's set-up, both stay visible); stars at the final time mark the Nash
    equilibrium. A run longer than 40 time units gets a split time axis: the
    transient up to `split_at` (default 10) on the left, the rest on the right.

    **Arguments:**

    - `solutions`: `{scheme: Solution}` of one sensor-network scenario (schemes as in
      `nejax.scenarios.SCHEMES`).
    - `title`: the figure title.
    - `split_at`: where to split the time axis (`None`: automatic).

    **Returns:** a `matplotlib.figure.Figure`.
    """
    first = next(iter(solutions.values()))
    x_star = np.asarray(first.x_star)
    n_agents = x_star.shape[0]
    colors = agent_colors(n_agents)
    t_end = float(np.asarray(first.ts)[-1])
    split = _split_time(t_end, split_at)
    fig = _figure(11.0, 6.0)
    columns = 2 if split else 1
    axes = fig.subplots(
        2,
        columns,
        squeeze=False,
        sharey="row",
        gridspec_kw=dict(width_ratios=[1.3, 1.0] if split else [1.0]),
    )
    spans = [(0.0, split), (split, t_end)] if split else [(0.0, t_end)]
    for k in range(2):
        for c, (lo, hi) in enumerate(spans):
            ax = axes[k, c]
            for scheme, sol in solutions.items():
                ts, x = np.asarray(sol.ts), np.asarray(sol.actions)
                keep = (ts >= lo) & (ts <= hi)
                for i in range(n_agents):
                    ax.plot(
                        ts[keep],
                        x[keep, i, k],
                        color=colors[i],
                        marker=MARKERS[i % len(MARKERS)],
                        markersize=4,
                        # Staggered along the curve, in display distance, so that
                        # coinciding curves show every robot's markers.
                        markevery=(0.12 * (i + 0.5) / n_agents, 0.12),
                        markerfacecolor="none" if scheme == "gradient_play" else colors[i],
                        **SCHEME_STYLES.get(scheme, {}),
                    )
            if c == columns - 1:
                ax.scatter(
                    np.full(n_agents, hi),
                    x_star[:, k],
                    marker="*",
                    s=110,
                    c=colors,
                    edgecolors="k",
                    zorder=5,
                    clip_on=False,
                )
            ax.set_xlim(lo, hi)
            ax.grid(alpha=0.3)
            if k == 1:
                ax.set_xlabel(r"time $t$ (s)")
        axes[k, 0].set_ylabel(rf"position $x_{{i,{k + 1}}}$ (m)")
    if split:
        axes[0, 0].set_title(rf"transient, $0 \leq t \leq {split:g}$ s", fontsize=10)
        axes[0, 1].set_title(rf"${split:g} \leq t \leq {t_end:g}$ s", fontsize=10)
    _scheme_and_agent_legends(fig, list(solutions), colors, "robot")
    if title:
        fig.suptitle(title)
    return fig


def _scheme_and_agent_legends(fig, schemes: Sequence[str], colors, who: str) -> None:
    from matplotlib.lines import Line2D

    scheme_handles = [
        Line2D(
            [], [], color="0.2", label=SCHEME_LABELS.get(s, s), **SCHEME_STYLES.get(s, {})
        )
        for s in schemes
    ]
    scheme_handles.append(
        Line2D(
            [], [], marker="*", linestyle="none", markerfacecolor="0.6",
            markeredgecolor="k", markersize=11, label=r"Nash equilibrium $x^*$",
        )
    )
    agent_handles = [
        Line2D(
            [], [], color=c, marker=MARKERS[i % len(MARKERS)], markersize=5,
            label=f"{who} {i + 1}",
        )
        for i, c in enumerate(colors)
    ]
    first = fig.legend(
        handles=scheme_handles, title="scheme", fontsize=8, title_fontsize=9,
        loc="outside right upper",
    )
    fig.add_artist(first)
    fig.legend(
        handles=agent_handles, title=f"{who}s", fontsize=8, title_fontsize=9,
        loc="outside right lower",
    )


def rolling_envelope(values: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(low, mean, high)` of `values` (time on axis 0) over trailing windows of
    `window` samples (shorter at the start)."""
    v = np.asarray(values, float)
    window = max(1, min(int(window), v.shape[0]))
    # Pad the start with the first value for min/max (a shorter window there).
    padded = np.concatenate([np.repeat(v[:1], window - 1, axis=0), v], axis=0)
    views = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)
    low, high = views.min(axis=-1), views.max(axis=-1)
    csum = np.cumsum(np.concatenate([np.zeros((1,) + v.shape[1:]), v]), axis=0)
    stop = np.arange(1, v.shape[0] + 1)
    start = np.maximum(stop - window, 0)
    count = (stop - start).reshape((-1,) + (1,) * (v.ndim - 1))
    mean = (csum[stop] - csum[start]) / count
    return low, mean, high


def plot_osnr(
    solutions: Mapping[str, Solution],
    n0,
    Gamma,
    *,
    time_unit_ms: float = 0.1,
    window: float = 1.0,
    title: Optional[str] = None,
):
    """Every channel's OSNR (dB) over time, one small panel per channel, the schemes
    overlaid and the Nash equilibrium's OSNR as a black line.

    The pilot tones make gradient play oscillate faster than a page can show, so each
    scheme is drawn as the band between the minimum and the maximum over a trailing
    window of `window` time units (one period of the slowest tone by default) and the
    window mean; a converged scheme's band collapses onto its line.

    **Arguments:**

    - `solutions`: `{scheme: Solution}` of one OSNR scenario.
    - `n0`, `Gamma`: the noise powers and link matrix ($\\mathrm{OSNR}_i = x_i /
      (n_i^0 + \\sum_{j \\neq i} \\Gamma_{ij} x_j)$).
    - `time_unit_ms`: the simulation time unit in ms (0.1: 100 µs).
    - `window`: the envelope window, in simulation time units.
    - `title`: the figure title.

    **Returns:** a `matplotlib.figure.Figure`.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from ._scenarios import osnr_ratio

    first = next(iter(solutions.values()))
    n_agents = np.asarray(first.x_star).shape[0]
    ne_db = 10 * np.log10(np.asarray(osnr_ratio(np.asarray(first.x_star)[:, 0], n0, Gamma)))
    rows = 2 if n_agents > 4 else 1
    cols = -(-n_agents // rows)
    fig = _figure(2.3 * cols + 1.8, 2.2 * rows + 0.8)
    axes = np.atleast_2d(fig.subplots(rows, cols, sharex=True, squeeze=False))
    for i in range(rows * cols):
        ax = axes.flat[i]
        if i >= n_agents:
            ax.set_visible(False)
            continue
        for scheme, sol in solutions.items():
            ts = np.asarray(sol.ts)
            step = float(ts[1] - ts[0]) if ts.shape[0] > 1 else 1.0
            db = 10 * np.log10(np.asarray(osnr_ratio(np.asarray(sol.actions)[..., 0], n0, Gamma)))
            low, mean, high = rolling_envelope(db[:, i], int(round(window / step)))
            color = SCHEME_COLORS.get(scheme, "0.4")
            t_ms = ts * time_unit_ms
            ax.fill_between(t_ms, low, high, color=color, alpha=0.25, linewidth=0)
            ax.plot(t_ms, mean, color=color, **SCHEME_STYLES.get(scheme, {}))
        ax.axhline(ne_db[i], color="k", linewidth=0.9)
        ax.set_title(f"channel {i + 1}", fontsize=9)
        ax.grid(alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel(r"$\mathrm{OSNR}_i$ (dB)")
        if i // cols == rows - 1:
            ax.set_xlabel(r"time $t$ (ms)")
    handles = []
    for scheme in solutions:
        color = SCHEME_COLORS.get(scheme, "0.4")
        handles.append(
            Line2D([], [], color=color, label=SCHEME_LABELS.get(scheme, scheme),
                   **SCHEME_STYLES.get(scheme, {}))
        )
        handles.append(
            Patch(color=color, alpha=0.25, label=f"min-max over {window * time_unit_ms:g} ms")
        )
    handles.append(Line2D([], [], color="k", linewidth=0.9, label=r"OSNR at the NE $x^*$"))
    fig.legend(handles=handles, fontsize=8, loc="outside right upper")
    if title:
        fig.suptitle(title)
    return fig


def plot_graph(graph: Graph, *, title: Optional[str] = None):
    """A communication graph on a circle, nodes numbered from 1, $\\lambda_2$ in the title.

    **Arguments:**

    - `graph`: a single `Graph`.
    - `title`: text before $\\lambda_2$ in the title.

    **Returns:** a `matplotlib.figure.Figure`.
    """
    a = np.asarray(graph.adjacency)
    if a.ndim != 2:
        raise ValueError("`plot_graph` takes a single graph, not a batch.")
    n = a.shape[0]
    angle = np.pi / 2 - 2 * np.pi * np.arange(n) / n
    pos = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    fig = _figure(4.0, 4.0)
    ax = fig.subplots()
    for i in range(n):
        for j in range(i + 1, n):
            if a[i, j] > 0:
                ax.plot(*pos[[i, j]].T, color="0.55", linewidth=0.8 + a[i, j], zorder=1)
    ax.scatter(pos[:, 0], pos[:, 1], s=420, c="#0072B2", edgecolors="k", zorder=2)
    for i in range(n):
        ax.text(*pos[i], str(i + 1), ha="center", va="center", color="w", fontsize=10,
                fontweight="bold", zorder=3)
    lam2 = float(np.asarray(graph.lambda2))
    prefix = f"{title}, " if title else ""
    ax.set_title(f"{prefix}$\\lambda_2$ = {lam2:.4f}", fontsize=10)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.margins(0.15)
    return fig
