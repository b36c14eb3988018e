"""The closed loop of the documentation page "The paper, in our words": one law for
every order, full or partial information."""

from typing import Any, Optional, Union

import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array, ArrayLike, Float
from .._core.program import program
from .._core.validate import to_device
from .._games.game import (
    as_profile,
    cost_values,
    Game,
    own_gradients,
    pseudo_gradient,
    stacked_cost_values,
)
from .._games.graph import apply_laplacian, Graph, is_connected, with_canonical_edges
from .._games.network import GraphSchedule, LinkFailures, TimeVarying, union_adjacency
from .._laws.agent import Agents
from .._laws.law import (
    AbstractLaw,
    Context,
    Measured,
    order_masks,
    Plant,
    PlantState,
    Received,
)


class LoopState(eqx.Module):
    """The closed loop's state, per agent and zero-padded to the largest action size.

    - `actions`: $x_i$, shape `(N, m)`.
    - `derivatives`: $v_i^k = x_i^{(k)}$, $k = 1..r-1$, shape `(N, r - 1, m)`.
    - `observer`: $\\xi_i$, shape `(N, q)`.
    - `estimates`: $\\boldsymbol{\\gamma}^i$ in partial information, shape `(N, n)` (the
      own block is unused: the real prediction replaces it), else `None`.
    - `exosystem`: $w_i$, shape `(N, q)`; the disturbance is $d_i = D_i w_i$.
    - `law`: the state of a law other than the paper's (`nejax.AbstractLaw`), a
      pytree; `None` for `nejax.Agents`, whose state is `observer` and `estimates`
      (which another law leaves empty: `observer` of shape `(N, 0)`, `estimates`
      `None`).
    """

    actions: Float[Array, "agents m"]
    derivatives: Float[Array, "agents order_minus_one m"]
    observer: Float[Array, "agents q"]
    estimates: Optional[Float[Array, "agents n"]]
    exosystem: Float[Array, "agents q"]
    law: Any = None


