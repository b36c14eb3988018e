"""`simulate`: integrate a closed loop with diffrax."""

import dataclasses
import functools
from typing import Any, Optional

import diffrax
import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike, RealScalarLike
from .._core.options import initial_conditions, InitialConditions, step_size_options
from .._core.program import program
from .._core.progress import announce_compilation, compile_in_background, Stopwatch
from .._core.validate import is_traced
from .._games.game import equilibrium_or_given, Game, nash_equilibrium
from .._games.graph import Graph
from .._games.network import GraphSchedule, LinkFailures, resolve_network
from .._laws.law import AbstractLaw
from . import perturbed as perturbed
from .closed_loop import (
    ClosedLoop,
    initial_actions_ok,
    LoopState,
    require_finite_field,
    state_scale,
    stop_conditions,
)
from .communication import communicating_solve, resolve_communication
from .noise import Noise
from .solution import (
    outcome_code,
    Solution,
    solution_from_plain,
    solution_from_states,
    solution_to_plain,
)


def simulate(
    game: Game,
    agents: AbstractLaw,
    *,
    t1: RealScalarLike,
    graph: Optional[Graph] = None,
    x0: Optional[ArrayLike] = None,
    v0: Optional[ArrayLike] = None,
    xi0: Optional[ArrayLike] = None,
    estimates0: Optional[ArrayLike] = None,
    w0: Optional[ArrayLike] = None,
    law0: Any = None,
    t0: RealScalarLike = 0.0,
    ts: Optional[ArrayLike] = None,
    num_saves: int = 201,
    solver: Optional[diffrax.AbstractSolver] = None,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    dt0: Optional[RealScalarLike] = None,
    max_steps: int = 100_000,
    x_star: Optional[ArrayLike] = None,
    adjoint: Optional[diffrax.AbstractAdjoint] = None,
    throw: bool = True,
    divergence_bound: Optional[float] = 1e6,
    progress: bool = False,
    noise: Optional[Noise] = None,
    key: Optional[Array] = None,
    plant_disturbance: Any = None,
    adaptive: Optional[bool] = None,
    communication: Any = None,
    initial: Optional[InitialConditions] = None,
    stepsize_controller: Optional[diffrax.AbstractStepSizeController] = None,
) -> Solution:
    """Simulate the closed loop of `game` and `agents` from $t_0$ to $t_1$.

    **Arguments:**

    - `game`, `agents`: the game and the agents' dynamics.
    - `t1`: the final time.
    - `graph`: the communication graph for partial information; `None` (default) for
      full information. A `nejax.GraphSchedule` switches between graphs, a
      `nejax.LinkFailures` draws a failure history from `key` (`fold_in(key, 3)`); the
      solver then steps to every switch, never across one (`nejax._games.network`).
    - `x0`, `v0`, `xi0`, `estimates0`, `w0`: initial conditions, zero by default; see
      `ClosedLoop.initial_state` for their shapes. `xi0="zero_estimate"` starts every
      observer at a zero disturbance estimate, $\\xi_i(0) = -K_i v_i^{r-1}(0)$; the
      default $\\xi(0) = 0$ is one only when the top states $v_i^{r-1}(0)$ are zero
      (order-1 agents: the actions). `w0` is the unknown initial state
      $w(0)$ of the exosystems: shape `(N, q)`, row `i` agent `i`'s $w_i(0)$ with
      `q` the largest exosystem size (rows of smaller exosystems zero-padded), or a
      list of `N` arrays of sizes $q_i$ (padded for you).
    - `law0`: the initial conditions of a law other than the paper's (its
      `nejax.AbstractLaw.init` reads them; `xi0` and `estimates0` are the paper's).
    - `initial`: the initial conditions as one `nejax.InitialConditions`, whose
      fields `x`, `v`, `xi`, `estimates`, `w`, `law` are `x0`, `v0`, `xi0`,
      `estimates0`, `w0`, `law0`; a value given both ways is a `ValueError`.
    - `t0`: the initial time.
    - `ts`: save times (default `num_saves` equally spaced times in $[t_0, t_1]$).
    - `solver`: any diffrax solver (default `diffrax.Tsit5()`, which every scenario
      uses, the OSNR loops included: their step is set by the pilot tones, not by
      stiffness: in `benchmarks/osnr_solver.py` `diffrax.Kvaerno5()` took as many or
      more steps, 12-20x the run time, and was less accurate at the same tolerance;
      keep implicit solvers for loops that are stiff).
    - `rtol`, `atol`: tolerances of the PID step-size controller.
    - `dt0`: the initial step (default: chosen by diffrax).
    - `max_steps`: the step budget.
    - `x_star`: the Nash equilibrium for `ne_error` (default: `game.nash_equilibrium()`).
    - `adjoint`: diffrax adjoint for gradients (default
      `diffrax.RecursiveCheckpointAdjoint()`: exact gradients of the discretised solve).
    - `throw`: raise on solver failure (a `RuntimeError` naming the status; inside
      `jit`/`vmap`, diffrax's runtime error); `False` reports it in `Solution.result`,
      which is what a `vmap`-ped batch wants.
    - `divergence_bound`: the solve stops early, with `Solution.status` `"diverged"`,
      once a state exceeds `divergence_bound * (1 + max|y(0)| + max|x*|)` in absolute
      value or turns non-finite; it also stops, with status `"left_domain"`, once a
      cost is NaN or inf at the actions (a cost marks its domain that way, e.g.
      `jnp.where(P0 - jnp.sum(x) > 0, J, jnp.nan)`). Saves after the stop are `inf`,
      and in a `vmap`-ped batch only that element is marked. `None` turns both checks
      off. Neither raises, whatever `throw` says.
    - `progress`: say when the closed loop is being compiled (a first call; later
      calls with the same structure reuse it) and report compile and run times.
    - `noise`: a `nejax.Noise`: white noise on the measured gradients, the exchanged
      estimates and the inputs, which makes the closed loop an SDE with additive noise
      (`nejax._loop.perturbed`). `solver` then defaults to `diffrax.ShARK()` and the step
      is fixed: `dt0` if given (rounded down so that the uniform save times are
      steps), else chosen from the loop's fastest rate (see `nejax._loop.perturbed`).
      `None` (default): the ODE.
    - `key`: the PRNG key of the Brownian motion (a `diffrax.VirtualBrownianTree`),
      required with `noise`: the same key gives the same noise path; and of the
      failure history with a `nejax.LinkFailures` graph.
    - `plant_disturbance`: the disturbance that really acts on the plant, when it
      differs from the agents' model (`nejax._loop.mismatch`): an `Exosystem` (shared) or
      one per agent, whose state `w0` then is (shape `(N, q_p)`), or a callable
      `d(t)` returning the game's profile shape (`w0` must then be left out). The
      agents keep their internal model. `None` (default): the model's own
      $D_i e^{S_i t} w_i(0)$.
    - `adaptive`: with `noise` or `plant_disturbance`, `True` for a PID-controlled
      step (`rtol`, `atol`; for SDEs read the caveats in `nejax._loop.perturbed`), `False`
      for a fixed step; default: fixed with noise, adaptive without.
    - `stepsize_controller`: the step rule as a diffrax controller, instead of
      `rtol`, `atol` and `adaptive`: `diffrax.PIDController(rtol=..., atol=...)`
      (its tolerances only; another field, e.g. `pcoeff`, is a `ValueError`: nejax
      sets the jump times of a switching graph itself), or, with `noise` or
      `plant_disturbance`, `diffrax.ConstantStepSize()` (`adaptive=False`: the step
      is `dt0` or the rule of `nejax._loop.perturbed`). The nominal loop has no fixed
      step: `ConstantStepSize` without `noise` or `plant_disturbance` is a
      `ValueError`.

    - `communication`: how often the agents broadcast over the graph: `None`
      (default) continuously, as in the paper; `nejax.Sampled(h)` at a period,
      `nejax.EventTriggered(threshold, min_interval=...)` when the change since the
      last message reaches a threshold (`nejax._loop.communication`). `Solution.messages`
      and `Solution.broadcast_times` then count them. Not with `noise` or
      `plant_disturbance`; reverse-mode `jax.grad` works (event times are located by
      root finding, and the gradient holds the sequence of senders fixed).

    **Returns:** a `Solution`. Compiled once per game, agents structure, graph
    structure and solver; `jax.jit`, `jax.vmap` (over `w0`, `x0`, graphs) and
    `jax.grad` (through `agents.K`, `agents.coefficients`) all work.
    """
    initial = initial_conditions(
        initial, with_w=True, x0=x0, v0=v0, xi0=xi0, estimates0=estimates0, w0=w0,
        law0=law0,
    )
    rtol, atol, adaptive = _step_size(
        stepsize_controller, rtol, atol, adaptive, noise, plant_disturbance
    )
    span_traced = is_traced((t0, t1))
    t0, t1 = check.time_span(t0, t1)
    graph, key = _network(graph, key, noise, t0, t1, span_traced)
    loop = ClosedLoop(game, agents, graph)
    talk = _communication(
        communication, loop, t0, t1, span_traced, noise, plant_disturbance, key
    )
    settings = _checked_settings(
        t0, t1, span_traced, ts=ts, num_saves=num_saves, rtol=rtol, atol=atol,
        dt0=dt0, max_steps=max_steps, solver=solver, adjoint=adjoint, throw=throw,
        progress=progress, divergence_bound=divergence_bound, noisy=noise is not None,
    )
    y0, solve, start = _start(
        loop, initial, noise=noise, key=key, plant_disturbance=plant_disturbance,
        adaptive=adaptive,
    )
    if x_star is not None:
        x_star = equilibrium_or_given(game, x_star, y0.actions.dtype)
    settings = settings.on_device(y0.actions.dtype)
    if talk is not None:
        return _simulate_communicating(loop, y0, x_star, talk, settings)
    return _simulate_continuous(solve, loop, start, y0, x_star, settings)


