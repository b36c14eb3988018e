"""Noisy feedback (`nejax.Noise`): the diffusion is the closed loop's own law with the
noise added where it enters, the SDE path reduces to the ODE without noise, and the
Monte-Carlo second moments agree with the exact Lyapunov values of
`nejax.stationary_covariance` within their statistical error.

**The noise semantics are pinned independently of `diffusion_matrix`** (a wrong
intensity there would change the Monte-Carlo and the Lyapunov values alike): by closed
forms written from the documented model ($\\sigma\\,dW$, covariance rate $\\sigma^2$, a
matrix $\\Sigma$ with rate $\\Sigma\\Sigma^\\top$): Ornstein-Uhlenbeck agents
($\\sigma^2 / (2a)$), a damped order-2 agent, the sensor network ($\\tfrac56\\sigma^2$ and
$\\tfrac{15}{28}\\sigma^2$ from the spectrum of its game), communication noise from a
linear SDE built here by hand and scipy's Lyapunov solver; and the sensor network's
Monte-Carlo run is compared with its closed form, not with nejax's Lyapunov value.

**The statistical tests.** Every trajectory starts at the equilibrium (so its mean stays
at $x^*$) and has its own Brownian key, so the trajectories are independent. Each one's
time average of $\\|x - x^*\\|^2$ over $[t_b, t_1]$ is one sample; their mean has the
standard error $s/\\sqrt{n}$ whatever the autocorrelation along a trajectory. The test
asserts the exact stationary value within 3 standard errors (a two-sided test at about
0.3 % false alarms), and that the standard error is below 6 % of the value, so that the
test can fail: an exact value 20 % off would lie more than 3 standard errors away. The
burn-in $t_b$ leaves a transient bias below $10^{-4}$ of the value (checked with the
exact transient $\\operatorname{tr} C\\Sigma(t)C^\\top$), far below the standard error.
"""

import equinox as eqx
from helpers import COMPILES
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
from montecarlo_helpers import TINY_AGENTS, TINY_GAME, TINY_X_STAR
import numpy as np
import pytest
import scipy.linalg
from test_exact import (
    EXOSYSTEMS,
    quadratic_costs,
    random_graph,
    random_quadratic,
    real_rooted,
)

import nejax as nx
from nejax._loop import mismatch as _mismatch, noise as _noise, perturbed as _perturbed


def heterogeneous_loop(seed=0, internal_model=True):
    """A random quadratic game of three agents of action sizes 1, 2, 1 and orders 1, 2,
    1, with a bias-and-two-tones, a tone and a constant disturbance, random observer
    poles and prediction coefficients, on a random weighted graph; and its NE."""
    sizes, orders = (1, 2, 1), (1, 2, 1)
    rng = np.random.default_rng(seed)
    Q, r = random_quadratic(rng, sizes, mu=rng.uniform(2.0, 3.0))
    game = nx.Game(quadratic_costs(sizes), action_sizes=sizes, params=(Q, r))
    exos = [EXOSYSTEMS[e](rng, s) for e, s in zip(("bias_tones", "tone", "constant"), sizes)]
    poles = [list(-rng.uniform(1.5, 3.0, size=d.state_size)) for d in exos]
    agents = nx.Agents(
        order=list(orders),
        coefficients=[real_rooted(rng.uniform(0.3, 0.6, size=o - 1)) for o in orders],
        disturbance=exos,
        observer_poles=poles,
        internal_model=internal_model,
    )
    graph = random_graph(rng, len(sizes))
    return game, agents, graph, Q, r, -np.linalg.solve(Q, r)


def random_state(loop, rng):
    template = loop.initial_state()
    flat, unravel = ravel_pytree(template)
    return unravel(jnp.asarray(rng.normal(size=flat.shape)))


def flat(tree):
    return np.asarray(ravel_pytree(tree)[0])


@eqx.filter_jit
def field(loop, y):
    """The flattened vector field at `y` (one compiled call, not op by op)."""
    return ravel_pytree(loop.vector_field(0.0, y))[0]


@eqx.filter_jit
def response(loop, channel, eta, y):
    return ravel_pytree(_noise.channel_response(loop, channel, eta, y))[0]


# --------------------------------------------------------------------------------------
# The diffusion is the law with the noise added where it enters.


