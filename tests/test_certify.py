"""`nejax.certify`: the paper's constants, the observer checks and the exact local test."""

import functools

from helpers import quadratic_game, sensor_cost
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.stats

import nejax as nx


def match_multiset(got, want, tol):
    """Every entry of `want` paired with a distinct entry of `got` within `tol`."""
    got = list(np.asarray(got))
    for w in np.asarray(want):
        k = int(np.argmin([abs(g - w) for g in got]))
        assert abs(got[k] - w) < tol, (w, got[k])
        got.pop(k)
    return got


@functools.cache
def cyclic_game(a):
    """F(x) = Q x + 1 with Q = I + a (C - C^T), C the cyclic shift on 3 agents: mu = 1
    for every a, theta grows with a."""
    Q = np.eye(3)
    for i in range(3):
        Q[i, (i + 1) % 3] += a
        Q[(i + 1) % 3, i] -= a
    return quadratic_game(Q, np.ones(3)), -np.linalg.solve(Q, np.ones(3))


def test_sensor_network_condition_fails_but_loop_converges():
    game = nx.Game(sensor_cost(), num_agents=5, dim=2)
    # F(x) = (M (x) I_2) x + r with M = 12 I - 2 11^T: x* = -(M^-1 (x) I_2) r.
    M = 12.0 * np.eye(5) - 2.0 * np.ones((5, 5))
    r = np.array([[2.0, -2.0], [-2.0, -2.0], [-4.0, 2.0], [2.0, -4.0], [3.0, 3.0]])
    x_star = jnp.asarray(-np.linalg.solve(M, r))
    graph = nx.Graph.ring(5)
    agents = nx.Agents(
        order=1, disturbance=nx.disturbance.constant(2), observer_poles=[-2.0, -2.0]
    )
    cert = nx.certify(game, agents, graph, x_star=x_star)

    # M has eigenvalues 2 and 12; the extended pseudo-gradient's row block is
    # [10, -2, -2, -2, -2] (x) I_2.
    lam2 = 2.0 - 2.0 * np.cos(2 * np.pi / 5)
    assert cert.exact and cert.global_verdict
    assert cert.mu == pytest.approx(2.0, abs=1e-9)
    assert cert.theta == pytest.approx(12.0, abs=1e-9)
    assert cert.theta_extended == pytest.approx(np.sqrt(116.0), abs=1e-9)
    assert cert.lambda2 == pytest.approx(lam2, abs=1e-12)
    assert cert.condition_margin == pytest.approx(2.0 * (lam2 - 12.0) - 144.0, abs=1e-8)
    assert not cert.condition_holds
    assert cert.stable and cert.abscissa < -0.01
    assert "converges to x* globally" in cert.verdict
    assert all(c.ok and c.slowest_pole == pytest.approx(-2.0) for c in cert.agents)
    assert cert.set_aside["exosystem states w (autonomous, decoupled)"] == 10
    assert cert.set_aside["unused own-estimate entries"] == 10
    match_multiset(cert.observer_spectrum, -2.0 * np.ones(10), 1e-6)

    # The Jacobian on the raw state (no change of coordinates) has the certificate's
    # modes plus sigma(S) = 0 for w and zeros for the unused own-estimate blocks.
    A, eq, unravel = nx.loop_jacobian(game, agents, graph, x_star=x_star)
    A = np.asarray(A)
    rest = match_multiset(np.linalg.eigvals(A), cert.spectrum, 1e-6)
    assert len(rest) == 20 and np.max(np.abs(rest)) < 1e-6

    # The simulated loop: converges although the paper's condition fails, and exactly
    # as the linear theory says, at the certificate's rate.
    w0 = jnp.tile(jnp.array([0.5, 0.0]), (5, 1))
    t1 = 12.0 / cert.rate
    sol = nx.simulate(
        game, agents, t1=t1, graph=graph, w0=w0, x_star=x_star, num_saves=101
    )
    assert sol.status == "successful"
    y0 = nx.ClosedLoop(game, agents, graph).initial_state(w0=w0)
    d0 = ravel_pytree(y0)[0] - ravel_pytree(eq)[0]
    for k in (10, 50, 100):
        y = unravel(ravel_pytree(eq)[0] + scipy.linalg.expm(A * float(sol.ts[k])) @ d0)
        np.testing.assert_allclose(sol.actions[k], y.actions, atol=1e-6)
    late = slice(50, None)
    fit = scipy.stats.linregress(
        np.asarray(sol.ts[late]), np.log(np.asarray(sol.ne_error[late]))
    )
    assert fit.slope == pytest.approx(cert.abscissa, rel=0.03)
    assert float(sol.ne_error[-1]) < 1e-4 * float(jnp.max(sol.ne_error))


