"""`nejax.exact_loss` and `nejax.solve_lyapunov`: exact quadratic losses of the closed
loop of a quadratic game, checked against simulation of the same closed loop.

The reference integrates `ClosedLoop.vector_field` (what `nejax.simulate` integrates)
with two extra states, $\\int \\|x - x^*\\|^2$ and $\\int t \\|x - x^*\\|^2$, by Dopri8
at `rtol = atol = 1e-12`, so it holds no quadrature error. Infinite horizons are
checked through the semigroup property of the time-invariant loop:
$\\ell_\\infty(y_0) = \\int_0^T (\\text{simulated}) + \\ell_\\infty(y(T))$, with
$y(T)$ the simulated state (for the ITSE the tail is
$\\mathrm{ITSE}(y(T)) + T\\,\\mathrm{ISE}(y(T))$).
"""

import functools

import diffrax
import equinox as eqx
from helpers import quadratic_game
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import nejax as nx


RTOL = 1e-9  # exact vs simulated (the brief asks for 1e-6; they agree to ~1e-13)
FD_RTOL = 1e-6  # gradients vs central finite differences


# --------------------------------------------------------------------------------------
# The reference: the closed loop simulated with the integrals as extra states.


@eqx.filter_jit
def _simulate_integrals(loop, initial, x_star_flat, t1):
    game = loop.game
    y0 = loop.initial_state(**initial)

    def field(t, y, args):
        state, _, _ = y
        e2 = jnp.sum((game.padded_to_flat(state.actions) - x_star_flat) ** 2)
        return loop.vector_field(t, state), e2, t * e2

    zero = jnp.zeros((), x_star_flat.dtype)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Dopri8(),
        0.0,
        t1,
        None,
        (y0, zero, zero),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
        saveat=diffrax.SaveAt(t1=True),
        max_steps=100_000,
    )
    return jax.tree_util.tree_map(lambda a: a[-1], sol.ys)


def simulated(game, agents, graph, t1, x_star, **initial):
    """`(ISE, ITSE, final conditions)` on $[0, t_1]$ from `ClosedLoop.initial_state`."""
    loop = nx.ClosedLoop(game, agents, graph)
    initial = {k: np.asarray(v, float) for k, v in initial.items()}
    x_star = np.asarray(x_star, float).reshape(-1)
    state, ise, itse = _simulate_integrals(loop, initial, x_star, float(t1))
    return float(ise), float(itse), conditions_of(loop, state)


def conditions_of(loop, state):
    """The keyword initial conditions that reproduce a `LoopState` (numpy)."""
    game = loop.game
    state = jax.tree_util.tree_map(np.asarray, state)
    idx, mask = game.padded_index()

    def profile(padded):  # (N, m) padded actions -> profile
        return padded[mask].reshape(game.profile_shape)

    out = dict(x0=profile(state.actions), xi0=state.observer, w0=state.exosystem)
    if loop.agents.max_order > 1:
        out["v0"] = np.stack(
            [
                profile(state.derivatives[:, k])
                for k in range(state.derivatives.shape[1])
            ]
        )
    if state.estimates is not None:
        n_a = game.num_agents
        out["estimates0"] = state.estimates.reshape((n_a,) + game.profile_shape)
    return out


def exact(game, agents, graph, w0, **kwargs):
    return float(nx.exact_loss(game, agents, graph, **kwargs)(w0))


def assert_rel(a, b, rtol=RTOL):
    assert abs(a - b) <= rtol * abs(b), (a, b, abs(a - b) / abs(b))


def check_against_simulation(game, agents, graph, T, x_star, xi0, **initial):
    """Finite horizon [0, T] and infinite horizon (semigroup) for ISE and ITSE."""
    w0 = initial.pop("w0")
    conditions = dict(initial, w0=w0)
    if isinstance(xi0, str):  # the reference builds xi(0) = -K v^{r-1}(0) itself
        conditions["xi0"] = zero_estimate_observer(game, agents, initial)
    else:
        conditions["xi0"] = xi0
    ise, itse, final = simulated(game, agents, graph, T, x_star, **conditions)
    kw = dict(initial, xi0=xi0)
    assert_rel(exact(game, agents, graph, w0, t1=T, **kw), ise)
    assert_rel(exact(game, agents, graph, w0, t1=T, loss="itse", **kw), itse)
    w_T = final.pop("w0")
    tail_ise = exact(game, agents, graph, w_T, **final)
    tail_itse = exact(game, agents, graph, w_T, loss="itse", **final)
    assert tail_ise > 1e-8 * ise  # the tail is not negligible: a real check
    assert_rel(exact(game, agents, graph, w0, **kw), ise + tail_ise)
    assert_rel(
        exact(game, agents, graph, w0, loss="itse", **kw),
        itse + tail_itse + T * tail_ise,
    )
    return ise


