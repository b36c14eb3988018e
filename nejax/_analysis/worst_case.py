"""`worst_case`: the initial exosystem state $w(0) \\in \\mathcal{W}$ that maximises a loss.

Two paths:

- **exact** (quadratic games, `loss` `"ise"` or `"itse"`): the loss is the quadratic
  form $\\ell(w) = w^\\top M w + 2 m^\\top w + c$ of `nejax.exact_loss`, with
  $M \\succeq 0$ (averaged over the graphs of a batch).
    - Over a `Ball` $\\|w - w_c\\| \\le r$: with $w = w_c + u$, the trust-region problem
      $\\max_{\\|u\\| \\le r} u^\\top M u + 2 g^\\top u$, $g = M w_c + m$, solved
      exactly. With $M = V \\operatorname{diag}(\\mu) V^\\top$ and
      $\\tilde g = V^\\top g$, the maximiser is $u = V \\tilde u$,
      $\\tilde u_i = \\tilde g_i / (\\lambda - \\mu_i)$, where $\\lambda \\ge \\mu_{\\max}$
      solves the secular equation $\\sum_i \\tilde g_i^2 / (\\lambda - \\mu_i)^2 = r^2$
      (found by bisection on $\\log(\\lambda - \\mu_{\\max})$ to machine precision). In
      the *hard case* ($\\tilde g$ has no component on the top eigenspace and the
      sum stays below $r^2$ at $\\lambda = \\mu_{\\max}$) $\\lambda = \\mu_{\\max}$ and a
      top eigenvector fills the remaining norm.
    - Over a `Box`: a convex quadratic's maximum over a box lies at a vertex. With
      $k$ free coordinates (live entries with `low < high`), all $2^k$ vertices are
      enumerated when $k \\le$ `max_enumeration` (default 16, 65 536 vertices, well
      under a second). Beyond that the result is the best vertex found by a greedy
      one-flip ascent from several starts (the signs of $g$, of the top eigenvectors
      of $M$ and random vertices) together with an upper **bound**: the smaller of the
      trust-region maximum over the box's circumscribed ball and
      $\\ell(\\text{mid}) + \\sum_{ij} |h_i M_{ij} h_j| + 2 \\sum_i |h_i g_i|$
      ($h$ the half-widths); the result is exact only if the best vertex reaches it.
- **ascent** (any game or loss): projected gradient ascent on the simulated loss
  through `nejax.simulate` with an `optax` optimiser (default Adam, step 0.2 with a
  cosine decay, in coordinates where $\\mathcal W$ is the unit box or ball), from
  several starts (the set's centre and uniform draws from $\\mathcal W$). It reports
  the best loss evaluated: a lower bound on the maximum, an *estimate*, with the
  starts used.

Padded entries of $w$ (beyond an agent's exosystem size) affect nothing: they are kept
at the set's centre (a `Box`'s midpoint) and left out of every search, so a `Ball`'s
whole radius goes to the live entries.
"""

from collections.abc import Callable
import dataclasses
import functools
from typing import NamedTuple, Optional, Union

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike, Float, RealScalarLike
from .._core.options import (
    initial_conditions as merge_initial_conditions,
    InitialConditions,
    step_size_options,
)
from .._core.program import Program, program
from .._games.game import equilibrium_or_given, Game
from .._games.graph import check_graphs, Graph
from .._games.network import GraphSchedule, LinkFailures, refuse_time_varying
from .._games.quadratic import is_quadratic
from .._games.sets import Ball, Box, live_entries, sample_w
from .._laws.agent import Agents, structural_internal_model
from .._laws.gains import broadcast_law
from .._laws.law import AbstractLaw
from .._loop.closed_loop import ClosedLoop
from .._loop.linear import is_affine, is_autonomous
from .._loop.losses import loss_function
from .._loop.simulate import simulate
from .._loop.solution import Solution
from .exact import (
    _check_set,
    _exact_loss,
    _horizon,
    _initial_observer,
    _value,
    CONVERGED,
    EXACT_LOSSES,
    initial_conditions,
    law_exact_loss,
    law_initial_state,
    NOT_FINITE,
    NOT_HURWITZ,
    quadratic_loss,
    QuadraticLoss,
    require_quadratic,
    STATUS_REASONS,
)


METHODS = ("auto", "exact", "ascent")
_BISECTIONS = 200


class WorstCase(eqx.Module):
    """What `nejax.worst_case` returns.

    - `exact`: `True` when `value` is the maximum of the loss over $\\mathcal W$ (to
      rounding); `False` for an estimate (a lower bound: the loss at a point of
      $\\mathcal W$).
    - `w0`: the maximiser found, shape `(N, q)` (padded entries at the set's centre).
    - `value`: the loss at `w0` (`inf` if the loop does not converge: see `reason`).
    - `bound`: an upper bound on the maximum (equal to `value` when `exact`), or `None`
      when none is known (the ascent path).
    - `method`: `"trust_region"` (Ball), `"vertex_enumeration"` (small Box),
      `"vertex_search"` (large Box: best vertex and a bound), `"projected_ascent"`,
      or `"not_converged"` (exact path, a loop that does not converge: the loss is
      `inf` at every $w(0)$ that excites the error, see `reason`).
    - `reason`: the exact loss's `status` in words (`None` for the ascent path).
    - `starts`: the starting points of the ascent, shape `(S, N, q)` (`None`
      otherwise); `start_values`: the loss at each start; `values`: the best loss
      reached from each start; `failures`: loss evaluations that were not finite
      (failed solves, left out); `steps`: ascent steps per start.
    - `num_vertices`: the vertices evaluated, all $2^k$ of them (`"vertex_enumeration"`);
      `None` otherwise (`"vertex_search"` does not count the vertices its ascents
      visit: see `num_starts`).
    - `num_starts`: the starts of the search: the greedy one-flip ascents of
      `"vertex_search"` (the signs of $g$, of the top eigenvectors of $M$ with both
      signs, and 32 random vertices) or the projected ascents of
      `"projected_ascent"`; `None` for the exact methods.
    """

    exact: bool = eqx.field(static=True)
    w0: Float[Array, "agents q"]
    value: Float[Array, ""]
    bound: Optional[Float[Array, ""]]
    method: str = eqx.field(static=True)
    reason: Optional[str] = eqx.field(static=True, default=None)
    starts: Optional[Array] = None
    start_values: Optional[Array] = None
    values: Optional[Array] = None
    failures: Optional[int] = eqx.field(static=True, default=None)
    steps: Optional[int] = eqx.field(static=True, default=None)
    num_vertices: Optional[int] = eqx.field(static=True, default=None)
    num_starts: Optional[int] = eqx.field(static=True, default=None)

    def __str__(self) -> str:
        kind = "exact" if self.exact else "estimate"
        text = f"worst case ({kind}, {self.method}): loss {float(self.value):.6g}"
        if self.bound is not None and not self.exact:
            text += f" <= max <= {float(self.bound):.6g}"
        if self.num_vertices is not None:
            text += f" over all {self.num_vertices} vertices"
        if self.starts is not None:
            text += f" from {self.starts.shape[0]} starts x {self.steps} steps"
        elif self.num_starts is not None:
            text += f", the best of {self.num_starts} greedy vertex ascents"
        if self.reason is not None and not np.isfinite(float(self.value)):
            text += f"; {self.reason}"
        return text


