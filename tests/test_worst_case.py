"""`nejax.worst_case`: the w(0) in a set that maximises a loss.

On quadratic games the answer is exact: it is compared with brute force over the
vertices of a box and with a multi-start search over a ball (numpy, on the quadratic
form of `nejax.exact_loss`), and it is at least the maximum over 10 000 Monte-Carlo
samples. On the OSNR game (not quadratic) the projected ascent through
`nejax.simulate` is at least the maximum over a Monte-Carlo sample.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from test_exact import random_graph, random_loop, unstable_loop

import nejax as nx
from nejax._analysis import worst_case as _worst_case
from nejax._analysis.worst_case import ball_maximum, box_vertex_maximum


def uniform(W, num, shape, rng):
    """Uniform samples of a `Box` or `Ball` drawn with numpy (independently of
    `W.sample`)."""
    if isinstance(W, nx.Box):
        low = np.broadcast_to(np.asarray(W.low), shape)
        high = np.broadcast_to(np.asarray(W.high), shape)
        return rng.uniform(low, high, size=(num,) + shape)
    d = int(np.prod(shape))
    direction = rng.normal(size=(num, d))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = float(W.radius) * rng.uniform(size=(num, 1)) ** (1.0 / d)
    center = np.broadcast_to(np.asarray(W.center), shape).reshape(-1)
    return (center + radius * direction).reshape((num,) + shape)


def quadratic_parts(quad):
    """`(M, m, c, live)` of a `QuadraticLoss` on the live entries, in numpy."""
    live = np.asarray(quad.live).reshape(-1)
    k = live.size
    M = np.asarray(quad.M).reshape(k, k)[np.ix_(live, live)]
    return M, np.asarray(quad.m).reshape(-1)[live], float(quad.c), live


def brute_force_box(M, m, c, low, high):
    """The maximum of $w^\\top M w + 2 m^\\top w + c$ over every vertex (numpy)."""
    best, arg = -np.inf, None
    for corner in itertools.product(*zip(low, high)):
        w = np.asarray(corner)
        value = w @ M @ w + 2 * m @ w + c
        if value > best:
            best, arg = value, w
    return best, arg


def sphere_search(M, g, radius, rng, num=200_000, refine=4):
    """$\\max_{\\|u\\| \\le r} u^\\top M u + 2 g^\\top u$ by a fine random search on
    the sphere (a convex objective: the maximum is on it), its best points refined by
    SLSQP and projected back into the ball."""
    k = g.size
    u = rng.normal(size=(num, k))
    u *= radius / np.linalg.norm(u, axis=1, keepdims=True)
    values = np.einsum("vi,ij,vj->v", u, M, u) + 2 * u @ g
    best = values.max()
    for u0 in u[np.argsort(values)[-refine:]]:
        res = scipy.optimize.minimize(
            lambda v: -(v @ M @ v + 2 * g @ v),
            u0,
            jac=lambda v: -(2 * M @ v + 2 * g),
            constraints=[{"type": "ineq", "fun": lambda v: radius**2 - v @ v}],
            method="SLSQP",
            options={"ftol": 1e-15, "maxiter": 500},
        )
        v = res.x * min(1.0, radius / np.linalg.norm(res.x))  # exactly feasible
        best = max(best, v @ M @ v + 2 * g @ v)
    return best


# --------------------------------------------------------------------------------------
# The two exact maximisations.


def test_ball_maximum_solves_the_trust_region_problem_hard_case_included():
    rng = np.random.default_rng(0)
    V, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    for mu, g_tilde, radius in (
        ([0.2, 1.0, 2.5, 4.0], [0.3, -1.0, 0.5, 2.0], 1.3),  # easy case
        ([0.0, 1.0, 3.0, 3.0], [0.5, 1.0, 0.0, 0.0], 2.0),  # hard case, double top
        ([0.0, 1.0, 3.0, 3.0], [0.5, 1.0, 1e-9, 0.0], 2.0),  # next to the hard case
        ([0.0, 1.0, 3.0, 3.0], [0.5, 1.0, 0.0, 0.0], 0.1),  # hard pattern, easy case
    ):
        M = V @ np.diag(mu) @ V.T
        g = V @ np.asarray(g_tilde)
        u, value = jax.jit(ball_maximum)(M, g, radius)
        u, value = np.asarray(u), float(value)
        assert value == pytest.approx(u @ M @ u + 2 * g @ u, rel=1e-12)
        assert np.linalg.norm(u) == pytest.approx(radius, rel=1e-10)
        reference = sphere_search(M, g, radius, rng)
        assert value >= reference - 1e-9 * abs(reference)
        assert value == pytest.approx(reference, rel=1e-8)
    # The hard case in closed form: lambda = mu_max, the rest of g~ / (mu_max - mu),
    # and the top eigenspace fills the norm.
    mu, gt, r = np.array([0.0, 1.0, 3.0, 3.0]), np.array([0.5, 1.0, 0.0, 0.0]), 2.0
    rest = gt[:2] / (3.0 - mu[:2])
    want = np.sum(mu[:2] * rest**2 + 2 * gt[:2] * rest) + 3.0 * (r**2 - rest @ rest)
    _, value = ball_maximum(V @ np.diag(mu) @ V.T, V @ gt, r)
    assert float(value) == pytest.approx(want, rel=1e-12)
    assert float(ball_maximum(np.eye(2), np.ones(2), 0.0)[1]) == 0.0


def test_box_vertex_maximum_enumerates_every_vertex():
    rng = np.random.default_rng(1)
    k = 13  # more than one block of 2^12 vertices
    C = rng.normal(size=(k, k))
    B, b = C @ C.T / k, rng.normal(size=k)
    s, value = jax.jit(box_vertex_maximum)(B, b)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=k)))
    values = np.einsum("vi,ij,vj->v", signs, B, signs) + 2 * signs @ b
    assert float(value) == pytest.approx(values.max(), rel=1e-12)
    np.testing.assert_array_equal(np.asarray(s), signs[np.argmax(values)])


# --------------------------------------------------------------------------------------
# worst_case on quadratic games: exact.


def test_worst_case_is_exact_over_a_box_and_a_ball():
    game, agents, graph, initial, rng, _ = random_loop("partial", 0)
    initial.pop("w0")
    kw = dict(graphs=graph, xi0="zero_estimate", **initial)
    quad = nx.exact_loss(game, agents, graph, xi0="zero_estimate", **initial)
    M, m, c, live = quadratic_parts(quad)
    shape = quad.m.shape

    # A box, one live entry fixed (low = high): its vertices against brute force.
    low = np.full(shape, -1.0)
    high = np.broadcast_to(np.linspace(0.5, 2.0, shape[1]), shape).copy()
    fixed = np.flatnonzero(live)[1]
    low.reshape(-1)[fixed] = high.reshape(-1)[fixed] = 0.7
    W = nx.Box(low, high)
    result = nx.worst_case(game, agents, W, **kw)
    want, w_want = brute_force_box(
        M, m, c, low.reshape(-1)[live], high.reshape(-1)[live]
    )
    assert result.exact and result.method == "vertex_enumeration"
    assert result.num_vertices == 2 ** (live.sum() - 1) and result.num_starts is None
    assert f"over all {result.num_vertices} vertices" in str(result)
    assert float(result.value) == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(np.asarray(result.w0).reshape(-1)[live], w_want)
    mid = (low + high) / 2
    np.testing.assert_array_equal(
        np.asarray(result.w0)[~live.reshape(shape)], mid[~live.reshape(shape)]
    )
    samples = uniform(W, 10_000, shape, rng)
    assert float(result.value) >= float(jnp.max(jax.vmap(quad)(samples)))

    # A ball: against a fine search on its sphere.
    B = nx.Ball(jnp.full(shape, 0.4), 1.5)
    result = nx.worst_case(game, agents, B, **kw)
    center = np.full(live.sum(), 0.4)
    g = M @ center + m
    want = center @ M @ center + 2 * m @ center + c + sphere_search(M, g, 1.5, rng)
    assert result.exact and result.method == "trust_region"
    assert float(result.value) == pytest.approx(want, rel=1e-9)
    w = np.asarray(result.w0)
    assert np.linalg.norm(w - 0.4) == pytest.approx(1.5, rel=1e-10)
    assert np.all(w[~live.reshape(shape)] == 0.4)  # padding stays at the centre
    samples = uniform(B, 10_000, shape, rng)
    assert float(result.value) >= float(jnp.max(jax.vmap(quad)(samples)))
    assert "exact" in str(result)


def test_worst_case_averages_a_batch_of_graphs():
    game, agents, graph, initial, rng, _ = random_loop("partial", 0)
    initial.pop("w0")
    graphs = [graph, random_graph(rng, game.num_agents)]
    W = nx.Box(-1.0, 1.0)
    result = nx.worst_case(
        game, agents, W, graphs=nx.Graph.stack(graphs), xi0="zero_estimate", **initial
    )
    parts = [
        quadratic_parts(nx.exact_loss(game, agents, g, xi0="zero_estimate", **initial))
        for g in graphs
    ]
    M, m, c = (np.mean([p[k] for p in parts], axis=0) for k in range(3))
    k = M.shape[0]
    want, _ = brute_force_box(M, m, c, -np.ones(k), np.ones(k))
    assert result.exact
    assert float(result.value) == pytest.approx(want, rel=1e-12)


def test_a_large_box_gets_the_best_vertex_found_and_a_bound():
    game, agents, graph, initial, rng, _ = random_loop("partial", 0)
    initial.pop("w0")
    quad = nx.exact_loss(game, agents, graph, xi0="zero_estimate", **initial)
    M, m, c, live = quadratic_parts(quad)
    k = int(live.sum())
    W = nx.Box(-1.0, 2.0)
    result = nx.worst_case(
        game,
        agents,
        W,
        graphs=graph,
        xi0="zero_estimate",
        max_enumeration=k - 2,
        key=jax.random.key(3),
        **initial,
    )
    want, _ = brute_force_box(M, m, c, -np.ones(k), 2.0 * np.ones(k))
    assert result.method == "vertex_search"
    # It counts its greedy ascents, not vertices: as many as `_search_starts` makes.
    starts = _worst_case._search_starts(jnp.eye(k), jnp.ones(k), jax.random.key(0))
    assert result.num_vertices is None and result.num_starts == starts.shape[0]
    assert f"the best of {result.num_starts} greedy vertex ascents" in str(result)
    assert float(result.value) <= want * (1 + 1e-12)
    assert float(result.bound) >= want * (1 - 1e-12)
    samples = uniform(W, 10_000, quad.m.shape, rng)
    assert float(result.value) >= float(jnp.max(jax.vmap(quad)(samples)))
    assert result.exact == (float(result.bound) - float(result.value) <= 1e-12 * want)


def test_worst_case_of_loops_that_do_not_converge_is_infinite():
    sc = nx.scenarios.get("sensor_velocity_full")
    result = nx.worst_case(
        sc.game, sc.agents["gradient_play"], nx.Ball(sc.w0, 0.1), x0=sc.x0
    )
    assert float(result.value) == np.inf and "no internal model" in result.reason
    assert result.method == "not_converged"
    assert "no internal model" in str(result)
    game, agents = unstable_loop()
    result = nx.worst_case(game, agents, nx.Box(0.0, 1.0), x0=np.ones(2))
    assert float(result.value) == np.inf and "does not converge" in result.reason


# --------------------------------------------------------------------------------------
# worst_case on the OSNR game: an estimate by projected ascent.


def test_worst_case_on_osnr_beats_monte_carlo():
    sc = nx.scenarios.get("osnr_full")
    agents = sc.agents["internal_model"]
    W = nx.Box(0.8 * sc.w0, 1.2 * sc.w0)  # the w_2 entries are 0: fixed
    solve = dict(t1=0.5, num_saves=51, dt0=1e-3, rtol=1e-5, atol=1e-5)
    result = nx.worst_case(
        sc.game,
        agents,
        W,
        x0=sc.x0,
        xi0="zero_estimate",
        x_star=sc.x_star,
        method="ascent",
        num_starts=3,
        steps=12,
        key=jax.random.key(0),
        **solve,
    )
    assert not result.exact and result.bound is None
    assert result.method == "projected_ascent"
    assert result.starts.shape == (3,) + sc.w0.shape and result.failures == 0
    assert result.num_starts == 3 and result.num_vertices is None
    w = np.asarray(result.w0)
    assert np.all(w >= np.asarray(W.low) - 1e-12) and np.all(
        w <= np.asarray(W.high) + 1e-12
    )
    assert np.all(np.asarray(result.values) >= np.asarray(result.start_values))

    @jax.jit
    def ise(w0):
        sol = nx.simulate(
            sc.game,
            agents,
            x0=sc.x0,
            xi0=sc.xi0,
            w0=w0,
            x_star=sc.x_star,
            divergence_bound=None,
            **solve,
        )
        return nx.integral_squared_error(sol)

    # 31 Monte-Carlo samples and, last, the reported w(0): one compiled batch.
    samples = uniform(W, 31, sc.w0.shape, np.random.default_rng(1))
    values = np.asarray(jax.vmap(ise)(jnp.concatenate([samples, result.w0[None]])))
    mc, at_result = values[:-1], values[-1]
    assert np.all(np.isfinite(mc))
    assert float(result.value) >= mc.max()
    # The reported value is the simulated loss at the reported w(0).
    assert at_result == pytest.approx(float(result.value), rel=1e-6)
    assert "estimate" in str(result) and "3 starts" in str(result)


# --------------------------------------------------------------------------------------
# Bad input.


def test_bad_input():
    game, agents = unstable_loop()
    W = nx.Box(0.0, 1.0)
    with pytest.raises(TypeError, match="`W` must be a `nejax.Box` or `nejax.Ball`"):
        nx.worst_case(game, agents, np.ones((2, 1)))
    with pytest.raises(ValueError, match="`method` must be one of 'auto', 'exact'"):
        nx.worst_case(game, agents, W, method="newton")
    with pytest.raises(
        ValueError, match="`method='exact'` needs `loss` 'ise' or 'itse'"
    ):
        nx.worst_case(game, agents, W, method="exact", loss="itae")
    with pytest.raises(ValueError, match="`t1` is required for the ascent path"):
        nx.worst_case(game, agents, W, method="ascent")
    with pytest.raises(ValueError, match="`max_enumeration` must be at most 30"):
        nx.worst_case(game, agents, W, max_enumeration=31)
    with pytest.raises(ValueError, match="does not broadcast to the exosystem-state"):
        nx.worst_case(game, agents, nx.Box(np.zeros(3), np.ones(3)))
    with pytest.raises(ValueError, match="`num_starts` must be an integer >= 1"):
        nx.worst_case(game, agents, W, method="ascent", t1=1.0, num_starts=0)
    with pytest.raises(
        TypeError, match="`optimizer` must be an `optax.GradientTransformation`"
    ):
        nx.worst_case(game, agents, W, method="ascent", t1=1.0, optimizer="adam")
    with pytest.raises(
        ValueError, match="`loss` must be one of .* for the ascent path"
    ):
        nx.worst_case(game, agents, W, method="ascent", t1=1.0, loss="mse")
    with pytest.raises(TypeError, match="`key` must be a PRNG key"):
        nx.worst_case(game, agents, W, key=0)
    quartic = nx.Game(lambda i, x: jnp.sum(x[i] ** 4), num_agents=2)
    with pytest.raises(ValueError, match="needs a quadratic game"):
        nx.worst_case(quartic, agents, W, method="exact")
    # "auto" detects the non-quadratic game and takes the ascent path, which
    # simulates: it needs a horizon.
    with pytest.raises(ValueError, match="`t1` is required for the ascent path"):
        nx.worst_case(quartic, agents, W)
    with pytest.raises(ValueError, match="`graphs` have 3 nodes but the game has 2 agents"):
        nx.worst_case(game, agents, W, graphs=nx.Graph.ring(3))
    split = nx.Graph(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="`graphs` is disconnected: partial information"):
        nx.worst_case(game, agents, W, graphs=split)
    with pytest.raises(ValueError, match="`graphs`: graph 1 is disconnected"):
        nx.worst_case(game, agents, W, graphs=nx.Graph.stack([nx.Graph.path(2), split]))


# --------------------------------------------------------------------------------------
# Options as objects.


def test_options_as_objects_give_the_keyword_results():
    import diffrax
    from helpers import quadratic_game

    # The exact path: every initial condition of a partial-information loop.
    game, agents, graph, initial, _, _ = random_loop("partial", 0)
    initial.pop("w0")
    B = nx.Ball(jnp.full((game.num_agents, agents.exosystem_size), 0.4), 1.5)
    by_keyword = nx.worst_case(game, agents, B, graphs=graph, xi0="zero_estimate", **initial)
    fields = {name[:-1]: value for name, value in initial.items()}  # x0 -> x, ...
    by_object = nx.worst_case(
        game, agents, B, graphs=graph,
        initial=nx.InitialConditions(xi="zero_estimate", **fields),
    )
    assert by_object.exact and by_object.method == by_keyword.method == "trust_region"
    np.testing.assert_array_equal(by_object.w0, by_keyword.w0)
    assert float(by_object.value) == float(by_keyword.value)

    # The ascent path, where the tolerances matter (not the defaults: a dropped
    # controller shows).
    game = quadratic_game(np.array([[1.0, 0.25], [0.25, 1.0]]), np.array([1.0, -0.5]))
    agents = nx.Agents(order=1, disturbance=nx.disturbance.constant(1), observer_poles=[-1.0])
    x0 = np.array([0.3, -0.2])
    common = dict(method="ascent", t1=2.0, num_starts=2, steps=2, num_saves=21)
    W = nx.Box(-1.0, 1.0)
    by_keyword = nx.worst_case(game, agents, W, x0=x0, rtol=1e-9, atol=1e-9, **common)
    by_object = nx.worst_case(
        game, agents, W,
        initial=nx.InitialConditions(x=x0),
        stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-9),
        **common,
    )
    assert by_object.method == "projected_ascent" and by_object.failures == 0
    for name in ("w0", "value", "values", "start_values", "starts"):
        np.testing.assert_array_equal(getattr(by_object, name), getattr(by_keyword, name))


def test_options_as_objects_errors():
    import diffrax

    game, agents = unstable_loop()
    W = nx.Box(0.0, 1.0)
    with pytest.raises(ValueError, match="the initial x is given twice, as `x0`"):
        nx.worst_case(game, agents, W, x0=np.ones(2), initial=nx.InitialConditions(x=np.ones(2)))
    with pytest.raises(ValueError, match="`initial.w` is not used here"):
        nx.worst_case(game, agents, W, initial=nx.InitialConditions(w=np.ones((2, 1))))
    with pytest.raises(ValueError, match="`initial.law` is not used by `worst_case`"):
        nx.worst_case(game, agents, W, initial=nx.InitialConditions(law=np.ones(2)))
    with pytest.raises(ValueError, match="`worst_case` has no fixed step"):
        nx.worst_case(game, agents, W, stepsize_controller=diffrax.ConstantStepSize())
    with pytest.raises(ValueError, match="the tolerances are given twice"):
        nx.worst_case(
            game, agents, W, atol=1e-3,
            stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8),
        )
