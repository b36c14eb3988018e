"""`nejax montecarlo SCENARIO -n N --out DIR`: a Monte-Carlo batch over $w(0)$ around a
scenario's nominal disturbance, written as `results.npz`, `summary.json` and plots."""

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


# The simulation's time unit of each scenario family (what `t1`, `summary.json` and
# `results.npz` hold); the plots relabel it as `nejax._experiments.plot.time_axis` says (OSNR in
# ms, like every figure of `nejax reproduce`).
TIME_UNITS = {"sensor": "s", "osnr": "100 µs"}


def plotted(result, scenario: str):
    """`result` with its times (`ts`, `settling_time`) in the figures' unit of
    `scenario` (`nejax._experiments.plot.time_axis`), and that unit."""
    import equinox as eqx

    from .._experiments.plot import time_axis

    unit, scale = time_axis(scenario)
    if scale == 1.0:
        return result, unit
    times = (np.asarray(result.ts) * scale, np.asarray(result.settling_time) * scale)
    return eqx.tree_at(lambda r: (r.ts, r.settling_time), result, times), unit


def disturbance_box(w0, spread: float):
    """The box $w_0 \\pm (\\mathrm{spread}\\,|w_0| + 0.1\\,\\mathrm{spread} \\max|w_0|)$
    around a nominal exosystem state (zero entries vary too)."""
    from .._games.sets import Box

    w0 = jnp.asarray(w0)
    half = spread * jnp.abs(w0) + 0.1 * spread * jnp.max(jnp.abs(w0))
    return Box(w0 - half, w0 + half)


def run_montecarlo(args: argparse.Namespace) -> int:
    """Run `nejax montecarlo` (arguments already checked by the parser); returns 0 when
    every trajectory converged, 1 otherwise (the results are written either way)."""
    from .._ensembles.montecarlo import montecarlo
    from .._experiments import scenarios as _scenarios

    scenario = _scenarios.get(args.scenario)
    t1 = scenario.t1 if args.t1 is None else args.t1
    num_saves = min(scenario.num_saves, 401) if args.num_saves is None else args.num_saves
    W = disturbance_box(scenario.w0, args.spread)
    agents = scenario.agents["internal_model"]
    x0, xi0, estimates0 = _initial_conditions(args.start, scenario, agents)
    print(
        f"{args.scenario}: {args.n} trajectories from the {args.start}; W = w0 +- "
        f"{args.spread:g} (|w0| + 0.1 max|w0|) around the scenario's w0 = "
        f"{np.round(np.asarray(scenario.w0), 4).tolist()}",
        flush=True,
    )
    result = montecarlo(
        scenario.game,
        agents,
        W,
        args.n,
        t1=t1,
        key=jax.random.PRNGKey(args.seed),
        graphs=scenario.graph,
        chunk_size=args.chunk_size,
        checkpoint=args.checkpoint,
        tol=args.tol,
        num_saves=num_saves,
        method=args.method,
        dt=args.dt,
        accuracy=args.accuracy,
        solver=scenario.solver,
        rtol=scenario.rtol,
        atol=scenario.atol,
        divergence_bound=scenario.divergence_bound,
        x0=x0,
        xi0=xi0,
        estimates0=estimates0,
        x_star=scenario.x_star,
        progress=not args.quiet,
    )
    out = Path(args.out)
    summary = result.save(out)
    time_unit = TIME_UNITS["osnr" if args.scenario.startswith("osnr") else "sensor"]
    shown, plot_unit = plotted(result, args.scenario)
    shown.save_plots(out, time_unit=plot_unit)
    meta = {
        "scenario": args.scenario,
        "n": args.n,
        "seed": args.seed,
        "spread": args.spread,
        "start": args.start,
        "t1": float(t1),
        "time_unit": time_unit,
        "plot_time_unit": plot_unit,
        "W": {"low": np.asarray(W.low).tolist(), "high": np.asarray(W.high).tolist()},
    }
    (out / "run.json").write_text(json.dumps(meta, indent=2))
    _print_summary(args.scenario, result.method, summary, out, time_unit, plot_unit)
    return 0 if summary["fraction_converged"] == 1.0 else 1


def _initial_conditions(start: str, scenario, agents) -> tuple:
    """`(x0, xi0, estimates0)` of `--start`: the scenario's own, or at rest at the NE
    with a zero disturbance estimate."""
    if start != "equilibrium":
        return scenario.x0, scenario.xi0, scenario.estimates0
    from .._loop.closed_loop import ClosedLoop

    # At rest at the NE with a zero disturbance estimate: the NE error is then the
    # disturbance's doing alone, so every output depends on w(0).
    loop = ClosedLoop(scenario.game, agents, scenario.graph)
    state = loop.equilibrium(scenario.x_star)
    x0, xi0, estimates0 = scenario.x_star, state.observer, state.estimates
    if estimates0 is not None:
        estimates0 = estimates0.reshape((-1,) + scenario.game.profile_shape)
    return x0, xi0, estimates0


def _print_summary(name: str, method: str, summary: dict, out: Path, time_unit, plot_unit) -> None:
    """The batch's outcome in a line, its remarks, and the plots' time unit."""
    print(
        f"{name}: {summary['num_trajectories']} trajectories ({method}), "
        f"{100 * summary['fraction_converged']:.1f}% converged below {summary['tol']:g}, "
        f"{summary['num_failed']} failed; worst final NE error "
        f"{summary['worst']['final_ne_error']:.3e}; results in {out}/"
    )
    for remark in summary["remarks"]:
        print(f"note: {remark}")
    if plot_unit != time_unit:
        print(
            f"note: times (t1, settling times, the notes above) are in units of "
            f"{time_unit}; the plots show them in {plot_unit}."
        )
