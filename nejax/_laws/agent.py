"""Agents: integrator order, prediction coefficients, exosystem and observer gain."""

from collections.abc import Sequence
from math import comb
from typing import Any, Optional, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, Bool, Float
from .._games.disturbance import Exosystem, observer_gain
from .law import (
    AbstractLaw,
    Context,
    Measured,
    order_masks,
    plant_from_arrays,
    PlantState,
    Received,
)


def _per_agent(value: Any, is_single) -> Optional[list]:
    """`value` as a per-agent list, or `None` when it is one value shared by all."""
    if value is None or is_single(value):
        return None
    return list(value)


def _ndim(value) -> int:
    """`np.ndim`, or -1 for a ragged sequence (per-agent matrices of different sizes)."""
    try:
        return np.ndim(value)
    except ValueError:
        return -1


def _is_traced(x) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def default_coefficients(order: int) -> np.ndarray:
    """$c_k = \\binom{r-1}{k}$: the prediction polynomial $(s + 1)^{r-1}$."""
    return np.array([comb(order - 1, k) for k in range(1, order)], dtype=float)


def check_prediction_coefficients(order: int, c: np.ndarray, where: str) -> None:
    """Raise unless $c_{r-1} > 0$ and $c_{r-1}s^{r-1} + \\dots + c_1 s + 1$ is Hurwitz."""
    if order == 1:
        return
    if c.shape != (order - 1,) or not np.all(np.isfinite(c)):
        raise ValueError(
            f"{where}: an order-{order} agent needs {order - 1} finite prediction "
            f"coefficients c_1..c_{order - 1}, got {c}."
        )
    if c[-1] <= 0:
        name = "`b`" if order == 2 else "`coefficients`"
        raise ValueError(
            f"{where}: {name} must have c_{order - 1} > 0 (b_i > 0 for order 2), got "
            f"{c[-1]}."
        )
    roots = np.roots(np.concatenate([c[::-1], [1.0]]))
    if np.any(roots.real >= 0):
        raise ValueError(
            f"{where}: the prediction polynomial c_{order - 1} s^{order - 1} + ... + "
            f"c_1 s + 1 with c = {c} is not Hurwitz (roots {roots}); choose "
            "coefficients of a stable polynomial, e.g. the default (s + 1)^(r - 1)."
        )