class ClosedLoop(eqx.Module):
    """All agents' learning dynamics interconnected with the game (and the graph).

    **Arguments:**

    - `game`: the `Game`.
    - `agents`: the `Agents` (one shared set of parameters, or one per agent).
    - `graph`: the communication `Graph` for partial information; `None` for full
      information.

    `ClosedLoop.vector_field(t, state, args)` is the right-hand side, usable directly
    as a `diffrax.ODETerm`; `ClosedLoop.initial_state` builds its `LoopState` from
    initial conditions (`w0` of shape `(N, q)` or a per-agent list). Every closed
    loop of the paper is a configuration of `Agents(order, internal_model)` and
    `graph`:

    | paper | order | graph | internal_model |
    |---|---|---|---|
    | GradDyn | 1 | None | False |
    | GradDynPartialInfo | 1 | Graph | False |
    | AgentFullInfo | 1 | None | True |
    | AgentPartialInfo | 1 | Graph | True |
    | doubleIntDynDist | 2 | None | True |
    | doubleIntDynDistPart | 2 | Graph | True |
    | multiIntDyn | r | Graph | True (coefficients with $c_{r-1} = 1$) |
    """

    game: Game
    agents: Union[Agents, AbstractLaw]
    graph: Optional[Graph]
    network: Any = None

    def __init__(
        self, game: Game, agents: Union[Agents, AbstractLaw], graph: Any = None
    ):
        if not isinstance(game, Game):
            raise TypeError(f"`game` must be a `nejax.Game`, got {type(game).__name__}.")
        if not isinstance(agents, AbstractLaw):
            raise TypeError(
                "`agents` must be a `nejax.Agents` or another `nejax.AbstractLaw`, got "
                f"{type(agents).__name__}."
            )
        if isinstance(agents, Agents):
            agents = _paper_agents(agents, game)
        else:
            agents = _law_with_plant(agents, game)
        network = None
        if isinstance(graph, TimeVarying):
            # A time-varying graph: the loop is built on the union of its links and
            # reads the graph at the time of each evaluation.
            network, graph = graph, Graph(union_adjacency(graph))
        elif isinstance(graph, (GraphSchedule, LinkFailures)):
            raise TypeError(
                f"`graph`: a `{type(graph).__name__}` is resolved over the horizon by "
                "`simulate`, `montecarlo` and `tune`; pass it to them (a `ClosedLoop` "
                "takes its resolved form)."
            )
        if graph is not None:
            if not isinstance(graph, Graph):
                raise TypeError(
                    f"`graph` must be a `nejax.Graph` or None, got {type(graph).__name__}."
                )
            if graph.num_nodes != game.num_agents:
                raise ValueError(
                    f"`graph` has {graph.num_nodes} nodes but the game has "
                    f"{game.num_agents} agents; use a graph with one node per agent."
                )
            if graph.adjacency.ndim != 2:
                raise ValueError(
                    f"`graph` is a batch of {graph.adjacency.shape[0]} graphs "
                    "(`Graph.stack`); pass one graph, `jax.vmap` over the batch, or use "
                    "`nejax.montecarlo(..., graphs=batch)`."
                )
            concrete = not isinstance(graph.adjacency, jax.core.Tracer)
            if concrete and not is_connected(graph):
                raise ValueError(
                    "`graph` is disconnected: partial information needs a connected "
                    "communication graph (lambda_2 > 0); add edges or use full "
                    "information (`graph=None`)."
                )
            graph = with_canonical_edges(graph)
        self.game = game
        self.agents = agents
        self.graph = graph
        self.network = network

    @property
    def partial_information(self) -> bool:
        """Whether the loop has a communication graph (agents keep estimates)."""
        return self.graph is not None

    @property
    def law(self) -> AbstractLaw:
        """The agents' law (`agents` itself)."""
        return self.agents

    @property
    def paper_law(self) -> bool:
        """Whether the law is the paper's (`nejax.Agents`)."""
        return isinstance(self.agents, Agents)

    @property
    def plant(self) -> Plant:
        """The agents' `Plant` (orders and exosystems), padded to the game."""
        return self.agents.plant

    @property
    def context(self) -> Context:
        """What the law is evaluated in (`nejax.Context`)."""
        return Context(self.game, self.partial_information)

    # Static per-agent structure, from the orders (numpy, built at trace time).

    def _order_structure(self):
        plant = self.plant
        orders = np.asarray(plant.orders)
        r = plant.max_order
        pred_mask, sigma_mask, top = order_masks(orders, r)
        chain = np.zeros((len(orders), r, r))
        for i, ri in enumerate(orders):
            for j in range(ri - 1):
                chain[i, j, j + 1] = 1.0
        return pred_mask, sigma_mask, top, chain

    def own_block_mask(self) -> np.ndarray:
        """`(N, n)` boolean: entry `(i, j)` is in agent `i`'s own block."""
        return self.context.own_block_mask()

    def predictions(self, state: LoopState) -> Float[Array, "agents m"]:
        """$\\gamma_i = x_i + \\sum_k c_k v_i^k$ (the actions for another law)."""
        if not self.paper_law:
            return state.actions
        pred_mask, _, _, _ = self._order_structure()
        chain = self._chain_states(state)
        c = self._full_coefficients()
        return jnp.einsum("nk,nkm->nm", jnp.where(pred_mask, c, 0.0), chain)

    def _chain_states(self, state: LoopState) -> Array:
        return jnp.concatenate([state.actions[:, None, :], state.derivatives], axis=1)

    def _full_coefficients(self) -> Array:
        c = self.agents.coefficients
        return jnp.concatenate([jnp.ones(c.shape[:1] + (1,), c.dtype), c], axis=1)

    def stacked_predictions(self, state: LoopState) -> Float[Array, "agents n"]:
        """$\\boldsymbol{\\gamma}^i$ per agent (own block its real prediction)."""
        pred_flat = self.game.padded_to_flat(self.predictions(state))
        n_agents, n = self.game.num_agents, self.game.num_actions
        if state.estimates is None:
            return jnp.broadcast_to(pred_flat, (n_agents, n))
        return jnp.where(self.own_block_mask(), pred_flat[None, :], state.estimates)

    def law_state(self, state: LoopState):
        """The law's own part of `state`: `(observer, estimates)` for the paper's
        law, `state.law` for another."""
        if self.paper_law:
            return (state.observer, state.estimates)
        return state.law

    def vector_field(
        self, t, state: LoopState, args=None, *, perturbation=None, broadcasts=None
    ) -> LoopState:
        """The right-hand side of the closed loop, $\\dot y = f(y)$ ($w$ is part of
        the state): the plant driven by the law's input and the disturbance, the
        law's own state (`nejax.AbstractLaw` for the steps).

        `perturbation`, a dict of noise values added where the library meets the law
        (`nejax._loop.noise`): `"gradient"` (flat `(n,)`, on the measured gradients),
        `"communication"` (`(N, b)`, on each sender's broadcast as received),
        `"actuation"` (flat `(n,)`, on the inputs). The field is affine in them.

        `broadcasts`: the values the agents last broadcast, `(N, b)`, which the graph
        carries in place of the current `broadcast(t, state)` (sampled and
        event-triggered communication, `nejax.Sampled`, `nejax.EventTriggered`)."""
        del args
        game, law, ctx = self.game, self.agents, self.context
        pert = {} if perturbation is None else perturbation
        plant = PlantState(state.actions, state.derivatives)
        own = self.law_state(state)
        message = law.message(ctx, t, own, plant) if broadcasts is None else broadcasts
        received = self._receive(message, pert.get("communication"), t)
        profile = game.padded_to_flat(state.actions)
        points = law.evaluation_points(ctx, t, own, plant, received, profile)
        gradient = cost = None
        if "gradient" in law.measures:
            gradient = own_gradients(game, points)
            if "gradient" in pert:
                gradient = gradient + game.flat_to_padded(pert["gradient"])
        if "cost" in law.measures:
            cost = stacked_cost_values(game, points)
        own_dot, u = law.rhs(ctx, t, own, plant, Measured(gradient, cost), received)
        if "actuation" in pert:
            u = u + game.flat_to_padded(pert["actuation"])
        _, _, top_sel, chain_matrix = self._order_structure()
        z = self._chain_states(state)
        D, S = self.plant.D, self.plant.S
        d = jnp.einsum("nmq,nq->nm", D, state.exosystem)
        exosystem_dot = jnp.einsum("nqp,np->nq", S, state.exosystem)
        z_dot = jnp.einsum("nkj,njm->nkm", chain_matrix, z) + top_sel[:, :, None] * (
            u + d
        )[:, None, :]
        if self.paper_law:
            observer_dot, estimates_dot = own_dot
            law_dot = None
        else:
            observer_dot, estimates_dot, law_dot = jnp.zeros_like(state.observer), None, own_dot
        return LoopState(
            actions=z_dot[:, 0],
            derivatives=z_dot[:, 1:],
            observer=observer_dot,
            estimates=estimates_dot,
            exosystem=exosystem_dot,
            law=law_dot,
        )

    def broadcast(self, t, state: LoopState) -> Optional[Array]:
        """What every agent broadcasts at `(t, state)`, `(N, b)` (`None` when the law
        broadcasts nothing)."""
        plant = PlantState(state.actions, state.derivatives)
        return self.agents.message(self.context, t, self.law_state(state), plant)

    def graph_at(self, t) -> Optional[Graph]:
        """The communication graph at time `t` (the fixed one, or the time-varying
        network's graph then)."""
        if self.network is None:
            return self.graph
        g = self.graph
        return Graph(self.network.adjacency_at(t), senders=g.senders, receivers=g.receivers)

    def _receive(self, message, noise, t=0.0) -> Received:
        """What every agent receives of the broadcasts `message` (with `noise` on the
        copies that reach the neighbours), over the graph at time `t`."""
        if message is None:
            return Received(None, None)
        if self.graph is None:
            return Received(message, None)
        graph = self.graph_at(t)
        e = apply_laplacian(graph, message)
        if noise is not None:
            # Agent j's broadcast carries noise_j: e_i gains -sum_j a_ij noise_j.
            shape = message.shape
            e = e - (graph.adjacency @ noise.reshape(shape[0], -1)).reshape(shape)
        return Received(None, e)

    @property
    def jump_ts(self) -> Optional[Array]:
        """The times at which the graph switches (for diffrax's step-size controller),
        or `None`."""
        if self.network is None or self.network.jump_ts.shape[0] == 0:
            return None
        return self.network.jump_ts

    def disturbance(self, state: LoopState) -> Float[Array, "agents m"]:
        """$d_i = D_i w_i$."""
        return jnp.einsum("nmq,nq->nm", self.plant.D, state.exosystem)

    def disturbance_estimate(self, state: LoopState) -> Float[Array, "agents m"]:
        """$\\hat d_i = D_i (K_i v_i^{r-1} + \\xi_i)$ (zero without internal model);
        another law's `AbstractLaw.disturbance_estimate`."""
        if not self.paper_law:
            plant = PlantState(state.actions, state.derivatives)
            return self.agents.disturbance_estimate(self.context, state.law, plant)
        _, _, top_sel, _ = self._order_structure()
        top = jnp.einsum("nk,nkm->nm", top_sel, self._chain_states(state))
        zeta = jnp.einsum("nqm,nm->nq", self.agents.K, top) + state.observer
        estimate = jnp.einsum("nmq,nq->nm", self.agents.D, zeta)
        return jnp.where(jnp.asarray(self.agents.internal_model), estimate, 0.0)

    def observer_error(self, state: LoopState) -> Float[Array, "agents q"]:
        """$\\rho_i = w_i - (K_i v_i^{r-1} + \\xi_i)$, which obeys
        $\\dot\\rho_i = (S_i - K_i D_i)\\rho_i$."""
        _, _, top_sel, _ = self._order_structure()
        top = jnp.einsum("nk,nkm->nm", top_sel, self._chain_states(state))
        return state.exosystem - (
            jnp.einsum("nqm,nm->nq", self.agents.K, top) + state.observer
        )

    def consensus_error(self, state: LoopState) -> Float[Array, ""]:
        """$\\|\\boldsymbol{\\gamma} - 1_N \\otimes \\gamma\\|$: how far the agents'
        estimates are from the real predictions (zero in full information); another
        law's `AbstractLaw.disagreement`."""
        if not self.paper_law:
            plant = PlantState(state.actions, state.derivatives)
            return self.agents.disagreement(self.context, state.law, plant)
        if state.estimates is None:
            return jnp.zeros((), state.actions.dtype)
        pred_flat = self.game.padded_to_flat(self.predictions(state))
        diff = jnp.where(self.own_block_mask(), 0.0, state.estimates - pred_flat[None])
        return jnp.sqrt(jnp.sum(diff**2))

    def initial_state(
        self,
        x0: Optional[ArrayLike] = None,
        *,
        v0: Optional[ArrayLike] = None,
        xi0: Optional[ArrayLike] = None,
        estimates0: Optional[ArrayLike] = None,
        w0: Optional[ArrayLike] = None,
        law0: Any = None,
    ) -> LoopState:
        """A `LoopState` from initial conditions in the game's profile shape.

        **Arguments** (all optional, zero by default):

        - `x0`: actions, of the game's profile shape.
        - `v0`: derivatives, shape `(r_max - 1, *profile_shape)`: `v0[k-1]` is
          $x^{(k)}(0)$ (entries beyond an agent's order are ignored).
        - `xi0`: observer states $\\xi_i(0)$, shape `(N, q)`, or `"zero_estimate"` for
          $\\xi_i(0) = -K_i v_i^{r-1}(0)$, a zero initial disturbance estimate
          $\\hat d_i(0) = D_i(K_i v_i^{r-1}(0) + \\xi_i(0)) = 0$ (the agent knows nothing
          of $w_i(0)$; the scenarios start so). The default $\\xi_i(0) = 0$ is a zero
          estimate only when the top state $v_i^{r-1}(0)$ is zero: for order-1 agents
          the top state is the action, so with $x_0 \\ne 0$ the observer starts at the
          estimate $D_i K_i x_{0,i}$.
        - `estimates0`: partial information only, shape `(N, *profile_shape)`; entry `i`
          is agent `i`'s initial estimate of the profile (own block unused).
        - `w0`: the exosystem states $w_i(0)$, shape `(N, q)`: row `i` is agent `i`'s,
          `q` is the largest exosystem size $\\max_i q_i$, and a row of a smaller
          exosystem (or of an agent without disturbance, $q_i = 0$) is zero-padded
          (the padding is never read). Or a list of `N` arrays of sizes $q_i$, which
          is padded for you: `w0=[[0.5, 0.], [2.5, 0., 0.25]]` for $q = (2, 3)$.
          The disturbance is $d_i(t) = D_i e^{S_i t} w_i(0)$; a constant disturbance
          (`nejax.disturbance.constant`) has $w_i = d_i$.
        - `law0`: another law's own initial conditions, passed to its
          `AbstractLaw.init` (`xi0` and `estimates0` are the paper's law's).
        """
        game, agents = self.game, self.agents
        dtype = jnp.result_type(float)
        n_agents, n = game.num_agents, game.num_actions
        self._check_law_conditions(xi0, estimates0, law0)
        zero_estimate = isinstance(xi0, str)
        if zero_estimate:
            if xi0 != "zero_estimate":
                raise ValueError(
                    f"`xi0` must be None, an array of shape (N, q) or 'zero_estimate', "
                    f"got {xi0!r}."
                )
            xi0 = None
        values, shapes = self._read_initial_conditions(x0, v0, xi0, estimates0, w0)
        # Built in numpy when nothing is traced: each eager `jnp` op is a compile.
        traced = _is_traced(tuple(values.values()))
        xp = jnp if traced else np

        def value(name):
            v = values[name]
            return xp.zeros(shapes[name], dtype) if v is None else xp.asarray(v, dtype)

        actions, v = self._initial_chain(xp, value)
        if not self.paper_law:
            return self._initial_law_state(xp, actions, v, value, law0, traced)
        estimates = None
        if self.graph is not None:
            estimates = game.to_flat(value("estimates0")).reshape(n_agents, n)
        observer = value("xi0")
        if zero_estimate:
            traced = traced or _is_traced(agents.K)
            observer = self._zero_estimate_observer(jnp if traced else np, actions, v, dtype)
        state = LoopState(
            actions=actions,
            derivatives=v,
            observer=observer,
            estimates=estimates,
            exosystem=value("w0"),
        )
        return state if traced else jax.tree_util.tree_map(to_device, state)

    def _check_law_conditions(self, xi0, estimates0, law0) -> None:
        """Raise for initial conditions of another law than this loop's, or
        `estimates0` without a graph."""
        if not self.paper_law:
            for name, value in (("xi0", xi0), ("estimates0", estimates0)):
                if value is not None:
                    raise ValueError(
                        f"`{name}` is an initial condition of the paper's law "
                        f"(`nejax.Agents`); `{type(self.agents).__name__}` takes its own as "
                        "`law0` (see its `init`)."
                    )
        elif law0 is not None:
            raise ValueError(
                "`law0` is for a law other than the paper's; `nejax.Agents` starts from "
                "`xi0` and `estimates0`."
            )
        if estimates0 is not None and self.graph is None:
            raise ValueError(
                "`estimates0` is for partial information; pass a `graph` or drop it."
            )

    def _read_initial_conditions(self, x0, v0, xi0, estimates0, w0) -> tuple[dict, dict]:
        """`(values, shapes)`: every initial condition read and checked (`None` where
        not given) before any array is built, and the shape each must have."""
        game, plant = self.game, self.plant
        n_agents = game.num_agents
        r, q = plant.max_order, plant.exosystem_size
        shape = game.profile_shape
        if w0 is not None and isinstance(w0, (list, tuple)):
            w0 = _per_agent_exosystem_states(w0, plant.exosystem_sizes, q)
        if x0 is not None and not _is_traced(x0):
            x0 = as_profile(game, "x0", x0)
        given = {
            "x0": (x0, shape),
            "v0": (v0, (r - 1,) + shape),
            "xi0": (xi0, (n_agents, q)),
            "w0": (w0, (n_agents, q)),
            "estimates0": (estimates0, (n_agents,) + shape),
        }
        values = {name: _read(name, value, want) for name, (value, want) in given.items()}
        return values, {name: want for name, (_, want) in given.items()}

    def _initial_chain(self, xp, value) -> tuple:
        """`(actions (N, m), derivatives (N, r_max - 1, m))` from `value("x0")` and
        `value("v0")`, the derivatives beyond each agent's order zeroed."""
        game, plant = self.game, self.plant
        n_agents, m, r = game.num_agents, game.max_action_size, plant.max_order
        actions = game.flat_to_padded(game.to_flat(value("x0")))
        v = game.flat_to_padded(game.to_flat(value("v0")))
        v = xp.moveaxis(v, 0, 1).reshape(n_agents, r - 1, m)
        orders = np.asarray(plant.orders)
        v = xp.where((np.arange(1, r)[None, :] < orders[:, None])[:, :, None], v, 0.0)
        return actions, v

    def _initial_law_state(self, xp, actions, v, value, law0, traced: bool) -> LoopState:
        """The initial state of a law other than the paper's: its `init` from `law0`,
        checked when concrete."""
        agents = self.agents
        dtype = jnp.result_type(float)
        law = _call_law(agents, "init", agents.init, self.context, PlantState(actions, v), law0)
        state = LoopState(
            actions=actions,
            derivatives=v,
            observer=xp.zeros((self.game.num_agents, 0), dtype),
            estimates=None,
            exosystem=value("w0"),
            law=law,
        )
        traced = traced or _is_traced(law)
        if traced:
            return state
        state = jax.tree_util.tree_map(to_device, state)
        check_law(self, state)
        return state

    def _zero_estimate_observer(self, xp, actions, v, dtype):
        """$\\xi(0) = -K v^{r-1}(0)$: the estimate $K v^{r-1} + \\xi$ starts at zero."""
        _, _, top_sel, _ = self._order_structure()
        chain = xp.concatenate([actions[:, None, :], v], axis=1)
        top = xp.einsum("nk,nkm->nm", top_sel, chain)
        return -xp.einsum("nqm,nm->nq", xp.asarray(self.agents.K), top).astype(dtype)

    def equilibrium(self, x_star: ArrayLike) -> LoopState:
        """The equilibrium with $w = 0$: $x = x^*$, derivatives 0, estimates
        $1_N \\otimes x^*$, and $\\xi_i = -K_i v_i^{r-1}$ so that the observer error
        $\\rho$ is zero (this is $\\xi_i = -K_i x_i^*$ for order-1 agents, whose top
        state is the action itself, and $\\xi_i = 0$ otherwise)."""
        if not _is_traced((self, x_star)):  # one compiled call, not an op at a time
            return _equilibrium(self, to_device(np.asarray(x_star, jnp.result_type(float))))
        return self._equilibrium(x_star)

    def _equilibrium(self, x_star) -> LoopState:
        game = self.game
        if not self.paper_law:
            return _law_state_at_rest(self, x_star)
        flat = game.to_flat(jnp.asarray(x_star))
        est = None
        if self.graph is not None:
            est = jnp.broadcast_to(flat, (game.num_agents, game.num_actions))
        state = self.initial_state(x_star)
        # With w = 0 and xi = 0, observer_error is -K v^{r-1}.
        observer = jnp.where(
            jnp.asarray(self.agents.internal_model), self.observer_error(state), 0.0
        )
        state = eqx.tree_at(lambda s: s.observer, state, observer)
        return eqx.tree_at(lambda s: s.estimates, state, est, is_leaf=lambda x: x is None)


