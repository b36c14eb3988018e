"""Networks as they are: communication graphs that switch, and links that fail.

A fixed `Graph` assumes that every link carries every broadcast at every instant.
The classes here replace it wherever a `graph` (or `graphs`) is accepted:

- `GraphSchedule`: piecewise-constant switching between given graphs at given times,
  or periodically;
- `LinkFailures`: each link of a base graph fails and recovers as a two-state Markov
  chain (fail rate $\\lambda_f$ when up, recovery rate $\\lambda_r$ when down), one
  independent history per trajectory drawn from the key.

The closed loop reads the graph at the time it is evaluated, and the integrator
never steps across a switch: the switching times are handed to diffrax's step-size
controller as `jump_ts`, so every step sees one graph and keeps the solver's order.
Switching times and graphs are data: a schedule of the same size (number of graphs,
of switches in the horizon) compiles nothing new.

**What the theory guarantees.** The paper's convergence theorem assumes one fixed,
connected graph. For a time-varying graph it says nothing: a graph may even be
disconnected at some instants (nejax requires only the union over the schedule to be
connected). Frozen-graph stability of every graph does not imply stability under
switching (switching faster than the loop's time constants can destabilise it, a
slow enough switching cannot), and `nejax.certify` refuses a time-varying graph for
that reason: certify the graphs one by one, and simulate the switching.
"""

from collections.abc import Sequence
import math
from typing import Optional, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array
from .._core.program import program
from .graph import Graph, is_connected


class GraphSchedule(eqx.Module):
    """Piecewise-constant switching between graphs on the same nodes.

    **Arguments:**

    - `graphs`: `K` graphs on the same nodes (a list, or a `Graph.stack` batch).
    - `times`: the `K - 1` switching times, strictly increasing: graph `k` acts on
      $[t_{k-1}, t_k)$ (graph 0 before `times[0]`, graph `K - 1` after the last).
    - `period`: with a period $P$, the schedule repeats: the graph at $t$ is the one
      at $t \\bmod P$, and `times` must lie in $(0, P)$.

    The union of the graphs must be connected (each graph may be disconnected).
    """

    adjacency: Array
    times: Array
    period: Optional[Array]

    def __init__(self, graphs: Union[Graph, Sequence[Graph]], times, *, period=None):
        if isinstance(graphs, Graph):
            adjacency = np.asarray(graphs.adjacency, float)
            if adjacency.ndim == 2:
                adjacency = adjacency[None]
        else:
            graphs = list(graphs)
            if not graphs or not all(isinstance(g, Graph) for g in graphs):
                raise TypeError(
                    "GraphSchedule: `graphs` must be a non-empty list of `nejax.Graph` "
                    "or a `Graph.stack` batch."
                )
            sizes = {g.num_nodes for g in graphs}
            if len(sizes) != 1 or any(g.adjacency.ndim != 2 for g in graphs):
                raise ValueError(
                    f"GraphSchedule: the graphs must be single graphs on the same nodes, "
                    f"got sizes {sorted(sizes)}."
                )
            adjacency = np.stack([np.asarray(g.adjacency, float) for g in graphs])
        times = check.finite_array("GraphSchedule: `times`", np.asarray(times, float).reshape(-1))
        k = adjacency.shape[0]
        if times.shape != (k - 1,):
            raise ValueError(
                f"GraphSchedule: {k} graphs need {k - 1} switching times, got "
                f"{times.shape[0]}."
            )
        if np.any(np.diff(times) <= 0):
            raise ValueError(
                f"GraphSchedule: `times` must be strictly increasing (no overlapping or "
                f"unsorted switches), got {times}."
            )
        if period is not None:
            period = check.positive("GraphSchedule: `period`", period)
            if times.size and not (times[0] > 0 and times[-1] < period):
                raise ValueError(
                    f"GraphSchedule: with `period` = {period:g} the switching times must "
                    f"lie in (0, period), got {times}."
                )
        union = adjacency.max(axis=0)
        if not is_connected(Graph(union)):
            raise ValueError(
                "GraphSchedule: the union of the graphs is disconnected, so some agents "
                "never hear from the others: no schedule of these graphs can reach the "
                "Nash equilibrium in partial information. Add edges."
            )
        dtype = jnp.result_type(float)
        self.adjacency = check.to_device(adjacency, dtype)
        self.times = check.to_device(times, dtype)
        self.period = None if period is None else check.to_device(period, dtype)

    @property
    def num_nodes(self) -> int:
        return self.adjacency.shape[-1]

    @property
    def graphs(self) -> list[Graph]:
        """The schedule's graphs."""
        return [Graph(a) for a in np.asarray(self.adjacency)]

    def union(self) -> Graph:
        """Every link that is up at some time (the structure the loop is built on)."""
        return Graph(np.asarray(self.adjacency).max(axis=0))

    def switches(self, t0: float, t1: float) -> np.ndarray:
        """The switching times in $(t_0, t_1)$ (host, numpy)."""
        times = np.asarray(self.times)
        if self.period is None:
            return times[(times > t0) & (times < t1)]
        period = float(self.period)
        starts = period * np.arange(math.floor(t0 / period), math.ceil(t1 / period) + 1)
        every = (starts[:, None] + np.concatenate([[0.0], times])[None, :]).reshape(-1)
        return every[(every > t0) & (every < t1)]

    def resolve(self, t0: float, t1: float) -> "SwitchingGraph":
        """The schedule over $[t_0, t_1]$ with its switching times listed (padded to a
        power of two with `inf`, so that horizons of similar length share a program)."""
        jumps = self.switches(t0, t1)
        size = 0 if jumps.size == 0 else 1 << int(jumps.size - 1).bit_length()
        padded = np.full(size, np.inf)
        padded[: jumps.size] = jumps
        return SwitchingGraph(self.adjacency, self.times, self.period, check.to_device(padded, self.times.dtype))


