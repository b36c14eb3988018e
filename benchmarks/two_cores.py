"""nejax and the numba loop on two cores, each the way it uses them (issue 14).

    python benchmarks/two_cores.py [--problems sensor1 osnr_full] [--n 1024]
        [--tol 1e-6] [--out benchmarks/two_cores.json]

The process is pinned to cores 0 and 1. nejax runs `montecarlo(method="batched")` on
one XLA CPU device and sharded over two (`devices=2`, the host split into two devices
with `--xla_force_host_platform_device_count=2`, single-threaded kernels); numba runs
its Tsit5 loop serially and with `prange` over two threads. Same w(0), same
tolerance (rtol = atol), medians of 3 in one process.
"""

import os
import sys


if __name__ == "__main__":
    os.sched_setaffinity(0, [0, 1])
    os.environ["XLA_FLAGS"] = (
        "--xla_force_host_platform_device_count=2 --xla_cpu_multi_thread_eigen=false"
    )
    os.environ["NUMBA_NUM_THREADS"] = "2"
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import argparse  # noqa: E402
import json  # noqa: E402

from _timing import median_time  # noqa: E402


def measure(name, n, tol):
    import baselines
    import wp_problems

    import nejax as nx

    problem = wp_problems.get(name)
    w = problem.sample_w(n, seed=0)
    out = dict(problem=name, n=n, tol=tol)
    for devices in (1, 2):

        def run(devices=devices):
            return nx.montecarlo(
                problem.game, problem.agents, w, t1=problem.t1, method="batched",
                rtol=tol, atol=tol, devices=devices, progress=False,
                **problem.montecarlo_kwargs(),
            )

        run()
        out[f"nejax_devices_{devices}"] = n / median_time(run, repeats=3)
    Y = problem.initial_states(w)
    for parallel in (False, True):

        def run(parallel=parallel):
            return baselines.run(
                "tsit5", problem, Y, problem.t1, 2, rtol=tol, atol=tol,
                parallel=parallel, num_chunks=8 if parallel else 1,
            )

        run()
        out["numba_" + ("prange" if parallel else "serial")] = n / median_time(run, repeats=3)
    print(
        f"{name}: nejax {out['nejax_devices_1']:.0f} traj/s on one device, "
        f"{out['nejax_devices_2']:.0f} on two; numba Tsit5 {out['numba_serial']:.0f} "
        f"serial, {out['numba_prange']:.0f} prange",
        flush=True,
    )
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=["sensor1", "osnr_full"])
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--tol", type=float, default=1e-6)
    parser.add_argument(
        "--out",
        default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "two_cores.json"),
    )
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    load_start = os.getloadavg()
    results = [measure(p, args.n, args.tol) for p in args.problems]
    meta = dict(
        command="python benchmarks/two_cores.py " + " ".join(sys.argv[1:]),
        cores=sorted(os.sched_getaffinity(0)),
        devices=len(jax.devices()),
        load_start=load_start,
        load_end=os.getloadavg(),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
    )
    with open(args.out, "w") as f:
        json.dump(dict(meta=meta, problems=results), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
