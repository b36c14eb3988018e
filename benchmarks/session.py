"""A research session, timed phase by phase: cold (a fresh process, an empty cache
folder) and warm (a second process with the cache the first one filled), in units of
the first plain diffrax solve of a tiny ODE measured in the same run, with the number
of compilations per phase.

    python benchmarks/session.py [--repeats 3] [--games cournot sensor] [--json out.json]

Each game's session is what a researcher does in a notebook: the Nash equilibrium,
a first `simulate`, the same with another `w0`, the gradient-play baseline
(`internal_model=False`, same shapes), `certify`, a Monte-Carlo batch of 500
trajectories, a 15-step Adam `tune`, then the same again with one thing changed
(the value-only variations: gains, `t1`, tolerances, `x0`, `n`, a graph on the same
nodes, the learning rate, another `tune` horizon and step count). The first process
enables the cache with `nejax.enable_compilation_cache(folder)` and nothing else.

The games:

- `cournot`: a non-quadratic heterogeneous game of our own, 4 firms with log
  utilities on a ring, two first-order and two second-order agents, a sinusoidal
  disturbance (the session of the latency issue);
- `sensor`: the paper's sensor network, force-actuated robots over its graph
  (`sensor_force_partial`): quadratic, so Monte-Carlo takes the exact linear path
  and `tune` the exact loss.

The unit: `first_solve` is the first call (trace, compile, run) of a jitted
`diffrax.diffeqsolve` of dy/dt = -y (3 states, Tsit5, PID, 201 saves) in a fresh
process, the floor under any closed-loop solve (`benchmarks/compile_floor.py`).
"""

import argparse
import json
import os
from pathlib import Path
import statistics
import subprocess
import sys
import tempfile
import time


FLOOR = """
import time, json
start = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import diffrax, jax.numpy as jnp
imported = time.perf_counter() - start
t = time.perf_counter()
jax.jit(lambda y0: diffrax.diffeqsolve(
    diffrax.ODETerm(lambda t, y, args: -y), diffrax.Tsit5(), 0.0, 10.0, None, y0,
    saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, 10.0, 201)),
    stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8)).ys)(jnp.ones(3)).block_until_ready()
print(json.dumps(dict(import_jax_diffrax=imported, first_solve=time.perf_counter() - t)))
"""

PRELUDE = """
import json, sys, time
t_start = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np, optax
import nejax as nx
from nejax._core import program as _program
nx.enable_compilation_cache(sys.argv[1])
t_imported = time.perf_counter()
compiles = [0]
jax.monitoring.register_event_duration_secs_listener(
    lambda event, seconds, **kw: compiles.__setitem__(0, compiles[0] + 1)
    if event == "/jax/core/compile/backend_compile_duration" else None)
phases = []


def traces():
    return sum(s.traces for s in _program.statistics().values())


def phase(name, fn, varies=None):
    c0, t0, tr0 = compiles[0], time.perf_counter(), traces()
    out = fn()
    jax.block_until_ready([x for x in jax.tree_util.tree_leaves(out) if isinstance(x, jax.Array)])
    phases.append(dict(name=name, seconds=time.perf_counter() - t0,
                       compiles=compiles[0] - c0, traces=traces() - tr0, varies=varies))
    return out
"""

