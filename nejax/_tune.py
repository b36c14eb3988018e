"""`tune`: observer and prediction gains by gradient descent on a loss of the NE error,
exact for quadratic games, simulated otherwise, on the mean, the expectation or the
worst case over the disturbance set.

The gains are tuned in an *admissible* parameterisation: every value of the
unconstrained parameters gives agents whose observer matrix $S_i - K_i D_i$ is
Hurwitz and whose prediction polynomial $c_{r-1}s^{r-1} + \\dots + c_1 s + 1$ is
Hurwitz with $c_{r-1} > 0$, so no optimiser step can leave the set where the paper's
convergence argument holds and nothing is clipped after the fact.

`tune` reads as its steps: `_check_arguments` (every structural check, before
anything compiles), `_loss_kind` (exact or simulated), `_Problem` (the agents, the
starting parameters, the keys and the held-out data), one objective (`_SimulatedMean`,
`_SimulatedWorst` or `_Exact`, each with a `step` and a `validate`), `_optimise` (the
loop) and `_result`.

**Exact losses.** For a quadratic game with an internal model the ISE and ITSE on
$[0, t_1]$ are exact quadratic forms in $w(0)$ (`nejax.exact_loss`, a Lyapunov solve),
differentiable in the gains: the `"mean"` objective then averages the exact loss over
the sampled $w(0)$, `"expected"` is the exact expectation over the set and `"worst"`
its exact maximum (`nejax._worst_case.quadratic_maximiser`; the gradient is the
loss's at the maximiser, Danskin). The ITAE and the terminal error have no such form:
they are simulated, as is every validation.

**Simulated losses.** Gradients flow through `diffrax.diffeqsolve` with the adjoint
given to `tune` (default `diffrax.RecursiveCheckpointAdjoint()`, the exact gradient of
the discretised solve). `benchmarks/tune_adjoint.py` measures one value-and-gradient on
the order-2 sensor network in partial information (8 disturbances, horizon 20, 101
saves, Tsit5, rtol = atol = 1e-8; 2-core CPU shared with other jobs, so compile times
are inflated): `RecursiveCheckpointAdjoint` 0.12 s per call, 3.8 MB of XLA temporary
memory, 44 s to compile; `BacksolveAdjoint` 0.56 s, 1.2 MB, 53 s; the two gradients
agree to a relative 1.3e-8. Backsolve integrates the adjoint ODE backwards (about 4.5
times the time here) and its memory does not grow with the number of steps, while
checkpointing stores states; at nejax's sizes memory is no constraint, so the default
is the faster, exact one. Pass `adjoint=diffrax.BacksolveAdjoint()` for very long
horizons or large batches. `benchmarks/tune_exact.py` compares the exact and the
simulated step (`benchmarks/RESULTS.md`, "Exact and robust tuning").
"""

from collections.abc import Callable
import functools
import inspect
import time
from typing import Any, NamedTuple, Optional, Union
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
from ._exact import (
    _expectation,
    _horizon,
    _value,
    CONVERGED,
    EXACT_LOSSES,
    initial_conditions,
    is_quadratic,
    quadratic_loss,
    QuadraticLoss,
    require_quadratic,
)
from ._game import equilibrium_or_given, Game
from ._graph import check_graphs, Graph
from ._losses import (  # noqa: F401 (re-exported: `nejax._tune.LOSSES` etc.)
    integral_squared_error,
    integral_time_absolute_error,
    integral_time_squared_error,
    loss_function,
    LOSSES,
    terminal_error,
)
from ._progress import announce_compilation, progress_bar, Stopwatch
from ._sets import Ball, Box, live_entries, sample_w
from ._simulate import simulate
from ._solution import Solution
from ._worst_case import (
    _check_shape,
    _combined,
    _unit_map,
    ascent_update,
    maximiser_plan,
    quadratic_maximiser,
)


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
# Batches of w(0) and graphs.


