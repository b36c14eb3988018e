"""Gain tuning: the admissible parameterisation, the losses, gradients against central
finite differences, and `tune` end to end."""

import re

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.linalg import expm

import nejax as nx
from nejax._tuning import tune as _tune


# A two-agent scalar quadratic game: J_i = x_i^2 / 2 + x_i (x_j / 4 - a_i).
A = jnp.array([1.0, -0.5])


def two_agent_cost(i, x):
    xi = x[i, 0]
    other = jnp.sum(x[:, 0]) - xi
    return 0.5 * xi**2 + xi * (0.25 * other - A[i])


def two_agent_game():
    return nx.Game(two_agent_cost, num_agents=2, dim=1)


def three_agent_game():
    r = jnp.array([[1.0, -1.0], [-1.0, 0.5], [0.5, 1.0]])

    def cost(i, x):
        return x[i] @ x[i] + x[i] @ r[i] + 0.5 * jnp.sum((x[i][None, :] - x) ** 2)

    return nx.Game(cost, num_agents=3, dim=2)


def _eigs(agents):
    """sigma(S_i - K_i D_i) of each agent's unpadded exosystem."""
    out = []
    for i in range(agents.num_agents):
        q, n = agents.exosystem_sizes[i], agents.disturbance_dims[i]
        exo = agents.exosystem(i)
        if exo is None:
            out.append(np.zeros(0))
            continue
        K = np.asarray(agents.K[i, :q, :n])
        out.append(np.linalg.eigvals(np.asarray(exo.S) - K @ np.asarray(exo.D)))
    return out


# ------------------------------------------------------------------ parameterisation


@pytest.fixture(scope="module")
def mixed_agents():
    """Orders 1, 2, 3, 4 with exosystems of different sizes (padded to q = 3)."""
    tones = nx.disturbance.bias_and_tones([2.0])
    return nx.Agents(
        order=[1, 2, 3, 4],
        coefficients=[[], [0.7], [3.0, 2.0], [3.0, 3.0, 1.0]],
        disturbance=[nx.disturbance.constant(2), tones, tones, None],
        observer_poles=[[-2.0, -3.0], [-1.0, -2.0, -4.0], [-0.5, -0.5, -0.5], None],
    )


def test_parameters_reproduce_starting_gains(mixed_agents):
    params = nx.gain_parameters(mixed_agents)
    assert params.observer.shape == (4, 3) and params.prediction.shape == (4, 3)
    back = nx.agents_from_gains(params, mixed_agents)
    assert np.allclose(back.K, mixed_agents.K, atol=1e-9)
    assert np.allclose(back.coefficients, mixed_agents.coefficients, atol=1e-12)
    assert np.allclose(nx.observer_poles(params)[1], [-1.0, -2.0, -4.0])


def test_every_parameter_value_is_admissible(mixed_agents):
    template = nx.gain_parameters(mixed_agents)
    to_agents = jax.jit(nx.agents_from_gains)
    for seed in range(10):
        k1, k2 = jax.random.split(jax.random.key(seed))
        params = eqx.tree_at(
            lambda p: (p.observer, p.prediction),
            template,
            (
                4.0 * jax.random.normal(k1, template.observer.shape),
                4.0 * jax.random.normal(k2, template.prediction.shape),
            ),
        )
        tuned = to_agents(params, mixed_agents)
        for i, eig in enumerate(_eigs(tuned)):
            if tuned.exosystem_sizes[i]:
                assert np.all(eig.real <= -params.margin * 0.99)
        for i, r in enumerate(tuned.orders):
            c = np.asarray(tuned.coefficients[i, : r - 1])
            if r >= 2:
                assert c[-1] > 0
                assert np.all(np.roots(np.concatenate([c[::-1], [1.0]])).real < 0)