@program("nejax.equilibrium")
def _equilibrium(loop: ClosedLoop, x_star) -> LoopState:
    return loop._equilibrium(x_star)


def _call_law(law, method: str, fn, *args):
    """`fn(*args)`, a law's method, with its errors named."""
    try:
        return fn(*args)
    except (ValueError, TypeError) as error:
        if type(law).__name__ in str(error):
            raise
        raise type(error)(f"`{type(law).__name__}.{method}`: {error}") from error


def check_law(loop: ClosedLoop, state: LoopState) -> None:
    """A law's methods checked on abstract inputs (`jax.eval_shape`: nothing compiles):
    its state has one entry per agent, it broadcasts one message per agent, it
    evaluates at `(N, n)` profiles, and `rhs` returns a derivative of its state's
    structure and an input of shape `(N, m)`. A `ValueError` names the method."""
    law, ctx, game = loop.agents, loop.context, loop.game
    name = type(law).__name__
    N, n, m = game.num_agents, game.num_actions, game.max_action_size
    for leaf in jax.tree_util.tree_leaves(state.law):
        if jnp.ndim(leaf) < 1 or jnp.shape(leaf)[0] != N:
            raise ValueError(
                f"`{name}.init` must return a state whose every leaf has a leading axis "
                f"of one entry per agent ({N}), got a leaf of shape {jnp.shape(leaf)}."
            )
    plant = PlantState(state.actions, state.derivatives)

    def pieces(state):
        plant = PlantState(state.actions, state.derivatives)
        message = law.message(ctx, 0.0, state.law, plant)
        received = loop._receive(message, None)
        profile = game.padded_to_flat(state.actions)
        points = law.evaluation_points(ctx, 0.0, state.law, plant, received, profile)
        measured = Measured(
            jnp.zeros((N, m), state.actions.dtype) if "gradient" in law.measures else None,
            jnp.zeros((N,), state.actions.dtype) if "cost" in law.measures else None,
        )
        return message, points, law.rhs(ctx, 0.0, state.law, plant, measured, received)

    try:
        message, points, out = jax.eval_shape(pieces, state)
    except Exception as error:  # noqa: BLE001 - the user's code failed: name it
        raise ValueError(
            f"`{name}`: its methods failed on abstract inputs of the loop's shapes "
            f"(N = {N} agents, profile size n = {n}, padded action size m = {m}): "
            f"{type(error).__name__}: {error}"
        ) from error
    del plant
    if message is not None and (message.ndim < 1 or message.shape[0] != N):
        raise ValueError(
            f"`{name}.message` must return one message per agent, shape ({N}, ...), "
            f"got {message.shape}."
        )
    if points.shape != (N, n):
        raise ValueError(
            f"`{name}.evaluation_points` must return shape (N, n) = ({N}, {n}): row i "
            f"the flat profile where agent i measures; got {points.shape}."
        )
    if not (isinstance(out, tuple) and len(out) == 2):
        raise ValueError(f"`{name}.rhs` must return `(state derivative, u)`, got {out!r:.80}.")
    derivative, u = out
    if u.shape != (N, m):
        raise ValueError(
            f"`{name}.rhs` must return the input u of shape (N, m) = ({N}, {m}), got "
            f"{u.shape}."
        )
    want = jax.tree_util.tree_structure(state.law)
    got = jax.tree_util.tree_structure(derivative)
    shapes_ok = want == got and all(
        jnp.shape(a) == b.shape
        for a, b in zip(jax.tree_util.tree_leaves(state.law), jax.tree_util.tree_leaves(derivative))
    )
    if not shapes_ok:
        raise ValueError(
            f"`{name}.rhs` must return a state derivative of the structure and shapes "
            f"of its state ({want}, {[jnp.shape(a) for a in jax.tree_util.tree_leaves(state.law)]}), "
            f"got {got}, {[b.shape for b in jax.tree_util.tree_leaves(derivative)]}."
        )


