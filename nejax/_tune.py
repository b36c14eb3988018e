"""`tune`: observer and prediction gains by gradient descent through the simulator.

The gains are tuned in an *admissible* parameterisation: every value of the
unconstrained parameters gives agents whose observer matrix $S_i - K_i D_i$ is
Hurwitz and whose prediction polynomial $c_{r-1}s^{r-1} + \\dots + c_1 s + 1$ is
Hurwitz with $c_{r-1} > 0$, so no optimiser step can leave the set where the paper's
convergence argument holds and nothing is clipped after the fact.

Gradients flow through `diffrax.diffeqsolve` with the adjoint given to `tune`
(default `diffrax.RecursiveCheckpointAdjoint()`, the exact gradient of the
discretised solve). `benchmarks/tune_adjoint.py` measures one value-and-gradient on
the order-2 sensor network in partial information (8 disturbances, horizon 20, 101
saves, Tsit5, rtol = atol = 1e-8; 2-core CPU shared with other jobs, so compile times
are inflated): `RecursiveCheckpointAdjoint` 0.12 s per call, 3.8 MB of XLA temporary
memory, 44 s to compile; `BacksolveAdjoint` 0.56 s, 1.2 MB, 53 s; the two gradients
agree to a relative 1.3e-8. Backsolve integrates the adjoint ODE backwards (about 4.5
times the time here) and its memory does not grow with the number of steps, while
checkpointing stores states; at nejax's sizes memory is no constraint, so the default
is the faster, exact one. Pass `adjoint=diffrax.BacksolveAdjoint()` for very long
horizons or large batches.
"""

from collections.abc import Callable
import inspect
import time
from typing import Any, Optional, Union
import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _validate as check
from ._agent import Agents
from ._closed_loop import ClosedLoop
from ._custom_types import Array, ArrayLike, Float, Int
from ._disturbance import Exosystem, observer_gain
from ._game import equilibrium_or_given, Game
from ._graph import Graph, is_connected
from ._progress import announce_compilation, progress_bar, Stopwatch
from ._simulate import simulate
from ._solution import Solution


# --------------------------------------------------------------------------------------
# The admissible parameterisation.


class GainParameters(eqx.Module):
    """Unconstrained parameters of the agents' tunable gains.

    - `observer`: shape `(N, q)`, or `None` when the observer is not tuned. Agent
      `i`'s observer poles, the spectrum of $S_i - K_i D_i$, are
      $p_{ik} = -\\epsilon - \\mathrm{softplus}(\\theta_{ik})$, $k < q_i$ (real and
      strictly stable), and $K_i$ is placed on them by
      `nejax.disturbance.observer_gain`.
    - `prediction`: shape `(N, r_max - 1)`, or `None`. Agent `i` of order $r_i \\geq 2$
      has prediction polynomial $\\prod_{k < r_i - 1}(1 + \\tau_{ik} s)$ with time
      constants $\\tau_{ik} = \\epsilon + \\mathrm{softplus}(\\beta_{ik})$: Hurwitz, constant
      term 1 and $c_{r-1} = \\prod_k \\tau_{ik} > 0$. For order 2 this is
      $b_i = \\epsilon + \\mathrm{softplus}(\\beta_i)$.
    - `margin`: $\\epsilon > 0$ (static).

    Entries beyond an agent's $q_i$ or $r_i - 1$ are unused (zero gradient). Build one
    from agents with `gain_parameters` and map it back with `agents_from_gains`.
    """

    observer: Optional[Float[Array, "agents q"]]
    prediction: Optional[Float[Array, "agents order_minus_one"]]
    margin: float = eqx.field(static=True)


def _softplus_inverse(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, float)
    return np.where(y > 30.0, y, np.log(np.expm1(np.minimum(y, 30.0))))


def _real_spectrum(monic: np.ndarray, roots: np.ndarray) -> bool:
    """Whether the monic polynomial with these computed roots has real roots only.

    Repeated real roots come back from `eigvals`/`roots` as complex clusters, so
    compare the polynomial with the one of the roots' real parts instead of testing
    the imaginary parts.
    """
    rebuilt = np.poly(roots.real)
    scale = np.maximum(1.0, np.abs(monic))
    return bool(np.all(np.abs(rebuilt - np.real(monic)) <= 1e-7 * scale))