@pytest.mark.parametrize("internal_model", [True, False])
def test_gradient_noise_is_a_shift_of_the_measured_gradient(internal_model):
    # Measuring F(x) + eta is playing the game F(x) = Q x + r + eta.
    game, agents, graph, Q, r, _ = heterogeneous_loop(internal_model=internal_model)
    rng = np.random.default_rng(1)
    eta = rng.normal(size=Q.shape[0])
    shifted = nx.Game(quadratic_costs((1, 2, 1)), action_sizes=(1, 2, 1), params=(Q, r + eta))
    loop, loop_shifted = nx.ClosedLoop(game, agents, graph), nx.ClosedLoop(shifted, agents, graph)
    y = random_state(loop, rng)
    expected = np.asarray(field(loop_shifted, y)) - np.asarray(field(loop, y))
    got = np.asarray(response(loop, "gradient", jnp.asarray(eta), y))
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_actuation_noise_enters_like_a_disturbance_on_the_input():
    # With constant exosystems (S = 0, D = I) a disturbance w enters exactly where an
    # actuation noise does: x^(r) = u + d.
    game, _, graph, Q, _, _ = heterogeneous_loop()
    agents = nx.Agents(
        order=[1, 2, 1],
        disturbance=[nx.disturbance.constant(s) for s in (1, 2, 1)],
        observer_poles=[[-1.0], [-1.0, -2.0], [-3.0]],
    )
    loop = nx.ClosedLoop(game, agents, graph)
    rng = np.random.default_rng(2)
    eta = rng.normal(size=Q.shape[0])
    y = random_state(loop, rng)
    y = eqx_set_w(y, jnp.zeros_like(y.exosystem))
    w = game.flat_to_padded(jnp.asarray(eta))  # (N, m) = (N, q): w_i = d_i
    expected = np.asarray(field(loop, eqx_set_w(y, w))) - np.asarray(field(loop, y))
    got = np.asarray(response(loop, "actuation", jnp.asarray(eta), y))
    np.testing.assert_allclose(got, expected, atol=1e-12)


def eqx_set_w(y, w):
    return eqx.tree_at(lambda s: s.exosystem, y, w)


def test_communication_noise_is_noise_on_each_broadcast():
    # Reference: order-1 agents without internal model, written out. Agent j
    # broadcasts gamma^j + eta_j; e_i = sum_j a_ij (gamma^i - gamma^j - eta_j);
    # x_i' = -(grad_i J_i(gamma^i) + [e_i]_i); the others' estimates' = -[e_i]_{-i}.
    game, _, graph, Q, r, _ = heterogeneous_loop()
    agents = nx.Agents(order=1, internal_model=False)
    loop = nx.ClosedLoop(game, agents, graph)
    rng = np.random.default_rng(3)
    N, n = game.num_agents, game.num_actions
    eta = rng.normal(size=(N, n))
    y = random_state(loop, rng)
    stacked = np.asarray(loop.stacked_predictions(y))
    a = np.asarray(graph.adjacency)
    e = a.sum(1)[:, None] * stacked - a @ (stacked + eta)
    own = loop.own_block_mask()
    grads = stacked @ Q.T + r  # row i: F at agent i's estimates
    actions = -(grads[own] + e[own])
    estimates = -np.where(own, 0.0, e)
    got = loop.vector_field(0.0, y)
    response = _noise.channel_response(loop, "communication", jnp.asarray(eta.reshape(-1)), y)
    got_actions = game.padded_to_flat(got.actions + response.actions)
    np.testing.assert_allclose(np.asarray(got_actions), actions, atol=1e-12)
    np.testing.assert_allclose(np.asarray(got.estimates + response.estimates), estimates, atol=1e-12)


