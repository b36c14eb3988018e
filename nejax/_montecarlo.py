"""`montecarlo`: one closed loop run from every disturbance $w(0) \\in \\mathcal{W}$ (and
on every graph of a family), in fixed-size chunks, with per-trajectory status."""

from collections.abc import Sequence
import dataclasses
import hashlib
import json
import os
from pathlib import Path
import tempfile
import time
from typing import Any, Optional, Union

import diffrax
import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from ._agent import Agents
from ._closed_loop import ClosedLoop, LoopState
from ._custom_types import Array, ArrayLike, RealScalarLike
from ._game import cost_values, equilibrium_or_given, Game
from ._graph import algebraic_connectivity, Graph, is_connected
from ._linear import (
    affine_parts,
    augmented_matrix,
    flat_vector_field,
    is_affine,
    propagate,
)
from ._sharding import (
    gather_chunks,
    num_local_devices,
    owned_chunks,
    process_layout,
    shard_over_batch,
)
from ._solution import (
    OUTCOME_DIVERGED,
    OUTCOME_LEFT_DOMAIN,
    OUTCOME_NAMES,
    OUTCOME_SOLVER,
    OUTCOME_SUCCESSFUL,
    status_name,
)


_SUCCESS = int(diffrax.RESULTS.successful._value)
METHODS = ("auto", "linear", "vmap", "batched")


# ----------------------------------------------------------------------------------
# Disturbance sets and graph families.


class Box(eqx.Module):
    """The box $\\{w : \\mathrm{low} \\le w \\le \\mathrm{high}\\}$ of initial exosystem
    states, sampled uniformly.

    **Arguments:**

    - `low`, `high`: bounds broadcastable to the exosystem-state shape `(N, q)`
      (`q` the largest exosystem size; padded entries are ignored by the dynamics).
    """

    low: Array
    high: Array

    def __init__(self, low: ArrayLike, high: ArrayLike):
        low = jnp.asarray(low, jnp.result_type(float))
        high = jnp.asarray(high, jnp.result_type(float))
        try:
            jnp.broadcast_shapes(low.shape, high.shape)
        except ValueError:
            raise ValueError(
                f"`Box` bounds must broadcast together, got shapes {low.shape} and "
                f"{high.shape}."
            ) from None
        if not bool(jnp.all(jnp.isfinite(low)) & jnp.all(jnp.isfinite(high))):
            raise ValueError("`Box` bounds must be finite.")
        if bool(jnp.any(low > high)):
            raise ValueError("`Box` needs `low <= high` everywhere.")
        self.low = low
        self.high = high

    def sample(self, key: Array, num: int, shape: tuple[int, ...]) -> Array:
        """`num` uniform samples of shape `shape`."""
        low = jnp.broadcast_to(self.low, shape)
        high = jnp.broadcast_to(self.high, shape)
        u = jax.random.uniform(key, (num,) + shape, low.dtype)
        return low[None] + (high - low)[None] * u


class Ball(eqx.Module):
    """The Euclidean ball $\\{w : \\|w - \\mathrm{center}\\| \\le \\mathrm{radius}\\}$ of
    initial exosystem states (the norm over all `N q` entries), sampled uniformly.

    **Arguments:**

    - `center`: broadcastable to the exosystem-state shape `(N, q)`.
    - `radius`: a non-negative scalar.
    """

    center: Array
    radius: Array

    def __init__(self, center: ArrayLike, radius: RealScalarLike):
        center = jnp.asarray(center, jnp.result_type(float))
        radius = jnp.asarray(radius, jnp.result_type(float))
        if radius.shape != () or not bool(radius >= 0) or not bool(jnp.isfinite(radius)):
            raise ValueError(f"`Ball` needs a finite scalar `radius` >= 0, got {radius}.")
        self.center = center
        self.radius = radius

    def sample(self, key: Array, num: int, shape: tuple[int, ...]) -> Array:
        """`num` uniform samples of shape `shape`."""
        center = jnp.broadcast_to(self.center, shape)
        k_dir, k_rad = jax.random.split(key)
        axes = tuple(range(1, len(shape) + 1))
        direction = jax.random.normal(k_dir, (num,) + shape, center.dtype)
        direction = direction / jnp.sqrt(jnp.sum(direction**2, axis=axes, keepdims=True))
        size = int(np.prod(shape))
        rho = self.radius * jax.random.uniform(k_rad, (num,), center.dtype) ** (1.0 / size)
        return center[None] + rho.reshape((num,) + (1,) * len(shape)) * direction


class RandomGraphs(eqx.Module):
    """A seeded family of random connected graphs, one drawn per trajectory with
    `Graph.random(N, key=fold_in(key, i), edge_probability=...)`."""

    edge_probability: float = eqx.field(static=True, default=0.3)

    def __check_init__(self):
        if not 0.0 <= self.edge_probability <= 1.0:
            raise ValueError(
                f"`edge_probability` must lie in [0, 1], got {self.edge_probability}."
            )


# ----------------------------------------------------------------------------------
# Results.


class MonteCarloSummary(eqx.Module):
    """Summary statistics of a `MonteCarloResult` (plain Python numbers).

    - `num_trajectories`, `fraction_converged` (solver succeeded and settled),
      `num_failed` (solver status not successful), `status_counts`.
    - `quantiles`: for `final_ne_error`, `settling_time`, `peak_ne_error`,
      `final_consensus_error`: the values at `quantile_levels` (NaN counted as $+\\infty$).
    - `worst`: the trajectory with the largest final NE error: its `index`, `w0`,
      `final_ne_error`, `settling_time`, `status`, `lambda2` and `adjacency` (`None` in
      full information).
    """

    num_trajectories: int
    fraction_converged: float
    num_failed: int
    status_counts: dict
    quantile_levels: tuple
    quantiles: dict
    worst: dict
    tol: float
    method: str

    def to_dict(self) -> dict:
        return {
            "num_trajectories": self.num_trajectories,
            "fraction_converged": self.fraction_converged,
            "num_failed": self.num_failed,
            "status_counts": self.status_counts,
            "quantile_levels": list(self.quantile_levels),
            "quantiles": self.quantiles,
            "worst": self.worst,
            "tol": self.tol,
            "method": self.method,
        }