def gain_parameters(
    agents: Agents,
    num_agents: Optional[int] = None,
    *,
    observer: bool = True,
    prediction: bool = True,
    margin: float = 1e-3,
) -> GainParameters:
    """The `GainParameters` that reproduce the gains of `agents`.

    **Arguments:**

    - `agents`: the starting agents (concrete arrays).
    - `num_agents`: broadcast shared `agents` to this many agents first, so that every
      agent gets its own gains (default: `agents.num_agents`).
    - `observer`, `prediction`: which gains to parameterise (`False` keeps them fixed).
    - `margin`: $\\epsilon$; every pole stays left of $-\\epsilon$ and every prediction
      time constant above $\\epsilon$.

    **Returns:** a `GainParameters`.

    The observer poles are the eigenvalues of $S_i - K_i D_i$, which must be real: the
    parameterisation covers real observer spectra only (start from
    `Agents(observer_poles=[...])` with real poles). With a single-output exosystem, or
    a gain built from `observer_poles`, `agents_from_gains` gives back exactly the
    starting $K_i$; a multi-output $K_i$ given directly is replaced by the
    pole-placement gain with the same spectrum.
    """
    if not isinstance(agents, Agents):
        raise ValueError(
            f"`agents` must be a `nejax.Agents`, got {type(agents).__name__}."
        )
    margin = float(margin)
    if not margin > 0:
        raise ValueError(f"`margin` must be positive, got {margin}.")
    if num_agents is not None:
        agents = agents.broadcast(int(num_agents))
    n_a = agents.num_agents
    obs = None
    if observer and agents.internal_model and agents.exosystem_size > 0:
        obs = np.zeros((n_a, agents.exosystem_size))
        for i in range(n_a):
            exo = agents.exosystem(i)
            if exo is None:
                continue
            q, n = agents.exosystem_sizes[i], agents.disturbance_dims[i]
            A = np.asarray(exo.S) - np.asarray(agents.K[i, :q, :n]) @ np.asarray(exo.D)
            poles = np.linalg.eigvals(A)
            if not _real_spectrum(np.poly(A), poles):
                raise ValueError(
                    f"agent {i}: the observer poles sigma(S - K D) = {poles} are complex; "
                    "`tune` parameterises real observer poles. Start from "
                    "`Agents(observer_poles=[...])` with real poles."
                )
            depth = -poles.real - margin
            if np.any(depth <= 0):
                raise ValueError(
                    f"agent {i}: the observer poles {poles.real} must lie left of "
                    f"-`margin` = {-margin}; choose faster starting poles or a smaller "
                    "`margin`."
                )
            obs[i, :q] = _softplus_inverse(np.sort(depth))
        obs = jnp.asarray(obs)
    pred = None
    if prediction and agents.max_order >= 2:
        pred = np.zeros((n_a, agents.max_order - 1))
        for i, r in enumerate(agents.orders):
            if r < 2:
                continue
            c = np.asarray(agents.coefficients[i, : r - 1])
            poly = np.concatenate([c[::-1], [1.0]])
            roots = np.roots(poly)
            if not _real_spectrum(poly / poly[0], roots):
                raise ValueError(
                    f"agent {i}: the prediction polynomial with coefficients {c} has "
                    f"complex roots {roots}; `tune` parameterises products of real "
                    "stable factors (1 + tau s). Start from real-rooted coefficients, "
                    "e.g. the default (s + 1)^(r - 1)."
                )
            tau = np.sort(-1.0 / roots.real) - margin
            if np.any(tau <= 0):
                raise ValueError(
                    f"agent {i}: the prediction time constants {tau + margin} must "
                    f"exceed `margin` = {margin}; use a smaller `margin`."
                )
            pred[i, : r - 1] = _softplus_inverse(tau)
        pred = jnp.asarray(pred)
    if obs is None and pred is None:
        raise ValueError(
            "`agents` have no tunable gains: tuning needs an internal model with a "
            "`disturbance` (observer gains) or agents of order >= 2 (prediction gains)."
        )
    return GainParameters(observer=obs, prediction=pred, margin=margin)


def observer_poles(params: GainParameters) -> Float[Array, "agents q"]:
    """The observer poles $-\\epsilon - \\mathrm{softplus}(\\theta)$ (padded entries unused)."""
    return -params.margin - jax.nn.softplus(params.observer)


