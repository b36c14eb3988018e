"""Exact against simulated tuning, and robust (worst-case) against nominal tuning.

For each problem, `nx.tune`'s two training losses on the same gains, batch and options:

- **exact**: the ISE on $[0, t_1]$ as a quadratic form in $w(0)$ from a Lyapunov
  solve (`method="exact"`, what `method="auto"` picks for these quadratic games);
- **simulated**: the trapezoid ISE on the save times, differentiated through the
  diffrax solve (`method="simulated"`, Tsit5, rtol = atol = 1e-6, 201 saves,
  `RecursiveCheckpointAdjoint`).

Measured per problem and method: the compile time of one value-and-gradient (the
first call minus the median of the later ones), the time per tuning step (median and
minimum of `--repeats` calls of the compiled value-and-gradient on a batch of 16 w(0),
after `block_until_ready`; the exact and the simulated calls alternate, so both see
the same load, and the speed-up is the median of the paired ratios), and a `tune` run of `--steps` Adam steps whose **held-out loss is
simulated for both** (32 held-out w(0), another key): before -> after, and the run's
wall time (which includes the compilation of the held-out simulation).

Then robust tuning: `tune(objective="worst")` (exact inner maximum) against the
nominal `tune(objective="mean")` (exact) with the same steps, and the exact worst-case
ISE over W (`nx.worst_case`) of the starting, the nominal and the robust gains, with
the expected ISE over W (`QuadraticLoss.expectation`) of each.

Problems: the four sensor-network scenarios (`nx.scenarios.get`, internal-model
agents, W the box around the scenario's w(0) of `nejax tune`, its horizon; see
`nejax/_cli/tune_cli.py::tuning_problem`) and random heterogeneous quadratic games of
N = 10 and N = 30 scalar agents (orders 1 and 2 alternating, a constant disturbance
each, full information, W = [0.3, 0.7]^N, t1 = 10); and, with `--problems
two_agent`, the two-agent case `tests/test_tune.py` builds so that the mean and the
worst case want different gains.

    python benchmarks/tune_exact.py --out benchmarks/tune_exact.json
    python benchmarks/tune_exact.py --problems two_agent --out benchmarks/tune_exact_two_agent.json
    python benchmarks/tune_exact.py --table benchmarks/tune_exact.json benchmarks/tune_exact_two_agent.json

The load average is recorded before and after each problem.
"""

import argparse
import json
import os
import platform
import time
import warnings

import jax


jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import nejax as nx  # noqa: E402
from nejax import _tune_compiled as _tune  # noqa: E402
from nejax._analysis.exact import _horizon, initial_conditions  # noqa: E402
from nejax._cli.tune_cli import tuning_problem  # noqa: E402
from nejax._games.sets import sample_w  # noqa: E402
from nejax._tuning.tune_data import _draw_graphs  # noqa: E402


SENSORS = (
    "sensor_velocity_full",
    "sensor_velocity_partial",
    "sensor_force_full",
    "sensor_force_partial",
)
BATCH = 16
VALIDATION = 32


def random_problem(n: int, seed: int = 0) -> dict:
    """A strongly monotone quadratic game $F(x) = Q x + r$ of `n` scalar agents."""
    rng = np.random.default_rng(seed)
    while True:
        Q = 2.0 * np.eye(n) + rng.normal(size=(n, n)) / np.sqrt(n)
        if np.linalg.eigvalsh(0.5 * (Q + Q.T)).min() > 0.2:
            break
    r = rng.normal(size=n)
    Qj, rj = jnp.asarray(Q), jnp.asarray(r)

    def cost(i, x):
        xi = x[i, 0]
        return xi * (Qj[i] @ x[:, 0]) - 0.5 * Qj[i, i] * xi**2 + rj[i] * xi

    game = nx.Game(cost, num_agents=n, dim=1)
    orders = [1 + (i % 2) for i in range(n)]
    agents = nx.Agents(
        order=orders,
        coefficients=[[] if o == 1 else [1.0] for o in orders],
        disturbance=nx.disturbance.constant(1),
        observer_poles=[-1.0],
    )
    x_star = jnp.asarray(-np.linalg.solve(Q, r))[:, None]
    return dict(
        game=game,
        agents=agents,
        W=nx.Box(0.3, 0.7),
        t1=10.0,
        graphs=None,
        x0=jnp.asarray(rng.normal(size=(n, 1))),
        xi0="zero_estimate",
        estimates0=None,
        x_star=x_star,
        solver=None,
        dt0=None,
        num_saves=201,
    )


