"""Agent laws: the controller each agent runs, as an equinox module that every tool
accepts.

The plant is nejax's: agent $i$ is an $r_i$-th order integrator
$x_i^{(r_i)} = u_i + d_i$ with the disturbance $d_i = D_i w_i$ of an exosystem
$\\dot w_i = S_i w_i$ (`Plant`). A *law* (`AbstractLaw`) is the controller: from what
agent $i$ can measure and receive it computes its input $u_i$ and the derivative of
its own state. `nejax.Agents` (the paper's law) is one law; `nejax.laws` holds
others, written only with this module's public names.

At every evaluation of the closed loop, nejax

1. asks every agent for what it **broadcasts** (`AbstractLaw.message`), and gives
   each agent what it **receives** (`Received`): in full information, every agent's
   broadcast (`Received.all`); over a graph, the consensus term
   $\\sum_j a_{ij}(b_i - b_j)$ of the broadcasts (`Received.laplacian`);
2. asks every agent at which profile it **evaluates** its own cost
   (`AbstractLaw.evaluation_points`: its estimates, or the actions actually played,
   `profile`), and **measures** there, by automatic differentiation of the game's
   costs, the gradient $\\nabla_i J_i$ and, for payoff-based laws, the cost value
   $J_i$ (`Measured`; a law says which it needs with `measures`);
3. asks every agent for its **input** and **state derivative** (`AbstractLaw.rhs`).

Noise (`nejax.Noise`) enters at the library's side of these points, so it works for
every law: on the measured gradient, on the broadcasts as they are received, on the
input. `tune` tunes a law through `parameters` / `with_parameters` (an admissible,
unconstrained parameterisation), and `certify`'s local test linearises any law at its
equilibrium (`equilibrium`, or a root found by nejax).
"""

import abc
from collections.abc import Sequence
from typing import Any, ClassVar, NamedTuple, Optional, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, Float
from .._games.disturbance import Exosystem


class Plant(eqx.Module):
    """The agents' bodies: $r_i$-th order integrators driven by the disturbance of
    their exosystems, $x_i^{(r_i)} = u_i + D_i w_i$, $\\dot w_i = S_i w_i$.

    **Arguments:**

    - `order`: $r_i \\ge 1$: one `int` shared by all agents, or one per agent.
    - `disturbance`: an `Exosystem` $(S_i, D_i)$, `None` (no disturbance), or one per
      agent.

    A shared plant (one entry) is broadcast to the game's agents by `ClosedLoop`.
    """

    orders: tuple[int, ...] = eqx.field(static=True)
    disturbance_dims: tuple[int, ...] = eqx.field(static=True)
    exosystem_sizes: tuple[int, ...] = eqx.field(static=True)
    S: Float[Array, "agents q q"]
    D: Float[Array, "agents dim q"]

    def __init__(
        self,
        order: Union[int, Sequence[int]] = 1,
        *,
        disturbance: Union[None, Exosystem, Sequence[Optional[Exosystem]]] = None,
    ):
        orders = [order] if np.ndim(order) == 0 else list(order)
        if isinstance(disturbance, Exosystem) or disturbance is None:
            exos = [disturbance] * len(orders)
        else:
            exos = list(disturbance)
            if len(orders) == 1:
                orders = orders * len(exos)
        if len(exos) != len(orders) or not orders:
            raise ValueError(
                f"Plant: `order` and `disturbance` must give one entry per agent (or "
                f"one shared); got {len(orders)} orders and {len(exos)} disturbances."
            )
        orders = [check.integer(f"Plant: `order`[{i}]", r, minimum=1) for i, r in enumerate(orders)]
        for i, e in enumerate(exos):
            if e is not None and not isinstance(e, Exosystem):
                raise TypeError(
                    f"Plant: `disturbance`[{i}] must be an `nejax.disturbance.Exosystem` "
                    f"or None, got {type(e).__name__}."
                )
        q = max([e.state_size if e is not None else 0 for e in exos])
        m = max([e.output_size if e is not None else 0 for e in exos])

        def pad(x, rows, cols):
            x = np.asarray(x, float).reshape(np.shape(x))
            return np.pad(x, ((0, rows - x.shape[0]), (0, cols - x.shape[1])))

        empty = np.zeros((0, 0))
        self.orders = tuple(orders)
        self.disturbance_dims = tuple(e.output_size if e is not None else 0 for e in exos)
        self.exosystem_sizes = tuple(e.state_size if e is not None else 0 for e in exos)
        dtype = jnp.result_type(float)
        self.S = check.to_device(np.stack([pad(e.S if e is not None else empty, q, q) for e in exos]), dtype)
        self.D = check.to_device(np.stack([pad(e.D if e is not None else empty, m, q) for e in exos]), dtype)

    @property
    def num_agents(self) -> int:
        """How many agents this plant describes (1 when shared by all)."""
        return len(self.orders)

    @property
    def max_order(self) -> int:
        """$\\max_i r_i$."""
        return max(self.orders)

    @property
    def exosystem_size(self) -> int:
        """$q = \\max_i q_i$, the padded exosystem-state size (the columns of `w0`)."""
        return self.S.shape[-1]

    def exosystem(self, i: int) -> Optional[Exosystem]:
        """Agent `i`'s exosystem, unpadded (`None` without disturbance)."""
        if self.disturbance_dims[i] == 0:
            return None
        q, n = self.exosystem_sizes[i], self.disturbance_dims[i]
        return Exosystem(self.S[i, :q, :q], self.D[i, :n, :q])

    def broadcast(self, num_agents: int) -> "Plant":
        """The same plant repeated for `num_agents` agents."""
        if self.num_agents == num_agents:
            return self
        if self.num_agents != 1:
            raise ValueError(
                f"the plant describes {self.num_agents} agents but the game has "
                f"{num_agents}; give one value per agent or one shared value."
            )
        new = jax.tree_util.tree_map(
            lambda x: jnp.broadcast_to(x, (num_agents,) + x.shape[1:]), self
        )
        for name in ("orders", "disturbance_dims", "exosystem_sizes"):
            object.__setattr__(new, name, getattr(self, name) * num_agents)
        return new


