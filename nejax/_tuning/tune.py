"""`tune`: observer and prediction gains by gradient descent on a loss of the NE error,
exact for quadratic games, simulated otherwise, on the mean, the expectation or the
worst case over the disturbance set.

The gains are tuned in an *admissible* parameterisation (`nejax._laws.gains`): every value of the
unconstrained parameters gives agents whose observer matrix $S_i - K_i D_i$ is
Hurwitz and whose prediction polynomial $c_{r-1}s^{r-1} + \\dots + c_1 s + 1$ is
Hurwitz with $c_{r-1} > 0$, so no optimiser step can leave the set where the paper's
convergence argument holds and nothing is clipped after the fact.

`tune` reads as its steps: `_check_arguments` (every structural check, before
anything compiles), `_loss_kind` (exact or simulated), `_Problem` (the agents, the
starting parameters, the keys and the held-out data, drawn by `nejax._tuning.tune_data`),
one objective (`_SimulatedMean`, `_SimulatedWorst` or `_Exact` in
`nejax._tuning.tune_objectives`, each with a `step` and a `validate`, on the compiled
functions of `nejax._tuning.tune_compiled`), `_optimise` (the loop) and `_result`.

**Exact losses.** For a quadratic game with an internal model the ISE and ITSE on
$[0, t_1]$ are exact quadratic forms in $w(0)$ (`nejax.exact_loss`, a Lyapunov solve),
differentiable in the gains: the `"mean"` objective then averages the exact loss over
the sampled $w(0)$, `"expected"` is the exact expectation over the set and `"worst"`
its exact maximum (`nejax._analysis.worst_case.quadratic_maximiser`; the gradient is the
loss's at the maximiser, Danskin). The ITAE and the terminal error have no such form:
they are simulated, as is every validation.

**Simulated losses.** The gradient of a simulated loss comes one of two ways
(`gradient=`, stated in `TuneResult.gradient`):

- `"forward"`: forward sensitivities integrated with the closed loop
  (`nejax._tuning.tune_forward`): one solve of the state and its $P$ derivatives, the
  gradient of the continuous loop to the solver's tolerance. Its program is one
  solve, so it compiles in about the time of a `simulate` (the reverse mode's
  adjoint through diffrax's checkpointed loop traced 3-5 times as long here), and
  with the $P$ of nejax's gains (up to tens) a step costs a few times a simulation.
  `"auto"` takes it for the built-in losses, up to
  `nejax._tuning.tune_compiled.FORWARD_MAX_PARAMETERS` parameters, when no `adjoint` is
  given; `benchmarks/session.py` measures it.
- `"reverse"`: through `diffrax.diffeqsolve` with the adjoint given to `tune`
  (default `diffrax.RecursiveCheckpointAdjoint()`, the exact gradient of the
  discretised solve), for any loss, a callable included. `benchmarks/tune_adjoint.py`
  measures one value-and-gradient on the order-2 sensor network in partial
  information (8 disturbances, horizon 20, 101 saves, Tsit5, rtol = atol = 1e-8; 2-core
  CPU shared with other jobs, so compile times are inflated):
  `RecursiveCheckpointAdjoint` 0.12 s per call, 3.8 MB of XLA temporary memory, 44 s
  to compile; `BacksolveAdjoint` 0.56 s, 1.2 MB, 53 s; the two gradients agree to a
  relative 1.3e-8. Pass `adjoint=diffrax.BacksolveAdjoint()` for very long horizons
  or large batches.

Both agree to the solver's tolerance (`tests/test_programs.py`).
`benchmarks/tune_exact.py` compares the exact and the simulated step
(`benchmarks/RESULTS.md`, "Exact and robust tuning").
"""

from collections.abc import Callable
import functools
import time
import types
from typing import Any, NamedTuple, Optional, Union
import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._analysis.worst_case import (
    _check_shape,
    adaptive_tolerances,
    check_max_enumeration,
    driver_initial,
)
from .._core import validate as check
from .._core.custom_types import Array, ArrayLike, Float, Int
from .._core.options import InitialConditions
from .._core.progress import progress_bar, Stopwatch
from .._games.game import equilibrium_or_given, Game
from .._games.graph import Graph
from .._games.network import GraphSchedule, refuse_time_varying
from .._games.sets import Ball, Box, live_entries
from .._laws.agent import Agents
from .._laws.gains import (
    agents_from_gains,
    broadcast_law,
    GainParameters,
    law_parameters,
)
from .._loop.closed_loop import ClosedLoop
from .._loop.losses import (  # noqa: F401 (re-exported: `nejax._tuning.tune.LOSSES` etc.)
    integral_squared_error,
    integral_time_absolute_error,
    integral_time_squared_error,
    loss_function,
    LOSSES,
    terminal_error,
)
from .._loop.solution import Solution
from .tune_compiled import _loss_kind, _options, forward_options, gradient_method
from .tune_data import _Batches, _draw, _draw_graphs, _is_sampler, refuse_link_failures
from .tune_objectives import _ENGINES


