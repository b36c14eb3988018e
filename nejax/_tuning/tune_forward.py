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
derivatives; the loss (a trapezoid sum on those times, `nejax._loop.losses`) and its
gradient follow by the chain rule.

This is the gradient of the loss of the *continuous* closed loop, integrated to the
solver's tolerance, where the reverse mode through diffrax
(`RecursiveCheckpointAdjoint`) gives the exact gradient of the *discretised* solve; the
two agree to the tolerance. Its program holds one solve of an ODE of size
$(1 + P)\\,d$ instead of the adjoint of a solve.

The batch of $w(0)$ (times the graphs) is first solved as one system, with one step
size for all and the error norm of the worst trajectory (`batched=True`: the smallest
program); a batch in which some trajectory fails is solved again one trajectory at a
time (`batched=False`), so that only the failed ones are left out.
"""

from typing import Any, Optional

import diffrax
import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core.program import program
from .._core.progress import announce_compilation
from .._laws.gains import traced_agents_from_gains
from .._loop.closed_loop import (
    ClosedLoop,
    diverged,
    left_domain,
    state_scale,
    stop_conditions,
)
from .._loop.losses import LOSSES
from .._loop.solution import outcome_code


class _Saved(eqx.Module):
    """What the built-in losses read of a `Solution`: the save times and the NE
    error."""

    ts: Any
    ne_error: Any


def _safe_sqrt(e2):
    """$\\sqrt{e^2}$ with derivative 0 at 0 (the NE error at $x = x^*$)."""
    positive = e2 > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, e2, 1.0)), 0.0)


class _Sensitivities:
    """The pieces of one batch's sensitivity system (inside the trace)."""

    def __init__(self, params, template, game, opts):
        self.theta, self.unravel_params = ravel_pytree(params)
        self.game, self.opts = game, opts
        diff_template, self.rest = eqx.partition(template, eqx.is_inexact_array)

        def agents_of(theta):
            agents = traced_agents_from_gains(self.unravel_params(theta), template)
            return eqx.filter(agents, eqx.is_inexact_array)

        basis = jnp.eye(self.theta.shape[0], dtype=self.theta.dtype)
        self.A0 = agents_of(self.theta)
        self.dA = jax.vmap(lambda e: jax.jvp(agents_of, (self.theta,), (e,))[1])(basis)
        self.x_star = game.to_flat(opts["x_star"])

    def loop(self, diff, graph) -> ClosedLoop:
        return ClosedLoop(self.game, eqx.combine(diff, self.rest), graph)

    def initial(self, w0, graph):
        """`(y0, S0, unravel)` of one trajectory."""
        opts = self.opts

        def state(diff):
            loop = self.loop(diff, graph)
            s = loop.initial_state(
                opts["x0"], v0=opts["v0"], estimates0=opts["estimates0"], w0=w0
            )
            if opts["zero_estimate"]:
                unobserved = eqx.tree_at(lambda z: z.exosystem, s, jnp.zeros_like(s.exosystem))
                s = eqx.tree_at(lambda z: z.observer, s, loop.observer_error(unobserved))
            elif opts["xi0"] is not None:
                s = eqx.tree_at(lambda z: z.observer, s, jnp.asarray(opts["xi0"], s.observer.dtype))
            return s

        y0, unravel = ravel_pytree(state(self.A0))
        S0 = jax.vmap(lambda d: jax.jvp(lambda a: ravel_pytree(state(a))[0], (self.A0,), (d,))[1])(self.dA)
        return y0, S0, unravel

    def field(self, t, graph, y, S, unravel):
        def flat_field(y, diff):
            return ravel_pytree(self.loop(diff, graph).vector_field(t, unravel(y)))[0]

        dy = flat_field(y, self.A0)
        dS = jax.vmap(lambda s, d: jax.jvp(flat_field, (y, self.A0), (s, d))[1])(S, self.dA)
        return dy, dS

    def error(self, y, S, unravel):
        """$\\|x - x^*\\|^2$ and its derivatives along the sensitivities."""

        def e2(y):
            x = self.game.padded_to_flat(unravel(y).actions)
            return jnp.sum((x - self.x_star) ** 2)

        values, tangents = jax.vmap(lambda s: jax.jvp(e2, (y,), (s,)))(S)
        return values[0], tangents

    def loss(self, ts, e2, de2):
        """The loss and its gradient from the saved errors (time on the first axis)."""
        ne = _safe_sqrt(e2)
        scale = jnp.where(ne > 0, 2.0 * ne, 1.0)
        dne = jnp.where((e2 > 0)[:, None], de2 / scale[:, None], 0.0)
        loss_fn = self.opts["loss_fn"]

        def value(ne):
            return loss_fn(_Saved(ts=ts, ne_error=ne))

        return value(ne), jax.vmap(lambda d: jax.jvp(value, (ne,), (d,))[1])(dne.T)

    def events(self, scale_of, y0_states):
        opts = self.opts
        if opts["divergence_bound"] is None:
            return None, None
        bound = opts["divergence_bound"] * (
            scale_of(y0_states) + jnp.max(jnp.abs(self.x_star))
        )
        return stop_conditions(self.game, bound), bound