def test_intensity_forms_scalar_per_agent_and_matrix():
    game, agents, graph, _, _, _ = heterogeneous_loop()
    loop = nx.ClosedLoop(game, agents, graph)
    sigma = np.array([0.1, 0.2, 0.3])
    per_agent = _noise.channel_matrix(nx.Noise(gradient=sigma), "gradient", loop)
    np.testing.assert_allclose(np.diag(np.asarray(per_agent)), [0.1, 0.2, 0.2, 0.3])
    comm = _noise.channel_matrix(nx.Noise(communication=sigma), "communication", loop)
    np.testing.assert_allclose(np.diag(np.asarray(comm)), np.repeat(sigma, 4))
    M = np.arange(8.0).reshape(4, 2)
    noise = nx.Noise(gradient=0.5, communication=sigma, actuation=M)
    np.testing.assert_allclose(np.asarray(_noise.channel_matrix(noise, "actuation", loop)), M)
    template = loop.initial_state()
    G = np.asarray(eqx.filter_jit(_noise.diffusion_matrix)(loop, noise, template))
    assert G.shape == (flat(template).shape[0], 4 + 12 + 2)
    assert _noise.noise_size(noise, loop) == 18


# --------------------------------------------------------------------------------------
# The exact second moments.


def scalar_game(a):
    """Decoupled scalar agents $J_i = a_i x_i^2 / 2 + x_i$: $F(x) = a \\odot x + 1$."""
    a = jnp.asarray(a)
    return nx.Game(lambda i, x: 0.5 * a[i] * x[i, 0] ** 2 + x[i, 0], num_agents=a.shape[0])


def test_ornstein_uhlenbeck_closed_forms():
    # Order 1, no internal model: dx_i = -(a_i x_i + 1) dt - dG_i + dA_i with the
    # gradient noise G and the actuation noise A, independent. Agent i is an OU
    # process; with the covariance rate R of the total noise,
    # E[(x - x*)(x - x*)^T] = R_ij / (a_i + a_j), and from a deterministic start agent
    # i's variance is R_ii (1 - e^{-2 a_i t}) / (2 a_i). A matrix M on the gradient
    # (M dW: rate M M^T, correlating the agents; not M^T M) and one intensity per agent
    # on the actuation (rate diag(s^2)); scalars are pinned below.
    a = np.array([1.5, 0.5])
    M = np.array([[0.3, -0.1, 0.2], [0.1, 0.4, 0.0]])
    s_a = np.array([0.2, 0.4])
    cov = nx.stationary_covariance(
        scalar_game(a), nx.Agents(order=1), None, nx.Noise(gradient=M, actuation=s_a),
        x_star=-1.0 / a[:, None],
    )
    rate = M @ M.T + np.diag(s_a**2)
    np.testing.assert_allclose(np.asarray(cov.ne_covariance), rate / (a[:, None] + a), rtol=1e-10)
    ts = np.array([0.0, 0.3, 2.0])
    want = np.sum(np.diag(rate)[:, None] * (1 - np.exp(-2 * a[:, None] * ts)) / (2 * a[:, None]), 0)
    np.testing.assert_allclose(np.asarray(cov.transient_mean_square(ts)), want, rtol=1e-10, atol=1e-14)


def test_an_unstable_loop_is_flagged_under_jit():
    # a_0 = -1: agent 0's x' = x - 1 runs away: no stationary law and no steady state.
    # Called on concrete values both refuse it (test_errors.py); under jit, where they
    # cannot raise, they flag it and return NaN.
    game, agents = scalar_game([-1.0, 0.5]), nx.Agents(order=1)
    noise = nx.Noise(gradient=0.1)

    @eqx.filter_jit
    def traced(x):
        cov = nx.stationary_covariance(game, agents, None, noise, x_star=x)
        return cov, nx.frequency_response(game, agents, None, [0.0, 1.0], x_star=x)

    cov, fr = traced(jnp.array([[1.0], [-2.0]]))
    assert not bool(cov.stable) and np.all(np.isnan(np.asarray(cov.ne_covariance)))
    assert not bool(fr.stable) and np.all(np.isnan(np.asarray(fr.H)))


def test_order_two_agent_closed_form():
    # Order 2, no internal model: v' = -(F(x + b v) + v / b) + noise, i.e.
    # x'' + (a b + 1 / b) x' + a x = sigma W' for the actuation noise (and -sigma W'
    # for the gradient noise): stationary Var(x) = sigma^2 / (2 a (a b + 1 / b)).
    a, b, s_g, s_a = np.array([1.5, 0.5]), 0.7, 0.2, 0.3
    cov = nx.stationary_covariance(
        scalar_game(a), nx.Agents(order=2, b=b), None, nx.Noise(gradient=s_g, actuation=s_a),
        x_star=-1.0 / a[:, None],
    )
    want = (s_g**2 + s_a**2) / (2 * a * (a * b + 1 / b))
    np.testing.assert_allclose(np.asarray(cov.ne_covariance), np.diag(want), rtol=1e-10, atol=1e-14)


