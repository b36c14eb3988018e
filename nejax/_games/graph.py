"""Communication graphs: weighted undirected adjacency, Laplacian, lambda_2."""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike, Float, Int


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class Graph(eqx.Module):
    """An undirected weighted communication graph.

    **Arguments:**

    - `adjacency`: the symmetric, non-negative adjacency matrix $[a_{ij}]$ of shape
      `(N, N)`, zero diagonal.

    The edge list (`senders`, `receivers`) is found from the non-zero entries when the
    adjacency is concrete, so the Laplacian of a sparse graph is applied as a sparse
    operation; under a trace (a graph built inside `vmap`) every ordered pair is an
    edge. Graphs with the same `N` stack into a batch with `Graph.stack`, and a batch
    is `vmap`-ped over like any pytree.
    """

    adjacency: Float[Array, "nodes nodes"]
    senders: Int[Array, " edges"]
    receivers: Int[Array, " edges"]

    def __init__(self, adjacency: ArrayLike, *, senders=None, receivers=None):
        if _is_concrete(adjacency) and not isinstance(adjacency, jax.Array):
            try:
                adjacency = np.asarray(adjacency, dtype=float)
            except (TypeError, ValueError):
                raise TypeError(
                    "`adjacency` must be a square (N, N) array of non-negative edge "
                    f"weights, got {adjacency!r:.80}."
                ) from None
        adjacency = check.to_device(adjacency, jnp.result_type(float))
        if (
            adjacency.ndim < 2
            or adjacency.shape[-1] != adjacency.shape[-2]
            or adjacency.shape[-1] < 1
        ):
            raise ValueError(
                f"`adjacency` must be a square (N, N) matrix with N >= 1, got shape "
                f"{adjacency.shape}."
            )
        if adjacency.ndim == 2 and _is_concrete(adjacency):
            _check_adjacency(np.asarray(adjacency))
        if senders is None:
            n = adjacency.shape[-1]
            if adjacency.ndim == 2 and _is_concrete(adjacency):
                s, r = np.nonzero(np.asarray(adjacency))
            else:
                s, r = np.nonzero(~np.eye(n, dtype=bool))
            senders, receivers = s.astype(np.int32), r.astype(np.int32)
        self.adjacency = adjacency
        self.senders = check.to_device(senders, jnp.int32)
        self.receivers = check.to_device(receivers, jnp.int32)

    @property
    def num_nodes(self) -> int:
        """`N`, the number of nodes (agents)."""
        return self.adjacency.shape[-1]

    @property
    def weights(self) -> Float[Array, " edges"]:
        """The weights $a_{ij}$ of the edge list `(senders, receivers)`."""
        return self.adjacency[self.senders, self.receivers]

    @property
    def laplacian(self) -> Float[Array, "nodes nodes"]:
        """$L = \\mathrm{diag}(A 1) - A$ (see `laplacian`)."""
        return laplacian(self)

    @property
    def lambda2(self) -> Float[Array, ""]:
        """$\\lambda_2(L)$, the algebraic connectivity (`algebraic_connectivity`)."""
        return algebraic_connectivity(self)

    @property
    def is_connected(self) -> bool:
        """Whether the graph is connected (see `is_connected`)."""
        return is_connected(self)

    @classmethod
    def ring(cls, n: int) -> "Graph":
        """The cycle $1 - 2 - \\dots - n - 1$ (a path for `n = 2`)."""
        n = _check_nodes(n, 2)
        a = np.zeros((n, n))
        for i in range(n):
            j = (i + 1) % n
            if i != j:
                a[i, j] = a[j, i] = 1.0
        return cls(a)

    @classmethod
    def path(cls, n: int) -> "Graph":
        """The path $1 - 2 - \\dots - n$."""
        n = _check_nodes(n, 1)
        a = np.zeros((n, n))
        for i in range(n - 1):
            a[i, i + 1] = a[i + 1, i] = 1.0
        return cls(a)

    @classmethod
    def star(cls, n: int, center: int = 0) -> "Graph":
        """Every node linked to `center` only."""
        n = _check_nodes(n, 1)
        center = check.integer("center", center, minimum=0)
        if center >= n:
            raise ValueError(f"`center` must be a node index in [0, {n}), got {center}.")
        a = np.zeros((n, n))
        a[center, :] = a[:, center] = 1.0
        a[center, center] = 0.0
        return cls(a)

    @classmethod
    def complete(cls, n: int) -> "Graph":
        """Every pair linked."""
        n = _check_nodes(n, 1)
        return cls(np.ones((n, n)) - np.eye(n))

    @classmethod
    def random(cls, n: int, *, key: Array, edge_probability: float = 0.3) -> "Graph":
        """A seeded random connected graph.

        A random spanning tree (each node, in a random order, linked to a uniformly
        chosen earlier node) plus every other pair independently with probability
        `edge_probability`. Traceable, so `jax.vmap` over keys draws a family.
        """
        n = _check_nodes(n, 1)
        if not check.is_traced(edge_probability):
            p = check.real("edge_probability", edge_probability, minimum=0.0)
            if p > 1.0:
                raise ValueError(f"`edge_probability` must lie in [0, 1], got {p:g}.")
        if not check.is_traced(key):
            check.prng_key("key", key)
        k_perm, k_parent, k_extra = jax.random.split(key, 3)
        order = jax.random.permutation(k_perm, n)
        positions = jnp.arange(1, n)
        parent_pos = jnp.floor(
            jax.random.uniform(k_parent, (n - 1,)) * positions
        ).astype(jnp.int32)
        child, parent = order[positions], order[parent_pos]
        tree = jnp.zeros((n, n)).at[child, parent].set(1.0)
        tree = jnp.maximum(tree, tree.T)
        extra = jax.random.uniform(k_extra, (n, n)) < edge_probability
        extra = jnp.triu(extra, 1)
        extra = (extra | extra.T).astype(tree.dtype)
        adjacency = jnp.maximum(tree, extra) * (1.0 - jnp.eye(n))
        return cls(adjacency)

    @classmethod
    def stack(cls, graphs: Sequence["Graph"]) -> "Graph":
        """A batch of graphs on the same nodes, leading axis the batch.

        The edge list is the union of the graphs' edges, so `vmap` over the batch keeps
        the sparse Laplacian.
        """
        graphs = list(graphs)
        if not graphs:
            raise ValueError("`graphs` must hold at least one graph.")
        sizes = {g.num_nodes for g in graphs}
        if len(sizes) != 1 or any(g.adjacency.ndim != 2 for g in graphs):
            raise ValueError(
                f"`Graph.stack` needs single graphs with the same number of nodes, got "
                f"sizes {sorted(sizes)}."
            )
        adjacency = jnp.stack([g.adjacency for g in graphs])
        union = np.zeros(adjacency.shape[1:], dtype=bool)
        for g in graphs:
            union[np.asarray(g.senders), np.asarray(g.receivers)] = True
        s, r = np.nonzero(union)
        b = len(graphs)
        return cls(
            adjacency,
            senders=np.tile(s.astype(np.int32), (b, 1)),
            receivers=np.tile(r.astype(np.int32), (b, 1)),
        )