class MonteCarloResult(eqx.Module):
    """Per-trajectory results of `montecarlo`, as numpy arrays (`n` trajectories, `T`
    save times).

    - `w0`: the initial exosystem states used, shape `(n, N, q)`.
    - `final_ne_error`: $\\|x(t_1) - x^*\\|$; `peak_ne_error`: $\\max_t \\|x(t) - x^*\\|$
      over the save times; `settling_time`: the first save time after which the NE
      error stays below `tol` ($+\\infty$ if never); `final_consensus_error` (zero in
      full information). All shape `(n,)`.
    - `final_actions`: $x(t_1)$, shape `(n, *profile)`.
    - `result`: diffrax's `RESULTS` code per trajectory (`succeeded`, `status`).
    - `lambda2`: $\\lambda_2(L)$ of each trajectory's graph (NaN in full information).
    - `ts`: the save times; `envelope`: shape `(3, T)`, the minimum, geometric mean
      and maximum of the NE error over all trajectories at each save time;
      `worst_ne_error`: the NE error over time of the trajectory with the largest
      final error; `ne_error`: every trajectory's NE error, shape `(n, T)`, only with
      `keep_ne_error=True` (else `None`).
    - `method`: the integration method used (`"linear"`, `"vmap"` or `"batched"`);
      `tol`; `graphs`: the graph spec; `wall_time`: seconds spent.
    """

    w0: np.ndarray
    final_ne_error: np.ndarray
    settling_time: np.ndarray
    peak_ne_error: np.ndarray
    final_consensus_error: np.ndarray
    final_actions: np.ndarray
    result: np.ndarray
    outcome: np.ndarray
    lambda2: np.ndarray
    ts: np.ndarray
    envelope: np.ndarray
    worst_ne_error: np.ndarray
    ne_error: Optional[np.ndarray]
    tol: float = eqx.field(static=True)
    method: str = eqx.field(static=True)
    graphs: Any
    graph_key: Optional[np.ndarray]
    wall_time: float = eqx.field(static=True)

    @property
    def num_trajectories(self) -> int:
        return int(self.final_ne_error.shape[0])

    @property
    def succeeded(self) -> np.ndarray:
        """Per trajectory: the solve finished normally (`status == "successful"`)."""
        return (self.outcome == OUTCOME_SUCCESSFUL) & (self.result == _SUCCESS)

    @property
    def converged(self) -> np.ndarray:
        """Per trajectory: succeeded and settled below `tol` by $t_1$."""
        return self.succeeded & np.isfinite(self.settling_time)

    @property
    def status(self) -> np.ndarray:
        """Per trajectory: `"successful"`, `"max_steps_reached"`, `"diverged"`,
        `"left_domain"`, ... (the names of `Solution.status`)."""
        return np.array(
            [_status(c, o) for c, o in zip(self.result, self.outcome)], dtype=object
        )

    def graph(self, i: int) -> Optional[Graph]:
        """The graph trajectory `i` ran on (`None` in full information)."""
        return _graph_of(self.graphs, self.graph_key, int(i))

    def summary(
        self, quantile_levels: Sequence[float] = (0.0, 0.05, 0.5, 0.95, 1.0)
    ) -> MonteCarloSummary:
        levels = tuple(float(q) for q in quantile_levels)

        def quant(x):
            x = np.where(np.isnan(x), np.inf, x)
            return [float(v) for v in np.quantile(x, levels, method="inverted_cdf")]

        metrics = {
            name: quant(getattr(self, name))
            for name in (
                "final_ne_error",
                "settling_time",
                "peak_ne_error",
                "final_consensus_error",
            )
        }
        final = np.where(np.isnan(self.final_ne_error), np.inf, self.final_ne_error)
        i = int(np.argmax(final))
        g = self.graph(i)
        worst = {
            "index": i,
            "w0": self.w0[i].tolist(),
            "final_ne_error": float(self.final_ne_error[i]),
            "settling_time": float(self.settling_time[i]),
            "peak_ne_error": float(self.peak_ne_error[i]),
            "status": _status(self.result[i], self.outcome[i]),
            "lambda2": float(self.lambda2[i]),
            "adjacency": None if g is None else np.asarray(g.adjacency).tolist(),
        }
        names, counts = np.unique(self.status.astype(str), return_counts=True)
        return MonteCarloSummary(
            num_trajectories=self.num_trajectories,
            fraction_converged=float(np.mean(self.converged)),
            num_failed=int(np.sum(~self.succeeded)),
            status_counts={str(k): int(v) for k, v in zip(names, counts)},
            quantile_levels=levels,
            quantiles=metrics,
            worst=worst,
            tol=self.tol,
            method=self.method,
        )

    def save(self, out_dir: Union[str, os.PathLike]) -> dict:
        """Write `results.npz` (every per-trajectory array) and `summary.json` to
        `out_dir`; returns the summary as a dict."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {
            name: getattr(self, name)
            for name in (
                "w0",
                "final_ne_error",
                "settling_time",
                "peak_ne_error",
                "final_consensus_error",
                "final_actions",
                "result",
                "outcome",
                "lambda2",
                "ts",
                "envelope",
                "worst_ne_error",
            )
        }
        if self.ne_error is not None:
            arrays["ne_error"] = self.ne_error
        np.savez(out / "results.npz", **arrays)
        summary = self.summary().to_dict()
        summary["wall_time_s"] = self.wall_time
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        return summary

    # Plots (matplotlib, imported lazily).

    def plot_settling_histogram(self, ax=None):
        """Histogram of the finite settling times; the count that never settled is in
        the title."""
        ax = _axes(ax)
        finite = np.isfinite(self.settling_time)
        ax.hist(self.settling_time[finite], bins=min(50, max(5, int(finite.sum() ** 0.5))))
        ax.set_xlabel("settling time")
        ax.set_ylabel("trajectories")
        ax.set_title(
            f"settling below {self.tol:g}: {finite.sum()} / {finite.size} "
            f"({finite.size - finite.sum()} never)"
        )
        return ax

    def plot_settling_vs_lambda2(self, ax=None):
        """Settling time against $\\lambda_2(L)$ of each trajectory's graph."""
        ax = _axes(ax)
        finite = np.isfinite(self.settling_time)
        ax.scatter(self.lambda2[finite], self.settling_time[finite], s=6, label="settled")
        if (~finite).any():
            top = np.nanmax(self.settling_time[finite]) if finite.any() else 1.0
            ax.scatter(
                self.lambda2[~finite],
                np.full((~finite).sum(), top),
                s=10,
                marker="x",
                color="red",
                label="never settled",
            )
            ax.legend()
        ax.set_xlabel(r"$\lambda_2(L)$")
        ax.set_ylabel("settling time")
        return ax

    def plot_envelope(self, ax=None):
        """Minimum, geometric mean and maximum NE error over the batch, against time,
        with the worst trajectory."""
        ax = _axes(ax)
        lo, mid, hi = self.envelope
        tiny = np.finfo(float).tiny
        ax.fill_between(self.ts, np.maximum(lo, tiny), np.maximum(hi, tiny), alpha=0.3, label="min-max")
        ax.plot(self.ts, np.maximum(mid, tiny), label="geometric mean")
        ax.plot(self.ts, np.maximum(self.worst_ne_error, tiny), "--", label="worst trajectory")
        ax.axhline(self.tol, color="k", lw=0.8, ls=":", label="tol")
        ax.set_yscale("log")
        ax.set_xlabel("t")
        ax.set_ylabel(r"$\|x(t) - x^*\|$")
        ax.legend()
        return ax

    def save_plots(self, out_dir: Union[str, os.PathLike]) -> list[Path]:
        """Write `settling_histogram.png`, `envelope.png` and (when graphs vary)
        `settling_vs_lambda2.png` to `out_dir`."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        plots = [("settling_histogram", self.plot_settling_histogram), ("envelope", self.plot_envelope)]
        if self.graphs is not None and not isinstance(self.graphs, Graph):
            plots.append(("settling_vs_lambda2", self.plot_settling_vs_lambda2))
        elif isinstance(self.graphs, Graph) and self.graphs.adjacency.ndim == 3:
            plots.append(("settling_vs_lambda2", self.plot_settling_vs_lambda2))
        paths = []
        for name, fn in plots:
            fig, ax = plt.subplots(figsize=(6, 4))
            fn(ax)
            fig.tight_layout()
            path = out / f"{name}.png"
            fig.savefig(path, dpi=120)
            plt.close(fig)
            paths.append(path)
        return paths


def _status(result, outcome) -> str:
    return OUTCOME_NAMES.get(int(outcome)) or status_name(result)


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots()
    return ax


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


# ----------------------------------------------------------------------------------
# The problem as one pytree: arrays are traced, everything else is static.


class _Problem(eqx.Module):
    game: Game
    agents: Agents
    graph: Optional[Graph]
    graph_mode: str = eqx.field(static=True)  # none | fixed | stacked | random
    edge_probability: float = eqx.field(static=True)
    graph_key: Optional[Array]
    template: LoopState  # the initial state with w(0) = 0
    x_star: Array  # flat
    ts: Array
    tol: Array
    method: str = eqx.field(static=True)
    solver: diffrax.AbstractSolver
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    num_devices: int = eqx.field(static=True)
    divergence_bound: Optional[Array]
    check_domain: bool = eqx.field(static=True, default=True)


def _graph_of(graphs, graph_key, i) -> Optional[Graph]:
    """Trajectory `i`'s graph, concretely (host side)."""
    if graphs is None:
        return None
    if isinstance(graphs, RandomGraphs):
        key = jax.random.fold_in(jnp.asarray(graph_key[:2], jnp.uint32), i)
        g = Graph.random(int(graph_key[2]), key=key, edge_probability=graphs.edge_probability)
        return Graph(np.asarray(g.adjacency))
    if graphs.adjacency.ndim == 3:
        return Graph(np.asarray(graphs.adjacency[i % graphs.adjacency.shape[0]]))
    return graphs