def _step_size(controller, rtol, atol, adaptive, noise, plant_disturbance):
    """`(rtol, atol, adaptive)` from `stepsize_controller` and the keyword forms
    (`nejax._core.options.step_size_options`); the nominal loop has no fixed step."""
    rtol, atol, adaptive = step_size_options(
        controller, rtol=rtol, atol=atol, adaptive=adaptive,
        default_rtol=1e-8, default_atol=1e-8,  # simulate's defaults
    )
    if controller is None or noise is not None or plant_disturbance is not None:
        return rtol, atol, adaptive
    if not adaptive:
        raise ValueError(
            "`stepsize_controller=diffrax.ConstantStepSize()`: `nejax.simulate` solves "
            "the nominal closed loop (no `noise`, no `plant_disturbance`) with an "
            "adaptive step only; pass `diffrax.PIDController(rtol=..., atol=...)`, or "
            "take a fixed step with `nejax.montecarlo(..., dt=...)`."
        )
    return rtol, atol, None  # what the keyword form passes: the step is adaptive


def _network(graph, key, noise, t0, t1, span_traced):
    """`(graph, key)`, a time-varying `graph` resolved over $[t_0, t_1]$ (a
    `nejax.LinkFailures` draws its history from `key`)."""
    if not isinstance(graph, (GraphSchedule, LinkFailures)):
        return graph, key
    if span_traced:
        raise ValueError(
            "`t0` and `t1` must be concrete with a time-varying `graph`: its "
            "switching times are listed over the horizon before the solve."
        )
    failure_key = key
    if isinstance(graph, LinkFailures) and noise is None:
        key = None  # the key drew the failures; no Brownian motion
    return resolve_network(graph, float(t0), float(t1), failure_key), key


