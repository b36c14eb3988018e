"""One program per shape: value-only variations compile nothing, and with the cache on
a second process loads the programs instead of tracing them (`nejax._core.program`)."""

import json
import os
import subprocess
import sys
import textwrap

import diffrax
from helpers import COMPILES
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import nejax as nx
from nejax._core import program as _program


N = 3
C = jnp.array([1.0, 1.5, 2.0])


def _cost(i, x, p):
    # Non-quadratic (a log utility), with a parameter: Monte-Carlo takes the ODE path.
    return 0.5 * C[i] * x[i, 0] ** 2 + p * x[i, 0] * jnp.sum(x[:, 0]) - jnp.log(1.0 + x[i, 0])


GAME = nx.Game(_cost, num_agents=N, params=jnp.asarray(0.3))
EXO = nx.disturbance.sinusoid(1.0)
X0 = np.full((N, 1), 0.5)
W0 = np.tile([0.2, 0.0], (N, 1))


def _agents(poles=(-1.0, -2.0), internal_model=True, order=1):
    kw = dict(b=1.0) if order == 2 else {}
    return nx.Agents(
        order=order, disturbance=EXO, observer_poles=list(poles),
        internal_model=internal_model, **kw,
    )


def _traces():
    return sum(s.traces for s in _program.statistics().values())


class _NoCompile:
    """Inside: no XLA compilation and no program traced."""

    def __enter__(self):
        self.traces = _traces()
        COMPILES.__enter__()
        return self

    def __exit__(self, *exc):
        COMPILES.__exit__(*exc)
        if exc[0] is None:
            assert COMPILES.count == 0, f"{COMPILES.count} compilations"
            assert _traces() == self.traces, "a program was traced"
        return False


@pytest.fixture(scope="module")
def x_star():
    return GAME.nash_equilibrium()


def test_simulate_value_variations_compile_nothing(x_star):
    base = dict(t1=8.0, graph=nx.Graph.ring(N), x0=X0, x_star=x_star, w0=W0)
    first = nx.simulate(GAME, _agents(), **base)
    variations = {
        "internal_model=False": dict(agents=_agents(internal_model=False)),
        "observer poles": dict(agents=_agents((-3.0, -4.0))),
        "w0": dict(w0=2 * W0),
        "x0": dict(x0=0.3 * X0),
        "xi0": dict(xi0=np.ones((N, 2))),
        "t1": dict(t1=11.0),
        "t0": dict(t0=1.0, t1=9.0),
        "tolerances": dict(rtol=1e-6, atol=1e-7),
        "graph on the same nodes": dict(graph=nx.Graph.complete(N)),
        "game parameters": dict(game=nx.Game(_cost, num_agents=N, params=jnp.asarray(0.1))),
        "divergence bound": dict(divergence_bound=1e3),
    }
    for name, change in variations.items():
        kw = dict(base, **change)
        game = kw.pop("game", GAME)
        agents = kw.pop("agents", _agents())
        with _NoCompile():
            sol = nx.simulate(game, agents, **kw)
        assert sol.succeeded, name
    # The gradient-play baseline is the same program with the flag off: the observer
    # stays at its start and the estimate is not fed back.
    gp = nx.simulate(GAME, _agents(internal_model=False), **base)
    np.testing.assert_array_equal(gp.observer[-1], gp.observer[0])
    assert float(gp.final_ne_error) > 5 * float(first.final_ne_error)  # measured: 7.9x
    # A step size given is data too.
    nx.simulate(GAME, _agents(), dt0=0.01, **base)
    with _NoCompile():
        nx.simulate(GAME, _agents(), dt0=0.02, **base)


def test_gradient_play_flag_matches_the_static_law(x_star):
    """The flag as data gives the same trajectories as before: with the internal
    model off, u = -feedback exactly (the observer never moves)."""
    agents = _agents(internal_model=False)
    sol = nx.simulate(GAME, agents, t1=8.0, graph=nx.Graph.ring(N), x0=X0, w0=W0, x_star=x_star)
    loop = nx.ClosedLoop(GAME, agents, nx.Graph.ring(N))
    y = loop.initial_state(X0, w0=W0)
    dy = loop.vector_field(0.0, y)
    np.testing.assert_array_equal(dy.observer, 0.0)
    assert np.all(np.isfinite(sol.ne_error))


