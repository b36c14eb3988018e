"""The simulated tuning loss and its gradient by forward sensitivities.

With $P$ tunable parameters $\\theta$ (the `GainParameters`), the sensitivities
$S = \\partial y / \\partial \\theta$ of the closed loop's state obey

$$\\dot S = \\frac{\\partial f}{\\partial y} S + \\frac{\\partial f}{\\partial \\theta},
\\qquad S(0) = \\frac{\\partial y(0)}{\\partial \\theta},$$

integrated with the state in one `diffrax.diffeqsolve` (the error control covers
both). The right-hand side is `jax.jvp` of `ClosedLoop.vector_field` along the $P$
directions at once (`jax.vmap`), and $\\partial f / \\partial \\theta$ comes from the
derivative of the gains in $\\theta$ (`agents_from_gains`), so nothing is written by
hand. At the save times the program keeps $e = \\|x - x^*\\|^2$ and its $P$
derivatives; the loss (a trapezoid sum on those times, `nejax._losses`) and its
gradient follow by the chain rule.

This is the gradient of the loss of the *continuous* closed loop, integrated to the
solver's tolerance, where the reverse mode through diffrax
(`RecursiveCheckpointAdjoint`) gives the exact gradient of the *discretised* solve; the
two agree to the tolerance. Its program holds one solve of an ODE of size
$(1 + P)\\,d$ instead of the adjoint of a solve: `benchmarks/session.py` measures the
compile and step times of both (see `nejax._tune`'s docstring for the rule that
chooses).
"""

from typing import Any, Optional

import diffrax
import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp

from ._agent import Agents
from ._closed_loop import ClosedLoop, state_scale, stop_conditions
from ._gains import traced_agents_from_gains
from ._game import Game
from ._losses import LOSSES
from ._program import program
from ._progress import announce_compilation
from ._solution import outcome_code


class _Saved(eqx.Module):
    """What the built-in losses read of a `Solution`: the save times and the NE
    error."""

    ts: Any
    ne_error: Any


def _safe_sqrt(e2):
    """$\\sqrt{e^2}$ with derivative 0 at 0 (the NE error at $x = x^*$)."""
    positive = e2 > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, e2, 1.0)), 0.0)