@program("nejax.law_field_finite")
def _field_finite(loop: ClosedLoop, state: LoopState):
    f = loop.vector_field(0.0, state)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree_util.tree_leaves(f)]))


def require_finite_field(loop: ClosedLoop, state: LoopState) -> None:
    """A law other than the paper's must have a finite right-hand side at the start
    (one small compiled evaluation, before the solve compiles); a `ValueError`
    naming it otherwise."""
    if loop.paper_law or _is_traced((loop, state)):
        return
    if not bool(_field_finite(loop, state)):
        raise ValueError(
            f"`{type(loop.agents).__name__}`: the closed loop's right-hand side is NaN "
            "or inf at the initial state; check the law's `rhs` and its initial state "
            "(`init`, `law0`), and start inside the cost's domain."
        )


def _law_state_at_rest(loop: ClosedLoop, x_star) -> LoopState:
    """Another law's equilibrium: the plant at $x^*$ at rest, $w = 0$, and the law's
    state from `AbstractLaw.equilibrium`, or else the root of its derivative (Newton,
    from its initial state)."""
    import optimistix as optx

    state = loop.initial_state(x_star)
    law, ctx = loop.agents, loop.context
    given = law.equilibrium(ctx, state.actions)
    if given is not None:
        return eqx.tree_at(lambda s: s.law, state, given)
    flat, unravel = ravel_pytree(state.law)

    def residual(z, _):
        s = eqx.tree_at(lambda s: s.law, state, unravel(z))
        return ravel_pytree(loop.vector_field(0.0, s).law)[0]

    sol = optx.root_find(residual, optx.Newton(rtol=1e-12, atol=1e-12), flat, throw=False)
    return eqx.tree_at(lambda s: s.law, state, unravel(sol.value))


