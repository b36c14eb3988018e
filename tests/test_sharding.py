import json
import os
from pathlib import Path
import socket
import subprocess
import sys
import textwrap

from montecarlo_helpers import tiny_run
import numpy as np
import pytest

from nejax._ensembles import sharding as _sharding


TESTS = str(Path(__file__).parent)

_SETUP = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
import nejax as nx
from nejax._ensembles import montecarlo as _montecarlo
from nejax._ensembles import sharding as _sharding
from nejax._ensembles import strategies as _strategies
sys.path.insert(0, {tests!r})
from montecarlo_helpers import tiny_run
"""

FIELDS = ("final_ne_error", "settling_time", "peak_ne_error", "final_consensus_error",
          "final_actions", "result", "outcome", "lambda2", "w0", "envelope", "worst_ne_error")


def _script(body: str) -> str:
    return _SETUP.format(tests=TESTS) + textwrap.dedent(body)


def _child_env() -> dict:
    """This process's environment without its host device count (a child sets its
    own), and with the other XLA flags (conftest.py's), so that the child compiles
    the same programs as the parent."""
    env = dict(os.environ)
    flags = [f for f in env.pop("XLA_FLAGS", "").split() if "device_count" not in f]
    if flags:
        env["XLA_FLAGS"] = " ".join(flags)
    return env


def _python(script: str, env=None, **kwargs):
    full_env = _child_env()
    full_env.update(env or {})
    return subprocess.Popen(
        [sys.executable, "-c", script],
        env=full_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **kwargs,
    )


def _finish(proc, timeout=120):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err.decode()[-3000:]
    return out.decode()


def test_shard_map_over_two_cpu_devices():
    body = """
    used = []
    original = _sharding.shard_over_batch
    def spy(fn, num_devices):
        used.append(num_devices)
        return original(fn, num_devices)
    _strategies.shard_over_batch = spy
    assert jax.local_device_count() == 2
    one = tiny_run(devices=1, chunk_size=4)
    two = tiny_run(chunk_size=3)  # rounded up to 4, a multiple of the devices
    assert used == [1, 2], used
    diffs = {name: float(np.max(np.abs(np.asarray(getattr(one, name), float)
                                       - np.asarray(getattr(two, name), float))))
             for name in ("final_ne_error", "final_actions", "settling_time")}
    # A diffrax (vmap) batch under shard_map, with one trajectory leaving the domain.
    W = np.array([[[0.1], [0.0]], [[8.0], [8.0]], [[-0.2], [0.1]]])
    res = tiny_run(W=W, n=None, method="vmap", t1=20.0, max_steps=4096)
    print(json.dumps({"diffs": diffs, "status": list(res.status),
                      "final": res.final_ne_error.tolist()}))
    """
    flags = _child_env().get("XLA_FLAGS", "")
    env = {"XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=2".strip()}
    out = json.loads(_finish(_python(_script(body), env)).strip().splitlines()[-1])
    assert all(d <= 1e-13 for d in out["diffs"].values()), out["diffs"]
    assert out["status"] == ["successful", "left_domain", "successful"]
    assert out["final"][0] < 1e-3 and out["final"][2] < 1e-3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_match_one(tmp_path):
    port = _free_port()
    # `jax.distributed.initialize` must come before any computation (the helpers
    # module builds its game at import).
    prelude = textwrap.dedent(f"""
    import sys, jax
    jax.config.update("jax_enable_x64", True)
    pid = int(sys.argv[1])
    jax.distributed.initialize("127.0.0.1:{port}", num_processes=2, process_id=pid)
    """)
    body = f"""
    computed = []
    original = _montecarlo._chunk
    def counting(problem, w_all, lo, *args):
        computed.append(lo)
        return original(problem, w_all, lo, *args)
    _montecarlo._chunk = counting
    res = tiny_run(chunk_size=2)
    np.savez({str(tmp_path)!r} + f"/process{{pid}}.npz", computed=np.array(computed),
             **{{name: getattr(res, name) for name in {FIELDS!r}}})
    jax.distributed.shutdown()
    """
    script = prelude + _script(body)
    procs = [
        subprocess.Popen([sys.executable, "-c", script, str(p)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=_child_env())
        for p in range(2)
    ]
    for p in procs:
        _finish(p)
    single = tiny_run(chunk_size=2)
    for p in range(2):
        with np.load(tmp_path / f"process{p}.npz") as data:
            # Chunk c (trajectories 2c, 2c + 1) runs on process c % 2 only.
            assert sorted(data["computed"].tolist()) == [2 * c for c in range(p, 4, 2)]
            for name in FIELDS:
                np.testing.assert_array_equal(data[name], getattr(single, name), err_msg=name)


def test_owned_chunks_and_gather_errors(monkeypatch):
    assert _sharding.owned_chunks(5) == [0, 1, 2, 3, 4]
    monkeypatch.setattr(_sharding, "process_layout", lambda: (1, 2))
    assert _sharding.owned_chunks(5) == [1, 3]
    with pytest.raises(ValueError, match="Process 1 owns no chunk"):
        _sharding.gather_chunks({}, 1)
