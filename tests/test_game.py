from helpers import sensor_cost
import jax
import jax.numpy as jnp
import numpy as np

import nejax as nx


R = np.array([[2.0, -2.0], [-2.0, -2.0], [-4.0, 2.0], [2.0, -4.0], [3.0, 3.0]])
SENSOR = nx.Game(sensor_cost(), num_agents=5, dim=2)

# A quadratic game of agents with action sizes 1, 2, 1 (n = 4): F(x) = M x + h
# (the 2 x 2 own block of M symmetric, so that it is a Hessian).
_M = np.array(
    [
        [3.0, 0.4, -0.2, 0.5],
        [0.3, 2.5, 0.6, -0.4],
        [-0.1, 0.6, 2.0, 0.3],
        [0.6, -0.5, 0.1, 2.8],
    ]
)
_H = np.array([1.0, -0.5, 2.0, -1.5])
_Mj, _Hj = jnp.asarray(_M), jnp.asarray(_H)
_BLOCKS = [slice(0, 1), slice(1, 3), slice(3, 4)]


def _quadratic_cost(k):
    blk = _BLOCKS[k]

    def cost(x):
        own = x[blk]
        rest = x.at[blk].set(0.0)
        return (
            0.5 * own @ _Mj[blk, blk] @ own + own @ (_Mj[blk] @ rest) + _Hj[blk] @ own
        )

    return cost


MIXED = nx.Game([_quadratic_cost(k) for k in range(3)], action_sizes=[1, 2, 1])


def test_sensor_ne_is_the_linear_solve():
    # grad_i J_i = 2 x_i + r_i + 2 sum_{j != i} (x_i - x_j) = (2N + 2) x_i - 2 sum_j x_j + r_i
    n = 5
    m = np.kron((2 * n + 2) * np.eye(n) - 2 * np.ones((n, n)), np.eye(2))
    x_star = np.linalg.solve(m, -R.reshape(-1)).reshape(n, 2)
    np.testing.assert_allclose(SENSOR.nash_equilibrium(), x_star, rtol=0, atol=1e-12)
    np.testing.assert_allclose(nx.nash_equilibrium(SENSOR), x_star, rtol=0, atol=1e-12)
    x = np.random.default_rng(0).normal(size=(n, 2))
    np.testing.assert_allclose(
        nx.pseudo_gradient(SENSOR, x), (m @ x.reshape(-1) + R.reshape(-1)).reshape(n, 2),
        rtol=0, atol=1e-12,
    )


def test_mixed_sizes_ne_and_pseudo_gradient():
    assert MIXED.num_agents == 3 and MIXED.action_sizes == (1, 2, 1)
    assert MIXED.num_actions == 4 and MIXED.profile_shape == (4,) and not MIXED.vectorised
    assert MIXED.offsets == (0, 1, 3) and MIXED.max_action_size == 2
    x = np.random.default_rng(1).normal(size=4)
    np.testing.assert_allclose(nx.pseudo_gradient(MIXED, x), _M @ x + _H, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        MIXED.nash_equilibrium(), np.linalg.solve(_M, -_H), rtol=0, atol=1e-12
    )


