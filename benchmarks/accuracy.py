"""`montecarlo(accuracy=...)` against the default tolerances: the tolerance the pilot
chose, the error it leaves, and the time, on one core.

    python benchmarks/accuracy.py [--n 1024] [--cores 1] [--json out.json]

The sensor network (order 1, partial information, t1 = 40) and OSNR (full
information, t1 = 10), `method="batched"`, w(0) uniform in the box of +-20 % around the
scenario's w(0). Error: the largest difference of the NE-error curves and the final
actions from a `rtol = atol = 1e-12` solve of the same trajectories. Time: the second
of two identical calls (the first compiles), pilot included. Prints a Markdown table
and, with `--json`, writes its rows, the command and the machine's load there.
"""

import argparse
import json
import os
from pathlib import Path
import sys
import time

from _pin import pin_to_cores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--cores", default="1")
    parser.add_argument("--json", default=None, help="also write the table's rows here")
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
    settings = {
        "default (rtol 1e-6, atol 1e-8)": {},
        "accuracy = 1e-4": dict(accuracy=1e-4),
        "accuracy = 1e-6": dict(accuracy=1e-6),
        "accuracy = 1e-8": dict(accuracy=1e-8),
    }
    load_before = os.getloadavg()
    print(f"cores {cores}, n = {args.n}, load before {load_before[0]:.2f}\n")
    rows = []
    print("| problem | setting | rtol = atol chosen | error | s (pilot included) |")
    print("|---|---|---:|---:|---:|")
    for label, (name, t1) in problems.items():
        sc = nx.scenarios.get(name)
        w0 = np.asarray(sc.w0)
        W = nx.Box(w0 - 0.2 * np.abs(w0) - 0.02, w0 + 0.2 * np.abs(w0) + 0.02)
        options = dict(
            t1=t1, key=jax.random.PRNGKey(0), graphs=sc.graph, x0=sc.x0, xi0=sc.xi0,
            estimates0=sc.estimates0, x_star=sc.x_star, method="batched",
            keep_ne_error=True, progress=False,
        )
        agents = sc.agents["internal_model"]
        ref = nx.montecarlo(sc.game, agents, W, args.n, rtol=1e-12, atol=1e-12, **options)
        for setting, extra in settings.items():
            nx.montecarlo(sc.game, agents, W, args.n, **extra, **options)
            start = time.perf_counter()
            mc = nx.montecarlo(sc.game, agents, W, args.n, **extra, **options)
            seconds = time.perf_counter() - start
            error = max(
                np.max(np.abs(mc.ne_error - ref.ne_error)),
                np.max(np.abs(mc.final_actions - ref.final_actions)),
            )
            chosen = f"{mc.step['rtol']:.2g}" if "accuracy" in mc.step else "-"
            print(f"| {label} | {setting} | {chosen} | {error:.1e} | {seconds:.2f} |", flush=True)
            rows.append(dict(
                problem=label, setting=setting, accuracy=extra.get("accuracy"),
                tolerance_chosen=mc.step["rtol"] if "accuracy" in mc.step else None,
                error=float(error), seconds=seconds,
            ))
    load_after = os.getloadavg()
    print(f"\nload after {load_after[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(
            command="python " + " ".join(sys.argv), cores=cores, n=args.n, rows=rows,
            load=[load_before, load_after],
        ), indent=1))


if __name__ == "__main__":
    main()