def test_parameter_errors():
    with pytest.raises(ValueError, match="are complex; `tune` parameterises real"):
        nx.gain_parameters(
            nx.Agents(
                disturbance=nx.disturbance.sinusoid(1.0),
                observer_poles=[-1 + 1j, -1 - 1j],
            )
        )
    with pytest.raises(ValueError, match=re.escape("must lie left of -`margin`")):
        nx.gain_parameters(
            nx.Agents(disturbance=nx.disturbance.constant(1), observer_poles=[-0.01]),
            margin=0.1,
        )
    with pytest.raises(ValueError, match="has complex roots"):
        nx.gain_parameters(nx.Agents(order=3, coefficients=[0.2, 1.0]))
    with pytest.raises(ValueError, match="must exceed `margin`"):
        nx.gain_parameters(nx.Agents(order=2, b=0.01), margin=0.1)
    with pytest.raises(ValueError, match="no tunable gains"):
        nx.gain_parameters(nx.Agents(order=1))
    with pytest.raises(ValueError, match="`margin` must be positive"):
        nx.gain_parameters(nx.Agents(order=2), margin=0.0)
    with pytest.raises(ValueError, match="`agents` must be a `nejax.Agents`"):
        nx.gain_parameters("agents")
    params = nx.gain_parameters(nx.Agents(order=2), 2)
    with pytest.raises(ValueError, match="`params.prediction` has shape"):
        nx.agents_from_gains(params, nx.Agents(order=3).broadcast(2))
    with pytest.raises(ValueError, match="`params.observer` has shape"):
        p = nx.gain_parameters(nx.Agents(disturbance=nx.disturbance.constant(1)), 2)
        nx.agents_from_gains(
            p, nx.Agents(disturbance=nx.disturbance.constant(2)).broadcast(2)
        )
    with pytest.raises(ValueError, match="holds no gains"):
        nx.agents_from_gains(nx.GainParameters(None, None, 1e-3), nx.Agents())


# ------------------------------------------------------------------ losses


class _Trajectory(eqx.Module):
    ts: jax.Array
    ne_error: jax.Array


def test_losses_match_closed_form():
    # e(t) = e0 exp(-t) on a fine grid: the trapezoid rule reaches the integrals.
    e0, T = 1.5, 4.0
    ts = jnp.linspace(0.0, T, 4001)
    sol = _Trajectory(ts, e0 * jnp.exp(-ts))
    assert np.isclose(
        nx.integral_squared_error(sol), e0**2 * (1 - np.exp(-2 * T)) / 2, rtol=1e-6
    )
    assert np.isclose(
        nx.integral_time_absolute_error(sol), e0 * (1 - (1 + T) * np.exp(-T)), rtol=1e-6
    )
    assert np.isclose(nx.terminal_error(sol), e0**2 * np.exp(-2 * T), rtol=1e-12)
    itse = e0**2 * (0.25 - np.exp(-2 * T) * (T / 2 + 0.25))
    assert np.isclose(nx.integral_time_squared_error(sol), itse, rtol=1e-6)
    assert set(_tune.LOSSES) == {"ise", "itse", "itae", "terminal"}


def test_the_loss_is_exact_where_an_exact_form_exists():
    game, agents = two_agent_game(), order_1_agents(-0.3)
    kind = _tune._loss_kind
    assert kind(game, agents, "ise", "mean", "auto") == "exact"
    assert kind(game, agents, "itse", "worst", "auto") == "exact"
    # ITAE and the terminal error have no quadratic form: simulated.
    assert kind(game, agents, "itae", "mean", "auto") == "simulated"
    assert kind(game, agents, nx.terminal_error, "worst", "auto") == "simulated"
    assert kind(game, agents, "ise", "mean", "simulated") == "simulated"
    no_model = nx.Agents(order=2, disturbance=nx.disturbance.constant(1), internal_model=False)
    assert kind(game, no_model, "ise", "mean", "auto") == "simulated"