def _trajectory(theta, unravel_params, template: Agents, game: Game, graph, w0, opts):
    """`(loss, dloss/dtheta, ok)` of one closed loop from `w0` (on `graph`)."""
    diff_template, rest = eqx.partition(template, eqx.is_inexact_array)

    def agents_of(theta):
        agents = traced_agents_from_gains(unravel_params(theta), template)
        return eqx.filter(agents, eqx.is_inexact_array)

    def loop_of(diff):
        return ClosedLoop(game, eqx.combine(diff, rest), graph)

    basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
    A0 = agents_of(theta)
    dA = jax.vmap(lambda e: jax.jvp(agents_of, (theta,), (e,))[1])(basis)

    def initial(diff):
        loop = loop_of(diff)
        state = loop.initial_state(
            opts["x0"], v0=opts["v0"], estimates0=opts["estimates0"], w0=w0
        )
        if opts["zero_estimate"]:
            xi0 = loop.observer_error(eqx.tree_at(lambda s: s.exosystem, state, jnp.zeros_like(state.exosystem)))
        else:
            xi0 = opts["xi0"]
        if xi0 is not None:
            state = eqx.tree_at(lambda s: s.observer, state, jnp.asarray(xi0, state.observer.dtype))
        return ravel_pytree(state)[0]

    y0 = initial(A0)
    S0 = jax.vmap(lambda d: jax.jvp(initial, (A0,), (d,))[1])(dA)
    _, unravel = ravel_pytree(loop_of(A0).initial_state(opts["x0"], w0=w0))

    def flat_field(y, diff):
        return ravel_pytree(loop_of(diff).vector_field(0.0, unravel(y)))[0]

    def field(t, z, args):
        y, S = z
        dy = flat_field(y, A0)
        dS = jax.vmap(lambda s, d: jax.jvp(flat_field, (y, A0), (s, d))[1])(S, dA)
        return dy, dS

    x_star = game.to_flat(opts["x_star"])

    def error(y):
        x = game.padded_to_flat(unravel(y).actions)
        return jnp.sum((x - x_star) ** 2)

    def save(t, z, args):
        y, S = z
        e2, de2 = jax.vmap(lambda s: jax.jvp(error, (y,), (s,)))(S)
        return e2[0], de2

    t1 = opts["t1"]
    ts = t1 * jnp.linspace(0.0, 1.0, opts["num_saves"], dtype=y0.dtype)
    event = None
    if opts["divergence_bound"] is not None:
        bound = opts["divergence_bound"] * (
            state_scale(unravel(y0)) + jnp.max(jnp.abs(x_star))
        )
        left, beyond = stop_conditions(game, bound)
        event = diffrax.Event(
            (
                lambda t, z, a, **kw: left(unravel(z[0])),
                lambda t, z, a, **kw: beyond(unravel(z[0])),
            )
        )
    controller = diffrax.PIDController(rtol=opts["rtol"], atol=opts["atol"])
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        opts["solver"],
        0.0,
        t1,
        opts["dt0"],
        (y0, S0),
        saveat=diffrax.SaveAt(ts=ts, fn=save),
        stepsize_controller=controller,
        max_steps=opts["max_steps"],
        throw=False,
        event=event,
    )
    e2, de2 = sol.ys  # (T,), (T, P)
    ne = _safe_sqrt(e2)
    dne = jnp.where(e2[:, None] > 0, de2 / (2.0 * jnp.where(ne > 0, ne, 1.0))[:, None], 0.0)
    loss_fn = opts["loss_fn"]

    def loss(ne):
        return loss_fn(_Saved(ts=sol.ts, ne_error=ne))

    value = loss(ne)
    grad = jax.vmap(lambda d: jax.jvp(loss, (ne,), (d,))[1])(dne.T)
    outcome = outcome_code(sol.result, sol.event_mask if event is not None else None)
    ok = (outcome == 0) & jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
    return value, grad, ok


@program("nejax.tune.forward")
def forward_loss_and_grad(params, agents, game, w0s, weights, graph_batch, opts):
    """`((mean, (weighted sum, weighted count, number failed)), gradient)`: the
    weighted mean simulated loss over the successful elements of the batch `w0s`
    (averaged over `graph_batch`) and its gradient in the `GainParameters` `params`,
    as a dict of its arrays (`observer`, `prediction`). `opts` holds `simulate`'s
    options, `loss_fn` (a built-in loss) and `zero_estimate`."""
    announce_compilation("the simulated loss and its gradient (forward sensitivities)")
    theta, unravel_params = ravel_pytree(params)

    def one(w0, graph):
        return _trajectory(theta, unravel_params, agents, game, graph, w0, opts)

    if graph_batch is None:
        values, grads, ok = jax.vmap(lambda w: one(w, None))(w0s)
        values, grads, ok = values[None], grads[None], ok[None]
    else:
        values, grads, ok = jax.vmap(lambda g: jax.vmap(lambda w: one(w, g))(w0s))(
            graph_batch
        )
    weights = jnp.broadcast_to(weights, values.shape)
    use = ok & (weights > 0)
    w = jnp.where(use, weights, 0.0)
    total = jnp.sum(jnp.where(use, w * values, 0.0))
    count = jnp.sum(w)
    failed = jnp.sum((weights > 0) & ~ok)
    mean = jnp.where(count > 0, total / jnp.maximum(count, 1.0), jnp.nan)
    g = jnp.sum(jnp.where(use[..., None], w[..., None] * grads, 0.0), axis=(0, 1))
    g = jnp.where(count > 0, g / jnp.maximum(count, 1.0), jnp.nan)
    grads = unravel_params(g)
    return (mean, (total, count, failed)), dict(
        observer=grads.observer, prediction=grads.prediction
    )


def forward_applies(loss_fn, adjoint_given: bool) -> Optional[str]:
    """`None` when forward sensitivities can serve this loss, else why not."""
    if adjoint_given:
        return "an `adjoint` was given"
    if loss_fn not in LOSSES.values():
        return "the loss is a callable on the `Solution`"
    return None