def sensor_unit_mean_squares():
    """The sensor network's stationary E||x - x*||^2 per unit intensity, by hand.

    Per axis $F(x) = Q x + r$ with $Q = (2 + 2N) I - 2\\,1 1^\\top$ ($N = 5$; eigenvalues
    12 four times and 2), the two axes alike. Gradient noise: the observer error obeys
    $\\dot\\rho = -K\\rho$ whatever the feedback, so each mode $\\lambda$ of $Q$ is the
    OU process $dx = -\\lambda x\\,dt - \\sigma\\,dW$ with or without the internal
    model: $\\sigma^2 / (2\\lambda)$. Actuation noise, internal model ($K = 2$):
    $\\dot x = -\\lambda x + \\rho + \\sigma\\dot W$, $\\dot\\rho = -K\\rho - K\\sigma\\dot W$,
    the transfer function $\\sigma s / ((s + \\lambda)(s + K))$, whose variance is
    $\\sigma^2 / (2(\\lambda + K))$; gradient play: $\\sigma^2 / (2\\lambda)$."""
    lam = np.linalg.eigvalsh(12.0 * np.eye(5) - 2.0 * np.ones((5, 5)))
    k = 2.0
    gradient = 2 * np.sum(1 / (2 * lam))
    return {
        ("gradient", "internal_model"): gradient,
        ("gradient", "gradient_play"): gradient,
        ("actuation", "internal_model"): 2 * np.sum(1 / (2 * (lam + k))),
        ("actuation", "gradient_play"): gradient,
    }


def test_sensor_network_unit_mean_squares_closed_form():
    unit = sensor_unit_mean_squares()
    np.testing.assert_allclose(unit["gradient", "internal_model"], 5 / 6, rtol=1e-14)
    np.testing.assert_allclose(unit["actuation", "internal_model"], 15 / 28, rtol=1e-14)
    sc = nx.scenarios.sensor_network(1, "full")
    for scheme in ("internal_model", "gradient_play"):
        for channel, other in (("gradient", "actuation"), ("actuation", "gradient")):
            noise = nx.Noise(**{channel: 1.0, other: 0.0})  # one structure: one compile
            cov = nx.stationary_covariance(sc.game, sc.agents[scheme], None, noise, x_star=sc.x_star)
            np.testing.assert_allclose(
                float(cov.mean_square_ne_error), unit[channel, scheme], rtol=1e-9,
                err_msg=f"{channel} noise, {scheme}",
            )


def test_communication_noise_against_a_hand_built_lyapunov_equation():
    # Three scalar order-1 agents without internal model on a weighted triangle. The
    # state is the stacked estimates G (G[i, i] = x_i, agent i's own action). From the
    # documented law, with agent j broadcasting G[j] + sigma_j W'_j (n noises per
    # sender): e_i = sum_j a_ij (G[i] - G[j] - sigma_j W'_j), every entry of G[i]
    # moves by -e_i, and the own entry also by -(Q G[i] + r)_i - s_g W'^g_i +
    # (S_a W'^a)_i. So vec(G)' = M vec(G) + c + B W' with M = -(L kron I) - P (P the
    # game's rows on the own entries), and Var = the Lyapunov solution (scipy).
    N = 3
    Q = np.array([[2.0, 0.3, -0.2], [0.4, 2.5, 0.1], [-0.1, 0.2, 1.8]])
    r = np.array([0.5, -1.0, 0.2])
    adj = np.array([[0.0, 1.0, 0.5], [1.0, 0.0, 2.0], [0.5, 2.0, 0.0]])
    s_c, s_g = np.array([0.1, 0.3, 0.2]), 0.2
    S_a = np.array([[0.1, 0.0], [0.2, -0.1], [0.0, 0.3]])
    L = np.diag(adj.sum(1)) - adj
    own = [i * N + i for i in range(N)]
    P = np.zeros((N * N, N * N))
    for i in range(N):
        P[own[i], i * N : (i + 1) * N] = Q[i]
    M = -np.kron(L, np.eye(N)) - P
    assert np.max(np.linalg.eigvals(M).real) < 0
    B_comm = np.kron(adj, np.eye(N)) @ np.diag(np.repeat(s_c, N))
    B_grad = np.zeros((N * N, N))
    B_act = np.zeros((N * N, 2))
    B_grad[own, range(N)] = -s_g
    B_act[own] = S_a
    B = np.concatenate([B_comm, B_grad, B_act], axis=1)
    X = scipy.linalg.solve_continuous_lyapunov(M, -B @ B.T)
    want = X[np.ix_(own, own)]

    from helpers import quadratic_game

    noise = nx.Noise(gradient=s_g, communication=s_c, actuation=S_a)
    x_star = -np.linalg.solve(Q, r)
    cov = nx.stationary_covariance(quadratic_game(Q, r), nx.Agents(order=1), nx.Graph(adj), noise, x_star=x_star)
    np.testing.assert_allclose(np.asarray(cov.ne_covariance), want, rtol=1e-9, atol=1e-14)