def test_montecarlo_value_variations_compile_nothing(x_star):
    W = nx.Box(np.zeros((N, 2)), np.tile([0.4, 0.0], (N, 1)))
    base = dict(t1=6.0, graphs=nx.Graph.ring(N), x0=X0, x_star=x_star,
                key=jax.random.PRNGKey(0), progress=False, method="batched")
    nx.montecarlo(GAME, _agents(), W, 70, **base)
    variations = {
        "n": dict(n=130),
        "t1 and tol": dict(t1=9.0, tol=1e-4),
        "tolerances": dict(rtol=1e-5, atol=1e-7),
        "x0": dict(x0=0.2 * X0),
        "gains": dict(agents=_agents((-2.0, -3.0))),
        "internal_model=False": dict(agents=_agents(internal_model=False)),
        "graph on the same nodes": dict(graphs=nx.Graph.path(N)),
        "key": dict(key=jax.random.PRNGKey(5)),
    }
    for name, change in variations.items():
        kw = dict(base, **change)
        agents = kw.pop("agents", _agents())
        n = kw.pop("n", 70)
        with _NoCompile():
            result = nx.montecarlo(GAME, agents, W, n, **kw)
        assert result.final_ne_error.shape == (n,), name


def test_montecarlo_samples_depend_on_the_index_only(x_star):
    """Trajectory i's w(0) is drawn from fold_in(fold_in(key, 0), i): a shorter run is
    the start of a longer one, whatever the chunks."""
    W = nx.Box(np.zeros((N, 2)), np.tile([0.4, 0.0], (N, 1)))
    kw = dict(t1=2.0, graphs=nx.Graph.ring(N), x0=X0, x_star=x_star,
              key=jax.random.PRNGKey(3), progress=False, method="batched")
    short = nx.montecarlo(GAME, _agents(), W, 70, **kw)
    long = nx.montecarlo(GAME, _agents(), W, 200, chunk_size=64, **kw)
    np.testing.assert_array_equal(short.w0, long.w0[:70])
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(3), 0), 5)
    np.testing.assert_array_equal(short.w0[5], W.sample(key, 1, (N, 2))[0])


def test_tune_value_variations_compile_nothing(x_star):
    agents = _agents(order=2)
    W = nx.Box(np.zeros((N, 2)), np.tile([0.4, 0.0], (N, 1)))
    kw = dict(graphs=nx.Graph.ring(N), x0=X0, x_star=x_star, key=jax.random.PRNGKey(1),
              progress=False, batch_size=4, validation_size=8)
    first = nx.tune(GAME, agents, W, steps=3, t1=5.0, optimizer=optax.adam(0.05), **kw)
    assert first.gradient == "forward"
    assert first.loss_history.shape == (3,)
    with _NoCompile():
        again = nx.tune(GAME, agents, W, steps=5, t1=7.0, optimizer=optax.adam(0.1), **kw)
    assert again.loss_history.shape == (5,) and np.isfinite(again.validation_after)


def test_forward_sensitivities_match_reverse_mode(x_star):
    """The forward-sensitivity gradient agrees with the reverse-mode gradient of the
    discretised solve to the solver's tolerance."""
    agents = _agents(order=2).broadcast(N)
    params = nx.gain_parameters(agents)
    w0s = np.random.default_rng(0).uniform(0.0, 0.4, (3, N, 2))
    kw = dict(t1=6.0, graphs=nx.Graph.ring(N), x0=X0, x_star=x_star, rtol=1e-9, atol=1e-9,
              xi0="zero_estimate")
    for loss in ("itae", "terminal"):  # a time-weighted integral and a final value
        (v_f, failed_f), g_f = nx.tuning_loss_and_grad(params, GAME, agents, w0s, loss=loss, gradient="forward", **kw)
        (v_r, failed_r), g_r = nx.tuning_loss_and_grad(params, GAME, agents, w0s, loss=loss, gradient="reverse", **kw)
        assert int(failed_f) == int(failed_r) == 0
        assert float(v_f) == pytest.approx(float(v_r), rel=1e-8)
        for a, b in zip(jax.tree_util.tree_leaves(g_f), jax.tree_util.tree_leaves(g_r)):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9 * np.abs(b).max())


