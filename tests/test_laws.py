"""Agent laws beyond the paper's (`nejax.AbstractLaw`, `nejax.laws`): every tool takes
them, and each law does what its paper states."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.stats

import nejax as nx


# A quadratic game F(x) = G x + c with G's eigenvalues 1 +- 2i: monotone (gradient
# play converges) but not a potential game.
G_COMPLEX = np.array([[1.0, 2.0], [-2.0, 1.0]])
# A potential game: G symmetric positive definite (eigenvalues 1 and 3).
G_REAL = np.array([[2.0, 1.0], [1.0, 2.0]])
C = np.array([1.0, -1.0])


def quadratic(G, c=C):
    G, c = jnp.asarray(G), jnp.asarray(c)

    def cost(i, x):
        xf = x[:, 0]
        return 0.5 * G[i, i] * xf[i] ** 2 + xf[i] * (G[i] @ xf - G[i, i] * xf[i]) + c[i] * xf[i]

    return nx.Game(cost, num_agents=G.shape[0])


def heavy_ball_abscissa(G, beta):
    """The largest real part of the roots of s^2 + beta s + lambda, lambda in sigma(G)."""
    roots = [np.roots([1.0, beta, lam]) for lam in np.linalg.eigvals(G)]
    return float(max(np.max(r.real) for r in roots))


def test_the_papers_law_is_a_law():
    agents = nx.Agents(order=2, b=1.0, disturbance=nx.disturbance.constant(1))
    assert isinstance(agents, nx.AbstractLaw)
    assert isinstance(agents.plant, nx.Plant) and agents.plant.orders == (2,)


@pytest.mark.parametrize("beta", [1.5, 2.5])
def test_heavy_ball_spectrum_is_the_closed_form(beta):
    """s^2 + beta s + lambda = 0 for every eigenvalue a + ib of G: stable iff
    b^2 < beta^2 a (here 4 < beta^2): certify's spectrum, by automatic
    differentiation of the law, is that closed form, and the simulation agrees."""
    game = quadratic(G_COMPLEX)
    law = nx.laws.InertialGradient(nx.Plant(order=1), damping=beta)
    x_star = game.nash_equilibrium()
    np.testing.assert_allclose(np.asarray(x_star)[:, 0], -np.linalg.solve(G_COMPLEX, C), atol=1e-12)
    cert = nx.certify(game, law, x_star=x_star)
    assert cert.abscissa == pytest.approx(heavy_ball_abscissa(G_COMPLEX, beta), abs=1e-12)
    assert cert.stable == (beta > 2.0) and cert.condition_holds is None
    assert "not applicable" in str(cert)
    sol = nx.simulate(game, law, t1=40.0, x0=np.zeros((2, 1)), x_star=x_star, throw=False)
    late = np.asarray(sol.ne_error[100:])
    slope = scipy.stats.linregress(np.asarray(sol.ts[100:]), np.log(late)).slope
    # The error's envelope grows or decays at the abscissa's rate.
    assert slope == pytest.approx(cert.abscissa, abs=0.02)


def test_nesterov_damping_diverges_with_complex_eigenvalues():
    """Paek (arXiv:2602.16982): with Nesterov's damping r / t, an eigenvalue of G off
    the non-negative real axis makes the equilibrium unstable, where gradient play
    converges."""
    game = quadratic(G_COMPLEX)
    x_star = game.nash_equilibrium()
    law = nx.laws.InertialGradient(nx.Plant(order=1), damping=3.0, nesterov=True)
    sol = nx.simulate(game, law, t1=40.0, x0=np.zeros((2, 1)), x_star=x_star, throw=False)
    errors = np.asarray(sol.ne_error)
    assert sol.status == "diverged" or errors[-1] > 1e3 * errors[0]
    gradient_play = nx.Agents(internal_model=False)
    gp = nx.simulate(game, gradient_play, t1=40.0, x0=np.zeros((2, 1)), x_star=x_star)
    assert float(gp.final_ne_error) < 1e-7  # e^{-40} of 0.63, to the solver tolerance


def test_nesterov_damping_decays_like_t_to_the_minus_three_halves():
    """Paek: for a diagonalizable G with positive real eigenvalues and r = 3, the error
    decays like t^(-3/2) (the envelope of its Bessel modes)."""
    game = quadratic(G_REAL)
    x_star = game.nash_equilibrium()
    law = nx.laws.InertialGradient(nx.Plant(order=1), damping=3.0, nesterov=True, t0=1.0)
    ts = np.geomspace(20.0, 400.0, 400)
    sol = nx.simulate(game, law, t1=400.0, ts=ts, x0=np.zeros((2, 1)), x_star=x_star, rtol=1e-10, atol=1e-12)
    errors = np.asarray(sol.ne_error)
    # The envelope: the running maximum over each oscillation, on a log-log scale.
    windows = np.array_split(np.arange(ts.size), 20)
    t_peak = np.array([ts[w][np.argmax(errors[w])] for w in windows])
    peak = np.array([errors[w].max() for w in windows])
    slope = scipy.stats.linregress(np.log(t_peak), np.log(peak)).slope
    assert slope == pytest.approx(-1.5, abs=0.1)


Q_ES = np.array([[2.0, 0.5], [0.3, 1.5]])


def _extremum_seeking(a, k=4.0, washout=1.0):
    return nx.laws.ExtremumSeeking(
        nx.Plant(order=1), amplitudes=[a, a], frequencies=[20.0, 27.0], gains=[k, k],
        washout=washout,
    )


def test_extremum_seeking_settles_in_an_order_a_squared_neighbourhood():
    """Frihauf, Krstic and Basar (Theorem 1, quadratic games): the actions settle
    around x*, their mean-square error O(a^2): the dither's sum a_i^2 / 2 plus a
    smaller ripple; halving a divides it by four. (Measured: 1.002 a^2 for both
    amplitudes. Without the washout filter the demodulated mean of J_i leaves a
    ripple of size k J / omega in the estimate whatever a: 1.11 a^2 and 1.43 a^2.)"""
    game = quadratic(Q_ES, c=[-1.0, -1.0])
    x_star = game.nash_equilibrium()
    mean_square = {}
    for a in (0.1, 0.05):
        sol = nx.simulate(game, _extremum_seeking(a), t1=80.0, num_saves=4001, x0=np.zeros((2, 1)),
                          x_star=x_star, rtol=1e-9, atol=1e-11)
        late = np.asarray(sol.ne_error)[np.asarray(sol.ts) > 60.0]
        mean_square[a] = float(np.mean(late**2))
        assert mean_square[a] == pytest.approx(2 * a**2 / 2, rel=0.02)
    assert mean_square[0.1] / mean_square[0.05] == pytest.approx(4.0, rel=0.02)


def test_extremum_seeking_converges_at_the_averaged_rate():
    """The averaged system, d x_hat / dt = -(k a / 2) grad J(x_hat), predicts the rate
    at which the estimate converges."""
    game = quadratic(Q_ES, c=[-1.0, -1.0])
    x_star = np.asarray(game.nash_equilibrium())[:, 0]
    law = _extremum_seeking(0.1, k=4.0)
    predicted = law.averaged_rate(Q_ES)
    sol = nx.simulate(game, law, t1=40.0, num_saves=2001, x0=np.zeros((2, 1)), rtol=1e-9, atol=1e-11)
    ts = np.asarray(sol.ts)
    estimate = np.asarray(sol.actions[:, :, 0]) - 0.1 * np.sin(np.array([20.0, 27.0]) * ts[:, None])
    error = np.linalg.norm(estimate - x_star, axis=1)
    # Before the estimate's ripple (about 3e-3 here) floors the error: measured -0.2536
    # against the averaged system's -0.2578.
    window = (ts > 5.0) & (ts < 15.0)
    slope = scipy.stats.linregress(ts[window], np.log(error[window])).slope
    assert slope == pytest.approx(predicted, rel=0.05)


def test_every_tool_takes_a_law():
    game = quadratic(G_REAL)
    law = nx.laws.InertialGradient(nx.Plant(order=1, disturbance=nx.disturbance.constant(1)), damping=2.0)
    W = nx.Box(np.zeros((2, 1)), 0.2 * np.ones((2, 1)))
    x_star = game.nash_equilibrium()
    mc = nx.montecarlo(game, law, W, 70, t1=15.0, key=jax.random.PRNGKey(0), x_star=x_star, progress=False)
    # No internal model: a constant disturbance d on the plant's input needs the
    # velocity p = -d at rest, so F(x) = -beta p = beta d (beta = 2).
    offsets = np.linalg.norm(2.0 * np.linalg.solve(G_REAL, np.asarray(mc.w0)[:, :, 0].T).T, axis=1)
    np.testing.assert_allclose(mc.final_ne_error, offsets, rtol=1e-3)
    assert mc.method == "linear" and np.all(mc.status == "successful")
    # tune: forward sensitivities, in the law's own parameters, agree with reverse mode.
    w0s = np.asarray(mc.w0[:3])
    params = law.parameters()
    (vf, _), gf = nx.tuning_loss_and_grad(params, game, law, w0s, t1=8.0, x_star=x_star, gradient="forward", rtol=1e-9, atol=1e-9)
    (vr, _), gr = nx.tuning_loss_and_grad(params, game, law, w0s, t1=8.0, x_star=x_star, gradient="reverse", rtol=1e-9, atol=1e-9)
    assert float(vf) == pytest.approx(float(vr), rel=1e-8)
    assert float(gf) == pytest.approx(float(gr), rel=1e-5)
    result = nx.tune(game, law, W, steps=3, t1=8.0, key=jax.random.PRNGKey(1), x_star=x_star,
                     optimizer=optax.adam(0.1), batch_size=4, validation_size=4, progress=False)
    assert isinstance(result.agents, nx.laws.InertialGradient) and result.gradient == "forward"
    # Noise enters where the library meets the law.
    noisy = nx.simulate(game, law, t1=4.0, x_star=x_star, noise=nx.Noise(gradient=0.1), key=jax.random.PRNGKey(2))
    assert noisy.succeeded


def test_law_errors_name_the_law_and_what_is_missing():
    game = quadratic(G_REAL)

    class Forgetful(nx.AbstractLaw):
        plant: nx.Plant

        def init(self, ctx, plant, given):
            return jnp.zeros((ctx.num_agents, 1))

        def evaluation_points(self, ctx, t, state, plant, received, profile):
            return jnp.broadcast_to(profile, (ctx.num_agents, ctx.num_actions))

        def rhs(self, ctx, t, state, plant, measured, received):
            return state, jnp.zeros((ctx.num_agents, 3))  # u of the wrong shape

    with pytest.raises(ValueError, match=r"`Forgetful.rhs` must return the input u of shape \(N, m\) = \(2, 1\)"):
        nx.simulate(game, Forgetful(nx.Plant()), t1=1.0)
    with pytest.raises(ValueError, match="`Forgetful` declares no tunable parameters"):
        nx.tune(game, Forgetful(nx.Plant()), nx.Box(0.0, 1.0), steps=1, t1=1.0, key=jax.random.PRNGKey(0))
    law = nx.laws.InertialGradient(nx.Plant(), damping=1.0)
    with pytest.raises(ValueError, match="`tune\\(method='exact'\\)`"):
        nx.tune(game, law, nx.Box(0.0, 1.0), steps=1, t1=1.0, key=jax.random.PRNGKey(0), method="exact")
    with pytest.raises(ValueError, match="InertialGradient is a full-information law"):
        nx.simulate(game, law, t1=1.0, graph=nx.Graph.path(2))
    es = _extremum_seeking(0.1)
    with pytest.raises(ValueError, match="`ExtremumSeeking` depends on time"):
        nx.certify(game, es)
    with pytest.raises(ValueError, match="`xi0` is an initial condition of the paper's law"):
        nx.simulate(game, law, t1=1.0, xi0=np.zeros((2, 1)))