def test_stationary_covariance_solves_the_lyapunov_equation_under_jit_vmap_and_grad():
    game, agents, graph, _, _, x_star = heterogeneous_loop()
    noise = nx.Noise(gradient=0.2, communication=0.1, actuation=[0.1, 0.2, 0.3])
    cov = nx.stationary_covariance(game, agents, graph, noise, x_star=x_star)
    A, B, X = (np.asarray(v) for v in (cov.A, cov.B, cov.state))
    assert cov.exact and bool(cov.stable)
    np.testing.assert_allclose(A @ X + X @ A.T + B @ B.T, 0.0, atol=1e-12)
    # The transient starts at 0 and reaches the stationary value.
    ts = np.array([0.0, 1.0, 200.0])
    tr = np.asarray(cov.transient_mean_square(ts))
    assert abs(tr[0]) < 1e-12 and 0 < tr[1] < tr[2]
    np.testing.assert_allclose(tr[2], float(cov.mean_square_ne_error), rtol=1e-10)

    # Quadratic in the intensity; vmap over it; grad of the stationary mean square
    # (on the tiny loop: small programs).
    from nejax._analysis.linear_response import _stationary_covariance

    loop = nx.ClosedLoop(TINY_GAME, TINY_AGENTS)
    x_flat = jnp.asarray(TINY_X_STAR).reshape(-1)

    def mean_square(s):
        return _stationary_covariance(loop, nx.Noise(gradient=s), x_flat, True).mean_square_ne_error

    values = jax.vmap(mean_square)(jnp.array([0.1, 0.2]))
    np.testing.assert_allclose(values[1], 4.0 * values[0], rtol=1e-10)
    np.testing.assert_allclose(jax.grad(mean_square)(0.2), 2.0 * values[1] / 0.2, rtol=1e-8)


# --------------------------------------------------------------------------------------
# The SDE path (one compilation for the tiny game, shared by the tests below).




def tiny_sde(sigma, key, w0=((0.5,), (-0.3,)), **kw):
    """`sigma`: the gradient intensity, or a `Noise` of that structure."""
    noise = sigma if isinstance(sigma, nx.Noise) else nx.Noise(gradient=sigma)
    return nx.simulate(
        TINY_GAME, TINY_AGENTS, t1=4.0, num_saves=41, noise=noise, key=key,
        w0=np.asarray(w0), **kw,
    )


def test_without_noise_the_sde_path_is_the_ode_and_converges_at_order_two():
    ode = nx.simulate(
        TINY_GAME, TINY_AGENTS, t1=4.0, num_saves=41, w0=np.array([[0.5], [-0.3]]),
        x_star=TINY_X_STAR, rtol=1e-12, atol=1e-12,
    )
    key = jax.random.PRNGKey(0)
    # `nejax.Noise` refuses a zero intensity (that is `noise=None`, see test_errors.py);
    # set past its check, a zero runs the SDE solver on the drift alone, in the program
    # of the noisy runs below (the intensity is data).
    zero = eqx.tree_at(lambda n: n.gradient, nx.Noise(gradient=1.0), jnp.zeros(()))
    tiny_sde(zero, key, dt0=0.05, x_star=TINY_X_STAR)  # compiles
    errors = []
    for dt0 in (0.02, 0.01):
        with COMPILES as compiled:
            sde = tiny_sde(zero, key, dt0=dt0, x_star=TINY_X_STAR)
        assert compiled.count == 0  # the step is data: one program for every step
        assert sde.status == "successful"
        assert float(sde.stats["dt"]) == dt0
        errors.append(np.max(np.abs(np.asarray(sde.actions) - np.asarray(ode.actions))))
        np.testing.assert_allclose(np.asarray(sde.disturbance), np.asarray(ode.disturbance), atol=1e-13)
    assert errors[1] < 1e-4 and 3.5 < errors[0] / errors[1] < 4.5, errors  # order 2


