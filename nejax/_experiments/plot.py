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
from typing import Any, NamedTuple, Optional, Union

import numpy as np

from .._core.axes import log_limits
from .._games.graph import Graph
from .._loop.solution import Solution


# Okabe & Ito's palette, without yellow (too pale on white) and black (kept for x*).
PALETTE = ("#E69F00", "#56B4E9", "#009E73", "#0072B2", "#D55E00", "#CC79A7", "#999999")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "h", "<")
# The disturbance-free reference is a wide pale line drawn underneath, the
# internal-model agents a dashed line on top: where the two coincide (after the
# transient) both stay visible.
SCHEME_STYLES = {
    "disturbance_free": dict(linestyle="-", linewidth=3.2, alpha=0.45, zorder=1),
    "gradient_play": dict(linestyle=":", linewidth=1.8, zorder=2),
    "internal_model": dict(linestyle="--", linewidth=1.4, zorder=3),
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


# How the figures label the scenarios' time: the sensor network runs in seconds, the
# OSNR game in units of 100 µs (`nejax.scenarios.osnr`: omega_i = 2 pi i is
# f_i = 10 i kHz), drawn in ms.
TIME_AXES = {"sensor": ("s", 1.0), "osnr": ("ms", 0.1)}


def time_axis(scenario: str) -> tuple[str, float]:
    """`(unit, scale)` of scenario `scenario`'s time axis in a figure: plot
    `scale * t` and label it in `unit` (`("ms", 0.1)` for the OSNR scenarios, whose
    time unit is 100 µs; `("s", 1.0)` for the sensor network)."""
    for prefix, axis in TIME_AXES.items():
        if scenario.startswith(prefix):
            return axis
    return ("", 1.0)


# Curves of two schemes closer than this share of the panel's height are drawn once.
COINCIDE = 1e-3
COINCIDE_STYLE = dict(linestyle="-", linewidth=1.3, zorder=2)


def _coordinate_note(solutions: Mapping[str, Solution], k: int, unit: str) -> str:
    """What acts on coordinate `k`: "undisturbed, $d_{i,k} = 0$" (in every run),
    "disturbed, $d_{i,k} = 0.5$ m/s for every robot (in the disturbed runs)" (one
    constant, every agent, every run that has a disturbance), or "disturbed"."""
    disturbed = [
        np.asarray(sol.disturbance)
        for sol in solutions.values()
        if np.any(np.asarray(sol.disturbance))
    ]
    d = np.concatenate([dist[..., k].reshape(-1) for dist in disturbed] or [np.zeros(1)])
    if not np.any(d):
        return rf"undisturbed, $d_{{i,{k + 1}}} = 0$"
    if np.ptp(d) == 0:
        value = rf"$d_{{i,{k + 1}}} = {float(d[0]):g}$" + (f" {unit}" if unit else "")
        return f"disturbed, {value} for every robot (in the disturbed runs)"
    return "disturbed"


def _largest_difference(data: Mapping[str, tuple], k: int) -> Optional[float]:
    """The largest difference in coordinate `k` between the first scheme's actions and
    any other's, or `None` (one scheme, or schemes saved at different times)."""
    (ts0, x0), *rest = data.values()
    if not rest or any(ts.shape != ts0.shape or not np.array_equal(ts, ts0) for ts, _ in rest):
        return None
    return max(float(np.max(np.abs(x[..., k] - x0[..., k]))) for _, x in rest)


def plot_sensor(
    solutions: Mapping[str, Solution],
    *,
    title: Optional[str] = None,
    split_at: Optional[float] = None,
    disturbance_unit: str = "",
):
    """Robot positions over time, one row per coordinate, for several schemes.

    Line style per scheme, colour and marker per robot (markers are staggered, so that
    robots whose curves coincide, like robots 1 and 4 in the first coordinate of the
    paper's set-up, both stay visible); stars at the final time mark the Nash
    equilibrium. The disturbance-free run is a wide pale line underneath, so that the
    dashed internal-model curves stay visible where they reach it. Each row says
    whether the disturbance acts on its coordinate (from `Solution.disturbance`).
    Where every scheme's curves agree to within 1/1000 of the panel's height (the
    paper's disturbance acts on the first coordinate only, so the second one is the
    same under every scheme) they are drawn once, and the row says so with the
    largest difference measured. A run longer than 40 time units gets a split time
    axis: the transient up to `split_at` (default 10) on the left, the rest on the
    right, on its own vertical scale (where the schemes settle).

    **Arguments:**

    - `solutions`: `{scheme: Solution}` of one sensor-network scenario (schemes as in
      `nejax.scenarios.SCHEMES`).
    - `title`: the figure title.
    - `split_at`: where to split the time axis (`None`: automatic).
    - `disturbance_unit`: the disturbance's unit in the row titles (`"m/s"` for
      velocity-actuated robots, `"m/s$^2$"` for force-actuated ones).

    **Returns:** a `matplotlib.figure.Figure`.
    """
    first = next(iter(solutions.values()))
    x_star = np.asarray(first.x_star)
    n_agents = x_star.shape[0]
    colors = agent_colors(n_agents)
    t_end = float(np.asarray(first.ts)[-1])
    split = _split_time(t_end, split_at)
    fig = _figure(12.0, 6.6)
    # Plots on the left, legends in a column of their own on the right (a figure-level
    # legend would overlap the title: the layout engine does not place it around
    # subfigures).
    plots, side = fig.subfigures(1, 2, width_ratios=[4.0, 1.0])
    rows = plots.subfigures(2, 1)
    columns = 2 if split else 1
    spans = [(0.0, split), (split, t_end)] if split else [(0.0, t_end)]
    data = {s: (np.asarray(sol.ts), np.asarray(sol.actions)) for s, sol in solutions.items()}
    coincided = False
    for k in range(2):
        # The right panel of a split axis has its own scale: it shows where the
        # schemes settle (the offset of gradient play), which the transient's range
        # would squeeze.
        axes = rows[k].subplots(
            1,
            columns,
            squeeze=False,
            gridspec_kw=dict(width_ratios=[1.3, 1.0] if split else [1.0]),
        )[0]
        note = _coordinate_note(solutions, k, disturbance_unit)
        drawn, once = _drawn_once_where_coinciding(data, k)
        if once is not None:
            note += once
            coincided = True
        for c, (lo, hi) in enumerate(spans):
            ax = axes[c]
            _draw_robots(ax, drawn, k, lo, hi, colors)
            if c == columns - 1:
                _mark_equilibrium(ax, hi, x_star[:, k], colors)
            ax.set_xlim(lo, hi)
            ax.grid(alpha=0.3)
            if split:
                ax.set_title(_span_title(c, split, t_end), fontsize=9, loc="right")
            if k == 1:
                ax.set_xlabel(r"time $t$ (s)")
        axes[0].set_ylabel(rf"position $x_{{i,{k + 1}}}$ (m)")
        rows[k].suptitle(
            f"coordinate {k + 1}: {note}", x=0.01, ha="left", fontsize=10
        )
    _scheme_and_agent_legends(side, list(solutions), colors, "robot", coincided)
    if title:
        plots.suptitle(title)
    return fig


def _drawn_once_where_coinciding(data: Mapping[str, tuple], k: int) -> tuple[dict, Optional[str]]:
    """`(drawn, note)`: the schemes' `(ts, actions)` to draw in coordinate `k`, one
    entry `"coincide"` with what to add to the row's note where every scheme agrees
    to `COINCIDE` of the panel's height, else all of them and `None`."""
    gap = _largest_difference(data, k)
    if gap is not None:
        values = np.concatenate([x[..., k].ravel() for _, x in data.values()])
        if gap <= COINCIDE * max(float(np.ptp(values)), np.finfo(float).tiny):
            note = (
                f"; the schemes coincide (largest difference {gap:.1e} m): "
                "drawn once, solid"
            )
            return {"coincide": next(iter(data.values()))}, note
    return dict(data), None


def _draw_robots(ax, drawn: Mapping[str, tuple], k: int, lo: float, hi: float, colors) -> None:
    """Every robot's coordinate `k` over `[lo, hi]`, for each drawn scheme."""
    n_agents = len(colors)
    for scheme, (ts, x) in drawn.items():
        keep = (ts >= lo) & (ts <= hi)
        style = COINCIDE_STYLE if scheme == "coincide" else SCHEME_STYLES.get(scheme, {})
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
                **style,
            )