def plant_from_arrays(orders, disturbance_dims, exosystem_sizes, S, D) -> Plant:
    """A `Plant` from its fields (no checks: `nejax.Agents` builds its own)."""
    plant = object.__new__(Plant)
    for name, value in dict(
        orders=tuple(orders),
        disturbance_dims=tuple(disturbance_dims),
        exosystem_sizes=tuple(exosystem_sizes),
        S=S,
        D=D,
    ).items():
        object.__setattr__(plant, name, value)
    return plant


def order_masks(orders, max_order: int):
    """`(prediction, sigma, top)` masks over the integrator chain, `(N, r)` numpy: state
    $k$ enters agent $i$'s prediction when $k < r_i$, its $\\sigma_i$ when
    $1 \\le k < r_i$, and is its top state when $k = r_i - 1$."""
    orders = np.asarray(orders)
    k = np.arange(max_order)
    prediction = k[None, :] < orders[:, None]
    sigma = (k[None, :] >= 1) & (k[None, :] < orders[:, None])
    top = (k[None, :] == (orders[:, None] - 1)).astype(float)
    return prediction, sigma, top


class PlantState(NamedTuple):
    """What agent $i$ measures of its own body, every agent stacked on the first axis
    (zero-padded to the largest action size $m$ and order $r$):

    - `actions`: $x_i$, shape `(N, m)`;
    - `derivatives`: $x_i^{(k)}$, $k = 1..r-1$, shape `(N, r - 1, m)`.
    """

    actions: Array
    derivatives: Array

    @property
    def chain(self) -> Array:
        """$(x_i, x_i', \\dots, x_i^{(r-1)})$, shape `(N, r, m)`."""
        return jnp.concatenate([self.actions[:, None, :], self.derivatives], axis=1)


class Measured(NamedTuple):
    """What every agent measured at its evaluation point: `gradient`, $\\nabla_i J_i$
    of shape `(N, m)` (zero-padded), and `cost`, $J_i$ of shape `(N,)` (`None`
    when the law does not measure it, see `AbstractLaw.measures`)."""

    gradient: Optional[Array]
    cost: Optional[Array]


class Received(NamedTuple):
    """What every agent received of the others' broadcasts $b_j$ (`None` when the law
    broadcasts nothing):

    - `all`: full information: every agent's broadcast, shape `(N, ...)` (every agent
      receives all of it);
    - `laplacian`: over a graph: agent $i$'s $\\sum_j a_{ij}(b_i - b_j)$, shape
      `(N, ...)`."""

    all: Optional[Array]
    laplacian: Optional[Array]


class Context(eqx.Module):
    """The structure a law is evaluated in: the `game` (its sizes and layout
    helpers: `padded_to_flat`, `flat_to_padded`, `offsets`, ...), whether there is a
    communication graph (`partial_information`), and `own_block_mask`, `(N, n)`
    boolean, entry `(i, j)` in agent `i`'s own block of a flat profile."""

    game: Any
    partial_information: bool = eqx.field(static=True)

    @property
    def num_agents(self) -> int:
        return self.game.num_agents

    @property
    def num_actions(self) -> int:
        """$n$, the size of a flat profile."""
        return self.game.num_actions

    def own_block_mask(self) -> np.ndarray:
        game = self.game
        mask = np.zeros((game.num_agents, game.num_actions), dtype=bool)
        for i, (o, s) in enumerate(zip(game.offsets, game.action_sizes)):
            mask[i, o : o + s] = True
        return mask

    def flat(self, padded: Array) -> Array:
        """`(N, m)` padded per-agent values to the `(n,)` flat profile."""
        return self.game.padded_to_flat(padded)

    def padded(self, flat: Array) -> Array:
        """`(..., n)` flat profiles to `(..., N, m)` padded per-agent values."""
        return self.game.flat_to_padded(flat)

    def own_entries(self, stacked: Array) -> Array:
        """Row `i`'s own block of an `(N, n)` stack of flat profiles, `(N, m)`."""
        idx, mask = self.game.padded_index()
        return jnp.where(mask, jnp.take_along_axis(stacked, jnp.asarray(idx), axis=1), 0.0)


