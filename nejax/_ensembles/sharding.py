"""Scale-out for Monte-Carlo batches: `shard_map` over local devices, and several
processes (hosts) joined by `jax.distributed`."""

from collections.abc import Callable
from typing import Optional

import jax
from jax.experimental import multihost_utils
from jax.sharding import Mesh, PartitionSpec
import numpy as np


BATCH_AXIS = "batch"


def num_local_devices(num_devices: Optional[int] = None) -> int:
    """How many local devices a batch is split over (default: all of them)."""
    available = jax.local_device_count()
    if num_devices is None:
        return available
    if isinstance(num_devices, bool) or int(num_devices) != num_devices or num_devices < 1:
        raise ValueError(f"`devices` must be a positive integer, got {num_devices!r}.")
    if num_devices > available:
        raise ValueError(
            f"`devices`={num_devices} but only {available} local device(s) exist; on CPU "
            "set XLA_FLAGS=--xla_force_host_platform_device_count=N before importing jax."
        )
    return int(num_devices)


def local_mesh(num_devices: int) -> Mesh:
    """A one-axis mesh (`"batch"`) over the first `num_devices` local devices."""
    return Mesh(np.array(jax.local_devices()[:num_devices]), (BATCH_AXIS,))


def shard_over_batch(fn: Callable, num_devices: int) -> Callable:
    """`fn(params, batch) -> outputs` with `batch` and `outputs` split along their
    leading axis over `num_devices` local devices and `params` replicated.

    Every element of the batch is independent, so the sharded function has no
    collective: each device runs `fn` on its slice. With one device `fn` is returned
    unchanged.
    """
    if num_devices == 1:
        return fn
    return jax.shard_map(
        fn,
        mesh=local_mesh(num_devices),
        in_specs=(PartitionSpec(), PartitionSpec(BATCH_AXIS)),
        out_specs=PartitionSpec(BATCH_AXIS),
        check_vma=False,
    )


def process_layout() -> tuple[int, int]:
    """`(process_index, process_count)`; `(0, 1)` unless `jax.distributed.initialize`
    joined several processes."""
    return jax.process_index(), jax.process_count()


def owned_chunks(num_chunks: int) -> list[int]:
    """The chunks this process computes: chunk `c` belongs to process `c % P`.

    Chunks are whole units of work of one fixed size, so a chunk computed by any
    process is bit-identical to the same chunk of a single-process run.
    """
    index, count = process_layout()
    return list(range(index, num_chunks, count))


def gather_chunks(
    local: dict[int, dict[str, np.ndarray]], num_chunks: int
) -> dict[int, dict[str, np.ndarray]]:
    """Every process's finished chunks, on every process.

    **Arguments:**

    - `local`: this process's chunks, `{chunk index: {name: array}}`; every chunk has
      the same names, shapes and dtypes.
    - `num_chunks`: the total number of chunks.

    **Returns:** `{chunk index: {name: array}}` for all `num_chunks` chunks. With one
    process this is `local`.
    """
    index, count = process_layout()
    if count == 1:
        return local
    per_process = -(-num_chunks // count)
    if not local:
        raise ValueError(
            f"Process {index} owns no chunk: use at most as many processes as chunks "
            f"({num_chunks}), or lower `chunk_size`."
        )
    template = local[next(iter(local))]
    names = sorted(template)
    stacked = {}
    for name in names:
        rows = []
        for k in range(per_process):
            c = index + k * count
            rows.append(local[c][name] if c in local else np.zeros_like(template[name]))
        stacked[name] = np.stack(rows)
    gathered = multihost_utils.process_allgather(stacked)
    out = {}
    for p in range(count):
        for k in range(per_process):
            c = p + k * count
            if c < num_chunks:
                out[c] = {name: np.asarray(gathered[name][p, k]) for name in names}
    return out