def _graph_for(problem: _Problem, idx) -> Optional[Graph]:
    """Trajectory `idx`'s graph, inside the trace."""
    mode = problem.graph_mode
    if mode == "none":
        return None
    if mode == "fixed":
        return problem.graph
    if mode == "stacked":
        count = problem.graph.adjacency.shape[0]
        return jax.tree_util.tree_map(lambda a: a[idx % count], problem.graph)
    key = jax.random.fold_in(problem.graph_key[:2], idx)
    return Graph.random(
        problem.game.num_agents, key=key, edge_probability=problem.edge_probability
    )


def _loop_for(problem: _Problem, idx) -> ClosedLoop:
    return ClosedLoop(problem.game, problem.agents, _graph_for(problem, idx))


def _lambda2(problem: _Problem, loop: ClosedLoop) -> Array:
    if loop.graph is None:
        return jnp.asarray(jnp.nan, problem.ts.dtype)
    return algebraic_connectivity(loop.graph)


def _with_w(template: LoopState, w: Array) -> LoopState:
    return eqx.tree_at(lambda s: s.exosystem, template, w)


def _ne_error(problem: _Problem, loop: ClosedLoop, y: LoopState) -> Array:
    x = loop.game.padded_to_flat(y.actions)
    return jnp.linalg.norm(x - problem.x_star)


def _final_actions(loop: ClosedLoop, y: LoopState) -> Array:
    return loop.game.to_profile(loop.game.padded_to_flat(y.actions))


def _consensus_vector(loop: ClosedLoop, y: LoopState) -> Array:
    """The vector whose norm is `ClosedLoop.consensus_error` (linear in the state)."""
    if y.estimates is None:
        return jnp.zeros((1,), y.actions.dtype)
    pred = loop.game.padded_to_flat(loop.predictions(y))
    return (loop.stacked_predictions(y) - pred[None, :]).reshape(-1)


# ----------------------------------------------------------------------------------
# Sub-batch computations: each maps (problem, (idx, w)) to per-trajectory outputs
# `ne` (B, T), `consensus` (B,), `actions` (B, *profile), `code` (B,), `lambda2` (B,).


def _events(problem: _Problem, y0_scale):
    """The same stop conditions as `simulate`: a cost not finite at the actions
    (left the domain), or a state beyond the divergence bound (diverged)."""
    if problem.divergence_bound is None:
        return None, None
    game = problem.game
    bound = problem.divergence_bound * (y0_scale + jnp.max(jnp.abs(problem.x_star)))

    def left_domain(y):
        x = game.to_profile(game.padded_to_flat(y.actions))
        return ~jnp.all(jnp.isfinite(cost_values(game, x)))

    def diverged(y):
        size = jnp.stack(
            [jnp.max(jnp.abs(v), initial=0.0) for v in jax.tree_util.tree_leaves(y)]
        )
        return ~jnp.all(size <= bound)

    return left_domain, diverged


def _y_scale(y) -> Array:
    return 1.0 + jnp.max(
        jnp.stack([jnp.max(jnp.abs(v), initial=0.0) for v in jax.tree_util.tree_leaves(y)])
    )


