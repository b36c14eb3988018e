"""Throughput of `montecarlo(method="batched")` against the chunk size, on one core.

    python benchmarks/chunk_size.py [--n 1024] [--sizes 16 32 64 128 256 1024] [--cores 1]
        [--json out.json]

The sensor network (order 1, partial information, t1 = 40) and OSNR (full information,
t1 = 10), Tsit5 at rtol = atol = 1e-6, w(0) uniform in the box of +-20 % around the
scenario's w(0), the same draws for every size; each size compiled once (a warm-up
run), then the median of `--repeats` end-to-end calls. Prints a Markdown table and,
with `--json`, writes the throughputs, the command and the machine's load there.
"""

import argparse
import json
import os
from pathlib import Path
import statistics
import sys
import time

from _pin import pin_to_cores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64, 128, 256, 1024])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cores", default="1")
    parser.add_argument("--json", default=None, help="also write the throughputs here")
    args = parser.parse_args()
    cores = pin_to_cores(args.cores)  # before jax starts its threads
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import nejax as nx

    problems = {
        "sensor, order 1, partial (t1 = 40)": ("sensor_velocity_partial", 40.0),
        "OSNR, full (t1 = 10)": ("osnr_full", 10.0),
    }
    load_before = os.getloadavg()
    print(f"cores {cores}, n = {args.n}, load before {load_before[0]:.2f}")
    rows = {}
    for label, (name, t1) in problems.items():
        sc = nx.scenarios.get(name)
        w0 = np.asarray(sc.w0)
        W = nx.Box(w0 - 0.2 * np.abs(w0) - 0.02, w0 + 0.2 * np.abs(w0) + 0.02)
        agents = sc.agents["internal_model"]

        for size in args.sizes:
            options = dict(
                t1=t1, key=jax.random.PRNGKey(0), graphs=sc.graph, x0=sc.x0,
                xi0=sc.xi0, estimates0=sc.estimates0, x_star=sc.x_star,
                method="batched", chunk_size=size, rtol=1e-6, atol=1e-6, progress=False,
            )
            assert np.all(nx.montecarlo(sc.game, agents, W, args.n, **options).succeeded)
            times = []  # the first call above compiled
            for _ in range(args.repeats):
                t = time.perf_counter()
                nx.montecarlo(sc.game, agents, W, args.n, **options)
                times.append(time.perf_counter() - t)
            rows[label, size] = args.n / statistics.median(times)
            print(f"  {label} chunk {size}: {rows[label, size]:.0f} traj/s", flush=True)
    load_after = os.getloadavg()
    print(f"load after {load_after[0]:.2f}\n")
    print("| problem | " + " | ".join(f"chunk {s}" for s in args.sizes) + " |")
    print("|---|" + "---:|" * len(args.sizes))
    for label in problems:
        print(f"| {label} | " + " | ".join(f"{rows[label, s]:.0f}" for s in args.sizes) + " |")
    if args.json:
        throughput = {
            label: {str(s): rows[label, s] for s in args.sizes} for label in problems
        }
        Path(args.json).write_text(json.dumps(dict(
            command="python " + " ".join(sys.argv), cores=cores, n=args.n,
            repeats=args.repeats, unit="traj/s", throughput=throughput,
            load=[load_before, load_after],
        ), indent=1))


if __name__ == "__main__":
    main()