COURNOT = """
# A log-utility Cournot game: firm i earns x_i log(1 + a_i - sum x) ... made convex:
# J_i = c_i x_i^2 / 2 + x_i * sum(x) / 4 - b_i log(1 + x_i).
N = 4
c = jnp.array([1.0, 1.5, 2.0, 2.5]); b = jnp.array([1.0, 0.8, 1.2, 0.9])
def cost(i, x):
    return 0.5 * c[i] * x[i, 0] ** 2 + 0.25 * x[i, 0] * jnp.sum(x[:, 0]) - b[i] * jnp.log(1.0 + x[i, 0])
game = nx.Game(cost, num_agents=N)
graph = nx.Graph.ring(N)
other_graph = nx.Graph.complete(N)
exo = nx.disturbance.sinusoid(1.0)
def agents_with(poles, internal_model=True):
    return nx.Agents(order=[1, 1, 2, 2], b=[None, None, 1.0, 1.0], disturbance=exo,
                     observer_poles=poles, internal_model=internal_model)
agents = agents_with([-1.0, -2.0])
x0 = np.full((N, 1), 0.5)
w0 = np.tile([0.3, 0.0], (N, 1))
W = nx.Box(np.zeros((N, 2)), np.tile([0.4, 0.0], (N, 1)))
t1, t1_tune = 20.0, 10.0
"""

SENSOR = """
# Building the scenario solves its Nash equilibrium: that is the first phase here.
sc = phase("nash_equilibrium (the scenario)", lambda: nx.scenarios.get("sensor_force_partial"))
game, graph, N = sc.game, sc.graph, sc.game.num_agents
other_graph = nx.Graph.complete(N)
agents = sc.agents["internal_model"]
def agents_with(poles, internal_model=True):
    return nx.Agents(order=2, b=1.0, disturbance=nx.disturbance.constant(2),
                     observer_poles=poles, internal_model=internal_model)
agents = agents_with([-2.0, -2.0])
x0 = np.asarray(sc.x0)
w0 = np.asarray(sc.w0)
W = nx.Box(0.8 * w0, 1.2 * w0)
t1, t1_tune = 40.0, 20.0
"""

SESSION = """
key = jax.random.PRNGKey(0)
x_star = phase("nash_equilibrium", lambda: game.nash_equilibrium())
if phases[0]["name"] != "nash_equilibrium":  # the scenario's, measured already
    phases.pop()
sim = dict(t1=t1, graph=graph, x0=x0, x_star=x_star)
phase("simulate", lambda: nx.simulate(game, agents, w0=w0, **sim).ne_error)
phase("simulate, another w0", lambda: nx.simulate(game, agents, w0=0.5 * w0, **sim).ne_error, "simulate")
phase("simulate, gradient play", lambda: nx.simulate(game, agents_with([-1.0, -2.0] if N == 4 else [-2.0, -2.0], False), w0=w0, **sim).ne_error, "simulate")
phase("simulate, other gains", lambda: nx.simulate(game, agents_with([-3.0, -4.0]), w0=w0, **sim).ne_error, "simulate")
phase("simulate, other t1, rtol, x0", lambda: nx.simulate(game, agents, w0=w0, t1=1.5 * t1, graph=graph, x0=0.5 * x0, x_star=x_star, rtol=1e-7, atol=1e-7).ne_error, "simulate")
phase("simulate, other graph", lambda: nx.simulate(game, agents, w0=w0, t1=t1, graph=other_graph, x0=x0, x_star=x_star).ne_error, "simulate")
phase("certify", lambda: nx.certify(game, agents, graph, x_star=x_star).abscissa)
mc = dict(t1=t1, graphs=graph, x0=x0, x_star=x_star, key=key, progress=False)
phase("montecarlo (500)", lambda: nx.montecarlo(game, agents, W, 500, **mc).final_ne_error)
phase("montecarlo, n = 300, other t1, tol", lambda: nx.montecarlo(game, agents, W, 300, t1=1.2 * t1, graphs=graph, x0=x0, x_star=x_star, key=key, tol=1e-4, progress=False).final_ne_error, "montecarlo (500)")
tn = dict(graphs=graph, x0=x0, x_star=x_star, key=key, progress=False, batch_size=8, validation_size=16)
phase("tune (15 Adam steps)", lambda: nx.tune(game, agents, W, steps=15, t1=t1_tune, optimizer=optax.adam(0.05), **tn).validation_after)
phase("tune, other t1, steps, learning rate", lambda: nx.tune(game, agents, W, steps=10, t1=1.5 * t1_tune, optimizer=optax.adam(0.1), **tn).validation_after, "tune (15 Adam steps)")
print(json.dumps(dict(phases=phases, import_seconds=t_imported - t_start)))
"""