def _outcome(result, event_mask) -> Array:
    ok = result == diffrax.RESULTS.successful
    outcome = jnp.where(ok, OUTCOME_SUCCESSFUL, OUTCOME_SOLVER)
    if event_mask is not None:
        domain_hit, diverged_hit = event_mask
        outcome = jnp.where(diverged_hit, OUTCOME_DIVERGED, outcome)
        outcome = jnp.where(domain_hit, OUTCOME_LEFT_DOMAIN, outcome)
    return outcome.astype(jnp.int32)


def _diffrax_one(problem: _Problem, idx, w):
    loop = _loop_for(problem, idx)
    y0 = _with_w(problem.template, w)
    ts = problem.ts
    saveat = diffrax.SaveAt(
        subs=[
            diffrax.SubSaveAt(ts=ts, fn=lambda t, y, a: _ne_error(problem, loop, y)),
            diffrax.SubSaveAt(t1=True),
        ]
    )
    left_domain, diverged = _events(problem, _y_scale(y0))
    event = None
    if left_domain is not None:
        event = diffrax.Event(
            (lambda t, y, a, **kw: left_domain(y), lambda t, y, a, **kw: diverged(y))
        )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(loop.vector_field),
        problem.solver,
        ts[0],
        ts[-1],
        None,
        y0,
        saveat=saveat,
        stepsize_controller=diffrax.PIDController(rtol=problem.rtol, atol=problem.atol),
        max_steps=problem.max_steps,
        throw=False,
        event=event,
    )
    ne, y1 = sol.ys
    y1 = jax.tree_util.tree_map(lambda a: a[-1], y1)
    return dict(
        ne=ne,
        consensus=jnp.linalg.norm(_consensus_vector(loop, y1)),
        actions=_final_actions(loop, y1),
        code=jnp.asarray(sol.result._value, jnp.int32),
        outcome=_outcome(sol.result, sol.event_mask if event is not None else None),
        lambda2=_lambda2(problem, loop),
    )


def _vmap_batch(problem: _Problem, batch):
    idx, w = batch
    return jax.vmap(lambda i, wi: _diffrax_one(problem, i, wi))(idx, w)


def _batch_max_rms(tree) -> Array:
    """Step-size control norm for a batch carried in the state: the worst element's
    RMS norm, so every trajectory meets the tolerance."""
    leaves = [x.reshape(x.shape[0], -1) for x in jax.tree_util.tree_leaves(tree)]
    flat = jnp.concatenate(leaves, axis=1)
    return jnp.max(jnp.sqrt(jnp.mean(flat**2, axis=1)))


def _batched_state(problem: _Problem, batch):
    idx, w = batch
    game, agents = problem.game, problem.agents
    varying = problem.graph_mode in ("stacked", "random")
    base = _loop_for(problem, idx[0])
    if varying:
        graphs = jax.vmap(lambda i: _graph_for(problem, i))(idx)

        def field(t, ys, args):
            return jax.vmap(
                lambda g, y: ClosedLoop(game, agents, g).vector_field(t, y)
            )(graphs, ys)

        lambda2 = jax.vmap(algebraic_connectivity)(graphs)
    else:

        def field(t, ys, args):
            return jax.vmap(lambda y: base.vector_field(t, y))(ys)

        lambda2 = jnp.broadcast_to(_lambda2(problem, base), idx.shape)

    def save_ne(t, ys, args):
        return jax.vmap(lambda y: _ne_error(problem, base, y))(ys)

    y0 = jax.vmap(lambda wi: _with_w(problem.template, wi))(w)
    saveat = diffrax.SaveAt(
        subs=[diffrax.SubSaveAt(ts=problem.ts, fn=save_ne), diffrax.SubSaveAt(t1=True)]
    )
    scales = jax.vmap(_y_scale)(y0)
    left_domain, diverged = _events(problem, jnp.zeros((), scales.dtype))
    event = None
    if left_domain is not None:
        # One solve for the chunk: stop at the first bad trajectory; the chunk is
        # then rerun with `vmap` so that only that trajectory is marked.
        def any_left(t, ys, a, **kw):
            return jnp.any(jax.vmap(left_domain)(ys))

        def any_diverged(t, ys, a, **kw):
            bound = problem.divergence_bound * (scales + jnp.max(jnp.abs(problem.x_star)))
            size = jnp.stack(
                [jnp.max(jnp.abs(v.reshape(v.shape[0], -1)), axis=1, initial=0.0) for v in jax.tree_util.tree_leaves(ys)]
            )
            return ~jnp.all(size <= bound[None, :])

        event = diffrax.Event((any_left, any_diverged))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        problem.solver,
        problem.ts[0],
        problem.ts[-1],
        None,
        y0,
        saveat=saveat,
        stepsize_controller=diffrax.PIDController(
            rtol=problem.rtol, atol=problem.atol, norm=_batch_max_rms
        ),
        max_steps=problem.max_steps,
        throw=False,
        event=event,
    )
    ne, y1 = sol.ys
    y1 = jax.tree_util.tree_map(lambda a: a[-1], y1)
    outcome = _outcome(sol.result, sol.event_mask if event is not None else None)
    return dict(
        ne=ne.T,
        outcome=jnp.broadcast_to(outcome, idx.shape),
        consensus=jax.vmap(lambda y: jnp.linalg.norm(_consensus_vector(base, y)))(y1),
        actions=jax.vmap(lambda y: _final_actions(base, y))(y1),
        code=jnp.full(idx.shape, sol.result._value, jnp.int32),
        lambda2=lambda2,
    )


def _linear_maps(problem: _Problem, loop: ClosedLoop):
    """For one graph: `X` of shape (T, n, 1 + p) and `C`, `Xf` at $t_1$ such that, with
    $a = (1, \\mathrm{vec}\\,w(0))$, $x(t_k) = X_k a$, the consensus vector at $t_1$ is
    $C a$ and $x(t_1) = X_{T-1} a$. Exact (matrix exponential)."""
    template = problem.template
    A_aug = augmented_matrix(loop, template)
    _, y_base, unravel = flat_vector_field(loop, template)
    w_shape = template.exosystem.shape

    def embed(wflat):
        return ravel_pytree(_with_w(template, wflat.reshape(w_shape)))[0]

    p = int(np.prod(w_shape))
    zeros = jnp.zeros((p,), y_base.dtype)
    B, base = affine_parts(embed, zeros)
    d = base.shape[0]
    M0 = jnp.zeros((d + 1, 1 + p), base.dtype)
    M0 = M0.at[:d, 0].set(base).at[d, 0].set(1.0).at[:d, 1:].set(B)
    ts = problem.ts
    dt = ts[1] - ts[0] if ts.shape[0] > 1 else jnp.zeros((), ts.dtype)
    Ms = propagate(A_aug, dt, ts.shape[0], M0)[:, :d]  # (T, d, 1 + p)

    def actions(yflat):
        return loop.game.padded_to_flat(unravel(yflat).actions)

    def consensus(yflat):
        return _consensus_vector(loop, unravel(yflat))

    Cx = affine_parts(actions, y_base)[0]  # (n, d): linear maps of the state
    Cc = affine_parts(consensus, y_base)[0]
    X = jnp.einsum("nd,tdp->tnp", Cx, Ms)
    C = Cc @ Ms[-1]
    return X, C


