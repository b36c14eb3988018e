"""The objectives of `tune`, one class per loss engine (`_SimulatedMean`,
`_SimulatedWorst`, `_Exact`), each with `step(params, s) -> (value, failed, grads)`
and `validate(params) -> _Check`."""

from typing import NamedTuple, Optional, TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .._analysis.exact import _horizon, CONVERGED, initial_conditions
from .._analysis.worst_case import _unit_map, maximiser_plan
from .._core.custom_types import Array
from .._games.sets import Ball, sample_w
from .._laws.agent import structural_internal_model
from .._laws.gains import agents_from_gains
from .tune_compiled import (
    _element_grads,
    _exact_loss_and_grad,
    _inner_update,
    _loss_and_grad,
    _quadratic_values,
    _simulated_values,
)
from .tune_data import derive_key
from .tune_forward import _forward, forward_loss_and_grad


if TYPE_CHECKING:
    from .tune import _Problem


class _Check(NamedTuple):
    """One validation: the score `tune` ranks iterates by, and what went into it."""

    score: float
    failed: Array
    gap: float = float("nan")  # exact path: largest relative exact-vs-simulated gap
    worst: float = float("nan")  # objective "worst": the inner maximum found
    worst_w0: Optional[Array] = None


def _score(values: np.ndarray, ok: np.ndarray, statistic: str) -> float:
    if not np.any(ok):
        return float("nan")
    good = values[ok]
    return float(np.max(good) if statistic == "max" else np.mean(good))


# --------------------------------------------------------------------------------------
# The objectives: `step(params, s) -> (value, failed, grads)` and
# `validate(params) -> _Check`.


class _SimulatedMean:
    """The mean simulated loss over a training batch, its gradient by forward
    sensitivities or through diffrax in reverse (`_Problem.gradient`)."""

    kind, inner, statistic = "simulated", None, "mean"

    def __init__(self, problem: "_Problem", settings: dict):
        self.p = problem
        self.w_first, self.g_first = problem.batches.first
        self.size = self.w_first.shape[0]
        self.ones = np.ones(self.size, self.w_first.dtype)
        self.gradient = problem.gradient
        self.program = _forward if self.gradient == "forward" else _loss_and_grad

    def _loss_and_grad(self, params, w0s, weights, g):
        p = self.p
        if self.gradient == "forward":
            value, grads = forward_loss_and_grad(
                params, p.agents, p.game, w0s, weights, g, p.forward_options
            )
        else:
            value, grads = _loss_and_grad(
                params, p.agents, p.game, w0s, weights, g, p.loss_fn, p.options
            )
        return value, grads

    def step(self, params, s):
        w0s, g = self.p.batches(s)
        (value, (_, _, failed)), grads = self._loss_and_grad(params, w0s, self.ones, g)
        return value, failed, grads

    def validate(self, params) -> _Check:
        w_val, size = self.p.w_val, self.size
        total, count, failed = 0.0, 0.0, 0
        for lo in range(0, w_val.shape[0], size):
            chunk = w_val[lo : lo + size]
            weights = np.zeros(size, chunk.dtype)
            weights[: chunk.shape[0]] = 1.0
            pad = np.broadcast_to(chunk[:1], (size - chunk.shape[0],) + chunk.shape[1:])
            (_, (t, c, f)), _ = self._loss_and_grad(
                params, np.concatenate([chunk, pad]), weights, self.p.g_val
            )
            total, count, failed = total + float(t), count + float(c), failed + int(f)
        mean = total / count if count > 0 else float("nan")
        return _Check(float(mean), np.asarray(failed))


