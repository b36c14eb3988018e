"""`montecarlo`: one closed loop run from every disturbance $w(0) \\in \\mathcal{W}$ (and
on every graph of a family), in fixed-size chunks, with per-trajectory status."""

import dataclasses
import os
import time
from typing import Any, NamedTuple, Optional, Union

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike, RealScalarLike
from .._core.options import initial_conditions, InitialConditions, step_size_options
from .._core.progress import progress_bar, Stopwatch
from .._games.game import cost_values, equilibrium_or_given, Game, nash_equilibrium
from .._games.graph import check_graphs, Graph, with_canonical_edges
from .._games.network import GraphSchedule, LinkFailures, resolve_network
from .._games.sets import Ball, Box, live_entries, RandomGraphs, sample_w
from .._laws.agent import Agents
from .._loop import perturbed as perturbed
from .._loop.closed_loop import ClosedLoop, require_finite_field
from .._loop.communication import resolve_communication
from .._loop.noise import Noise
from .checkpoint import Checkpoint, Fingerprint, prepare_folder, versions
from .montecarlo_result import MonteCarloResult
from .noise_statistics import from_chunks
from .sharding import gather_chunks, num_local_devices, owned_chunks, process_layout
from .strategies import (
    fixed_graph_linear_maps,
    has_domain,
    METHODS,
    Problem,
    resolve_method,
    run_chunk,
    SUCCESS,
)


