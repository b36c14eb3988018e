import atexit
import os
import shutil
import tempfile

import pytest


# The suite is compile-bound: LLVM's optimisation passes cost more time than the
# programs they speed up save here (measured: 13.5 s -> 7.6 s of XLA compile for
# notebook 04's first tune, 1.0 s -> 2.1 s to run it). Results are unchanged beyond
# round-off; benchmarks and users keep XLA's default. Set before jax is imported, so
# that the notebooks' kernels (child processes) inherit it too.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
).strip()

# One compilation cache for the whole run, shared by the xdist workers and the
# notebooks' kernels (which turn the cache on, and share many programs), in a fresh
# folder removed at exit: never the user's own. The first process to load this file
# (pytest's controller) makes it; the workers and kernels inherit its environment.
if "NEJAX_TEST_CACHE" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="nejax-test-cache-")
    os.environ["NEJAX_TEST_CACHE"] = os.environ["NEJAX_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

import jax


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


_CACHE_OPTIONS = (
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_persistent_cache_min_entry_size_bytes",
)


@pytest.fixture(autouse=True)
def _compilation_cache_as_before():
    """A test that turns the compilation cache on (the CLI does) turns it off again
    for the next test of its process."""
    from jax.experimental.compilation_cache import compilation_cache

    before = {name: getattr(jax.config, name) for name in _CACHE_OPTIONS}
    yield
    if any(getattr(jax.config, name) != value for name, value in before.items()):
        for name, value in before.items():
            jax.config.update(name, value)
        compilation_cache.reset_cache()