class SwitchingGraph(eqx.Module):
    """A `GraphSchedule` resolved over a horizon (what the closed loop reads)."""

    adjacency: Array
    times: Array
    period: Optional[Array]
    jump_ts: Array

    def adjacency_at(self, t) -> Array:
        tau = t if self.period is None else jnp.mod(t, self.period)
        index = jnp.searchsorted(self.times, tau, side="right")
        return self.adjacency[index]


class LinkFailures(eqx.Module):
    """Links that fail and recover at random: each undirected link of `graph` is a
    two-state Markov chain, up $\\to$ down at rate `fail_rate` $\\lambda_f$ and down
    $\\to$ up at rate `recover_rate` $\\lambda_r$, independent of the others. Each
    trajectory draws its own history from its key (`montecarlo`: trajectory `i` from
    `fold_in(fold_in(key, 3), i)`), so a batch has independent failure histories
    and is reproducible.

    **Arguments:**

    - `graph`: the base graph (every link that can be up); connected.
    - `fail_rate`, `recover_rate`: $\\lambda_f, \\lambda_r > 0$ (per unit time).
    - `start`: `"stationary"` (default: each link up with probability
      $\\lambda_r / (\\lambda_f + \\lambda_r)$, the chain's stationary law) or `"up"`.

    The fraction of time a link is up tends to $\\lambda_r / (\\lambda_f + \\lambda_r)$.
    """

    adjacency: Array
    links_i: Array
    links_j: Array
    fail_rate: Array
    recover_rate: Array
    stationary_start: bool = eqx.field(static=True)

    def __init__(self, graph: Graph, *, fail_rate, recover_rate, start: str = "stationary"):
        if not isinstance(graph, Graph) or graph.adjacency.ndim != 2:
            raise TypeError("LinkFailures: `graph` must be one `nejax.Graph`.")
        if not is_connected(graph):
            raise ValueError("LinkFailures: the base `graph` is disconnected; add edges.")
        fail = check.real("LinkFailures: `fail_rate`", fail_rate, minimum=0.0, exclusive=True)
        recover = check.real("LinkFailures: `recover_rate`", recover_rate, minimum=0.0, exclusive=True)
        start = check.choice("LinkFailures: `start`", start, ("stationary", "up"))
        dtype = jnp.result_type(float)
        a = np.asarray(graph.adjacency, float)
        i, j = np.nonzero(np.triu(a, 1))
        self.adjacency = check.to_device(a, dtype)
        self.links_i = check.to_device(i.astype(np.int32))
        self.links_j = check.to_device(j.astype(np.int32))
        self.fail_rate = check.to_device(fail, dtype)
        self.recover_rate = check.to_device(recover, dtype)
        self.stationary_start = start == "stationary"

    @property
    def num_nodes(self) -> int:
        return self.adjacency.shape[-1]

    @property
    def up_probability(self) -> float:
        """The stationary probability $\\lambda_r / (\\lambda_f + \\lambda_r)$ that a link
        is up."""
        return float(self.recover_rate / (self.fail_rate + self.recover_rate))

    def union(self) -> Graph:
        return Graph(np.asarray(self.adjacency))

    def capacity(self, t1: float) -> int:
        """How many switches per link a history over $[0, t_1]$ holds: the mean number
        plus ten standard deviations (a Poisson bound), a power of two."""
        f, r = float(self.fail_rate), float(self.recover_rate)
        mean = t1 * 2.0 * f * r / (f + r)
        need = mean + 10.0 * math.sqrt(mean + 1.0) + 4.0
        return 1 << int(math.ceil(need) - 1).bit_length()

    def history(self, key, t1, capacity: int) -> "FailureHistory":
        """One random failure history over $[0, t_1]$ (traceable: `jax.vmap` over
        keys draws a batch). `capacity` switches per link (see `capacity`)."""
        n_links = self.links_i.shape[0]
        k_start, k_times = jax.random.split(key)
        p_up = self.recover_rate / (self.fail_rate + self.recover_rate)
        if self.stationary_start:
            up0 = jax.random.uniform(k_start, (n_links,)) < p_up
        else:
            up0 = jnp.ones((n_links,), bool)
        # Alternating holding times: up ones at rate fail_rate, down ones at recover_rate.
        parity = (jnp.arange(capacity)[None, :] % 2 == 0) == up0[:, None]
        rates = jnp.where(parity, self.fail_rate, self.recover_rate)
        holding = jax.random.exponential(k_times, (n_links, capacity)) / rates
        times = jnp.cumsum(holding, axis=1)
        complete = jnp.all(times[:, -1] >= t1)
        jumps = jnp.sort(jnp.where(times < t1, times, jnp.inf).reshape(-1))
        return FailureHistory(
            self.adjacency, self.links_i, self.links_j, up0, times, jumps, complete
        )