class AbstractLaw(eqx.Module):
    """An NE-seeking law, the controller of every agent; subclass it (final classes,
    equinox style) to write your own. See the module docstring for what nejax asks of
    it, and `nejax.laws` for examples.

    **Declares:**

    - `plant`: the agents' `Plant` (orders and disturbances).
    - `measures`: which of `"gradient"` and `"cost"` the law reads (class attribute,
      default `("gradient",)`): only those are computed.
    - `autonomous`: whether its right-hand side does not depend on time (class
      attribute, default `True`; `False` for a dither or a time-varying damping):
      the exact linear path and the local stability test need it.

    **Implements** (`ctx` a `Context`, `t` the time, `state` the law's own state: a
    pytree whose leaves have a leading axis of one entry per agent, `plant` a
    `PlantState`):

    - `init(ctx, plant, given)`: the law's initial state (`given`: what the user
      passed as `law0`, or `None`).
    - `message(ctx, t, state, plant)`: what every agent broadcasts, `(N, ...)`, or
      `None`.
    - `evaluation_points(ctx, t, state, plant, received, profile)`: `(N, n)`: row `i`
      the flat profile at which agent `i` measures (`profile`: the actions actually
      played, flat; the profile a payoff-based law measures at).
    - `rhs(ctx, t, state, plant, measured, received)`: `(state derivative, u)`, `u` of
      shape `(N, m)`.

    **May implement:** `equilibrium(ctx, x_star)` (the law's state at the Nash
    equilibrium with no disturbance; default `None`: nejax finds it),
    `parameters()` and `with_parameters(p)` (what `tune` tunes: unconstrained
    parameters, and the law they give; default: not tunable),
    `disturbance_estimate(ctx, state, plant)` (default: zeros) and
    `disagreement(ctx, state, plant)` (the consensus error `Solution` reports;
    default: zero).
    """

    plant: eqx.AbstractVar[Plant]
    measures: ClassVar[tuple[str, ...]] = ("gradient",)
    autonomous: ClassVar[bool] = True

    @abc.abstractmethod
    def init(self, ctx: Context, plant: PlantState, given: Any) -> Any:
        """The law's initial state."""

    def message(self, ctx: Context, t, state, plant: PlantState) -> Optional[Array]:
        """What every agent broadcasts to its neighbours, `(N, ...)` (`None`:
        nothing)."""
        return None

    @abc.abstractmethod
    def evaluation_points(
        self, ctx: Context, t, state, plant: PlantState, received: Received, profile
    ) -> Array:
        """`(N, n)`: where every agent measures its cost and gradient."""

    @abc.abstractmethod
    def rhs(
        self, ctx: Context, t, state, plant: PlantState, measured: Measured,
        received: Received,
    ) -> tuple[Any, Array]:
        """`(d state / dt, u)`."""

    def equilibrium(self, ctx: Context, x_star: Array) -> Optional[Any]:
        """The law's state at the Nash equilibrium `x_star` (padded, `(N, m)`) with no
        disturbance, or `None` for nejax to find it."""
        return None

    def parameters(self) -> Any:
        """The unconstrained parameters `tune` optimises (a pytree of arrays)."""
        raise NotTunable(
            f"`{type(self).__name__}` declares no tunable parameters: implement "
            "`parameters()` and `with_parameters(params)` (an admissible "
            "parameterisation) to tune it."
        )

    def with_parameters(self, params: Any) -> "AbstractLaw":
        """The law with these parameters (the inverse of `parameters`)."""
        raise NotTunable(
            f"`{type(self).__name__}` declares no tunable parameters: implement "
            "`parameters()` and `with_parameters(params)` to tune it."
        )

    def disturbance_estimate(self, ctx: Context, state, plant: PlantState) -> Array:
        """Every agent's estimate of its disturbance, `(N, m)` (default: zeros)."""
        return jnp.zeros_like(plant.actions)

    def disagreement(self, ctx: Context, state, plant: PlantState) -> Array:
        """How far the agents' information is from agreeing, a scalar (default 0)."""
        return jnp.zeros((), plant.actions.dtype)


class NotTunable(ValueError):
    """A law without a declared parameterisation was asked for one."""