# --------------------------------------------------------------------------------------
# The maximum of a quadratic over a ball: the trust-region problem.


def ball_maximum(
    M: Float[Array, "k k"], g: Float[Array, " k"], radius: RealScalarLike
) -> tuple[Float[Array, " k"], Float[Array, ""]]:
    """$\\max_{\\|u\\| \\le r} u^\\top M u + 2 g^\\top u$ for a symmetric `M`, exactly.

    See this module's docstring: the eigen-decomposition of $M$ and the secular
    equation, hard case included. Pure JAX (`jit`, `vmap`); differentiate the loss at
    the returned maximiser (Danskin), not through this function.

    **Returns:** `(u, value)`.
    """
    M = 0.5 * (M + M.T)
    dtype = M.dtype
    r = jnp.asarray(radius, dtype)
    k = g.shape[0]
    if k == 0:
        return jnp.zeros(0, dtype), jnp.zeros((), dtype)
    mu, V = jnp.linalg.eigh(M)
    gt = V.T @ g
    mu_max = mu[-1]
    scale = jnp.maximum(jnp.max(jnp.abs(mu)), jnp.finfo(dtype).tiny)
    gap = mu_max - mu  # >= 0
    top = gap <= 1e-12 * scale
    g_norm = jnp.linalg.norm(g)
    safe_r = jnp.where(r > 0, r, 1.0)

    def norm2(delta):  # ||u(lambda)||^2 at lambda = mu_max + delta
        return jnp.sum(gt**2 / (gap + delta) ** 2)

    # The root lies in (0, ||g|| / r]; search log(delta) between 1e-16 scale and that.
    hi = jnp.maximum(g_norm / safe_r, 1e-300)
    lo = jnp.minimum(jnp.maximum(1e-16 * scale, 1e-300), hi)
    log_lo, log_hi = jnp.log(lo), jnp.log(hi)

    def bisect(_, bounds):
        a, b = bounds
        mid = 0.5 * (a + b)
        big = norm2(jnp.exp(mid)) > r**2
        return jnp.where(big, mid, a), jnp.where(big, b, mid)

    log_lo, log_hi = jax.lax.fori_loop(0, _BISECTIONS, bisect, (log_lo, log_hi))
    delta = jnp.exp(log_hi)
    hard = norm2(lo) <= r**2
    # Easy case: u~ = g~ / (lambda - mu). Hard case: lambda = mu_max, the non-top part
    # of g~ / (mu_max - mu), plus a top eigenvector filling the norm up to r.
    easy_u = gt / (gap + delta)
    rest = jnp.where(top, 0.0, gt / jnp.where(top, 1.0, gap))
    # Fill along the top eigenvector with the largest |g~| (its sign: next to the hard
    # case that component is tiny but not zero).
    fill_at = jnp.argmax(jnp.where(top, jnp.abs(gt), -1.0))
    fill = jnp.sqrt(jnp.maximum(r**2 - jnp.sum(rest**2), 0.0))
    sign = jnp.where(gt[fill_at] < 0, -1.0, 1.0)
    hard_u = rest + sign * fill * jax.nn.one_hot(fill_at, k, dtype=dtype)
    ut = jnp.where(hard, hard_u, easy_u)
    ut = jnp.where(r > 0, ut, 0.0)
    value = jnp.sum(mu * ut**2) + 2.0 * jnp.sum(gt * ut)
    return V @ ut, value


# --------------------------------------------------------------------------------------
# The maximum of a convex quadratic over a box: a vertex.


def _sign_vectors(k: int) -> np.ndarray:
    bits = (np.arange(2**k)[:, None] >> np.arange(k)[None, :]) & 1
    return (2.0 * bits - 1.0).astype(float)