def test_forward_gradient_refused_for_a_callable_loss(x_star):
    agents = _agents(order=2).broadcast(N)
    params = nx.gain_parameters(agents)
    with pytest.raises(ValueError, match="`gradient='forward'` needs a built-in loss"):
        nx.tuning_loss_and_grad(
            params, GAME, agents, np.zeros((2, N, 2)), t1=2.0, x_star=x_star,
            loss=lambda sol: sol.ne_error[-1], gradient="forward",
        )


def test_fingerprint_follows_the_costs_not_the_function_object():
    def make(scale):
        def cost(i, x):
            return scale * x[i, 0] ** 2 + x[i, 0] * jnp.sum(x[:, 0])
        return nx.Game(cost, num_agents=2)

    a, b, c = make(1.0), make(1.0), make(2.0)
    tree = lambda g: (g, jnp.zeros((2, 1)))  # noqa: E731
    assert a.costs is not b.costs
    assert _program.fingerprint("p", tree(a)) == _program.fingerprint("p", tree(b))
    assert _program.fingerprint("p", tree(a)) != _program.fingerprint("p", tree(c))
    # Shapes count, values of array inputs do not.
    assert _program.fingerprint("p", (a, jnp.ones((2, 1)))) == _program.fingerprint("p", tree(a))
    assert _program.fingerprint("p", (a, jnp.ones((3, 1)))) != _program.fingerprint("p", tree(a))


def test_describe_refuses_what_it_cannot_pin_down():
    with pytest.raises(_program.Unfingerprintable):
        _program.describe((lambda x: x,))
    # Objects of nejax and its dependencies are described by their fields.
    text = _program.describe((diffrax.Tsit5(), diffrax.PIDController(rtol=1e-3, atol=1e-6)))
    assert "Tsit5" in text and "0.001" in text


def test_runtime_checks_become_nans_while_tracing():
    import equinox as eqx

    def check(x):
        return eqx.error_if(x, x > 1.0, "too big")

    def inside(x):
        return check(x)

    def outside(x):
        return check(x)

    with _program.runtime_checks_as_nan():
        lowered = jax.jit(inside).lower(jnp.asarray(0.5))
    assert "callback" not in lowered.as_text()
    assert np.isnan(lowered.compile()(jnp.asarray(2.0)))
    # Outside the context equinox's default holds: the check raises.
    assert "callback" in jax.jit(outside).lower(jnp.asarray(0.5)).as_text()


