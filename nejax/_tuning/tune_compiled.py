"""The compiled loss-and-gradient functions of `tune` (simulated and exact), and the
public `tuning_loss_and_grad` built on them. Each traced function counts its traces
(`eqx.debug.assert_max_traces`), so that `tune` can check that one run compiles once."""

from collections.abc import Callable
from typing import Optional, Union

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._analysis.exact import (
    _expectation,
    _horizon,
    _value,
    CONVERGED,
    EXACT_LOSSES,
    initial_conditions,
    quadratic_loss,
    QuadraticLoss,
    require_quadratic,
)
from .._analysis.worst_case import (
    _combined,
    _unit_map,
    ascent_update,
    quadratic_maximiser,
)
from .._core import validate as check
from .._core.custom_types import Array, ArrayLike
from .._core.program import program
from .._core.progress import announce_compilation
from .._games.game import equilibrium_or_given, Game
from .._games.graph import Graph
from .._games.quadratic import is_quadratic
from .._laws.agent import Agents, structural_internal_model
from .._laws.gains import agents_from_gains, broadcast_law, GainParameters
from .._loop.losses import loss_function
from .._loop.simulate import simulate
from .._loop.solution import Solution
from .tune_data import _draw_graphs


# --------------------------------------------------------------------------------------
# The compiled functions.


def _simulated_loss(agents, game, w0, graph, loss_fn, options):
    """`(loss, ok)` of one simulation from `w0` on `graph`."""
    # `xi0="zero_estimate"` is xi(0) = -K v^{r-1}(0) for these agents' K.
    sol = simulate(game, agents, graph=graph, w0=w0, throw=False, **options)
    value = jnp.asarray(loss_fn(sol))
    return value, sol.succeeded & jnp.isfinite(value)


def _over_graphs(agents, game, w0, graph_batch, loss_fn, options):
    """`(mean loss over the graphs, all succeeded)` from one `w0`."""
    if graph_batch is None:
        return _simulated_loss(agents, game, w0, None, loss_fn, options)
    values, ok = jax.vmap(
        lambda g: _simulated_loss(agents, game, w0, g, loss_fn, options)
    )(graph_batch)
    return jnp.mean(values), jnp.all(ok)


def _batch_loss(agents, game, w0s, weights, graph_batch, loss_fn, options):
    """The weighted mean loss over the successful elements of a batch, and
    `(weighted sum, weighted count, number failed)` of the real (weight > 0) ones."""

    def one(w0, graph):
        value, ok = _simulated_loss(agents, game, w0, graph, loss_fn, options)
        return jnp.where(ok, value, 0.0), ok

    if graph_batch is None:
        values, ok = jax.vmap(lambda w: one(w, None))(w0s)
        values, ok = values[None], ok[None]
    else:
        values, ok = jax.vmap(lambda g: jax.vmap(lambda w: one(w, g))(w0s))(graph_batch)
    weights = jnp.broadcast_to(weights, values.shape)
    total = jnp.sum(jnp.where(ok, weights * values, 0.0))
    count = jnp.sum(jnp.where(ok, weights, 0.0))
    failed = jnp.sum((weights > 0) & ~ok)
    mean = jnp.where(count > 0, total / jnp.maximum(count, 1.0), jnp.nan)
    return mean, (total, count, failed)


def _objective(params, agents, game, w0s, weights, graph_batch, loss_fn, options):
    return _batch_loss(
        agents_from_gains(params, agents),
        game,
        w0s,
        weights,
        graph_batch,
        loss_fn,
        options,
    )


# A program, so that calls with the same game, agents structure, batch shape and
# options share one compilation (validation chunks, repeated `tune` runs, tests).
# Validation goes through it too: a wasted backward pass is far cheaper than a compile.
@program("nejax.tune.reverse")
def _loss_and_grad(params, agents, game, w0s, weights, graph_batch, loss_fn, options):
    """The reverse-mode counterpart of `nejax._tuning.tune_forward.forward_loss_and_grad`
    (through diffrax with `options["adjoint"]`), for any loss."""
    announce_compilation("the simulated loss and its gradient through the closed loop")
    return eqx.filter_value_and_grad(_objective, has_aux=True)(
        params, agents, game, w0s, weights, graph_batch, loss_fn, options
    )


