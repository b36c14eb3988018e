import dataclasses
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import equinox as eqx
from helpers import sensor_cost
import jax
import jax.numpy as jnp
from montecarlo_helpers import tiny_run
import numpy as np
import pytest

import nejax as nx
from nejax._ensembles import montecarlo as _montecarlo, strategies as _strategies


T1 = 10.0
NUM_SAVES = 21


@pytest.fixture(scope="module")
def sensor():
    game = nx.Game(sensor_cost(), num_agents=5, dim=2)
    agents = nx.Agents(order=1, disturbance=nx.disturbance.constant(2))
    # The game is quadratic: x* solves the linear system F(x) = J x + F(0) = 0.
    @jax.jit
    def solve(x):
        F = jax.jacfwd(lambda x: nx.pseudo_gradient(game, x).reshape(-1))
        J = F(x).reshape(10, 10)
        return jnp.linalg.solve(J, -nx.pseudo_gradient(game, x).reshape(-1)).reshape(5, 2)

    return game, agents, solve(jnp.zeros((5, 2)))


def _box():
    return nx.Box(jnp.array([0.0, -0.5]), jnp.array([1.0, 0.5]))


def _run(sensor, **kwargs):
    game, agents, x_star = sensor
    options = dict(
        t1=T1,
        key=jax.random.PRNGKey(0),
        graphs=nx.Graph.ring(5),
        num_saves=NUM_SAVES,
        x_star=x_star,
        progress=False,
    )
    options.update(kwargs)
    W = options.pop("W", _box())
    n = options.pop("n", 5)
    return nx.montecarlo(game, agents, W, n, **options)


@pytest.fixture(scope="module")
def linear_result(sensor):
    return _run(sensor, method="linear", keep_ne_error=True)


def test_auto_picks_linear_for_a_quadratic_game(sensor):
    res = _run(sensor)
    assert res.method == "linear"


def test_linear_path_matches_diffrax(sensor, linear_result):
    ref = _run(sensor, method="vmap", rtol=1e-11, atol=1e-12, keep_ne_error=True)
    lin = linear_result
    assert ref.method == "vmap"
    for other in (ref,):
        np.testing.assert_allclose(lin.final_actions, other.final_actions, rtol=0, atol=1e-8)
        np.testing.assert_allclose(lin.ne_error, other.ne_error, rtol=0, atol=1e-8)
        np.testing.assert_allclose(
            lin.final_consensus_error, other.final_consensus_error, rtol=0, atol=1e-8
        )
        assert np.all(other.succeeded)
    np.testing.assert_array_equal(lin.w0, ref.w0)
    assert np.all(lin.status == "successful")
    # Per-trajectory metrics are the ones defined from the NE error curve.
    ne = lin.ne_error
    np.testing.assert_array_equal(lin.final_ne_error, ne[:, -1])
    np.testing.assert_array_equal(lin.peak_ne_error, ne.max(axis=1))
    np.testing.assert_allclose(lin.envelope[0], ne.min(axis=0))
    np.testing.assert_allclose(lin.envelope[2], ne.max(axis=0))
    np.testing.assert_allclose(lin.envelope[1], np.exp(np.log(ne).mean(axis=0)), rtol=1e-12)
    # The loop converges towards x*: the error at t1 is well below its peak.
    assert np.all(lin.final_ne_error < 0.5 * lin.peak_ne_error)


def test_settling_time_definition(sensor, linear_result):
    res = linear_result
    tol = 0.5
    again = _run(sensor, method="linear", tol=tol)
    for i in range(res.num_trajectories):
        below = res.ne_error[i] < tol
        stays = np.array([below[k:].all() for k in range(below.size)])
        want = res.ts[np.argmax(stays)] if stays.any() else np.inf
        assert again.settling_time[i] == want
    assert np.all(np.isfinite(again.settling_time))
    assert np.all(np.isinf(res.settling_time))  # tol 1e-3 is not reached by t1 = 10
    assert np.all(~res.converged) and np.all(again.converged)