class FailureHistory(eqx.Module):
    """One history of `LinkFailures` (what the closed loop reads): link `k` between
    `links_i[k]` and `links_j[k]` starts up when `up0[k]` and switches at
    `times[k]`; `complete` says that the history covers the horizon."""

    adjacency: Array
    links_i: Array
    links_j: Array
    up0: Array
    times: Array
    jump_ts: Array
    complete: Array

    def up_at(self, t) -> Array:
        """Which links are up at `t`, shape `(links,)`."""
        switched = jnp.sum(self.times <= t, axis=1) % 2 == 1
        return self.up0 != switched

    def adjacency_at(self, t) -> Array:
        up = self.up_at(t).astype(self.adjacency.dtype)
        mask = jnp.zeros_like(self.adjacency)
        mask = mask.at[self.links_i, self.links_j].set(up).at[self.links_j, self.links_i].set(up)
        return self.adjacency * mask


TimeVarying = (SwitchingGraph, FailureHistory)
"""The resolved time-varying graphs a `ClosedLoop` reads."""


def union_adjacency(network) -> Array:
    """Every link that is up at some time: the fixed structure the loop is built on."""
    if isinstance(network, SwitchingGraph):
        if isinstance(network.adjacency, jax.core.Tracer):
            return jnp.max(network.adjacency, axis=0)
        return np.max(np.asarray(network.adjacency), axis=0)  # no kernel to compile
    return network.adjacency


@program("nejax.link_failures")
def _draw_history(failures: LinkFailures, key, t1, *, capacity: int) -> FailureHistory:
    return failures.history(key, t1, capacity)


def resolve_network(graph, t0: float, t1: float, key=None):
    """`graph` as the closed loop reads it over $[t_0, t_1]$: a `Graph` or `None` as
    it is, a `GraphSchedule` with its switching times, a `LinkFailures` history drawn
    from `fold_in(key, 3)` (the key is required)."""
    if isinstance(graph, GraphSchedule):
        return graph.resolve(t0, t1)
    if isinstance(graph, LinkFailures):
        if key is None:
            raise ValueError(
                "`key` is required with `LinkFailures`: it draws the failure history; "
                "pass `key=jax.random.key(0)`."
            )
        key = jax.random.fold_in(jnp.asarray(check.prng_key("key", key)), 3)
        history = _draw_history(graph, key, jnp.asarray(t1, graph.adjacency.dtype), capacity=graph.capacity(t1))
        if not bool(history.complete):  # 10 standard deviations: never in practice
            raise RuntimeError("internal error: the failure history does not cover the horizon")
        return history
    return graph


def refuse_time_varying(graph, what: str) -> None:
    """A `ValueError` for a tool that needs one fixed graph, given a time-varying one."""
    if isinstance(graph, (GraphSchedule, LinkFailures) + TimeVarying):
        raise ValueError(
            f"{what} needs one fixed graph, and the paper's theorem assumes one: a "
            f"`{type(graph).__name__}` is not covered. Frozen-graph stability of every "
            "graph does not imply stability under switching; certify the graphs one by "
            "one (`[nejax.certify(game, agents, g) for g in schedule.graphs]`) and "
            "simulate the switching (`nejax.simulate`, `nejax.montecarlo`)."
        )