GAMES = {"cournot": COURNOT, "sensor": SENSOR}


def _child(code: str, cache: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", code, cache], capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-4000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure(game: str, repeats: int) -> dict:
    runs = []
    for _ in range(repeats):
        floor = _child(FLOOR, "")
        with tempfile.TemporaryDirectory() as cache:
            code = PRELUDE + GAMES[game] + SESSION
            cold = _child(code, cache)
            warm = _child(code, cache)
        runs.append(dict(floor=floor, cold=cold, warm=warm))
        print(f"  {game}: run {len(runs)} of {repeats}", file=sys.stderr, flush=True)
    return runs


def summarise(runs: list) -> dict:
    unit = statistics.median(r["floor"]["first_solve"] for r in runs)
    names = [p["name"] for p in runs[0]["cold"]["phases"]]
    varies = {p["name"]: p["varies"] for p in runs[0]["cold"]["phases"]}
    rows = {}
    for k, name in enumerate(names):
        row = {}
        for which in ("cold", "warm"):
            secs = [r[which]["phases"][k]["seconds"] for r in runs]
            row[which] = statistics.median(secs)
            row[which + "_units"] = statistics.median(
                r[which]["phases"][k]["seconds"] / r["floor"]["first_solve"] for r in runs
            )
            row[which + "_compiles"] = max(r[which]["phases"][k]["compiles"] for r in runs)
            row[which + "_traces"] = max(r[which]["phases"][k]["traces"] for r in runs)
        rows[name] = row
    for name, row in rows.items():
        base = varies[name]
        if base is not None:
            row["ratio"] = row["cold"] / rows[base]["cold"]
    totals = {
        which: statistics.median(
            sum(p["seconds"] for p in r[which]["phases"]) / r["floor"]["first_solve"]
            for r in runs
        )
        for which in ("cold", "warm")
    }
    return dict(unit=unit, rows=rows, totals=totals)


def table(game: str, s: dict) -> str:
    lines = [
        f"**{game}** (unit: first plain diffrax solve = {s['unit']:.2f} s)",
        "",
        "| phase | cold (s) | cold (units) | compiles | warm (s) | warm (units) | compiles | variation / call |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in s["rows"].items():
        ratio = f"{r['ratio']:.3f}" if "ratio" in r else ""
        lines.append(
            f"| {name} | {r['cold']:.2f} | {r['cold_units']:.2f} | {r['cold_compiles']} "
            f"({r['cold_traces']} traced) | {r['warm']:.2f} | {r['warm_units']:.2f} | "
            f"{r['warm_compiles']} ({r['warm_traces']} traced) | {ratio} |"
        )
    t = s["totals"]
    lines.append(
        f"| **session** | | **{t['cold']:.2f}** | | | **{t['warm']:.2f}** | | |"
    )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--games", nargs="+", choices=list(GAMES), default=list(GAMES))
    parser.add_argument("--json", default=None, help="write the raw timings here")
    args = parser.parse_args()
    load_before = os.getloadavg()
    t = time.perf_counter()
    raw = {game: measure(game, args.repeats) for game in args.games}
    load_after = os.getloadavg()
    summary = {game: summarise(runs) for game, runs in raw.items()}
    print(
        f"machine: {os.cpu_count()} cores; load average before {load_before[0]:.2f}, "
        f"after {load_after[0]:.2f}; median of {args.repeats} cold/warm process pairs; "
        f"{time.perf_counter() - t:.0f} s in all"
    )
    for game, s in summary.items():
        print()
        print(table(game, s))
    if args.json:
        Path(args.json).write_text(
            json.dumps(dict(raw=raw, summary=summary, load=[load_before, load_after],
                            cores=os.cpu_count()), indent=1)
        )


if __name__ == "__main__":
    main()