def test_chunks_compile_once_and_do_not_change_results(sensor, linear_result, monkeypatch):
    counted = eqx.debug.assert_max_traces(_strategies.compute_chunk, max_traces=1)
    monkeypatch.setattr(_strategies, "compute_chunk", counted)
    chunked = _run(sensor, method="linear", chunk_size=2, keep_ne_error=True)
    # A second run with other disturbances reuses the same compilation.
    other = _run(sensor, method="linear", chunk_size=2, key=jax.random.PRNGKey(7))
    assert not np.allclose(other.w0, chunked.w0)
    np.testing.assert_allclose(chunked.ne_error, linear_result.ne_error, rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(chunked.w0, linear_result.w0)


def test_explicit_w_and_samples_of_box_and_ball(sensor):
    game, agents, _ = sensor
    box = _box()
    sample = eqx.filter_jit(lambda W, key: W.sample(key, 200, (5, 2)))
    w = np.asarray(sample(box, jax.random.PRNGKey(3)))
    assert w.shape == (200, 5, 2)
    assert np.all(w[..., 0] >= 0.0) and np.all(w[..., 0] <= 1.0)
    assert np.all(w[..., 1] >= -0.5) and np.all(w[..., 1] <= 0.5)
    ball = nx.Ball(jnp.ones((5, 2)), 0.5)
    b = np.asarray(sample(ball, jax.random.PRNGKey(3)))
    radii = np.linalg.norm((b - 1.0).reshape(200, -1), axis=1)
    assert np.all(radii <= 0.5 + 1e-12) and radii.max() > 0.4
    explicit = w[:3]
    explicit = w[:5]
    res = _run(sensor, W=explicit, n=None, method="linear")
    np.testing.assert_array_equal(res.w0, explicit)
    assert res.num_trajectories == 5


def test_random_and_stacked_graphs(sensor):
    lin = _run(sensor, graphs=nx.RandomGraphs(0.4), method="linear")
    graphs = [lin.graph(i) for i in range(5)]
    adjacencies = [np.asarray(g.adjacency) for g in graphs]
    assert any(not np.array_equal(adjacencies[0], a) for a in adjacencies[1:])
    for i, g in enumerate(graphs):
        assert g.is_connected
        np.testing.assert_allclose(lin.lambda2[i], float(g.lambda2), rtol=1e-10)
    # The same graphs given as a stacked batch (trajectory i on graph i % 5).
    stacked = _run(sensor, graphs=nx.Graph.stack(graphs[:4] + [nx.Graph.complete(5)]),
                   W=lin.w0, n=None, method="linear")
    np.testing.assert_allclose(stacked.final_actions[:4], lin.final_actions[:4], atol=1e-12)
    np.testing.assert_allclose(stacked.lambda2[4], 5.0)
    assert not np.allclose(stacked.final_actions[4], lin.final_actions[4])


_W3 = np.array([[[0.1], [0.0]], [[8.0], [8.0]], [[-0.2], [0.1]]])


def test_a_failing_trajectory_is_reported_not_dropped():
    # Trajectory 1's disturbance drives x_1 past 2, out of the cost's domain.
    results = {}
    for method in ("linear", "vmap", "batched"):
        res = tiny_run(W=_W3, n=None, method=method, t1=20.0, max_steps=4096)
        results[method] = res
        assert res.method == method
        assert list(res.status) == ["successful", "left_domain", "successful"], method
        assert list(res.succeeded) == [True, False, True]
        assert np.all(res.final_ne_error[[0, 2]] < 1e-3)  # the others are untouched
        assert not res.converged[1]
        assert np.all(res.final_consensus_error == 0) and np.all(np.isnan(res.lambda2))
        summary = res.summary()
        assert summary.num_failed == 1 and summary.worst["status"] == "left_domain"
        assert summary.status_counts == {"left_domain": 1, "successful": 2}
    for method in ("vmap", "batched"):  # diffrax stops there; later saves are inf
        assert np.isinf(results[method].final_ne_error[1])
        assert results["vmap"].summary().worst["index"] == 1
        np.testing.assert_allclose(
            results[method].final_actions[[0, 2]],
            results["linear"].final_actions[[0, 2]],
            atol=1e-6,
        )


def test_summary_save_and_plots(linear_result, tmp_path):
    res = linear_result
    summary = res.save(tmp_path)
    assert summary["num_trajectories"] == 5
    assert summary["fraction_converged"] == float(np.mean(res.converged))
    worst = int(np.argmax(res.final_ne_error))
    assert summary["worst"]["index"] == worst
    np.testing.assert_allclose(summary["worst"]["w0"], res.w0[worst])
    np.testing.assert_allclose(summary["worst"]["adjacency"], nx.Graph.ring(5).adjacency)
    q = summary["quantiles"]["final_ne_error"]
    assert q[0] == res.final_ne_error.min() and q[-1] == res.final_ne_error.max()
    assert json.loads((tmp_path / "summary.json").read_text())["method"] == "linear"
    with np.load(tmp_path / "results.npz") as data:
        np.testing.assert_array_equal(data["final_ne_error"], res.final_ne_error)
        assert data["ne_error"].shape == (5, NUM_SAVES)
    paths = res.save_plots(tmp_path)
    assert {p.name for p in paths} == {"settling_histogram.png", "envelope.png"}
    assert all(p.stat().st_size > 1000 for p in paths)


_KILLED_RUN = """
import sys, time
import jax
jax.config.update("jax_enable_x64", True)
from nejax._ensembles import montecarlo as _montecarlo
sys.path.insert(0, {tests!r})
from montecarlo_helpers import tiny_run

original = _montecarlo._chunk
def slow(*args, **kwargs):
    out = original(*args, **kwargs)
    time.sleep(0.4)  # a chunk that takes a while, so that the run is killed midway
    return out
_montecarlo._chunk = slow
tiny_run(12, chunk_size=2, checkpoint={ckpt!r})
print("finished")
"""


def test_checkpoint_resume_after_kill_is_bit_identical(tmp_path, monkeypatch):
    ckpt = tmp_path / "ckpt"
    script = _KILLED_RUN.format(tests=str(Path(__file__).parent), ckpt=str(ckpt))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 90
    while not (ckpt / "chunk_000001.npz").exists():
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        assert time.monotonic() < deadline, "the checkpointed run wrote no chunk"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in ckpt.glob("chunk_*.npz"))
    assert 2 <= len(done) < 6, done
    assert not list(ckpt.glob("*.tmp"))

    computed = []
    original = _montecarlo._chunk

    def counting(problem, w_all, lo, *args):
        computed.append(lo)
        return original(problem, w_all, lo, *args)

    monkeypatch.setattr(_montecarlo, "_chunk", counting)
    resumed = tiny_run(12, chunk_size=2, checkpoint=ckpt)
    assert len(computed) == 6 - len(done)
    assert all(lo // 2 >= len(done) for lo in computed)
    fresh = tiny_run(12, chunk_size=2)
    for name in ("final_ne_error", "settling_time", "peak_ne_error", "final_consensus_error",
                 "final_actions", "result", "outcome", "w0", "envelope", "worst_ne_error"):
        np.testing.assert_array_equal(getattr(resumed, name), getattr(fresh, name), err_msg=name)
    # Restarting with other arguments is refused.
    with pytest.raises(ValueError, match="holds chunks of a different run"):
        tiny_run(12, chunk_size=2, checkpoint=ckpt, tol=0.5)



def test_more_processes_than_chunks_is_refused(sensor, monkeypatch):
    monkeypatch.setattr(_montecarlo, "process_layout", lambda: (0, 3))
    with pytest.raises(ValueError, match="3 processes but only 1 chunk"):
        _run(sensor, n=2, method="linear")


def test_cli_writes_results_and_plots(tmp_path):
    from nejax._cli.cli import main

    out = tmp_path / "mc"
    argv = ["montecarlo", "sensor_velocity_full", "-n", "5", "--out", str(out), "--quiet",
            "--t1", "10", "--num-saves", "21", "--tol", "0.05"]
    code = main(argv)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_trajectories"] == 5 and summary["method"] == "linear"
    assert code == (0 if summary["fraction_converged"] == 1.0 else 1)
    assert summary["fraction_converged"] == 1.0  # full information converges by t = 10
    with np.load(out / "results.npz") as data:
        assert data["w0"].shape == (5, 5, 2)
        assert np.all(data["final_ne_error"] < 0.05)
    assert {p.name for p in out.glob("*.png")} == {"settling_histogram.png", "envelope.png"}


@pytest.mark.parametrize("method", ["linear", "vmap"])
def test_linear_and_vmap_are_bit_identical_across_chunk_sizes(method):
    runs = [tiny_run(7, chunk_size=c, method=method, keep_ne_error=True) for c in (1, 3, 7)]
    for other in runs[1:]:
        for name in ("final_ne_error", "final_actions", "settling_time", "ne_error",
                     "peak_ne_error", "result", "outcome", "worst_ne_error"):
            np.testing.assert_array_equal(getattr(other, name), getattr(runs[0], name), err_msg=name)
        np.testing.assert_array_equal(other.envelope[[0, 2]], runs[0].envelope[[0, 2]])
        # The geometric mean is a float sum over chunks: equal to roundoff.
        np.testing.assert_allclose(other.envelope[1], runs[0].envelope[1], rtol=1e-14)


def test_batched_agrees_across_chunk_sizes_within_the_tolerance():
    rtol, atol = 1e-6, 1e-8
    runs = [tiny_run(7, chunk_size=c, method="batched", rtol=rtol, atol=atol) for c in (1, 3, 7)]
    scale = np.max(np.abs(runs[0].final_actions))
    for other in runs[1:]:
        diff = np.max(np.abs(other.final_actions - runs[0].final_actions))
        assert diff <= 10 * (rtol * scale + atol), diff
    # ... and the trajectories do depend on the chunk's composition (one step size),
    # which is what the docstring says.
    assert any(np.any(o.final_actions != runs[0].final_actions) for o in runs[1:])


def _priced_cost(i, x, p):
    # J_i = x_i^2 / 2 + 0.1 x_i sum_j x_j - a_i x_i: F = (1.1 I + 0.1 11^T) x - a.
    return 0.5 * x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) - p["a"][i] * x[i, 0]