_CHILD = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np
    import nejax as nx
    from nejax._core import program as _program
    nx.enable_compilation_cache(sys.argv[1])
    scale = float(sys.argv[2])
    def cost(i, x):
        return scale * x[i, 0] ** 2 + 0.3 * x[i, 0] * jnp.sum(x[:, 0]) - jnp.log(1.0 + x[i, 0])
    game = nx.Game(cost, num_agents=2)
    agents = nx.Agents(disturbance=nx.disturbance.constant(1), observer_poles=[-1.0])
    sol = nx.simulate(game, agents, t1=3.0, x0=np.full((2, 1), 0.5), w0=np.ones((2, 1)))
    stats = _program.statistics()
    print(json.dumps(dict(
        ne=np.asarray(sol.ne_error).tolist(),
        traces={k: v.traces for k, v in stats.items() if v.calls},
        loaded={k: v.loaded for k, v in stats.items() if v.calls},
        stored={k: v.stored for k, v in stats.items() if v.calls},
        unstored={k: v.unstored for k, v in stats.items() if v.unstored},
    )))
    """
)


def _child(cache, scale):
    env = dict(os.environ)
    env.pop("NEJAX_NO_PROGRAM_STORE", None)
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(cache), str(scale)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_programs(tmp_path):
    cold = _child(tmp_path, 1.0)
    assert cold["stored"]["nejax.simulate"] == 1, cold["unstored"]
    assert cold["stored"]["nejax.nash_equilibrium.newton"] == 1, cold["unstored"]
    warm = _child(tmp_path, 1.0)
    assert warm["traces"]["nejax.simulate"] == 0
    assert warm["loaded"]["nejax.simulate"] == 1
    assert warm["traces"]["nejax.nash_equilibrium.newton"] == 0
    assert warm["ne"] == cold["ne"]  # the same program: bit for bit
    # Another cost (a different constant in it) is another program.
    other = _child(tmp_path, 2.0)
    assert other["traces"]["nejax.simulate"] == 1
    assert other["ne"] != cold["ne"]


def test_gains_on_the_host_equal_the_traced_map():
    """`agents_from_gains` on concrete gains runs in numpy (no compiled call); it is
    the traced map's arithmetic."""
    import equinox as eqx

    from nejax._laws import gains as _gains

    agents = nx.Agents(
        order=[1, 2, 3], coefficients=[[], [1.5], [3.0, 2.0]],
        disturbance=[nx.disturbance.sinusoid(1.0), nx.disturbance.constant(2), None],
        observer_poles=[[-1.0, -2.0], [-3.0, -4.0], None],
    )
    params = nx.gain_parameters(agents)
    params = eqx.tree_at(
        lambda p: (p.observer, p.prediction), params,
        (params.observer + 0.3, params.prediction - 0.2),
    )
    host = _gains._host_agents_from_gains(params, agents)
    traced = jax.jit(_gains.traced_agents_from_gains)(params, agents)
    np.testing.assert_allclose(host.K, traced.K, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(host.coefficients, traced.coefficients, rtol=1e-12, atol=1e-14)


def test_zero_estimate_is_one_meaning_everywhere(x_star):
    """`xi0="zero_estimate"` is xi(0) = -K v^{r-1}(0) in `simulate`, `montecarlo` and
    `exact_loss` alike: the disturbance estimate starts at zero."""
    agents = _agents()
    K = np.asarray(agents.broadcast(N).K)
    explicit = -np.einsum("nqm,nm->nq", K, X0)
    kw = dict(t1=4.0, graph=nx.Graph.ring(N), x0=X0, x_star=x_star, w0=W0)
    named = nx.simulate(GAME, agents, xi0="zero_estimate", **kw)
    given = nx.simulate(GAME, agents, xi0=explicit, **kw)
    np.testing.assert_array_equal(named.ne_error, given.ne_error)
    np.testing.assert_allclose(named.disturbance_estimate[0], 0.0, atol=1e-15)
    W = np.stack([W0, 2 * W0])
    mc = dict(t1=4.0, graphs=nx.Graph.ring(N), x0=X0, x_star=x_star, progress=False, method="vmap")
    a = nx.montecarlo(GAME, agents, W, xi0="zero_estimate", **mc)
    b = nx.montecarlo(GAME, agents, W, xi0=explicit, **mc)
    np.testing.assert_array_equal(a.final_ne_error, b.final_ne_error)
    # A quadratic game's exact loss.
    quad = nx.Game(lambda i, x: (x[i, 0] - 1.0) ** 2 + 0.3 * x[i, 0] * jnp.sum(x[:, 0]), num_agents=N)
    e_named = nx.exact_loss(quad, agents, nx.Graph.ring(N), x0=X0, xi0="zero_estimate")
    e_given = nx.exact_loss(quad, agents, nx.Graph.ring(N), x0=X0, xi0=explicit)
    assert float(e_named(W0)) == pytest.approx(float(e_given(W0)), rel=1e-12)