def box_vertex_maximum(
    B: Float[Array, "k k"], b: Float[Array, " k"]
) -> tuple[Float[Array, " k"], Float[Array, ""]]:
    """$\\max_{s \\in \\{-1, 1\\}^k} s^\\top B s + 2 b^\\top s$ by enumerating all $2^k$
    sign vectors (in blocks of $2^{12}$, so memory stays small). Pure JAX.

    **Returns:** `(s, value)`.
    """
    k = b.shape[0]
    dtype = b.dtype
    if k == 0:
        return jnp.zeros(0, dtype), jnp.zeros((), dtype)
    k_low = min(k, 12)
    low = jnp.asarray(_sign_vectors(k_low), dtype)  # (2^k_low, k_low)
    high = jnp.asarray(_sign_vectors(k - k_low), dtype)  # (2^(k - k_low), k - k_low)
    B_ll, B_lh, B_hh = B[:k_low, :k_low], B[:k_low, k_low:], B[k_low:, k_low:]
    b_l, b_h = b[:k_low], b[k_low:]
    base = jnp.einsum("vi,ij,vj->v", low, B_ll, low) + 2.0 * low @ b_l

    def block(carry, h):
        best, best_j, best_h = carry
        s_high = high[h]
        values = (
            base
            + 2.0 * low @ (B_lh @ s_high)
            + s_high @ B_hh @ s_high
            + 2.0 * b_h @ s_high
        )
        j = jnp.argmax(values).astype(jnp.int32)
        better = values[j] > best
        return (
            jnp.where(better, values[j], best),
            jnp.where(better, j, best_j),
            jnp.where(better, h, best_h),
        ), None

    init = (
        jnp.asarray(-jnp.inf, dtype),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
    )
    (value, j, h), _ = jax.lax.scan(
        block, init, jnp.arange(high.shape[0], dtype=jnp.int32)
    )
    return jnp.concatenate([low[j], high[h]]), value


def box_vertex_search(
    B: Float[Array, "k k"], b: Float[Array, " k"], starts: Float[Array, "S k"]
) -> tuple[Float[Array, " k"], Float[Array, ""]]:
    """A local maximum of $s^\\top B s + 2 b^\\top s$ over sign vectors from each start:
    flip the coordinate that gains most, $\\Delta_i = 4 B_{ii} - 4 s_i ((B s)_i + b_i)$,
    until no flip gains. Pure JAX. **Returns:** the best `(s, value)` over the starts."""
    k = b.shape[0]
    tol = 1e-13 * (1.0 + jnp.sum(jnp.abs(B)) + jnp.sum(jnp.abs(b)))
    diag = jnp.diag(B)

    def ascend(s):
        def cond(carry):
            s, it = carry
            gains = 4.0 * diag - 4.0 * s * (B @ s + b)
            return (jnp.max(gains) > tol) & (it < 50 * k + 100)

        def body(carry):
            s, it = carry
            gains = 4.0 * diag - 4.0 * s * (B @ s + b)
            i = jnp.argmax(gains)
            return s.at[i].multiply(-1.0), it + 1

        s, _ = jax.lax.while_loop(cond, body, (s, 0))
        return s, s @ B @ s + 2.0 * b @ s

    ss, values = jax.vmap(ascend)(starts)
    j = jnp.argmax(values)
    return ss[j], values[j]


# --------------------------------------------------------------------------------------
# The exact path.


def _combined(batch: QuadraticLoss) -> QuadraticLoss:
    """The mean of a batch of quadratic forms (over graphs): the mean loss."""
    status = batch.status
    worst = jnp.where(
        jnp.any(status == NOT_FINITE),
        NOT_FINITE,
        jnp.where(jnp.any(status == NOT_HURWITZ), NOT_HURWITZ, jnp.max(status)),
    )
    return QuadraticLoss(
        M=jnp.mean(batch.M, axis=0),
        m=jnp.mean(batch.m, axis=0),
        c=jnp.mean(batch.c, axis=0),
        status=worst,
        live=batch.live[0],
        x_star=batch.x_star[0],
        t1=None if batch.t1 is None else batch.t1[0],
        loss=batch.loss,
    )


def _mean_quadratic_loss(game, agents, graphs, initial, horizon, itse):
    """The exact loss, averaged over a `Graph.stack` batch (one graph: the same
    compiled function as `nejax.exact_loss`)."""
    agents = structural_internal_model(agents)
    if graphs is None or graphs.adjacency.ndim == 2:
        return _exact_loss(game, agents, graphs, initial, horizon, itse)
    return _batched_quadratic_loss(game, agents, graphs, initial, horizon, itse)


@program("nejax.worst_case.batched_quadratic_loss")
def _batched_quadratic_loss(game, agents, graphs, initial, horizon, itse):
    def one(graph):
        return quadratic_loss(game, agents, graph, loss=itse, t1=horizon, **initial)

    return _combined(jax.vmap(one)(graphs))


class MaximiserPlan(NamedTuple):
    """The static part of the maximisation of a quadratic loss over a `Box` or `Ball`,
    decided on the host from the set's concrete bounds (`maximiser_plan`).

    - `kind`: `"trust_region"` (Ball), `"vertex_enumeration"` (Box, at most
      `max_enumeration` free coordinates) or `"vertex_search"` (a larger Box).
    - `live`: the flat indices of the live entries of $w$.
    - `free`: for a Box, the positions among `live` of the free entries
      (`low < high`); empty for a Ball.
    """

    kind: str
    live: tuple
    free: tuple

    @property
    def exact(self) -> bool:
        """Whether the maximiser is exact (vertex search gives a local maximum)."""
        return self.kind != "vertex_search"

    @property
    def num_vertices(self) -> Optional[int]:
        """The vertices enumerated ($2^k$), or `None` (not an enumeration)."""
        return 2 ** len(self.free) if self.kind == "vertex_enumeration" else None

    @property
    def num_starts(self) -> Optional[int]:
        """The greedy ascents of a vertex search (`_search_starts`), or `None`."""
        if self.kind != "vertex_search":
            return None
        return 1 + 2 * min(3, len(self.free)) + _NUM_RANDOM_STARTS


def maximiser_plan(W, live: np.ndarray, max_enumeration: int = 16) -> MaximiserPlan:
    """The `MaximiserPlan` for set `W` (concrete) and the live-entry mask `live`."""
    shape = live.shape
    idx = np.flatnonzero(live.reshape(-1))
    if isinstance(W, Ball):
        return MaximiserPlan("trust_region", tuple(idx.tolist()), ())
    half = np.broadcast_to(0.5 * (np.asarray(W.high) - np.asarray(W.low)), shape)
    pos = np.flatnonzero(half.reshape(-1)[idx] > 0)
    kind = "vertex_enumeration" if len(pos) <= max_enumeration else "vertex_search"
    return MaximiserPlan(kind, tuple(idx.tolist()), tuple(pos.tolist()))