class Agents(AbstractLaw):
    """The agents' dynamics and learning-law parameters: the paper's law, one
    `nejax.AbstractLaw`.

    Agent `i` is an $r_i$-th order integrator $x_i^{(r_i)} = u_i + d_i$ with
    disturbance $d_i = D_i w_i$, $\\dot w_i = S_i w_i$, running the law of the paper
    (documentation page "The paper, in our words"): gradient play at the prediction
    $\\gamma_i = x_i + \\sum_k c_k x_i^{(k)}$, a reduced-order internal-model observer
    $\\xi_i$ with gain $K_i$ and, in partial information, Laplacian consensus on
    estimates.

    Every argument is either one value shared by all agents or a sequence with one
    value per agent (the nested form below); orders, action sizes and exosystems may
    differ between agents. Shared values make an `Agents` of one entry, broadcast to
    the game's `N` agents by `ClosedLoop`; with per-agent values, every per-agent
    argument needs exactly `N` entries.

    **Arguments:**

    - `order`: $r_i \\geq 1$ (1: velocity-actuated, 2: force-actuated): an `int`, or
      one per agent, `order=[1, 2, 2]`.
    - `b`: the prediction gain $b_i > 0$ of order-2 agents ($c_1 = b_i$; default 1):
      a number, or one per agent.
    - `coefficients`: $c_1, \\dots, c_{r-1}$ for any order, with $c_{r-1} > 0$ and
      $c_{r-1}s^{r-1} + \\dots + c_1 s + 1$ Hurwitz (default $(s + 1)^{r-1}$): one
      flat list shared by all agents, `coefficients=[3., 3.]` (order 3), or a list
      of lists, one per agent, `coefficients=[[], [2.], [3., 3.]]` for orders 1, 2, 3.
    - `disturbance`: an `Exosystem` $(S_i, D_i)$ or `None` (no disturbance), or one
      per agent, `disturbance=[nx.disturbance.constant(2), None, ...]`.
    - `observer_poles`: the spectrum of $S_i - K_i D_i$, $q_i$ values (default all
      $-1$; no gain is designed without internal model unless poles or `K` are
      given). A flat list is shared by all agents, `observer_poles=[-2., -2.]`; a
      list of lists is per agent, agent `i`'s of length $q_i$, e.g.
      `observer_poles=[[-2., -2.], [-30., -31., -32.]]` for a constant 2-D
      disturbance and a bias-plus-tone one ($q_i$ = 2 and 3).
    - `K`: the observer gain $K_i$ of shape `(q_i, n_i)`, instead of `observer_poles`:
      one 2-D array shared by all, or a list of them, one per agent.
    - `internal_model`: `False` gives the paper's gradient-play baselines (no $\\xi_i$);
      shared by all agents. It is data, not structure (a boolean array): the
      baseline runs the compiled program of the internal-model loop.
    """

    orders: tuple[int, ...] = eqx.field(static=True)
    internal_model: Bool[np.ndarray, ""]
    disturbance_dims: tuple[int, ...] = eqx.field(static=True)
    exosystem_sizes: tuple[int, ...] = eqx.field(static=True)
    coefficients: Float[Array, "agents order_minus_one"]
    S: Float[Array, "agents q q"]
    D: Float[Array, "agents dim q"]
    K: Float[Array, "agents q dim"]

    def __init__(
        self,
        order: Union[int, Sequence[int]] = 1,
        *,
        b: Union[None, float, Sequence[float]] = None,
        coefficients: Any = None,
        disturbance: Union[None, Exosystem, Sequence[Optional[Exosystem]]] = None,
        observer_poles: Any = None,
        K: Any = None,
        internal_model: bool = True,
    ):
        lists, n_a = _per_agent_arguments(
            order=order, b=b, coefficients=coefficients, disturbance=disturbance,
            observer_poles=observer_poles, K=K,
        )

        def pick(name, value, i):
            return value if lists[name] is None else lists[name][i]

        orders, coeffs, exos, gains = [], [], [], []
        for i in range(n_a):
            where = f"agent {i}" if n_a > 1 else "Agents"
            r = check.integer(f"{where}: `order`", pick("order", order, i), minimum=1)
            ci = _agent_coefficients(
                where, r, pick("b", b, i), pick("coefficients", coefficients, i)
            )
            exo = pick("disturbance", disturbance, i)
            Ki = _agent_observer_gain(
                where, exo, pick("K", K, i), pick("observer_poles", observer_poles, i),
                internal_model,
            )
            orders.append(r)
            coeffs.append(ci)
            exos.append(exo)
            gains.append(Ki)

        self.orders = tuple(orders)
        self.internal_model = np.asarray(check.boolean("internal_model", internal_model))
        self.disturbance_dims = tuple(
            e.output_size if e is not None else 0 for e in exos
        )
        self.exosystem_sizes = tuple(e.state_size if e is not None else 0 for e in exos)
        self.coefficients, self.S, self.D, self.K = _padded_parameters(
            orders, coeffs, exos, gains
        )

    @property
    def num_agents(self) -> int:
        """How many agents these parameters describe (1 when shared by all)."""
        return len(self.orders)

    @property
    def max_order(self) -> int:
        """$\\max_i r_i$, the largest integrator order."""
        return max(self.orders)

    @property
    def exosystem_size(self) -> int:
        """$q = \\max_i q_i$, the padded exosystem-state size (the columns of `w0`)."""
        return self.S.shape[-1]

    def exosystem(self, i: int) -> Optional[Exosystem]:
        """Agent `i`'s exosystem, unpadded (`None` without disturbance)."""
        return self.plant.exosystem(i)

    @property
    def plant(self):
        """The agents' `nejax.Plant`: their orders and exosystems."""
        return plant_from_arrays(
            self.orders, self.disturbance_dims, self.exosystem_sizes, self.S, self.D
        )

    # The paper's law as an `AbstractLaw`: its state is the `LoopState`'s
    # `(observer, estimates)` (see `ClosedLoop`).

    def init(self, ctx: Context, plant: PlantState, given):
        raise NotImplementedError("`ClosedLoop.initial_state` builds the paper's law's state")

    def _chain_terms(self, plant: PlantState):
        """`(prediction, sigma, top state, divisor)` of every agent."""
        pred_mask, sigma_mask, top_sel = order_masks(self.orders, self.max_order)
        z = plant.chain
        c = jnp.concatenate(
            [jnp.ones(self.coefficients.shape[:1] + (1,), self.coefficients.dtype), self.coefficients],
            axis=1,
        )
        # sigma_i = v^1 + c_1 v^2 + ... + c_{r-2} v^{r-1}: coefficient of z_k is c_{k-1}.
        c_shifted = jnp.concatenate([jnp.zeros_like(c[:, :1]), c[:, :-1]], axis=1)
        pred = jnp.einsum("nk,nkm->nm", jnp.where(pred_mask, c, 0.0), z)
        sigma = jnp.einsum("nk,nkm->nm", jnp.where(sigma_mask, c_shifted, 0.0), z)
        top = jnp.einsum("nk,nkm->nm", top_sel, z)
        divisor = jnp.sum(c * top_sel, axis=1)
        return pred, sigma, top, divisor

    def message(self, ctx: Context, t, state, plant: PlantState):
        """Full information: every agent's prediction $\\gamma_i$, `(N, m)`; partial
        information: its estimates $\\boldsymbol{\\gamma}^i$ with its own block its
        real prediction, `(N, n)`."""
        pred = self._chain_terms(plant)[0]
        if not ctx.partial_information:
            return pred
        _, estimates = state
        return jnp.where(ctx.own_block_mask(), ctx.flat(pred)[None, :], estimates)

    def evaluation_points(self, ctx, t, state, plant, received: Received, profile):
        """Agent $i$ evaluates its gradient at $\\boldsymbol{\\gamma}^i$ (partial
        information) or at every agent's prediction (full information)."""
        if ctx.partial_information:
            return self.message(ctx, t, state, plant)
        flat = ctx.flat(received.all)
        return jnp.broadcast_to(flat, (ctx.num_agents, ctx.num_actions))

    def rhs(self, ctx, t, state, plant, measured: Measured, received: Received):
        """$u_i = -\\nabla_iJ_i(\\boldsymbol{\\gamma}^i) - \\sigma_i / c_{r-1} - R_i e_i -
        D_i(K_i v_i^{r-1} + \\xi_i)$, the observer and the estimates."""
        observer, _ = state
        _, sigma, top, divisor = self._chain_terms(plant)
        if ctx.partial_information:
            e = received.laplacian
            consensus_own = ctx.own_entries(e)
            estimates_dot = -jnp.where(ctx.own_block_mask(), 0.0, e)
        else:
            consensus_own = jnp.zeros_like(plant.actions)
            estimates_dot = None
        feedback = measured.gradient + sigma / divisor[:, None] + consensus_own
        # `internal_model` is data (one program for both): without it the observer
        # is frozen and its estimate is not fed back.
        internal_model = jnp.asarray(self.internal_model)
        zeta = jnp.einsum("nqm,nm->nq", self.K, top) + observer
        estimate = jnp.einsum("nmq,nq->nm", self.D, zeta)
        u = -feedback - jnp.where(internal_model, estimate, 0.0)
        observer_dot = jnp.where(
            internal_model,
            jnp.einsum("nqp,np->nq", self.S, zeta)
            + jnp.einsum("nqm,nm->nq", self.K, feedback),
            0.0,
        )
        return (observer_dot, estimates_dot), u

    def broadcast(self, num_agents: int) -> "Agents":
        """The same parameters repeated for `num_agents` agents."""
        if self.num_agents == num_agents:
            return self
        if self.num_agents != 1:
            raise ValueError(
                f"`agents` describes {self.num_agents} agents but the game has "
                f"{num_agents}; give one value per agent or one shared value."
            )

        traced = _is_traced(self)

        def tile(x):
            if traced:
                return jnp.broadcast_to(x, (num_agents,) + x.shape[1:])
            return check.to_device(np.broadcast_to(np.asarray(x), (num_agents,) + x.shape[1:]))

        # The per-agent arrays get a row per agent; the shared flag stays as it is.
        flag = self.internal_model
        new = jax.tree_util.tree_map(tile, eqx.tree_at(lambda a: a.internal_model, self, None))
        object.__setattr__(new, "internal_model", flag)
        # `new` is a fresh copy, so setting its static fields cannot leak into `self`.
        for name in ("orders", "disturbance_dims", "exosystem_sizes"):
            object.__setattr__(new, name, getattr(self, name) * num_agents)
        return new


