"""The closed loop of the documentation page "The paper, in our words": one law for
every order, full or partial information."""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._agent import Agents
from ._custom_types import Array, ArrayLike, Float
from ._game import as_profile, cost_values, Game, own_gradients, pseudo_gradient
from ._graph import apply_laplacian, Graph, is_connected, with_canonical_edges
from ._program import program
from ._validate import to_device


class LoopState(eqx.Module):
    """The closed loop's state, per agent and zero-padded to the largest action size.

    - `actions`: $x_i$, shape `(N, m)`.
    - `derivatives`: $v_i^k = x_i^{(k)}$, $k = 1..r-1$, shape `(N, r - 1, m)`.
    - `observer`: $\\xi_i$, shape `(N, q)`.
    - `estimates`: $\\boldsymbol{\\gamma}^i$ in partial information, shape `(N, n)` (the
      own block is unused: the real prediction replaces it), else `None`.
    - `exosystem`: $w_i$, shape `(N, q)`; the disturbance is $d_i = D_i w_i$.
    """

    actions: Float[Array, "agents m"]
    derivatives: Float[Array, "agents order_minus_one m"]
    observer: Float[Array, "agents q"]
    estimates: Optional[Float[Array, "agents n"]]
    exosystem: Float[Array, "agents q"]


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
    agents: Agents
    graph: Optional[Graph]

    def __init__(self, game: Game, agents: Agents, graph: Optional[Graph] = None):
        if not isinstance(game, Game):
            raise TypeError(f"`game` must be a `nejax.Game`, got {type(game).__name__}.")
        if not isinstance(agents, Agents):
            raise TypeError(
                f"`agents` must be a `nejax.Agents`, got {type(agents).__name__}."
            )
        agents = agents.broadcast(game.num_agents)
        m = game.max_action_size
        for i, (dim, n_i) in enumerate(zip(agents.disturbance_dims, game.action_sizes)):
            if dim not in (0, n_i):
                raise ValueError(
                    f"agent {i}'s disturbance has {dim} outputs but its action size is "
                    f"{n_i}; give it an exosystem with `D` of shape ({n_i}, q)."
                )
        pad = m - agents.D.shape[1]
        if pad:
            xp = jnp if _is_traced((agents.D, agents.K)) else np
            padded = (
                xp.pad(agents.D, ((0, 0), (0, pad), (0, 0))),
                xp.pad(agents.K, ((0, 0), (0, 0), (0, pad))),
            )
            padded = tuple(to_device(a) for a in padded)
            agents = eqx.tree_at(lambda a: (a.D, a.K), agents, padded)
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

    @property
    def partial_information(self) -> bool:
        """Whether the loop has a communication graph (agents keep estimates)."""
        return self.graph is not None

    # Static per-agent structure, from the orders (numpy, built at trace time).

    def _order_structure(self):
        orders = np.asarray(self.agents.orders)
        r = self.agents.max_order
        k = np.arange(r)
        pred_mask = k[None, :] < orders[:, None]
        sigma_mask = (k[None, :] >= 1) & (k[None, :] < orders[:, None])
        top = (k[None, :] == (orders[:, None] - 1)).astype(float)
        chain = np.zeros((len(orders), r, r))
        for i, ri in enumerate(orders):
            for j in range(ri - 1):
                chain[i, j, j + 1] = 1.0
        return pred_mask, sigma_mask, top, chain

    def own_block_mask(self) -> np.ndarray:
        """`(N, n)` boolean: entry `(i, j)` is in agent `i`'s own block."""
        game = self.game
        mask = np.zeros((game.num_agents, game.num_actions), dtype=bool)
        for i, (o, s) in enumerate(zip(game.offsets, game.action_sizes)):
            mask[i, o : o + s] = True
        return mask

    def predictions(self, state: LoopState) -> Float[Array, "agents m"]:
        """$\\gamma_i = x_i + \\sum_k c_k v_i^k$."""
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

    def vector_field(self, t, state: LoopState, args=None) -> LoopState:
        """The right-hand side of the closed loop, $\\dot y = f(y)$ (autonomous: $w$ is
        part of the state)."""
        del t, args
        game, agents = self.game, self.agents
        pred_mask, sigma_mask, top_sel, chain_matrix = self._order_structure()
        z = self._chain_states(state)
        c = self._full_coefficients()
        # sigma_i = v^1 + c_1 v^2 + ... + c_{r-2} v^{r-1}: coefficient of z_k is c_{k-1}.
        c_shifted = jnp.concatenate([jnp.zeros_like(c[:, :1]), c[:, :-1]], axis=1)
        pred = jnp.einsum("nk,nkm->nm", jnp.where(pred_mask, c, 0.0), z)
        sigma = jnp.einsum("nk,nkm->nm", jnp.where(sigma_mask, c_shifted, 0.0), z)
        top = jnp.einsum("nk,nkm->nm", top_sel, z)
        divisor = jnp.sum(c * top_sel, axis=1)

        pred_flat = game.padded_to_flat(pred)
        if self.graph is None:
            stacked = jnp.broadcast_to(pred_flat, (game.num_agents, game.num_actions))
            consensus_own = jnp.zeros_like(pred)
            estimates_dot = None
        else:
            own = self.own_block_mask()
            stacked = jnp.where(own, pred_flat[None, :], state.estimates)
            e = apply_laplacian(self.graph, stacked)
            idx, mask = game.padded_index()
            consensus_own = jnp.where(
                mask, jnp.take_along_axis(e, jnp.asarray(idx), axis=1), 0.0
            )
            estimates_dot = -jnp.where(own, 0.0, e)

        grads = own_gradients(game, stacked)
        feedback = grads + sigma / divisor[:, None] + consensus_own
        # `internal_model` is data (one program for both): without it the observer
        # is frozen and its estimate is not fed back.
        internal_model = jnp.asarray(agents.internal_model)
        zeta = jnp.einsum("nqm,nm->nq", agents.K, top) + state.observer
        estimate = jnp.einsum("nmq,nq->nm", agents.D, zeta)
        u = -feedback - jnp.where(internal_model, estimate, 0.0)
        observer_dot = jnp.where(
            internal_model,
            jnp.einsum("nqp,np->nq", agents.S, zeta)
            + jnp.einsum("nqm,nm->nq", agents.K, feedback),
            0.0,
        )
        d = jnp.einsum("nmq,nq->nm", agents.D, state.exosystem)
        exosystem_dot = jnp.einsum("nqp,np->nq", agents.S, state.exosystem)
        z_dot = jnp.einsum("nkj,njm->nkm", chain_matrix, z) + top_sel[:, :, None] * (
            u + d
        )[:, None, :]
        return LoopState(
            actions=z_dot[:, 0],
            derivatives=z_dot[:, 1:],
            observer=observer_dot,
            estimates=estimates_dot,
            exosystem=exosystem_dot,
        )

    def disturbance(self, state: LoopState) -> Float[Array, "agents m"]:
        """$d_i = D_i w_i$."""
        return jnp.einsum("nmq,nq->nm", self.agents.D, state.exosystem)

    def disturbance_estimate(self, state: LoopState) -> Float[Array, "agents m"]:
        """$\\hat d_i = D_i (K_i v_i^{r-1} + \\xi_i)$ (zero without internal model)."""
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
        estimates are from the real predictions (zero in full information)."""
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
        """
        game, agents = self.game, self.agents
        dtype = jnp.result_type(float)
        n_agents, m, n = game.num_agents, game.max_action_size, game.num_actions
        r, q = agents.max_order, agents.exosystem_size
        shape = game.profile_shape
        if estimates0 is not None and self.graph is None:
            raise ValueError(
                "`estimates0` is for partial information; pass a `graph` or drop it."
            )
        zero_estimate = isinstance(xi0, str)
        if zero_estimate:
            if xi0 != "zero_estimate":
                raise ValueError(
                    f"`xi0` must be None, an array of shape (N, q) or 'zero_estimate', "
                    f"got {xi0!r}."
                )
            xi0 = None
        if w0 is not None and isinstance(w0, (list, tuple)):
            w0 = _per_agent_exosystem_states(w0, agents.exosystem_sizes, q)
        if x0 is not None and not _is_traced(x0):
            x0 = as_profile(game, "x0", x0)
        # Every input is read and checked before any array is built.
        given = {
            "x0": (x0, shape),
            "v0": (v0, (r - 1,) + shape),
            "xi0": (xi0, (n_agents, q)),
            "w0": (w0, (n_agents, q)),
            "estimates0": (estimates0, (n_agents,) + shape),
        }
        values = {name: _read(name, value, want) for name, (value, want) in given.items()}
        # Built in numpy when nothing is traced: each eager `jnp` op is a compile.
        traced = _is_traced(tuple(values.values()))
        xp = jnp if traced else np

        def value(name):
            v = values[name]
            return xp.zeros(given[name][1], dtype) if v is None else xp.asarray(v, dtype)

        actions = game.flat_to_padded(game.to_flat(value("x0")))
        v = game.flat_to_padded(game.to_flat(value("v0")))
        v = xp.moveaxis(v, 0, 1).reshape(n_agents, r - 1, m)
        orders = np.asarray(agents.orders)
        v = xp.where((np.arange(1, r)[None, :] < orders[:, None])[:, :, None], v, 0.0)
        estimates = None
        if self.graph is not None:
            estimates = game.to_flat(value("estimates0")).reshape(n_agents, n)
        observer = value("xi0")
        if zero_estimate:
            # xi(0) = -K v^{r-1}(0): the estimate K v^{r-1} + xi starts at zero.
            traced = traced or _is_traced(agents.K)
            xp = jnp if traced else np
            _, _, top_sel, _ = self._order_structure()
            chain = xp.concatenate([actions[:, None, :], v], axis=1)
            top = xp.einsum("nk,nkm->nm", top_sel, chain)
            observer = -xp.einsum("nqm,nm->nq", xp.asarray(agents.K), top).astype(dtype)
        state = LoopState(
            actions=actions,
            derivatives=v,
            observer=observer,
            estimates=estimates,
            exosystem=value("w0"),
        )
        return state if traced else jax.tree_util.tree_map(to_device, state)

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