def test_a_parameter_sweep_matches_single_runs_and_compiles_once():
    base = nx.Game(_priced_cost, num_agents=2, params={"a": jnp.array([1.0, 0.5])})
    prices = jnp.array([[1.0, 0.5], [0.2, -0.3], [2.0, 1.0]])
    agents = nx.Agents(order=1, disturbance=nx.disturbance.constant(1))
    M = 1.0 * np.eye(2) + 0.1 + 0.1 * np.eye(2)
    options = dict(t1=8.0, key=jax.random.PRNGKey(3), num_saves=9, progress=False)
    for method in ("linear", "batched"):
        sweep = nx.montecarlo(base, agents, nx.Box(-1.0, 1.0), 6, params={"a": prices},
                              method=method, **options)
        for k in range(6):
            a = prices[k % 3]
            np.testing.assert_allclose(
                np.linalg.solve(M, np.asarray(a)), np.asarray(sweep.final_actions[k, :, 0]),
                atol=5e-3,
            )
            single = nx.montecarlo(
                nx.Game(_priced_cost, num_agents=2, params={"a": a}), agents,
                sweep.w0[k:k + 1], method=method, **options,
            )
            # `batched` shares one step size per chunk: equal within the tolerance.
            atol = 1e-12 if method == "linear" else 1e-6
            np.testing.assert_allclose(single.final_ne_error, sweep.final_ne_error[k:k + 1],
                                       rtol=0, atol=atol)
        # Other prices, same structure: no new compilation.
        before = _strategies.run_chunk.num_compiled
        nx.montecarlo(base, agents, nx.Box(-1.0, 1.0), 6, params={"a": prices + 0.5},
                      method=method, **options)
        assert _strategies.run_chunk.num_compiled == before