def _live_parts(quad: QuadraticLoss, plan: MaximiserPlan):
    idx = np.asarray(plan.live, dtype=int)
    size = quad.m.size
    M = quad.M.reshape(size, size)[np.ix_(idx, idx)]
    return M, quad.m.reshape(-1)[idx], idx


def _box_form(quad: QuadraticLoss, W: Box, plan: MaximiserPlan):
    """The loss on the vertices $w = \\text{mid} + h \\odot s$ as
    $s^\\top B s + 2 b^\\top s + \\ell(\\text{mid})$, with the map `at(s)`."""
    M, m, idx = _live_parts(quad, plan)
    shape = quad.m.shape
    low = jnp.broadcast_to(W.low, shape).reshape(-1)
    high = jnp.broadcast_to(W.high, shape).reshape(-1)
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    pos = np.asarray(plan.free, dtype=int)
    free = idx[pos]
    g = (M @ mid[idx] + m)[pos]
    h = half[free]
    B = M[np.ix_(pos, pos)] * h[:, None] * h[None, :]
    b = h * g

    def at(s):
        return mid.at[free].add(h * s).reshape(shape)

    return B, b, at, mid.reshape(shape)


_NUM_RANDOM_STARTS = 32


def _search_starts(B, b, key, num_random: int = _NUM_RANDOM_STARTS):
    """Greedy-ascent starts: the signs of `b`, of the top three eigenvectors of `B`
    (both signs) and `num_random` random vertices."""
    k = b.shape[0]
    starts = [jnp.where(b >= 0, 1.0, -1.0)]
    _, vecs = jnp.linalg.eigh(0.5 * (B + B.T))
    for j in range(1, min(3, k) + 1):
        v = jnp.where(vecs[:, -j] >= 0, 1.0, -1.0)
        starts += [v, -v]
    random = jnp.where(jax.random.bernoulli(key, 0.5, (num_random, k)), 1.0, -1.0)
    return jnp.concatenate([jnp.stack(starts), random.astype(B.dtype)])


def quadratic_maximiser(
    quad: QuadraticLoss, W: Union[Box, Ball], plan: MaximiserPlan, key: Array
) -> tuple[Float[Array, "agents q"], Float[Array, ""]]:
    """The maximiser of the quadratic loss `quad` over `W` and the loss there, as
    `plan` says (exact for `"trust_region"` and `"vertex_enumeration"`, the best
    vertex of a greedy search from several starts for `"vertex_search"`; `key` draws
    its random starts). Pure JAX: `jit`- and `vmap`-able, and traceable inside a
    tuning step. Differentiate the loss *at* the returned maximiser (Danskin), with
    `jax.lax.stop_gradient` on `quad` here. Padded entries stay at the set's centre.

    **Returns:** `(w0, value)`, `w0` of shape `(N, q)`.
    """
    shape = quad.m.shape
    if plan.kind == "trust_region":
        M, m, idx = _live_parts(quad, plan)
        center = jnp.broadcast_to(W.center, shape).astype(M.dtype)
        c_live = center.reshape(-1)[idx]
        u, _ = ball_maximum(M, M @ c_live + m, W.radius)
        w = center.reshape(-1).at[idx].add(u).reshape(shape)
        return w, _value(quad, w)
    B, b, at, _ = _box_form(quad, W, plan)
    if plan.kind == "vertex_enumeration":
        s, _ = box_vertex_maximum(B, b)
    else:
        s, _ = box_vertex_search(B, b, _search_starts(B, b, key))
    w = at(s)
    return w, _value(quad, w)


_quadratic_maximiser_jit = Program(quadratic_maximiser, "nejax.worst_case.quadratic_maximiser")


@program("nejax.worst_case.box_bound")
def _box_bound(quad: QuadraticLoss, W: Box, plan: MaximiserPlan) -> Array:
    """An upper bound on the maximum over a Box (this module's docstring)."""
    B, b, _, mid = _box_form(quad, W, plan)
    k = b.shape[0]
    _, ball = ball_maximum(B, b, jnp.sqrt(float(k)))
    absolute = jnp.sum(jnp.abs(B)) + 2.0 * jnp.sum(jnp.abs(b))
    return _value(quad, mid) + jnp.minimum(ball, absolute)


def _quadratic_maximum(
    quad: QuadraticLoss, W, live: np.ndarray, max_enumeration: int, key
):
    """`(w0, value, bound, plan, exact)` for a quadratic loss."""
    plan = maximiser_plan(W, live, max_enumeration)
    w, value = _quadratic_maximiser_jit(quad, W, plan, key)
    if plan.exact:
        return w, value, value, plan, True
    bound = _box_bound(quad, W, plan)
    exact = bool(float(bound - value) <= 1e-12 * max(1.0, abs(float(bound))))
    return w, value, jnp.maximum(bound, value), plan, exact




# --------------------------------------------------------------------------------------
# The ascent path.


def _unit_map(W, live: np.ndarray):
    """`(to_w, project, to_u)`: $w = $ `to_w(u)` with `u` in the unit box / ball on
    the live (and, for a box, free) entries; `project` maps `u` into it and `to_u`
    inverts `to_w`."""
    shape = live.shape
    mask = jnp.asarray(live)
    if isinstance(W, Ball):
        center = jnp.broadcast_to(W.center, shape)

        def to_w(u):
            return center + W.radius * jnp.where(mask, u, 0.0)

        def project(u):
            u = jnp.where(mask, u, 0.0)
            return u / jnp.maximum(1.0, jnp.sqrt(jnp.sum(u**2)))

        def to_u(w):
            return jnp.where(
                mask, (w - center) / jnp.where(W.radius > 0, W.radius, 1.0), 0.0
            )

        return to_w, project, to_u
    low, high = jnp.broadcast_to(W.low, shape), jnp.broadcast_to(W.high, shape)
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    free = mask & (half > 0)

    def to_w(u):
        return mid + half * jnp.where(free, u, 0.0)

    def project(u):
        return jnp.clip(jnp.where(free, u, 0.0), -1.0, 1.0)

    def to_u(w):
        return jnp.where(free, (w - mid) / jnp.where(half > 0, half, 1.0), 0.0)

    return to_w, project, to_u


