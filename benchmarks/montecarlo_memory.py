"""Peak RSS of the 100k-trajectory sensor run (benchmarks/RESULTS.md).

    python benchmarks/montecarlo_memory.py
"""

import os
import resource
import sys
import time


sys.argv = sys.argv[:1]
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import jax  # noqa: E402
import montecarlo as bench  # noqa: E402  (enables x64)
import numpy as np  # noqa: E402

import nejax as nx  # noqa: E402
from nejax import _scenarios  # noqa: E402


def rss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


sc = _scenarios.get("sensor_velocity_partial", t1=40.0)
nominal = np.asarray(sc.w0)
W = nx.Box(nominal - 0.2 * np.abs(nominal) - 0.02, nominal + 0.2 * np.abs(nominal) + 0.02)
w_all = np.asarray(W.sample(jax.random.PRNGKey(0), 100_000, nominal.shape))
print("peak RSS before the runs, MiB", rss_mib())
for label in ("first (compiles)", "second"):
    t = time.perf_counter()
    res = bench.nejax_run(sc, w_all, 40.0)
    print(label, f"{time.perf_counter() - t:.2f} s", res.method)
print("peak RSS of the whole process, MiB", rss_mib())