def test_a_fixed_step_converges_to_the_exact_path_and_reuses_the_compilation(
    sensor, linear_result, monkeypatch
):
    """`dt=` integrates with `ConstantStepSize`: on the quadratic sensor game its
    error against the exact linear path shrinks like the step to the solver's order
    (Tsit5: 5), and a run with another step compiles nothing new."""
    counted = eqx.debug.assert_max_traces(_strategies.compute_chunk, max_traces=1)
    monkeypatch.setattr(_strategies, "compute_chunk", counted)
    errors = {}
    for dt in (0.2, 0.1):
        res = _run(sensor, dt=dt, keep_ne_error=True)
        assert res.method == "batched" and np.all(res.status == "successful")
        errors[dt] = np.max(np.abs(res.ne_error - linear_result.ne_error))
    assert errors[0.1] < 1e-4
    # Halving the step divides the error by about 2**5 (at least 2**4 here).
    assert errors[0.2] / errors[0.1] > 16


@pytest.mark.parametrize("accuracy", [1e-4, 1e-7])
def test_accuracy_chooses_a_tolerance_whose_error_is_the_one_asked(
    sensor, linear_result, accuracy
):
    """`accuracy=` picks `rtol = atol` by a pilot on the first chunk (here the whole
    run): the error of the outputs against the exact linear path is within the
    pilot's target `accuracy / 10`, and not orders of magnitude below it."""
    res = _run(sensor, method="batched", accuracy=accuracy, keep_ne_error=True)
    error = max(
        np.max(np.abs(res.ne_error - linear_result.ne_error)),
        np.max(np.abs(res.final_actions - linear_result.final_actions)),
    )
    assert res.step["accuracy"] == accuracy and res.step["rtol"] == res.step["atol"]
    assert accuracy / 1000 < error <= accuracy / 10
    # The pilot's own estimate of the error is the error.
    np.testing.assert_allclose(res.step["measured_error"], error, rtol=0.2)
    assert _run(sensor, method="batched").step == {"rtol": 1e-6, "atol": 1e-8}