def montecarlo(
    game: Game,
    agents: Agents,
    W: Union[Box, Ball, ArrayLike],
    n: Optional[int] = None,
    *,
    t1: RealScalarLike,
    key: Optional[Array] = None,
    graphs: Union[None, Graph, RandomGraphs] = None,
    chunk_size: Optional[int] = None,
    checkpoint: Union[None, str, os.PathLike] = None,
    tol: float = 1e-3,
    num_saves: int = 201,
    method: str = "auto",
    solver: Optional[diffrax.AbstractSolver] = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    dt: Optional[RealScalarLike] = None,
    accuracy: Optional[float] = None,
    max_steps: int = 100_000,
    divergence_bound: Optional[float] = 1e6,
    x0: Optional[ArrayLike] = None,
    v0: Optional[ArrayLike] = None,
    xi0: Optional[ArrayLike] = None,
    estimates0: Optional[ArrayLike] = None,
    law0: Any = None,
    x_star: Optional[ArrayLike] = None,
    params: Any = None,
    devices: Optional[int] = None,
    keep_ne_error: bool = False,
    progress: bool = True,
    max_linear_size: int = 1024,
    noise: Optional[Noise] = None,
    plant_disturbance: Any = None,
    dt0: Optional[RealScalarLike] = None,
    adaptive: Optional[bool] = None,
    burn_in: Optional[RealScalarLike] = None,
    communication: Any = None,
    initial: Optional[InitialConditions] = None,
    stepsize_controller: Optional[diffrax.AbstractStepSizeController] = None,
) -> MonteCarloResult:
    """Run the closed loop of `game` and `agents` from `n` disturbances $w(0) \\in
    \\mathcal{W}$ (and on a family of graphs), and report every trajectory.

    **Arguments:**

    - `game`, `agents`: as for `simulate`.
    - `W`: the set of initial exosystem states: a `Box`, a `Ball` (sampled uniformly,
      `n` samples, `key` required), or an explicit array of shape `(n, N, q)`.
    - `n`: the number of trajectories (default: the length of an explicit `W`).
    - `t1`: the final time (the loop starts at 0).
    - `key`: PRNG key for sampling `W` (trajectory `i`'s $w(0)$ from
      `fold_in(fold_in(key, 0), i)`, so a run of `n` trajectories is the start of a
      longer one) and random graphs (trajectory `i`'s graph from
      `fold_in(fold_in(key, 1), i)`), so the *inputs* of trajectory `i` never depend
      on `n`, `chunk_size`, devices or processes. The *outputs* are bit-identical across chunk sizes, devices and
      processes for `method="linear"` and `"vmap"` (each trajectory is computed on
      its own; only the geometric-mean row of `envelope`, a sum over chunks, may
      differ in the last bits); with `"batched"` a chunk shares one step-size sequence, so a
      trajectory's result depends on the other trajectories of its chunk, within
      the solver tolerance (`rtol`, `atol`) but not bit for bit.
    - `graphs`: `None` (full information), one `Graph`, a stacked batch (`Graph.stack`;
      trajectory `i` runs on graph `i % G`), or `RandomGraphs(...)` (one seeded random
      connected graph per trajectory).
    - `chunk_size`: trajectories per compiled call (default: 4096, 16384 on the
      linear path and 64 for `"batched"` on CPU, measured faster there, or the
      smallest power of two that holds `n` when `n` is smaller), rounded up to a
      multiple of the devices with at least two trajectories per device; the last
      chunk is padded, so every chunk reuses one compilation, and so does every
      later run with as many trajectories or more. See `key` for what it may
      change.
    - `checkpoint`: a folder; each finished chunk is written there atomically, and a
      run restarted with the same arguments resumes from the finished chunks with
      bit-identical results. The folder is checked before anything runs; a chunk of
      another run, or a damaged one, raises `CheckpointError` naming the file (see
      `nejax._ensembles.checkpoint`).
    - `tol`: the NE-error level for `settling_time` and `converged`.
    - `num_saves`: equally spaced save times in $[0, t_1]$.
    - `method`: `"linear"` (exact: matrix exponential of the closed-loop matrix; needs
      an affine closed loop, i.e. a quadratic game, checked by a second difference at
      random states), `"vmap"` (`jax.vmap` over `diffeqsolve`: every trajectory its
      own step size and status), `"batched"` (one `diffeqsolve` whose state carries
      the chunk: one step size for the chunk, error norm the chunk's maximum, so
      results agree with `"vmap"` within the tolerance only; a chunk that fails is
      rerun with `"vmap"` so every trajectory gets its own status), or `"auto"`:
      `"linear"` when the closed loop is affine and its state has at most
      `max_linear_size` entries, else `"vmap"` for implicit solvers and `"batched"`
      for explicit ones (see `benchmarks/RESULTS.md` for the measurements behind this
      rule).
    - `solver`, `rtol`, `atol`, `max_steps`: the diffrax solve (default `Tsit5`).
    - `dt`: a fixed step for the ODE path (`diffrax.ConstantStepSize`, no error
      control: `rtol` and `atol` are then unused, and the error is the solver's
      truncation error at that step, which the user vouches for). `"auto"` then
      picks `"batched"` (or `"vmap"` for implicit solvers), never the exact linear
      path. The step is data: runs with other steps reuse the compilation. Noisy
      runs take `dt0` instead.
    - `accuracy`: choose the tolerance for this error instead of `rtol`/`atol`: the
      largest error accepted in the reported NE-error curves and final actions. The
      first chunk is solved at `rtol = atol = accuracy / 1000` as a reference and
      then at candidate tolerances (each solve reuses the one compilation: the
      tolerances are data) until its largest error against the reference lies in
      `[accuracy / 100, accuracy / 10]` or 6 candidates were tried; the run then uses
      the loosest candidate within `accuracy / 10` (`result.step` says which, and
      the error measured). The factor 10 is a margin for the other chunks, whose
      step sequences differ: a pilot, not a guarantee for every trajectory. It costs
      up to 7 extra solves of one chunk, and does nothing on the linear path, which
      is exact.
    - `divergence_bound`: as for `simulate`: a trajectory stops with status
      `"diverged"` once a state exceeds `divergence_bound * (1 + max|y(0)| +
      max|x*|)`, or `"left_domain"` once a cost turns NaN/inf; `None` turns it off.
      The linear path checks both at the save times (the costs only when they are
      NaN/inf at one of 16 random profiles around $x^*$, i.e. the game marks a
      domain: evaluating every cost at every save time costs more than the
      trajectories themselves).
    - `x0`, `v0`, `xi0`, `estimates0`: initial conditions shared by all trajectories
      (see `ClosedLoop.initial_state`); `xi0="zero_estimate"` starts every observer
      at a zero disturbance estimate, $\\xi_i(0) = -K_i v_i^{r-1}(0)$, as in
      `simulate`. `law0`: a law other than the paper's starts from it (see
      `simulate`).
    - `initial`: these initial conditions as one `nejax.InitialConditions` (fields
      `x`, `v`, `xi`, `estimates`, `law`), as for `simulate`; its `w` must be left
      out, since `W` gives every trajectory's $w(0)$.
    - `x_star`: the Nash equilibrium (default `game.nash_equilibrium()`); with
      `params`, one per parameter set, shape `(P, *profile)`.
    - `params`: a batch of game parameters, a pytree like `game.params` whose
      leaves have a leading axis `P`: trajectory `i` plays the game with parameters
      `params[i % P]` and its own Nash equilibrium (found for each set unless
      `x_star` is given), like `graphs` for a stacked batch of graphs. One
      compilation serves the whole sweep.
    - `devices`: local devices to shard each chunk over with `shard_map` (default
      all). With `jax.distributed.initialize`, chunks are shared between processes
      (chunk `c` on process `c % P`) and the results gathered on every process.
    - `keep_ne_error`: also return every trajectory's NE error over time.
    - `progress`: show a tqdm progress bar.
    - `max_linear_size`: the largest state `"auto"` sends to the linear path.
    - `noise`: a `nejax.Noise`: every trajectory is an SDE with its own Brownian
      motion, drawn from `fold_in(fold_in(key, 2), i)` for trajectory `i` (so it does
      not depend on `chunk_size`; `key` is then required), each solved on its own
      (`jax.vmap`; `method` must be `"auto"` or `"vmap"`, and is reported as
      `"sde"`), with `solver` defaulting to `diffrax.ShARK()` and the step rule of
      `simulate` (`dt0`, `adaptive`; see `nejax._loop.perturbed`). The result's
      `noise_statistics` (a `nejax.NoiseStatistics`) holds the mean-square NE error
      over time with its standard error, and the stationary RMS from `burn_in` on.
    - `plant_disturbance`: the disturbance that really acts on the plant, as for
      `simulate`: exosystems (one shared or one per agent), whose initial states `W`
      then are (shape `(n, N, q_p)`), or a callable `d(t)`, the same for every
      trajectory (pass `W=None` and `n`: the trajectories then differ by their noise
      only). Trajectories are solved one by one (`method` `"auto"` or `"vmap"`).
    - `dt0`: the fixed step of a noisy run (default: the rule of `nejax._loop.perturbed`),
      or the first step of an adaptive one.
    - `adaptive`: as for `simulate` (default: a fixed step with noise).
    - `burn_in`: with noise, the time from which `noise_statistics` averages the
      stationary mean square (default `t1 / 2`).
    - `communication`: sampled or event-triggered broadcasts (`nejax.Sampled`,
      `nejax.EventTriggered`), as for `simulate`: each trajectory is solved on its own
      (`method` `"auto"` or `"vmap"`), and `MonteCarloResult.messages` counts every
      agent's broadcasts in every trajectory.
    - `stepsize_controller`: the step rule as a diffrax controller, instead of
      `rtol`, `atol` and `adaptive`: `diffrax.PIDController(rtol=..., atol=...)`
      (its tolerances only, as for `simulate`) or `diffrax.ConstantStepSize()`, a
      fixed step: for the nominal ODE the step `dt` (which must then be given), with
      `noise` or `plant_disturbance` `adaptive=False` (the step `dt0`).

    **Returns:** a `MonteCarloResult`; `.summary()` gives quantiles, the worst $w(0)$
    and graph, and the fraction converged. A failing trajectory (diverged, step
    budget exhausted) is reported in its `status`, never dropped.
    """
    start = time.perf_counter()
    initial = initial_conditions(
        initial, with_w=False, x0=x0, v0=v0, xi0=xi0, estimates0=estimates0, law0=law0
    )
    loop = ClosedLoop(game, agents)  # checks the types and sizes of game and agents
    options = _checked_options(
        method=method, t1=t1, tol=tol, num_saves=num_saves, rtol=rtol, atol=atol,
        max_steps=max_steps, dt=dt, accuracy=accuracy, divergence_bound=divergence_bound,
        solver=solver, keep_ne_error=keep_ne_error, progress=progress,
        max_linear_size=max_linear_size, chunk_size=chunk_size, devices=devices, key=key,
        noise=noise, plant_disturbance=plant_disturbance, adaptive=adaptive,
        stepsize_controller=stepsize_controller,
    )
    run = _checked_run(
        game, agents, loop, options, initial, W=W, n=n, key=key, graphs=graphs, params=params,
        x_star=x_star, communication=communication, noise=noise,
        plant_disturbance=plant_disturbance, dt0=dt0, burn_in=burn_in,
        checkpoint=checkpoint,
    )
    # Everything above is a host-side check; from here on, things are traced.
    return _result(run, start)