def _batch_of_graphs(graphs, t1: float):
    if isinstance(graphs, GraphSchedule):
        resolved = graphs.resolve(0.0, t1)
        return jax.tree_util.tree_map(lambda x: x[None], resolved)
    if graphs is not None and graphs.adjacency.ndim == 2:
        return jax.tree_util.tree_map(lambda x: x[None], graphs)
    return graphs


def _objective(u, game, agents, W, live, graph_batch, loss_fn, options):
    """The simulated loss at $w = $ `to_w(u)` (mean over the graphs), NaN on failure."""
    to_w, _, _ = _unit_map(W, live)
    w0 = to_w(u)

    def one(graph):
        sol = simulate(game, agents, graph=graph, w0=w0, throw=False, **options)
        value = jnp.asarray(loss_fn(sol))
        return jnp.where(sol.succeeded, value, jnp.nan)

    if graph_batch is None:
        return one(None)
    return jnp.mean(jax.vmap(one)(graph_batch))


@program("nejax.worst_case.ascent_step")
def _ascent_step(
    u, state, game, agents, W, live, graph_batch, loss_fn, options, optimizer
):
    """One projected ascent step from every start: `(values at u, next u, state)`."""
    live = np.asarray(live)
    _, project, _ = _unit_map(W, live)

    def objective(ui):
        return _objective(ui, game, agents, W, live, graph_batch, loss_fn, options)

    def value_and_grad(ui):
        if isinstance(options["adjoint"], diffrax.ForwardMode):
            # One tangent per entry of w(0): `jacfwd`, the value as its aux output.
            grad, value = jax.jacfwd(lambda v: (objective(v),) * 2, has_aux=True)(ui)
            return value, grad
        return jax.value_and_grad(objective)(ui)

    values, grads = jax.vmap(value_and_grad)(u)
    u_next, state = ascent_update(u, state, values, grads, project, optimizer)
    return values, u_next, state


def ascent_update(u, state, values, grads, project, optimizer):
    """One projected ascent update of a batch of points `u` (leading axis) with
    gradients `grads` of `values`: the optimiser minimises $-\\ell$, points whose value
    or gradient is not finite take no step, and every point is projected back into
    the unit set. **Returns:** `(u_next, state)`."""
    axes = tuple(range(1, grads.ndim))
    ok = jnp.isfinite(values) & jnp.all(jnp.isfinite(grads), axis=axes)
    ok = ok.reshape(ok.shape + (1,) * len(axes))
    updates, state = jax.vmap(optimizer.update)(jnp.where(ok, -grads, 0.0), state, u)
    return jax.vmap(project)(optax.apply_updates(u, updates)), state


def _ascent(search: "_Search", loss_fn, options, num_starts, steps, optimizer):
    W, live = search.W, search.live
    shape = live.shape
    to_w, project, to_u = _unit_map(W, live)
    draws = sample_w(W, search.key, num_starts - 1, shape, live)
    starts = jnp.concatenate([to_w(jnp.zeros(shape))[None], draws])
    u0 = jax.vmap(lambda w: project(to_u(w)))(starts)
    starts = jax.vmap(to_w)(u0)
    graph_batch = _batch_of_graphs(search.graphs, float(options["t1"]))
    live_key = tuple(map(tuple, live.tolist()))  # hashable: static under `filter_jit`
    state = jax.vmap(optimizer.init)(u0)
    u = u0
    best = np.full(num_starts, -np.inf)
    best_u = np.asarray(u0)
    first, failures = None, 0
    for _ in range(steps + 1):
        values, u_next, state = _ascent_step(
            u,
            state,
            search.game,
            search.agents,
            W,
            live_key,
            graph_batch,
            loss_fn,
            options,
            optimizer,
        )
        values = np.asarray(values)
        first = values.copy() if first is None else first
        finite = np.isfinite(values)
        failures += int(np.sum(~finite))
        better = finite & (values > best)
        best = np.where(better, values, best)
        best_u = np.where(better[:, None, None], np.asarray(u), best_u)
        u = u_next
    j = int(np.argmax(best))
    return to_w(jnp.asarray(best_u[j])), best[j], starts, first, best, failures


# --------------------------------------------------------------------------------------
# The entry point.


