"""Checkpoints that cannot lie: no stale, foreign, edited or damaged chunk enters a
result, and every refusal names the file."""

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nejax as nx
from nejax._ensembles.checkpoint import checksum, remove_stale_temporaries


AGENTS = nx.Agents(order=1, disturbance=nx.disturbance.constant(1))
X_STAR = jnp.full((2, 1), 1 / 1.3)
W = nx.Box(-1.0, 1.0)


def cost_a(i, x):
    return 0.5 * x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) - x[i, 0]


def cost_b(i, x):  # the same name, another body
    return 0.5 * x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) - 1.0001 * x[i, 0]


cost_b.__name__ = cost_b.__qualname__ = cost_a.__qualname__


def scaled_cost(scale):
    slope = jnp.asarray(scale)

    def cost(i, x):  # the same code, another captured constant
        return 0.5 * x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) - slope * x[i, 0]

    return cost


def run(cost, checkpoint, *, t1=10.0, x_star=X_STAR, n=6):
    return nx.montecarlo(
        nx.Game(cost, num_agents=2),
        AGENTS,
        W,
        n,
        t1=t1,
        key=jax.random.PRNGKey(0),
        num_saves=11,
        method="linear",
        chunk_size=2,
        checkpoint=checkpoint,
        x_star=x_star,
        progress=False,
    )


@pytest.fixture
def done(tmp_path):
    """A finished checkpointed run (3 chunks) and its result."""
    folder = tmp_path / "ckpt"
    return folder, run(cost_a, folder)


def test_resuming_a_finished_run_recomputes_nothing_and_is_identical(done):
    folder, first = done
    stamps = {p.name: p.stat().st_mtime_ns for p in folder.glob("chunk_*.npz")}
    again = run(cost_a, folder)
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("chunk_*.npz")} == stamps
    np.testing.assert_array_equal(again.final_ne_error, first.final_ne_error)
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["versions"]["nejax"] == nx.__version__ and meta["run"]["n"] == 6


@pytest.mark.parametrize(
    "change",
    [
        dict(cost=cost_b),  # the body changed, the name did not
        dict(cost=scaled_cost(1.5)),  # a closure constant changed
        dict(t1=20.0),
        dict(x_star=X_STAR + 0.1),  # as the CLI passes x*
    ],
    ids=["cost body", "closure", "t1", "x_star"],
)
def test_a_changed_run_refuses_the_old_chunks(done, change):
    folder, _ = done
    kwargs = dict(cost=cost_a)
    kwargs.update(change)
    with pytest.raises(nx.CheckpointError, match="holds chunks of a different run"):
        run(kwargs.pop("cost"), folder, **kwargs)


def test_the_same_closure_value_is_the_same_run(tmp_path):
    folder = tmp_path / "ckpt"
    first = run(scaled_cost(1.0), folder)
    again = run(scaled_cost(1.0), folder)  # a new function object, equal everything
    np.testing.assert_array_equal(first.final_actions, again.final_actions)


def test_chunks_without_meta_are_never_trusted(done):
    folder, _ = done
    (folder / "meta.json").unlink()
    with pytest.raises(nx.CheckpointError, match="holds chunk files but no meta.json"):
        run(cost_a, folder, t1=20.0)


def test_a_garbage_meta_is_refused(done):
    folder, _ = done
    (folder / "meta.json").write_text("{not json")
    with pytest.raises(nx.CheckpointError, match="is not a valid nejax checkpoint record"):
        run(cost_a, folder)


def _rewrite(path, edit):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    edit(arrays)
    np.savez(path, **arrays)


def test_an_edited_chunk_is_refused(done):
    folder, _ = done
    chunk = folder / "chunk_000001.npz"

    def edit(arrays):
        arrays["final_ne_error"] = arrays["final_ne_error"] * 0.5

    _rewrite(chunk, edit)
    with pytest.raises(nx.CheckpointError, match=r"chunk_000001.npz' has been modified"):
        run(cost_a, folder)


def test_a_chunk_of_the_wrong_shape_is_refused_even_with_a_fresh_checksum(done):
    folder, _ = done
    chunk = folder / "chunk_000002.npz"

    def edit(arrays):
        reserved = {k: arrays.pop(k) for k in ("__fingerprint__", "__index__", "__checksum__")}
        arrays["final_ne_error"] = arrays["final_ne_error"][:1]
        reserved["__checksum__"] = np.asarray(checksum(arrays))
        arrays.update(reserved)

    _rewrite(chunk, edit)
    with pytest.raises(nx.CheckpointError, match=r"holds `final_ne_error` of shape \(1,\)"):
        run(cost_a, folder)


@pytest.mark.parametrize(
    "damage",
    [lambda b: b[: len(b) // 2], lambda b: b"not a zip file at all"],
    ids=["truncated", "garbage"],
)
def test_a_damaged_chunk_is_named(done, damage):
    folder, _ = done
    chunk = folder / "chunk_000000.npz"
    chunk.write_bytes(damage(chunk.read_bytes()))
    with pytest.raises(nx.CheckpointError, match=r"chunk_000000.npz' is unreadable.*Delete it"):
        run(cost_a, folder)


def test_a_chunk_under_another_index_is_refused(done):
    folder, _ = done
    os.replace(folder / "chunk_000000.npz", folder / "chunk_000001.npz")
    with pytest.raises(nx.CheckpointError, match="is chunk 0, not chunk 1"):
        run(cost_a, folder)


def test_a_chunk_of_another_run_is_refused(tmp_path, done):
    folder, _ = done
    other = tmp_path / "other"
    run(cost_a, other, t1=20.0)
    os.replace(other / "chunk_000001.npz", folder / "chunk_000001.npz")
    with pytest.raises(nx.CheckpointError, match="belongs to a different run"):
        run(cost_a, folder)


def test_stale_temporary_files_are_removed(tmp_path):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    stale = folder / "chunk_000000.npz.abc.tmp"
    fresh = folder / "chunk_000001.npz.def.tmp"
    stale.write_bytes(b"half a chunk")
    fresh.write_bytes(b"a write in flight")
    old = time.time() - 3600
    os.utime(stale, (old, old))
    assert remove_stale_temporaries(folder) == [stale]
    assert not stale.exists() and fresh.exists()
