"""The exact tools for any law whose closed loop is affine (`nejax._analysis.affine_loop`):
`exact_loss`, `stationary_covariance` and `frequency_response` through the regulator
equations, against the paper's law's own error coordinates, closed forms and
simulation."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nejax as nx
from nejax._analysis import exact as _exact, linear_response as _linear_response
from nejax._analysis.affine_loop import affine_structure
from nejax._loop.closed_loop import ClosedLoop


G = np.array([[2.0, 1.0], [1.0, 2.0]])  # a potential game, eigenvalues 1 and 3
C = np.array([1.0, -1.0])


def quadratic(G=G, c=C):
    G, c = jnp.asarray(G), jnp.asarray(c)

    def cost(i, x):
        xf = x[:, 0]
        return 0.5 * G[i, i] * xf[i] ** 2 + xf[i] * (G[i] @ xf - G[i, i] * xf[i]) + c[i] * xf[i]

    return nx.Game(cost, num_agents=G.shape[0])


class IntegralPlay(nx.AbstractLaw):
    """PI pseudo-gradient play in full information, u = -k_p g - z, z' = k_I g + bias:
    the integral rejects constant disturbances; a `bias` moves its rest point off x*."""

    plant: nx.Plant
    log_gains: jax.Array
    bias: float = eqx.field(static=True, default=0.0)

    def init(self, ctx, plant, given):
        return jnp.zeros_like(plant.actions) if given is None else jnp.asarray(given)

    def evaluation_points(self, ctx, t, state, plant, received, profile):
        return jnp.broadcast_to(profile, (ctx.num_agents, ctx.num_actions))

    def rhs(self, ctx, t, state, plant, measured, received):
        kp, ki = jnp.exp(self.log_gains)
        return ki * measured.gradient + self.bias, -kp * measured.gradient - state

    def equilibrium(self, ctx, x_star):
        return jnp.zeros_like(x_star)

    def parameters(self):
        return self.log_gains

    def with_parameters(self, params):
        return eqx.tree_at(lambda law: law.log_gains, self, params)


def integral_play(bias=0.0):
    plant = nx.Plant(order=1, disturbance=nx.disturbance.constant(1))
    return IntegralPlay(plant, jnp.log(jnp.array([1.0, 2.0])), bias)


X0 = np.array([[1.0], [-0.5]])


@pytest.mark.parametrize("graph", [None, nx.Graph.path(2)])
def test_the_papers_law_through_the_regulator_equations_is_its_error_coordinates(graph):
    """The general path, run on `nejax.Agents`, gives the losses, covariance and
    frequency response of the paper's error coordinates to round-off: two
    derivations, one answer (the partial-information loop also has unused own blocks,
    which the general path must prune)."""
    game = quadratic()
    agents = nx.Agents(order=2, b=1.0, disturbance=nx.disturbance.sinusoid(1.0))
    loop = ClosedLoop(game, agents, graph)
    start = loop.initial_state(X0)
    for loss, t1 in (("ise", None), ("itse", 7.0)):
        paper = nx.exact_loss(game, agents, graph, x0=X0, loss=loss, t1=t1)
        general = _exact.law_exact_loss(
            loop, start, _exact._horizon(t1), jnp.asarray(loss == "itse"), "test"
        )
        assert int(paper.status) == int(general.status) == 0
        np.testing.assert_allclose(general.M, paper.M, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(general.m, paper.m, rtol=1e-12, atol=1e-13)
        assert float(general.c) == pytest.approx(float(paper.c), rel=1e-12)
    x_star = game.nash_equilibrium()
    x_flat = game.to_flat(x_star)
    structure = affine_structure(loop, loop.equilibrium(x_star))
    noise = nx.Noise(gradient=0.2, actuation=0.1)
    paper = nx.stationary_covariance(game, agents, graph, noise)
    general = _linear_response._stationary_covariance(loop, noise, x_flat, True, structure)
    np.testing.assert_allclose(general.ne_covariance, paper.ne_covariance, rtol=1e-12, atol=1e-15)
    omegas = jnp.asarray([0.0, 0.5, 1.0, 2.0])
    paper = nx.frequency_response(game, agents, graph, omegas)
    general, _ = _linear_response._frequency_response(loop, omegas, x_flat, True, structure)
    np.testing.assert_allclose(general.H, paper.H, rtol=1e-12, atol=1e-14)


def test_an_integral_law_rejects_the_disturbance_and_its_exact_loss_is_simulated():
    """A law written by a user (not `nejax.Agents`): its integral is an internal model
    of constants, the regulator equations find that it rejects them, and the exact
    ISE as a form in w(0) is the simulated one at random w(0)."""
    game, law = quadratic(), integral_play()
    quad = nx.exact_loss(game, law, x0=X0)
    assert quad.reason.startswith("converged")
    assert np.max(np.abs(quad.M)) > 1e-3  # w(0) matters for the transient
    x_star = game.nash_equilibrium()
    w0s = np.random.default_rng(3).uniform(-1.0, 1.0, (3, 2, 1))
    for w0 in w0s:
        sol = nx.simulate(game, law, t1=60.0, x0=X0, w0=w0, x_star=x_star, rtol=1e-12,
                          atol=1e-12, num_saves=24001)
        assert float(sol.ne_error[-1]) < 1e-10  # rejected
        # The simulated ISE is a trapezoid rule on the saves: O(dt^2), 2e-6 here.
        assert float(quad(w0)) == pytest.approx(float(nx.integral_squared_error(sol)), rel=1e-5)


def test_heavy_ball_exact_tools_are_the_closed_forms():
    """The heavy ball x' = p, p' = -beta p - F(x) (`nejax.laws.InertialGradient`):
    its ISE is the simulated one; with a constant disturbance and no internal model
    it is not rejected (finite only at w(0) = 0); under gradient noise of intensity
    sigma its stationary covariance is sigma^2 / (2 beta) G^{-1}; a constant
    disturbance d leaves x - x* = beta G^{-1} d, the frequency response at 0."""
    game, beta, sigma = quadratic(), 2.0, 0.3
    law = nx.laws.InertialGradient(nx.Plant(order=1), damping=beta)
    quad = nx.exact_loss(game, law, x0=X0)
    sol = nx.simulate(game, law, t1=40.0, x0=X0, rtol=1e-11, atol=1e-11, num_saves=4001)
    assert float(quad(np.zeros(quad.m.shape))) == pytest.approx(
        float(nx.integral_squared_error(sol)), rel=1e-7
    )
    disturbed = nx.laws.InertialGradient(
        nx.Plant(order=1, disturbance=nx.disturbance.constant(1)), damping=beta
    )
    quad = nx.exact_loss(game, disturbed, x0=X0)
    assert int(quad.status) == _exact.NOT_REJECTED
    assert float(quad(np.zeros((2, 1)))) == pytest.approx(float(nx.integral_squared_error(sol)), rel=1e-7)
    assert float(quad(np.ones((2, 1)))) == np.inf
    cov = nx.stationary_covariance(game, law, None, nx.Noise(gradient=sigma))
    assert cov.exact
    np.testing.assert_allclose(cov.ne_covariance, sigma**2 / (2 * beta) * np.linalg.inv(G), rtol=1e-10)
    response = nx.frequency_response(game, disturbed, None, [0.0, 1.0])
    assert response.exact
    np.testing.assert_allclose(response.H[0].real, beta * np.linalg.inv(G), rtol=1e-10, atol=1e-12)
    assert np.all(np.abs(response.H[1]) < np.abs(response.H[0]))


def test_a_law_that_settles_off_the_nash_equilibrium_has_an_infinite_loss():
    game = quadratic()
    quad = nx.exact_loss(game, integral_play(bias=0.3), x0=X0)
    assert int(quad.status) == _exact.NOT_AT_NASH
    assert "not at the Nash equilibrium" in quad.reason
    assert float(quad(np.zeros((2, 1)))) == np.inf


def test_the_exact_loss_of_a_law_is_differentiable_and_vmaps_in_its_parameters():
    game, law = quadratic(), integral_play()
    w0 = np.array([[0.4], [-0.2]])

    def loss(p):
        return nx.exact_loss(game, law.with_parameters(p), x0=X0)(w0)

    p = law.parameters()
    h = 1e-6
    numeric = [(loss(p.at[k].add(h)) - loss(p.at[k].add(-h))) / (2 * h) for k in range(2)]
    # Inside the caller's jit: the host-side checks run on a generic concrete point.
    np.testing.assert_allclose(jax.jit(jax.grad(loss))(p), numeric, rtol=1e-5)
    ps = jnp.stack([p, p + 0.1, p - 0.2])
    np.testing.assert_allclose(jax.jit(jax.vmap(loss))(ps), [loss(q) for q in ps], rtol=1e-10)


def test_exact_tools_say_which_law_they_cannot_serve():
    game = quadratic()
    es = nx.laws.ExtremumSeeking(
        nx.Plant(order=1), amplitudes=[0.1, 0.1], frequencies=[20.0, 27.0], gains=[4.0, 4.0]
    )
    with pytest.raises(ValueError, match="`exact_loss` needs a time-invariant closed loop, but `ExtremumSeeking` depends on time"):
        nx.exact_loss(game, es)
    with pytest.raises(ValueError, match="`stationary_covariance` needs a time-invariant closed loop"):
        nx.stationary_covariance(game, es, None, nx.Noise(gradient=0.1))

    class Saturated(IntegralPlay):
        def rhs(self, ctx, t, state, plant, measured, received):
            return jnp.zeros_like(state), -jnp.tanh(measured.gradient)

    saturated = Saturated(nx.Plant(order=1), jnp.zeros(2))
    with pytest.raises(ValueError, match="`exact_loss` needs an affine closed loop, but `Saturated` on this game is not affine"):
        nx.exact_loss(game, saturated)

    class Clocked(IntegralPlay):
        def rhs(self, ctx, t, state, plant, measured, received):
            return jnp.zeros_like(state), -(1.0 + 0.5 * jnp.sin(t)) * measured.gradient

    with pytest.raises(ValueError, match="`Clocked` declares `autonomous = True`, but its right-hand side changes with time"):
        nx.exact_loss(game, Clocked(nx.Plant(order=1), jnp.zeros(2)))
    with pytest.raises(ValueError, match="`xi0` and `estimates0` are the paper's law's initial states; `IntegralPlay` starts from `law0`"):
        nx.exact_loss(game, integral_play(), xi0=np.zeros((2, 1)))
    with pytest.raises(ValueError, match="`law0` is the initial state of a law other than `nejax.Agents`"):
        nx.exact_loss(game, nx.Agents(order=1), law0=np.zeros((2, 1)))


def test_the_exact_worst_case_of_a_law_is_the_largest_vertex_loss():
    """`worst_case` takes an affine law's exact loss (`method="auto"` finds it affine):
    on a box the maximum of the convex quadratic form is at a vertex, the best of the
    four corners evaluated one by one."""
    game, law = quadratic(), integral_play()
    W = nx.Box(-0.5 * np.ones((2, 1)), np.array([[0.5], [1.0]]))
    worst = nx.worst_case(game, law, W, x0=X0)
    assert worst.exact and worst.method == "vertex_enumeration"
    quad = nx.exact_loss(game, law, x0=X0)
    corners = [np.array([[a], [b]]) for a in (-0.5, 0.5) for b in (-0.5, 1.0)]
    values = [float(quad(c)) for c in corners]
    assert float(worst.value) == pytest.approx(max(values), rel=1e-12)
    np.testing.assert_allclose(worst.w0, corners[int(np.argmax(values))])
    es = nx.laws.ExtremumSeeking(
        nx.Plant(order=1), amplitudes=[0.1, 0.1], frequencies=[20.0, 27.0], gains=[4.0, 4.0]
    )
    with pytest.raises(ValueError, match="`worst_case\\(method='exact'\\)` needs a time-invariant closed loop"):
        nx.worst_case(game, es, W, method="exact")


def test_exact_loss_takes_the_initial_conditions_as_one_object():
    game, law = quadratic(), integral_play()
    law0 = np.array([[0.1], [0.2]])
    by_keywords = nx.exact_loss(game, law, x0=X0, law0=law0)
    by_object = nx.exact_loss(game, law, initial=nx.InitialConditions(x=X0, law=law0))
    assert float(by_object.c) == float(by_keywords.c)
    np.testing.assert_array_equal(by_object.m, by_keywords.m)
    with pytest.raises(ValueError, match="`initial.w` is not used here"):
        nx.exact_loss(game, law, initial=nx.InitialConditions(w=np.zeros((2, 1))))