def zero_estimate_observer(game, agents, initial):
    """$\\xi_i(0) = -K_i v_i^{r-1}(0)$, written out in numpy."""
    agents = agents.broadcast(game.num_agents)
    x0 = np.asarray(initial["x0"]).reshape(-1)
    v0 = initial.get("v0")
    v0 = np.zeros((agents.max_order - 1,) + x0.shape) if v0 is None else v0
    xi = np.zeros((game.num_agents, agents.exosystem_size))
    for i, (o, s) in enumerate(zip(game.offsets, game.action_sizes)):
        r = agents.orders[i]
        if r == 1:
            top = x0[o : o + s]
        else:
            top = np.asarray(v0[r - 2]).reshape(-1)[o : o + s]
        xi[i] = -np.asarray(agents.K[i, :, :s]) @ top
    return xi


# --------------------------------------------------------------------------------------
# Random heterogeneous quadratic games.


def random_quadratic(rng, sizes, mu):
    """$Q = \\mu I + C C^\\top / n + A$, $A$ antisymmetric with zero diagonal blocks:
    strongly monotone with symmetric diagonal blocks."""
    n = sum(sizes)
    C = rng.normal(size=(n, n))
    A = rng.normal(size=(n, n))
    A = A - A.T
    o = 0
    for s in sizes:
        A[o : o + s, o : o + s] = 0.0
        o += s
    return mu * np.eye(n) + C @ C.T / n + 0.5 * A, rng.normal(size=n)


def random_graph(rng, n):
    """A random spanning tree plus every other pair with probability 0.5, weights in
    [1, 3], with every ordered pair in its edge list (one compilation per size)."""
    order = rng.permutation(n)
    a = np.zeros((n, n))
    for k in range(1, n):
        parent = order[rng.integers(k)]
        a[order[k], parent] = a[parent, order[k]] = 1.0
    extra = np.triu(rng.random((n, n)) < 0.5, 1)
    a = np.maximum(a, extra + extra.T)
    w = rng.uniform(1.0, 3.0, size=(n, n))
    s, r = np.nonzero(~np.eye(n, dtype=bool))
    return nx.Graph(a * (w + w.T) / 2, senders=s, receivers=r)


EXOSYSTEMS = {
    "constant": lambda rng, s: nx.disturbance.constant(s),
    "tone": lambda rng, s: nx.disturbance.sinusoid(float(rng.uniform(0.5, 2.0)), s),
    "bias_tones": lambda rng, s: nx.disturbance.bias_and_tones(
        [float(rng.uniform(0.5, 1.0)), float(rng.uniform(1.5, 2.5))], s
    ),
    None: lambda rng, s: None,
}

# (action sizes, orders, exosystems, partial information): mixed orders 1-3, action
# sizes 1-3, a bias with two tones, one tone, a constant and no disturbance (so
# exosystems of sizes 5, 4, 3 and 0, padded to 5).
STRUCTURES = {
    "partial": (
        (1, 2, 3, 1),
        (3, 1, 2, 1),
        ("bias_tones", "tone", "constant", None),
        True,
    ),
}


@functools.cache
def quadratic_costs(sizes):
    """The costs of the quadratic game $F(x) = Q x + r$ with `params=(Q, r)`: one
    tuple of functions per structure, so that games of equal sizes share their
    compilations (the numbers are data)."""
    offsets = np.cumsum((0,) + sizes[:-1])

    def make(o, s):
        def cost(x, params):
            Q, r = params
            xi = x[o : o + s]
            own = Q[o : o + s, o : o + s]
            return xi @ (Q[o : o + s] @ x) - 0.5 * xi @ own @ xi + r[o : o + s] @ xi

        return cost

    return tuple(make(int(o), s) for o, s in zip(offsets, sizes))


