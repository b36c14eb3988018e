"""What `montecarlo` returns: per-trajectory results, their summary, plots and files."""

from collections.abc import Sequence
import json
import os
from pathlib import Path
from typing import Any, Optional, Union

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.axes import log_limits
from .._games.graph import Graph
from .._games.network import GraphSchedule, LinkFailures
from .._games.sets import RandomGraphs
from .._loop.solution import OUTCOME_NAMES, OUTCOME_SUCCESSFUL, status_name


_SUCCESS = int(diffrax.RESULTS.successful._value)



class MonteCarloSummary(eqx.Module):
    """Summary statistics of a `MonteCarloResult` (plain Python numbers).

    - `num_trajectories`, `fraction_converged` (solver succeeded and settled),
      `num_failed` (solver status not successful), `status_counts`.
    - `quantiles`: for `final_ne_error`, `settling_time`, `peak_ne_error`,
      `final_consensus_error`: the values at `quantile_levels` (NaN counted as $+\\infty$).
    - `worst`: the trajectory with the largest final NE error: its `index`, `w0`,
      `final_ne_error`, `settling_time`, `status`, `lambda2` and `adjacency` (`None` in
      full information).
    - `remarks`: plain-language notes, e.g. that an output does not vary across the
      trajectories (its spread is below the save interval or `tol`) and which output
      varies most instead.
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
    remarks: tuple = ()

    def to_dict(self) -> dict:
        """The summary as a JSON-ready dict (what `MonteCarloResult.save` writes)."""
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
            "remarks": list(self.remarks),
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
    - `method`: the integration method used (`"linear"`, `"vmap"`, `"batched"`, or
      `"sde"` for a noisy run); `tol`; `graphs`: the graph spec; `wall_time`: seconds
      spent.
    - `noise_statistics`: with `noise`, a `nejax.NoiseStatistics` (mean-square NE
      error over time with its standard error, stationary RMS); else `None`.
    - `step`: the step rule of an ODE run: `{"rtol", "atol"}` (adaptive, with
      `"accuracy"` and the pilot's `"measured_error"` when the tolerance was chosen
      for `accuracy=`) or `{"dt"}` (fixed); `None` for the linear path and SDEs.
    - `messages`: with `communication=`, the broadcasts each agent of each trajectory
      sent, shape `(n, N)` (the one at $t_0$ included); else `None`.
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
    noise_statistics: Optional[Any] = None  # a `NoiseStatistics` for a noisy run
    step: Optional[dict] = eqx.field(static=True, default=None)  # the step rule used
    messages: Optional[np.ndarray] = None

    @property
    def num_trajectories(self) -> int:
        """How many trajectories the run holds."""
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
        """Quantiles of the per-trajectory outputs at `quantile_levels`, the worst
        trajectory, the fraction converged, the status counts and `remarks`."""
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
            remarks=tuple(self.remarks()),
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

    def resolution(self) -> tuple[float, str]:
        """The smallest difference in the NE error this run resolves, and where it
        comes from: the solver's tolerance, `atol + rtol * max|x(t1)|`, for an adaptive
        ODE run; round-off otherwise (the exact linear path, fixed steps, SDEs)."""
        finite = self.final_actions[np.isfinite(self.final_actions)]
        scale = float(np.max(np.abs(finite))) if finite.size else 1.0
        step = self.step or {}
        if "rtol" in step and "atol" in step:
            rtol, atol = float(step["rtol"]), float(step["atol"])
            value = atol + rtol * scale
            return value, (
                f"the solver tolerance (atol + rtol max|x(t1)| = {atol:g} + {rtol:g} x "
                f"{scale:.3g} = {value:.2g})"
            )
        value = 1e3 * np.finfo(float).eps * max(1.0, scale)
        return value, f"round-off (1000 eps max(1, max|x(t1)|) = {value:.2g})"

    def remarks(self) -> list[str]:
        """Notes on what does and does not vary across the trajectories. A spread
        below what the run resolves (`resolution`: the solver tolerance, or the save
        interval for settling times) is said to be so, not reported as a finding."""
        notes = []
        dt = float(self.ts[1] - self.ts[0]) if self.ts.shape[0] > 1 else 0.0
        resolution, source = self.resolution()
        settled = self.settling_time[np.isfinite(self.settling_time)]
        if settled.size > 1 and np.ptp(settled) <= dt:
            notes.append(
                f"Every trajectory that settled below {self.tol:g} did so at "
                f"t = {settled.min():g} (to the save interval {dt:g}): the disturbance "
                "w(0) does not change the settling time at this resolution; it is set by "
                "the initial condition and the slowest closed-loop mode."
            )
        if settled.size == 0:
            notes.append(f"No trajectory settled below {self.tol:g} by t1 = {self.ts[-1]:g}.")
        spreads = {}
        for name in ("final_ne_error", "peak_ne_error", "settling_time"):
            v = getattr(self, name)
            v = v[np.isfinite(v)]
            floor = dt if name == "settling_time" else resolution
            if v.size > 1 and np.max(np.abs(v)) > 0 and np.ptp(v) > floor:
                spreads[name] = float(np.ptp(v) / np.max(np.abs(v)))
        final = self.final_ne_error[np.isfinite(self.final_ne_error)]
        if final.size > 1 and np.ptp(final) <= resolution:
            notes.append(
                f"The final NE error varies by {np.ptp(final):.3g} across the "
                f"trajectories, below {source}: not resolved by this run, so not an "
                "effect of w(0)."
            )
        elif final.size > 1 and np.ptp(final) <= self.tol:
            notes.append(
                f"The final NE error varies by {np.ptp(final):.3g} < tol = {self.tol:g} "
                "across the trajectories."
            )
        if notes and spreads:
            name = max(spreads, key=spreads.get)
            notes.append(
                f"The output that varies most with w(0) is {name}, by "
                f"{100 * spreads[name]:.3g} % of its largest value."
            )
        elif notes:
            notes.append(
                "No output varies with w(0) beyond what the run resolves (the save "
                f"interval {dt:g} for settling times; for the NE errors {source})."
            )
        return notes

    def save(self, out_dir: Union[str, os.PathLike]) -> dict:
        """Write `results.npz` (every per-trajectory array, and the noise statistics of
        a noisy run) and `summary.json` to `out_dir`; returns the summary as a dict."""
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
        noise = self.noise_statistics
        if noise is not None:
            arrays.update(
                noise_mean_square=noise.mean_square,
                noise_mean_square_stderr=noise.mean_square_stderr,
                stationary_mean_square=noise.stationary_mean_square_per_trajectory,
            )
        np.savez(out / "results.npz", **arrays)
        summary = self.summary().to_dict()
        summary["wall_time_s"] = self.wall_time
        if self.step is not None:
            summary["step"] = self.step
        if noise is not None:
            summary["noise"] = {
                "burn_in": noise.burn_in,
                "stationary_mean_square": noise.stationary_mean_square,
                "stationary_mean_square_stderr": noise.stationary_mean_square_stderr,
                "stationary_rms": noise.stationary_rms,
                "stationary_rms_stderr": noise.stationary_rms_stderr,
            }
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        return summary

    # Plots (matplotlib, imported lazily).

    def plot_settling_histogram(self, ax=None, *, time_unit: str = ""):
        """Histogram of the finite settling times; the count that never settled is in
        the title, and a settling time that does not vary is said so on the plot."""
        ax = _axes(ax)
        unit = f" ({time_unit})" if time_unit else ""
        finite = np.isfinite(self.settling_time)
        times = self.settling_time[finite]
        dt = float(self.ts[1] - self.ts[0]) if self.ts.shape[0] > 1 else 0.0
        bins = min(50, max(5, int(finite.sum() ** 0.5)))
        if times.size and dt > 0 and np.ptp(times) / dt < 50:
            # Settling times lie on the save grid: one bin per save time.
            bins = np.arange(times.min() - dt / 2, times.max() + dt, dt)
        ax.hist(times, bins=bins, color="#0072B2")
        ax.set_xlabel(f"settling time $t_s${unit}")
        ax.set_ylabel("trajectories")
        ax.set_title(
            f"Settling below {self.tol:g}: {finite.sum()} of {finite.size} trajectories"
            f" ({finite.size - finite.sum()} never)",
            fontsize=10,
        )
        if times.size > 1 and np.ptp(times) <= dt:
            ax.text(
                0.5, 0.6,
                f"all at $t_s$ = {times.min():g} {time_unit}\n(to the save interval {dt:g}):\n"
                "w(0) does not change it",
                transform=ax.transAxes, ha="center", fontsize=9,
                bbox=dict(facecolor="white", edgecolor="0.6"),
            )
        return ax

    def plot_settling_vs_lambda2(self, ax=None, *, time_unit: str = ""):
        """Settling time against $\\lambda_2(L)$ of each trajectory's graph."""
        ax = _axes(ax)
        unit = f" ({time_unit})" if time_unit else ""
        finite = np.isfinite(self.settling_time)
        ax.scatter(self.lambda2[finite], self.settling_time[finite], s=6, label="settled",
                   color="#0072B2")
        if (~finite).any():
            top = np.nanmax(self.settling_time[finite]) if finite.any() else 1.0
            ax.scatter(
                self.lambda2[~finite],
                np.full((~finite).sum(), top),
                s=10,
                marker="x",
                color="#D55E00",
                label="never settled",
            )
            ax.legend()
        ax.set_xlabel(r"algebraic connectivity $\lambda_2(L)$")
        ax.set_ylabel(f"settling time $t_s${unit}")
        ax.set_title("Settling time against the graph's connectivity", fontsize=10)
        return ax

    def plot_envelope(self, ax=None, *, time_unit: str = ""):
        """Minimum, geometric mean and maximum NE error over the batch, against time,
        with the worst trajectory; the log axis spans the data (`nejax._core.axes.log_limits`:
        an error of exactly 0, as at the start from the NE, does not stretch it)."""
        ax = _axes(ax)
        unit = f" ({time_unit})" if time_unit else ""
        lo, mid, hi = self.envelope
        tiny = np.finfo(float).tiny
        ax.fill_between(self.ts, np.maximum(lo, tiny), np.maximum(hi, tiny), alpha=0.3,
                        color="#56B4E9", label="min-max")
        ax.plot(self.ts, np.maximum(mid, tiny), color="#0072B2", label="geometric mean")
        ax.plot(self.ts, np.maximum(self.worst_ne_error, tiny), "--", color="#D55E00",
                label="worst trajectory")
        ax.axhline(self.tol, color="k", lw=0.8, ls=":", label="tol")
        ax.set_yscale("log")

        # From the data, not from the clipping floor: a batch that starts at the NE
        # has an error of exactly 0 at t = 0.
        limits = log_limits(lo, mid, hi, self.worst_ne_error, self.tol)
        if limits is not None:
            ax.set_ylim(*limits)
        ax.set_xlabel(f"time $t${unit}")
        ax.set_ylabel(r"NE error $\|x(t) - x^*\|$")
        ax.set_title(f"NE error over {self.num_trajectories} trajectories", fontsize=10)
        ax.legend()
        return ax

    def save_plots(self, out_dir: Union[str, os.PathLike], *, time_unit: str = "") -> list[Path]:
        """Write `settling_histogram.png`, `envelope.png` and (when graphs vary)
        `settling_vs_lambda2.png` to `out_dir`, with times labelled in `time_unit`."""
        from matplotlib.figure import Figure

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        plots = [("settling_histogram", self.plot_settling_histogram), ("envelope", self.plot_envelope)]
        if isinstance(self.graphs, RandomGraphs):
            plots.append(("settling_vs_lambda2", self.plot_settling_vs_lambda2))
        elif isinstance(self.graphs, Graph) and self.graphs.adjacency.ndim == 3:
            plots.append(("settling_vs_lambda2", self.plot_settling_vs_lambda2))
        paths = []
        for name, fn in plots:
            fig = Figure(figsize=(6, 4), layout="constrained")
            fn(fig.subplots(), time_unit=time_unit)
            path = out / f"{name}.png"
            fig.savefig(path, dpi=200)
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

def _graph_of(graphs, graph_key, i) -> Optional[Graph]:
    """Trajectory `i`'s graph, concretely (host side); the union of the links of a
    time-varying network."""
    if graphs is None:
        return None
    if isinstance(graphs, (GraphSchedule, LinkFailures)):
        return graphs.union()
    if isinstance(graphs, RandomGraphs):
        key = jax.random.fold_in(jnp.asarray(graph_key[:2], jnp.uint32), i)
        g = Graph.random(int(graph_key[2]), key=key, edge_probability=graphs.edge_probability)
        return Graph(np.asarray(g.adjacency))
    if graphs.adjacency.ndim == 3:
        return Graph(np.asarray(graphs.adjacency[i % graphs.adjacency.shape[0]]))
    return graphs