def structural_internal_model(agents: Agents) -> Agents:
    """`agents` with `internal_model` as a Python `bool`: structure, not data, for
    the programs whose layout depends on it (the error coordinates of the exact
    losses, frequency responses and covariances)."""
    flag = agents.internal_model
    if isinstance(flag, bool):
        return agents
    if isinstance(flag, jax.core.Tracer):
        raise ValueError(
            "`agents.internal_model` is traced (the agents were passed into `jax.jit` "
            "or `jax.vmap` as an argument), but the exact tools need it concrete: "
            "build the agents inside the transformed function, or close over them."
        )
    return eqx.tree_at(lambda a: a.internal_model, agents, bool(np.asarray(flag)))


def _per_agent_arguments(**arguments) -> tuple[dict, int]:
    """`(lists, N)`: each of `Agents`' per-agent arguments as a list (`None` when
    shared by all agents) and how many agents they describe (1 when all are shared)."""
    single = {
        "order": lambda v: np.ndim(v) == 0,
        "b": lambda v: np.ndim(v) == 0,
        "coefficients": lambda v: len(v) == 0 or all(np.ndim(c) == 0 for c in v),
        "disturbance": lambda v: isinstance(v, Exosystem),
        "observer_poles": lambda v: all(np.ndim(p) == 0 for p in v),
        "K": lambda v: _ndim(v) == 2,
    }
    lists = {name: _per_agent(arguments[name], single[name]) for name in single}
    lengths = {name: len(v) for name, v in lists.items() if v is not None}
    if len(set(lengths.values())) > 1:
        raise ValueError(
            "Per-agent arguments must all have one entry per agent; got lengths "
            + ", ".join(f"`{k}`: {n}" for k, n in lengths.items())
            + "."
        )
    n_a = next(iter(lengths.values()), 1)
    if n_a == 0:
        raise ValueError("Per-agent arguments must not be empty.")
    return lists, n_a


