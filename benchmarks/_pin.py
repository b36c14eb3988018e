"""Pin a benchmark process to cores before JAX starts its threads."""

import os


def pin_to_cores(spec: str) -> list[int]:
    """Pin this process to the cores of `spec` (e.g. `"1"` or `"0,1"`); with one core,
    XLA runs its CPU kernels single-threaded. Call before importing jax."""
    cores = [int(c) for c in spec.split(",")]
    os.sched_setaffinity(0, cores)
    if len(cores) == 1:
        os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false"
    return cores
