"""First-contact latency: each entry point timed in a fresh Python process, cold (an
empty persistent compilation cache) and warm (a second process with the cache filled
by the first), median of `--repeats` runs.

    python benchmarks/latency.py [--repeats 3] [--only NAME ...] [--json out.json]

Library entries enable the cache the documented way (`nx.enable_compilation_cache`,
nothing else); the CLI entries run `nejax ...`, which enables it by default. Prints a Markdown table and the machine's load.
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


PRELUDE = """
import json, sys, time
t_start = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
t_jax = time.perf_counter()
import nejax as nx
nx.enable_compilation_cache(sys.argv[1])
import jax.numpy as jnp, numpy as np
out = {}
"""

# Each snippet sets `out[...]` with the seconds it measured; `t_start` is the
# process's first line.
LIBRARY = {
    "import nejax": """
t = time.perf_counter()
import nejax._loop.simulate, nejax._ensembles.montecarlo, nejax._tuning.tune, nejax._analysis.certify
out["import nejax (all modules)"] = time.perf_counter() - t + (t_jax - t_start)
""",
    "NE solve": """
Q = jnp.asarray(2.0 * np.eye(3) + 0.5)
def cost(i, x):
    return 0.5 * Q[i, i] * x[i, 0] ** 2 + x[i, 0] * (Q[i] @ x[:, 0] - Q[i, i] * x[i, 0]) + x[i, 0]
t = time.perf_counter()
nx.Game(cost, num_agents=3).nash_equilibrium().block_until_ready()
out["NE solve"] = time.perf_counter() - t
""",
    "first simulate": """
Q = jnp.asarray(2.0 * np.eye(3) + 0.5)
def cost(i, x):
    return 0.5 * Q[i, i] * x[i, 0] ** 2 + x[i, 0] * (Q[i] @ x[:, 0] - Q[i, i] * x[i, 0]) + x[i, 0]
t = time.perf_counter()
game = nx.Game(cost, num_agents=3)
agents = nx.Agents(order=1, disturbance=nx.disturbance.sinusoid(1.0), observer_poles=[-1.0, -2.0])
sol = nx.simulate(game, agents, t1=10.0, graph=nx.Graph.ring(3), w0=np.ones((3, 2)))
sol.ne_error.block_until_ready()
out["first simulate (NE included)"] = time.perf_counter() - t
t = time.perf_counter()
nx.simulate(game, agents, t1=12.0, graph=nx.Graph.ring(3), w0=2 * np.ones((3, 2))).ne_error.block_until_ready()
out["second simulate"] = time.perf_counter() - t
""",
    "first montecarlo (ODE)": """
t = time.perf_counter()
sc = nx.scenarios.get("osnr_full")
W = nx.Box(np.asarray(sc.w0) * 0.9, np.asarray(sc.w0) * 1.1)
nx.montecarlo(sc.game, sc.agents["internal_model"], W, 64, t1=2.0, key=jax.random.PRNGKey(0),
              x0=sc.x0, xi0=sc.xi0, x_star=sc.x_star, method="batched", progress=False)
out["first montecarlo chunk, ODE path (OSNR, 64 traj.)"] = time.perf_counter() - t
""",
    "first montecarlo (linear)": """
t = time.perf_counter()
sc = nx.scenarios.get("sensor_velocity_partial")
W = nx.Box(np.asarray(sc.w0) * 0.8, np.asarray(sc.w0) * 1.2)
nx.montecarlo(sc.game, sc.agents["internal_model"], W, 1000, t1=40.0, key=jax.random.PRNGKey(0),
              graphs=sc.graph, x0=sc.x0, xi0=sc.xi0, estimates0=sc.estimates0,
              x_star=sc.x_star, progress=False)
out["first montecarlo, linear path (sensor, 1000 traj.)"] = time.perf_counter() - t
""",
    "first tune step": """
import optax
t = time.perf_counter()
sc = nx.scenarios.get("sensor_velocity_full")
W = nx.Box(np.asarray(sc.w0) * 0.8, np.asarray(sc.w0) * 1.2)
nx.tune(sc.game, sc.agents["internal_model"], W, steps=1, key=jax.random.PRNGKey(0), t1=6.0,
        x0=sc.x0, xi0="zero_estimate", x_star=sc.x_star, batch_size=8, validation_size=8,
        optimizer=optax.adam(0.1), progress=False)