def _agent_coefficients(where: str, r: int, bi, ci) -> Array:
    """One agent's prediction coefficients $c_1, \\dots, c_{r-1}$ from `b` or
    `coefficients` (default $(s + 1)^{r-1}$), checked when concrete."""
    if bi is not None and ci is not None:
        raise ValueError(f"{where}: pass `b` or `coefficients`, not both.")
    if bi is not None:
        if r != 2:
            raise ValueError(
                f"{where}: `b` is the prediction gain of order-2 agents, but the "
                f"order is {r}; use `coefficients=[c_1, ..., c_{r - 1}]`."
            )
        ci = [bi]
    if ci is None:
        ci = default_coefficients(r)
    ci = _float_array(f"{where}: `coefficients`", ci).reshape(-1)
    if not _is_traced(ci):
        check_prediction_coefficients(r, np.asarray(ci), where)
    elif ci.shape != (r - 1,):
        raise ValueError(
            f"{where}: an order-{r} agent needs {r - 1} prediction coefficients."
        )
    return ci


def _agent_observer_gain(where: str, exo, Ki, poles, internal_model) -> Array:
    """One agent's observer gain $K_i$: given (checked), designed from its poles
    (default all $-1$), zeros for gradient play, `(0, 0)` without exosystem."""
    if exo is not None and not isinstance(exo, Exosystem):
        raise TypeError(
            f"{where}: `disturbance` must be an `nejax.disturbance.Exosystem` "
            f"or None, got {type(exo).__name__}."
        )
    if exo is None:
        if Ki is not None or poles is not None:
            raise ValueError(
                f"{where}: `K` / `observer_poles` need a `disturbance` exosystem."
            )
        return np.zeros((0, 0))
    if Ki is not None:
        if poles is not None:
            raise ValueError(f"{where}: pass `K` or `observer_poles`, not both.")
        Ki = _float_array(f"{where}: `K`", Ki)
        want = (exo.state_size, exo.output_size)
        if Ki.shape != want:
            raise ValueError(
                f"{where}: `K` must have shape (q_i, n_i) = {want} for its "
                f"exosystem, got {Ki.shape}."
            )
        if internal_model and not _is_traced((Ki, exo)):
            _check_observer(exo, Ki, where)
        return Ki
    if not internal_model and poles is None:
        # Gradient play has no observer, so there is no gain to design.
        return np.zeros((exo.state_size, exo.output_size))
    if poles is None:
        poles = -np.ones(exo.state_size)
    try:
        return observer_gain(exo, poles)
    except ValueError as error:
        raise ValueError(f"{where}: `observer_poles`: {error}") from error