def _groups(keys) -> dict:
    out: dict = {}
    for i, k in enumerate(keys):
        out.setdefault(k, []).append(i)
    return out


def agents_from_gains(params: GainParameters, agents: Agents) -> Agents:
    """`agents` with the gains of `params` (differentiable in `params`).

    **Arguments:**

    - `params`: a `GainParameters`, e.g. from `gain_parameters(agents, N)`.
    - `agents`: the template agents, with one entry per agent (shared agents are
      broadcast to the parameters' number of agents).

    **Returns:** the `Agents` with tuned `K` and `coefficients`; every value of
    `params` gives a Hurwitz $S_i - K_i D_i$ and a Hurwitz prediction polynomial.
    Agents with the same exosystem size (or order) are placed together under one
    `vmap`.
    """
    leaves = [x for x in (params.observer, params.prediction) if x is not None]
    if not leaves:
        raise ValueError("`params` holds no gains (both fields are None).")
    return _agents_from_gains(params, agents.broadcast(leaves[0].shape[0]))


@eqx.filter_jit
def _agents_from_gains(params: GainParameters, agents: Agents) -> Agents:
    n_a = agents.num_agents
    dtype = agents.K.dtype
    K, coefficients = agents.K, agents.coefficients
    if params.observer is not None:
        if params.observer.shape != (n_a, agents.exosystem_size):
            raise ValueError(
                f"`params.observer` has shape {params.observer.shape}, but the agents "
                f"need {(n_a, agents.exosystem_size)}; build it with `gain_parameters`."
            )
        poles = observer_poles(params)
        keys = [
            (q, n) if q > 0 else None
            for q, n in zip(agents.exosystem_sizes, agents.disturbance_dims)
        ]
        for key, idx in _groups(keys).items():
            if key is None:
                continue
            q, n = key
            idx = np.asarray(idx)

            def place(S, D, p):
                return observer_gain(Exosystem(S, D), p)

            gains = jax.vmap(place)(
                agents.S[idx, :q, :q], agents.D[idx, :n, :q], poles[idx, :q]
            ).astype(dtype)
            K = K.at[idx, :q, :n].set(gains)
    if params.prediction is not None:
        if params.prediction.shape != (n_a, agents.max_order - 1):
            raise ValueError(
                f"`params.prediction` has shape {params.prediction.shape}, but the "
                f"agents need {(n_a, agents.max_order - 1)}; build it with "
                "`gain_parameters`."
            )
        tau = params.margin + jax.nn.softplus(params.prediction)
        for r, idx in _groups(agents.orders).items():
            if r < 2:
                continue
            idx = np.asarray(idx)
            # prod_k (1 + tau_k s): coefficients of s^1..s^(r-1), built by convolution.
            poly = jnp.ones((len(idx), 1), dtype)
            for k in range(r - 1):
                t = tau[idx, k][:, None]
                poly = jnp.concatenate([poly, jnp.zeros_like(poly[:, :1])], axis=1) + (
                    jnp.concatenate([jnp.zeros_like(poly[:, :1]), poly], axis=1) * t
                )
            coefficients = coefficients.at[idx, : r - 1].set(poly[:, 1:].astype(dtype))
    return eqx.tree_at(lambda a: (a.K, a.coefficients), agents, (K, coefficients))


# --------------------------------------------------------------------------------------
# Losses on one solution.


def _trapezoid(ts: Array, values: Array) -> Array:
    return 0.5 * jnp.sum((values[1:] + values[:-1]) * jnp.diff(ts))


def integral_squared_error(solution: Solution) -> Array:
    """ISE: $\\int_{t_0}^{t_1} \\|x(t) - x^*\\|^2 dt$ (trapezoid on the save times)."""
    return _trapezoid(solution.ts, solution.ne_error**2)


def integral_time_absolute_error(solution: Solution) -> Array:
    """ITAE: $\\int_{t_0}^{t_1} (t - t_0) \\|x(t) - x^*\\| dt$ (trapezoid on the save times)."""
    t = solution.ts - solution.ts[0]
    return _trapezoid(solution.ts, t * solution.ne_error)


def terminal_error(solution: Solution) -> Array:
    """$\\|x(t_1) - x^*\\|^2$."""
    return solution.ne_error[-1] ** 2


LOSSES = {
    "ise": integral_squared_error,
    "itae": integral_time_absolute_error,
    "terminal": terminal_error,
}


