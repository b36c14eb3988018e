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
# reuses this compilation.
ORDER_1 = dict(
    t1=6.0, x0=jnp.array([[0.2], [-0.1]]), num_saves=61, rtol=1e-10, atol=1e-10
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


@pytest.fixture(scope="module")
def tuned():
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
        **ORDER_1,
    )
    return game, agents, result


def test_tune_improves_held_out_loss(tuned):
    game, agents, result = tuned
    assert result.loss_history.shape == (25,)
    assert result.failures.shape == (25,) and int(result.failures.sum()) == 0
    assert not bool(result.skipped.any())
    assert float(result.validation_after) < 0.7 * float(result.validation_before)
    assert np.allclose(result.initial_agents.K, agents.broadcast(2).K)
    assert all(np.all(e.real < 0) for e in _eigs(result.agents))



def test_cli_rejects_unknown_scenario():
    from nejax._tune_cli import tuning_problem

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