@dataclasses.dataclass(frozen=True)
class _Options:
    """`montecarlo`'s options, checked on the host."""

    t1: float
    tol: float
    num_saves: int
    method: str  # as asked; `Problem.method` is the one chosen
    solver: diffrax.AbstractSolver
    rtol: float
    atol: float
    adaptive: Optional[bool]  # of a noisy run (`nejax._loop.perturbed`)
    dt: Optional[float]  # the fixed step of the ODE path
    accuracy: Optional[float]
    max_steps: int
    divergence_bound: Optional[float]
    max_linear_size: int
    chunk_size: Optional[int]
    num_devices: int
    keep_ne_error: bool
    progress: bool
    key_data: Any  # the checked `key`, or None


class _GraphFamily(NamedTuple):
    """The `graphs` argument resolved: its `mode` (none, fixed, stacked, random,
    schedule or failures), a representative graph (trajectory 0's for a time-varying
    network) and the key of random graphs or failure histories."""

    graphs: Any  # as given
    mode: str
    representative: Optional[Graph]
    key: Optional[np.ndarray]


@dataclasses.dataclass(frozen=True)
class _Samples:
    """Where the trajectories' $w(0)$ come from: an explicit array, or `n` draws
    from the set `W` (of the exosystem states `shape`, live entries `live`)."""

    W: Any
    explicit: Optional[np.ndarray]
    n: int
    key_data: Any
    shape: tuple
    live: Any

    def draw(self) -> np.ndarray:
        if self.explicit is not None:
            return self.explicit
        # Trajectory i's w(0) from fold_in(fold_in(key, 0), i).
        return sample_w(self.W, self.key_data, self.n, self.shape, self.live, salt=0)


@dataclasses.dataclass(frozen=True)
class _Run:
    """A run's arguments, checked on the host: what its `Problem` is built from, where
    its $w(0)$ come from and where its chunks are kept."""

    game: Game
    agents: Agents
    initial: InitialConditions
    params: Any
    x_star: Any
    options: _Options
    family: _GraphFamily
    samples: _Samples
    perturbation: Any  # `nejax._loop.perturbed.Perturbation`, or None
    communication: Any  # resolved (`nejax._loop.communication`), or None
    checkpoint_dir: Any


def _checked_options(
    *, method, t1, tol, num_saves, rtol, atol, max_steps, dt, accuracy,
    divergence_bound, solver, keep_ne_error, progress, max_linear_size, chunk_size,
    devices, key, noise, plant_disturbance, adaptive, stepsize_controller,
) -> _Options:
    """`montecarlo`'s options, checked, the step rule from `stepsize_controller` and
    the keyword forms."""
    rtol, atol, adaptive = _step_size(
        stepsize_controller, rtol, atol, adaptive, dt, noise, plant_disturbance
    )
    method = check.choice("method", method, METHODS)
    t1 = check.positive("t1", t1)
    tol = check.positive("tol", tol)
    num_saves = check.integer("num_saves", num_saves, minimum=2)
    rtol, atol = check.tolerances(rtol, atol)
    max_steps = check.integer("max_steps", max_steps, minimum=1)
    dt = _fixed_step(dt, t1, max_steps, method, noise, plant_disturbance)
    accuracy = _accuracy(accuracy, dt, noise, plant_disturbance)
    divergence_bound = check.optional_positive("divergence_bound", divergence_bound)
    solver = check.solver(solver) or (
        diffrax.ShARK() if noise is not None else diffrax.Tsit5()
    )
    if method == "batched" and isinstance(solver, diffrax.AbstractImplicitSolver):
        raise ValueError(
            "`method='batched'` with an implicit solver would build one Jacobian for "
            "the whole batch; use `method='vmap'` (or an explicit solver)."
        )
    if chunk_size is not None:
        chunk_size = check.integer("chunk_size", chunk_size, minimum=1)
    return _Options(
        t1=t1, tol=tol, num_saves=num_saves, method=method, solver=solver, rtol=rtol,
        atol=atol, adaptive=adaptive, dt=dt, accuracy=accuracy, max_steps=max_steps,
        divergence_bound=divergence_bound,
        max_linear_size=check.integer("max_linear_size", max_linear_size, minimum=0),
        chunk_size=chunk_size, num_devices=num_local_devices(devices),
        keep_ne_error=check.boolean("keep_ne_error", keep_ne_error),
        progress=check.boolean("progress", progress),
        key_data=None if key is None else check.prng_key("key", key),
    )


def _step_size(controller, rtol, atol, adaptive, dt, noise, plant_disturbance):
    """`(rtol, atol, adaptive)` from `stepsize_controller` and the keyword forms
    (`nejax._core.options.step_size_options`): the nominal ODE's fixed step is `dt`, a
    noisy run's is `adaptive=False`."""
    rtol, atol, adaptive = step_size_options(
        controller, rtol=rtol, atol=atol, adaptive=adaptive,
        default_rtol=1e-6, default_atol=1e-8,  # montecarlo's defaults
    )
    if controller is None or noise is not None or plant_disturbance is not None:
        return rtol, atol, adaptive
    if not adaptive and dt is None:
        raise ValueError(
            "`stepsize_controller=diffrax.ConstantStepSize()`: the fixed step of the "
            "nominal ODE is `dt`; pass `dt=...` (small enough to resolve the loop's "
            "fastest mode)."
        )
    if adaptive and dt is not None:
        raise ValueError(
            "`dt` fixes the step, but `stepsize_controller` is a "
            "`diffrax.PIDController` (an adaptive step); give one of them."
        )
    return rtol, atol, None  # what the keyword form passes: `dt` is the step rule


