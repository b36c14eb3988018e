"""`nejax tune SCENARIO --steps N --out DIR`: tune a scenario's gains from its defaults."""

import argparse
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np


# Tuning horizons: long enough to cover the transient the gains shape, short enough
# that a step costs little (the scenarios' own horizons show the tail as well).
TUNE_HORIZONS = {
    "sensor_velocity_full": 6.0,
    "sensor_velocity_partial": 20.0,
    "sensor_force_full": 10.0,
    "sensor_force_partial": 20.0,
    "osnr_full": 2.0,
    "osnr_partial": 10.0,
}


def tuning_problem(name: str, *, t1=None, spread: float = 0.2) -> dict:
    """`nejax.tune` keywords for scenario `name`, starting from its hand-picked gains.

    The disturbance set is the box $w(0) \\pm (\\text{spread}\\,|w(0)| +
    \\text{spread}/2 \\max|w(0)|)$ around the scenario's $w(0)$; the observers start
    with a zero disturbance estimate (`xi0="zero_estimate"`), as the scenarios do.
    """
    import nejax as nx

    if name not in TUNE_HORIZONS:
        raise ValueError(
            f"Unknown scenario {name!r} for `nejax tune`; choose one of "
            f"{', '.join(TUNE_HORIZONS)}."
        )
    sc = nx.scenarios.get(name)
    w0 = jnp.asarray(sc.w0)
    half = spread * jnp.abs(w0) + 0.5 * spread * jnp.max(jnp.abs(w0))
    return dict(
        scenario=sc,
        game=sc.game,
        agents=sc.agents["internal_model"],
        W=nx.Box(w0 - half, w0 + half),
        t1=float(TUNE_HORIZONS[name] if t1 is None else t1),
        graphs=sc.graph,
        x0=sc.x0,
        xi0="zero_estimate",
        estimates0=sc.estimates0,
        x_star=sc.x_star,
        solver=sc.solver,
        # The OSNR cost is NaN outside its domain: a small first step keeps diffrax's
        # initial-step probe inside it (see `nejax.tune`).
        dt0=1e-3 if name.startswith("osnr") else None,
        num_saves=201,
    )


def run_tune(args: argparse.Namespace) -> int:
    """Tune, print the validation losses, and write `tune.json` and `tune.png`."""
    plt = _agg_pyplot()
    import optax

    import nejax as nx

    problem = tuning_problem(args.scenario, t1=args.t1)
    sc = problem.pop("scenario")
    result = nx.tune(
        steps=args.steps,
        key=jax.random.PRNGKey(args.seed),
        optimizer=optax.adam(args.lr),
        batch_size=args.batch_size,
        validation_size=args.validation_size,
        progress=not args.quiet,
        **problem,
    )
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ts, before, after = _held_out_errors(args, problem, sc, result)
    _plot_tune(plt, args, result, ts, before, after, out / "tune.png")
    report = _tune_report(args, problem, result)
    (out / "tune.json").write_text(json.dumps(report, indent=2))
    print(
        f"{args.scenario} ({result.loss_kind} loss): validation ISE "
        f"{report['validation_before']:.5g} -> "
        f"{report['validation_after']:.5g} ({100 * report['improvement']:.1f} % lower) "
        f"after {args.steps} steps; wrote {out / 'tune.json'} and {out / 'tune.png'}"
    )
    return 0 if report["skipped_steps"] < int(args.steps) else 1


def _agg_pyplot():
    """`matplotlib.pyplot` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _held_out_errors(args, problem: dict, sc, result):
    """`(ts, before, after)`: the NE errors of held-out trajectories (fresh key) with
    the hand-picked and the tuned agents, over the scenario's horizon."""
    import nejax as nx

    from .._games.sets import sample_w

    w_test = sample_w(
        problem["W"], jax.random.PRNGKey(int(args.seed) + 12345), 4, problem["W"].low.shape
    )

    def trajectories(agents):
        def one(w0):
            sol = nx.simulate(
                sc.game,
                agents,
                t1=problem["t1"],
                graph=sc.graph,
                x0=sc.x0,
                xi0="zero_estimate",
                estimates0=sc.estimates0,
                w0=w0,
                x_star=sc.x_star,
                solver=sc.solver,
                dt0=problem["dt0"],
                num_saves=401,
                rtol=1e-6,
                atol=1e-6,
                throw=False,
            )
            return sol.ts, sol.ne_error

        # `simulate` compiles once; the tuned agents reuse it.
        return jax.vmap(one)(w_test)

    ts, before = trajectories(result.initial_agents)
    _, after = trajectories(result.agents)
    return ts, before, after


def _plot_tune(plt, args, result, ts, before, after, path: pathlib.Path) -> None:
    """`tune.png`: the training loss, and the held-out NE errors before and after."""
    import matplotlib.ticker

    from .._experiments.plot import time_axis

    # Times in the figures' unit (OSNR: ms, from the simulation's 100 µs), as in
    # `nejax reproduce` and `nejax montecarlo`.
    unit, scale = time_axis(args.scenario)
    osnr = args.scenario.startswith("osnr")
    error_unit = "mW" if osnr else "m"
    ise_unit = r"mW$^2$ $\times$ 100 µs" if osnr else r"m$^2$ s"
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
    ax0.plot(np.asarray(result.loss_history))
    ax0.set(
        xlabel="optimiser step",
        ylabel=f"training loss (ISE, {result.loss_kind}; {ise_unit})",
        title=f"{args.scenario}: loss",
    )
    ax0.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    for k in range(before.shape[0]):
        ax1.semilogy(
            ts[k] * scale, before[k], "C0", alpha=0.7, label="hand-picked" if k == 0 else None
        )
        ax1.semilogy(
            ts[k] * scale, after[k], "C1", alpha=0.7, label="tuned" if k == 0 else None
        )
    ax1.set(
        xlabel=f"time $t$ ({unit})",
        ylabel=rf"NE error $\|x(t) - x^*\|$ ({error_unit})",
        title=f"{before.shape[0]} held-out disturbances",
    )
    ax1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _tune_report(args, problem: dict, result) -> dict:
    """What `tune.json` holds: the run's settings, losses and tuned parameters."""
    import nejax as nx

    report = {
        "scenario": args.scenario,
        "steps": int(args.steps),
        "learning_rate": args.lr,
        "batch_size": args.batch_size,
        "t1": problem["t1"],
        "loss": "ise",
        "loss_kind": result.loss_kind,
        "objective": result.objective,
        "validation_before": float(result.validation_before),
        "validation_after": float(result.validation_after),
        "improvement": float(result.improvement),
        "validation_failures_after": int(result.validation_failures_after),
        "skipped_steps": int(np.sum(np.asarray(result.skipped))),
        "failed_solves": int(np.sum(np.asarray(result.failures))),
        "loss_history": np.asarray(result.loss_history).tolist(),
        "wall_time_s": result.wall_time,
    }
    params = result.parameters
    if params.observer is not None:
        report["observer_poles_before"] = np.asarray(
            nx.observer_poles(result.initial_parameters)
        ).tolist()
        report["observer_poles_after"] = np.asarray(nx.observer_poles(params)).tolist()
    if params.prediction is not None:
        report["coefficients_before"] = np.asarray(
            result.initial_agents.coefficients
        ).tolist()
        report["coefficients_after"] = np.asarray(result.agents.coefficients).tolist()
    return report