def test_a_key_is_a_path():
    a, b, c = (tiny_sde(0.3, jax.random.PRNGKey(k), dt0=0.02, x_star=TINY_X_STAR) for k in (0, 0, 1))
    assert np.array_equal(np.asarray(a.actions), np.asarray(b.actions))
    assert np.max(np.abs(np.asarray(a.actions) - np.asarray(c.actions))) > 1e-3


def test_montecarlo_noise_does_not_depend_on_the_chunk_size(tmp_path):
    W = np.array([[[0.5], [-0.3]], [[0.1], [0.2]], [[0.0], [0.0]], [[-0.4], [0.3]]])
    noise = nx.Noise(gradient=0.3)
    options = dict(
        t1=4.0, num_saves=41, key=jax.random.PRNGKey(3), x_star=TINY_X_STAR,
        noise=noise, dt0=0.02, progress=False,
    )
    small = nx.montecarlo(TINY_GAME, TINY_AGENTS, W, chunk_size=2, **options)
    whole = nx.montecarlo(TINY_GAME, TINY_AGENTS, W, chunk_size=4, checkpoint=tmp_path, **options)
    assert small.method == "sde" and list(small.status) == ["successful"] * 4
    for name in ("final_ne_error", "peak_ne_error", "final_actions"):
        assert np.array_equal(getattr(small, name), getattr(whole, name)), name
    a, b = small.noise_statistics, whole.noise_statistics
    assert np.array_equal(a.stationary_mean_square_per_trajectory, b.stationary_mean_square_per_trajectory)
    np.testing.assert_allclose(a.mean_square, b.mean_square, rtol=1e-12)
    # Trajectory i's noise is fold_in(fold_in(key, 2), i): simulate reproduces it.
    key_2 = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(3), 2), 2)
    one = nx.simulate(
        TINY_GAME, TINY_AGENTS, t1=4.0, num_saves=41, w0=W[2], x_star=TINY_X_STAR,
        noise=noise, key=key_2, dt0=0.02,
    )
    np.testing.assert_allclose(float(one.ne_error[-1]), small.final_ne_error[2], rtol=1e-9)
    # The checkpoint resumes with the same noise, and refuses another intensity.
    again = nx.montecarlo(TINY_GAME, TINY_AGENTS, W, chunk_size=4, checkpoint=tmp_path, **options)
    assert np.array_equal(again.final_ne_error, whole.final_ne_error)
    other = dict(options, noise=nx.Noise(gradient=0.31))
    with pytest.raises(nx.CheckpointError):
        nx.montecarlo(TINY_GAME, TINY_AGENTS, W, chunk_size=4, checkpoint=tmp_path, **other)
    # Statuses as for ODEs: noise that throws the actions out of the cost's domain
    # (x_i < 2) stops those trajectories, which the statistics then leave out.
    wild = nx.montecarlo(
        TINY_GAME, TINY_AGENTS, W, chunk_size=2, **dict(options, noise=nx.Noise(gradient=30.0))
    )
    assert set(wild.status) == {"left_domain"}
    assert wild.noise_statistics.num_stationary == 0 and wild.noise_statistics.count[-1] == 0
    summary = whole.save(tmp_path / "out")
    assert summary["noise"]["stationary_rms"] == b.stationary_rms
    saved = np.load(tmp_path / "out" / "results.npz")
    assert np.array_equal(saved["stationary_mean_square"], b.stationary_mean_square_per_trajectory)