def _solve(field, y0, ts, opts, *, event=None, norm=None, save, jump_ts=None):
    options = {} if norm is None else dict(norm=norm)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        opts["solver"],
        0.0,
        opts["t1"],
        opts["dt0"],
        y0,
        saveat=diffrax.SaveAt(ts=ts, fn=save),
        stepsize_controller=diffrax.PIDController(
            rtol=opts["rtol"], atol=opts["atol"], jump_ts=jump_ts, **options
        ),
        max_steps=opts["max_steps"],
        throw=False,
        event=event,
    )


def _axes(graphs):
    """`vmap` axes of `(w0, graph)`: no graph axis in full information."""
    return (0, None if graphs is None else 0)


def _each(sens: _Sensitivities, w0s, graphs, ts):
    """One solve per trajectory (`jax.vmap`): each its own step sizes and status."""

    def one(w0, graph):
        y0, S0, unravel = sens.initial(w0, graph)
        event = None
        conditions, _ = sens.events(lambda y: state_scale(unravel(y)), y0)
        if conditions is not None:
            left, beyond = conditions
            event = diffrax.Event(
                (
                    lambda t, z, a, **kw: left(unravel(z[0])),
                    lambda t, z, a, **kw: beyond(unravel(z[0])),
                )
            )
        sol = _solve(
            lambda t, z, a: sens.field(t, graph, z[0], z[1], unravel),
            (y0, S0), ts, sens.opts, event=event,
            save=lambda t, z, a: sens.error(z[0], z[1], unravel),
            jump_ts=sens.loop(sens.A0, graph).jump_ts,
        )
        value, grad = sens.loss(sol.ts, *sol.ys)
        outcome = outcome_code(sol.result, sol.event_mask if event is not None else None)
        return value, grad, outcome == 0

    return jax.vmap(one, in_axes=_axes(graphs))(w0s, graphs)


def _batch_max_rms(z) -> jax.Array:
    """The error norm of a batch carried in the state: the worst trajectory's RMS."""
    Y, S = z
    squares = jnp.sum(Y**2, axis=1) + jnp.sum(S**2, axis=(1, 2))
    return jnp.sqrt(jnp.max(squares) / (Y.shape[1] * (1 + S.shape[1])))


