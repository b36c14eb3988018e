"""Timing helpers the issue-14 benchmarks share."""

import statistics
import time

import numpy as np


def median_time(fn, repeats=5, inner=1):
    """The median over `repeats` of the mean time of `inner` calls of `fn`, in s."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t) / inner)
    return statistics.median(times)


def numba_rhs_ns(problem, y0, reps=200_000):
    """ns per call of the generated numba right-hand side of `problem` at `y0`, in a
    compiled loop (each call feeds the next, so none is optimised away)."""
    import baselines
    from numba import njit

    rhs = baselines.load(problem).rhs

    @njit
    def loop_rhs(y, reps):
        dy = np.zeros_like(y)
        for _ in range(reps):
            rhs(y, dy)
            y[0] += 1e-300 * dy[0]
        return dy

    y = np.array(y0, dtype=float)
    loop_rhs(y, 10)
    return median_time(lambda: loop_rhs(y, reps)) / reps * 1e9