def _loss_function(loss) -> Callable[[Solution], Array]:
    if callable(loss):
        return loss
    if isinstance(loss, str) and loss in LOSSES:
        return LOSSES[loss]
    raise ValueError(
        f"`loss` must be one of {sorted(LOSSES)} or a callable `loss(solution) -> "
        f"scalar`, got {loss!r}."
    )


# --------------------------------------------------------------------------------------
# Batches of w(0) and graphs.


def _draw(source, key, size: Optional[int], name: str, shape: tuple) -> Array:
    """A `(B, N, q)` batch from an array, a `.sample(key, n[, shape])` object (e.g.
    `nejax.Box`) or a callable `key -> array`."""
    if callable(getattr(source, "sample", None)):
        if size is None:
            raise ValueError(f"`{name}` is a sampler: pass `batch_size`.")
        try:
            takes_shape = len(inspect.signature(source.sample).parameters) >= 3
        except (TypeError, ValueError):
            takes_shape = False
        # `nejax.Box` / `nejax.Ball` take the sample shape; other sets may not.
        out = (
            source.sample(key, size, shape) if takes_shape else source.sample(key, size)
        )
    elif callable(source):
        out = source(key)
    else:
        out = source
    out = jnp.asarray(out, jnp.result_type(float))
    if out.ndim != 3 or out.shape[1:] != shape or out.shape[0] < 1:
        raise ValueError(
            f"`{name}` must give disturbance states w(0) of shape (B, N, q) = "
            f"(B, {shape[0]}, {shape[1]}), got {out.shape}."
        )
    return out


def _is_sampler(source) -> bool:
    return callable(getattr(source, "sample", None)) or callable(source)


def _as_batch(graph: Graph) -> Graph:
    """One graph as a batch of one (works under a trace, unlike `Graph.stack`)."""
    return jax.tree_util.tree_map(lambda x: x[None], graph)


def _draw_graphs(graphs, key, n_agents: int) -> Optional[Graph]:
    """A stacked batch of graphs (leading axis), or `None` for full information."""
    if graphs is None:
        return None
    if not isinstance(graphs, Graph) and callable(graphs):
        graphs = graphs(key)
    if not isinstance(graphs, Graph):
        raise ValueError(
            "`graphs` must be None, a `nejax.Graph` (one graph or a `Graph.stack` "
            f"batch) or a callable `key -> Graph`, got {type(graphs).__name__}."
        )
    if graphs.num_nodes != n_agents:
        raise ValueError(
            f"`graphs` have {graphs.num_nodes} nodes but the game has {n_agents} agents."
        )
    if graphs.adjacency.ndim == 2:
        graphs = _as_batch(graphs)
    if not isinstance(graphs.adjacency, jax.core.Tracer):
        for k, a in enumerate(np.asarray(graphs.adjacency)):
            if not is_connected(Graph(a)):
                raise ValueError(
                    f"`graphs`: graph {k} is disconnected; partial information needs "
                    "connected graphs."
                )
    return graphs


# --------------------------------------------------------------------------------------
# The tuner.


class TuneResult(eqx.Module):
    """What `tune` returns.

    - `agents`: the tuned agents (one entry per agent).
    - `parameters`: their `GainParameters`.
    - `initial_agents`, `initial_parameters`: the starting point.
    - `loss_history`: the training loss at each step (before that step's update),
      shape `(steps,)`.
    - `failures`: how many batch elements failed to solve at each step (they are
      left out of that step's mean), shape `(steps,)`.
    - `skipped`: steps whose gradient was not finite, so the update was not applied.
    - `validation_before`, `validation_after`: the loss on the held-out w(0) with the
      starting gains and with the returned ones; `improvement` is $1 - $ after /
      before.
    - `best_step`: the step whose gains are returned (0: the starting gains), the
      one with the lowest held-out loss among `validation_steps`;
      `validation_history`: the held-out loss at each of `validation_steps`.
    - `validation_failures_before`, `validation_failures_after`: failed held-out solves.
    - `wall_time`: seconds spent in the optimisation loop (compilation included).
    """

    agents: Agents
    parameters: GainParameters
    initial_agents: Agents
    initial_parameters: GainParameters
    loss_history: Float[Array, " steps"]
    failures: Int[Array, " steps"]
    skipped: Array
    validation_before: Float[Array, ""]
    validation_after: Float[Array, ""]
    validation_failures_before: Int[Array, ""]
    validation_failures_after: Int[Array, ""]
    best_step: int = eqx.field(static=True)
    validation_steps: np.ndarray
    validation_history: np.ndarray
    wall_time: float = eqx.field(static=True)

    @property
    def improvement(self) -> Array:
        """$1 - $ `validation_after / validation_before`: the fraction by which the
        held-out loss fell (negative if it rose)."""
        return 1.0 - self.validation_after / self.validation_before