def _check_nodes(n: int, minimum: int) -> int:
    return check.integer("n", n, minimum=minimum)


def _check_adjacency(a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError("`adjacency` holds NaN or inf entries.")
    if np.any(a < 0):
        raise ValueError(
            "`adjacency` has negative weights; edge weights a_ij must be >= 0."
        )
    if np.any(np.diag(a) != 0):
        raise ValueError(
            "`adjacency` has self-loops (non-zero diagonal); set a_ii = 0."
        )
    if not np.allclose(a, a.T, rtol=0, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ValueError(
            "`adjacency` is not symmetric: nejax's graphs are undirected, so a_ij must "
            "equal a_ji (use (A + A.T) / 2 if that is what you mean)."
        )


def laplacian(graph: Graph) -> Float[Array, "nodes nodes"]:
    """$L = \\mathrm{diag}(A 1) - A$."""
    a = graph.adjacency
    diag = jnp.arange(a.shape[-1])
    return (-a).at[..., diag, diag].add(jnp.sum(a, axis=-1))


def algebraic_connectivity(graph: Graph) -> Float[Array, ""]:
    """$\\lambda_2(L)$, the second-smallest Laplacian eigenvalue."""
    n = graph.num_nodes
    if n == 1:
        return jnp.zeros(graph.adjacency.shape[:-2])
    return jnp.linalg.eigvalsh(laplacian(graph))[..., 1]


def is_connected(graph: Graph) -> bool:
    """Whether the (single, concrete) graph is connected, by breadth-first search."""
    a = np.asarray(graph.adjacency)
    if a.ndim != 2:
        raise ValueError("`is_connected` takes a single graph, not a batch.")
    n = a.shape[0]
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = [0]
    while frontier:
        nxt = np.nonzero((a[frontier] > 0).any(axis=0) & ~seen)[0]
        seen[nxt] = True
        frontier = list(nxt)
    return bool(seen.all())


def apply_laplacian(graph: Graph, values: Float[Array, "nodes ..."]) -> Array:
    """$(L \\otimes I)\\,v$: row `i` is $\\sum_j a_{ij} (v_i - v_j)$.

    Dense matrix product for small or dense graphs, a segment sum over the edge list
    otherwise (no $O(N^2)$ step for a sparse graph).
    """
    values = jnp.asarray(values)
    n = graph.num_nodes
    num_edges = graph.senders.shape[-1]
    if n <= DENSE_NODES or num_edges * 4 >= n * n:
        flat = values.reshape(n, -1)
        return (laplacian(graph) @ flat).reshape(values.shape)
    w = graph.weights.reshape((-1,) + (1,) * (values.ndim - 1))
    diff = w * (values[graph.senders] - values[graph.receivers])
    return jax.ops.segment_sum(diff, graph.senders, num_segments=n)


DENSE_NODES = 32
"""Up to this many nodes the Laplacian is applied as a dense product."""


def with_canonical_edges(graph: Graph) -> Graph:
    """The same graph (or `Graph.stack` batch) with an edge list whose length depends
    on the number of nodes only, so that every graph on `N` nodes runs one compiled
    program: every ordered pair up to `DENSE_NODES` nodes (where the Laplacian is a
    dense product anyway), else the edges padded to a power of two with the
    zero-weight pair `(0, 0)`, which adds exactly nothing. Traced graphs are returned
    as they are."""
    if check.is_traced((graph.adjacency, graph.senders)):
        return graph
    n = graph.num_nodes
    senders = np.asarray(graph.senders).reshape(-1, graph.senders.shape[-1])[0]
    receivers = np.asarray(graph.receivers).reshape(-1, graph.receivers.shape[-1])[0]
    if n <= DENSE_NODES:
        s, r = np.nonzero(~np.eye(n, dtype=bool))
    else:
        size = max(1, min(n * n, 1 << max(0, int(senders.size - 1).bit_length())))
        s = np.zeros(size, np.int32)
        r = np.zeros(size, np.int32)
        s[: senders.size], r[: receivers.size] = senders, receivers
    if s.size == senders.size and np.array_equal(s, senders) and np.array_equal(r, receivers):
        return graph
    batch = graph.adjacency.shape[:-2]
    return Graph(
        graph.adjacency,
        senders=np.broadcast_to(s.astype(np.int32), batch + s.shape),
        receivers=np.broadcast_to(r.astype(np.int32), batch + r.shape),
    )


def check_graphs(graphs: Graph, num_agents: int) -> None:
    """Checks one graph or a `Graph.stack` batch passed as `graphs` for a game of
    `num_agents` agents: one node per agent and, when concrete, every graph
    connected (partial information needs it)."""
    if graphs.num_nodes != num_agents:
        raise ValueError(
            f"`graphs` have {graphs.num_nodes} nodes but the game has {num_agents} "
            "agents; use graphs with one node per agent."
        )
    adjacency = graphs.adjacency
    if check.is_traced(adjacency):
        return
    batch = np.asarray(adjacency).reshape((-1,) + adjacency.shape[-2:])
    for k, a in enumerate(batch):
        if not is_connected(Graph(a)):
            which = "`graphs`" if adjacency.ndim == 2 else f"`graphs`: graph {k}"
            raise ValueError(
                f"{which} is disconnected: partial information needs a connected "
                "communication graph; add edges or use full information "
                "(`graphs=None`)."
            )