def _order_1_exact_ise(poles, w0s, x0, t1, num_saves):
    """The batch ISE of the linear order-1 loop from its matrix exponential.

    x' = -H x + a - K x - xi + w, xi' = K (H x - a), w' = 0 with K = -diag(poles),
    integrated exactly at the save times, then the same trapezoid as the loss.
    """
    H = np.array([[1.0, 0.25], [0.25, 1.0]])
    a = np.asarray(A)
    K = -np.diag(poles)
    M = np.zeros((7, 7))
    M[0:2, 0:2], M[0:2, 2:4], M[0:2, 4:6], M[0:2, 6] = -H - K, -np.eye(2), np.eye(2), a
    M[2:4, 0:2], M[2:4, 6] = K @ H, -K @ a
    x_star = np.linalg.solve(H, a)
    ts = np.linspace(0.0, t1, num_saves)
    losses = []
    for w0 in np.asarray(w0s):
        y0 = np.concatenate([np.asarray(x0)[:, 0], np.zeros(2), w0[:, 0], [1.0]])
        e2 = np.array([np.sum(((expm(M * t) @ y0)[0:2] - x_star) ** 2) for t in ts])
        losses.append(0.5 * np.sum((e2[1:] + e2[:-1]) * np.diff(ts)))
    return np.mean(losses)


# ------------------------------------------------------------------ gradients


def _fd_check(params, value_and_grad):
    """Central differences of the loss along every unconstrained parameter."""
    (value, failed), grad = value_and_grad(params)
    assert int(failed) == 0
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    g = np.asarray(jax.flatten_util.ravel_pytree(grad)[0])
    h = 1e-4
    fd = []
    for k in range(flat.shape[0]):
        e = jnp.zeros_like(flat).at[k].set(h)
        up = value_and_grad(unravel(flat + e))[0][0]
        down = value_and_grad(unravel(flat - e))[0][0]
        fd.append(float(up - down) / (2 * h))
    fd = np.asarray(fd)
    assert np.all(np.isfinite(g)) and np.all(np.abs(fd) > 1e-3)
    rel = np.linalg.norm(g - fd) / np.linalg.norm(fd)
    assert rel < 1e-4, (rel, g, fd)


# The order-1 problem; `tune` below runs with the same structure and options, so it
# reuses this compilation. The save grid is fine (dt = 0.0025), so that the trapezoid
# ISE is within 1e-6 of the exact integral.
ORDER_1 = dict(
    t1=6.0, x0=jnp.array([[0.2], [-0.1]]), num_saves=2401, rtol=1e-10, atol=1e-10
)


def order_1_agents(pole):
    return nx.Agents(
        order=1, disturbance=nx.disturbance.constant(1), observer_poles=[pole]
    )


def test_gradient_matches_finite_differences_order_1():
    game, agents = two_agent_game(), order_1_agents(-1.5)
    params = nx.gain_parameters(agents, 2)
    # Distinct starting gains per agent.
    params = eqx.tree_at(
        lambda p: p.observer, params, params.observer + jnp.array([[0.3], [-0.2]])
    )
    w0s = jax.random.uniform(jax.random.key(1), (4, 2, 1), minval=-1.0, maxval=1.0)
    _fd_check(
        params, lambda p: nx.tuning_loss_and_grad(p, game, agents, w0s, **ORDER_1)
    )
    # The loss is the closed-form one of this linear loop.
    (value, _), _ = nx.tuning_loss_and_grad(params, game, agents, w0s, **ORDER_1)
    poles = np.asarray(nx.observer_poles(params))[:, 0]
    exact = _order_1_exact_ise(
        poles, w0s, ORDER_1["x0"], ORDER_1["t1"], ORDER_1["num_saves"]
    )
    assert np.isclose(value, exact, rtol=1e-7)
    # A failed element (non-finite w(0)) is counted and left out; the others are kept.
    bad = w0s.at[2].set(jnp.nan)
    (value_bad, failed), grad = nx.tuning_loss_and_grad(
        params, game, agents, bad, **ORDER_1
    )
    good = np.asarray(w0s)[[0, 1, 3]]
    exact = _order_1_exact_ise(
        poles, good, ORDER_1["x0"], ORDER_1["t1"], ORDER_1["num_saves"]
    )
    assert int(failed) == 1 and np.isclose(value_bad, exact, rtol=1e-7)