def tune(
    game: Game,
    agents: Agents,
    W: Any,
    *,
    steps: int,
    key: Array,
    t1: float,
    graphs: Union[None, Graph, Callable[[Array], Graph]] = None,
    loss: Union[str, Callable[[Solution], Array]] = "ise",
    optimizer: Optional[optax.GradientTransformation] = None,
    batch_size: Optional[int] = 16,
    resample: bool = True,
    validation: Any = None,
    validation_size: int = 64,
    validate_every: Optional[int] = None,
    tune_observer: bool = True,
    tune_prediction: bool = True,
    margin: float = 1e-3,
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
    progress: bool = True,
) -> TuneResult:
    """Tune the observer gains $K_i$ and prediction gains by gradient descent through
    the simulator.

    Each step simulates the closed loop from a batch of disturbance states
    $w(0) \\in \\mathcal W$ (and every graph of `graphs`), averages `loss` over the
    batch, differentiates through the diffrax solve and applies one `optimizer`
    update to the `GainParameters` (an admissible parameterisation: every iterate
    keeps $S_i - K_i D_i$ and the prediction polynomials Hurwitz). The step is
    compiled once.

    **Arguments:**

    - `game`, `agents`: the game and the starting agents; shared `agents` are
      broadcast so that each agent gets its own gains.
    - `W`: the training disturbances: an array of $w(0)$ of shape `(B, N, q)` (fixed
      every step), a callable `key -> (B, N, q)`, or a set with a
      `.sample(key, n, shape)` method (`nejax.Box`, `nejax.Ball`; `.sample(key, n)`
      also works) drawing `batch_size` per step; samplers are redrawn each step
      unless `resample=False`.
    - `steps`: the number of optimiser steps.
    - `key`: a PRNG key for the samplers.
    - `t1`: the horizon; the loop runs on $[0, t_1]$.
    - `graphs`: `None` (full information), a `Graph`, a `Graph.stack` batch (the loss
      averages over every graph and every $w(0)$) or a callable `key -> Graph` batch
      (redrawn like `W`).
    - `loss`: `"ise"` ($\\int \\|x - x^*\\|^2 dt$), `"itae"`
      ($\\int t \\|x - x^*\\| dt$), `"terminal"` ($\\|x(t_1) - x^*\\|^2$) or a callable
      on one `Solution` returning a scalar.
    - `optimizer`: any `optax.GradientTransformation` (default `optax.adam(1e-2)`).
    - `batch_size`: how many $w(0)$ a `.sample` object draws per step (default 16).
    - `resample`: draw a fresh batch every step (samplers only).
    - `validation`: held-out $w(0)$: an array `(V, N, q)` or a sampler; default
      `validation_size` draws from `W` with a key disjoint from the training keys
      (required when `W` is an array). Graph samplers are redrawn for it likewise.
    - `validate_every`: the held-out loss is measured before the first step, every
      `validate_every` steps and after the last (default `max(1, steps // 5)`, about
      20 % more work than training alone); `tune` returns the iterate with the lowest
      held-out loss among those, and warns when the loss rose after it.
    - `tune_observer`, `tune_prediction`: which gains to tune.
    - `margin`: the admissibility margin $\\epsilon$ of `GainParameters`.
    - `x0`, `v0`, `xi0`, `estimates0`, `num_saves`, `solver`, `rtol`, `atol`, `dt0`,
      `max_steps`, `adjoint`, `x_star`, `divergence_bound`: passed to `simulate` (the
      solve uses `throw=False`: failed batch elements are counted in `failures` and left out of
      the mean). `xi0="zero_estimate"` starts each observer at
      $\\xi_i(0) = -K_i v_i^{r-1}(0)$ for the current $K_i$ (a zero initial disturbance
      estimate, as the scenarios do), so the start does not change with the gains.
      `divergence_bound` is off by default: its early-stop events make the compiled
      gradient about 20 % slower to build, and a diverging or domain-leaving element
      is caught anyway (its loss is not finite, so it counts as a failure).
      For a cost that is NaN outside its domain (the OSNR game) pass a small `dt0`:
      diffrax's initial-step guess otherwise probes a point far outside the domain,
      and although that trial step is discarded, its NaN reaches the gradient through
      a zero cotangent (0 * NaN).
    - `progress`: show a progress bar.

    **Returns:** a `TuneResult` holding the best validated iterate.
    """
    ClosedLoop(game, agents)  # checks the types and sizes of game and agents
    steps = check.integer("steps", steps, minimum=0)
    check.prng_key("key", key)
    if optimizer is None:
        optimizer = optax.adam(1e-2)
    if not isinstance(optimizer, optax.GradientTransformation):
        raise TypeError(
            "`optimizer` must be an `optax.GradientTransformation` (e.g. "
            f"`optax.adam(1e-2)`), got {type(optimizer).__name__}."
        )
    if batch_size is not None:
        batch_size = check.integer("batch_size", batch_size, minimum=1)
    resample = check.boolean("resample", resample)
    validation_size = check.integer("validation_size", validation_size, minimum=1)
    if validate_every is None:
        validate_every = max(1, steps // 5)
    validate_every = check.integer("validate_every", validate_every, minimum=1)
    tune_observer = check.boolean("tune_observer", tune_observer)
    tune_prediction = check.boolean("tune_prediction", tune_prediction)
    margin = check.positive("margin", margin)
    progress = check.boolean("progress", progress)
    loss_fn = _loss_function(loss)
    if validation is None and not _is_sampler(W):
        raise ValueError(
            "`W` is a fixed array of w(0), so pass held-out disturbances as "
            "`validation=` (an array of shape (V, N, q) or a sampler)."
        )
    options = _options(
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
    )
    start = time.perf_counter()
    # The bar exists from here, so that its clock includes the Nash equilibrium, the
    # first validation and the compilation.
    bar = progress_bar(total=steps, desc="tune", enabled=progress, mininterval=2.0)
    watch = Stopwatch(
        "nejax.tune",
        "the loss and its gradient through the closed loop",
        enabled=progress,
        write=bar.write,
    )
    try:
        with watch:
            n_a = game.num_agents
            agents = agents.broadcast(n_a)
            params0 = gain_parameters(
                agents, observer=tune_observer, prediction=tune_prediction, margin=margin
            )
            initial_agents = agents_from_gains(params0, agents)
            shape = (n_a, agents.exosystem_size)
            options["x_star"] = equilibrium_or_given(game, options["x_star"], jnp.result_type(float))
            key_train, key_val = jax.random.split(key)

            def loss_and_grad(params, w0s, weights, graph_batch):
                return _loss_and_grad(
                    params, agents, game, w0s, weights, graph_batch, loss_fn, options
                )

            @eqx.filter_jit
            @eqx.debug.assert_max_traces(max_traces=1)
            def update(params, opt_state, value, grads):
                leaves = jax.tree_util.tree_leaves(grads)
                finite = jnp.isfinite(value) & jnp.all(
                    jnp.stack([jnp.all(jnp.isfinite(g)) for g in leaves])
                )
                grads = jax.tree_util.tree_map(lambda g: jnp.where(finite, g, 0.0), grads)
                updates, new_state = optimizer.update(grads, opt_state, params)
                new_params = eqx.apply_updates(params, updates)
                keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
                new_params = jax.tree_util.tree_map(keep, new_params, params)
                new_state = jax.tree_util.tree_map(keep, new_state, opt_state)
                return new_params, new_state, ~finite

            fresh_w = resample and _is_sampler(W)
            fresh_g = resample and callable(graphs) and not isinstance(graphs, Graph)
            fixed_w = None if fresh_w else _draw(W, key_train, batch_size, "W", shape)
            fixed_g = None if fresh_g else _draw_graphs(graphs, key_train, n_a)

            def training_batch(s):
                k = jax.random.fold_in(key_train, s)
                w0s = _draw(W, k, batch_size, "W", shape) if fresh_w else fixed_w
                g = _draw_graphs(graphs, jax.random.fold_in(k, 1), n_a) if fresh_g else fixed_g
                return w0s, g

            w_first, g_first = training_batch(0)
            size = w_first.shape[0]
            ones = jnp.ones(size, w_first.dtype)
            # Held-out data, drawn once with a key the training draws never use.
            w_val = _draw(
                W if validation is None else validation,
                key_val,
                validation_size,
                "W" if validation is None else "validation",
                shape,
            )
            g_val = _draw_graphs(graphs, jax.random.fold_in(key_val, 1), n_a)
            if g_val is not None and g_val.adjacency.shape != g_first.adjacency.shape:
                raise ValueError(
                    "`graphs` must give batches of the same size every time; got "
                    f"{g_first.adjacency.shape[0]} and {g_val.adjacency.shape[0]} graphs."
                )

            def validate(params):
                total, count, failed = 0.0, 0.0, 0
                for lo in range(0, w_val.shape[0], size):
                    chunk = w_val[lo : lo + size]
                    weights = jnp.zeros(size, chunk.dtype).at[: chunk.shape[0]].set(1.0)
                    pad = jnp.broadcast_to(
                        chunk[:1], (size - chunk.shape[0],) + chunk.shape[1:]
                    )
                    (_, (t, c, f)), _ = loss_and_grad(
                        params, jnp.concatenate([chunk, pad]), weights, g_val
                    )
                    total, count, failed = total + t, count + c, failed + f
                mean = jnp.where(count > 0, total / jnp.maximum(count, 1.0), jnp.nan)
                return mean, jnp.asarray(failed)

            traces = eqx.debug.get_num_traces(_loss_and_grad_traced)
            val_before, val_fail_before = validate(params0)
            params = params0
            opt_state = optimizer.init(params)
            history, failures, skipped = [], [], []
            checked = [(0, float(val_before), params0, val_fail_before)]
            for s in range(steps):
                w0s, g = (w_first, g_first) if s == 0 else training_batch(s)
                (value, (_, _, failed)), grads = loss_and_grad(params, w0s, ones, g)
                params, opt_state, skip = update(params, opt_state, value, grads)
                history.append(value)
                failures.append(failed)
                skipped.append(skip)
                if (s + 1) % validate_every == 0 or s + 1 == steps:
                    val, val_fail = validate(params)
                    checked.append((s + 1, float(val), params, val_fail))
                bar.set_postfix(loss=f"{float(value):.4g}", failed=int(failed), refresh=False)
                bar.update(1)
    finally:
        bar.close()
    wall = time.perf_counter() - start
    # Every call above has the same structure: the simulator compiled at most once.
    assert eqx.debug.get_num_traces(_loss_and_grad_traced) - traces <= 1
    best = min(checked, key=lambda c: c[1] if np.isfinite(c[1]) else np.inf)
    best_step, val_after, best_params, val_fail_after = best
    last_step, last_val = checked[-1][0], checked[-1][1]
    if steps > 0 and not (last_val <= val_after):
        warnings.warn(
            f"tune: the held-out loss rose from {val_after:.5g} (step {best_step}) to "
            f"{last_val:.5g} (step {last_step}); returning the gains of step "
            f"{best_step}. Lower the learning rate, or validate more often "
            "(`validate_every`).",
            stacklevel=2,
        )
    if progress:
        print(
            f"validation loss: {float(val_before):.5g} -> {val_after:.5g} "
            f"({100 * (1 - val_after / float(val_before)):.1f} % lower; step "
            f"{best_step} of {steps})"
        )
    as_array = lambda xs, dtype: jnp.asarray(  # noqa: E731
        np.asarray([np.asarray(x) for x in xs], dtype=dtype).reshape(len(xs))
    )
    return TuneResult(
        agents=agents_from_gains(best_params, agents),
        parameters=best_params,
        initial_agents=initial_agents,
        initial_parameters=params0,
        loss_history=as_array(history, float),
        failures=as_array(failures, np.int64),
        skipped=as_array(skipped, bool),
        validation_before=val_before,
        validation_after=jnp.asarray(val_after),
        validation_failures_before=val_fail_before,
        validation_failures_after=val_fail_after,
        best_step=best_step,
        validation_steps=np.asarray([c[0] for c in checked]),
        validation_history=np.asarray([c[1] for c in checked]),
        wall_time=wall,
    )


def _batch_loss(agents, game, w0s, weights, graph_batch, loss_fn, options):
    """The weighted mean loss over the successful elements of a batch, and
    `(weighted sum, weighted count, number failed)` of the real (weight > 0) ones."""

    options = dict(options)
    xi0 = options.pop("xi0", None)

    def one(w0, graph):
        xi = xi0
        if isinstance(xi0, str):  # "zero_estimate": xi(0) = -K v^{r-1}(0) for these K
            loop = ClosedLoop(game, agents, graph)
            xi = loop.observer_error(
                loop.initial_state(
                    options.get("x0"),
                    v0=options.get("v0"),
                    estimates0=options.get("estimates0"),
                )
            )
        sol = simulate(game, agents, graph=graph, w0=w0, xi0=xi, throw=False, **options)
        value = jnp.asarray(loss_fn(sol))
        ok = sol.succeeded & jnp.isfinite(value)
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


@eqx.debug.assert_max_traces(max_traces=None)  # counts traces; `tune` checks them
def _loss_and_grad_traced(
    params, agents, game, w0s, weights, graph_batch, loss_fn, options
):
    announce_compilation()
    return eqx.filter_value_and_grad(_objective, has_aux=True)(
        params, agents, game, w0s, weights, graph_batch, loss_fn, options
    )


# Module level, so that calls with the same game, agents structure, batch shape and
# options share one compilation (validation chunks, repeated `tune` runs, tests).
# Validation goes through it too: a wasted backward pass is far cheaper than a compile.
_loss_and_grad = eqx.filter_jit(_loss_and_grad_traced)


def tuning_loss_and_grad(
    params: GainParameters,
    game: Game,
    agents: Agents,
    w0s: ArrayLike,
    *,
    t1: float,
    graphs: Optional[Graph] = None,
    loss: Union[str, Callable[[Solution], Array]] = "ise",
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
) -> tuple[tuple[Array, Array], GainParameters]:
    """The batch loss `tune` minimises and its gradient in `params`.

    **Arguments:**

    - `params`, `agents`: the `GainParameters` and the template agents.
    - `game`: the game.
    - `w0s`: disturbance states of shape `(B, N, q)`.
    - `t1`, `graphs`, `loss` and the solver options: as in `tune` (`graphs` a `Graph`
      or a `Graph.stack` batch).

    **Returns:** `((mean loss over the successful elements, number of failed
    elements), gradient)`. It is the compiled function `tune` runs at each step, so a
    call with `tune`'s structure and options reuses that compilation.
    """
    n_a = game.num_agents
    agents = agents.broadcast(n_a)
    graph_batch = _draw_graphs(graphs, None, n_a)
    w0s = jnp.asarray(w0s, jnp.result_type(float))
    x_star = equilibrium_or_given(game, x_star, jnp.result_type(float))
    options = _options(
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
    )
    (value, (_, _, failed)), grads = _loss_and_grad(
        params,
        agents,
        game,
        w0s,
        jnp.ones(w0s.shape[0], w0s.dtype),
        graph_batch,
        _loss_function(loss),
        options,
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
    """`simulate`'s keywords, checked and normalised so that equal settings hash equal
    under jit."""
    dtype = jnp.result_type(float)
    if isinstance(xi0, str) and xi0 != "zero_estimate":
        raise ValueError(
            f"`xi0` must be None, an array of shape (N, q) or 'zero_estimate', got {xi0!r}."
        )
    rtol, atol = check.tolerances(rtol, atol)

    def array(name, x):
        if x is None or isinstance(x, str) or check.is_traced(x):
            return x
        return jnp.asarray(check.finite_array(name, x), dtype)

    return dict(
        t1=check.positive("t1", t1),
        x0=array("x0", x0),
        v0=array("v0", v0),
        xi0=array("xi0", xi0),
        estimates0=array("estimates0", estimates0),
        num_saves=check.integer("num_saves", num_saves, minimum=2),
        solver=check.solver(solver) or diffrax.Tsit5(),
        rtol=rtol,
        atol=atol,
        dt0=check.optional_positive("dt0", dt0),
        max_steps=check.integer("max_steps", max_steps, minimum=1),
        adjoint=check.adjoint(adjoint) or diffrax.RecursiveCheckpointAdjoint(),
        x_star=array("x_star", x_star),
        divergence_bound=check.optional_positive("divergence_bound", divergence_bound),
    )