def _communication(communication, loop, t0, t1, span_traced, noise, plant_disturbance, key):
    """The resolved communication model (`nejax._loop.communication`), or None for
    continuous broadcasts."""
    if communication is None:
        return None
    if span_traced:
        raise ValueError(
            "`t0` and `t1` must be concrete with `communication`: the message "
            "buffers are sized over the horizon before the solve."
        )
    talk = resolve_communication(communication, loop, float(t0), float(t1))
    if talk is not None and (
        noise is not None or plant_disturbance is not None or key is not None
    ):
        raise ValueError(
            "`communication` with `noise`, `plant_disturbance` or `key` is not "
            "supported: broadcast noise is white in continuous time, and a held "
            "sample of white noise has no finite variance; simulate the noisy loop "
            "with continuous communication, or the sampled loop without noise."
        )
    return talk


@dataclasses.dataclass(frozen=True)
class _Settings:
    """The checked options of one solve: its times, tolerances and bound (host values,
    then arrays of the state's dtype: `on_device`) and its structure."""

    t0: Any
    t1: Any
    ts: Any  # the save times, or where `relative` fractions of [t0, t1]
    relative: bool
    rtol: Any
    atol: Any
    dt0: Any
    divergence_bound: Any
    solver: diffrax.AbstractSolver
    adjoint: diffrax.AbstractAdjoint
    max_steps: int
    throw: bool
    progress: bool
    check_span: bool  # `t0`, `t1` traced: the program checks them

    def on_device(self, dtype) -> "_Settings":
        """The values as arrays of `dtype`: data of the program, so that one
        compilation serves them all (the step `dt0` included)."""

        def put(value):
            return None if value is None else check.to_device(value, dtype)

        names = ("t0", "t1", "ts", "rtol", "atol", "dt0", "divergence_bound")
        return dataclasses.replace(self, **{k: put(getattr(self, k)) for k in names})

    def traced(self, loop: ClosedLoop, start, x_star) -> bool:
        """Whether the solve runs inside a user's `jit`, `vmap` or `grad`."""
        return is_traced((loop, start, self.t0, self.t1, self.ts, x_star, self.dt0))

    def call(self, solve, loop, start, x_star, *, traced: bool, background=False):
        """`solve` (`_solve` or `nejax._loop.perturbed.simulate_solve`) from `start`, or
        with `background` its compilation in a thread (`compile_in_background`)."""
        args = (loop, start, self.t0, self.t1, self.ts, x_star, self.dt0, self.rtol,
                self.atol, self.divergence_bound)
        options = dict(
            solver=self.solver,
            max_steps=self.max_steps,
            adjoint=self.adjoint,
            # Outside jit a failure is raised here, on the host: a program without
            # diffrax's runtime-error callback can be kept in the compilation cache.
            throw=self.throw and traced,
            relative=self.relative,
            check_span=self.check_span,
        )
        if background:
            return compile_in_background(solve, *args, **options)
        return solve(*args, **options)