def test_gradient_matches_finite_differences_order_2_partial_information():
    game = three_agent_game()
    agents = nx.Agents(
        order=2,
        b=[0.8, 1.0, 1.3],
        disturbance=nx.disturbance.constant(2),
        observer_poles=[[-1.0, -2.0], [-1.5, -1.5], [-2.0, -1.0]],
    )
    params = nx.gain_parameters(agents)
    w0s = jnp.array([[[0.5, 0.2], [-0.3, -0.5], [0.3, 0.3]]])
    options = dict(
        t1=5.0,
        graphs=nx.Graph.path(3),
        loss="itae",
        num_saves=101,
        rtol=1e-10,
        atol=1e-10,
    )
    _fd_check(
        params, lambda p: nx.tuning_loss_and_grad(p, game, agents, w0s, **options)
    )


# ------------------------------------------------------------------ tune


@pytest.fixture(scope="module", params=["exact", "simulated"])
def tuned(request):
    """The two-agent quadratic game tuned with the exact loss (what `method="auto"`
    picks for it) and through the simulator."""
    game, agents = two_agent_game(), order_1_agents(-0.3)

    def sampler(key):
        return jax.random.uniform(key, (4, 2, 1), minval=-1.0, maxval=1.0)

    result = nx.tune(
        game,
        agents,
        sampler,
        steps=25,
        key=jax.random.key(0),
        optimizer=optax.adam(0.2),
        validation_size=10,
        progress=False,
        method="auto" if request.param == "exact" else "simulated",
        **ORDER_1,
    )
    return game, agents, result


def test_tune_improves_held_out_loss(tuned):
    game, agents, result = tuned
    assert result.loss_history.shape == (25,)
    assert result.failures.shape == (25,) and int(result.failures.sum()) == 0
    assert not bool(result.skipped.any())
    # The held-out loss is simulated on either path.
    assert float(result.validation_after) < 0.7 * float(result.validation_before)
    assert np.allclose(result.initial_agents.K, agents.broadcast(2).K)
    assert all(np.all(e.real < 0) for e in _eigs(result.agents))
    assert result.objective == "mean" and result.validation_statistic == "mean"
    if result.loss_kind == "exact":
        # Each validation checked the exact loss against the simulated one.
        assert result.exact_gap.shape == result.validation_history.shape
        assert np.max(result.exact_gap) < 1e-5  # the trapezoid on dt = 0.0025
    else:
        assert result.exact_gap is None



def test_cli_rejects_unknown_scenario():
    from nejax._cli.tune_cli import tuning_problem

    with pytest.raises(ValueError, match="Unknown scenario 'nope' for `nejax tune`"):
        tuning_problem("nope")


def test_tune_returns_the_best_validated_iterate_and_warns_when_it_rose(tuned):
    game, agents, good = tuned
    # With adam(0.2) the held-out loss falls to the end: the last iterate is kept.
    assert good.best_step == 25 and list(good.validation_steps) == [0, 5, 10, 15, 20, 25]
    assert float(good.validation_after) == good.validation_history.min()

    def sampler(key):
        return jax.random.uniform(key, (4, 2, 1), minval=-1.0, maxval=1.0)

    with pytest.warns(UserWarning, match="the held-out loss rose from"):
        bad = nx.tune(
            game,
            agents,
            sampler,
            steps=6,
            key=jax.random.key(0),
            optimizer=optax.scale(0.5),  # gradient *ascent*: the loss goes up
            validation_size=10,
            validate_every=2,
            progress=False,
            method=good.loss_kind,
            **ORDER_1,
        )
    history = dict(zip(bad.validation_steps.tolist(), bad.validation_history.tolist()))
    assert history[6] > min(history.values())
    assert bad.best_step < 6 and history[bad.best_step] == min(history.values())
    assert float(bad.validation_after) == history[bad.best_step]
    assert float(bad.validation_after) <= float(bad.validation_before)
    # The returned gains are those of the best step: re-validating them gives its loss.
    if bad.best_step == 0:
        np.testing.assert_array_equal(bad.agents.K, bad.initial_agents.K)


# ------------------------------------------------------------------ exact and robust tuning


