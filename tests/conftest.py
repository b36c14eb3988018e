import os


# The suite is compile-bound: LLVM's optimisation passes cost more time than the
# programs they speed up save here (measured: 13.5 s -> 7.6 s of XLA compile for
# notebook 04's first tune, 1.0 s -> 2.1 s to run it). Results are unchanged beyond
# round-off; benchmarks and users keep XLA's default. Set before jax is imported, so
# that the notebooks' kernels (child processes) inherit it too.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
).strip()

import jax


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