def _checked_settings(
    t0, t1, span_traced, *, ts, num_saves, rtol, atol, dt0, max_steps, solver, adjoint,
    throw, progress, divergence_bound, noisy,
) -> _Settings:
    """`simulate`'s solve options, checked on the host."""
    if ts is None:
        num_saves = check.integer("num_saves", num_saves, minimum=2)
    elif not is_traced(ts):
        ts = check.save_times(ts, t0, t1)
    rtol, atol = check.tolerances(rtol, atol)
    max_steps = check.integer("max_steps", max_steps, minimum=1)
    solver = check.solver(solver) or (diffrax.ShARK() if noisy else diffrax.Tsit5())
    adjoint = check.adjoint(adjoint) or diffrax.RecursiveCheckpointAdjoint()
    if dt0 is not None and not is_traced(dt0):
        dt0 = check.positive("dt0", dt0)
    throw = check.boolean("throw", throw)
    progress = check.boolean("progress", progress)
    divergence_bound = check.optional_positive("divergence_bound", divergence_bound)
    relative = ts is None
    return _Settings(
        t0=t0, t1=t1, ts=np.linspace(0.0, 1.0, num_saves) if relative else ts,
        relative=relative, rtol=rtol, atol=atol, dt0=dt0,
        divergence_bound=divergence_bound, solver=solver, adjoint=adjoint,
        max_steps=max_steps, throw=throw, progress=progress, check_span=span_traced,
    )