def test_exact_loss_and_gradient_equal_the_simulated_ones_at_the_start():
    # The same starting point as the finite-difference test: the simulated loss on
    # the fine grid of ORDER_1 (a compiled program shared with that test) against the
    # exact one of `nejax.exact_loss`, which `tune` uses for this quadratic game.
    game, agents = two_agent_game(), order_1_agents(-1.5)
    params = nx.gain_parameters(agents, 2)
    params = eqx.tree_at(
        lambda p: p.observer, params, params.observer + jnp.array([[0.3], [-0.2]])
    )
    w0s = jax.random.uniform(jax.random.key(1), (4, 2, 1), minval=-1.0, maxval=1.0)
    (sim, _), g_sim = nx.tuning_loss_and_grad(params, game, agents, w0s, **ORDER_1)
    (exact, failed), g_exact = nx.tuning_loss_and_grad(
        params, game, agents, w0s, method="exact", **ORDER_1
    )
    assert int(failed) == 0
    assert float(exact) == pytest.approx(float(sim), rel=1e-6)
    g_sim, g_exact = np.asarray(g_sim.observer), np.asarray(g_exact.observer)
    assert np.linalg.norm(g_exact - g_sim) < 1e-5 * np.linalg.norm(g_sim)
    # ... and it is the mean of `nejax.exact_loss` at the w(0).
    quad = nx.exact_loss(
        game, nx.agents_from_gains(params, agents), t1=ORDER_1["t1"], x0=ORDER_1["x0"]
    )
    assert float(exact) == pytest.approx(float(jnp.mean(jax.vmap(quad)(w0s))), rel=1e-12)


# A case built so that the mean and the worst case want different gains: with x(0)
# far from x*, rho(0) = w(0) - K x(0), so a fast observer pays for x(0) in the mean,
# while the worst corner of W pays more for a slow one.
ROBUST = dict(ORDER_1, x0=jnp.array([[2.0], [-2.0]]))
W_ROBUST = nx.Box(jnp.array([[-1.0], [0.5]]), jnp.array([[1.0], [1.5]]))


def _robust_tune(objective, steps=40, progress=False):
    return nx.tune(
        two_agent_game(),
        order_1_agents(-0.3),
        W_ROBUST,
        steps=steps,
        key=jax.random.key(0),
        optimizer=optax.adam(0.2),
        batch_size=4,
        validation_size=10,
        objective=objective,
        progress=progress,
        **ROBUST,
    )


def _exact(agents):
    return nx.exact_loss(two_agent_game(), agents, t1=ROBUST["t1"], x0=ROBUST["x0"])


def test_expected_objective_is_the_mean_of_many_exact_losses(capsys):
    result = _robust_tune("expected", steps=1, progress=True)
    assert result.loss_kind == "exact" and result.objective == "expected"
    said = "".join(capsys.readouterr())
    assert "the exact expectation over W, of the exact 'ise' on [0, 6]" in said
    assert "no simulation in the gradient" in said
    assert "validation (exact training, simulated held-out mean)" in said
    quad = _exact(result.initial_agents)
    expected = float(result.loss_history[0])
    assert expected == pytest.approx(float(quad.expectation(W_ROBUST)), rel=1e-12)
    # Uniform draws (numpy, independent of `Box.sample`): the sample mean of the exact
    # loss is within 4 standard errors, and that error is small.
    rng = np.random.default_rng(0)
    low, high = np.asarray(W_ROBUST.low), np.asarray(W_ROBUST.high)
    samples = rng.uniform(low, high, size=(200_000,) + low.shape)
    values = np.asarray(jax.vmap(quad)(samples))
    error = values.std() / np.sqrt(values.size)
    assert abs(values.mean() - expected) < 4 * error
    assert error < 2e-3 * expected