def _paper_agents(agents: Agents, game: Game) -> Agents:
    """`nejax.Agents` broadcast to the game's agents, `D` and `K` zero-padded to the
    largest action size."""
    agents = agents.broadcast(game.num_agents)
    _check_disturbance_dims(agents.disturbance_dims, game)
    pad = game.max_action_size - agents.D.shape[1]
    if pad:
        xp = jnp if _is_traced((agents.D, agents.K)) else np
        padded = (
            xp.pad(agents.D, ((0, 0), (0, pad), (0, 0))),
            xp.pad(agents.K, ((0, 0), (0, 0), (0, pad))),
        )
        padded = tuple(to_device(a) for a in padded)
        agents = eqx.tree_at(lambda a: (a.D, a.K), agents, padded)
    return agents


def _law_with_plant(law: AbstractLaw, game: Game) -> AbstractLaw:
    """Another law with its `plant` broadcast to the game's agents and `D`
    zero-padded to the largest action size."""
    plant = law.plant
    if not isinstance(plant, Plant):
        raise TypeError(
            f"`{type(law).__name__}.plant` must be a `nejax.Plant`, got "
            f"{type(plant).__name__}."
        )
    plant = plant.broadcast(game.num_agents)
    _check_disturbance_dims(plant.disturbance_dims, game)
    pad = game.max_action_size - plant.D.shape[1]
    if pad:
        xp = jnp if _is_traced(plant.D) else np
        D = to_device(xp.pad(plant.D, ((0, 0), (0, pad), (0, 0))))
        plant = eqx.tree_at(lambda p: p.D, plant, D)
    return eqx.tree_at(lambda lw: lw.plant, law, plant)