def _checked_run(
    game, agents, loop, options, initial, *, W, n, key, graphs, params, x_star,
    communication, noise, plant_disturbance, dt0, burn_in, checkpoint,
) -> _Run:
    """The run's graphs, communication, noise and plant disturbance and its $w(0)$,
    checked before anything runs."""
    family = _graph_family(graphs, game, options.key_data, options.t1)
    if options.dt is not None and family.mode in ("schedule", "failures"):
        raise ValueError(
            "`dt`: a fixed step would step across the switches of the time-varying "
            "`graphs`; drop `dt` (the adaptive step steps to every switch)."
        )
    talk = _communication(
        communication, game, agents, family.representative, options.t1, options.method,
        noise, plant_disturbance, options.dt,
    )
    # Noise and disturbance-model mismatch (`nejax._loop.perturbed`): checked here too.
    pert = _perturbation(
        game, agents, family.representative, noise, options.key_data,
        plant_disturbance, options.adaptive, dt0, burn_in, options.t1, options.method,
    )
    samples = _samples(loop, pert, W, n, key, options.key_data)
    return _Run(
        game=game, agents=agents, initial=initial, params=params, x_star=x_star,
        options=options, family=family, samples=samples, perturbation=pert,
        communication=talk,
        checkpoint_dir=None if checkpoint is None else prepare_folder(checkpoint, "checkpoint"),
    )


def _samples(loop: ClosedLoop, pert, W, n, key, key_data) -> _Samples:
    """Where the $w(0)$ come from, checked: `W` holds states of the agents' exosystems,
    or of the plant's with a mismatched `plant_disturbance` (none for a callable
    d(t))."""
    w_shape = (loop.game.num_agents, loop.plant.exosystem_size)
    w_live = live_entries(loop.plant.exosystem_sizes, w_shape[1])
    if pert is not None and pert.mismatch:
        w_shape = (loop.game.num_agents, pert.plant.state_size)
        w_live = live_entries(pert.plant.sizes, w_shape[1])
    if pert is not None and pert.plant.function is not None:
        explicit, n = _no_disturbance_states(W, n, w_shape)
    else:
        explicit, n = _disturbances(W, n, key, w_shape)
    return _Samples(W, explicit, n, key_data, w_shape, w_live)


def _result(run: _Run, start: float) -> MonteCarloResult:
    """Build the run's `Problem`, solve its chunks and assemble the result."""
    options, n = run.options, run.samples.n
    proc, _ = process_layout()
    show = options.progress and proc == 0
    # The bar exists from here, so that its clock includes the Nash equilibrium and
    # the compilation.
    bar = progress_bar(total=n, unit="traj", desc="montecarlo", enabled=show)
    watch = Stopwatch("nejax.montecarlo", "a chunk", enabled=show, write=bar.write)
    try:
        with watch:
            problem, rep_loop, chunk_size = _problem(run)
            bar.set_description(f"montecarlo ({problem.method})")
            w_all = run.samples.draw()
            step = _step_summary(problem)
            if options.accuracy is not None and problem.method in ("batched", "vmap"):
                problem, step = _match_accuracy(
                    problem, w_all, n, chunk_size, options.accuracy
                )
            ckpt = _checkpoint(run, rep_loop, problem, w_all, chunk_size)
            chunks = _run_chunks(
                problem, w_all, n, chunk_size, options.keep_ne_error, ckpt, bar
            )
    finally:
        bar.close()
    return _assemble(
        problem, chunks, n, chunk_size, w_all, run.family.graphs, run.family.key,
        time.perf_counter() - start, step,
    )


def _checkpoint(run: _Run, rep_loop, problem, w_all, chunk_size) -> Optional[Checkpoint]:
    """The run's `Checkpoint` (its chunks' folder and fingerprint), or None."""
    if run.checkpoint_dir is None:
        return None
    options = run.options
    fingerprinted = dict(
        n=run.samples.n, chunk_size=chunk_size, num_devices=options.num_devices,
        keep_ne_error=options.keep_ne_error,
    )
    return Checkpoint(
        run.checkpoint_dir,
        _fingerprint(rep_loop, problem, w_all, fingerprinted),
        _chunk_layout(problem, chunk_size, options.keep_ne_error),
        description=dict(
            fingerprinted, method=problem.method, t1=options.t1,
            num_saves=options.num_saves,
        ),
    )


def _problem(run: _Run) -> tuple[Problem, ClosedLoop, int]:
    """The `Problem` of a run (Nash equilibria found, strategy chosen) and its chunk
    size."""
    game, options, initial = run.game, run.options, run.initial
    rep_loop = ClosedLoop(game, run.agents, run.family.representative)
    template = rep_loop.initial_state(
        initial.x, v0=initial.v, xi0=initial.xi, estimates0=initial.estimates,
        law0=initial.law,
    )
    require_finite_field(rep_loop, template)
    dtype = template.actions.dtype
    param_batch, x_stars = _parameter_sweep(game, run.params, run.x_star, dtype)
    x_star = game.to_profile(x_stars[0])
    method = _strategy(run, rep_loop, template)
    chunk_size = _chunk_size(method, run.samples.n, options)

    def put(value):
        return None if value is None else check.to_device(value, dtype)

    problem = Problem(
        game=game,
        agents=run.agents,
        **_graph_fields(run.family, options.t1, dtype),
        param_batch=param_batch,
        template=template,
        x_stars=x_stars,
        ts=put(np.linspace(0.0, options.t1, options.num_saves)),
        tol=put(options.tol),
        method=method,
        solver=options.solver,
        rtol=put(options.rtol),
        atol=put(options.atol),
        max_steps=options.max_steps,
        num_devices=options.num_devices,
        divergence_bound=put(options.divergence_bound),
        check_domain=method != "linear" or has_domain(game, x_star, template),
        perturbation=run.perturbation,
        dt=put(options.dt),
        **_communication_fields(run.communication),
    )
    return problem, rep_loop, chunk_size