class _SimulatedWorst:
    """Min-max by simulation: candidates climb the loss by projected ascent, the gains
    descend at the worst candidate."""

    kind, inner, statistic = "simulated", "projected_ascent", "max"
    gradient = "reverse"
    program = _element_grads

    def __init__(self, problem: "_Problem", settings: dict):
        p = self.p = problem
        self.num_starts = settings["num_starts"]
        self.inner_steps = settings["inner_steps"]
        self.optimizer = settings["inner_optimizer"]
        self.live_key = tuple(map(tuple, p.live.tolist()))  # hashable: static
        to_w, project, to_u = _unit_map(p.W, p.live)
        self.to_w = jax.vmap(to_w)
        # The centre and random boundary points (vertices of a Box), where the maximum
        # of a convex loss lies.
        draws = sample_w(p.W, p.key, self.num_starts - 1, p.shape, p.live, salt=(2,))
        u = jax.vmap(to_u)(draws)
        if isinstance(p.W, Ball):
            norms = jnp.sqrt(jnp.sum(u**2, axis=(1, 2), keepdims=True))
            u = u / jnp.where(norms > 0, norms, 1.0)
        else:
            u = jnp.where(u >= 0, 1.0, -1.0)
        u = jnp.concatenate([jnp.zeros((1,) + p.shape, u.dtype), u])
        self.u = jax.vmap(project)(u)
        self.state = jax.vmap(self.optimizer.init)(self.u)
        _, g = p.batches(0)
        for _ in range(settings["inner_warmup"]):
            self._climb(p.params0, g)

    def _climb(self, params, g):
        """One ascent step of the candidates: their losses and gradients before it."""
        (values, ok), (g_params, g_w) = self._evaluate(params, self.to_w(self.u), g)
        self.u, self.state = _inner_update(
            self.u, self.state, values, g_w, self.p.W, self.live_key, self.optimizer
        )
        return values, ok, g_params

    def _evaluate(self, params, w0s, g):
        p = self.p
        return _element_grads(params, p.agents, p.game, w0s, g, p.loss_fn, p.options)

    def step(self, params, s):
        _, g = self.p.batches(s)
        for _ in range(self.inner_steps):
            values, ok, g_params = self._climb(params, g)
        ok_np = np.asarray(ok)
        j = int(np.argmax(np.where(ok_np, np.asarray(values), -np.inf)))
        value = values[j] if ok_np.any() else jnp.asarray(jnp.nan, values.dtype)
        grads = jax.tree_util.tree_map(lambda x: x[j], g_params)
        return value, jnp.sum(~ok), grads

    def validate(self, params) -> _Check:
        w_val, size = self.p.w_val, self.num_starts
        values, oks = [], []
        candidates = self.to_w(self.u)
        for lo in range(0, w_val.shape[0], size):
            chunk = w_val[lo : lo + size]
            pad = jnp.broadcast_to(chunk[:1], (size - chunk.shape[0],) + chunk.shape[1:])
            (v, ok), _ = self._evaluate(
                params, jnp.concatenate([chunk, pad]), self.p.g_val
            )
            values.append(np.asarray(v)[: chunk.shape[0]])
            oks.append(np.asarray(ok)[: chunk.shape[0]])
        (v_c, ok_c), _ = self._evaluate(params, candidates, self.p.g_val)
        v_c, ok_c = np.asarray(v_c), np.asarray(ok_c)
        values, oks = np.concatenate(values), np.concatenate(oks)
        j = int(np.argmax(np.where(ok_c, v_c, -np.inf)))
        return _Check(
            score=_score(np.concatenate([values, v_c]), np.concatenate([oks, ok_c]), "max"),
            failed=jnp.asarray(int(np.sum(~oks))),
            worst=float(v_c[j]) if ok_c[j] else float("nan"),
            worst_w0=candidates[j],
        )


class _Exact:
    """The exact loss of a quadratic game (no simulation in the gradient); the
    validation simulates."""

    kind = "exact"
    gradient = "exact"
    program = _exact_loss_and_grad

    def __init__(self, problem: "_Problem", settings: dict):
        p = self.p = problem
        self.objective = settings["objective"]
        self.statistic = "max" if self.objective == "worst" else "mean"
        initial = settings["initial"]  # an `InitialConditions`
        self.initial = initial_conditions(
            p.game, p.agents, p.graphs is not None, initial.x, initial.v, initial.xi,
            initial.estimates,
        )
        self.horizon = _horizon(settings["options"]["t1"])
        self.itse = jnp.asarray(settings["loss"] == "itse")
        self.W = p.W if self.objective != "mean" else None
        self.plan = None
        self.inner = None
        if self.objective == "worst":
            self.plan = maximiser_plan(p.W, p.live, settings["max_enumeration"])
            self.inner = self.plan.kind
        self.w_first = p.batches.first[0]

    def _call(self, params, w0s, g, s):
        p = self.p
        return _exact_loss_and_grad(
            params,
            structural_internal_model(p.agents),
            p.game,
            g,
            self.initial,
            self.horizon,
            self.itse,
            self.objective,
            self.W,
            w0s,
            self.plan,
            # The random starts of a vertex search (unused otherwise: no key then, so
            # that `tuning_loss_and_grad` shares this compilation).
            derive_key(p.key, (0, s)) if self.objective == "worst" else None,
        )

    def step(self, params, s):
        w0s, g = self.p.batches(s)
        (value, (quad, _)), grads = self._call(params, w0s, g, s)
        return value, (quad.status != CONVERGED).astype(jnp.int32), grads

    def validate(self, params) -> _Check:
        p = self.p
        (value, (quad, w_star)), _ = self._call(params, self.w_first, p.g_val, 0)
        exact = _quadratic_values(quad, p.w_val)
        # One more point than the held-out ones: the maximiser for "worst" (else a
        # repeat, left out), so that every objective shares one compiled simulation.
        worst = self.objective == "worst"
        extra = w_star if worst else p.w_val[0]
        points = jnp.concatenate([p.w_val, extra[None]])
        exact = jnp.concatenate([exact, value[None] if worst else exact[:1]])
        values, ok = _simulated_values(
            agents_from_gains(params, p.agents),
            p.game,
            points,
            p.g_val,
            p.loss_fn,
            p.options,
        )
        values, ok, exact = np.asarray(values), np.asarray(ok), np.asarray(exact)
        if not worst:
            values, ok, exact = values[:-1], ok[:-1], exact[:-1]
        both = ok & np.isfinite(exact)
        scale = np.maximum(np.abs(values), np.abs(exact))
        rel = np.abs(values - exact) / np.where(scale > 0, scale, 1.0)
        gap = float(np.max(rel[both])) if np.any(both) else float("nan")
        n_val = p.w_val.shape[0]
        return _Check(
            score=_score(values, ok, self.statistic),
            failed=jnp.asarray(int(np.sum(~ok[:n_val]))),
            gap=gap,
            worst=float(value) if self.objective == "worst" else float("nan"),
            worst_w0=w_star if self.objective == "worst" else None,
        )


_ENGINES = {
    ("simulated", False): _SimulatedMean,
    ("simulated", True): _SimulatedWorst,
    ("exact", False): _Exact,
    ("exact", True): _Exact,
}
