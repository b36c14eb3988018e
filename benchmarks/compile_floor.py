"""The compile-time floor of one diffrax solve on this CPU, in a fresh process: the
scalar ODE dy/dt = -y with what `nejax.simulate` uses (Tsit5, a PID controller, 201
save times), without and with a boolean event. Median of `--repeats` processes.

    python benchmarks/compile_floor.py [--repeats 3] [--json out.json]

With `--json`, writes every process's timings, their medians and the machine's load.
"""

import argparse
import json
import os
from pathlib import Path
import statistics
import subprocess
import sys


CHILD = """
import time
start = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import diffrax
import jax.numpy as jnp
imported = time.perf_counter() - start


def solve(y0, event):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: -y), diffrax.Tsit5(), 0.0, 10.0, None, y0,
        saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, 10.0, 201)),
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8), event=event,
    ).ys


def first_call(event):
    t = time.perf_counter()
    jax.jit(lambda y0: solve(y0, event))(jnp.ones(3)).block_until_ready()
    return time.perf_counter() - t


plain = first_call(None)
stop = diffrax.Event(lambda t, y, args, **kwargs: jnp.max(jnp.abs(y)) > 1e6)
print(imported, plain, first_call(stop))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None, help="also write the timings here")
    args = parser.parse_args()
    load_before = os.getloadavg()
    runs = []
    for _ in range(args.repeats):
        out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True)
        runs.append([float(v) for v in out.stdout.split()])
    imported, plain, event = (statistics.median(r[k] for r in runs) for k in range(3))
    print(
        f"import jax + diffrax {imported:.2f} s; first diffeqsolve of dy/dt = -y (Tsit5, "
        f"PID, 201 saves) {plain:.2f} s; with a boolean event {event:.2f} s "
        f"(median of {args.repeats} processes)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(dict(
            command="python " + " ".join(sys.argv),
            columns=["import jax + diffrax", "first solve", "first solve with an event"],
            runs=runs, median=dict(import_s=imported, plain_s=plain, event_s=event),
            load=[load_before, os.getloadavg()],
        ), indent=1))


if __name__ == "__main__":
    main()