def _linear_fixed(problem: _Problem, batch, maps):
    idx, w = batch
    X, C = maps
    b = w.shape[0]
    a = jnp.concatenate([jnp.ones((b, 1), w.dtype), w.reshape(b, -1)], axis=1)
    x = jnp.einsum("bp,tnp->btn", a, X)
    ne = jnp.linalg.norm(x - problem.x_star[None, None, :], axis=-1)
    loop = _loop_for(problem, idx[0])
    game = problem.game
    return dict(
        ne=ne,
        consensus=jnp.linalg.norm(a @ C.T, axis=-1),
        actions=game.to_profile(x[:, -1]),
        code=jnp.full((b,), _SUCCESS, jnp.int32),
        outcome=_linear_outcome(problem, x, a),
        lambda2=jnp.broadcast_to(_lambda2(problem, loop), (b,)),
    )


def _linear_outcome(problem: _Problem, x, a) -> Array:
    """`simulate`'s verdicts at the save times: `"left_domain"` when a cost is not
    finite at the actions, `"diverged"` when the actions pass the divergence bound."""
    b = x.shape[0]
    if problem.divergence_bound is None:
        return jnp.zeros((b,), jnp.int32)
    game = problem.game
    scale = 1.0 + jnp.maximum(
        jnp.max(jnp.abs(a[:, 1:]), axis=1, initial=0.0),
        jnp.max(jnp.abs(problem.template.actions)),
    )
    bound = problem.divergence_bound * (scale + jnp.max(jnp.abs(problem.x_star)))
    size = jnp.max(jnp.abs(x.reshape(b, -1)), axis=1)
    diverged = ~(size <= bound)
    outcome = jnp.where(diverged, OUTCOME_DIVERGED, OUTCOME_SUCCESSFUL)
    if problem.check_domain:
        costs = jax.vmap(jax.vmap(lambda xt: cost_values(game, game.to_profile(xt))))(x)
        left = ~jnp.all(jnp.isfinite(costs.reshape(b, -1)), axis=1)
        outcome = jnp.where(left, OUTCOME_LEFT_DOMAIN, outcome)
    return outcome.astype(jnp.int32)


def _linear_varying(problem: _Problem, batch):
    idx, w = batch

    def one(i, wi):
        loop = _loop_for(problem, i)
        X, C = _linear_maps(problem, loop)
        a = jnp.concatenate([jnp.ones((1,), wi.dtype), wi.reshape(-1)])
        x = X @ a
        return dict(
            ne=jnp.linalg.norm(x - problem.x_star[None, :], axis=-1),
            consensus=jnp.linalg.norm(C @ a),
            actions=problem.game.to_profile(x[-1]),
            code=jnp.asarray(_SUCCESS, jnp.int32),
            outcome=_linear_outcome(problem, x[None], a[None])[0],
            lambda2=_lambda2(problem, loop),
        )

    return jax.vmap(one)(idx, w)


def _settling(ts, ne, tol):
    below = ne < tol
    bad_after = jnp.flip(jnp.cumsum(jnp.flip(~below, axis=-1), axis=-1), axis=-1)
    ok_after = bad_after == 0
    first = jnp.argmax(ok_after, axis=-1)
    return jnp.where(ok_after[..., -1], ts[first], jnp.inf)


def _compute_chunk(problem: _Problem, idx, w, valid, maps):
    """One chunk of trajectories (padded to the chunk size; `valid` marks real ones)."""
    method = problem.method
    if method == "linear" and problem.graph_mode in ("none", "fixed"):
        def sub(params, batch):
            prob, mp = params
            return _linear_fixed(prob, batch, mp)
        params = (problem, maps)
    else:
        fn = {"linear": _linear_varying, "vmap": _vmap_batch, "batched": _batched_state}[method]

        def sub(params, batch):
            return fn(params, batch)

        params = problem
    dyn, static = eqx.partition(params, eqx.is_array)

    def sharded(dyn, batch):
        return sub(eqx.combine(dyn, static), batch)

    out = shard_over_batch(sharded, problem.num_devices)(dyn, (idx, w))
    ne = out["ne"]
    ts, tol = problem.ts, problem.tol
    final = ne[:, -1]
    per = dict(
        final_ne_error=final,
        settling_time=_settling(ts, ne, tol),
        peak_ne_error=jnp.max(ne, axis=1),
        final_consensus_error=out["consensus"],
        final_actions=out["actions"],
        result=out["code"],
        outcome=out["outcome"],
        lambda2=out["lambda2"],
    )
    per["ne_error"] = ne
    v = valid[:, None]
    safe = jnp.where(jnp.isfinite(ne) & (ne > 0), ne, 1.0)
    use_log = v & jnp.isfinite(ne)
    final_key = jnp.where(valid, jnp.where(jnp.isnan(final), jnp.inf, final), -jnp.inf)
    worst = jnp.argmax(final_key)
    per_chunk = dict(
        env_min=jnp.min(jnp.where(v, jnp.where(jnp.isnan(ne), jnp.inf, ne), jnp.inf), axis=0),
        env_max=jnp.max(jnp.where(v, jnp.where(jnp.isnan(ne), jnp.inf, ne), -jnp.inf), axis=0),
        env_logsum=jnp.sum(jnp.where(use_log, jnp.log(jnp.maximum(safe, 1e-300)), 0.0), axis=0),
        env_count=jnp.sum(use_log, axis=0),
        worst_key=final_key[worst],
        worst_curve=ne[worst],
    )
    return per, per_chunk


@eqx.filter_jit
def _run_chunk(problem: _Problem, idx, w, valid, maps):
    return _compute_chunk(problem, idx, w, valid, maps)


