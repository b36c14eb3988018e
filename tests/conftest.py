import atexit
import os
import shutil
import tempfile


# The suite is compile-bound: LLVM's optimisation passes cost more time than the
# programs they speed up save here (measured: 13.5 s -> 7.6 s of XLA compile for
# notebook 04's first tune, 1.0 s -> 2.1 s to run it). Results are unchanged beyond
# round-off; benchmarks and users keep XLA's default. Set before jax is imported, so
# that the notebooks' kernels (child processes) inherit it too.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
).strip()

# Every test process its own compilation cache, removed at exit. The guide and the
# notebooks turn the cache on (`nx.enable_compilation_cache()`). With one shared
# folder (the user's default) two xdist workers and their notebook kernels read and
# write the same entries at once, and once in a clean-clone run a worker died of a
# segfault inside JAX's cache read (`compilation_cache.get_executable_and_time`).
_cache = tempfile.mkdtemp(prefix="nejax-test-cache-")
os.environ["NEJAX_CACHE_DIR"] = _cache
atexit.register(shutil.rmtree, _cache, ignore_errors=True)

import jax


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