@program("nejax.tune.element_gradients")
def _element_grads(params, agents, game, w0s, graph_batch, loss_fn, options):
    """Per element of `w0s`: `((loss, ok), (gradient in params, gradient in w0))`,
    the loss NaN where the solve failed (one reverse pass gives both gradients)."""
    announce_compilation(
        "the simulated loss and its gradients in the gains and in w(0)"
    )

    def one(params, w0):
        value, ok = _over_graphs(
            agents_from_gains(params, agents), game, w0, graph_batch, loss_fn, options
        )
        return jnp.where(ok, value, jnp.nan), ok

    grad = jax.value_and_grad(one, argnums=(0, 1), has_aux=True)
    return jax.vmap(grad, in_axes=(None, 0))(params, w0s)


@program("nejax.tune.inner_update")
def _inner_update(u, state, values, grads_w, W, live, optimizer):
    """The ascent step of the candidates, in the unit coordinates of `W`."""
    to_w, project, _ = _unit_map(W, np.asarray(live))
    grads_u = jax.vmap(lambda ui, gi: jax.vjp(to_w, ui)[1](gi)[0])(u, grads_w)
    return ascent_update(u, state, values, grads_u, project, optimizer)


@program("nejax.tune.simulated_values")
def _simulated_values(agents, game, w0s, graph_batch, loss_fn, options):
    """`(loss, ok)` per element of `w0s`, by simulation, no gradient (validation of
    the exact path)."""
    announce_compilation("the held-out simulation (validation)")
    return jax.vmap(
        lambda w: _over_graphs(agents, game, w, graph_batch, loss_fn, options)
    )(w0s)


def _exact_quad(agents, game, graph_batch, initial, horizon, itse) -> QuadraticLoss:
    """The exact loss, averaged over a batch of graphs (leading axis) if any."""

    def one(graph):
        return quadratic_loss(game, agents, graph, loss=itse, t1=horizon, **initial)

    if graph_batch is None:
        return one(None)
    return _combined(jax.vmap(one)(graph_batch))


@program("nejax.tune.exact")
def _exact_loss_and_grad(
    params, agents, game, graph_batch, initial, horizon, itse, objective, W, w0s,
    plan, key,
):
    """The exact objective and its gradient in `params`; the auxiliary output is
    `(quadratic loss, maximiser)` (the maximiser is zero unless `objective` is
    `"worst"`)."""
    announce_compilation(
        "the exact loss and its gradient (a Lyapunov solve, no simulation)"
    )

    def value(params):
        quad = _exact_quad(
            agents_from_gains(params, agents), game, graph_batch, initial, horizon, itse
        )
        w_star = jnp.zeros_like(quad.m)
        if objective == "mean":
            v = jnp.mean(jax.vmap(lambda w: _value(quad, w))(w0s))
        elif objective == "expected":
            v = _expectation(quad, W)
        else:  # Danskin: the gradient of the max is the gradient at the maximiser.
            w_star, _ = quadratic_maximiser(jax.lax.stop_gradient(quad), W, plan, key)
            w_star = jax.lax.stop_gradient(w_star)
            v = _value(quad, w_star)
        return v, (quad, w_star)

    return eqx.filter_value_and_grad(value, has_aux=True)(params)


@program("nejax.tune.quadratic_values")
def _quadratic_values(quad: QuadraticLoss, w0s: Array) -> Array:
    return jax.vmap(lambda w: _value(quad, w))(w0s)


