"""The paper's scenarios: parameters, Nash equilibria against independent answers,
the gradient-play shortcut, and every error message."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

import nejax as nx
from nejax import scenarios


R = np.array(scenarios.sensor_network().params["references"])


@pytest.fixture(scope="module")
def osnr_full():
    return scenarios.osnr("full")


@pytest.fixture(scope="module")
def osnr_partial():
    return scenarios.osnr("partial")


def _sensor_closed_form(r, d=np.zeros(2)):
    # grad_i J_i = (2 + 2N) x_i - 2 sum_j x_j + r_i, so F(x) = d gives
    # sum_j x_j = (N d - sum_j r_j) / 2 and x_i = (2 sum_j x_j + d - r_i) / (2 + 2N).
    n = r.shape[0]
    total = (n * d - r.sum(axis=0)) / 2
    return (2 * total + d - r) / (2 + 2 * n)


def _laplacian_lambda2(num_nodes, edges):
    """lambda_2 of the unweighted graph on `edges` (0-based pairs), from its Laplacian
    built here by hand and numpy's symmetric eigensolver (independent of `nejax.Graph`),
    and that adjacency."""
    a = np.zeros((num_nodes, num_nodes))
    for i, j in edges:
        a[i, j] = a[j, i] = 1.0
    eigenvalues = np.linalg.eigvalsh(np.diag(a.sum(1)) - a)
    return eigenvalues[1], a


# The sensor scenario's documented default graph: the ring 1-2-3-4-5-1 with chords 1-3
# and 2-4 (1-based, as `sensor_network`'s docstring gives it).
SENSOR_GRAPH_DOC = [(1, 2), (2, 3), (3, 4), (4, 5), (5, 1), (1, 3), (2, 4)]


def test_graph_lambda2_of_hand_built_laplacians():
    from nejax._experiments import scenarios as _scenarios

    # The sensor graph's Laplacian has the integer spectrum {0, 2, 3, 4, 5}; the
    # scenario's graph is checked against lambda_2 = 2 in
    # test_sensor_nash_equilibrium_closed_form.
    lam2, a = _laplacian_lambda2(5, [(i - 1, j - 1) for i, j in SENSOR_GRAPH_DOC])
    assert abs(lam2 - 2.0) < 1e-12
    np.testing.assert_array_equal(_laplacian_lambda2(5, _scenarios.SENSOR_EDGES)[1], a)
    # OSNR: the stored edge list (`_scenarios.OSNR_GRAPH_EDGES`), by hand.
    lam2, a = _laplacian_lambda2(10, _scenarios.OSNR_GRAPH_EDGES)
    graph = scenarios.osnr_graph()
    np.testing.assert_array_equal(np.asarray(graph.adjacency), a)
    assert abs(float(graph.lambda2) - lam2) < 1e-12
    # What the docstrings quote: 2.6136 (4 digits), near the paper's 2.6158.
    assert f"{lam2:.4f}" == "2.6136" and abs(lam2 - 2.6158) < 3e-3


def _osnr_gradient_numpy(x, p):
    """F(x) for the OSNR game, differentiated by hand (independent of `jax.grad`)."""
    a, b, c, n0 = (np.asarray(p[k]) for k in ("a", "b", "c", "n0"))
    G = np.asarray(p["Gamma"])
    y = n0 + G @ x
    return a + 1.0 / (p["P0"] - x.sum()) ** 2 - b * c / (y + c * x)


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("information", ["full", "partial"])
def test_sensor_nash_equilibrium_closed_form(order, information):
    sc = scenarios.sensor_network(order, information)
    assert sc.name == f"sensor_{'velocity' if order == 1 else 'force'}_{information}"
    want = _sensor_closed_form(R)
    np.testing.assert_allclose(np.asarray(sc.x_star), want, atol=1e-10)
    # the paper's x*_1 = (-1/4, 5/12)
    np.testing.assert_allclose(want[0], [-0.25, 5 / 12], atol=1e-12)
    assert sc.params["order"] == order and sc.params["disturbance"] == [0.5, 0.0]
    np.testing.assert_allclose(sc.params["K"], 2 * np.eye(2), atol=1e-9)
    if information == "partial":
        # lambda_2 = 2 exactly (test_graph_lambda2_of_hand_built_laplacians).
        assert sc.graph is not None and sc.graph.is_connected
        lam2, a = _laplacian_lambda2(5, [(i - 1, j - 1) for i, j in SENSOR_GRAPH_DOC])
        np.testing.assert_array_equal(np.asarray(sc.graph.adjacency), a)
        assert abs(float(sc.graph.lambda2) - lam2) < 1e-12 and abs(lam2 - 2.0) < 1e-12
    else:
        assert sc.graph is None and sc.estimates0 is None


def test_gradient_play_offset_closed_form_and_shortcut():
    """Disturbed gradient play settles at F(x) = d, x* + d / 2 here; the K = 0 shortcut
    reproduces the structural baseline; the internal model reaches x*."""
    sc = scenarios.get("sensor_velocity_full")
    fast = sc.simulate("gradient_play")
    exact = sc.simulate("gradient_play", exact_baseline=True)
    assert fast.status == exact.status == "successful"
    np.testing.assert_allclose(
        np.asarray(fast.actions), np.asarray(exact.actions), rtol=0, atol=1e-10
    )
    offset = _sensor_closed_form(R, np.array([0.5, 0.0]))
    np.testing.assert_allclose(offset - _sensor_closed_form(R), 0.25 * np.eye(2)[[0] * 5])
    np.testing.assert_allclose(np.asarray(exact.actions[-1]), offset, atol=1e-6)
    assert float(exact.ne_error[-1]) == pytest.approx(np.sqrt(5) * 0.25, abs=1e-6)
    im = sc.simulate("internal_model")
    assert im.status == "successful" and float(im.ne_error[-1]) < 1e-6
    free = sc.simulate("disturbance_free")
    assert float(free.ne_error[-1]) < 1e-6
    np.testing.assert_allclose(np.asarray(free.disturbance), 0.0)


def test_osnr_nash_equilibrium_residual_and_second_solver(osnr_full, osnr_partial):
    sc = osnr_full
    p = sc.params
    x_star = np.asarray(sc.x_star)[:, 0]
    assert x_star.shape == (10,) and np.all(x_star > 0) and x_star.sum() < p["P0"]
    assert np.linalg.norm(_osnr_gradient_numpy(x_star, p)) < 1e-9
    # jax's pseudo-gradient agrees with the hand-derived one away from x* too
    x = np.linspace(0.1, 0.2, 10)
    np.testing.assert_allclose(
        np.asarray(nx.pseudo_gradient(sc.game, jnp.asarray(x[:, None])))[:, 0],
        _osnr_gradient_numpy(x, p),
        rtol=1e-12,
    )
    other = scipy.optimize.root(
        _osnr_gradient_numpy, np.full(10, 0.05), args=(p,), method="hybr", tol=1e-13
    )
    assert other.success
    np.testing.assert_allclose(other.x, x_star, atol=1e-9)
    np.testing.assert_allclose(np.asarray(osnr_partial.x_star), x_star[:, None], atol=1e-12)


def test_osnr_parameters_and_graph(osnr_partial):
    sc = osnr_partial
    p = sc.params
    i = np.arange(1, 11)
    np.testing.assert_allclose(p["a"], 0.5 + 0.05 * i)
    np.testing.assert_allclose(p["omegas"], 2 * np.pi * i)
    np.testing.assert_allclose(np.asarray(sc.w0)[:, 2], 2.5 * 0.1 * i)
    assert p["Gamma"][0][0] == 0.0 and p["Gamma"][0][9] == pytest.approx(0.029)
    g = sc.graph
    draw = jax.jit(lambda k: nx.Graph.random(10, key=k, edge_probability=0.35).adjacency)
    again = draw(jax.random.PRNGKey(30))
    np.testing.assert_array_equal(np.asarray(g.adjacency), np.asarray(again))
    assert g.is_connected
    lam2, a = _laplacian_lambda2(10, np.argwhere(np.triu(np.asarray(again)) > 0))
    np.testing.assert_array_equal(np.asarray(g.adjacency), a)
    assert abs(float(g.lambda2) - lam2) < 1e-12
    # sigma(S_i - K_i D_i) is the requested pole set for every channel
    agents = sc.agents["internal_model"]
    A = np.asarray(agents.S - agents.K @ agents.D)
    for Ai in A:
        np.testing.assert_allclose(np.sort(np.linalg.eigvals(Ai).real), [-32, -31, -30])
    # xi(0) = -K x(0): a zero initial disturbance estimate
    zeta0 = np.asarray(agents.K[:, :, 0] * sc.x0 + sc.xi0)
    np.testing.assert_allclose(zeta0, 0.0, atol=1e-12)
    # the disturbance d_i(t) = P0 [1 + m_i sin(omega_i t)]
    t = 0.0137
    S, D, w0 = np.asarray(agents.S), np.asarray(agents.D), np.asarray(sc.w0)
    d = np.array([D[k] @ scipy.linalg.expm(S[k] * t) @ w0[k] for k in range(10)])[:, 0]
    np.testing.assert_allclose(d, 2.5 * (1 + 0.1 * i * np.sin(2 * np.pi * i * t)), rtol=1e-10)


def test_osnr_cost_domain(osnr_full):
    sc = osnr_full
    outside = jnp.full((10, 1), 0.3)  # total 3 > P0
    assert np.all(np.isnan(np.asarray(nx.cost_values(sc.game, outside))))
    assert np.all(np.isnan(np.asarray(nx.pseudo_gradient(sc.game, outside))))
    grad = nx.pseudo_gradient(sc.game, jnp.full((10, 1), 0.1))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_overrides():
    sc = scenarios.sensor_network(2, "full", b=2.0, t1=3.0, observer_poles=(-3.0, -4.0))
    assert sc.t1 == 3.0 and sc.params["b"] == 2.0
    np.testing.assert_allclose(np.asarray(sc.agents["internal_model"].coefficients), [[2.0]])
    eig = np.sort(np.linalg.eigvals(np.asarray(sc.params["K"])).real)
    np.testing.assert_allclose(eig, [3.0, 4.0])


def test_tail_fluctuation():
    t = np.linspace(0, 1, 1001)
    actions = np.stack([np.sin(2 * np.pi * 10 * t), 0.1 * t], axis=1)
    # the last 100 saves span t in [0.901, 1]: about one period of the sine
    assert scenarios.tail_fluctuation(actions) == pytest.approx(2.0, abs=1e-2)
    assert scenarios.tail_fluctuation(actions[:, 1:]) == pytest.approx(0.1 * 0.099, rel=1e-9)
    assert scenarios.tail_fluctuation(actions[:, 1:], 1.0) == pytest.approx(0.1, rel=1e-9)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: scenarios.sensor_network(3), "`order` must be 1"),
        (lambda: scenarios.sensor_network(1, "some"), "`information` must be 'full'"),
        (lambda: scenarios.sensor_network(references=np.zeros((5, 3))), "`references` must"),
        (lambda: scenarios.sensor_network(disturbance=(1.0,)), "`disturbance` must be a pair"),
        (
            lambda: scenarios.sensor_network(1, "partial", references=np.zeros((4, 2))),
            "default graph has 5 nodes",
        ),
        (
            lambda: scenarios.sensor_network(graph=nx.Graph.ring(5)),
            "`graph` is for partial information",
        ),
        (lambda: scenarios.sensor_network(x0=np.zeros((4, 2))), "`x0` must have shape"),
        (lambda: scenarios.osnr(num_channels=1), "`num_channels` must be an integer >= 2"),
        (lambda: scenarios.osnr(a=np.ones(3)), "`a` must have shape"),
        (lambda: scenarios.osnr(Gamma=np.zeros((3, 3))), "`Gamma` must have shape"),
        (lambda: scenarios.osnr(x0=0.3), "`x0` must lie inside the cost's domain"),
        (lambda: scenarios.osnr(graph=nx.Graph.ring(10)), "`graph` is for partial"),
        (lambda: scenarios.get("sensor"), "Unknown scenario 'sensor'"),
        (lambda: scenarios.tail_fluctuation(np.zeros(1)), "leading time axis"),
        (lambda: scenarios.tail_fluctuation(np.zeros((5, 2)), 0.0), "`fraction` must"),
        (lambda: nx.plot_graph(nx.Graph.stack([nx.Graph.ring(3)] * 2)), "single graph"),
    ],
)
def test_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_unknown_scheme(osnr_full):
    sc = osnr_full
    with pytest.raises(ValueError, match="is not one of scenario 'osnr_full'"):
        sc.simulate("disturbance_free")


def test_the_stored_osnr_graph_is_the_seeded_random_graph():
    from nejax._experiments import scenarios as _scenarios

    drawn = _scenarios._random_adjacency(
        jax.random.PRNGKey(_scenarios.OSNR_GRAPH_SEED), 10, _scenarios.OSNR_EDGE_PROBABILITY
    )
    np.testing.assert_array_equal(np.asarray(drawn), np.asarray(scenarios.osnr_graph().adjacency))
