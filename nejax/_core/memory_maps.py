"""The process's memory maps, which compiled programs use up.

XLA's CPU backend loads every compiled program's machine code into memory maps of
its own (a few hundred for one closed-loop solve), and they stay mapped while the
program is alive. Linux caps the maps of one process (`vm.max_map_count`, 65530 by
default). At the cap XLA's code loader fails ("LLVM compilation error: Cannot
allocate memory") and the process dies of a segmentation fault, whether it was
compiling a program or loading one from the compilation cache. A long session that
compiles a few hundred programs reaches it, so nejax counts the maps after each
program it builds and releases its least recently used programs before the cap
(`nejax._core.program`).
"""

import functools
from typing import Optional


_MAPS = "/proc/self/maps"
_LIMIT = "/proc/sys/vm/max_map_count"

# Past `HIGH` of the limit, nejax releases its least recently used programs until
# the count is back under `LOW` of it. Half the limit leaves room for a large program
# built before the next count, and for the maps of the user's own programs.
HIGH = 0.5
LOW = 0.3


def map_count() -> Optional[int]:
    """How many memory maps this process holds, or `None` where the system does not
    say (not Linux)."""
    try:
        with open(_MAPS, "rb") as f:
            return f.read().count(b"\n")
    except OSError:
        return None


@functools.cache
def map_limit() -> Optional[int]:
    """The most memory maps one process may hold (`vm.max_map_count`), or `None`
    where the system does not say."""
    try:
        with open(_LIMIT) as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None