def test_worst_objective_lowers_the_worst_case_more_than_the_mean_does():
    nominal = _robust_tune("mean")
    robust = _robust_tune("worst")
    assert robust.loss_kind == "exact" and robust.validation_statistic == "max"
    assert robust.inner == "vertex_enumeration" and robust.inner_exact
    game = two_agent_game()

    def worst(agents):
        return nx.worst_case(game, agents, W_ROBUST, t1=ROBUST["t1"], x0=ROBUST["x0"])

    start, after_nominal, after_robust = (
        worst(a) for a in (robust.initial_agents, nominal.agents, robust.agents)
    )
    assert start.exact and after_robust.exact
    # Measured: 9.81 at the start, 3.01 after nominal tuning (3.97 with the draws of
    # the sampler before w(0) was drawn per index), 2.24 after robust tuning.
    assert float(after_robust.value) < 0.8 * float(after_nominal.value)
    assert float(after_nominal.value) < float(start.value)
    # The result's worst case is the exact one, at a vertex, and the simulation of it
    # (the validation) agrees.
    assert float(robust.worst_value) == pytest.approx(float(after_robust.value), rel=1e-9)
    np.testing.assert_allclose(robust.worst_w0, after_robust.w0)
    assert float(robust.validation_after) == pytest.approx(float(robust.worst_value), rel=5e-5)
    assert np.max(robust.exact_gap) < 5e-5  # faster poles: a larger trapezoid error
    # Each wins its own objective: the nominal gains have the lower expected loss.
    assert float(_exact(nominal.agents).expectation(W_ROBUST)) < float(
        _exact(robust.agents).expectation(W_ROBUST)
    )


def test_worst_objective_by_ascent_on_a_non_quadratic_game():
    a = jnp.array([1.0, -0.5])

    def quartic(i, x):
        xi = x[i, 0]
        other = jnp.sum(x[:, 0]) - xi
        return 0.5 * xi**2 + 0.05 * xi**4 + xi * (0.25 * other - a[i])

    game = nx.Game(quartic, num_agents=2, dim=1)
    W = nx.Box(-1.0, 1.0)
    result = nx.tune(
        game,
        order_1_agents(-0.5),
        W,
        steps=4,
        key=jax.random.key(0),
        optimizer=optax.adam(0.2),
        objective="worst",
        num_starts=2,
        validation_size=2,
        progress=False,
        t1=3.0,
        num_saves=31,
        x0=jnp.array([[0.2], [-0.1]]),
    )
    # Not quadratic: simulated, the inner maximum an estimate.
    assert result.loss_kind == "simulated" and result.exact_gap is None
    assert result.inner == "projected_ascent" and result.inner_exact is False
    assert np.all(np.isfinite(np.asarray(result.loss_history)))
    w = np.asarray(result.worst_w0)
    assert np.all((w >= -1.0) & (w <= 1.0))
    assert np.isfinite(float(result.worst_value))
    # The score ranks by the largest held-out or candidate loss, so it bounds the
    # candidates' worst; robust tuning lowered the estimated worst case.
    assert float(result.validation_after) >= float(result.worst_value)
    assert float(result.worst_value) < 0.8 * result.worst_history[0]
    # The worst case, independently: the ISE at the four vertices of W, from scipy's
    # solution of the loop written out below. It is the vertex (-1, 1) for the
    # starting gains (loss 2.9376) and for the tuned ones, where the ascent found it.
    for agents, found in ((result.initial_agents, result.worst_history[0]),
                          (result.agents, result.worst_value)):
        vertices, losses = _quartic_vertex_losses(a, agents)
        k = int(np.argmax(losses))
        assert tuple(vertices[k]) == (-1.0, 1.0) and np.sort(losses)[-2] < 0.6 * losses[k]
        assert float(found) == pytest.approx(losses[k], rel=1e-5)
    np.testing.assert_array_equal(w[:, 0], [-1.0, 1.0])
    assert _quartic_vertex_losses(a, result.initial_agents)[1].max() == pytest.approx(2.9376, abs=1e-4)