def _start(
    loop: ClosedLoop, initial: InitialConditions, *, noise, key, plant_disturbance,
    adaptive,
):
    """`(y0, solve, start)`: the initial `LoopState`, the program that solves the run
    (`_solve`, or `nejax._loop.perturbed.simulate_solve` with noise or a plant disturbance)
    and what it starts from."""
    # Noise and disturbance-model mismatch (`nejax._loop.perturbed`), checked before
    # anything compiles; `pert` is None for the nominal loop.
    pert = perturbed.perturbation(
        loop, noise=noise, key=key, plant_disturbance=plant_disturbance,
        adaptive=adaptive,
    )
    w0, w_plant = initial.w, None
    if pert is not None:
        w0, w_plant = perturbed.plant_state(pert, w0, loop)
    elif key is not None:
        raise ValueError(
            "`key` draws the Brownian motion of a noisy run, but no `noise` was given; "
            "pass `noise=nejax.Noise(...)` or drop `key`."
        )
    y0 = loop.initial_state(
        initial.x, v0=initial.v, xi0=initial.xi, estimates0=initial.estimates, w0=w0,
        law0=initial.law,
    )
    require_finite_field(loop, y0)
    if pert is None:
        return y0, _solve, y0
    dtype = y0.actions.dtype
    w_plant = y0.exosystem if w_plant is None else check.to_device(w_plant, dtype)
    return y0, perturbed.simulate_solve, (y0, pert, w_plant)


def _simulate_continuous(solve, loop, start, y0, x_star, settings: _Settings) -> Solution:
    """The run with continuous communication, `x*` found first where not given."""
    traced = settings.traced(loop, start, x_star)
    run = functools.partial(settings.call, solve, loop, start, traced=traced)
    with Stopwatch("nejax.simulate", "the closed loop", enabled=settings.progress) as watch:
        if x_star is None:
            # Newton starts from the initial actions, which checks the costs there.
            # Meanwhile the closed loop compiles in the background (XLA releases the
            # GIL), for an x* of the same shape.
            background = None
            if not traced:
                dummy = np.zeros(loop.game.profile_shape)
                background = run(check.to_device(dummy, y0.actions.dtype), background=True)
            x_star = nash_equilibrium(loop.game, _initial_actions(loop.game, y0))
            if background is not None:
                background.join()
            fields, _ = run(x_star)
        else:
            fields, x0_ok = run(x_star)
            if not traced and not bool(x0_ok):
                raise ValueError(
                    "`x0`: the costs or their gradients are not finite at the initial "
                    "actions; start inside the cost's domain."
                )
        solution = solution_from_plain(fields)
        if settings.progress:
            jax.block_until_ready(solution)
    return _finished(solution, watch, settings, traced)


def _simulate_communicating(loop, y0, x_star, talk, settings: _Settings) -> Solution:
    """The run with sampled or event-triggered broadcasts (`nejax._loop.communication`)."""
    schedule, capacity, event_triggered = talk
    s, game = settings, loop.game
    traced = s.traced(loop, y0, x_star)
    with Stopwatch("nejax.simulate", "the closed loop", enabled=s.progress) as watch:
        if x_star is None:
            x_star = nash_equilibrium(game, _initial_actions(game, y0))
        fields, messages, times = communicating_solve(
            loop, y0, s.t0, s.t1, s.ts, x_star, s.rtol, s.atol, s.divergence_bound,
            schedule, solver=s.solver, max_steps=s.max_steps, capacity=capacity,
            event_triggered=event_triggered, relative=s.relative,
        )
        solution = solution_from_plain(fields)
        solution = dataclasses.replace(
            solution, messages=messages, broadcast_times=times
        )
        if s.progress:
            jax.block_until_ready(solution)
    return _finished(solution, watch, s, traced)


