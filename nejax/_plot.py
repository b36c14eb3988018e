"""Figures of the paper's Section VI: trajectories, OSNR in dB, communication graphs.

Figures are built with `matplotlib.figure.Figure` (no pyplot state), so they work
headless with the Agg canvas and display inline in notebooks.
"""

from collections.abc import Mapping
from typing import Optional

import numpy as np

from ._graph import Graph
from ._solution import Solution


SCHEME_STYLES = {
    "disturbance_free": dict(linestyle="-", linewidth=1.4, alpha=0.9),
    "gradient_play": dict(linestyle=":", linewidth=1.8),
    "internal_model": dict(linestyle="--", linewidth=1.4),
}
SCHEME_LABELS = {
    "disturbance_free": "gradient play, no disturbance",
    "gradient_play": "gradient play, disturbed",
    "internal_model": "internal model, disturbed",
}


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def plot_sensor(
    solutions: Mapping[str, Solution], *, title: Optional[str] = None
):
    """Robot positions over time, one panel per coordinate, for several schemes.

    Line style per scheme (solid: disturbance-free gradient play, dotted: disturbed
    gradient play, dashed: internal model, as in the paper), colour per robot; stars at
    the final time mark the Nash equilibrium.

    **Arguments:**

    - `solutions`: `{scheme: Solution}` of one sensor-network scenario.
    - `title`: the figure title.

    **Returns:** a `matplotlib.figure.Figure`.
    """
    fig = _figure(11.5, 4.2)
    axes = fig.subplots(1, 2, sharex=True)
    first = next(iter(solutions.values()))
    x_star = np.asarray(first.x_star)
    n_agents = x_star.shape[0]
    colors = _colors(n_agents)
    t_end = float(np.asarray(first.ts)[-1])
    for k, (ax, coord) in enumerate(zip(axes, ("x", "y"))):
        for scheme, sol in solutions.items():
            ts, x = np.asarray(sol.ts), np.asarray(sol.actions)
            for i in range(n_agents):
                ax.plot(ts, x[:, i, k], color=colors[i], **SCHEME_STYLES.get(scheme, {}))
        ax.scatter(
            np.full(n_agents, t_end), x_star[:, k], marker="*", s=90, c=colors,
            edgecolors="k", zorder=5,
        )
        ax.set_xlabel("time t (s)")
        ax.set_ylabel(f"position {coord}_i (m)")
        ax.set_title(f"{coord}-coordinate")
        ax.grid(alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color="0.3", label=SCHEME_LABELS.get(s, s), **SCHEME_STYLES.get(s, {}))
        for s in solutions
    ]
    handles.append(
        Line2D([], [], marker="*", color="w", markerfacecolor="0.5", markeredgecolor="k",
               markersize=11, label="Nash equilibrium x*")
    )
    handles += [
        Line2D([], [], color=colors[i], label=f"robot {i + 1}") for i in range(n_agents)
    ]
    fig.legend(handles=handles, fontsize=8, loc="outside right upper")
    if title:
        fig.suptitle(title)
    return fig


def plot_osnr(
    solutions: Mapping[str, Solution],
    n0,
    Gamma,
    *,
    time_unit_ms: float = 0.1,
    title: Optional[str] = None,
):
    """Every channel's OSNR in dB over time, one panel per scheme, NE as dashed lines.

    **Arguments:**

    - `solutions`: `{scheme: Solution}` of one OSNR scenario.
    - `n0`, `Gamma`: the noise powers and link matrix ($\\mathrm{OSNR}_i = x_i /
      (n_i^0 + \\sum_{j \\neq i} \\Gamma_{ij} x_j)$).
    - `time_unit_ms`: the simulation time unit in ms (0.1: 100 µs).
    - `title`: the figure title.

    **Returns:** a `matplotlib.figure.Figure`.
    """
    from ._scenarios import osnr_ratio

    fig = _figure(5.0 * len(solutions), 4.2)
    axes = np.atleast_1d(fig.subplots(1, len(solutions), sharey=True))
    first = next(iter(solutions.values()))
    n_agents = np.asarray(first.x_star).shape[0]
    colors = _colors(n_agents)
    ne_db = 10 * np.log10(np.asarray(osnr_ratio(first.x_star[:, 0], n0, Gamma)))
    for ax, (scheme, sol) in zip(axes, solutions.items()):
        ts = np.asarray(sol.ts) * time_unit_ms
        db = 10 * np.log10(np.asarray(osnr_ratio(sol.actions[..., 0], n0, Gamma)))
        for i in range(n_agents):
            ax.plot(ts, db[:, i], color=colors[i], linewidth=0.8, label=f"channel {i + 1}")
            ax.axhline(ne_db[i], color=colors[i], linestyle="--", linewidth=0.8)
        ax.set_title(SCHEME_LABELS.get(scheme, scheme))
        ax.set_xlabel("time t (ms)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("OSNR_i (dB)")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=colors[i], label=f"ch {i + 1}") for i in range(n_agents)]
    handles.append(Line2D([], [], color="k", linestyle="--", label="NE OSNR"))
    axes[-1].legend(handles=handles, fontsize=7, ncol=2, loc="lower right")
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
                ax.plot(*pos[[i, j]].T, color="0.5", linewidth=0.8 + a[i, j], zorder=1)
    ax.scatter(pos[:, 0], pos[:, 1], s=420, c="tab:blue", edgecolors="k", zorder=2)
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