@eqx.filter_jit
def _linear_maps_jit(problem: _Problem):
    return _linear_maps(problem, _loop_for(problem, jnp.zeros((), jnp.int32)))


@eqx.filter_jit
def _costs_finite_at_probes(game: Game, x_star, scale, key):
    probes = x_star[None] + scale * jax.random.normal(key, (16,) + x_star.shape, x_star.dtype)
    return jnp.all(jnp.isfinite(jax.vmap(lambda x: cost_values(game, x))(probes)))


def _has_domain(game: Game, x_star, template) -> bool:
    """Whether the costs are NaN/inf somewhere near the trajectories: 16 random
    profiles around $x^*$ at three times the initial state's scale. A quadratic cost
    without a marked domain is finite everywhere, and the linear path then skips the
    (costly: every cost at every save time) domain check."""
    scale = 3.0 * float(jax.device_get(_y_scale_jit(template)))
    finite = _costs_finite_at_probes(game, x_star, scale, jax.random.PRNGKey(4321))
    return not bool(finite)


@eqx.filter_jit
def _y_scale_jit(template):
    return _y_scale(template)


@eqx.filter_jit
def _sample_w(W, key, num, shape):
    return W.sample(key, num, shape)


# ----------------------------------------------------------------------------------
# The public entry point.