def test_the_default_step_resolves_the_fastest_mode_and_lands_on_the_saves():
    # The tiny loop's modes: -1.3 and -1.1 (the game), -1 twice (the observer).
    loop = nx.ClosedLoop(TINY_GAME, TINY_AGENTS)
    y0 = loop.initial_state(TINY_X_STAR)
    flat0, unravel = ravel_pytree(y0)
    plant = _mismatch.model_plant(loop)

    @jax.jit
    def steps(y):
        drift = lambda t, z, a: ravel_pytree(loop.vector_field(t, unravel(z)))[0]  # noqa: E731
        rho = _perturbed.spectral_radius_bound(jax.jacfwd(lambda z: drift(0.0, z, None))(y))
        return rho, _perturbed.fixed_step(drift, y, plant, 0.0, 4.0, 40, None)

    rho, dt = (float(v) for v in steps(flat0))
    assert 1.3 <= rho < 1.3 * 1.2  # an upper bound, close to the spectral radius
    assert dt * rho <= _perturbed.STEP_SAFETY and np.isclose(0.1 / dt, round(0.1 / dt))


# --------------------------------------------------------------------------------------
# Monte-Carlo against the exact stationary second moment.


def assert_inside_three_standard_errors(result, cov, burn_in, exact=None):
    """`exact`: the stationary mean square (default: `cov`'s)."""
    stats = result.noise_statistics
    exact = float(cov.mean_square_ne_error) if exact is None else exact
    mean, se = stats.stationary_mean_square, stats.stationary_mean_square_stderr
    assert stats.num_stationary == result.num_trajectories
    # The transient left at the burn-in is negligible against the statistical error.
    assert float(cov.mean_square_ne_error - cov.transient_mean_square(burn_in)) < 1e-4 * exact < 0.1 * se
    assert se < 0.06 * exact, "too few samples: the test could not fail"
    assert abs(mean - exact) < 3.0 * se, (mean, se, exact)
    return mean, se, exact


def test_sensor_network_mean_square_matches_the_closed_form():
    # The Monte-Carlo run against the closed form of sensor_unit_mean_squares (the
    # gradient and actuation noises are independent: their mean squares add), not
    # against nejax's own Lyapunov value: a wrong diffusion fails here.
    sc = nx.scenarios.sensor_network(1, "full")
    agents = sc.agents["internal_model"]
    noise = nx.Noise(gradient=0.3, actuation=0.2)
    cov = nx.stationary_covariance(sc.game, agents, None, noise, x_star=sc.x_star)
    unit = sensor_unit_mean_squares()
    exact = 0.3**2 * unit["gradient", "internal_model"] + 0.2**2 * unit["actuation", "internal_model"]
    np.testing.assert_allclose(float(cov.mean_square_ne_error), exact, rtol=1e-9)
    eq = nx.ClosedLoop(sc.game, agents).equilibrium(sc.x_star)
    result = nx.montecarlo(
        sc.game, agents, np.zeros((16, 5, 2)), t1=10.0, num_saves=101, burn_in=4.0,
        key=jax.random.PRNGKey(0), x0=sc.x_star, xi0=eq.observer, x_star=sc.x_star,
        noise=noise, progress=False,
    )
    mean, se, exact = assert_inside_three_standard_errors(result, cov, 4.0, exact)
    low, high = result.noise_statistics.band(3.0)
    inside = (low[40:] <= exact) & (exact <= high[40:])
    assert inside.mean() > 0.9  # the per-time band, mostly


def test_heterogeneous_game_mean_square_matches_the_lyapunov_value():
    game, agents, graph, _, _, x_star = heterogeneous_loop()
    rng = np.random.default_rng(0)
    noise = nx.Noise(
        gradient=0.2, communication=[0.1, 0.2, 0.1], actuation=0.1 * rng.normal(size=(4, 2))
    )
    cov = nx.stationary_covariance(game, agents, graph, noise, x_star=x_star)
    loop = nx.ClosedLoop(game, agents, graph)
    eq = loop.equilibrium(x_star)
    result = nx.montecarlo(
        game, agents, np.zeros((32, 3, loop.agents.exosystem_size)), t1=20.0,
        num_saves=101, burn_in=8.0, graphs=graph, key=jax.random.PRNGKey(1),
        x0=x_star, xi0=eq.observer, estimates0=np.tile(x_star, (3, 1)), x_star=x_star,
        noise=noise, progress=False,
    )
    assert_inside_three_standard_errors(result, cov, 8.0)
