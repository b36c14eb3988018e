import jax
import numpy as np
import pytest

import nejax as nx


def _literal_laplacian(a):
    a = np.asarray(a)
    n = a.shape[0]
    lap = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            lap[i, j] = -a[i, j] if i != j else sum(a[i, k] for k in range(n) if k != i)
    return lap


@pytest.mark.parametrize("n", [3, 5, 8])
def test_closed_form_lambda2(n):
    cases = {
        "ring": (nx.Graph.ring(n), 2 - 2 * np.cos(2 * np.pi / n)),
        "path": (nx.Graph.path(n), 2 - 2 * np.cos(np.pi / n)),
        "star": (nx.Graph.star(n), 1.0),
        "complete": (nx.Graph.complete(n), float(n)),
    }
    for name, (graph, lam2) in cases.items():
        np.testing.assert_allclose(graph.lambda2, lam2, rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(
            nx.algebraic_connectivity(graph), lam2, rtol=0, atol=1e-12
        )
        np.testing.assert_array_equal(graph.laplacian, _literal_laplacian(graph.adjacency))
        assert graph.is_connected and nx.is_connected(graph)


def test_structure_of_named_graphs():
    ring = np.asarray(nx.Graph.ring(5).adjacency)
    assert np.all(ring.sum(axis=1) == 2) and ring[0, 4] == 1 and ring[0, 2] == 0
    path = np.asarray(nx.Graph.path(4).adjacency)
    np.testing.assert_array_equal(path.sum(axis=1), [1, 2, 2, 1])
    star = np.asarray(nx.Graph.star(4, center=2).adjacency)
    np.testing.assert_array_equal(star.sum(axis=1), [1, 1, 3, 1])
    assert star[2, 2] == 0
    np.testing.assert_array_equal(nx.Graph.ring(2).adjacency, nx.Graph.path(2).adjacency)
    g = nx.Graph.path(4)
    assert g.num_nodes == 4
    # Edge list: both directions of every edge, weights a_ij.
    assert sorted(zip(g.senders.tolist(), g.receivers.tolist())) == [
        (0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)
    ]
    np.testing.assert_array_equal(g.weights, np.ones(6))


def test_weighted_laplacian_and_connectivity():
    a = np.array(
        [[0, 2.0, 0, 0.5], [2.0, 0, 1.5, 0], [0, 1.5, 0, 0], [0.5, 0, 0, 0]]
    )
    g = nx.Graph(a)
    lap = _literal_laplacian(a)
    np.testing.assert_allclose(nx.laplacian(g), lap, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g.lambda2, np.sort(np.linalg.eigvalsh(lap))[1], atol=1e-12)
    assert g.is_connected
    # Two components.
    b = np.zeros((5, 5))
    b[0, 1] = b[1, 0] = b[2, 3] = b[3, 2] = b[3, 4] = b[4, 3] = 1.0
    disconnected = nx.Graph(b)
    assert not disconnected.is_connected
    np.testing.assert_allclose(disconnected.lambda2, 0.0, atol=1e-12)
    assert not nx.Graph(np.zeros((3, 3))).is_connected
    assert nx.Graph(np.zeros((1, 1))).is_connected
    np.testing.assert_array_equal(nx.Graph.complete(1).lambda2, 0.0)


def test_random_graph_connected():
    # n = 4, as in test_simulate: eager `Graph.random` compiles its ops once per size.
    n = 4
    drawn = []
    for seed in range(8):
        for p in (0.0, 0.3):
            a = np.asarray(
                nx.Graph.random(n, key=jax.random.PRNGKey(seed), edge_probability=p).adjacency
            )
            np.testing.assert_array_equal(a, a.T)
            assert np.all(np.diag(a) == 0) and set(np.unique(a)) <= {0.0, 1.0}
            g = nx.Graph(a)
            assert g.is_connected and float(g.lambda2) > 1e-9
            if p == 0.0:
                # Only the spanning tree: n - 1 edges.
                assert a.sum() == 2 * (n - 1)
            drawn.append(a.tobytes())
    assert len(set(drawn)) > 3
    key = jax.random.PRNGKey(0)
    # Seeded: same key, same graph; complete with probability 1.
    np.testing.assert_array_equal(
        nx.Graph.random(n, key=key).adjacency, nx.Graph.random(n, key=key).adjacency
    )
    np.testing.assert_array_equal(
        nx.Graph.random(n, key=key, edge_probability=1.0).adjacency,
        nx.Graph.complete(n).adjacency,
    )


def test_random_graph_vmap_over_keys():
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    batch = jax.vmap(lambda k: nx.Graph.random(4, key=k))(keys)
    assert batch.adjacency.shape == (3, 4, 4)
    # Under a trace every ordered pair is an edge.
    assert batch.senders.shape == (3, 12)
    singles = [nx.Graph.random(4, key=k) for k in keys]
    for b, g in enumerate(singles):
        np.testing.assert_array_equal(batch.adjacency[b], g.adjacency)
        assert g.senders.shape[0] == int(np.asarray(g.adjacency).sum())
    lam2 = nx.algebraic_connectivity(batch)
    np.testing.assert_allclose(lam2, [float(g.lambda2) for g in singles], atol=1e-12)


def test_stack():
    graphs = [nx.Graph.ring(5), nx.Graph.path(5), nx.Graph.star(5)]
    batch = nx.Graph.stack(graphs)
    assert batch.adjacency.shape == (3, 5, 5)
    np.testing.assert_array_equal(batch.adjacency[1], graphs[1].adjacency)
    np.testing.assert_allclose(
        batch.lambda2, [float(g.lambda2) for g in graphs], atol=1e-12
    )
    np.testing.assert_array_equal(
        batch.laplacian, np.stack([np.asarray(g.laplacian) for g in graphs])
    )
    # The edge list is the union of the graphs' edges, one copy per batch element.
    union = set()
    for g in graphs:
        union |= set(zip(g.senders.tolist(), g.receivers.tolist()))
    assert batch.senders.shape == (3, len(union))
    assert set(zip(batch.senders[0].tolist(), batch.receivers[0].tolist())) == union
    x = np.random.default_rng(0).normal(size=(5, 3))
    out = jax.vmap(nx.apply_laplacian, in_axes=(0, None))(batch, x)
    for b, g in enumerate(graphs):
        np.testing.assert_allclose(out[b], g.laplacian @ x, rtol=0, atol=1e-12)


def test_apply_laplacian_dense_and_sparse():
    small = nx.Graph(np.array([[0, 1, 0, 2.0], [1, 0, 0.5, 1], [0, 0.5, 0, 3], [2, 1, 3, 0]]))
    x = np.random.default_rng(1).normal(size=(4, 3))
    np.testing.assert_allclose(
        nx.apply_laplacian(small, x), small.laplacian @ x, rtol=0, atol=1e-12
    )
    # N > 32 and sparse: the segment-sum path, with weights: a ring plus chords.
    n = 40
    rng = np.random.default_rng(0)
    a = np.zeros((n, n))
    for i in range(n):
        a[i, (i + 1) % n] = rng.uniform(0.5, 2.0)
    for i, j in rng.integers(0, n, size=(30, 2)):
        if i != j:
            a[i, j] = rng.uniform(0.5, 2.0)
    a = a + a.T
    big = nx.Graph(a)
    assert big.senders.shape[0] * 4 < n * n  # really on the sparse path
    for shape in [(n,), (n, 2, 3)]:
        v = rng.normal(size=shape)
        dense = (np.asarray(big.laplacian) @ np.asarray(v).reshape(n, -1)).reshape(shape)
        np.testing.assert_allclose(nx.apply_laplacian(big, v), dense, rtol=0, atol=1e-12)
        jitted = jax.jit(nx.apply_laplacian)(big, v)
        np.testing.assert_allclose(jitted, dense, rtol=0, atol=1e-12)
    # A stacked batch of sparse graphs under vmap.
    batch = nx.Graph.stack([big, nx.Graph.ring(n)])
    v = rng.normal(size=(n, 2))
    out = jax.vmap(nx.apply_laplacian, in_axes=(0, None))(batch, v)
    np.testing.assert_allclose(out[0], big.laplacian @ v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        out[1], nx.Graph.ring(n).laplacian @ v, rtol=0, atol=1e-12
    )
