import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import nejax as nx
from nejax._laws.agent import observer_matrix
from nejax.disturbance import bias_and_tones, constant, observer_gain, sinusoid


def test_defaults():
    agents = nx.Agents()
    assert agents.orders == (1,) and agents.num_agents == 1 and agents.max_order == 1
    assert agents.internal_model
    assert agents.coefficients.shape == (1, 0)
    assert agents.S.shape == (1, 0, 0) and agents.K.shape == (1, 0, 0)
    assert agents.exosystem_sizes == (0,) and agents.disturbance_dims == (0,)
    assert agents.exosystem(0) is None


def test_prediction_coefficients():
    np.testing.assert_array_equal(nx.default_coefficients(1), [])
    np.testing.assert_array_equal(nx.default_coefficients(2), [1.0])
    np.testing.assert_array_equal(nx.default_coefficients(3), [2.0, 1.0])
    np.testing.assert_array_equal(nx.default_coefficients(4), [3.0, 3.0, 1.0])
    np.testing.assert_array_equal(nx.Agents(order=2).coefficients, [[1.0]])
    np.testing.assert_array_equal(nx.Agents(order=4).coefficients, [[3.0, 3.0, 1.0]])
    np.testing.assert_array_equal(nx.Agents(order=2, b=0.4).coefficients, [[0.4]])
    np.testing.assert_array_equal(
        nx.Agents(order=3, coefficients=[1.5, 0.5]).coefficients, [[1.5, 0.5]]
    )
    # Per agent, padded to the largest order.
    agents = nx.Agents(order=[1, 2, 3], coefficients=[[], [0.7], [1.3, 0.6]])
    np.testing.assert_array_equal(agents.coefficients, [[0, 0], [0.7, 0], [1.3, 0.6]])
    assert agents.orders == (1, 2, 3) and agents.num_agents == 3
    agents = nx.Agents(order=2, b=[0.5, 1.0, 2.0])
    np.testing.assert_array_equal(agents.coefficients, [[0.5], [1.0], [2.0]])
    assert agents.orders == (2, 2, 2)


def test_exosystems_and_gains():
    exo = bias_and_tones([2.0])
    agents = nx.Agents(disturbance=exo, observer_poles=[-1.0, -2.0, -3.0])
    np.testing.assert_array_equal(agents.S[0], exo.S)
    np.testing.assert_array_equal(agents.D[0], exo.D)
    np.testing.assert_allclose(agents.K[0], observer_gain(exo, [-1.0, -2.0, -3.0]), atol=1e-14)
    # Default poles: all at -1.
    np.testing.assert_allclose(
        nx.Agents(disturbance=exo).K[0], observer_gain(exo, [-1.0] * 3), atol=1e-14
    )
    # A gain given directly is stored as is.
    K = np.array([[2.0, 0.0], [0.0, 3.0]])
    agents = nx.Agents(disturbance=constant(2), K=K)
    np.testing.assert_array_equal(agents.K[0], K)
    np.testing.assert_allclose(observer_matrix(agents)[0], -K, atol=0)
    # Per-agent exosystems of different sizes are zero-padded; `exosystem(i)` unpads.
    exos = [constant(1), sinusoid(1.5, dim=2), None]
    agents = nx.Agents(
        order=[1, 2, 1], disturbance=exos, observer_poles=[[-1.0], [-1.0, -2.0, -3.0, -4.0], None]
    )
    assert agents.exosystem_sizes == (1, 4, 0) and agents.disturbance_dims == (1, 2, 0)
    assert agents.S.shape == (3, 4, 4) and agents.D.shape == (3, 2, 4)
    assert agents.K.shape == (3, 4, 2) and agents.exosystem_size == 4
    for i in (0, 1):
        e = agents.exosystem(i)
        np.testing.assert_array_equal(e.S, exos[i].S)
        np.testing.assert_array_equal(e.D, exos[i].D)
    assert agents.exosystem(2) is None
    np.testing.assert_array_equal(agents.S[0, 1:], 0.0)
    np.testing.assert_array_equal(agents.K[2], 0.0)
    closed = np.asarray(observer_matrix(agents))
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvals(closed[1]).real), [-4, -3, -2, -1], atol=1e-8
    )
    # Without internal model, a K that is not stabilising is accepted (it is unused).
    nx.Agents(disturbance=constant(1), K=np.zeros((1, 1)), internal_model=False)


def test_broadcast():
    agents = nx.Agents(order=2, b=0.5, disturbance=constant(2), observer_poles=[-1.0, -2.0])
    wide = agents.broadcast(4)
    assert wide.orders == (2,) * 4 and wide.num_agents == 4
    assert wide.exosystem_sizes == (2,) * 4 and wide.disturbance_dims == (2,) * 4
    assert wide.K.shape == (4, 2, 2)
    np.testing.assert_array_equal(wide.K[3], agents.K[0])
    assert agents.orders == (2,)  # unchanged
    assert agents.broadcast(1) is agents


def test_pytree_jit_grad():
    agents = nx.Agents(order=3, coefficients=[1.5, 0.5], disturbance=constant(1))
    # Arrays are leaves: traced under jit and differentiated by filter_grad. The
    # internal-model flag is a boolean leaf (data, so gradient play shares the
    # program of the internal-model loop), never differentiated.
    leaves = jax.tree_util.tree_leaves(agents)
    assert len(leaves) == 5
    assert [leaf.dtype for leaf in leaves].count(np.dtype(bool)) == 1

    @eqx.filter_jit
    def f(a):
        return jnp.sum(a.coefficients**2) + jnp.sum(a.K)

    g = eqx.filter_grad(f)(agents)
    np.testing.assert_allclose(g.coefficients, 2 * agents.coefficients)
    np.testing.assert_allclose(g.K, 1.0)
    # Built under a trace: coefficients and gains may be traced.
    c = jax.jit(lambda c: nx.Agents(order=3, coefficients=c).coefficients)(jnp.array([1.0, 2.0]))
    np.testing.assert_array_equal(c, [[1.0, 2.0]])
    poles = jnp.array([-1.0, -2.0])
    K = jax.jit(
        lambda p: nx.Agents(disturbance=sinusoid(1.0), observer_poles=p).K
    )(poles)
    np.testing.assert_allclose(K[0], observer_gain(sinusoid(1.0), poles), atol=1e-12)