def worst_case(
    game: Game,
    agents: AbstractLaw,
    W: Union[Box, Ball],
    *,
    loss: Union[str, Callable[[Solution], Array]] = "ise",
    graphs: Optional[Graph] = None,
    key: Optional[Array] = None,
    method: str = "auto",
    t1: Optional[RealScalarLike] = None,
    initial: Optional[InitialConditions] = None,
    x0: Optional[ArrayLike] = None,
    v0: Optional[ArrayLike] = None,
    xi0: Union[None, str, ArrayLike] = None,
    estimates0: Optional[ArrayLike] = None,
    max_enumeration: int = 16,
    num_starts: int = 8,
    steps: int = 50,
    optimizer: Optional[optax.GradientTransformation] = None,
    num_saves: int = 201,
    solver: Optional[diffrax.AbstractSolver] = None,
    stepsize_controller: Optional[diffrax.AbstractStepSizeController] = None,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    dt0: Optional[float] = None,
    max_steps: int = 20_000,
    x_star: Optional[ArrayLike] = None,
    divergence_bound: Optional[float] = None,
    adjoint: Optional[diffrax.AbstractAdjoint] = None,
) -> WorstCase:
    """The initial exosystem state $w(0) \\in$ `W` that maximises a loss.

    See this module's docstring for the two paths: exact for quadratic games (the
    trust-region problem over a `Ball`, vertex enumeration over a small `Box`, a
    bound and the best vertex found over a large one), projected gradient ascent
    through `nejax.simulate` otherwise.

    **Arguments:**

    - `game`, `agents`: the closed loop.
    - `W`: a `nejax.Box` or `nejax.Ball` of $w(0)$ (shape `(N, q)`).
    - `loss`: `"ise"` or `"itse"` (exact for quadratic games; the ascent path takes
      `"ise"`, `"itae"`, `"terminal"` or a callable `loss(solution) -> scalar`, as
      `nejax.tune`).
    - `graphs`: `None` (full information), a `Graph`, or a `Graph.stack` batch: the
      loss is then the mean over the batch, as `nejax.tune` averages it.
    - `key`: PRNG key of the random starts (default `jax.random.key(0)`).
    - `method`: `"auto"` (exact when the game is quadratic and `loss` is `"ise"` or
      `"itse"`, else ascent), `"exact"` or `"ascent"`.
    - `t1`: the horizon: `None` is $[0, \\infty)$ on the exact path; the ascent path
      simulates $[0, t_1]$ and needs it.
    - `initial`: the initial conditions as one `nejax.InitialConditions`: its `x`,
      `v`, `xi`, `estimates` are the keyword forms `x0`, `v0`, `xi0`, `estimates0`
      (give each one way). Its `w` is left out, since $w(0)$ is what is searched
      over `W`, and so is its `law` (the law starts from its own initial conditions).
    - `x0`, `v0`, `xi0` (`None`, an array or `"zero_estimate"`), `estimates0`: the
      initial conditions, as `nejax.exact_loss` / `nejax.simulate`.
    - `max_enumeration`: the largest number of free Box coordinates whose $2^k$
      vertices are enumerated (exact path).
    - `num_starts`, `steps`, `optimizer`: the ascent: starts (the set's centre, then
      uniform draws from `W`), steps per start, and any `optax.GradientTransformation`
      (default Adam with a step of 0.2 decaying to 0 over `steps` by a cosine
      schedule), in coordinates where `W` is the unit box or ball. Every iterate is
      projected back into `W` before it is evaluated.
    - `stepsize_controller`: the ascent path's step: a
      `diffrax.PIDController(rtol=..., atol=...)` gives its tolerances (the keyword
      forms `rtol`, `atol`; give them one way). The step is always adaptive, so
      `diffrax.ConstantStepSize()` is an error (`dt0` sets the initial step).
    - `num_saves`, `solver`, `rtol`, `atol`, `dt0`, `max_steps`, `x_star`,
      `divergence_bound`: passed to `nejax.simulate` on the ascent path (the solve
      uses `throw=False`; a failed solve is a failure, not a maximum).
      `divergence_bound` is off by default, as in `nejax.tune` (its events make the
      gradient slower to compile); for a cost that is NaN outside its domain (the
      OSNR game) pass a small `dt0`, as for `nejax.tune`.
    - `adjoint`: how the ascent differentiates the solve: default
      `diffrax.ForwardMode()` (`jax.jacfwd`, one tangent per entry of $w(0)$: with
      $N q$ small it compiles in about 40 % of the time of reverse mode, measured on
      the OSNR game with $N q = 30$, and runs about 4 times slower per step); any
      other diffrax adjoint, e.g. `diffrax.RecursiveCheckpointAdjoint()`, uses
      reverse mode (`jax.grad`), better for large $N q$.

    **Returns:** a `WorstCase`, saying whether it is exact.
    """
    if not isinstance(W, (Box, Ball)):
        _check_set(W, "W", "the worst case")
    method = check.choice("method", method, METHODS)
    search = _search(game, agents, W, graphs, key)
    initial = driver_initial(
        initial, "`worst_case`", x0=x0, v0=v0, xi0=xi0, estimates0=estimates0
    )
    rtol, atol = adaptive_tolerances(
        stepsize_controller, rtol, atol, "`worst_case`", defaults=(1e-6, 1e-6)
    )
    if _use_exact(method, search, loss):
        return _exact_worst_case(search, loss, initial, t1, max_enumeration)
    solve = dict(
        num_saves=num_saves,
        solver=solver,
        rtol=rtol,
        atol=atol,
        dt0=dt0,
        max_steps=max_steps,
        x_star=x_star,
        divergence_bound=divergence_bound,
        adjoint=adjoint,
    )
    return _ascent_worst_case(
        search, loss, t1, initial, solve, num_starts, steps, optimizer
    )


class _Search(NamedTuple):
    """A checked `worst_case` problem: the loop (shared agents broadcast), the set, the
    graphs, the key of the random starts and the live entries of $w$, shape `(N, q)`."""

    game: Game
    agents: Agents
    W: Union[Box, Ball]
    graphs: Optional[Graph]
    key: Array
    live: np.ndarray


def _search(game, agents, W, graphs, key) -> _Search:
    n_a = game.num_agents if isinstance(game, Game) else None
    plant = ClosedLoop(game, agents).plant  # the types and sizes of game and agents
    agents = broadcast_law(agents, n_a)
    graphs = _graph_batch(graphs, n_a)
    key = jax.random.key(0) if key is None else key
    check.prng_key("key", key)
    shape = (n_a, plant.exosystem_size)
    live = live_entries(plant.exosystem_sizes, shape[1])
    _check_shape(W, shape)
    return _Search(game, agents, W, graphs, key, live)


def _use_exact(method: str, search: _Search, loss) -> bool:
    """Whether `method` (checked) takes the exact path; `"exact"` refuses what it
    cannot do."""
    game, agents = search.game, search.agents
    exact_ok = (
        isinstance(loss, str)
        and loss in EXACT_LOSSES
        and not isinstance(search.graphs, (GraphSchedule, LinkFailures))
    )
    if method == "exact":
        refuse_time_varying(search.graphs, "`worst_case(method='exact')`")
        if not exact_ok:
            raise ValueError(
                f"`method='exact'` needs `loss` 'ise' or 'itse', got {loss!r}; use "
                "`method='ascent'` (with `t1`) for other losses."
            )
        require_quadratic(game, "`worst_case(method='exact')`")
        return True
    if method == "ascent":
        return False
    if not (exact_ok and (check.is_traced(game) or is_quadratic(game))):
        return False
    return isinstance(agents, Agents) or _affine_law(search)