def _mark_equilibrium(ax, t: float, x_star_k, colors) -> None:
    """Stars at time `t` (the panel's right edge) on each robot's NE coordinate."""
    ax.scatter(
        np.full(len(colors), t),
        x_star_k,
        marker="*",
        s=110,
        c=colors,
        edgecolors="k",
        zorder=5,
        clip_on=False,
    )


def _span_title(c: int, split: float, t_end: float) -> str:
    """The title of panel `c` of a split time axis."""
    if c == 0:
        return rf"transient, $0 \leq t \leq {split:g}$ s"
    return rf"${split:g} \leq t \leq {t_end:g}$ s"


def _scheme_and_agent_legends(
    fig, schemes: Sequence[str], colors, who: str, coincided: bool = False
) -> None:
    from matplotlib.lines import Line2D

    scheme_handles = [
        Line2D(
            [], [], color="0.2", label=SCHEME_LABELS.get(s, s), **SCHEME_STYLES.get(s, {})
        )
        for s in schemes
    ]
    if coincided:
        scheme_handles.append(
            Line2D([], [], color="0.2", label="every scheme, where they coincide",
                   **COINCIDE_STYLE)
        )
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
        loc="upper right",
    )
    fig.add_artist(first)
    fig.legend(
        handles=agent_handles, title=f"{who}s", fontsize=8, title_fontsize=9,
        loc="lower right",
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


# A scheme whose OSNR still swings by more than this (dB) over the last window is
# drawn as a band; one that has settled as its raw curve.
FLUCTUATING_DB = 0.01


def plot_osnr(
    solutions: Mapping[str, Solution],
    n0,
    Gamma,
    *,
    time_unit_ms: float = 0.1,
    window: float = 1.0,
    rest_point=None,
    rest_label: str = r"OSNR at $\bar x$, where $F(\bar x)$ = mean of $d$",
    title: Optional[str] = None,
):
    """Every channel's OSNR (dB) over time, one small panel per channel, the schemes
    overlaid and the Nash equilibrium's OSNR as a black line.

    The pilot tones make gradient play oscillate faster than a page can show, so a
    scheme that keeps fluctuating (by more than 0.01 dB over the last window) is drawn
    as the band between the minimum and the maximum over a trailing window of
    `window` time units (one period of the slowest tone by default) and the window
    mean. A scheme that settles (the internal-model agents) is drawn as its raw
    curve, so that its transient keeps its shape. The legend lists exactly what is
    drawn.

    **Arguments:**

    - `solutions`: `{scheme: Solution}` of one OSNR scenario.
    - `n0`, `Gamma`: the noise powers and link matrix ($\\mathrm{OSNR}_i = x_i /
      (n_i^0 + \\sum_{j \\neq i} \\Gamma_{ij} x_j)$).
    - `time_unit_ms`: the simulation time unit in ms (0.1: 100 µs).
    - `window`: the envelope window, in simulation time units.
    - `rest_point`: optional powers, shape `(N,)` or `(N, 1)`, whose OSNR is drawn
      as a grey line: e.g. where gradient play rests under the disturbance's mean
      alone, $F(\\bar x) = \\bar d$ (`nejax reproduce` draws it).
    - `rest_label`: the legend entry of that line.
    - `title`: the figure title.

    **Returns:** a `matplotlib.figure.Figure`.
    """
    from .scenarios import osnr_ratio

    def decibel(x):
        return 10 * np.log10(np.asarray(osnr_ratio(np.asarray(x), n0, Gamma)))

    first = next(iter(solutions.values()))
    n_agents = np.asarray(first.x_star).shape[0]
    if rest_point is not None and np.size(rest_point) != n_agents:
        raise ValueError(
            f"`rest_point` must hold one power per channel ({n_agents}), got shape "
            f"{np.shape(rest_point)}; pass the actions, shape (N,) or (N, 1)."
        )
    ne_db = decibel(np.asarray(first.x_star)[:, 0])
    rest_db = None if rest_point is None else decibel(np.asarray(rest_point).reshape(-1))
    curves = _osnr_curves(solutions, decibel, time_unit_ms, window)
    rows = 2 if n_agents > 4 else 1
    cols = -(-n_agents // rows)
    fig = _figure(2.3 * cols + 2.6, 2.2 * rows + 0.8)
    axes = np.atleast_2d(fig.subplots(rows, cols, sharex=True, squeeze=False))
    for i in range(rows * cols):
        ax = axes.flat[i]
        if i >= n_agents:
            ax.set_visible(False)
            continue
        _draw_channel(ax, i, curves, ne_db[i], None if rest_db is None else rest_db[i])
        ax.grid(alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel(r"$\mathrm{OSNR}_i$ (dB)")
        if i // cols == rows - 1 or i + cols >= n_agents:
            ax.set_xlabel(r"time $t$ (ms)")
    handles = _osnr_handles(curves, f"{window * time_unit_ms:g} ms", rest_db is not None, rest_label)
    fig.legend(handles=handles, fontsize=8, loc="outside right upper")
    if title:
        fig.suptitle(title)
    return fig


def _osnr_curves(solutions: Mapping[str, Solution], decibel, time_unit_ms: float, window: float) -> dict:
    """`{scheme: (times in ms, OSNR in dB, band)}`: `band` is the rolling
    `(low, mean, high)` over `window` of a scheme that keeps fluctuating, else `None`."""
    curves = {}
    for scheme, sol in solutions.items():
        ts = np.asarray(sol.ts)
        step = float(ts[1] - ts[0]) if ts.shape[0] > 1 else 1.0
        samples = max(1, int(round(window / step)))
        db = decibel(np.asarray(sol.actions)[..., 0])
        swing = float(np.max(np.ptp(db[-samples:], axis=0)))
        band = rolling_envelope(db, samples) if swing > FLUCTUATING_DB else None
        curves[scheme] = (ts * time_unit_ms, db, band)
    return curves


def _draw_channel(ax, i: int, curves: dict, ne_db: float, rest_db: Optional[float]) -> None:
    """Channel `i`'s panel: every scheme's curve (or band and mean), the NE's OSNR and
    the rest point's (when given)."""
    for scheme, (t_ms, db, band) in curves.items():
        color = SCHEME_COLORS.get(scheme, "0.4")
        style = SCHEME_STYLES.get(scheme, {})
        if band is None:
            ax.plot(t_ms, db[:, i], color=color, **style)
        else:
            low, mean, high = band
            ax.fill_between(t_ms, low[:, i], high[:, i], color=color, alpha=0.25,
                            linewidth=0, zorder=0)
            ax.plot(t_ms, mean[:, i], color=color, **style)
    ax.axhline(ne_db, color="k", linewidth=0.9, zorder=4)
    if rest_db is not None:
        ax.axhline(rest_db, color="0.45", linewidth=0.9, linestyle="-.", zorder=4)
    ax.set_title(f"channel {i + 1}", fontsize=9)


def _osnr_handles(curves: dict, span: str, rest: bool, rest_label: str) -> list:
    """The OSNR figure's legend: exactly what is drawn, scheme by scheme."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = []
    for scheme, (_, _, band) in curves.items():
        color = SCHEME_COLORS.get(scheme, "0.4")
        label = SCHEME_LABELS.get(scheme, scheme)
        style = SCHEME_STYLES.get(scheme, {})
        if band is None:
            handles.append(Line2D([], [], color=color, label=label, **style))
        else:
            handles.append(
                Line2D([], [], color=color, label=f"{label}:\nmean over {span}", **style)
            )
            handles.append(
                Patch(color=color, alpha=0.25, linewidth=0,
                      label=f"{label}:\nmin-max over {span}")
            )
    handles.append(Line2D([], [], color="k", linewidth=0.9, label=r"OSNR at the NE $x^*$"))
    if rest:
        handles.append(
            Line2D([], [], color="0.45", linewidth=0.9, linestyle="-.", label=rest_label)
        )
    return handles


class ErrorPanel(NamedTuple):
    """One panel of `plot_ne_errors`: `solutions` maps schemes to objects with `ts`
    and `ne_error` (e.g. `Solution`s); times are multiplied by `time_scale` and
    labelled in `time_unit`, the error in `error_unit`."""

    title: str
    solutions: Mapping[str, Any]
    time_unit: str = ""
    time_scale: float = 1.0
    error_unit: str = ""


def plot_ne_errors(
    panels: Sequence[ErrorPanel],
    *,
    threshold: Optional[float] = None,
    columns: int = 2,
    title: Optional[str] = None,
):
    """The NE error $\\|x(t) - x^*\\|$ on a log axis, one panel per scenario, every
    scheme in it (the line styles and colours of the other figures), with an optional
    horizontal `threshold` (e.g. the tolerance a check uses). Each panel's vertical
    limits come from its data (`log_limits`).

    **Returns:** a `matplotlib.figure.Figure`.
    """
    from matplotlib.lines import Line2D

    if len(panels) == 0:
        raise ValueError("`panels` is empty; pass at least one `ErrorPanel`.")
    if threshold is not None and not threshold > 0:
        raise ValueError(
            f"`threshold` must be > 0 (it is drawn on a log axis), got {threshold}; pass "
            "None for no threshold line."
        )
    rows = -(-len(panels) // columns)
    fig = _figure(4.4 * columns + 2.4, 2.7 * rows + 0.6)
    axes = fig.subplots(rows, columns, squeeze=False)
    schemes: list[str] = []
    for ax, panel in zip(axes.flat, panels):
        errors = []
        for scheme, sol in panel.solutions.items():
            if scheme not in schemes:
                schemes.append(scheme)
            ts = np.asarray(sol.ts) * panel.time_scale
            err = np.asarray(sol.ne_error, float)
            errors.append(err)
            # Non-positive values (an error exactly 0) have no place on a log axis.
            ax.plot(ts, np.where(err > 0, err, np.nan), color=SCHEME_COLORS.get(scheme, "0.4"),
                    **SCHEME_STYLES.get(scheme, {}))
        if threshold is not None:
            ax.axhline(threshold, color="k", linewidth=0.8, linestyle="-.")
        ax.set_yscale("log")
        limits = log_limits(*errors, *([threshold] if threshold is not None else []))
        if limits is not None:
            ax.set_ylim(*limits)
        ax.set_xlim(0.0, float(np.asarray(next(iter(panel.solutions.values())).ts)[-1])
                    * panel.time_scale)
        ax.grid(alpha=0.3, which="major")
        ax.set_title(panel.title, fontsize=9)
        unit = f" ({panel.time_unit})" if panel.time_unit else ""
        ax.set_xlabel(f"time $t${unit}")
        eunit = f" ({panel.error_unit})" if panel.error_unit else ""
        ax.set_ylabel(f"$\\|x(t) - x^*\\|${eunit}")
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    handles = [
        Line2D([], [], color=SCHEME_COLORS.get(s, "0.4"), label=SCHEME_LABELS.get(s, s),
               **SCHEME_STYLES.get(s, {}))
        for s in schemes
    ]
    if threshold is not None:
        handles.append(Line2D([], [], color="k", linewidth=0.8, linestyle="-.",
                              label=f"check threshold {threshold:g}"))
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