def _padded_parameters(orders, coeffs, exos, gains):
    """`(coefficients, S, D, K)` of all agents, zero-padded to the largest order,
    exosystem and disturbance size, and stacked on the device."""
    r_max = max(orders)
    q = max([e.state_size if e is not None else 0 for e in exos])
    m = max([e.output_size if e is not None else 0 for e in exos])
    dtype = jnp.result_type(float)
    # Padding and stacking in numpy when nothing is traced: each eager `jnp` op
    # would compile a kernel of its own.
    xp = jnp if _is_traced((coeffs, gains, exos)) else np

    def array(x):
        return check.to_device(x, dtype)

    def stack(blocks, rows, cols):
        return array(xp.stack([_pad2(xp, b, rows, cols) for b in blocks]))

    coefficients = array(
        xp.stack([xp.pad(c, (0, r_max - 1 - c.shape[0])) for c in coeffs])
    )
    empty = np.zeros((0, 0))
    S = stack([e.S if e is not None else empty for e in exos], q, q)
    D = stack([e.D if e is not None else empty for e in exos], m, q)
    return coefficients, S, D, stack(gains, q, m)


def _pad2(xp, x: Array, rows: int, cols: int) -> Array:
    return xp.pad(x, ((0, rows - x.shape[0]), (0, cols - x.shape[1])))


def _float_array(name: str, value: Any) -> Array:
    """`value` as a float array (numpy when concrete), refusing NaN and inf."""
    if _is_traced(value):
        return jnp.asarray(value, jnp.result_type(float))
    return check.finite_array(name, value)


def _check_observer(exo: Exosystem, K: Array, where: str) -> None:
    A = np.asarray(exo.S) - np.asarray(K) @ np.asarray(exo.D)
    eig = np.linalg.eigvals(A)
    if not np.all(np.isfinite(eig)) or np.any(eig.real >= 0):
        raise ValueError(
            f"{where}: `K` does not make S - K D Hurwitz (eigenvalues {eig}); the "
            "disturbance estimate would not converge. Choose `observer_poles` instead, "
            "or a K with sigma(S - K D) in the open left half-plane."
        )


def observer_matrix(agents: Agents) -> Float[Array, "agents q q"]:
    """$S_i - K_i D_i$ for every agent."""
    return agents.S - agents.K @ agents.D
