"""The training and held-out draws of `tune`: batches of $w(0)$ and of graphs."""

import inspect
from typing import Optional

import jax
import jax.numpy as jnp

from .._core.custom_types import Array
from .._games.graph import check_graphs, Graph
from .._games.network import LinkFailures, SwitchingGraph
from .._games.sets import Ball, Box, sample_w


# --------------------------------------------------------------------------------------
# Batches of w(0) and graphs.


def derive_key(key, salts) -> Array:
    """`fold_in(... fold_in(key, salts[0]) ..., salts[-1])`, for a user's sampler or
    graph family that takes a key (nejax's own draws fold the salts inside their
    compiled sampler instead)."""
    for salt in salts:
        key = jax.random.fold_in(key, salt)
    return key


def _draw(
    source, key, salts, size: Optional[int], name: str, shape: tuple, live=None
) -> Array:
    """A `(B, N, q)` batch from an array, a `.sample(key, n[, shape])` object (e.g.
    `nejax.Box`, drawn over the `live` entries) or a callable `key -> array`, with
    the key `derive_key(key, salts)`."""
    if isinstance(source, (Box, Ball)):
        if size is None:
            raise ValueError(f"`{name}` is a sampler: pass `batch_size`.")
        # One compiled sampler for every batch (an eager `W.sample` compiles op by op).
        return sample_w(source, key, size, shape, live, salt=salts)
    if callable(getattr(source, "sample", None)) or callable(source):
        key = derive_key(key, salts)
    if callable(getattr(source, "sample", None)):
        if size is None:
            raise ValueError(f"`{name}` is a sampler: pass `batch_size`.")
        try:
            takes_shape = len(inspect.signature(source.sample).parameters) >= 3
        except (TypeError, ValueError):
            takes_shape = False
        # Other sets may not take the sample shape.
        out = (
            source.sample(key, size, shape) if takes_shape else source.sample(key, size)
        )
    elif callable(source):
        out = source(key)
    else:
        out = source
    out = jnp.asarray(out, jnp.result_type(float))
    if out.ndim != 3 or out.shape[1:] != shape or out.shape[0] < 1:
        raise ValueError(
            f"`{name}` must give disturbance states w(0) of shape (B, N, q) = "
            f"(B, {shape[0]}, {shape[1]}), got {out.shape}."
        )
    return out


def _is_sampler(source) -> bool:
    return callable(getattr(source, "sample", None)) or callable(source)


def _as_batch(graph: Graph) -> Graph:
    """One graph as a batch of one (works under a trace, unlike `Graph.stack`)."""
    return jax.tree_util.tree_map(lambda x: x[None], graph)


def refuse_link_failures(graphs) -> None:
    """`tune` trains on a fixed schedule: random failures are refused."""
    if isinstance(graphs, LinkFailures):
        raise ValueError(
            "`graphs`: `tune` needs a fixed schedule (a `Graph`, a `Graph.stack` batch "
            "or a `GraphSchedule`): random `LinkFailures` would change the loss at "
            "every draw; tune on a `GraphSchedule`, then check the gains under "
            "failures with `nejax.montecarlo`."
        )


def _draw_graphs(graphs, key, n_agents: int, salts=()) -> Optional[Graph]:
    """A stacked batch of graphs (leading axis), or `None` for full information; a
    callable family is called with `derive_key(key, salts)`."""
    if graphs is None:
        return None
    if isinstance(graphs, SwitchingGraph):  # a schedule, resolved by `tune`
        return graphs
    refuse_link_failures(graphs)
    if not isinstance(graphs, Graph) and callable(graphs):
        graphs = graphs(derive_key(key, salts))
    if not isinstance(graphs, Graph):
        raise ValueError(
            "`graphs` must be None, a `nejax.Graph` (one graph or a `Graph.stack` "
            f"batch) or a callable `key -> Graph`, got {type(graphs).__name__}."
        )
    if graphs.adjacency.ndim == 2:
        graphs = _as_batch(graphs)
    check_graphs(graphs, n_agents)
    return graphs


class _Batches:
    """The training draws of step `s`: `(w0s, graphs)`, fixed (salts `(0,)`) or
    redrawn with the salts `(0, s)` (w(0)) and `(0, s, 1)` (graphs) of `key` (see
    `derive_key`)."""

    def __init__(self, W, graphs, key, batch_size, resample, shape, live, n_a, need_w):
        self.W, self.graphs, self.key = W, graphs, key
        self.batch_size, self.shape, self.n_a, self.need_w = batch_size, shape, n_a, need_w
        self.live = live
        self.fresh_w = need_w and resample and _is_sampler(W)
        self.fresh_g = resample and callable(graphs) and not isinstance(graphs, Graph)
        self.fixed_w = (
            _draw(W, key, (0,), batch_size, "W", shape, live)
            if need_w and not self.fresh_w
            else None
        )
        self.fixed_g = None if self.fresh_g else _draw_graphs(graphs, key, n_a, (0,))
        self.first = self._draw(0)

    def _draw(self, s: int):
        w0s = (
            _draw(self.W, self.key, (0, s), self.batch_size, "W", self.shape, self.live)
            if self.fresh_w
            else self.fixed_w
        )
        if self.fresh_g:
            g = _draw_graphs(self.graphs, self.key, self.n_a, (0, s, 1))
        else:
            g = self.fixed_g
        return w0s, g

    def __call__(self, s: int):
        return self.first if s == 0 else self._draw(s)