def _affine_law(search: _Search) -> bool:
    """Whether a law other than the paper's has an affine, time-invariant closed loop
    on the search's (first) graph, so that `"auto"` can take the exact path."""
    graphs = search.graphs
    graph = graphs if graphs is None or graphs.adjacency.ndim == 2 else _one_graph(graphs, 0)
    loop = ClosedLoop(search.game, search.agents, graph)
    template = loop.initial_state()
    return loop.agents.autonomous and is_autonomous(loop, template) and is_affine(
        loop, template
    )


def _exact_worst_case(
    search: _Search, loss: str, initial: InitialConditions, t1, max_enumeration
) -> WorstCase:
    """The exact path: the quadratic loss, then its maximum over `W`."""
    max_enumeration = check_max_enumeration(
        max_enumeration, "larger boxes get a bound and the best vertex found."
    )
    quad = _exact_quadratic_loss(search, loss, initial, t1)
    status = int(quad.status)
    if status != CONVERGED:
        # Not converging: the loss is infinite wherever w(0) excites the error.
        w, value = _not_converged(quad, search.W, search.live.shape, search.live)
        return WorstCase(
            exact=True,
            w0=w,
            value=value,
            bound=value,
            method="not_converged",
            reason=STATUS_REASONS[status],
        )
    w, value, bound, plan, exact = _quadratic_maximum(
        quad, search.W, search.live, max_enumeration, search.key
    )
    return WorstCase(
        exact=exact,
        w0=w,
        value=value,
        bound=bound,
        method=plan.kind,
        reason=STATUS_REASONS[status],
        num_vertices=plan.num_vertices,
        num_starts=plan.num_starts,
    )


def _exact_quadratic_loss(
    search: _Search, loss: str, initial: InitialConditions, t1
) -> QuadraticLoss:
    """The exact loss of the search's loop (the mean over a batch of graphs)."""
    game, agents, graphs = search.game, search.agents, search.graphs
    if not isinstance(agents, Agents):
        return _law_quadratic_loss(search, loss, initial, t1)
    options = initial_conditions(
        game, agents, graphs is not None, initial.x, initial.v, initial.xi,
        initial.estimates,
    )
    quad = _mean_quadratic_loss(
        game, agents, graphs, options, _horizon(t1), jnp.asarray(loss == "itse")
    )
    return dataclasses.replace(quad, loss=loss)


def _law_quadratic_loss(
    search: _Search, loss: str, initial: InitialConditions, t1
) -> QuadraticLoss:
    """`_exact_quadratic_loss` for a law other than the paper's, through its regulator
    equations (`nejax._analysis.affine_loop`): one graph at a time, since each graph decides
    which states the actions depend on."""
    graphs = search.graphs
    batch = None if graphs is None or graphs.adjacency.ndim == 2 else graphs.adjacency.shape[0]
    quads = []
    for k in range(1 if batch is None else batch):
        graph = graphs if batch is None else _one_graph(graphs, k)
        loop = ClosedLoop(search.game, search.agents, graph)
        start = law_initial_state(loop, initial.x, initial.v, initial.xi, initial.estimates, None)
        quads.append(law_exact_loss(
            loop, start, _horizon(t1), jnp.asarray(loss == "itse"),
            "`worst_case(method='exact')`",
        ))
    quad = quads[0] if batch is None else _combined(
        jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *quads)
    )
    return dataclasses.replace(quad, loss=loss)


def _one_graph(graphs: Graph, k: int) -> Graph:
    """Graph `k` of a `Graph.stack` batch."""
    return jax.tree_util.tree_map(lambda leaf: leaf[k], graphs)


def _ascent_worst_case(
    search: _Search, loss, t1, initial: InitialConditions, solve: dict, num_starts,
    steps, optimizer,
) -> WorstCase:
    """The ascent path: projected ascent of the simulated loss from several starts;
    `solve` holds `worst_case`'s keywords for `nejax.simulate`."""
    if t1 is None:
        raise ValueError(
            "`t1` is required for the ascent path (it simulates on [0, t1]); pass e.g. "
            "`t1=10.0`, or use a quadratic game with loss 'ise'/'itse' for the exact, "
            "infinite-horizon worst case."
        )
    t1 = check.positive("t1", t1)
    rtol, atol = check.tolerances(solve["rtol"], solve["atol"])
    num_starts = check.integer("num_starts", num_starts, minimum=1)
    steps = check.integer("steps", steps, minimum=0)
    optimizer = _check_optimizer(optimizer, steps)
    loss_fn = loss_function(loss, where=" for the ascent path")
    options = _simulate_options(
        search.game, t1, initial, dict(solve, rtol=rtol, atol=atol)
    )
    w, value, starts, start_values, values, failures = _ascent(
        search, loss_fn, options, num_starts, steps, optimizer
    )
    return WorstCase(
        exact=False,
        w0=w,
        value=jnp.asarray(value),
        bound=None,
        method="projected_ascent",
        starts=starts,
        start_values=jnp.asarray(start_values),
        values=jnp.asarray(values),
        failures=failures,
        steps=steps,
        num_starts=int(starts.shape[0]),
    )


def _check_optimizer(optimizer, steps: int) -> optax.GradientTransformation:
    if optimizer is None:
        return _default_optimizer(steps)
    if not isinstance(optimizer, optax.GradientTransformation):
        raise TypeError(
            "`optimizer` must be an `optax.GradientTransformation` (e.g. "
            f"`optax.adam(0.1)`), got {type(optimizer).__name__}."
        )
    return optimizer