def two_agent_problem() -> dict:
    """The case `tests/test_tune.py` builds so that the mean and the worst case want
    different gains: observers started at xi(0) = 0, so rho(0) = w(0) - K x(0), and
    x(0) = (2, -2) far from x*."""
    a = jnp.array([1.0, -0.5])

    def cost(i, x):
        other = jnp.sum(x[:, 0]) - x[i, 0]
        return 0.5 * x[i, 0] ** 2 + x[i, 0] * (0.25 * other - a[i])

    game = nx.Game(cost, num_agents=2, dim=1)
    return dict(
        game=game,
        agents=nx.Agents(disturbance=nx.disturbance.constant(1), observer_poles=[-0.3]),
        W=nx.Box(jnp.array([[-1.0], [0.5]]), jnp.array([[1.0], [1.5]])),
        t1=6.0,
        graphs=None,
        x0=jnp.array([[2.0], [-2.0]]),
        xi0=None,
        estimates0=None,
        x_star=jnp.linalg.solve(jnp.array([[1.0, 0.25], [0.25, 1.0]]), a)[:, None],
        solver=None,
        dt0=None,
        num_saves=201,
    )


def problems(names):
    for name in names:
        if name == "two_agent":
            yield name, two_agent_problem()
        elif name.startswith("random"):
            yield name, random_problem(int(name.split("_")[1]))
        else:
            problem = tuning_problem(name)
            problem.pop("scenario")
            yield name, problem


def _first_call(fn) -> float:
    start = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - start


def step_function(p: dict, method: str):
    """The compiled value-and-gradient `tune` calls at each step, on 16 w(0)."""
    game = p["game"]
    agents = p["agents"].broadcast(game.num_agents)
    params = nx.gain_parameters(agents)
    shape = (game.num_agents, agents.exosystem_size)
    w0s = sample_w(p["W"], jax.random.PRNGKey(7), BATCH, shape)
    graphs = _draw_graphs(p["graphs"], None, game.num_agents)
    if method == "exact":
        initial = initial_conditions(
            game, agents, graphs is not None, p["x0"], None, p["xi0"], p["estimates0"]
        )

        def call():
            return _tune._exact_loss_and_grad(
                params, agents, game, graphs, initial, _horizon(p["t1"]),
                jnp.asarray(False), "mean", None, w0s, None, None,
            )

        return call
    options = _tune._options(
        p["t1"], p["x0"], None, p["xi0"], p["estimates0"], p["num_saves"],
        p["solver"], 1e-6, 1e-6, p["dt0"], 20_000, None, p["x_star"], None,
    )
    ones = jnp.ones(BATCH)

    def call():
        return _tune._loss_and_grad(
            params, agents, game, w0s, ones, graphs, nx.integral_squared_error, options
        )

    return call


def step_timings(p: dict, repeats: int) -> dict:
    """Compile time (first call minus the median) and per-step times of both methods,
    the calls alternated so that both see the same machine load."""
    calls = {m: step_function(p, m) for m in ("exact", "simulated")}
    first = {m: _first_call(f) for m, f in calls.items()}
    times = {m: [] for m in calls}
    for _ in range(repeats):
        for m, f in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(f())
            times[m].append(time.perf_counter() - start)
    out = {}
    for m, ts in times.items():
        median = float(np.median(ts))
        out[m] = dict(
            compile_s=max(first[m] - median, 0.0), step_s=median, step_min_s=min(ts)
        )
    ratios = np.asarray(times["simulated"]) / np.asarray(times["exact"])
    out["speedup_median_of_pairs"] = float(np.median(ratios))
    return out


def tune_run(p: dict, steps: int, lr: float, **kw):
    options = {k: p[k] for k in (
        "t1", "graphs", "x0", "xi0", "estimates0", "x_star", "solver", "dt0",
        "num_saves",
    )}
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = nx.tune(
            p["game"], p["agents"], p["W"], steps=steps, key=jax.random.PRNGKey(0),
            optimizer=optax.adam(lr), batch_size=BATCH, validation_size=VALIDATION,
            progress=False, **options, **kw,
        )
    wall = time.perf_counter() - start
    return result, wall, [str(w.message) for w in caught]


def exact_measures(p: dict, agents) -> dict:
    """The exact worst case and expectation of the ISE over W for these gains."""
    kw = dict(
        t1=p["t1"], x0=p["x0"], xi0=p["xi0"], estimates0=p["estimates0"],
    )
    worst = nx.worst_case(p["game"], agents, p["W"], graphs=p["graphs"], **kw)
    graph = p["graphs"]
    quad = nx.exact_loss(p["game"], agents, graph, **kw)
    return dict(
        worst=float(worst.value),
        worst_exact=bool(worst.exact),
        worst_method=worst.method,
        worst_bound=float(worst.bound),
        expected=float(quad.expectation(p["W"])),
    )