def montecarlo(
    game: Game,
    agents: Agents,
    W: Union[Box, Ball, ArrayLike],
    n: Optional[int] = None,
    *,
    t1: RealScalarLike,
    key: Optional[Array] = None,
    graphs: Union[None, Graph, RandomGraphs] = None,
    chunk_size: Optional[int] = None,
    checkpoint: Union[None, str, os.PathLike] = None,
    tol: float = 1e-3,
    num_saves: int = 201,
    method: str = "auto",
    solver: Optional[diffrax.AbstractSolver] = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    max_steps: int = 100_000,
    divergence_bound: Optional[float] = 1e6,
    x0: Optional[ArrayLike] = None,
    v0: Optional[ArrayLike] = None,
    xi0: Optional[ArrayLike] = None,
    estimates0: Optional[ArrayLike] = None,
    x_star: Optional[ArrayLike] = None,
    devices: Optional[int] = None,
    keep_ne_error: bool = False,
    progress: bool = True,
    max_linear_size: int = 1024,
) -> MonteCarloResult:
    """Run the closed loop of `game` and `agents` from `n` disturbances $w(0) \\in
    \\mathcal{W}$ (and on a family of graphs), and report every trajectory.

    **Arguments:**

    - `game`, `agents`: as for `simulate`.
    - `W`: the set of initial exosystem states: a `Box`, a `Ball` (sampled uniformly,
      `n` samples, `key` required), or an explicit array of shape `(n, N, q)`.
    - `n`: the number of trajectories (default: the length of an explicit `W`).
    - `t1`: the final time (the loop starts at 0).
    - `key`: PRNG key for sampling `W` (all `n` samples are drawn at once, before
      the chunks) and random graphs (trajectory `i`'s graph from `fold_in`), so
      results do not depend on `chunk_size`, devices or processes.
    - `graphs`: `None` (full information), one `Graph`, a stacked batch (`Graph.stack`;
      trajectory `i` runs on graph `i % G`), or `RandomGraphs(...)` (one seeded random
      connected graph per trajectory).
    - `chunk_size`: trajectories per compiled call (default: `n` split into equal
      chunks of at most 4096, 16384 on the linear path); the last chunk is padded,
      so every chunk reuses one compilation.
    - `checkpoint`: a folder; each finished chunk is written there atomically, and a
      run restarted with the same arguments resumes from the finished chunks with
      bit-identical results. Different arguments raise.
    - `tol`: the NE-error level for `settling_time` and `converged`.
    - `num_saves`: equally spaced save times in $[0, t_1]$.
    - `method`: `"linear"` (exact: matrix exponential of the closed-loop matrix; needs
      an affine closed loop, i.e. a quadratic game, checked by comparing Jacobians at
      two random states), `"vmap"` (`jax.vmap` over `diffeqsolve`: every trajectory
      its own step size and status), `"batched"` (one `diffeqsolve` whose state
      carries the batch: one step size for the chunk, error norm the batch maximum;
      a chunk that fails is rerun with `"vmap"` so every trajectory gets its own
      status), or `"auto"`: `"linear"` when the closed loop is affine and its state
      has at most `max_linear_size` entries, else `"vmap"` for implicit solvers and
      `"batched"` for explicit ones (see `benchmarks/RESULTS.md` for the
      measurements behind this rule).
    - `solver`, `rtol`, `atol`, `max_steps`: the diffrax solve (default `Tsit5`).
    - `divergence_bound`: as for `simulate`: a trajectory stops with status
      `"diverged"` once a state exceeds `divergence_bound * (1 + max|y(0)| +
      max|x*|)`, or `"left_domain"` once a cost turns NaN/inf; `None` turns it off.
      The linear path checks both at the save times (the costs only when they are
      NaN/inf at one of 16 random profiles around $x^*$, i.e. the game marks a
      domain: evaluating every cost at every save time costs more than the
      trajectories themselves).
    - `x0`, `v0`, `xi0`, `estimates0`: initial conditions shared by all trajectories
      (see `ClosedLoop.initial_state`).
    - `x_star`: the Nash equilibrium (default `game.nash_equilibrium()`).
    - `devices`: local devices to shard each chunk over with `shard_map` (default
      all). With `jax.distributed.initialize`, chunks are shared between processes
      (chunk `c` on process `c % P`) and the results gathered on every process.
    - `keep_ne_error`: also return every trajectory's NE error over time.
    - `progress`: show a tqdm progress bar.

    **Returns:** a `MonteCarloResult`; `.summary()` gives quantiles, the worst $w(0)$
    and graph, and the fraction converged. A failing trajectory (diverged, step
    budget exhausted) is reported in `result`, never dropped.
    """
    start = time.perf_counter()
    if not isinstance(game, Game):
        raise ValueError(f"`game` must be a `nejax.Game`, got {type(game).__name__}.")
    if not isinstance(agents, Agents):
        raise ValueError(f"`agents` must be a `nejax.Agents`, got {type(agents).__name__}.")
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {method!r}.")
    if int(num_saves) < 2:
        raise ValueError(f"`num_saves` must be at least 2, got {num_saves}.")
    if not float(t1) > 0:
        raise ValueError(f"`t1` must be positive, got {t1}.")
    if not float(tol) > 0:
        raise ValueError(f"`tol` must be positive, got {tol}.")
    dtype = jnp.result_type(float)
    agents_b = agents.broadcast(game.num_agents)
    w_shape = (game.num_agents, agents_b.exosystem_size)

    # The disturbance set.
    if isinstance(W, (Box, Ball)):
        if n is None:
            raise ValueError("`n` is required when `W` is a `Box` or a `Ball`.")
        if key is None:
            raise ValueError("`key` is required to sample `W`; pass `key=jax.random.key(0)`.")
        bounds = (W.low, W.high) if isinstance(W, Box) else (W.center,)
        for bound in bounds:
            try:
                ok = jnp.broadcast_shapes(bound.shape, w_shape) == w_shape
            except ValueError:
                ok = False
            if not ok:
                raise ValueError(
                    f"`W` has shape {bound.shape}, which does not broadcast to the "
                    f"exosystem-state shape {w_shape} (N, q)."
                )
        explicit = None
    else:
        explicit = np.asarray(W, dtype)
        if explicit.ndim != 3 or explicit.shape[1:] != w_shape:
            raise ValueError(
                f"`W` as an array must have shape (n, N, q) = (n, {w_shape[0]}, "
                f"{w_shape[1]}), got {explicit.shape}."
            )
        if n is None:
            n = explicit.shape[0]
        if int(n) != explicit.shape[0]:
            raise ValueError(f"`n`={n} but `W` holds {explicit.shape[0]} disturbances.")
        if not np.all(np.isfinite(explicit)):
            raise ValueError("`W` holds NaN or inf; initial exosystem states must be finite.")
    n = int(n)
    if n < 1:
        raise ValueError(f"`n` must be positive, got {n}.")
    key_data = _key_data(key)

    # The graphs.
    graph_key = None
    if graphs is None:
        mode, rep_graph = "none", None
    elif isinstance(graphs, RandomGraphs):
        if key is None:
            raise ValueError("`key` is required with `RandomGraphs`.")
        mode = "random"
        graph_key = np.concatenate(
            [np.asarray(jax.random.fold_in(key_data, 1)), [game.num_agents]]
        ).astype(np.uint32)
        rep_graph = Graph.ring(game.num_agents)
    elif isinstance(graphs, Graph):
        if graphs.num_nodes != game.num_agents:
            raise ValueError(
                f"`graphs` has {graphs.num_nodes} nodes but the game has "
                f"{game.num_agents} agents."
            )
        if graphs.adjacency.ndim == 2:
            mode, rep_graph = "fixed", graphs
        elif graphs.adjacency.ndim == 3:
            for g in range(graphs.adjacency.shape[0]):
                if not is_connected(Graph(np.asarray(graphs.adjacency[g]))):
                    raise ValueError(
                        f"`graphs[{g}]` is disconnected; partial information needs "
                        "connected graphs."
                    )
            mode = "stacked"
            rep_graph = Graph(np.asarray(graphs.adjacency[0]))
        else:
            raise ValueError("`graphs` must be one graph or a stacked batch (`Graph.stack`).")
    else:
        raise ValueError(
            "`graphs` must be None, a `Graph`, a stacked `Graph` or `RandomGraphs`, got "
            f"{type(graphs).__name__}."
        )

    rep_loop = ClosedLoop(game, agents, rep_graph)
    template = rep_loop.initial_state(x0, v0=v0, xi0=xi0, estimates0=estimates0)
    x_star = equilibrium_or_given(game, x_star, dtype)
    solver = diffrax.Tsit5() if solver is None else solver
    state_size = int(ravel_pytree(template)[0].shape[0])
    method = _resolve_method(method, rep_loop, template, solver, state_size, max_linear_size)

    num_dev = num_local_devices(devices)
    if chunk_size is None:
        largest = 16384 if method == "linear" else 4096
        chunk_size = -(-n // -(-n // largest))  # equal chunks of at most `largest`
    if isinstance(chunk_size, bool) or int(chunk_size) < 1:
        raise ValueError(f"`chunk_size` must be a positive integer, got {chunk_size}.")
    chunk_size = -(-int(chunk_size) // num_dev) * num_dev
    num_chunks = -(-n // chunk_size)
    proc, nproc = process_layout()
    if num_chunks < nproc:
        raise ValueError(
            f"{nproc} processes but only {num_chunks} chunk(s); lower `chunk_size` to at "
            f"most {max(1, n // nproc)}."
        )

    ts = jnp.linspace(0.0, float(t1), int(num_saves), dtype=dtype)
    problem = _Problem(
        game=game,
        agents=agents,
        graph=graphs if mode in ("fixed", "stacked") else None,
        graph_mode=mode,
        edge_probability=graphs.edge_probability if mode == "random" else 0.0,
        graph_key=None if graph_key is None else jnp.asarray(graph_key),
        template=template,
        x_star=game.to_flat(x_star),
        ts=ts,
        tol=jnp.asarray(tol, dtype),
        method=method,
        solver=solver,
        rtol=float(rtol),
        atol=float(atol),
        max_steps=int(max_steps),
        num_devices=num_dev,
        divergence_bound=None
        if divergence_bound is None
        else jnp.asarray(float(divergence_bound), dtype),
        check_domain=method != "linear" or _has_domain(game, x_star, template),
    )

    all_idx = np.arange(n)
    if explicit is None:
        w_all = np.asarray(
            _sample_w(W, jnp.asarray(jax.random.fold_in(key_data, 0)), n, w_shape)
        )
    else:
        w_all = explicit

    ckpt = None
    if checkpoint is not None:
        fingerprint = _fingerprint(
            problem, w_all, n=n, chunk_size=chunk_size, num_devices=num_dev,
            keep_ne_error=bool(keep_ne_error),
        )
        ckpt = _Checkpoint(Path(checkpoint), fingerprint)

    maps = _linear_maps_jit(problem) if method == "linear" and mode in ("none", "fixed") else None
    local: dict[int, dict[str, np.ndarray]] = {}
    mine = owned_chunks(num_chunks)
    from tqdm.auto import tqdm

    bar = tqdm(total=n, unit="traj", disable=not progress or proc != 0, desc=f"montecarlo ({method})")
    try:
        for c in mine:
            lo, hi = c * chunk_size, min(n, (c + 1) * chunk_size)
            loaded = ckpt.load(c) if ckpt is not None else None
            if loaded is None:
                loaded = _chunk(problem, all_idx, w_all, lo, hi, chunk_size, maps)
                if not keep_ne_error:
                    del loaded["ne_error"]
                if ckpt is not None:
                    ckpt.save(c, loaded)
            local[c] = loaded
            bar.update(hi - lo)
    finally:
        bar.close()
    chunks = gather_chunks(local, num_chunks)
    return _assemble(
        problem, chunks, num_chunks, n, chunk_size, w_all, graphs, graph_key,
        time.perf_counter() - start,
    )


def _chunk(problem, all_idx, w_all, lo, hi, chunk_size, maps):
    idx = np.arange(lo, lo + chunk_size)
    valid = idx < hi
    idx = np.minimum(idx, hi - 1)
    args = (jnp.asarray(idx), jnp.asarray(w_all[idx]), jnp.asarray(valid), maps)
    per, per_chunk = _run_chunk(problem, *args)
    failed = (np.asarray(per["result"]) != _SUCCESS) | (np.asarray(per["outcome"]) != 0)
    if problem.method == "batched" and bool(np.any(failed)):
        # One shared step size: a single bad trajectory fails the whole solve. Rerun
        # the chunk trajectory by trajectory so that only the bad ones are reported.
        per, per_chunk = _run_chunk(dataclasses.replace(problem, method="vmap"), *args)
    out = {k: np.asarray(v) for k, v in per.items()}
    out.update({"chunk_" + k: np.asarray(v) for k, v in per_chunk.items()})
    return out


def _assemble(problem, chunks, num_chunks, n, chunk_size, w_all, graphs, graph_key, wall):
    per_names = [k for k in chunks[0] if not k.startswith("chunk_")]
    per = {}
    for name in per_names:
        parts = []
        for c in range(num_chunks):
            lo, hi = c * chunk_size, min(n, (c + 1) * chunk_size)
            parts.append(chunks[c][name][: hi - lo])
        per[name] = np.concatenate(parts)
    env_min = np.min(np.stack([chunks[c]["chunk_env_min"] for c in range(num_chunks)]), axis=0)
    env_max = np.max(np.stack([chunks[c]["chunk_env_max"] for c in range(num_chunks)]), axis=0)
    logsum = np.zeros_like(env_min)
    count = np.zeros_like(env_min)
    for c in range(num_chunks):
        logsum = logsum + chunks[c]["chunk_env_logsum"]
        count = count + chunks[c]["chunk_env_count"]
    with np.errstate(invalid="ignore", divide="ignore"):
        geo = np.exp(logsum / count)
    keys = np.array([chunks[c]["chunk_worst_key"] for c in range(num_chunks)])
    worst_chunk = int(np.argmax(keys))
    return MonteCarloResult(
        w0=w_all,
        final_ne_error=per["final_ne_error"],
        settling_time=per["settling_time"],
        peak_ne_error=per["peak_ne_error"],
        final_consensus_error=per["final_consensus_error"],
        final_actions=per["final_actions"],
        result=per["result"],
        outcome=per["outcome"],
        lambda2=per["lambda2"],
        ts=np.asarray(problem.ts),
        envelope=np.stack([env_min, geo, env_max]),
        worst_ne_error=chunks[worst_chunk]["chunk_worst_curve"],
        ne_error=per.get("ne_error"),
        tol=float(problem.tol),
        method=problem.method,
        graphs=graphs,
        graph_key=graph_key,
        wall_time=float(wall),
    )


def _resolve_method(method, loop, template, solver, state_size, max_linear_size):
    implicit = isinstance(solver, diffrax.AbstractImplicitSolver)
    if method == "linear":
        if not is_affine(loop, template, key=jax.random.PRNGKey(1234)):
            raise ValueError(
                "`method='linear'` needs an affine closed loop (a quadratic game), but "
                "its Jacobian differs between two random states; use `method='auto'`."
            )
        return "linear"
    if method == "batched" and implicit:
        raise ValueError(
            "`method='batched'` with an implicit solver would build one Jacobian for "
            "the whole batch; use `method='vmap'` (or an explicit solver)."
        )
    if method != "auto":
        return method
    if state_size <= max_linear_size and is_affine(loop, template, key=jax.random.PRNGKey(1234)):
        return "linear"
    return "vmap" if implicit else "batched"


def _key_data(key) -> Array:
    if key is None:
        return jnp.zeros((2,), jnp.uint32)
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    if key.shape != (2,) or key.dtype != jnp.uint32:
        raise ValueError(
            "`key` must be a PRNG key (`jax.random.key(0)` or `jax.random.PRNGKey(0)`)."
        )
    return key


# ----------------------------------------------------------------------------------
# Checkpoints.


def _fingerprint(problem: _Problem, w_all, **extra) -> str:
    h = hashlib.sha256()
    dyn, static = eqx.partition(problem, eqx.is_array)
    for leaf in jax.tree_util.tree_leaves(dyn):
        a = np.asarray(leaf)
        h.update(str((a.shape, a.dtype)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(np.ascontiguousarray(w_all).tobytes())
    game = problem.game
    costs = game.costs if game.vectorised else game.costs[0]
    h.update(
        repr(
            (
                game.num_agents,
                game.action_sizes,
                getattr(costs, "__qualname__", repr(costs)),
                problem.agents.orders,
                problem.agents.internal_model,
                problem.graph_mode,
                problem.edge_probability,
                problem.method,
                type(problem.solver).__name__,
                problem.rtol,
                problem.atol,
                problem.max_steps,
                sorted(extra.items()),
            )
        ).encode()
    )
    return h.hexdigest()


class _Checkpoint:
    """A folder of finished chunks, `chunk_000000.npz`, ..., and `meta.json` with the
    run's fingerprint. Files are written to a temporary name and renamed, so a killed
    run leaves either a whole chunk or none."""

    def __init__(self, path: Path, fingerprint: str):
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        meta = path / "meta.json"
        if meta.exists():
            old = json.loads(meta.read_text()).get("fingerprint")
            if old != fingerprint:
                raise ValueError(
                    f"`checkpoint` folder {str(path)!r} holds chunks of a run with "
                    "different arguments; pass a new folder or delete this one."
                )
        else:
            _atomic_write(meta, json.dumps({"fingerprint": fingerprint}).encode())

    def _file(self, c: int) -> Path:
        return self.path / f"chunk_{c:06d}.npz"

    def load(self, c: int) -> Optional[dict]:
        f = self._file(c)
        if not f.exists():
            return None
        with np.load(f, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}

    def save(self, c: int, arrays: dict) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **arrays)
        _atomic_write(self._file(c), buf.getvalue())


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