def _strategy(run: _Run, rep_loop: ClosedLoop, template) -> str:
    """The integration strategy of the run (`Problem.method`)."""
    if run.communication is not None:  # one segmented solve per trajectory
        return "vmap"
    if run.perturbation is not None:  # one SDE (or mismatched ODE) per trajectory
        return "sde" if run.perturbation.noise is not None else "vmap"
    options = run.options
    state_size = sum(int(np.size(leaf)) for leaf in jax.tree_util.tree_leaves(template))
    return resolve_method(
        options.method, rep_loop, template, options.solver, state_size,
        options.max_linear_size, fixed_step=options.dt is not None,
    )


def _chunk_size(method: str, n: int, options: _Options) -> int:
    """Trajectories per compiled call: `chunk_size`, or the default for `method`,
    rounded up to the devices."""
    chunk_size, num_devices = options.chunk_size, options.num_devices
    if chunk_size is None:
        # A size that does not depend on `n` (once `n` reaches it), so that runs of
        # any length share one compiled chunk; the last chunk is padded.
        largest = _default_chunk(method)
        chunk_size = min(largest, 1 << max(0, int(n - 1).bit_length()))
    # A whole number of trajectories per device, and at least two: XLA compiles a batch
    # of one to a different program, whose roundoff differs in the last digits.
    chunk_size = max(2, -(-chunk_size // num_devices)) * num_devices
    num_chunks = -(-n // chunk_size)
    _, nproc = process_layout()
    if num_chunks < nproc:
        raise ValueError(
            f"{nproc} processes but only {num_chunks} chunk(s); lower `chunk_size` to at "
            f"most {max(1, n // nproc)}."
        )
    return chunk_size


def _graph_fields(family: _GraphFamily, t1: float, dtype) -> dict:
    """The `Problem` fields of the graph family."""
    mode, graphs = family.mode, family.graphs
    if mode in ("fixed", "stacked"):
        graph = with_canonical_edges(graphs)
    else:
        graph = {"schedule": family.representative, "failures": graphs}.get(mode)
    return dict(
        graph=graph,
        failure_capacity=graphs.capacity(t1) if mode == "failures" else 0,
        graph_mode=mode,
        edge_probability=check.to_device(
            graphs.edge_probability if mode == "random" else 0.0, dtype
        ),
        graph_key=None if family.key is None else jnp.asarray(family.key),
    )


def _communication_fields(talk) -> dict:
    """The `Problem` fields of the communication model (`nejax._loop.communication`)."""
    return dict(
        communication=None if talk is None else talk[0],
        # No message times are kept, so periods and thresholds share one program.
        message_capacity=0,
        event_triggered=False if talk is None else talk[2],
    )


# On CPU a batched chunk of 64 trajectories had 1.7-1.8x the throughput of 1024
# (`benchmarks/chunk_size.py`, RESULTS.md).
BATCHED_CPU_CHUNK = 64


def _default_chunk(method: str) -> int:
    """The largest chunk `montecarlo` makes by default for `method`."""
    if method == "linear":
        return 16384
    if method == "batched" and jax.default_backend() == "cpu":
        return BATCHED_CPU_CHUNK
    return 4096


def _run_chunks(problem, w_all, n, chunk_size, keep_ne_error, ckpt, bar) -> dict:
    """This process's chunks (from the checkpoint or computed), then every process's."""
    num_chunks = -(-n // chunk_size)
    maps = None
    if problem.method == "linear" and not problem.varying:
        maps = fixed_graph_linear_maps(problem)
    local: dict[int, dict[str, np.ndarray]] = {}
    for c in owned_chunks(num_chunks):
        lo, hi = c * chunk_size, min(n, (c + 1) * chunk_size)
        loaded = ckpt.load(c) if ckpt is not None else None
        if loaded is None:
            loaded = _chunk(problem, w_all, lo, hi, chunk_size, maps)
            if not keep_ne_error:
                del loaded["ne_error"]
            if ckpt is not None:
                ckpt.save(c, loaded)
        local[c] = loaded
        bar.update(hi - lo)
    return gather_chunks(local, num_chunks)


def _communication(communication, game, agents, rep_graph, t1, method, noise, plant_disturbance, dt):
    """The resolved communication model (`nejax._loop.communication`), or None."""
    if communication is None:
        return None
    talk = resolve_communication(communication, ClosedLoop(game, agents, rep_graph), 0.0, t1)
    if talk is None:
        return None
    if method not in ("auto", "vmap"):
        raise ValueError(
            f"`communication` solves each trajectory on its own: `method` must be "
            f"'auto' or 'vmap', got {method!r}."
        )
    if noise is not None or plant_disturbance is not None:
        raise ValueError(
            "`communication` with `noise` or `plant_disturbance` is not supported: a "
            "held sample of white broadcast noise has no finite variance; run the "
            "noisy loop with continuous communication."
        )
    if dt is not None:
        raise ValueError(
            "`dt`: with `communication` the solve restarts at every message with an "
            "adaptive step; drop `dt`."
        )
    return talk


def _fixed_step(dt, t1, max_steps, method, noise, plant_disturbance) -> Optional[float]:
    """The checked fixed step `dt` of the nominal ODE path, or None."""
    if dt is None:
        return None
    dt = check.positive("dt", dt)
    if noise is not None or plant_disturbance is not None:
        raise ValueError(
            "`dt` fixes the step of the nominal ODE path; a run with `noise` or a "
            "`plant_disturbance` takes its step from `dt0` (and `adaptive`)."
        )
    if method == "linear":
        raise ValueError(
            "`dt` fixes the step of an ODE solve, but `method='linear'` is exact and "
            "has no step; drop `dt`, or pass `method='batched'` or `'vmap'`."
        )
    if dt > t1:
        # diffrax would clip the step to the horizon: one step of t1, not of `dt`, and
        # the result would report a step the solve never took.
        raise ValueError(
            f"`dt`={dt:g} is longer than the horizon `t1`={t1:g}: the solve would take "
            "a single step of t1, not the step asked. Pass `dt` <= `t1`, small enough "
            "to resolve the loop's fastest mode."
        )
    steps = int(np.ceil(t1 / dt * (1 - 1e-12)))
    if steps > max_steps:
        raise ValueError(
            f"`dt`={dt:g} needs {steps} steps to reach `t1`={t1:g}, more than "
            f"`max_steps`={max_steps}; raise `max_steps` or the step."
        )
    return dt


def _accuracy(accuracy, dt, noise, plant_disturbance) -> Optional[float]:
    """The checked `accuracy` target, or None."""
    if accuracy is None:
        return None
    accuracy = check.positive("accuracy", accuracy)
    if not 1e-10 <= accuracy <= 1e-1:
        raise ValueError(
            f"`accuracy` must lie in [1e-10, 0.1], got {accuracy:g}: its reference "
            "solve runs 1000x tighter, and float64 solves do not get reliably below "
            "1e-13."
        )
    if dt is not None:
        raise ValueError(
            "`accuracy` chooses the tolerance of an adaptive solve; with a fixed step "
            "`dt` there is none: drop one of them."
        )
    if noise is not None or plant_disturbance is not None:
        raise ValueError(
            "`accuracy` is for the nominal ODE path; a run with `noise` or a "
            "`plant_disturbance` sets its step with `dt0` (and `adaptive`)."
        )
    return accuracy


def _step_summary(problem: Problem) -> Optional[dict]:
    """`MonteCarloResult.step` of a run whose step rule was not tuned."""
    if problem.method not in ("batched", "vmap"):
        return None
    if problem.dt is not None:
        return dict(dt=float(problem.dt))
    return dict(rtol=float(problem.rtol), atol=float(problem.atol))


ACCURACY_MARGIN = 10.0


def _match_accuracy(problem, w_all, n, chunk_size, accuracy) -> tuple[Problem, dict]:
    """`problem` with `rtol = atol` chosen so that the first chunk's outputs (NE-error
    curves and final actions) are within `accuracy` of a solve 1000x tighter."""
    hi = min(n, chunk_size)
    dtype = problem.ts.dtype

    def with_tolerance(tol):
        tolerance = check.to_device(tol, dtype)
        return dataclasses.replace(problem, rtol=tolerance, atol=tolerance)

    def outputs(tol):
        out = _chunk(with_tolerance(tol), w_all, 0, hi, chunk_size, None)
        ok = (out["result"][:hi] == SUCCESS) & (out["outcome"][:hi] == 0)
        return out, ok

    # The other chunks take other step sequences: without a margin the whole run's
    # error measured 3-8x the accuracy asked (`benchmarks/accuracy.py`).
    target = accuracy / ACCURACY_MARGIN
    ref, ref_ok = outputs(accuracy * 1e-3)
    tol, tried = target, {}
    for _ in range(6):
        out, ok = outputs(tol)
        live = ok & ref_ok
        if not np.any(live):
            break
        tried[tol] = max(
            float(np.max(np.abs(out[k][:hi][live] - ref[k][:hi][live])))
            for k in ("ne_error", "final_actions")
        )
        if 0.1 * target <= tried[tol] <= target:
            break
        met = [t for t, error in tried.items() if error <= target]
        failed = [t for t, error in tried.items() if error > target]
        if met and failed:  # bracketed: bisect in log space
            tol = float(np.sqrt(max(met) * min(failed)))
        else:  # the global error is roughly proportional to the tolerance
            ratio = 0.5 * target / max(tried[tol], 1e-300)
            tol = float(np.clip(tol * ratio, tol / 1e3, min(tol * 1e3, 1e-2)))
        if any(np.isclose(tol, t, rtol=1e-2, atol=0.0) for t in tried):
            break
    met = [t for t, error in tried.items() if error <= target]
    # The loosest tolerance that met the target, else the tightest one tried.
    tol = max(met) if met else min(tried, default=accuracy * 1e-3)
    step = dict(
        rtol=tol, atol=tol, accuracy=accuracy, measured_error=tried.get(tol, float("nan"))
    )
    return with_tolerance(tol), step


def _disturbances(W, n, key, w_shape) -> tuple[Optional[np.ndarray], int]:
    """`(explicit w(0) array or None, n)` after checking `W`, `n` and `key`."""
    if isinstance(W, (Box, Ball)):
        if n is None:
            raise ValueError(
                "`n` is required when `W` is a `Box` or a `Ball`: how many w(0) to draw."
            )
        n = check.integer("n", n, minimum=1)
        if key is None:
            raise ValueError(
                "`key` is required to sample `W`; pass `key=jax.random.key(0)`."
            )
        bounds = (("low", W.low), ("high", W.high)) if isinstance(W, Box) else (
            ("center", W.center),
        )
        for name, bound in bounds:
            try:
                ok = np.broadcast_shapes(bound.shape, w_shape) == w_shape
            except ValueError:
                ok = False
            if not ok:
                raise ValueError(
                    f"`W`: `{name}` has shape {bound.shape}, which does not broadcast to "
                    f"the exosystem-state shape (N, q) = {w_shape}."
                )
        return None, n
    if isinstance(W, (str, bytes)) or W is None:
        raise TypeError(
            "`W` must be a `nejax.Box`, a `nejax.Ball` or an array of w(0) of shape "
            f"(n, N, q) = (n, {w_shape[0]}, {w_shape[1]}); got {W!r}."
        )
    explicit = check.finite_array("W", W)
    if explicit.ndim != 3 or explicit.shape[1:] != w_shape or explicit.shape[0] < 1:
        raise ValueError(
            f"`W` as an array must have shape (n, N, q) = (n, {w_shape[0]}, "
            f"{w_shape[1]}) with n >= 1, got {explicit.shape}."
        )
    if n is not None:
        n = check.integer("n", n, minimum=1)
        if n != explicit.shape[0]:
            raise ValueError(
                f"`n`={n} but `W` holds {explicit.shape[0]} disturbances; drop `n` or "
                "pass matching sizes."
            )
    if key is not None:
        check.prng_key("key", key)
    return explicit, explicit.shape[0]


def _perturbation(
    game, agents, rep_graph, noise, key_data, plant_disturbance, adaptive, dt0,
    burn_in, t1, method,
):
    """The run's `nejax._loop.perturbed.Perturbation` (noise, plant disturbance, step), or
    `None` for the nominal loop: host-side checks only."""
    if noise is None and plant_disturbance is None:
        for name, value in (("dt0", dt0), ("burn_in", burn_in)):
            if value is not None:
                raise ValueError(
                    f"`{name}` is for noisy runs (`noise=`) and runs with a "
                    "`plant_disturbance`; drop it for the nominal loop."
                )
    loop = ClosedLoop(game, agents, rep_graph)
    if noise is not None:
        if burn_in is None:
            burn_in = 0.5 * t1
        burn_in = check.real("burn_in", burn_in, minimum=0.0)
        if not burn_in < t1:
            raise ValueError(
                f"`burn_in` must be < `t1` = {t1:g}, got {burn_in:g}: the stationary "
                "statistics average over [burn_in, t1]."
            )
    elif burn_in is not None:
        raise ValueError("`burn_in` sets the window of the noise statistics: pass `noise`.")
    pert = perturbed.perturbation(
        loop, noise=noise, key=key_data, plant_disturbance=plant_disturbance,
        adaptive=adaptive, dt0=dt0, burn_in=burn_in,
    )
    if pert is not None and method not in ("auto", "vmap"):
        raise ValueError(
            f"`method={method!r}` is for the nominal closed loop; with `noise` or a "
            "`plant_disturbance` every trajectory is solved on its own: use "
            "`method='auto'` or `'vmap'`."
        )
    return pert


def _no_disturbance_states(W, n, w_shape) -> tuple[np.ndarray, int]:
    """With a callable `plant_disturbance` there is no exosystem state to sample."""
    if W is not None:
        raise ValueError(
            "`W`: a callable `plant_disturbance` d(t) has no exosystem state to sample; "
            "pass `W=None` and `n` (the trajectories then differ by their noise only)."
        )
    if n is None:
        raise ValueError("`n` is required with `W=None`: how many trajectories to run.")
    n = check.integer("n", n, minimum=1)
    return np.zeros((n,) + w_shape), n


def _parameter_sweep(game: Game, params, x_star, dtype):
    """`(params batch or None, Nash equilibria (P, n))` for `montecarlo(params=...)`."""
    if params is None:
        return None, game.to_flat(equilibrium_or_given(game, x_star, dtype))[None]
    if game.params is None:
        raise ValueError(
            "`params` is a batch of game parameters, but the game takes none; build it "
            "with `nejax.Game(cost, ..., params=...)` and a cost `cost(i, x, params)`."
        )
    leaves = jax.tree_util.tree_leaves(params)
    want = jax.tree_util.tree_structure(game.params)
    if jax.tree_util.tree_structure(params) != want or not leaves:
        raise ValueError(
            f"`params` must have the structure of `game.params` ({want}) with a leading "
            "batch axis on every leaf."
        )
    host = jax.tree_util.tree_map(lambda a: check.finite_array("params", a), params)
    sizes = {a.shape[0] if a.ndim else None for a in jax.tree_util.tree_leaves(host)}
    shapes_ok = all(
        a.ndim == b.ndim + 1 and a.shape[1:] == b.shape
        for a, b in zip(jax.tree_util.tree_leaves(host), jax.tree_util.tree_leaves(game.params))
    )
    if len(sizes) != 1 or None in sizes or not shapes_ok:
        raise ValueError(
            "`params`: every leaf needs a leading batch axis of one common size P on top "
            "of the shape of the matching leaf of `game.params`."
        )
    count = sizes.pop()
    if count < 1:
        raise ValueError(
            "`params` holds no parameter set (its leading batch axis has size 0); pass "
            "at least one, or `params=None` for the game's own `game.params`."
        )
    like = jax.tree_util.tree_map(lambda a, b: check.to_device(a, b.dtype), host, game.params)

    def game_with(k):
        one = jax.tree_util.tree_map(lambda a: a[k], like)
        return eqx.tree_at(lambda g: g.params, game, one)

    games = [game_with(k) for k in range(count)]
    if x_star is None:
        stars = [game.to_flat(nash_equilibrium(g)) for g in games]
    else:
        given = check.finite_array("x_star", x_star)
        if given.shape != (count,) + game.profile_shape:
            raise ValueError(
                f"`x_star` with `params` must hold one equilibrium per parameter set, "
                f"shape {(count,) + game.profile_shape}, got {given.shape}."
            )
        stars = [game.to_flat(jnp.asarray(x, dtype)) for x in given]
    return like, jnp.stack(stars).astype(dtype)


def _graph_family(graphs, game: Game, key_data, t1: float) -> _GraphFamily:
    """The `graphs` argument resolved (for a time-varying network: its form over
    $[0, t_1]$, trajectory 0's history)."""
    if graphs is None:
        return _GraphFamily(graphs, "none", None, None)
    if isinstance(graphs, (GraphSchedule, LinkFailures)):
        if graphs.num_nodes != game.num_agents:
            raise ValueError(
                f"`graphs`: the {type(graphs).__name__} has {graphs.num_nodes} nodes but "
                f"the game has {game.num_agents} agents; use graphs with one node per agent."
            )
        if isinstance(graphs, GraphSchedule):
            return _GraphFamily(graphs, "schedule", graphs.resolve(0.0, t1), None)
        if key_data is None:
            raise ValueError(
                "`key` is required with `LinkFailures`; pass `key=jax.random.key(0)`."
            )
        failure_key = np.asarray(jax.random.fold_in(key_data, 3)).astype(np.uint32)
        rep = resolve_network(graphs, 0.0, t1, key_data)
        return _GraphFamily(graphs, "failures", rep, failure_key)
    if isinstance(graphs, RandomGraphs):
        if key_data is None:
            raise ValueError(
                "`key` is required with `RandomGraphs`; pass `key=jax.random.key(0)`."
            )
        graph_key = np.concatenate(
            [np.asarray(jax.random.fold_in(key_data, 1)), [game.num_agents]]
        ).astype(np.uint32)
        return _GraphFamily(graphs, "random", Graph.ring(game.num_agents), graph_key)
    if not isinstance(graphs, Graph):
        raise TypeError(
            "`graphs` must be None, a `nejax.Graph`, a stacked `Graph` "
            f"(`Graph.stack`) or `nejax.RandomGraphs`, got {type(graphs).__name__}."
        )
    if graphs.adjacency.ndim not in (2, 3):
        raise ValueError("`graphs` must be one graph or a stacked batch (`Graph.stack`).")
    check_graphs(graphs, game.num_agents)
    if graphs.adjacency.ndim == 2:
        return _GraphFamily(graphs, "fixed", graphs, None)
    return _GraphFamily(graphs, "stacked", Graph(np.asarray(graphs.adjacency)[0]), None)


def _chunk(problem: Problem, w_all, lo, hi, chunk_size, maps) -> dict[str, np.ndarray]:
    idx = np.arange(lo, lo + chunk_size)
    valid = idx < hi
    idx = np.minimum(idx, hi - 1)
    args = (jnp.asarray(idx), jnp.asarray(w_all[idx]), jnp.asarray(valid), maps)
    per, per_chunk = run_chunk(problem, *args)
    failed = (np.asarray(per["result"]) != SUCCESS) | (np.asarray(per["outcome"]) != 0)
    if problem.method == "batched" and bool(np.any(failed)):
        # One shared step size: a single bad trajectory fails the whole solve. Rerun
        # the chunk trajectory by trajectory so that only the bad ones are reported.
        per, per_chunk = run_chunk(dataclasses.replace(problem, method="vmap"), *args)
    out = {k: np.asarray(v) for k, v in per.items()}
    out.update({"chunk_" + k: np.asarray(v) for k, v in per_chunk.items()})
    return out


def _chunk_layout(problem: Problem, chunk_size: int, keep_ne_error: bool) -> dict:
    """`{name: (shape, dtype kind)}` of the arrays of one saved chunk."""
    B, T = chunk_size, problem.ts.shape[0]
    profile = problem.game.profile_shape
    layout = {
        "final_ne_error": ((B,), "f"),
        "settling_time": ((B,), "f"),
        "peak_ne_error": ((B,), "f"),
        "final_consensus_error": ((B,), "f"),
        "final_actions": ((B,) + profile, "f"),
        "result": ((B,), "i"),
        "outcome": ((B,), "i"),
        "lambda2": ((B,), "f"),
        "chunk_env_min": ((T,), "f"),
        "chunk_env_max": ((T,), "f"),
        "chunk_env_logsum": ((T,), "f"),
        "chunk_env_count": ((T,), "i"),
        "chunk_worst_key": ((), "f"),
        "chunk_worst_curve": ((T,), "f"),
    }
    if keep_ne_error:
        layout["ne_error"] = ((B, T), "f")
    if problem.communication is not None:
        layout["messages"] = ((B, problem.game.num_agents), "i")
    if problem.perturbation is not None and problem.perturbation.noise is not None:
        layout.update(
            stationary_mean_square=((B,), "f"),
            chunk_ms_sum=((T,), "f"),
            chunk_ms_sq_sum=((T,), "f"),
            chunk_ms_count=((T,), "i"),
        )
    return layout


def _fingerprint(loop: ClosedLoop, problem: Problem, w_all, run: dict) -> str:
    """What the results depend on: the jaxprs of the vector field and of the costs
    (their operations and captured constants), every array of the problem, the solve
    options, the w(0) samples and the package versions."""
    fp = Fingerprint()
    template = problem.template
    fp.add_jaxpr("vector_field", jax.make_jaxpr(lambda y: loop.vector_field(0.0, y))(template))
    x = problem.game.to_profile(problem.x_stars[0])
    fp.add_jaxpr("costs", jax.make_jaxpr(lambda x: cost_values(problem.game, x))(x))
    pert = problem.perturbation  # its arrays (noise, plant, key, step) are leaves below
    if pert is not None and pert.plant.function is not None:
        t = np.zeros((), problem.ts.dtype)
        fp.add_jaxpr("plant_disturbance", jax.make_jaxpr(pert.plant.function)(t))
    leaves = jax.tree_util.tree_leaves_with_path(problem)
    for path, leaf in leaves:
        if isinstance(leaf, (jax.Array, np.ndarray)):
            fp.add_array(jax.tree_util.keystr(path), leaf)
    fp.add_array("w0", w_all)
    fp.add_options(
        "options",
        dict(
            run,
            structure=str(jax.tree_util.tree_structure(problem)),
            solver=problem.solver,
            versions=versions(),
        ),
    )
    return fp.hexdigest()


def _assemble(problem, chunks, n, chunk_size, w_all, graphs, graph_key, wall, step=None):
    num_chunks = len(chunks)
    order = range(num_chunks)
    per_names = [k for k in chunks[0] if not k.startswith("chunk_")]
    per = {}
    for name in per_names:
        parts = []
        for c in order:
            lo, hi = c * chunk_size, min(n, (c + 1) * chunk_size)
            parts.append(chunks[c][name][: hi - lo])
        per[name] = np.concatenate(parts)
    env_min = np.min(np.stack([chunks[c]["chunk_env_min"] for c in order]), axis=0)
    env_max = np.max(np.stack([chunks[c]["chunk_env_max"] for c in order]), axis=0)
    logsum = sum(chunks[c]["chunk_env_logsum"] for c in order)
    count = sum(chunks[c]["chunk_env_count"] for c in order)
    with np.errstate(invalid="ignore", divide="ignore"):
        geo = np.exp(logsum / count)
    keys = np.array([chunks[c]["chunk_worst_key"] for c in order])
    worst_chunk = int(np.argmax(keys))
    noise_statistics = None
    if "stationary_mean_square" in per:
        noise_statistics = from_chunks(
            problem.ts, [chunks[c] for c in order], per.pop("stationary_mean_square"),
            problem.perturbation.burn_in,
        )
    return MonteCarloResult(
        w0=w_all,
        final_ne_error=per["final_ne_error"],
        settling_time=per["settling_time"],
        peak_ne_error=per["peak_ne_error"],
        final_consensus_error=per["final_consensus_error"],
        final_actions=per["final_actions"],
        result=per["result"],
        outcome=per["outcome"],
        lambda2=per["lambda2"],
        ts=np.asarray(problem.ts),
        envelope=np.stack([env_min, geo, env_max]),
        worst_ne_error=chunks[worst_chunk]["chunk_worst_curve"],
        ne_error=per.get("ne_error"),
        tol=float(problem.tol),
        method=problem.method,
        graphs=graphs,
        graph_key=graph_key,
        wall_time=float(wall),
        noise_statistics=noise_statistics,
        step=step,
        messages=per.get("messages"),
    )