def _check_disturbance_dims(dims, game: Game) -> None:
    for i, (dim, n_i) in enumerate(zip(dims, game.action_sizes)):
        if dim not in (0, n_i):
            raise ValueError(
                f"agent {i}'s disturbance has {dim} outputs but its action size is "
                f"{n_i}; give it an exosystem with `D` of shape ({n_i}, q)."
            )


# The stop conditions `simulate` and `montecarlo` share (diffrax events).


def state_scale(*trees) -> Array:
    """$1 + \\max|y|$ over every array of `trees` (the divergence bound's scale)."""
    leaves = jax.tree_util.tree_leaves(trees)
    return 1.0 + jnp.max(jnp.stack([jnp.max(jnp.abs(v), initial=0.0) for v in leaves]))


def left_domain(game: Game, state: LoopState) -> Array:
    """Whether some cost is not finite at the state's actions."""
    x = game.to_profile(game.padded_to_flat(state.actions))
    return ~jnp.all(jnp.isfinite(cost_values(game, x)))


def diverged(state: LoopState, bound) -> Array:
    """Whether some entry of the state exceeds `bound` in magnitude (or is NaN)."""
    size = jnp.stack(
        [jnp.max(jnp.abs(v), initial=0.0) for v in jax.tree_util.tree_leaves(state)]
    )
    return ~jnp.all(size <= bound)