def real_rooted(taus):
    """$c_1..c_{r-1}$ of $\\prod_k (1 + \\tau_k s)$: Hurwitz with real roots (as
    `nejax.gain_parameters` needs)."""
    poly = np.array([1.0])
    for tau in taus:
        poly = np.convolve(poly, [1.0, tau])
    return list(poly[1:])


def random_loop(name, seed):
    """A random game, agents (random gains and prediction coefficients), graph and
    initial conditions of structure `STRUCTURES[name]`, and $x^* = -Q^{-1} r$. Cached,
    so that tests (in this file and in `test_worst_case.py`) share one game object and
    its compilations; the initial conditions are fresh copies."""
    game, agents, graph, initial, x_star = _random_loop(name, seed)
    return game, agents, graph, dict(initial), np.random.default_rng(seed + 1), x_star


@functools.cache
def _random_loop(name, seed):
    sizes, orders, exos, partial = STRUCTURES[name]
    rng = np.random.default_rng(seed)
    Q, r = random_quadratic(rng, sizes, mu=rng.uniform(1.0, 2.0))
    game = nx.Game(quadratic_costs(sizes), action_sizes=sizes, params=(Q, r))
    disturbances = [EXOSYSTEMS[e](rng, s) for e, s in zip(exos, sizes)]
    poles = [
        None if d is None else list(-rng.uniform(0.5, 3.0, size=d.state_size))
        for d in disturbances
    ]
    agents = nx.Agents(
        order=list(orders),
        coefficients=[real_rooted(rng.uniform(0.5, 1.5, size=o - 1)) for o in orders],
        disturbance=disturbances,
        observer_poles=poles,
    ).broadcast(len(sizes))
    n_a, n = len(sizes), sum(sizes)
    graph = random_graph(rng, n_a) if partial else None
    q = agents.exosystem_size
    initial = dict(
        x0=rng.normal(size=n),
        # Padded entries of w(0) hold garbage: they must not matter.
        w0=rng.normal(size=(n_a, q)) * 2.0,
        v0=rng.normal(size=(max(orders) - 1, n)),
    )
    if partial:
        initial["estimates0"] = rng.normal(size=(n_a, n))
    return game, agents, graph, initial, -np.linalg.solve(Q, r)


# --------------------------------------------------------------------------------------
# The Lyapunov solver.


