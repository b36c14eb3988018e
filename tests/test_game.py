import equinox as eqx
from helpers import sensor_cost
import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def _no_root_game():
    # grad J = x^2 + 1 > 0: no Nash equilibrium.
    return nx.Game(lambda i, x: jnp.sum(x[i] ** 3 / 3 + x[i]), num_agents=2, dim=1)


def test_game_errors():
    def cost(i, x):
        return jnp.sum(x[i] ** 2)

    with pytest.raises(ValueError, match="`num_agents` is required with a vectorised"):
        nx.Game(cost)
    with pytest.raises(ValueError, match="`action_sizes` goes with a sequence"):
        nx.Game(cost, num_agents=2, action_sizes=[1, 1])
    with pytest.raises(ValueError, match="`num_agents` and `dim` must be positive"):
        nx.Game(cost, num_agents=0)
    with pytest.raises(ValueError, match="`num_agents` and `dim` must be positive"):
        nx.Game(cost, num_agents=2, dim=0)
    with pytest.raises(ValueError, match="`costs` must be a callable"):
        nx.Game([])
    with pytest.raises(ValueError, match="`costs` must be a callable"):
        nx.Game([lambda x: x[0], 3.0])
    with pytest.raises(ValueError, match="`num_agents`=3 but 2 costs were given"):
        nx.Game([lambda x: x[0] ** 2, lambda x: x[1] ** 2], num_agents=3)
    with pytest.raises(ValueError, match="`dim` goes with a vectorised cost"):
        nx.Game([lambda x: x[0] ** 2, lambda x: x[1] ** 2], dim=2)
    with pytest.raises(ValueError, match="`action_sizes` must hold one positive size"):
        nx.Game([lambda x: x[0] ** 2, lambda x: x[1] ** 2], action_sizes=[1])
    with pytest.raises(ValueError, match="`action_sizes` must hold one positive size"):
        nx.Game([lambda x: x[0] ** 2, lambda x: x[1] ** 2], action_sizes=[1, 0])
    with pytest.raises(ValueError, match=r"could not be evaluated on a profile of shape \(3, 1\)"):
        nx.Game(lambda i, x: x[i] @ jnp.ones(5), num_agents=3)
    with pytest.raises(ValueError, match=r"must return a scalar, but agent 0's cost returned shape \(1,\)"):
        nx.Game(lambda i, x: x[i] ** 2, num_agents=3)
    with pytest.raises(ValueError, match=r"agent 1's cost returned shape \(2,\)"):
        nx.Game([lambda x: jnp.sum(x**2), lambda x: x[:2]], action_sizes=[1, 1])
    with pytest.raises(ValueError, match=r"`estimates` must have shape \(3, 4\), got \(3, 3\)"):
        nx.extended_pseudo_gradient(MIXED, np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"`estimates` must have shape \(5, 5, 2\)"):
        nx.extended_pseudo_gradient(SENSOR, np.zeros((5, 10)))
    with pytest.raises(ValueError, match=r"`x0` must have the game's profile shape \(5, 2\)"):
        SENSOR.nash_equilibrium(np.zeros(10))


def test_nash_equilibrium_errors():
    game = _no_root_game()
    with pytest.raises(nx.NashEquilibriumError, match=r"did not converge: residual \|\|F\(x\)\|\|"):
        game.nash_equilibrium(max_steps=20)
    # Inside jit the check is an `eqx.error_if`.
    with pytest.raises(Exception, match="nash_equilibrium: the root finder did not reach"):
        jax.block_until_ready(
            eqx.filter_jit(lambda x0: nx.nash_equilibrium(game, x0, max_steps=20))(
                jnp.zeros((2, 1))
            )
        )
