"""The cache of compiled programs: nejax's programs (`nejax._core.program`) and JAX's
persistent compilation cache kept on disk, so that a new Python process (a second
`nejax reproduce`, a restarted notebook) loads them instead of tracing and compiling
them again.

The command line enables it by default; `nejax --no-cache` or the environment
variable `NEJAX_NO_CACHE=1` turn it off, and `NEJAX_CACHE_DIR` moves it. Libraries and
notebooks call `enable_compilation_cache()` once, before the first compilation.
"""

import os
from pathlib import Path
from typing import Optional, Union


ENV_DIR = "NEJAX_CACHE_DIR"
ENV_OFF = "NEJAX_NO_CACHE"


def default_cache_dir() -> Path:
    """`$NEJAX_CACHE_DIR`, else `$XDG_CACHE_HOME/nejax/jax`, else `~/.cache/nejax/jax`."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "nejax" / "jax"


def cache_disabled_by_environment() -> bool:
    """Whether `NEJAX_NO_CACHE` is set to something other than `""`/`"0"`."""
    return os.environ.get(ENV_OFF, "") not in ("", "0")


def enable_compilation_cache(
    path: Union[None, str, os.PathLike] = None, *, min_compile_time: float = 0.0
) -> Path:
    """Keep compiled programs in `path`, for this process and the next ones.

    Two stores share the folder. nejax's programs (every solve, Monte-Carlo chunk,
    tuning step, equilibrium and certificate computation) are exported there under a
    fingerprint of what defines them (`nejax._core.program`): a later process with the same
    costs, structure and package versions loads them without tracing. And JAX's
    persistent compilation cache keeps the XLA executables, so that loading them
    compiles nothing either. Nothing else is needed: nejax's programs hold no host
    callback (equinox's runtime checks are traced as NaNs, after nejax has checked
    the arguments on the host), so every one of them can be stored. Call it once,
    early (compilations before the call are not cached).

    **Arguments:**

    - `path`: the cache folder (default `default_cache_dir()`: `$NEJAX_CACHE_DIR`,
      else `~/.cache/nejax/jax`); created if missing.
    - `min_compile_time`: the shortest XLA compilation, in seconds, worth storing
      (default 0: every one; loading a small program costs milliseconds).

    **Returns:** the cache folder.
    """
    import jax

    from .validate import real

    min_compile_time = real("min_compile_time", min_compile_time, minimum=0.0)
    folder = default_cache_dir() if path is None else Path(path).expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def compilation_cache_dir() -> Optional[Path]:
    """The folder of the persistent compilation cache in use, or `None`."""
    import jax

    value = jax.config.jax_compilation_cache_dir
    return None if value is None else Path(value)


def cache_size(path: Union[str, os.PathLike]) -> tuple[int, int]:
    """`(number of files, total bytes)` under `path` (zeros if it does not exist)."""
    files = [p for p in Path(path).rglob("*") if p.is_file()] if Path(path).exists() else []
    return len(files), sum(p.stat().st_size for p in files)