def run(names, steps: int, lr: float, repeats: int) -> dict:
    rows = []
    for name, p in problems(names):
        load_before = os.getloadavg()[0]
        row = dict(problem=name, load_before=load_before)
        timings = step_timings(p, repeats)
        row["speedup"] = timings["speedup_median_of_pairs"]
        for method in ("exact", "simulated"):
            timing = timings[method]
            result, wall, caught = tune_run(p, steps, lr, method=method)
            assert result.loss_kind == method
            row[method] = dict(
                **timing,
                tune_wall_s=wall,
                validation_before=float(result.validation_before),
                validation_after=float(result.validation_after),
                best_step=result.best_step,
                exact_gap=None if result.exact_gap is None else float(np.nanmax(result.exact_gap)),
                warnings=caught,
            )
            if method == "exact":
                nominal = result
            print(name, method, json.dumps(row[method]), flush=True)
        robust, wall, caught = tune_run(p, steps, lr, objective="worst")
        row["robust"] = dict(
            tune_wall_s=wall,
            inner=robust.inner,
            inner_exact=robust.inner_exact,
            start=exact_measures(p, robust.initial_agents),
            nominal=exact_measures(p, nominal.agents),
            robust=exact_measures(p, robust.agents),
            warnings=caught,
        )
        row["load_after"] = os.getloadavg()[0]
        print(name, "robust", json.dumps(row["robust"]), flush=True)
        rows.append(row)
    return dict(
        command="python benchmarks/tune_exact.py",
        steps=steps,
        learning_rate=lr,
        repeats=repeats,
        batch=BATCH,
        validation=VALIDATION,
        machine=f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}",
        jax=jax.__version__,
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        rows=rows,
    )


def table(data: dict) -> str:
    out = [
        f"{data['steps']} Adam steps (learning rate {data['learning_rate']}), batch "
        f"{data['batch']}, {data['validation']} held-out w(0); step time: median (min) "
        f"of {data['repeats']} calls, exact and simulated alternated; speed-up: median of "
        f"the {data['repeats']} paired ratios; {data['machine']}, jax {data['jax']}, "
        f"{data['date']}.",
        "",
        "| problem | load | exact: compile s | exact: step ms (min) | simulated: "
        "compile s | simulated: step ms (min) | speed-up | held-out ISE start "
        "| after exact tuning | after simulated tuning | exact vs simulated gap |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        e, s = r["exact"], r["simulated"]
        out.append(
            f"| {r['problem']} | {r['load_before']:.1f}-{r['load_after']:.1f} "
            f"| {e['compile_s']:.1f} | {1e3 * e['step_s']:.1f} ({1e3 * e['step_min_s']:.1f}) "
            f"| {s['compile_s']:.1f} | {1e3 * s['step_s']:.1f} ({1e3 * s['step_min_s']:.1f}) "
            f"| {r['speedup']:.1f}x "
            f"| {e['validation_before']:.5g} | {e['validation_after']:.5g} "
            f"| {s['validation_after']:.5g} | {e['exact_gap']:.1e} |"
        )
    out += [
        "",
        "| problem | worst-case ISE: start | after nominal | after robust | expected ISE: "
        "start | after nominal | after robust | worst case by |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        b = r["robust"]
        kind = b["robust"]["worst_method"] + (
            "" if b["robust"]["worst_exact"] else " (bound "
            + f"{b['robust']['worst_bound']:.4g})"
        )
        out.append(
            f"| {r['problem']} | {b['start']['worst']:.5g} | {b['nominal']['worst']:.5g} "
            f"| {b['robust']['worst']:.5g} | {b['start']['expected']:.5g} "
            f"| {b['nominal']['expected']:.5g} | {b['robust']['expected']:.5g} | {kind} |"
        )
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="*", default=list(SENSORS) + ["random_10", "random_30"])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--lr", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--out", default=None, help="write the measurements as JSON")
    parser.add_argument(
        "--table", nargs="*", default=None, help="print the tables of JSON files"
    )
    args = parser.parse_args()
    if args.table:
        for path in args.table:
            with open(path) as f:
                print(table(json.load(f)), end="\n\n")
        return
    data = run(args.problems, args.steps, args.lr, args.repeats)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(data, f, indent=2)
    print(table(data))


if __name__ == "__main__":
    main()