out["first tune step (sensor, 8 w0)"] = time.perf_counter() - t
""",
}

CLI = {
    "nejax quickstart": ["quickstart"],
    "nejax reproduce": ["reproduce", "--out", "{tmp}/results"],
}


def _run_library(name: str, cache: str) -> dict:
    code = PRELUDE + LIBRARY[name] + "\nprint(json.dumps(out))\n"
    env = dict(os.environ)
    t = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", code, cache], capture_output=True, text=True, env=env
    )
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out[f"{name}: whole process"] = wall
    return out


def _run_cli(name: str, cache: str) -> dict:
    args = [a.format(tmp=cache) for a in CLI[name]]
    env = dict(os.environ, NEJAX_CACHE_DIR=cache)
    env.pop("NEJAX_NO_CACHE", None)
    nejax = Path(sys.executable).with_name("nejax")
    t = time.perf_counter()
    proc = subprocess.run([str(nejax), *args], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{proc.stderr[-3000:]}")
    return {name: wall}


def measure(names: list[str], repeats: int) -> dict:
    results: dict[str, dict[str, list[float]]] = {}
    for name in names:
        run = _run_library if name in LIBRARY else _run_cli
        for _ in range(repeats):
            with tempfile.TemporaryDirectory() as cache:
                for phase in ("cold", "warm"):
                    for label, seconds in run(name, cache).items():
                        results.setdefault(label, {"cold": [], "warm": []})[phase].append(seconds)
            print(f"  measured {name}", file=sys.stderr, flush=True)
    return results


TARGETS = {
    "import nejax (all modules), over its dependencies": ("cold", 0.5, ""),
    "first simulate (NE included)": ("cold", 2.0, ""),
    "first montecarlo chunk, ODE path (OSNR, 64 traj.)": ("cold", 5.0, ""),
    "first tune step (sensor, 8 w0)": ("cold", 10.0, ""),
    "nejax quickstart": ("cold", 8.0, ""),
}


def table(results: dict, baseline_import: float) -> str:
    lines = [
        "| entry point | cold (s) | warm (s) | target |",
        "|---|---:|---:|---|",
    ]
    for label, runs in results.items():
        cold = statistics.median(runs["cold"])
        warm = statistics.median(runs["warm"])
        target = ""
        if label == "import nejax (all modules)":
            cold, warm = cold - baseline_import, warm - baseline_import
            label = "import nejax (all modules), over its dependencies"
        if label in TARGETS:
            _, limit, _ = TARGETS[label]
            target = f"< {limit:g} s cold: {'met' if cold < limit else f'missed by {cold - limit:.1f} s'}"
        if label == "nejax reproduce":
            target = (
                f"< 30 s cold: {'met' if cold < 30 else f'missed by {cold - 30:.1f} s'}; "
                f"< 10 s warm: {'met' if warm < 10 else f'missed by {warm - 10:.1f} s'}"
            )
        lines.append(f"| {label} | {cold:.2f} | {warm:.2f} | {target} |")
    return "\n".join(lines)


def _import_jax_seconds(repeats: int) -> float:
    code = (
        "import time; t = time.perf_counter(); import jax, diffrax, equinox, optax, "
        "optimistix; print(time.perf_counter() - t)"
    )
    runs = [
        float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout)
        for _ in range(repeats)
    ]
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, allow_abbrev=False)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", nargs="+", choices=[*LIBRARY, *CLI], default=None)
    parser.add_argument("--json", default=None, help="also write the raw timings here")
    args = parser.parse_args()
    names = args.only or [*LIBRARY, *CLI]
    load_before = os.getloadavg()
    baseline = _import_jax_seconds(args.repeats)
    results = measure(names, args.repeats)
    load_after = os.getloadavg()
    print(
        f"machine: {os.cpu_count()} cores; load average before {load_before[0]:.2f}, "
        f"after {load_after[0]:.2f}; `import jax, diffrax, equinox, optax, optimistix` "
        f"{baseline:.2f} s; median of "
        f"{args.repeats}"
    )
    print(table(results, baseline))
    if args.json:
        Path(args.json).write_text(
            json.dumps(dict(results=results, import_jax=baseline,
                            load=[load_before, load_after]), indent=1)
        )


if __name__ == "__main__":
    main()