def _quartic_vertex_losses(a, agents, t1=3.0, num_saves=31):
    """The ISE (trapezoid on `num_saves` saves, as `"ise"`) at the vertices of
    [-1, 1]^2 of the order-1 internal-model loop of the quartic game above, solved by
    scipy: x' = -F(x) - zeta + w, xi' = K F(x), zeta = K x + xi (S = 0, D = 1),
    x(0) = (0.2, -0.1), xi(0) = 0, with F_i = x_i + 0.2 x_i^3 + x_j / 4 - a_i."""
    import scipy.integrate
    import scipy.optimize

    a = np.asarray(a)
    K = np.asarray(agents.broadcast(2).K).reshape(2)

    def F(x):
        return x + 0.2 * x**3 + 0.25 * x[::-1] - a

    x_star = scipy.optimize.fsolve(F, np.zeros(2), xtol=1e-14)
    ts = np.linspace(0.0, t1, num_saves)
    vertices = np.array([(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)])
    losses = []
    for w in vertices:
        def rhs(t, y, w=w):
            x, xi = y[:2], y[2:]
            return np.concatenate([-F(x) - (K * x + xi) + w, K * F(x)])

        sol = scipy.integrate.solve_ivp(
            rhs, (0.0, t1), [0.2, -0.1, 0.0, 0.0], t_eval=ts, rtol=1e-11, atol=1e-12,
            method="DOP853",
        )
        e2 = np.sum((sol.y[:2].T - x_star) ** 2, axis=1)
        losses.append(np.sum(0.5 * (e2[1:] + e2[:-1]) * np.diff(ts)))
    return vertices, np.array(losses)


# ------------------------------------------------------------------ options as objects


@pytest.mark.parametrize("method", ["auto", "simulated"])
def test_initial_conditions_and_step_size_controller_as_objects(method):
    """`initial=` and `stepsize_controller=` give what `x0=` and `rtol=`, `atol=` give
    (the tolerances are not the defaults, and x(0) is not zero, so a dropped option
    shows)."""
    import diffrax

    solve = {k: v for k, v in ROBUST.items() if k not in ("x0", "rtol", "atol")}
    common = dict(
        steps=2,
        key=jax.random.key(0),
        optimizer=optax.adam(0.2),
        batch_size=4,
        validation_size=10,
        method=method,
        progress=False,
        **solve,
    )
    game, agents = two_agent_game(), order_1_agents(-0.3)
    by_keyword = nx.tune(
        game, agents, W_ROBUST, x0=ROBUST["x0"], rtol=ROBUST["rtol"], atol=ROBUST["atol"],
        **common,
    )
    by_object = nx.tune(
        game,
        agents,
        W_ROBUST,
        initial=nx.InitialConditions(x=ROBUST["x0"]),
        stepsize_controller=diffrax.PIDController(rtol=ROBUST["rtol"], atol=ROBUST["atol"]),
        **common,
    )
    assert by_object.loss_kind == ("exact" if method == "auto" else "simulated")
    np.testing.assert_array_equal(by_object.loss_history, by_keyword.loss_history)
    np.testing.assert_array_equal(
        by_object.validation_history, by_keyword.validation_history
    )
    for a, b in zip(
        jax.tree_util.tree_leaves(by_object.parameters),
        jax.tree_util.tree_leaves(by_keyword.parameters),
    ):
        np.testing.assert_array_equal(a, b)


def test_options_as_objects_errors():
    import diffrax

    def run(**kw):
        nx.tune(
            two_agent_game(), order_1_agents(-0.3), W_ROBUST, steps=1,
            key=jax.random.key(0), t1=1.0, progress=False, **kw,
        )

    x0 = ROBUST["x0"]
    with pytest.raises(ValueError, match="the initial x is given twice, as `x0`"):
        run(x0=x0, initial=nx.InitialConditions(x=x0))
    with pytest.raises(ValueError, match=re.escape("`initial.w` is not used here")):
        run(initial=nx.InitialConditions(w=jnp.zeros((2, 1))))
    with pytest.raises(ValueError, match=re.escape("`initial.law` is not used by `tune`")):
        run(initial=nx.InitialConditions(law=jnp.zeros(2)))
    with pytest.raises(TypeError, match="`initial` must be a `nejax.InitialConditions`"):
        run(initial=dict(x=x0))
    with pytest.raises(ValueError, match=re.escape("`tune` has no fixed step")):
        run(stepsize_controller=diffrax.ConstantStepSize())
    with pytest.raises(ValueError, match="the tolerances are given twice"):
        run(stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8), rtol=1e-7)