def tuning_loss_and_grad(
    params: GainParameters,
    game: Game,
    agents: Agents,
    w0s: ArrayLike,
    *,
    t1: float,
    graphs: Optional[Graph] = None,
    loss: Union[str, Callable[[Solution], Array]] = "ise",
    method: str = "simulated",
    x0: Optional[ArrayLike] = None,
    v0: Optional[ArrayLike] = None,
    xi0: Union[None, str, ArrayLike] = None,
    estimates0: Optional[ArrayLike] = None,
    num_saves: int = 201,
    solver: Optional[diffrax.AbstractSolver] = None,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    dt0: Optional[float] = None,
    max_steps: int = 20_000,
    adjoint: Optional[diffrax.AbstractAdjoint] = None,
    x_star: Optional[ArrayLike] = None,
    divergence_bound: Optional[float] = None,
    gradient: str = "auto",
) -> tuple[tuple[Array, Array], GainParameters]:
    """The batch loss `tune(objective="mean")` minimises and its gradient in `params`.

    **Arguments:**

    - `params`, `agents`: the `GainParameters` and the template agents.
    - `game`: the game.
    - `w0s`: disturbance states of shape `(B, N, q)`.
    - `method`: `"simulated"` (default): the mean simulated loss, through diffrax;
      `"exact"`: the mean exact loss at the same `w0s` (a quadratic game and `loss`
      `"ise"` or `"itse"`), as `tune` uses for quadratic games.
    - `t1`, `graphs`, `loss`, `gradient` and the solver options: as in `tune`
      (`graphs` a `Graph` or a `Graph.stack` batch).

    **Returns:** `((mean loss over the successful elements, number of failed
    elements), gradient)`. It is the compiled function `tune` runs at each step, so a
    call with `tune`'s structure and options reuses that compilation.
    """
    method = check.choice("method", method, ("simulated", "exact"))
    n_a = game.num_agents
    agents = broadcast_law(agents, n_a)
    w0s = jnp.asarray(w0s, jnp.result_type(float))
    options = _options(
        t1, x0, v0, xi0, estimates0, num_saves, solver, rtol, atol, dt0, max_steps,
        adjoint, x_star, divergence_bound,
    )
    if method == "exact":
        _loss_kind(game, agents, loss, "mean", "exact")
        graph_batch = _draw_graphs(graphs, None, n_a)
        initial = initial_conditions(
            game, agents, graphs is not None, x0, v0, xi0, estimates0
        )
        (value, (quad, _)), grads = _exact_loss_and_grad(
            params, structural_internal_model(agents), game, graph_batch, initial,
            _horizon(t1),
            jnp.asarray(loss == "itse"), "mean", None, w0s, None, None,
        )
        return (value, (quad.status != CONVERGED).astype(jnp.int32)), grads
    graph_batch = _draw_graphs(graphs, None, n_a)
    options["x_star"] = equilibrium_or_given(game, x_star, jnp.result_type(float))
    loss_fn = loss_function(loss)
    gradient = check.choice("gradient", gradient, ("auto", "forward", "reverse"))
    size = sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(params))
    weights = np.ones(w0s.shape[0], w0s.dtype)
    if gradient_method(gradient, loss_fn, adjoint is not None, size) == "forward":
        from .tune_forward import forward_loss_and_grad

        (value, (_, _, failed)), grads = forward_loss_and_grad(
            params, agents, game, w0s, weights, graph_batch,
            forward_options(options, loss_fn),
        )
    else:
        (value, (_, _, failed)), grads = _loss_and_grad(
            params, agents, game, w0s, weights, graph_batch, loss_fn, options
        )
    return (value, failed), grads


def _options(
    t1,
    x0,
    v0,
    xi0,
    estimates0,
    num_saves,
    solver,
    rtol,
    atol,
    dt0,
    max_steps,
    adjoint,
    x_star,
    divergence_bound,
):
    """`simulate`'s keywords, checked and normalised: values (times, tolerances,
    initial conditions, the bound) as arrays, so that another value reuses the
    compiled programs; sizes, solver and adjoint as they are (structure)."""
    dtype = jnp.result_type(float)
    if isinstance(xi0, str) and xi0 != "zero_estimate":
        raise ValueError(
            f"`xi0` must be None, an array of shape (N, q) or 'zero_estimate', got {xi0!r}."
        )
    rtol, atol = check.tolerances(rtol, atol)

    def array(name, x):
        if x is None or isinstance(x, str) or check.is_traced(x):
            return x
        return check.to_device(check.finite_array(name, x), dtype)

    def value(x):
        return None if x is None else check.to_device(x, dtype)

    return dict(
        t1=value(check.positive("t1", t1)),
        x0=array("x0", x0),
        v0=array("v0", v0),
        xi0=array("xi0", xi0),
        estimates0=array("estimates0", estimates0),
        num_saves=check.integer("num_saves", num_saves, minimum=2),
        solver=check.solver(solver) or diffrax.Tsit5(),
        rtol=value(rtol),
        atol=value(atol),
        dt0=value(check.optional_positive("dt0", dt0)),
        max_steps=check.integer("max_steps", max_steps, minimum=1),
        adjoint=check.adjoint(adjoint) or diffrax.RecursiveCheckpointAdjoint(),
        x_star=array("x_star", x_star),
        divergence_bound=value(check.optional_positive("divergence_bound", divergence_bound)),
    )


