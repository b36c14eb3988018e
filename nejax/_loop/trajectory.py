"""One Monte-Carlo problem and what trajectory `idx` of it is: its graph, game,
equilibrium and closed loop, and the per-trajectory outputs read off a state. Shared by
the integration strategies (`nejax._ensembles.strategies`) and the perturbed runs
(`nejax._loop.perturbed`)."""

from typing import Any, Optional

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._core.custom_types import Array
from .._games.game import Game
from .._games.graph import algebraic_connectivity, Graph
from .._laws.agent import Agents
from .closed_loop import ClosedLoop, LoopState


# The problem as one pytree: arrays are traced, everything else is static.


class Problem(eqx.Module):
    """Everything one chunk's computation depends on. Trajectory `i` runs on graph
    `i % G` (stacked graphs) or a random graph drawn from `fold_in(graph_key, i)`,
    and with game parameters `param_batch[i % P]` (when given) and their Nash
    equilibrium `x_stars[i % P]`."""

    game: Game
    agents: Agents
    graph: Optional[Graph]
    graph_mode: str = eqx.field(static=True)  # none | fixed | stacked | random | schedule | failures
    edge_probability: Array
    graph_key: Optional[Array]
    param_batch: Any  # None, or the game's params with a leading axis P
    template: LoopState  # the initial state with w(0) = 0
    x_stars: Array  # (P, n), flat; P = 1 without a parameter batch
    ts: Array
    tol: Array
    method: str = eqx.field(static=True)
    solver: diffrax.AbstractSolver
    rtol: Array
    atol: Array
    max_steps: int = eqx.field(static=True)
    num_devices: int = eqx.field(static=True)
    divergence_bound: Optional[Array]
    check_domain: bool = eqx.field(static=True, default=True)
    # Noise and disturbance-model mismatch (`nejax._loop.perturbed.Perturbation`), or None.
    perturbation: Any = None
    # The fixed step of the ODE path (`diffrax.ConstantStepSize`), or None: adaptive.
    dt: Optional[Array] = None
    # Link failures: the switches per link a history holds.
    failure_capacity: int = eqx.field(static=True, default=0)
    # Sampled or event-triggered communication (`nejax._loop.communication`), or None.
    communication: Any = None
    message_capacity: int = eqx.field(static=True, default=0)
    event_triggered: bool = eqx.field(static=True, default=False)

    @property
    def varying(self) -> bool:
        """Whether the closed loop differs between trajectories (graphs or params)."""
        return (
            self.graph_mode in ("stacked", "random", "failures")
            or self.param_batch is not None
        )



def graph_for(problem: Problem, idx) -> Optional[Graph]:
    """Trajectory `idx`'s graph, inside the trace."""
    mode = problem.graph_mode
    if mode == "none":
        return None
    if mode in ("fixed", "schedule"):
        return problem.graph
    if mode == "failures":
        key = jax.random.fold_in(problem.graph_key, idx)
        return problem.graph.history(key, problem.ts[-1], problem.failure_capacity)
    if mode == "stacked":
        count = problem.graph.adjacency.shape[0]
        return jax.tree_util.tree_map(lambda a: a[idx % count], problem.graph)
    key = jax.random.fold_in(problem.graph_key[:2], idx)
    return Graph.random(
        problem.game.num_agents, key=key, edge_probability=problem.edge_probability
    )


def game_for(problem: Problem, idx) -> Game:
    """Trajectory `idx`'s game (its parameters), inside the trace."""
    if problem.param_batch is None:
        return problem.game
    count = problem.x_stars.shape[0]
    params = jax.tree_util.tree_map(lambda a: a[idx % count], problem.param_batch)
    return eqx.tree_at(lambda g: g.params, problem.game, params)


def x_star_for(problem: Problem, idx) -> Array:
    """Trajectory `idx`'s Nash equilibrium (flat)."""
    return problem.x_stars[idx % problem.x_stars.shape[0]]


def loop_for(problem: Problem, idx) -> ClosedLoop:
    return ClosedLoop(game_for(problem, idx), problem.agents, graph_for(problem, idx))


def _lambda2(problem: Problem, loop: ClosedLoop) -> Array:
    if loop.graph is None:
        return jnp.asarray(jnp.nan, problem.ts.dtype)
    return algebraic_connectivity(loop.graph)


def _with_w(template: LoopState, w: Array) -> LoopState:
    return eqx.tree_at(lambda s: s.exosystem, template, w)


def _ne_error(loop: ClosedLoop, y: LoopState, x_star: Array) -> Array:
    x = loop.game.padded_to_flat(y.actions)
    return jnp.linalg.norm(x - x_star)


def _final_actions(loop: ClosedLoop, y: LoopState) -> Array:
    return loop.game.to_profile(loop.game.padded_to_flat(y.actions))


def _consensus_vector(loop: ClosedLoop, y: LoopState) -> Array:
    """The vector whose norm is `ClosedLoop.consensus_error` (linear in the state)."""
    if y.estimates is None:
        return jnp.zeros((1,), y.actions.dtype)
    pred = loop.game.padded_to_flat(loop.predictions(y))
    return (loop.stacked_predictions(y) - pred[None, :]).reshape(-1)