def _traces():
    from nejax._core import program as _program

    return sum(s.traces for s in _program.statistics().values())


def _assert_same_results(a, b):
    for field in dataclasses.fields(a):
        if field.name == "wall_time":
            continue
        x, y = getattr(a, field.name), getattr(b, field.name)
        assert jax.tree_util.tree_structure(x) == jax.tree_util.tree_structure(y)
        for u, v in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)):
            same = u == v if isinstance(u, str) else jnp.array_equal(u, v, equal_nan=True)
            assert same, field.name


def test_option_objects_are_the_keyword_forms():
    """`initial=` and `stepsize_controller=` give the keyword forms' results bit for
    bit, from the programs compiled for them: nothing is traced or compiled again."""
    import diffrax
    from helpers import COMPILES

    x0 = np.array([[0.2], [-0.1]])
    tight = dict(rtol=1e-7, atol=1e-9)
    forms = [  # (keyword form, object form)
        (dict(x0=x0, xi0="zero_estimate", **tight),
         dict(initial=nx.InitialConditions(x=x0, xi="zero_estimate"),
              stepsize_controller=diffrax.PIDController(**tight))),
        (dict(x0=x0, dt=0.05),
         dict(initial=nx.InitialConditions(x=x0), dt=0.05,
              stepsize_controller=diffrax.ConstantStepSize())),
        (dict(noise=nx.Noise(gradient=0.05), adaptive=False),
         dict(noise=nx.Noise(gradient=0.05), stepsize_controller=diffrax.ConstantStepSize())),
    ]
    common = dict(n=4, method="auto", keep_ne_error=True)
    for keyword_form, object_form in forms:
        keywords = tiny_run(**common, **keyword_form)
        traces = _traces()
        with COMPILES as compiled:
            objects = tiny_run(**common, **object_form)
        assert compiled.count == 0 and _traces() == traces, keyword_form
        _assert_same_results(objects, keywords)
    assert keywords.method == "sde"


def _montecarlo_option_errors():
    import diffrax

    pid = diffrax.PIDController(rtol=1e-6, atol=1e-8)
    x0 = np.zeros((2, 1))
    return [
        (dict(stepsize_controller=diffrax.ConstantStepSize()), ValueError,
         "the fixed step of the nominal ODE is `dt`; pass `dt=...`"),
        (dict(stepsize_controller=pid, dt=0.1, method="vmap"), ValueError,
         "`dt` fixes the step, but `stepsize_controller` is a `diffrax.PIDController`"),
        (dict(initial=nx.InitialConditions(w=np.zeros((2, 1)))), ValueError,
         "`initial.w` is not used here: this tool draws"),
        (dict(x0=x0, initial=nx.InitialConditions(x=x0)), ValueError,
         "the initial x is given twice, as `x0` and as `initial.x`"),
        (dict(initial=[x0]), TypeError, "`initial` must be a `nejax.InitialConditions`, got list"),
        (dict(stepsize_controller=diffrax.ConstantStepSize), TypeError,
         "must be an instance.*not the class `ConstantStepSize`"),
        (dict(stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8, pcoeff=0.3)),
         ValueError, "not its `pcoeff`"),
        (dict(stepsize_controller=pid, rtol=1e-3), ValueError, "the tolerances are given twice"),
        (dict(stepsize_controller=pid, adaptive=True, noise=nx.Noise(gradient=0.1)),
         ValueError, "`adaptive` and `stepsize_controller` both choose the step"),
    ]


@pytest.mark.parametrize("kwargs, error, match", _montecarlo_option_errors())
def test_option_objects_are_checked(kwargs, error, match):
    with pytest.raises(error, match=match):
        tiny_run(**kwargs)