def forward_options(options: dict, loss_fn) -> dict:
    """`_options` for `nejax._tuning.tune_forward.forward_loss_and_grad` (no adjoint; the
    loss and the zero-estimate start spelled out)."""
    out = {k: v for k, v in options.items() if k != "adjoint"}
    zero = isinstance(out["xi0"], str)
    out.update(loss_fn=loss_fn, zero_estimate=zero, xi0=None if zero else out["xi0"])
    return out


FORWARD_MAX_PARAMETERS = 64
"""`tune` differentiates by forward sensitivities up to this many parameters."""


def gradient_method(requested: str, loss_fn, adjoint_given: bool, num_parameters: int) -> str:
    """`"forward"` or `"reverse"` for the simulated loss (see `tune`'s `gradient`)."""
    from .tune_forward import forward_applies

    why_not = forward_applies(loss_fn, adjoint_given)
    if requested == "forward":
        if why_not is not None:
            raise ValueError(
                f"`gradient='forward'` needs a built-in loss ('ise', 'itse', 'itae', "
                f"'terminal') and no `adjoint`, but {why_not}; use `gradient='reverse'` "
                "or 'auto'."
            )
        return "forward"
    if requested == "reverse":
        return "reverse"
    if why_not is None and num_parameters <= FORWARD_MAX_PARAMETERS:
        return "forward"
    return "reverse"


def _loss_kind(game, agents, loss, objective: str, method: str) -> str:
    """`"exact"` or `"simulated"`, or a `ValueError` saying what is possible instead.
    The quadratic check evaluates the game's gradients (a small compile), after every
    structural check."""
    exact_loss = isinstance(loss, str) and loss in EXACT_LOSSES
    if not isinstance(agents, Agents):
        # The exact tuner differentiates the paper's law's loss in its gains.
        if method == "exact" or objective == "expected":
            what = "`tune(method='exact')`" if method == "exact" else "`objective='expected'`"
            raise ValueError(
                f"{what} differentiates the exact loss of the paper's law "
                f"(`nejax.Agents`) in its gains, not of `{type(agents).__name__}`; use "
                "`method='simulated'` with `objective='mean'` or `'worst'` (an affine "
                "law's exact loss itself is `nejax.exact_loss`)."
            )
        return "simulated"
    agents = agents.broadcast(game.num_agents)
    rejected = agents.internal_model or not any(agents.disturbance_dims)
    if method == "simulated":
        if objective == "expected":
            raise ValueError(
                "`objective='expected'` is the exact expectation over `W` (quadratic "
                "games, `loss` 'ise' or 'itse'), not available with "
                "`method='simulated'`; use `objective='mean'`, the sampled mean (an "
                "unbiased estimate of the expectation)."
            )
        return "simulated"
    why = None
    if not exact_loss:
        why = (
            f"`loss` {loss!r} has no exact quadratic form (only 'ise' and 'itse' do; "
            "'itse' is the exact time-weighted loss)"
        )
    elif not rejected:
        why = (
            "the agents have no internal model, so the disturbance is not rejected and "
            "the exact loss is infinite"
        )
    if why is None:
        if method == "exact":
            require_quadratic(game, "`tune(method='exact')`")
            return "exact"
        if is_quadratic(game):
            return "exact"
        why = "the game is not quadratic (its pseudo-gradient is not affine)"
    if method == "exact" or objective == "expected":
        what = "`method='exact'`" if method == "exact" else "`objective='expected'`"
        raise ValueError(
            f"{what} needs the exact loss, but {why}. Use `method='simulated'` with "
            "`objective='mean'` or `'worst'` (by projected ascent), or an exact loss "
            "('ise' or 'itse') on a quadratic game with an internal model."
        )
    return "simulated"