def _together(sens: _Sensitivities, w0s, graphs, ts):
    """One solve for the whole batch: the smallest program; one failure fails all."""
    axes = _axes(graphs)
    y0, S0 = jax.vmap(lambda w, g: sens.initial(w, g)[:2], in_axes=axes)(w0s, graphs)
    first = None if graphs is None else jax.tree_util.tree_map(lambda a: a[0], graphs)
    unravel = sens.initial(w0s[0], first)[2]
    field_axes = (None if graphs is None else 0, 0, 0)

    def field(t, z, a):
        return jax.vmap(
            lambda g, y, S: sens.field(t, g, y, S, unravel), in_axes=field_axes
        )(graphs, *z)

    def save(t, z, a):
        return jax.vmap(lambda y, S: sens.error(y, S, unravel))(*z)

    event = None
    if sens.opts["divergence_bound"] is not None:
        bounds = sens.opts["divergence_bound"] * (
            jax.vmap(lambda y: state_scale(unravel(y)))(y0) + jnp.max(jnp.abs(sens.x_star))
        )

        def any_left(t, z, a, **kw):
            return jnp.any(jax.vmap(lambda y: left_domain(sens.game, unravel(y)))(z[0]))

        def any_diverged(t, z, a, **kw):
            return jnp.any(jax.vmap(lambda y, b: diverged(unravel(y), b))(z[0], bounds))

        event = diffrax.Event((any_left, any_diverged))
    # A schedule is the same for every trajectory: its switches are the first's.
    jump_ts = sens.loop(sens.A0, first).jump_ts
    sol = _solve(
        field, (y0, S0), ts, sens.opts, event=event, norm=_batch_max_rms, save=save,
        jump_ts=jump_ts,
    )
    e2, de2 = sol.ys  # (T, M), (T, M, P)
    values, grads = jax.vmap(lambda e, d: sens.loss(sol.ts, e, d), in_axes=(1, 1))(e2, de2)
    outcome = outcome_code(sol.result, sol.event_mask if event is not None else None)
    return values, grads, jnp.broadcast_to(outcome == 0, values.shape)


@program("nejax.tune.forward")
def _forward(params, agents, game, w0s, weights, graph_batch, opts, *, batched: bool):
    announce_compilation("the simulated loss and its gradient (forward sensitivities)")
    sens = _Sensitivities(params, agents, game, opts)
    ts = opts["t1"] * jnp.linspace(0.0, 1.0, opts["num_saves"], dtype=sens.theta.dtype)
    B = w0s.shape[0]
    if graph_batch is None:
        G, graphs, w_all = 1, None, w0s
    else:
        G = graph_batch.adjacency.shape[0]
        # Every (graph, w(0)) pair is one trajectory, graph-major.
        graphs = jax.tree_util.tree_map(lambda a: jnp.repeat(a, B, axis=0), graph_batch)
        w_all = jnp.tile(w0s, (G, 1, 1))
    values, grads, ok = (_together if batched else _each)(sens, w_all, graphs, ts)
    values, grads, ok = values.reshape(G, B), grads.reshape(G, B, -1), ok.reshape(G, B)
    weights = jnp.broadcast_to(weights, values.shape)
    use = ok & (weights > 0)
    w = jnp.where(use, weights, 0.0)
    total = jnp.sum(jnp.where(use, w * values, 0.0))
    count = jnp.sum(w)
    failed = jnp.sum((weights > 0) & ~ok)
    mean = jnp.where(count > 0, total / jnp.maximum(count, 1.0), jnp.nan)
    g = jnp.sum(jnp.where(use[..., None], w[..., None] * grads, 0.0), axis=(0, 1))
    g = jnp.where(count > 0, g / jnp.maximum(count, 1.0), jnp.nan)
    return (mean, (total, count, failed)), sens.unravel_params(g)


def forward_loss_and_grad(params, agents, game, w0s, weights, graph_batch, opts):
    """`((mean, (weighted sum, weighted count, number failed)), gradient)`: the
    weighted mean simulated loss over the successful elements of the batch `w0s`
    (averaged over `graph_batch`) and its gradient in the law's parameters `params`
    (the paper's `GainParameters`, or another law's own). `opts` holds `simulate`'s
    options, `loss_fn` (a built-in loss) and `zero_estimate`. The batch is solved as
    one system first, one trajectory at a time when that fails."""
    out = _forward(params, agents, game, w0s, weights, graph_batch, opts, batched=True)
    (_, (_, _, failed)), _ = out
    if not isinstance(failed, jax.core.Tracer) and int(np.asarray(failed)) > 0:
        out = _forward(params, agents, game, w0s, weights, graph_batch, opts, batched=False)
    return out


def forward_applies(loss_fn, adjoint_given: bool) -> Optional[str]:
    """`None` when forward sensitivities can serve this loss, else why not."""
    if adjoint_given:
        return "an `adjoint` was given"
    if loss_fn not in LOSSES.values():
        return "the loss is a callable on the `Solution`"
    return None