def stop_conditions(game: Game, bound):
    """`(left_domain(y), diverged(y))` on a `LoopState` for `diffrax.Event`, or
    `None` when `bound` is (no stop conditions)."""
    if bound is None:
        return None
    return (lambda y: left_domain(game, y)), (lambda y: diverged(y, bound))


def initial_actions_ok(game: Game, state: LoopState) -> Array:
    """Whether the costs and the pseudo-gradient are finite at the initial actions."""
    x0 = game.to_profile(game.padded_to_flat(state.actions))
    return jnp.all(jnp.isfinite(cost_values(game, x0))) & jnp.all(
        jnp.isfinite(pseudo_gradient(game, x0))
    )


def _is_traced(x) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _read(name: str, value, want: tuple[int, ...]):
    """`value` (or `None`) checked to have shape `want` and finite entries: a numpy
    array when concrete, the tracer itself when traced."""
    if value is None:
        return None
    if _is_traced(value):
        if jnp.shape(value) != want:
            raise ValueError(f"`{name}` must have shape {want}, got {jnp.shape(value)}.")
        return value
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"`{name}` must be an array of shape {want}, got {value!r:.80}."
        ) from None
    if array.shape != want:
        raise ValueError(f"`{name}` must have shape {want}, got {array.shape}.")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"`{name}` holds NaN or inf; initial conditions must be finite.")
    return array


def _per_agent_exosystem_states(w0, sizes: tuple[int, ...], q: int):
    """A list of `N` exosystem states of sizes $q_i$, zero-padded to shape `(N, q)`."""
    if len(w0) != len(sizes):
        raise ValueError(
            f"`w0` as a list needs one entry per agent ({len(sizes)}), got {len(w0)}."
        )
    traced = _is_traced(w0)
    xp = jnp if traced else np
    rows = []
    for i, wi in enumerate(w0):
        wi = xp.reshape(xp.asarray(wi, float), (-1,))
        if wi.shape[0] != sizes[i]:
            raise ValueError(
                f"`w0[{i}]` must have the size of agent {i}'s exosystem state "
                f"({sizes[i]}), got {wi.shape[0]}."
            )
        rows.append(xp.pad(wi, (0, q - wi.shape[0])))
    return xp.stack(rows) if rows else xp.zeros((len(sizes), q))