def test_extended_pseudo_gradient():
    rng = np.random.default_rng(2)
    est = rng.normal(size=(3, 4))  # row i: agent i's estimate of the whole profile
    got = nx.extended_pseudo_gradient(MIXED, est)
    want = np.concatenate([(_M @ est[k] + _H)[_BLOCKS[k]] for k in range(3)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # F(1_N (x) x) = F(x).
    x = rng.normal(size=4)
    np.testing.assert_allclose(
        nx.extended_pseudo_gradient(MIXED, np.tile(x, (3, 1))),
        nx.pseudo_gradient(MIXED, x), rtol=0, atol=1e-14,
    )
    est = rng.normal(size=(5, 5, 2))
    ext = nx.extended_pseudo_gradient(SENSOR, est)
    for i in range(5):
        np.testing.assert_allclose(ext[i], nx.pseudo_gradient(SENSOR, est[i])[i], atol=1e-12)
    # Own gradients: padded rows.
    own = nx.own_gradients(MIXED, jnp.asarray(np.tile(x, (3, 1))))
    assert own.shape == (3, 2)
    f = _M @ x + _H
    np.testing.assert_allclose(own, [[f[0], 0.0], [f[1], f[2]], [f[3], 0.0]], atol=1e-12)


def test_layout_helpers():
    flat = jnp.arange(4.0)
    padded = MIXED.flat_to_padded(flat)
    np.testing.assert_array_equal(padded, [[0, 0], [1, 2], [3, 0]])
    np.testing.assert_array_equal(MIXED.padded_to_flat(padded), flat)
    batch = jnp.stack([flat, 10 + flat])
    np.testing.assert_array_equal(MIXED.padded_to_flat(MIXED.flat_to_padded(batch)), batch)
    x = jnp.arange(10.0).reshape(5, 2)
    np.testing.assert_array_equal(SENSOR.to_profile(SENSOR.to_flat(x)), x)
    np.testing.assert_array_equal(SENSOR.flat_to_padded(SENSOR.to_flat(x)), x)


def test_cost_values_and_jit_grad_vmap():
    x = np.random.default_rng(3).normal(size=(5, 2))
    vals = nx.cost_values(SENSOR, x)
    cost = sensor_cost()
    np.testing.assert_allclose(vals, [cost(i, jnp.asarray(x)) for i in range(5)], atol=1e-12)
    xs = np.random.default_rng(4).normal(size=(3, 4))
    np.testing.assert_allclose(
        jax.jit(jax.vmap(lambda x: nx.pseudo_gradient(MIXED, x)))(xs), xs @ _M.T + _H,
        atol=1e-12,
    )
    np.testing.assert_allclose(
        nx.cost_values(MIXED, xs[0]),
        [_quadratic_cost(k)(jnp.asarray(xs[0])) for k in range(3)], atol=1e-12,
    )


def _monotone_cost(i, x, p):
    """Quadratic costs plus a shared, strongly curved log-sum-exp potential:
    F(x) = Q x + q + kappa P^T softmax(P x) with Q + Q^T = 2 mu I, strongly monotone."""
    x = x[:, 0]
    Q, P, q = p["Q"], p["P"], p["q"]
    own = 0.5 * Q[i, i] * x[i] ** 2 + x[i] * (Q[i] @ x - Q[i, i] * x[i]) + q[i] * x[i]
    return own + p["kappa"] * jax.nn.logsumexp(P @ x)


def _monotone_game(seed, n=6, m=8, kappa=20.0, scale=3.0):
    """A random strongly monotone game with a known NE x* (q is chosen so F(x*) = 0)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    Q = 0.5 * np.eye(n) + (A - A.T)
    P = scale * rng.normal(size=(m, n))
    x_star = 2.0 * rng.normal(size=n)
    z = P @ x_star
    softmax = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
    q = -(Q @ x_star + kappa * P.T @ softmax)
    params = dict(Q=Q, P=P, q=q, kappa=kappa)
    return nx.Game(_monotone_cost, num_agents=n, params=params), x_star


def test_nash_equilibrium_is_robust_on_strongly_monotone_games():
    # Undamped Newton cycles on some of these (seeds 6 and 9: residual ~ 1e2 after 256
    # steps); the trust-region fallback must reach the known x*.
    for seed in range(12):
        game, x_star = _monotone_game(seed)
        x = game.nash_equilibrium()
        np.testing.assert_allclose(np.asarray(x)[:, 0], x_star, rtol=0, atol=1e-10)
        assert float(jnp.linalg.norm(nx.pseudo_gradient(game, x))) < 1e-9


def test_newton_alone_fails_where_the_fallback_succeeds():
    from nejax._games import game as _game

    game, x_star = _monotone_game(6)
    x0 = jnp.zeros((6, 1))
    _, res, _, _, _ = _game._newton(game, x0, 1e-10, 1e-10, 256)
    assert float(res) > 1.0  # the case the fallback exists for
    x, res, _, _ = _game._trust_region(game, x0, 1e-10, 1e-10, 256)
    np.testing.assert_allclose(np.asarray(x)[:, 0], x_star, atol=1e-10)


def test_gradient_flow_fallback_reaches_the_root():
    from nejax._games import game as _game

    game, x_star = _monotone_game(9)
    x = _game._gradient_flow(game, jnp.zeros((6, 1)), 1e-10, 1e-10)
    assert float(jnp.max(jnp.abs(x[:, 0] - x_star))) < 1e-6


def test_game_parameters_are_data_sweep_vmap_and_grad():
    # A sweep over the parameters reuses one compilation of the NE solve.
    from nejax._games import game as _game

    games = [_monotone_game(seed, kappa=1.0, scale=0.5) for seed in (0, 1, 2)]
    before = _game._newton.num_compiled
    for game, x_star in games:
        np.testing.assert_allclose(np.asarray(game.nash_equilibrium())[:, 0], x_star, atol=1e-10)
    assert _game._newton.num_compiled - before <= 1
    # vmap over parameters, inside jit (Newton, then the trust region).
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[g.params for g, _ in games])

    def ne(params):
        return nx.nash_equilibrium(nx.Game(_monotone_cost, num_agents=6, params=params))

    batch = jax.jit(jax.vmap(ne))(stacked)
    for k, (_, x_star) in enumerate(games):
        np.testing.assert_allclose(np.asarray(batch[k, :, 0]), x_star, atol=1e-10)
    # Sensitivity of the NE to a parameter: implicit differentiation against finite
    # differences.
    params = games[0][0].params

    def first_action(q0):
        p = dict(params, q=params["q"].at[0].set(q0))
        return ne(p)[0, 0]

    q0 = params["q"][0]
    g = jax.grad(first_action)(q0)
    h = 1e-5
    fd = (first_action(q0 + h) - first_action(q0 - h)) / (2 * h)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-6)


def test_x0_as_a_per_agent_list():
    x = MIXED.nash_equilibrium([np.zeros(1), np.zeros(2), np.zeros(1)])
    np.testing.assert_allclose(x, MIXED.nash_equilibrium(), atol=1e-12)


def _reverse_own_gradients(game, stacked):
    """Row `i`: `jax.grad` of agent `i`'s cost in its own block at `stacked[i]`."""
    rows = []
    for i, (o, s) in enumerate(zip(game.offsets, game.action_sizes)):
        flat = stacked[i]

        def own(xi, flat=flat, i=i, o=o, s=s):
            x = game.to_profile(flat.at[o : o + s].set(xi))
            return game.cost(i, x)

        g = jax.grad(own)(flat[o : o + s])
        rows.append(jnp.pad(g, (0, game.max_action_size - s)))
    return jnp.stack(rows)


def test_scalar_actions_use_forward_mode_and_agree_with_grad():
    from nejax._games import game as _game

    rng = np.random.default_rng(7)
    osnr = nx.scenarios.get("osnr_partial").game
    x = np.asarray(nx.scenarios.get("osnr_partial").x_star).reshape(-1)
    stacked = jnp.asarray(x[None] * (1.0 + 0.01 * rng.normal(size=(10, 10))))

    def c0(x):
        return jnp.cosh(x[0]) + x[0] * x[1] ** 2

    def c1(x):
        return jnp.log1p(x[1] ** 2) + 0.5 * x[1] ** 2 - x[0] * x[1]

    sequence = nx.Game([c0, c1], action_sizes=[1, 1])
    for game, at in ((osnr, stacked), (sequence, jnp.asarray(rng.normal(size=(2, 2))))):
        forward = _game._scalar_own_derivatives(game, at)
        assert forward is not None
        np.testing.assert_allclose(
            nx.own_gradients(game, at), _reverse_own_gradients(game, at), rtol=1e-12
        )
        np.testing.assert_array_equal(nx.own_gradients(game, at), forward)


def test_a_custom_vjp_cost_falls_back_to_grad():
    from nejax._games import game as _game

    @jax.custom_vjp
    def square(x):
        return x**2

    square.defvjp(lambda x: (x**2, x), lambda x, ct: (2.0 * x * ct,))
    game = nx.Game(
        [lambda x: square(x[0]) + x[0] * x[1], lambda x: square(x[1]) - x[0] * x[1]],
        action_sizes=[1, 1],
    )
    at = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    assert _game._scalar_own_derivatives(game, at) is None
    np.testing.assert_allclose(nx.own_gradients(game, at), [[4.0], [5.0]])