def test_weak_graph_diverges_and_the_certificate_says_so():
    game, x_star = cyclic_game(3.0)
    agents = nx.Agents(order=1)
    weak = nx.Graph.path(3)
    cert = nx.certify(game, agents, weak, x_star=x_star)
    assert cert.exact and not cert.stable and cert.abscissa > 0.01
    assert cert.mu == pytest.approx(1.0) and not cert.condition_holds
    assert "diverges globally" in cert.verdict

    sol = nx.simulate(
        game, agents, t1=500.0, graph=weak, x0=jnp.zeros(3), x_star=x_star, throw=False
    )
    assert sol.status == "diverged"
    finite = np.isfinite(np.asarray(sol.ne_error))
    assert not finite.all() and finite[:10].all()
    ts, err = np.asarray(sol.ts)[finite], np.asarray(sol.ne_error)[finite]
    keep = ts > ts[-1] / 2
    fit = scipy.stats.linregress(ts[keep], np.log(err[keep]))
    assert fit.slope == pytest.approx(cert.abscissa, rel=0.05)

    # The same game over a strong enough graph: the paper's condition holds, and the
    # exact test agrees.
    strong = nx.Graph(20.0 * np.asarray(nx.Graph.complete(3).adjacency))
    cert = nx.certify(game, agents, strong, x_star=x_star)
    assert cert.lambda2 == pytest.approx(60.0)
    assert cert.condition_holds and cert.stable


def test_non_quadratic_game_gives_labelled_estimates():
    # F_i = 2 x_i + 0.4 x_i^3 + x_j: J_F = [[2 + 1.2 x_1^2, 1], [1, 2 + 1.2 x_2^2]].
    def cost(i, x):
        xi = x[i, 0]
        return xi**2 + 0.1 * xi**4 + xi * x[1 - i, 0]

    game = nx.Game(cost, num_agents=2, dim=1)
    lower, upper = np.array([[-1.0], [-0.5]]), np.array([[0.5], [1.0]])
    cert = nx.certify(
        game, nx.Agents(order=1), region=(lower, upper), x_star=jnp.zeros((2, 1))
    )
    assert not cert.exact and not cert.global_verdict
    np.testing.assert_allclose(cert.region[0], lower)
    np.testing.assert_allclose(cert.region[1], upper)
    assert cert.mu == pytest.approx(1.0, abs=1e-9)  # at x* = 0, the first sample
    # theta = 4.2 at the corner (-1, 1), which is not sampled (the sampled corners
    # give 3.85): the refinement climbs to it.
    assert cert.theta == pytest.approx(4.2, abs=1e-6)
    assert cert.theta_extended == pytest.approx(np.hypot(3.2, 1.0), abs=1e-6)
    assert cert.abscissa == pytest.approx(-1.0)
    assert "locally" in cert.verdict
    assert "estimates over the box region" in str(cert)


def test_observer_and_prediction_checks():
    ramp = nx.disturbance.Exosystem([[0.0, 1.0], [0.0, 0.0]], [[1.0, 0.0]])
    agents = nx.Agents(
        order=[1, 2, 3],
        coefficients=[[], [0.5], [2.0, 1.0]],
        disturbance=[nx.disturbance.sinusoid(2.0), None, ramp],
        observer_poles=[[-1.0, -3.0], None, [-2.0, -2.5]],
    )
    game = quadratic_game(2.0 * np.eye(3), np.ones(3))
    cert = nx.certify(game, agents, x_star=-0.5 * jnp.ones(3))
    a0, a1, a2 = cert.agents
    assert a0.has_disturbance and a0.observable and a0.marginally_stable
    match_multiset(a0.observer_poles, [-1.0, -3.0], 1e-9)
    assert a0.slowest_pole == pytest.approx(-1.0) and a0.ok
    assert not a1.has_disturbance and a1.observer_poles is None
    np.testing.assert_allclose(a1.prediction_roots, [-2.0])  # 0.5 s + 1
    # A ramp (Jordan block at 0) is not marginally stable: d grows like t.
    assert a2.observable and not a2.marginally_stable and not a2.ok
    match_multiset(a2.prediction_roots, [-1.0, -1.0], 1e-6)  # (s + 1)^2
    assert a2.slowest_pole == pytest.approx(-2.0)
    assert "NOT marginally stable" in str(cert)
    # Full information: the condition is mu > 0.
    assert cert.lambda2 is None and cert.condition_holds
    assert cert.condition_margin == pytest.approx(2.0)


def test_report_prints_as_text_and_markdown():
    game, x_star = cyclic_game(0.5)
    cert = nx.certify(
        game,
        nx.Agents(order=1, disturbance=nx.disturbance.constant(1)),
        nx.Graph.ring(3),
        x_star=x_star,
    )
    text = str(cert)
    assert text == repr(cert) and text.startswith("nejax certificate")
    for needle in (
        "mu (strong monotonicity of F)",
        "lambda2(L)",
        "verdict",
        "set aside",
    ):
        assert needle in text
    md = cert._repr_markdown_()
    assert md.startswith("**nejax certificate**") and "| check | value |" in md
    assert md.count("\n|") == len(cert._rows()) + 2