def test_solve_lyapunov_matches_scipy_and_decides_stability():
    rng = np.random.default_rng(0)
    n = 6
    M = rng.normal(size=(n, n))
    A = M - (np.max(np.linalg.eigvals(M).real) + 0.3) * np.eye(n)
    C = rng.normal(size=(3, n))
    # A symmetric Q, a non-symmetric one, and a defective A (a Jordan block: no
    # eigenbasis).
    J = -np.eye(n) + np.diag(np.ones(n - 1), 1)
    for A_, Q_ in ((A, C.T @ C), (A, rng.normal(size=(n, n))), (J, np.eye(n))):
        X, hurwitz = nx.solve_lyapunov(A_, Q_)
        want = scipy.linalg.solve_continuous_lyapunov(A_.T, -Q_)
        assert bool(hurwitz)
        assert np.max(np.abs(X - want)) <= 1e-11 * np.max(np.abs(want))
    # Unstable, marginal (a rotation: eigenvalues on the imaginary axis), batched.
    rotation = np.kron(np.eye(n // 2), np.array([[0.0, 1.0], [-1.0, 0.0]]))
    batch = jnp.stack([A, -A, rotation, A + 0.1 * np.eye(n)])
    oks = jax.vmap(lambda a: nx.solve_lyapunov(a, jnp.eye(n))[1])(batch)
    want = np.max(np.linalg.eigvals(np.asarray(batch)).real, axis=1) < 0
    assert oks.tolist() == want.tolist() == [True, False, False, True]


def test_expm_and_its_reverse_mode_gradient_match_scipy():
    # One `expm` serves the linear Monte-Carlo path and the finite-horizon exact loss:
    # its value against `scipy.linalg.expm`, its custom VJP (the Frechet derivative by
    # the block matrix) against `scipy.linalg.expm_frechet` (Al-Mohy and Higham's
    # algorithm) entry by entry, small and large norms.
    from nejax._loop.linear import expm

    rng = np.random.default_rng(3)
    n = 4
    C = rng.normal(size=(n, n))
    grad = jax.jit(jax.grad(lambda A: jnp.sum(C * expm(A))))
    value = jax.jit(expm)
    for scale in (1e-3, 1.0, 30.0):
        A = scale * rng.normal(size=(n, n))
        want = scipy.linalg.expm(A)
        error = np.max(np.abs(np.asarray(value(jnp.asarray(A))) - want)) / np.max(np.abs(want))
        assert error < 1e-13 * max(1.0, scale)
        reference = np.zeros((n, n))
        for i in range(n):
            for j in range(n):
                E = np.zeros((n, n))
                E[i, j] = 1.0
                reference[i, j] = np.sum(C * scipy.linalg.expm_frechet(A, E, compute_expm=False))
        g = np.asarray(grad(jnp.asarray(A)))
        assert np.linalg.norm(g - reference) <= 1e-11 * max(1.0, scale) * np.linalg.norm(reference)
    # Batched, as the linear path uses it.
    As = rng.normal(size=(3, n, n))
    want = np.stack([scipy.linalg.expm(a) for a in As])
    np.testing.assert_allclose(jax.jit(jax.vmap(expm))(jnp.asarray(As)), want, rtol=0, atol=1e-13 * np.max(np.abs(want)))


def test_solve_lyapunov_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    n = 6
    M = rng.normal(size=(n, n))
    A = M - (np.max(np.linalg.eigvals(M).real) + 0.5) * np.eye(n)
    Q = rng.normal(size=(n, n))
    weights = rng.normal(size=(n, n))

    def f(A, Q):
        return jnp.sum(weights * nx.solve_lyapunov(A, Q)[0])

    gA, gQ = jax.jit(jax.grad(f, argnums=(0, 1)))(A, Q)
    h = 1e-6
    for direction in (rng.normal(size=(n, n)), rng.normal(size=(n, n))):
        fd_A = (f(A + h * direction, Q) - f(A - h * direction, Q)) / (2 * h)
        fd_Q = (f(A, Q + h * direction) - f(A, Q - h * direction)) / (2 * h)
        assert_rel(float(jnp.sum(gA * direction)), float(fd_A), FD_RTOL)
        assert_rel(float(jnp.sum(gQ * direction)), float(fd_Q), FD_RTOL)
    # Not Hurwitz: a zero gradient, not NaN.
    g_bad = jax.grad(f)(-A, Q)
    assert np.all(np.asarray(g_bad) == 0.0)


# --------------------------------------------------------------------------------------
# Exact losses against simulation.


@pytest.mark.parametrize(
    "name",
    [
        "sensor_velocity_full",
        "sensor_force_full",
        "sensor_velocity_partial",
        "sensor_force_partial",
    ],
)
def test_exact_losses_equal_simulation_on_sensor_scenarios(name):
    sc = nx.scenarios.get(name)
    agents = sc.agents["internal_model"]
    initial = dict(x0=sc.x0, w0=sc.w0)
    if sc.estimates0 is not None:
        initial["estimates0"] = sc.estimates0
    # The scenario starts at xi(0) = -K v^{r-1}(0): "zero_estimate".
    np.testing.assert_allclose(
        zero_estimate_observer(sc.game, agents, initial), sc.xi0, atol=1e-14
    )
    ise = check_against_simulation(
        sc.game, agents, sc.graph, sc.t1 / 8, sc.x_star, "zero_estimate", **initial
    )
    assert ise > 0.1


@pytest.mark.parametrize("name, seed", [("partial", 0), ("partial", 1)])
def test_exact_losses_equal_simulation_on_random_heterogeneous_games(name, seed):
    game, agents, graph, initial, rng, x_star = random_loop(name, seed)
    # An explicit, random xi(0) for one loop, the zero estimate for the others.
    q = agents.exosystem_size
    xi0 = rng.normal(size=(game.num_agents, q)) if seed == 1 else "zero_estimate"
    conditions = {k: v for k, v in initial.items() if k != "w0"}
    ql = nx.exact_loss(game, agents, graph, xi0=xi0, **conditions)
    assert ql.reason.startswith("converged")
    np.testing.assert_allclose(ql.x_star, x_star, rtol=1e-10)
    check_against_simulation(game, agents, graph, 3.0, x_star, xi0, **initial)


# --------------------------------------------------------------------------------------
# Gradients.


def test_gradients_in_gains_coefficients_and_gain_parameters_match_finite_differences():
    game, agents, graph, initial, rng, _ = random_loop("partial", 0)
    w0 = initial.pop("w0")
    # An explicit xi(0), so that the initial error depends on K too.
    xi0 = rng.normal(size=(game.num_agents, agents.exosystem_size))
    W = nx.Box(-0.5, 1.0)

    def loss(Kc, t1):
        # The ITSE (both Lyapunov solves, and e^{A t1} for a finite t1) and the
        # exact expectation over a box, as a function of the gains.
        a = eqx.tree_at(lambda a: (a.K, a.coefficients), agents, Kc)
        itse = nx.exact_loss(game, a, graph, xi0=xi0, t1=t1, loss="itse", **initial)
        return itse(w0) + 0.1 * itse.expectation(W)

    grad = jax.jit(jax.grad(loss))  # one compilation for both horizons
    Kc = (agents.K, agents.coefficients)
    h = 1e-5  # central differences: O(h^2) truncation, ~1e-11 rounding
    # Perturb only real entries (padding is not a parameter: zero gradient there).
    dK = jnp.asarray(rng.normal(size=agents.K.shape)) * (agents.K != 0)
    dc = jnp.asarray(rng.normal(size=agents.coefficients.shape))
    dc = dc * (agents.coefficients != 0)
    for t1 in (2.0, np.inf):
        gK, gc = grad(Kc, t1)

        def at(step, dc_scale=1.0, t1=t1):
            # Finite differences through the public, un-jitted call.
            moved = (Kc[0] + step * dK, Kc[1] + step * dc_scale * dc)
            return float(loss(moved, None if np.isinf(t1) else t1))

        fd_K = (at(h, 0.0) - at(-h, 0.0)) / (2 * h)
        assert_rel(float(jnp.sum(gK * dK)), fd_K, FD_RTOL)
        fd = (at(h) - at(-h)) / (2 * h)
        assert_rel(float(jnp.sum(gK * dK) + jnp.sum(gc * dc)), fd, FD_RTOL)

    # Through `agents_from_gains`: the chain rule with its VJP matches finite
    # differences of the composed loss in the unconstrained gain parameters.
    params = nx.gain_parameters(agents)

    @jax.jit
    def gains(p):
        a = nx.agents_from_gains(p, agents)
        return a.K, a.coefficients

    @jax.jit
    def pull_back(p, cotangent):
        return jax.vjp(gains, p)[1](cotangent)[0]

    g_params = pull_back(params, grad(gains(params), 2.0))
    direction = jax.tree_util.tree_map(
        lambda x: jnp.asarray(rng.normal(size=x.shape)), params
    )

    def composed(step):
        p = jax.tree_util.tree_map(lambda x, d: x + step * d, params, direction)
        return float(loss(gains(p), 2.0))

    dot = sum(
        float(jnp.sum(g * d))
        for g, d in zip(
            jax.tree_util.tree_leaves(g_params), jax.tree_util.tree_leaves(direction)
        )
    )
    fd = (composed(h) - composed(-h)) / (2 * h)
    assert abs(fd) > 1e-3
    assert_rel(dot, fd, FD_RTOL)


# --------------------------------------------------------------------------------------
# Expectations, padding, batching.


def test_expectation_over_box_and_ball_matches_the_sample_mean():
    game, agents, graph, initial, _, _ = random_loop("partial", 1)
    initial.pop("w0")
    ql = nx.exact_loss(game, agents, graph, xi0="zero_estimate", **initial)
    shape, live = ql.m.shape, np.asarray(ql.live)
    num, d = 20_000, int(live.sum())
    rng = np.random.default_rng(4)
    # Uniform samples drawn with numpy, independently of `W.sample`; the ball's on
    # the live entries (the padded ones at the centre).
    low, high = -0.5, np.broadcast_to(np.linspace(0.2, 1.5, shape[1]), shape)
    box = rng.uniform(low, high, size=(num,) + shape)
    direction = rng.normal(size=(num, d))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = 1.7 * rng.uniform(size=(num, 1)) ** (1.0 / d)
    ball = np.full((num,) + shape, 0.3)
    ball[:, live] = 0.3 + radius * direction
    for W, samples in ((nx.Box(low, high), box), (nx.Ball(0.3, 1.7), ball)):
        values = np.asarray(jax.vmap(ql)(jnp.asarray(samples)))
        error = values.std() / np.sqrt(num)
        assert abs(float(ql.expectation(W)) - values.mean()) <= 4.0 * error
        # The closed-form moments themselves, on the live entries.
        flat = samples[:, live]
        np.testing.assert_allclose(
            np.asarray(W.mean(shape))[live], flat.mean(0), atol=0.02
        )
        second = np.asarray(W.second_moment(shape, live))[live][:, live]
        np.testing.assert_allclose(second, flat.T @ flat / num, atol=0.03)


def test_a_ball_over_mixed_exosystem_sizes_is_uniform_on_the_live_entries():
    # Exosystems of sizes 5, 4, 3 and 0 padded to 5: 12 live entries of 20.
    game, agents, graph, initial, _, _ = random_loop("partial", 0)
    initial.pop("w0")
    ql = nx.exact_loss(game, agents, graph, xi0="zero_estimate", **initial)
    live = np.asarray(ql.live)
    shape, d = live.shape, int(live.sum())
    assert d < live.size
    W, num = nx.Ball(0.3, 1.7), 20_000
    rng = np.random.default_rng(5)
    direction = rng.normal(size=(num, d))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    samples = np.full((num,) + shape, 0.3)
    samples[:, live] = 0.3 + 1.7 * rng.uniform(size=(num, 1)) ** (1.0 / d) * direction
    values = np.asarray(jax.vmap(ql)(jnp.asarray(samples)))
    error = values.std() / np.sqrt(num)
    assert abs(float(ql.expectation(W)) - values.mean()) <= 4.0 * error
    # The draws `montecarlo` makes: padded entries at the centre, and the radius of
    # the live part distributed as in d (not 20) dimensions: (rho / r)^d ~ U(0, 1).
    res = nx.montecarlo(
        game, agents, W, graphs=graph, n=4000, t1=1.0, num_saves=2, method="linear",
        key=jax.random.PRNGKey(2), progress=False, **initial,
    )
    w = np.asarray(res.w0)
    assert np.all(w[:, ~live] == 0.3)
    u = (np.linalg.norm(w[:, live] - 0.3, axis=1) / 1.7) ** d
    assert abs(u.mean() - 0.5) <= 4.0 * np.sqrt(1.0 / 12.0 / len(u))
    assert abs(np.mean(u**2) - 1.0 / 3.0) <= 4.0 * np.sqrt(4.0 / 45.0 / len(u))


def test_padded_entries_do_not_matter_and_zero_estimate_is_xi0():
    game, agents, graph, initial, rng, _ = random_loop("partial", 0)
    w0 = jnp.asarray(initial.pop("w0"))
    ql = nx.exact_loss(game, agents, graph, xi0="zero_estimate", **initial)
    live = np.asarray(ql.live)
    assert not live.all()  # this structure has padding
    noisy = jnp.where(live, w0, 1e3 * jnp.asarray(rng.normal(size=w0.shape)))
    assert float(ql(noisy)) == pytest.approx(float(ql(w0)), rel=1e-14)
    M = np.asarray(ql.M).reshape(live.size, live.size)
    dead = ~live.reshape(-1)
    assert np.all(M[dead] == 0.0) and np.all(M[:, dead] == 0.0)
    assert np.min(np.linalg.eigvalsh(M)) >= -1e-10 * np.max(np.abs(M))
    xi0 = zero_estimate_observer(game, agents, initial)
    explicit = nx.exact_loss(game, agents, graph, xi0=xi0, **initial)
    assert float(explicit(w0)) == pytest.approx(float(ql(w0)), rel=1e-12)
    # A batch of w(0) under vmap, against one at a time.
    batch = jnp.stack([w0, 2.0 * w0, noisy])
    np.testing.assert_allclose(
        jax.vmap(ql)(batch), [float(ql(w)) for w in batch], rtol=1e-13
    )


# --------------------------------------------------------------------------------------
# Loops that do not converge.


def test_gradient_play_under_a_disturbance_is_infinite_and_finite_without_one():
    sc = nx.scenarios.get("sensor_velocity_full")
    gp = nx.exact_loss(sc.game, sc.agents["gradient_play"], x0=sc.x0)
    assert not bool(gp.finite)
    assert "no internal model" in gp.reason
    assert float(gp(sc.w0)) == np.inf
    assert float(gp.expectation(nx.Box(0.0, 1.0))) == np.inf
    # At w(0) = 0 gradient play is the internal-model loop with rho = 0.
    zero = jnp.zeros_like(sc.w0)
    im = nx.exact_loss(
        sc.game, sc.agents["internal_model"], x0=sc.x0, xi0="zero_estimate"
    )
    assert float(gp(zero)) == pytest.approx(float(im(zero)), rel=1e-10)
    assert float(gp.expectation(nx.Box(0.0, 0.0))) == pytest.approx(
        float(im(zero)), rel=1e-10
    )


@functools.cache
def unstable_loop():
    """$F(x) = Q x + r$, $Q = -I +$ a rotation: gradient play is
    $\\dot x = -Q x - r + \\rho$, $\\dot\\rho = -\\rho$, with eigenvalues
    $\\sigma(-Q) = 1 \\pm 2i$ and $-1$: it diverges."""
    Q = np.array([[-1.0, 2.0], [-2.0, -1.0]])
    game = quadratic_game(Q, np.array([1.0, -1.0]))
    agents = nx.Agents(
        order=1, disturbance=nx.disturbance.constant(1), observer_poles=[-1.0]
    )
    return game, agents


def test_unstable_loops_are_infinite_with_a_reason():
    game, agents = unstable_loop()
    ql = nx.exact_loss(game, agents, x0=np.ones(2))
    assert not bool(ql.finite) and "does not converge" in ql.reason
    w0 = jnp.ones((2, 1))
    assert float(ql(w0)) == np.inf
    assert float(nx.exact_loss(game, agents, x0=np.ones(2), t1=5.0)(w0)) == np.inf
    assert float(ql.expectation(nx.Ball(0.0, 1.0))) == np.inf
    # Non-finite gains: reported, not NaN.
    nan_agents = eqx.tree_at(lambda a: a.K, agents, jnp.full_like(agents.K, jnp.nan))
    bad = nx.exact_loss(game, nan_agents, x0=np.ones(2))
    assert "NaN" in bad.reason and float(bad(w0)) == np.inf


# --------------------------------------------------------------------------------------
# Bad input.


def test_bad_input():
    game, agents = unstable_loop()
    quartic = nx.Game(
        lambda i, x: jnp.sum(x[i] ** 4) + x[i, 0] * jnp.sum(x), num_agents=2
    )
    with pytest.raises(ValueError, match="needs a quadratic game.*simulation-based"):
        nx.exact_loss(quartic, agents)
    with pytest.raises(ValueError, match="`loss` must be one of 'ise', 'itse'.*ITAE"):
        nx.exact_loss(game, agents, loss="itae")
    with pytest.raises(ValueError, match="`xi0` must be None, an array of shape"):
        nx.exact_loss(game, agents, xi0="zero")
    with pytest.raises(ValueError, match="`t1` must be > 0"):
        nx.exact_loss(game, agents, t1=-1.0)
    with pytest.raises(TypeError, match="`agents` must be a `nejax.Agents`"):
        nx.exact_loss(game, "agents")
    with pytest.raises(ValueError, match="`x0`.*holds NaN"):
        nx.exact_loss(game, agents, x0=np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="`x0` must have shape"):
        nx.exact_loss(game, agents, x0=np.ones(3))
    ql = nx.exact_loss(game, agents, x0=np.ones(2))
    with pytest.raises(TypeError, match="`W` must be a `nejax.Box` or `nejax.Ball`"):
        ql.expectation(np.ones((2, 1)))
    with pytest.raises(ValueError, match="`w0` must have the exosystem-state shape"):
        ql(np.ones(2))
    with pytest.raises(ValueError, match="`A` must be a square matrix"):
        nx.solve_lyapunov(np.ones((2, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="`Q` must have the shape of `A`"):
        nx.solve_lyapunov(np.eye(2), np.eye(3))