def _simulate_options(game, t1, initial: InitialConditions, solve: dict) -> dict:
    """The keywords of `nejax.simulate` on the ascent path, checked, with arrays
    as arrays (the tolerances in `solve` checked already)."""
    xi0 = initial.xi
    if isinstance(xi0, str):
        _initial_observer(xi0)  # checks the name; `simulate` reads it
    x_star = equilibrium_or_given(game, solve["x_star"], jnp.result_type(float))
    adjoint = solve["adjoint"]
    return dict(
        t1=t1,
        x0=_array(initial.x),
        v0=_array(initial.v),
        xi0=xi0 if isinstance(xi0, str) else _array(xi0),
        estimates0=_array(initial.estimates),
        num_saves=check.integer("num_saves", solve["num_saves"], minimum=2),
        solver=check.solver(solve["solver"]),
        rtol=solve["rtol"],
        atol=solve["atol"],
        dt0=check.optional_positive("dt0", solve["dt0"]),
        max_steps=check.integer("max_steps", solve["max_steps"], minimum=1),
        x_star=x_star,
        divergence_bound=check.optional_positive(
            "divergence_bound", solve["divergence_bound"]
        ),
        adjoint=diffrax.ForwardMode() if adjoint is None else check.adjoint(adjoint),
    )


# --------------------------------------------------------------------------------------
# The options shared with `nejax.tune`: the initial conditions and the step.


def driver_initial(
    initial: Optional[InitialConditions], where: str, **keywords
) -> InitialConditions:
    """`initial` merged with the keyword forms (`x0=...`) for a tool that draws $w(0)$
    from its set and runs the paper's initial conditions only (`where`: `tune`,
    `worst_case`); see `nejax._core.options.initial_conditions`."""
    merged = merge_initial_conditions(initial, with_w=False, **keywords)
    if merged.law is not None:
        raise ValueError(
            f"`initial.law` is not used by {where}: the law starts from its own "
            "initial conditions here; leave `law` out (`nejax.simulate` takes it)."
        )
    return merged


def adaptive_tolerances(
    stepsize_controller, rtol, atol, where: str, defaults: tuple[float, float]
):
    """`(rtol, atol)` from `stepsize_controller` (a `diffrax.PIDController`) or the
    keyword forms (whose defaults are `defaults`); a fixed step is refused, since
    `where` simulates with an adaptive step only."""
    rtol, atol, adaptive = step_size_options(
        stepsize_controller,
        rtol=rtol,
        atol=atol,
        adaptive=None,
        default_rtol=defaults[0],
        default_atol=defaults[1],
    )
    if adaptive is False:
        raise ValueError(
            f"`stepsize_controller=diffrax.ConstantStepSize()`: {where} has no fixed "
            "step, its simulations take an adaptive one (`nejax.simulate` takes a "
            "fixed step only with `noise` or `plant_disturbance`); pass "
            "`diffrax.PIDController(rtol=..., atol=...)`, and `dt0` for the initial "
            "step."
        )
    return rtol, atol


def check_max_enumeration(max_enumeration, beyond: str) -> int:
    """At most 30 free coordinates are enumerated; `beyond` says what larger boxes
    get."""
    max_enumeration = check.integer("max_enumeration", max_enumeration, minimum=0)
    if max_enumeration > 30:
        raise ValueError(
            f"`max_enumeration` must be at most 30 (2^30 vertices), got "
            f"{max_enumeration}; {beyond}"
        )
    return max_enumeration


@functools.lru_cache(maxsize=16)
def _default_optimizer(steps: int) -> optax.GradientTransformation:
    """`optax.adam` with a cosine decay from 0.2 over `steps` (one object per `steps`,
    so that repeated calls share a compilation)."""
    return optax.adam(optax.cosine_decay_schedule(0.2, max(steps, 1)))


def _not_converged(quad: QuadraticLoss, W, shape, live):
    """A maximiser when the loss is `inf` wherever $w(0)$ excites the error: any point
    of `W` with a non-zero live entry (or the only point, the centre)."""
    if isinstance(W, Ball):
        center = jnp.broadcast_to(W.center, shape)
        direction = jnp.where(jnp.asarray(live), 1.0, 0.0)
        direction = direction / jnp.maximum(jnp.sqrt(jnp.sum(direction**2)), 1.0)
        candidates = [center + W.radius * direction, center - W.radius * direction]
    else:
        low, high = jnp.broadcast_to(W.low, shape), jnp.broadcast_to(W.high, shape)
        mid = 0.5 * (low + high)
        candidates = [
            jnp.where(jnp.asarray(live), high, mid),
            jnp.where(jnp.asarray(live), low, mid),
        ]
    values = [quad(w) for w in candidates]
    j = int(np.argmax([float(v) for v in values]))
    return candidates[j], values[j]


def _array(value):
    if value is None or isinstance(value, str) or check.is_traced(value):
        return value
    return jnp.asarray(value, jnp.result_type(float))


def _graph_batch(graphs, n_agents: int):
    if graphs is None:
        return None
    if isinstance(graphs, LinkFailures):
        raise ValueError(
            "`worst_case` needs a deterministic loss of w(0), and `LinkFailures` makes "
            "it random; give the `GraphSchedule` of one drawn history, or average "
            "`nejax.montecarlo` runs over failures at the w(0) found on the union graph."
        )
    if isinstance(graphs, GraphSchedule):
        check_graphs(graphs.union(), n_agents)
        return graphs
    if not isinstance(graphs, Graph):
        raise TypeError(
            "`graphs` must be None, a `nejax.Graph` or a `Graph.stack` batch, got "
            f"{type(graphs).__name__}."
        )
    check_graphs(graphs, n_agents)
    return graphs


def _check_shape(W, shape) -> None:
    arrays = (W.center,) if isinstance(W, Ball) else (W.low, W.high)
    for a in arrays:
        try:
            ok = np.broadcast_shapes(np.shape(a), shape) == shape
        except ValueError:
            ok = False
        if not ok:
            name = "center" if isinstance(W, Ball) else "low` / `high"
            raise ValueError(
                f"`W`: its `{name}` of shape {np.shape(a)} does not broadcast to the "
                f"exosystem-state shape (N, q) = {shape}; give one bound per entry of "
                "w(0) or a scalar."
            )