def _finished(solution: Solution, watch: Stopwatch, settings: _Settings, traced: bool):
    """`solution`, or outside `jit` with `throw` the error for a failed solve; says
    when the run compiled nothing."""
    if settings.throw and not traced and not bool(solution.succeeded):
        raise RuntimeError(
            f"simulate: the solve failed ({solution.status}); raise `max_steps`, loosen "
            "`rtol`/`atol`, or pass `throw=False` to get the `Solution` with its status."
        )
    if settings.progress and not watch.announced:
        watch.say(f"ran in {watch.run_s:.2f} s (compiled already)")
    return solution


def _initial_actions(game: Game, y0: LoopState):
    return game.to_profile(game.padded_to_flat(y0.actions))


@program("nejax.simulate")
def _solve(
    loop: ClosedLoop,
    y0: LoopState,
    t0,
    t1,
    ts,
    x_star,
    dt0,
    rtol,
    atol,
    divergence_bound,
    *,
    solver,
    max_steps,
    adjoint,
    throw,
    relative,
    check_span,
) -> tuple[dict, Array]:
    """The solution (`solution_to_plain`), and whether the costs and their gradients
    are finite at the initial actions."""
    announce_compilation()
    t1, ts = _horizon(t0, t1, ts, relative=relative, check_span=check_span)
    bound = None
    if divergence_bound is not None:
        bound = divergence_bound * (state_scale(y0) + jnp.max(jnp.abs(x_star)))
    conditions = stop_conditions(loop.game, bound)
    # The solver carries the state as one flat vector (the same arithmetic, entry by
    # entry, as the `LoopState`; its program is smaller: one array per stage, not
    # five).
    flat0, unravel = ravel_pytree(y0)
    event = _stop_event(conditions, unravel)

    def field(t, y, args):
        return ravel_pytree(loop.vector_field(t, unravel(y)))[0]

    # A switching graph: diffrax steps to every switch (`jump_ts`), never across one.
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        solver,
        t0,
        t1,
        dt0,
        flat0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, jump_ts=loop.jump_ts),
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
        event=event,
    )
    outcome = outcome_code(sol.result, sol.event_mask if event is not None else None)
    x0_ok = initial_actions_ok(loop.game, y0)
    solution = solution_from_states(
        loop, sol.ts, jax.vmap(unravel)(sol.ys), x_star, sol.result, sol.stats,
        outcome=outcome,
    )
    return solution_to_plain(solution), x0_ok


def _horizon(t0, t1, ts, *, relative, check_span):
    """`(t1, ts)` in the program: `t1` checked where the span is traced, `ts` in
    absolute time."""
    if check_span:
        t1 = eqx.error_if(
            t1,
            ~(jnp.isfinite(t0) & jnp.isfinite(t1) & (t1 > t0)),
            "simulate: `t0` and `t1` must be finite with `t1` > `t0`.",
        )
    if relative:
        ts = t0 + ts * (t1 - t0)
    return t1, ts


def _stop_event(conditions, unravel) -> Optional[diffrax.Event]:
    """The `diffrax.Event` of `stop_conditions` (left the domain, diverged) on the
    flat state, or None without them."""
    if conditions is None:
        return None
    left, beyond = conditions
    return diffrax.Event(
        (
            lambda t, y, args, **kw: left(unravel(y)),
            lambda t, y, args, **kw: beyond(unravel(y)),
        )
    )