# --------------------------------------------------------------------------------------
# The result.


class TuneResult(eqx.Module):
    """What `tune` returns.

    - `agents`: the tuned agents (one entry per agent).
    - `parameters`: their `GainParameters`.
    - `initial_agents`, `initial_parameters`: the starting point.
    - `objective`: `"mean"`, `"expected"` or `"worst"`; `loss_kind`: `"exact"` (the
      training loss and its gradient came from `nejax.exact_loss`, no simulation) or
      `"simulated"` (through `nejax.simulate`).
    - `loss_history`: the training objective at each step (before that step's
      update), shape `(steps,)`: the batch mean, the exact expectation, or the worst
      case found.
    - `failures`: how many batch elements (simulated: solves; exact: loops that do
      not converge) failed at each step, shape `(steps,)`; failed elements are left
      out of that step's mean.
    - `skipped`: steps whose gradient was not finite, so the update was not applied.
    - `validation_before`, `validation_after`: the held-out validation score, always
      **simulated**, with the starting gains and with the returned ones:
      `validation_statistic` says which, `"mean"` (the mean loss over the held-out
      $w(0)$; objectives `"mean"` and `"expected"`) or `"max"` (objective `"worst"`:
      the largest simulated loss over the held-out $w(0)$ and the worst case found at
      those gains). `improvement` is $1 - $ after / before.
    - `best_step`: the step whose gains are returned (0: the starting gains), the
      one with the lowest validation score among `validation_steps`;
      `validation_history`: the score at each of `validation_steps`.
    - `validation_failures_before`, `validation_failures_after`: failed held-out solves.
    - `exact_gap`: exact path only, at each validation, the largest relative
      difference between the exact loss and the simulated loss over the held-out
      $w(0)$ (and the worst case): the exact path checked against the simulator.
    - `inner`: objective `"worst"` only, how the inner maximum was found:
      `"trust_region"` (Ball) or `"vertex_enumeration"` (small Box), both exact,
      `"vertex_search"` (large Box: best vertex found) or `"projected_ascent"`
      (simulated, an estimate); `inner_exact` says whether it is exact.
    - `worst_w0`, `worst_value`: objective `"worst"` only, the worst case found at
      the returned gains and its loss (exact, or the simulated estimate);
      `worst_history`: the same loss at each of `validation_steps`.
    - `wall_time`: seconds spent in the optimisation loop (compilation included).
    - `gradient`: how the training gradient was computed: `"forward"` (forward
      sensitivities integrated with the closed loop), `"reverse"` (through diffrax,
      with the adjoint given to `tune`) or `"exact"` (the exact loss, no
      simulation); see `tune`'s `gradient`.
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
    objective: str = eqx.field(static=True, default="mean")
    loss_kind: str = eqx.field(static=True, default="simulated")
    validation_statistic: str = eqx.field(static=True, default="mean")
    exact_gap: Optional[np.ndarray] = None
    inner: Optional[str] = eqx.field(static=True, default=None)
    inner_exact: Optional[bool] = eqx.field(static=True, default=None)
    worst_w0: Optional[Array] = None
    worst_value: Optional[Array] = None
    worst_history: Optional[np.ndarray] = None
    gradient: str = eqx.field(static=True, default="reverse")

    @property
    def improvement(self) -> Array:
        """$1 - $ `validation_after / validation_before`: the fraction by which the
        held-out loss fell (negative if it rose)."""
        return 1.0 - self.validation_after / self.validation_before


# --------------------------------------------------------------------------------------
# The tuner.


OBJECTIVES = ("mean", "expected", "worst")
"""`tune`'s objectives: the sampled mean over a training batch, the exact
expectation over the set, and the worst case over the set (min-max)."""

METHODS = ("auto", "exact", "simulated")
"""How `tune` computes the training loss: `"auto"` (exact for a quadratic game and an
exact loss), `"exact"` or `"simulated"`."""

_GAP_WARNING = 1e-2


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
    objective: str = "mean",
    method: str = "auto",
    optimizer: Optional[optax.GradientTransformation] = None,
    batch_size: Optional[int] = 16,
    resample: bool = True,
    validation: Any = None,
    validation_size: int = 64,
    validate_every: Optional[int] = None,
    tune_observer: bool = True,
    tune_prediction: bool = True,
    margin: float = 1e-3,
    max_enumeration: int = 16,
    num_starts: int = 4,
    inner_steps: int = 1,
    inner_warmup: int = 20,
    inner_optimizer: Optional[optax.GradientTransformation] = None,
    initial: Optional[InitialConditions] = None,
    x0: Optional[ArrayLike] = None,
    v0: Optional[ArrayLike] = None,
    xi0: Union[None, str, ArrayLike] = None,
    estimates0: Optional[ArrayLike] = None,
    num_saves: int = 201,
    solver: Optional[diffrax.AbstractSolver] = None,
    stepsize_controller: Optional[diffrax.AbstractStepSizeController] = None,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    dt0: Optional[float] = None,
    max_steps: int = 20_000,
    adjoint: Optional[diffrax.AbstractAdjoint] = None,
    x_star: Optional[ArrayLike] = None,
    divergence_bound: Optional[float] = None,
    gradient: str = "auto",
    progress: bool = True,
) -> TuneResult:
    """Tune the observer gains $K_i$ and prediction gains by gradient descent on a
    loss of the NE error, exact for quadratic games and simulated otherwise.

    Each step evaluates the `objective` and its gradient in the `GainParameters` (an
    admissible parameterisation: every iterate keeps $S_i - K_i D_i$ and the
    prediction polynomials Hurwitz) and applies one `optimizer` update. The step is
    compiled once.

    **The loss.** For a quadratic game and `loss` `"ise"` or `"itse"` the loss on
    $[0, t_1]$ is exact, a quadratic form in $w(0)$ from a Lyapunov solve
    (`nejax.exact_loss`), and its gradient involves no simulation
    (`loss_kind="exact"`). Otherwise (`"itae"` and `"terminal"` have no exact
    quadratic form; so for a quadratic game choose `"itse"`, the time-weighted loss
    that is exact, or accept a simulation) the loop is simulated with diffrax and
    differentiated through the solve (`loss_kind="simulated"`). Whatever the
    training loss, every validation **simulates** held-out $w(0)$ drawn with a key
    the training never uses, so the exact path is checked against the simulator
    each time (`TuneResult.exact_gap`).

    **The objective** over the disturbance set $\\mathcal W$:

    | `objective` | minimised | exact path | simulated path |
    |---|---|---|---|
    | `"mean"` | $\\frac1B \\sum_b \\ell(w_b)$, a batch from `W` | exact $\\ell$ at the samples | as before |
    | `"expected"` | $\\mathbb E_{w \\sim U(\\mathcal W)} \\ell(w)$ | `QuadraticLoss.expectation` | not available: use `"mean"` |
    | `"worst"` | $\\max_{w \\in \\mathcal W} \\ell(w)$ | exact inner maximum | projected ascent (an estimate) |

    For `"worst"` the gradient is that of $\\ell$ at the maximiser (Danskin's
    theorem). On the exact path the maximiser is exact over a `Ball` (the
    trust-region problem) and over a `Box` with at most `max_enumeration` free
    coordinates (vertex enumeration), else the best vertex of a greedy search (see
    `nejax.worst_case`). On the simulated path `num_starts` candidate $w(0)$ (the
    set's centre and uniform draws) climb the loss by projected ascent through the
    simulator (`inner_optimizer`, default `optax.adam(0.1)` in coordinates where
    $\\mathcal W$ is the unit box or ball): `inner_warmup` steps at the starting gains,
    then `inner_steps` steps per tuning step from where the last step left them; the
    gains descend along the gradient at the candidate with the largest loss. The
    candidates start at the set's centre and at random vertices (Box) or boundary
    points (Ball), where the maximum of a convex loss lies. One compiled program gives the
    loss, the gain gradient and the $w(0)$ gradient of every candidate.

    **Arguments:**

    - `game`, `agents`: the game and the starting agents; shared `agents` are
      broadcast so that each agent gets its own gains.
    - `W`: the disturbances $w(0)$: for `"expected"` and `"worst"` a `nejax.Box` or
      `nejax.Ball`; for `"mean"` also an array of shape `(B, N, q)` (fixed every
      step), a callable `key -> (B, N, q)`, or another set with a
      `.sample(key, n, shape)` method, drawing `batch_size` per step; samplers are
      redrawn each step unless `resample=False`.
    - `steps`: the number of optimiser steps.
    - `key`: a PRNG key for the samplers: step `s`'s training batch is drawn from
      `fold_in(fold_in(key, 0), s)` (sample `i` of it from one more `fold_in` by `i`,
      as `montecarlo` draws), the held-out $w(0)$ from `fold_in(key, 1)`, the
      candidates of a simulated worst case from `fold_in(key, 2)`.
    - `t1`: the horizon; the loss is on $[0, t_1]$ (exact or simulated).
    - `graphs`: `None` (full information), a `Graph`, a `Graph.stack` batch (the loss
      averages over every graph) or a callable `key -> Graph` batch (redrawn like
      `W`).
    - `loss`: `"ise"` ($\\int \\|x - x^*\\|^2 dt$), `"itse"`
      ($\\int t \\|x - x^*\\|^2 dt$), `"itae"` ($\\int t \\|x - x^*\\| dt$),
      `"terminal"` ($\\|x(t_1) - x^*\\|^2$) or a callable on one `Solution` returning
      a scalar (`nejax.integral_squared_error` and its siblings).
    - `objective`: `"mean"` (default), `"expected"` or `"worst"` (see above).
    - `method`: `"auto"` (default: exact for a quadratic game with an internal model
      and `loss` `"ise"`/`"itse"`, else simulated), `"exact"` or `"simulated"`.
    - `optimizer`: any `optax.GradientTransformation` (default `optax.adam(1e-2)`).
    - `batch_size`: how many $w(0)$ a sampler draws per step (default 16; objective
      `"mean"`); on the simulated path also the chunk size of the validation.
    - `resample`: draw a fresh batch every step (samplers only).
    - `validation`: held-out $w(0)$: an array `(V, N, q)` or a sampler; default
      `validation_size` draws from `W` with a key disjoint from the training keys
      (required when `W` is an array). Graph samplers are redrawn for it likewise.
    - `validate_every`: the held-out loss is measured before the first step, every
      `validate_every` steps and after the last (default `max(1, steps // 5)`);
      `tune` returns the iterate with the lowest validation score among those, and
      warns when the score rose after it.
    - `tune_observer`, `tune_prediction`: which gains to tune.
    - `margin`: the admissibility margin $\\epsilon$ of `GainParameters`.
    - `max_enumeration`: objective `"worst"`, exact path over a `Box`: the largest
      number of free coordinates whose $2^k$ vertices are enumerated each step.
    - `num_starts`, `inner_steps`, `inner_warmup`, `inner_optimizer`: objective
      `"worst"`, simulated path: the candidates, the ascent steps per tuning step and
      before the first, and the ascent's optimiser (see above); the validation then
      runs in chunks of `num_starts`.
    - `initial`: the initial conditions as one `nejax.InitialConditions`: its `x`,
      `v`, `xi`, `estimates` are the keyword forms `x0`, `v0`, `xi0`, `estimates0`
      (give each one way). Its `w` is left out, since `W` gives $w(0)$, and so is its
      `law` (`tune` tunes the paper's law).
    - `x0`, `v0`, `xi0`, `estimates0`: initial conditions, as for `simulate` and
      `nejax.exact_loss`. `xi0="zero_estimate"` starts each observer at
      $\\xi_i(0) = -K_i v_i^{r-1}(0)$ for the current $K_i$ (a zero initial
      disturbance estimate, as the scenarios do), so the start does not change with
      the gains.
    - `stepsize_controller`: the step of every simulation (training on the simulated
      path, validation always): a `diffrax.PIDController(rtol=..., atol=...)` gives
      its tolerances (the keyword forms `rtol`, `atol`; give them one way). The step
      is always adaptive, so `diffrax.ConstantStepSize()` is an error (`dt0` sets
      the initial step).
    - `num_saves`, `solver`, `rtol`, `atol`, `dt0`, `max_steps`, `adjoint`,
      `x_star`, `divergence_bound`: passed to `simulate` (training on the simulated
      path, validation always; the solve uses `throw=False`: failed elements are
      counted in `failures` and left out of the mean). The simulated integrals are
      trapezoid sums on the `num_saves` save times, so `exact_gap` shrinks as
      `num_saves` grows. The exact path uses the exact equilibrium (a linear solve).
      `divergence_bound` is off by default: its early-stop events make the compiled
      gradient about 20 % slower to build, and a diverging or domain-leaving element
      is caught anyway (its loss is not finite, so it counts as a failure).
      For a cost that is NaN outside its domain (the OSNR game) pass a small `dt0`:
      diffrax's initial-step guess otherwise probes a point far outside the domain,
      and although that trial step is discarded, its NaN reaches the gradient through
      a zero cotangent (0 * NaN).
    - `gradient`: how the simulated loss is differentiated: `"forward"` (forward
      sensitivities integrated with the closed loop, `nejax._tuning.tune_forward`: one
      solve of size $(1 + P)d$ for $P$ parameters, far cheaper to compile),
      `"reverse"` (through diffrax with `adjoint`, the exact gradient of the
      discretised solve, for any loss) or `"auto"` (default): forward for a
      built-in loss, no `adjoint` given and at most
      `nejax._tuning.tune_compiled.FORWARD_MAX_PARAMETERS` parameters, else reverse.
      `TuneResult.gradient` says which ran. Objective `"worst"` simulated always
      runs in reverse (it needs the gradient in $w(0)$ too).
    - `progress`: show a progress bar and say which loss is used.

    **Returns:** a `TuneResult` holding the best validated iterate; its `loss_kind`
    says whether the training loss was exact or simulated.
    """
    settings = _check_arguments(locals())
    kind = _training_kind(game, agents, graphs, settings)
    start = time.perf_counter()
    bar, watch = _progress(kind, settings)
    try:
        with watch:
            problem = _Problem(game, agents, W, graphs, validation, key, settings)
            watch.say(_describe(kind, settings, problem.gradient))
            engine = _ENGINES[kind, settings["objective"] == "worst"](problem, settings)
            run = _optimise(engine, problem.params0, settings, bar)
    finally:
        bar.close()
    return _result(problem, engine, run, settings, time.perf_counter() - start)


def _check_arguments(arguments: dict) -> dict:
    """Every structural check of `tune`'s `arguments` (by name; nothing is compiled):
    the normalised settings, the initial conditions as one `InitialConditions`."""
    a = types.SimpleNamespace(**arguments)
    ClosedLoop(a.game, a.agents)  # checks the types and sizes of game and agents
    steps = check.integer("steps", a.steps, minimum=0)
    check.prng_key("key", a.key)
    objective = check.choice("objective", a.objective, OBJECTIVES)
    method = check.choice("method", a.method, METHODS)
    optimizer = _check_optimizer("optimizer", a.optimizer, optax.adam(1e-2))
    inner_optimizer = _check_optimizer(
        "inner_optimizer", a.inner_optimizer, _default_inner_optimizer()
    )
    batch_size = a.batch_size
    if batch_size is not None:
        batch_size = check.integer("batch_size", batch_size, minimum=1)
    validate_every = max(1, steps // 5) if a.validate_every is None else a.validate_every
    _check_disturbances(a.game, a.agents, a.W, objective, a.validation)
    max_enumeration = check_max_enumeration(
        a.max_enumeration, "larger boxes get the best vertex found."
    )
    initial = driver_initial(
        a.initial, "`tune`", x0=a.x0, v0=a.v0, xi0=a.xi0, estimates0=a.estimates0
    )
    # (1e-6, 1e-6): `tune`'s default `rtol`, `atol`.
    rtol, atol = adaptive_tolerances(
        a.stepsize_controller, a.rtol, a.atol, "`tune`", defaults=(1e-6, 1e-6)
    )
    return dict(
        steps=steps,
        key=a.key,
        loss=a.loss,
        loss_fn=loss_function(a.loss),
        objective=objective,
        method=method,
        optimizer=optimizer,
        batch_size=batch_size,
        resample=check.boolean("resample", a.resample),
        validation_size=check.integer("validation_size", a.validation_size, minimum=1),
        validate_every=check.integer("validate_every", validate_every, minimum=1),
        tune_observer=check.boolean("tune_observer", a.tune_observer),
        tune_prediction=check.boolean("tune_prediction", a.tune_prediction),
        margin=check.positive("margin", a.margin),
        max_enumeration=max_enumeration,
        num_starts=check.integer("num_starts", a.num_starts, minimum=1),
        inner_steps=check.integer("inner_steps", a.inner_steps, minimum=1),
        inner_warmup=check.integer("inner_warmup", a.inner_warmup, minimum=0),
        inner_optimizer=inner_optimizer,
        progress=check.boolean("progress", a.progress),
        gradient=check.choice("gradient", a.gradient, ("auto", "forward", "reverse")),
        adjoint_given=a.adjoint is not None,
        initial=initial,
        options=_options(
            a.t1, initial.x, initial.v, initial.xi, initial.estimates, a.num_saves,
            a.solver, rtol, atol, a.dt0, a.max_steps, a.adjoint, a.x_star,
            a.divergence_bound,
        ),
    )


def _check_disturbances(game, agents, W, objective: str, validation) -> None:
    """`W` is a set where `objective` needs one, and a fixed batch comes with held-out
    disturbances."""
    if objective != "mean":
        if not isinstance(W, (Box, Ball)):
            raise TypeError(
                f"`W` must be a `nejax.Box` or `nejax.Ball` for "
                f"`objective={objective!r}` (the "
                + ("expectation over" if objective == "expected" else "maximum over")
                + f" the set), got {type(W).__name__}; for a fixed batch or another "
                "sampler of w(0) use `objective='mean'`."
            )
        plant = ClosedLoop(game, agents).plant
        _check_shape(W, (game.num_agents, plant.exosystem_size))
    if validation is None and not _is_sampler(W):
        raise ValueError(
            "`W` is a fixed array of w(0), so pass held-out disturbances as "
            "`validation=` (an array of shape (V, N, q) or a sampler)."
        )


def _training_kind(game, agents, graphs, settings: dict) -> str:
    """`"exact"` or `"simulated"`: how the training loss is computed."""
    refuse_link_failures(graphs)
    method = settings["method"]
    if isinstance(graphs, GraphSchedule):
        # The exact losses assume one fixed graph: a schedule is simulated.
        if method == "exact":
            refuse_time_varying(graphs, "`tune(method='exact')`")
        method = "simulated"
    return _loss_kind(game, agents, settings["loss"], settings["objective"], method)


def _progress(kind: str, settings: dict):
    """The progress bar and the stopwatch of a run. The bar exists from the start, so
    that its clock includes the Nash equilibrium, the first validation and the
    compilation."""
    bar = progress_bar(
        total=settings["steps"], desc=f"tune ({kind})", enabled=settings["progress"],
        mininterval=2.0,
    )
    watch = Stopwatch(
        "nejax.tune",
        "the closed loop",
        enabled=settings["progress"],
        write=bar.write,
    )
    return bar, watch


def _check_optimizer(name: str, optimizer, default):
    if optimizer is None:
        return default
    if not isinstance(optimizer, optax.GradientTransformation):
        raise TypeError(
            f"`{name}` must be an `optax.GradientTransformation` (e.g. "
            f"`optax.adam(1e-2)`), got {type(optimizer).__name__}."
        )
    return optimizer


@functools.lru_cache(maxsize=1)
def _default_inner_optimizer() -> optax.GradientTransformation:
    """`optax.adam(0.1)`, one object, so that repeated `tune` calls share a compile."""
    return optax.adam(0.1)


def _describe(kind: str, settings: dict, gradient: str) -> str:
    objective, loss = settings["objective"], settings["loss"]
    name = repr(loss) if isinstance(loss, str) else "a callable loss"
    t1 = float(settings["options"]["t1"])
    if kind == "exact":
        how = (
            f"the exact {name} on [0, {t1:g}] (quadratic game: a Lyapunov solve per "
            "step, no simulation in the gradient)"
        )
    else:
        by = (
            "forward sensitivities integrated with the loop"
            if gradient == "forward"
            else "reverse mode through diffrax"
        )
        how = f"the simulated {name} on [0, {t1:g}] (gradient by {by})"
    inner = {
        "mean": "the mean over a batch of w(0)",
        "expected": "the exact expectation over W",
        "worst": "the worst case over W",
    }[objective]
    return (
        f"objective {objective!r}, {inner}, of {how}; each validation simulates "
        "held-out w(0)"
    )


class _Problem:
    """What every objective shares: the broadcast agents, the starting parameters,
    the exact equilibrium, the keys and the held-out data."""

    def __init__(self, game, agents, W, graphs, validation, key, settings):
        n_a = game.num_agents
        if isinstance(graphs, GraphSchedule):
            # A fixed schedule over the horizon, as a batch of one.
            t1 = float(settings["options"]["t1"])
            graphs = jax.tree_util.tree_map(lambda a: a[None], graphs.resolve(0.0, t1))
        self.game, self.W, self.graphs = game, W, graphs
        self.agents = broadcast_law(agents, n_a)
        self.params0 = law_parameters(
            self.agents,
            n_a,
            observer=settings["tune_observer"],
            prediction=settings["tune_prediction"],
            margin=settings["margin"],
        )
        self.initial_agents = agents_from_gains(self.params0, self.agents)
        plant = ClosedLoop(game, self.agents).plant
        self.shape = (n_a, plant.exosystem_size)
        self.live = live_entries(plant.exosystem_sizes, self.shape[1])
        options = dict(settings["options"])
        options["x_star"] = equilibrium_or_given(
            game, options["x_star"], jnp.result_type(float)
        )
        self.options = options
        self.loss_fn = settings["loss_fn"]
        num_parameters = sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(self.params0))
        self.gradient = gradient_method(
            settings["gradient"], self.loss_fn, settings["adjoint_given"], num_parameters
        )
        self.forward_options = forward_options(options, self.loss_fn)
        # The training draws fold the salt 0 into `key`, the held-out ones 1, the
        # candidates of a simulated worst case 2 (`nejax._tuning.tune_data.derive_key`).
        self.key = check.prng_key("key", key)
        self.w_val = _draw(
            W if validation is None else validation,
            self.key,
            (1,),
            settings["validation_size"],
            "W" if validation is None else "validation",
            self.shape,
            self.live,
        )
        self.g_val = _draw_graphs(graphs, self.key, n_a, (1, 1))
        self.batches = _Batches(
            W,
            graphs,
            self.key,
            settings["batch_size"],
            settings["resample"],
            self.shape,
            self.live,
            n_a,
            need_w=settings["objective"] == "mean",
        )
        g_first = self.batches.first[1]
        if self.g_val is not None and self.g_val.adjacency.shape != g_first.adjacency.shape:
            raise ValueError(
                "`graphs` must give batches of the same size every time; got "
                f"{g_first.adjacency.shape[0]} and {self.g_val.adjacency.shape[0]} "
                "graphs."
            )


# --------------------------------------------------------------------------------------
# The optimisation loop and the result.


def _update_function(optimizer):
    # Run eagerly, op by op: each operation compiles once per shape, whatever the
    # optimiser's hyper-parameters (a jitted update would hold the learning rate as
    # a constant, and compile again for every other one). The finiteness check is
    # numpy's, on the host.
    def update(params, opt_state, value, grads):
        leaves = [np.asarray(g) for g in jax.tree_util.tree_leaves(grads)]
        finite = bool(np.isfinite(np.asarray(value))) and all(
            bool(np.all(np.isfinite(g))) for g in leaves
        )
        if not finite:
            return params, opt_state, True
        updates, new_state = optimizer.update(grads, opt_state, params)
        return eqx.apply_updates(params, updates), new_state, False

    return update


class _Run(NamedTuple):
    history: list
    failures: list
    skipped: list
    checked: list  # (step, _Check, params)


def _optimise(engine, params0, settings: dict, bar) -> _Run:
    """Validate, then `steps` optimiser steps, validating every `validate_every`."""
    steps, every = settings["steps"], settings["validate_every"]
    update = _update_function(settings["optimizer"])
    traces = engine.program.stats.traces
    checked = [(0, engine.validate(params0), params0)]
    params, opt_state = params0, settings["optimizer"].init(params0)
    history, failures, skipped = [], [], []
    for s in range(steps):
        value, failed, grads = engine.step(params, s)
        params, opt_state, skip = update(params, opt_state, value, grads)
        history.append(value)
        failures.append(failed)
        skipped.append(skip)
        if (s + 1) % every == 0 or s + 1 == steps:
            checked.append((s + 1, engine.validate(params), params))
        bar.set_postfix(loss=f"{float(value):.4g}", failed=int(failed), refresh=False)
        bar.update(1)
    # Every call above has the same structure: the loss compiled at most once (twice
    # for forward sensitivities: one system for the batch, one trajectory at a time
    # after a failure).
    assert engine.program.stats.traces - traces <= 2
    return _Run(history, failures, skipped, checked)


def _result(problem: _Problem, engine, run: _Run, settings: dict, wall: float):
    checked = run.checked
    scores = [c.score for _, c, _ in checked]
    best = min(range(len(checked)), key=lambda k: scores[k] if np.isfinite(scores[k]) else np.inf)
    best_step, best_check, best_params = checked[best]
    first = checked[0][1]
    gaps = np.asarray([c.gap for _, c, _ in checked])
    _warn(engine, checked, best, settings["steps"], gaps)
    if settings["progress"]:
        _summarise(engine, first, checked[best], settings["steps"], gaps)
    # `device_put` of host arrays: `jnp.asarray` would compile a kernel per length.
    as_array = lambda xs, dtype: check.to_device(  # noqa: E731
        np.asarray([np.asarray(x) for x in xs], dtype=dtype).reshape(len(xs))
    )
    return TuneResult(
        agents=agents_from_gains(best_params, problem.agents),
        parameters=best_params,
        initial_agents=problem.initial_agents,
        initial_parameters=problem.params0,
        loss_history=as_array(run.history, float),
        failures=as_array(run.failures, np.int64),
        skipped=as_array(run.skipped, bool),
        validation_before=check.to_device(first.score),
        validation_after=check.to_device(best_check.score),
        validation_failures_before=first.failed,
        validation_failures_after=best_check.failed,
        best_step=best_step,
        validation_steps=np.asarray([c[0] for c in checked]),
        validation_history=np.asarray(scores),
        wall_time=wall,
        objective=settings["objective"],
        loss_kind=engine.kind,
        gradient=engine.gradient,
        validation_statistic=engine.statistic,
        exact_gap=gaps if engine.kind == "exact" else None,
        inner=engine.inner,
        **_worst_fields(engine, checked, best_check, settings["objective"] == "worst"),
    )


def _warn(engine, checked: list, best: int, steps: int, gaps: np.ndarray) -> None:
    """Warn when the held-out score rose after the best iterate, or when the exact and
    the simulated held-out losses disagree (the simulation is too coarse)."""
    best_step, best_check, _ = checked[best]
    last_step, last_score = checked[-1][0], checked[-1][1].score
    what = "held-out loss" if engine.statistic == "mean" else "held-out worst-case loss"
    # stacklevel 4: the caller of `tune` (this function, `_result`, `tune`).
    if steps > 0 and not (last_score <= best_check.score):
        warnings.warn(
            f"tune: the {what} rose from {best_check.score:.5g} (step {best_step}) to "
            f"{last_score:.5g} (step {last_step}); returning the gains of step "
            f"{best_step}. Lower the learning rate, or validate more often "
            "(`validate_every`).",
            stacklevel=4,
        )
    if engine.kind == "exact" and np.nanmax(gaps, initial=0.0) > _GAP_WARNING:
        warnings.warn(
            f"tune: the exact and the simulated held-out losses differ by up to "
            f"{100 * np.nanmax(gaps):.2g} % (relative); the simulation is too coarse "
            "for this loss (raise `num_saves` or tighten `rtol`/`atol`).",
            stacklevel=4,
        )


def _summarise(engine, first, best, steps: int, gaps: np.ndarray) -> None:
    """Print the validation scores before and at the returned iterate."""
    best_step, best_check, _ = best
    print(
        f"validation ({engine.kind} training, simulated held-out "
        f"{engine.statistic}): {first.score:.5g} -> {best_check.score:.5g} "
        f"({100 * (1 - best_check.score / first.score):.1f} % lower; step "
        f"{best_step} of {steps})"
        + (
            f"; exact vs simulated: largest relative gap {np.nanmax(gaps):.2g}"
            if engine.kind == "exact"
            else ""
        )
    )


def _worst_fields(engine, checked: list, best_check, worst: bool) -> dict:
    """`TuneResult`'s fields of objective `"worst"` (`None` otherwise)."""
    if not worst:
        return dict(inner_exact=None, worst_w0=None, worst_value=None, worst_history=None)
    return dict(
        inner_exact=engine.kind == "exact" and getattr(engine.plan, "exact", False),
        worst_w0=best_check.worst_w0,
        worst_value=check.to_device(best_check.worst),
        worst_history=np.asarray([c.worst for _, c, _ in checked]),
    )