def _draw(source, key, size: Optional[int], name: str, shape: tuple, live=None) -> Array:
    """A `(B, N, q)` batch from an array, a `.sample(key, n[, shape])` object (e.g.
    `nejax.Box`, drawn over the `live` entries) or a callable `key -> array`."""
    if isinstance(source, (Box, Ball)):
        if size is None:
            raise ValueError(f"`{name}` is a sampler: pass `batch_size`.")
        # One compiled call (an eager `W.sample` compiles op by op, 1-3 s).
        out = sample_w(source, key, size, shape, live)
    elif callable(getattr(source, "sample", None)):
        if size is None:
            raise ValueError(f"`{name}` is a sampler: pass `batch_size`.")
        try:
            takes_shape = len(inspect.signature(source.sample).parameters) >= 3
        except (TypeError, ValueError):
            takes_shape = False
        # Other sets may not take the sample shape.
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
    if graphs.adjacency.ndim == 2:
        graphs = _as_batch(graphs)
    check_graphs(graphs, n_agents)
    return graphs


class _Batches:
    """The training draws of step `s`: `(w0s, graphs)`, fixed or redrawn with
    `fold_in(key, s)` (w(0)) and `fold_in(fold_in(key, s), 1)` (graphs)."""

    def __init__(self, W, graphs, key, batch_size, resample, shape, live, n_a, need_w):
        self.W, self.graphs, self.key = W, graphs, key
        self.batch_size, self.shape, self.n_a, self.need_w = batch_size, shape, n_a, need_w
        self.live = live
        self.fresh_w = need_w and resample and _is_sampler(W)
        self.fresh_g = resample and callable(graphs) and not isinstance(graphs, Graph)
        self.fixed_w = (
            _draw(W, key, batch_size, "W", shape, live)
            if need_w and not self.fresh_w
            else None
        )
        self.fixed_g = None if self.fresh_g else _draw_graphs(graphs, key, n_a)
        self.first = self._draw(0)

    def _draw(self, s: int):
        k = jax.random.fold_in(self.key, s)
        w0s = (
            _draw(self.W, k, self.batch_size, "W", self.shape, self.live)
            if self.fresh_w
            else self.fixed_w
        )
        if self.fresh_g:
            g = _draw_graphs(self.graphs, jax.random.fold_in(k, 1), self.n_a)
        else:
            g = self.fixed_g
        return w0s, g

    def __call__(self, s: int):
        return self.first if s == 0 else self._draw(s)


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
    - `key`: a PRNG key for the samplers.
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
    - `x0`, `v0`, `xi0`, `estimates0`: initial conditions, as for `simulate` and
      `nejax.exact_loss`. `xi0="zero_estimate"` starts each observer at
      $\\xi_i(0) = -K_i v_i^{r-1}(0)$ for the current $K_i$ (a zero initial
      disturbance estimate, as the scenarios do), so the start does not change with
      the gains.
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
    - `progress`: show a progress bar and say which loss is used.

    **Returns:** a `TuneResult` holding the best validated iterate; its `loss_kind`
    says whether the training loss was exact or simulated.
    """
    settings = _check_arguments(**locals())
    kind = _loss_kind(game, agents, loss, objective, method)
    start = time.perf_counter()
    # The bar exists from here, so that its clock includes the Nash equilibrium, the
    # first validation and the compilation.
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
    try:
        with watch:
            watch.say(_describe(kind, settings))
            problem = _Problem(game, agents, W, graphs, validation, key, settings)
            engine = _ENGINES[kind, settings["objective"] == "worst"](problem, settings)
            run = _optimise(engine, problem.params0, settings, bar)
    finally:
        bar.close()
    return _result(problem, engine, run, settings, time.perf_counter() - start)


def _check_arguments(
    game, agents, W, steps, key, t1, graphs, loss, objective, method, optimizer,
    batch_size, resample, validation, validation_size, validate_every, tune_observer,
    tune_prediction, margin, max_enumeration, num_starts, inner_steps, inner_warmup,
    inner_optimizer, x0, v0, xi0, estimates0, num_saves, solver, rtol, atol, dt0,
    max_steps, adjoint, x_star, divergence_bound, progress,
) -> dict:
    """Every structural check of `tune`'s arguments (nothing is compiled): the
    normalised settings."""
    ClosedLoop(game, agents)  # checks the types and sizes of game and agents
    steps = check.integer("steps", steps, minimum=0)
    check.prng_key("key", key)
    objective = check.choice("objective", objective, OBJECTIVES)
    method = check.choice("method", method, METHODS)
    optimizer = _check_optimizer("optimizer", optimizer, optax.adam(1e-2))
    inner_optimizer = _check_optimizer(
        "inner_optimizer", inner_optimizer, _default_inner_optimizer()
    )
    if batch_size is not None:
        batch_size = check.integer("batch_size", batch_size, minimum=1)
    if validate_every is None:
        validate_every = max(1, steps // 5)
    if objective != "mean":
        if not isinstance(W, (Box, Ball)):
            raise TypeError(
                f"`W` must be a `nejax.Box` or `nejax.Ball` for "
                f"`objective={objective!r}` (the "
                + ("expectation over" if objective == "expected" else "maximum over")
                + f" the set), got {type(W).__name__}; for a fixed batch or another "
                "sampler of w(0) use `objective='mean'`."
            )
        agents_b = agents.broadcast(game.num_agents)
        _check_shape(W, (game.num_agents, agents_b.exosystem_size))
    if validation is None and not _is_sampler(W):
        raise ValueError(
            "`W` is a fixed array of w(0), so pass held-out disturbances as "
            "`validation=` (an array of shape (V, N, q) or a sampler)."
        )
    max_enumeration = check.integer("max_enumeration", max_enumeration, minimum=0)
    if max_enumeration > 30:
        raise ValueError(
            f"`max_enumeration` must be at most 30 (2^30 vertices), got "
            f"{max_enumeration}; larger boxes get the best vertex found."
        )
    return dict(
        steps=steps,
        key=key,
        loss=loss,
        loss_fn=loss_function(loss),
        objective=objective,
        method=method,
        optimizer=optimizer,
        batch_size=batch_size,
        resample=check.boolean("resample", resample),
        validation_size=check.integer("validation_size", validation_size, minimum=1),
        validate_every=check.integer("validate_every", validate_every, minimum=1),
        tune_observer=check.boolean("tune_observer", tune_observer),
        tune_prediction=check.boolean("tune_prediction", tune_prediction),
        margin=check.positive("margin", margin),
        max_enumeration=max_enumeration,
        num_starts=check.integer("num_starts", num_starts, minimum=1),
        inner_steps=check.integer("inner_steps", inner_steps, minimum=1),
        inner_warmup=check.integer("inner_warmup", inner_warmup, minimum=0),
        inner_optimizer=inner_optimizer,
        progress=check.boolean("progress", progress),
        initial=dict(x0=x0, v0=v0, xi0=xi0, estimates0=estimates0),
        options=_options(
            t1, x0, v0, xi0, estimates0, num_saves, solver, rtol, atol, dt0,
            max_steps, adjoint, x_star, divergence_bound,
        ),
    )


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


def _loss_kind(game, agents, loss, objective: str, method: str) -> str:
    """`"exact"` or `"simulated"`, or a `ValueError` saying what is possible instead.
    The quadratic check evaluates the game's gradients (a small compile), after every
    structural check."""
    exact_loss = isinstance(loss, str) and loss in EXACT_LOSSES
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


def _describe(kind: str, settings: dict) -> str:
    objective, loss = settings["objective"], settings["loss"]
    name = repr(loss) if isinstance(loss, str) else "a callable loss"
    t1 = settings["options"]["t1"]
    if kind == "exact":
        how = (
            f"the exact {name} on [0, {t1:g}] (quadratic game: a Lyapunov solve per "
            "step, no simulation in the gradient)"
        )
    else:
        how = f"the simulated {name} on [0, {t1:g}] (gradients through diffrax)"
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
        self.game, self.W, self.graphs = game, W, graphs
        self.agents = agents.broadcast(n_a)
        self.params0 = gain_parameters(
            self.agents,
            observer=settings["tune_observer"],
            prediction=settings["tune_prediction"],
            margin=settings["margin"],
        )
        self.initial_agents = agents_from_gains(self.params0, self.agents)
        self.shape = (n_a, self.agents.exosystem_size)
        self.live = live_entries(self.agents.exosystem_sizes, self.shape[1])
        options = dict(settings["options"])
        options["x_star"] = equilibrium_or_given(
            game, options["x_star"], jnp.result_type(float)
        )
        self.options = options
        self.loss_fn = settings["loss_fn"]
        self.key_train, self.key_val = jax.random.split(key)
        # Held-out data, drawn once with a key the training draws never use.
        self.w_val = _draw(
            W if validation is None else validation,
            self.key_val,
            settings["validation_size"],
            "W" if validation is None else "validation",
            self.shape,
            self.live,
        )
        self.g_val = _draw_graphs(graphs, jax.random.fold_in(self.key_val, 1), n_a)
        self.batches = _Batches(
            W,
            graphs,
            self.key_train,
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
    """The mean simulated loss over a training batch (the original `tune`)."""

    kind, inner, statistic = "simulated", None, "mean"
    traced = None  # set below, after `_loss_and_grad_traced`

    def __init__(self, problem: _Problem, settings: dict):
        self.p = problem
        self.w_first, self.g_first = problem.batches.first
        self.size = self.w_first.shape[0]
        self.ones = jnp.ones(self.size, self.w_first.dtype)

    def _loss_and_grad(self, params, w0s, weights, g):
        p = self.p
        return _loss_and_grad(
            params, p.agents, p.game, w0s, weights, g, p.loss_fn, p.options
        )

    def step(self, params, s):
        w0s, g = self.p.batches(s)
        (value, (_, _, failed)), grads = self._loss_and_grad(params, w0s, self.ones, g)
        return value, failed, grads

    def validate(self, params) -> _Check:
        w_val, size = self.p.w_val, self.size
        total, count, failed = 0.0, 0.0, 0
        for lo in range(0, w_val.shape[0], size):
            chunk = w_val[lo : lo + size]
            weights = jnp.zeros(size, chunk.dtype).at[: chunk.shape[0]].set(1.0)
            pad = jnp.broadcast_to(chunk[:1], (size - chunk.shape[0],) + chunk.shape[1:])
            (_, (t, c, f)), _ = self._loss_and_grad(
                params, jnp.concatenate([chunk, pad]), weights, self.p.g_val
            )
            total, count, failed = total + t, count + c, failed + f
        mean = jnp.where(count > 0, total / jnp.maximum(count, 1.0), jnp.nan)
        return _Check(float(mean), jnp.asarray(failed))


class _SimulatedWorst:
    """Min-max by simulation: candidates climb the loss by projected ascent, the gains
    descend at the worst candidate."""

    kind, inner, statistic = "simulated", "projected_ascent", "max"
    traced = None  # set below

    def __init__(self, problem: _Problem, settings: dict):
        p = self.p = problem
        self.num_starts = settings["num_starts"]
        self.inner_steps = settings["inner_steps"]
        self.optimizer = settings["inner_optimizer"]
        self.live_key = tuple(map(tuple, p.live.tolist()))  # hashable: static
        to_w, project, to_u = _unit_map(p.W, p.live)
        self.to_w = jax.vmap(to_w)
        # The centre and random boundary points (vertices of a Box), where the maximum
        # of a convex loss lies.
        draws = sample_w(p.W, p.key_train, self.num_starts - 1, p.shape, p.live)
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
    traced = None  # set below

    def __init__(self, problem: _Problem, settings: dict):
        p = self.p = problem
        self.objective = settings["objective"]
        self.statistic = "max" if self.objective == "worst" else "mean"
        initial = settings["initial"]
        self.initial = initial_conditions(
            p.game, p.agents, p.graphs is not None, **initial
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
            p.agents,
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
            jax.random.fold_in(p.key_train, s) if self.objective == "worst" else None,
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


# --------------------------------------------------------------------------------------
# The optimisation loop and the result.


def _update_function(optimizer):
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
    traces = eqx.debug.get_num_traces(engine.traced)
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
    # Every call above has the same structure: the loss compiled at most once.
    assert eqx.debug.get_num_traces(engine.traced) - traces <= 1
    return _Run(history, failures, skipped, checked)


def _result(problem: _Problem, engine, run: _Run, settings: dict, wall: float):
    checked, steps = run.checked, settings["steps"]
    scores = [c.score for _, c, _ in checked]
    best = min(range(len(checked)), key=lambda k: scores[k] if np.isfinite(scores[k]) else np.inf)
    best_step, best_check, best_params = checked[best]
    first = checked[0][1]
    last_step, last_score = checked[-1][0], scores[-1]
    what = "held-out loss" if engine.statistic == "mean" else "held-out worst-case loss"
    if steps > 0 and not (last_score <= best_check.score):
        warnings.warn(
            f"tune: the {what} rose from {best_check.score:.5g} (step {best_step}) to "
            f"{last_score:.5g} (step {last_step}); returning the gains of step "
            f"{best_step}. Lower the learning rate, or validate more often "
            "(`validate_every`).",
            stacklevel=3,
        )
    gaps = np.asarray([c.gap for _, c, _ in checked])
    if engine.kind == "exact" and np.nanmax(gaps, initial=0.0) > _GAP_WARNING:
        warnings.warn(
            f"tune: the exact and the simulated held-out losses differ by up to "
            f"{100 * np.nanmax(gaps):.2g} % (relative); the simulation is too coarse "
            "for this loss (raise `num_saves` or tighten `rtol`/`atol`).",
            stacklevel=3,
        )
    if settings["progress"]:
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
    as_array = lambda xs, dtype: jnp.asarray(  # noqa: E731
        np.asarray([np.asarray(x) for x in xs], dtype=dtype).reshape(len(xs))
    )
    worst = settings["objective"] == "worst"
    inner_exact = None
    if worst:
        inner_exact = engine.kind == "exact" and getattr(engine.plan, "exact", False)
    return TuneResult(
        agents=agents_from_gains(best_params, problem.agents),
        parameters=best_params,
        initial_agents=problem.initial_agents,
        initial_parameters=problem.params0,
        loss_history=as_array(run.history, float),
        failures=as_array(run.failures, np.int64),
        skipped=as_array(run.skipped, bool),
        validation_before=jnp.asarray(first.score),
        validation_after=jnp.asarray(best_check.score),
        validation_failures_before=first.failed,
        validation_failures_after=best_check.failed,
        best_step=best_step,
        validation_steps=np.asarray([c[0] for c in checked]),
        validation_history=np.asarray(scores),
        wall_time=wall,
        objective=settings["objective"],
        loss_kind=engine.kind,
        validation_statistic=engine.statistic,
        exact_gap=gaps if engine.kind == "exact" else None,
        inner=engine.inner,
        inner_exact=inner_exact,
        worst_w0=best_check.worst_w0 if worst else None,
        worst_value=jnp.asarray(best_check.worst) if worst else None,
        worst_history=np.asarray([c.worst for _, c, _ in checked]) if worst else None,
    )


# --------------------------------------------------------------------------------------
# The compiled functions.


def _simulated_loss(agents, game, w0, graph, loss_fn, options):
    """`(loss, ok)` of one simulation from `w0` on `graph`."""
    options = dict(options)
    xi0 = options.pop("xi0", None)
    if isinstance(xi0, str):  # "zero_estimate": xi(0) = -K v^{r-1}(0) for these K
        loop = ClosedLoop(game, agents, graph)
        xi0 = loop.observer_error(
            loop.initial_state(
                options.get("x0"),
                v0=options.get("v0"),
                estimates0=options.get("estimates0"),
            )
        )
    sol = simulate(game, agents, graph=graph, w0=w0, xi0=xi0, throw=False, **options)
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


@eqx.debug.assert_max_traces(max_traces=None)  # counts traces; `tune` checks them
def _loss_and_grad_traced(
    params, agents, game, w0s, weights, graph_batch, loss_fn, options
):
    announce_compilation("the simulated loss and its gradient through the closed loop")
    return eqx.filter_value_and_grad(_objective, has_aux=True)(
        params, agents, game, w0s, weights, graph_batch, loss_fn, options
    )


# Module level, so that calls with the same game, agents structure, batch shape and
# options share one compilation (validation chunks, repeated `tune` runs, tests).
# Validation goes through it too: a wasted backward pass is far cheaper than a compile.
_loss_and_grad = eqx.filter_jit(_loss_and_grad_traced)


@eqx.debug.assert_max_traces(max_traces=None)
def _element_grads_traced(params, agents, game, w0s, graph_batch, loss_fn, options):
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


_element_grads = eqx.filter_jit(_element_grads_traced)


@eqx.filter_jit
def _inner_update(u, state, values, grads_w, W, live, optimizer):
    """The ascent step of the candidates, in the unit coordinates of `W`."""
    to_w, project, _ = _unit_map(W, np.asarray(live))
    grads_u = jax.vmap(lambda ui, gi: jax.vjp(to_w, ui)[1](gi)[0])(u, grads_w)
    return ascent_update(u, state, values, grads_u, project, optimizer)


@eqx.filter_jit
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


@eqx.debug.assert_max_traces(max_traces=None)
def _exact_loss_and_grad_traced(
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


_exact_loss_and_grad = eqx.filter_jit(_exact_loss_and_grad_traced)


@eqx.filter_jit
def _quadratic_values(quad: QuadraticLoss, w0s: Array) -> Array:
    return jax.vmap(lambda w: _value(quad, w))(w0s)

_SimulatedMean.traced = _loss_and_grad_traced
_SimulatedWorst.traced = _element_grads_traced
_Exact.traced = _exact_loss_and_grad_traced
_ENGINES = {
    ("simulated", False): _SimulatedMean,
    ("simulated", True): _SimulatedWorst,
    ("exact", False): _Exact,
    ("exact", True): _Exact,
}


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
) -> tuple[tuple[Array, Array], GainParameters]:
    """The batch loss `tune(objective="mean")` minimises and its gradient in `params`.

    **Arguments:**

    - `params`, `agents`: the `GainParameters` and the template agents.
    - `game`: the game.
    - `w0s`: disturbance states of shape `(B, N, q)`.
    - `method`: `"simulated"` (default): the mean simulated loss, through diffrax;
      `"exact"`: the mean exact loss at the same `w0s` (a quadratic game and `loss`
      `"ise"` or `"itse"`), as `tune` uses for quadratic games.
    - `t1`, `graphs`, `loss` and the solver options: as in `tune` (`graphs` a `Graph`
      or a `Graph.stack` batch).

    **Returns:** `((mean loss over the successful elements, number of failed
    elements), gradient)`. It is the compiled function `tune` runs at each step, so a
    call with `tune`'s structure and options reuses that compilation.
    """
    method = check.choice("method", method, ("simulated", "exact"))
    n_a = game.num_agents
    agents = agents.broadcast(n_a)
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
            params, agents, game, graph_batch, initial, _horizon(t1),
            jnp.asarray(loss == "itse"), "mean", None, w0s, None, None,
        )
        return (value, (quad.status != CONVERGED).astype(jnp.int32)), grads
    graph_batch = _draw_graphs(graphs, None, n_a)
    options["x_star"] = equilibrium_or_given(game, x_star, jnp.result_type(float))
    (value, (_, _, failed)), grads = _loss_and_grad(
        params,
        agents,
        game,
        w0s,
        jnp.ones(w0s.shape[0], w0s.dtype),
        graph_batch,
        loss_function(loss),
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
