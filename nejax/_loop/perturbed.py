"""The closed loop under noise and disturbance-model mismatch, integrated by diffrax:
the solve behind `simulate(..., noise=..., plant_disturbance=...)` and one
trajectory of `montecarlo(..., noise=...)`.

**The equation.** On the flattened state $y$ (`ravel_pytree` of the `LoopState`, whose
model exosystem is held at zero), with the plant's disturbance $d(t)$ in closed form
(`nejax._loop.mismatch`) entering every agent's top derivative,

$$dy = \\big(f(y) + B\\,d(t)\\big)\\,dt + G\\,dW,$$

$f$ = `ClosedLoop.vector_field`, $G$ = `nejax._loop.noise.diffusion_matrix` (constant:
additive noise) and $W$ a `diffrax.VirtualBrownianTree` of dimension $k$ drawn from
one PRNG key per trajectory. Without noise the $G\\,dW$ term is dropped and this is an
ODE (`diffrax.ODETerm`), solved like `simulate` solves the nominal loop.

**The solver** (default `diffrax.ShARK()`): the noise is additive (a constant $G$), for
which diffrax's stochastic Runge-Kutta methods ShARK and SRA1 reach strong order 1.5
with two drift evaluations per step, against 0.5 (Euler-Maruyama) or 1.0 (Heun) for
general-purpose schemes, and carry an embedded error estimate, so they also run with
an adaptive step. ShARK is diffrax's recommended default for additive noise; SRA1 is
the classical alternative (Rößler 2010) with the same cost. For additive noise the
Itô and Stratonovich solutions coincide, so no drift correction is needed. Any diffrax
SDE solver may be passed (`solver=diffrax.SRA1()`, `diffrax.Euler()`, ...).

**The step.** By default the step is fixed (`diffrax.ConstantStepSize`):
$h = \\Delta_s / \\lceil \\Delta_s \\hat\\rho / 0.2 \\rceil$ with $\\Delta_s$ the save
interval (so that every save time is a step: no interpolation of a noisy path) and
$\\hat\\rho$ an estimate of the closed loop's fastest rate, the larger of the spectral
radius of the drift's Jacobian at $y(0)$ and of the plant exosystems' $S$
($\\|M^{64}\\|_F^{1/64}$ by six squarings, an upper bound that tends to the spectral
radius), so that $h \\hat\\rho \\le 0.2$, well inside ShARK's stability region; the
Brownian tree then resolves $h / 2$ (diffrax's advice for a fixed step). Measured on
the sensor network (full information, gradient noise, 400 trajectories, stationary
window $[5, 30]$): the stationary mean square at the default step is
$-0.2 \\% \\pm 0.4 \\%$ off the exact Lyapunov value, so the discretisation bias is
below what Monte-Carlo batches of a few hundred trajectories resolve. `dt0` sets the
step instead (rounded down to divide the save interval when the saves are uniform). `adaptive=True` uses a `PIDController(rtol, atol)` clipped to step on every
save time (`ClipStepSizeController(step_ts=ts)`), with `dt0` the first step. Caveats
of adaptive SDE steps, which is why they are not the default:

- the error estimate measures the *pathwise* (strong) error of one step, which the
  noise dominates: the controller shrinks the step until `atol + rtol |y|` exceeds
  the noise's contribution $\\sim \\sigma h^{3/2}$, so tolerances set for an ODE
  (`1e-8`) make tiny steps and exhaust `max_steps`; set `atol` relative to the noise;
- the Brownian path must be queried at arbitrary times, which the virtual Brownian
  tree allows (its resolution is 1/64 of the first step, which is also the smallest
  step allowed: `PIDController(dtmin=...)`), and a rejected step is redrawn
  consistently from the same tree;
- diffrax's adaptive SDE solutions converge to the right law only for commutative
  noise or with rejected steps stored; additive noise is commutative, so this holds;
- the number of steps, hence the cost, becomes random and differs between
  trajectories (one `vmap`-ped chunk runs as long as its slowest trajectory).
"""

from typing import Optional

import diffrax
import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp

from .._core import validate as check
from .._core.custom_types import Array
from .._core.program import program
from .closed_loop import (
    ClosedLoop,
    initial_actions_ok,
    LoopState,
    state_scale,
    stop_conditions,
)
from .mismatch import model_plant, plant_initial_state, PlantDisturbance, resolve_plant
from .noise import check_noise, diffusion_matrix, Noise, noise_size, top_injection
from .solution import outcome_code, solution_from_states, solution_to_plain
from .trajectory import (
    _consensus_vector,
    _final_actions,
    _lambda2,
    _ne_error,
    loop_for,
    x_star_for,
)


STEP_SAFETY = 0.2
"""The default fixed step keeps $h \\hat\\rho$ at most this."""


class Perturbation(eqx.Module):
    """What a run adds to the nominal closed loop: noise, the plant's disturbance and
    the step control (built by `perturbation`, host-side checked).

    - `noise`: the `Noise`, or `None`.
    - `plant`: the plant's disturbance (`nejax._loop.mismatch.PlantDisturbance`; the agents' own model
      when `plant_disturbance` is not given).
    - `mismatch`: whether a `plant_disturbance` was given.
    - `key`: the Brownian key (`simulate`), or the key trajectory `i`'s is folded
      from (`montecarlo`: `fold_in(fold_in(key, 2), i)`); `None` without noise.
    - `dt0`: the fixed step (or the first adaptive step); `None` for the default.
    - `adaptive`: a PID-controlled step instead of a fixed one.
    - `burn_in`: `montecarlo`: the time from which the noise statistics average.
    """

    noise: Optional[Noise]
    plant: PlantDisturbance
    key: Optional[Array]
    dt0: Optional[Array]
    burn_in: Optional[Array]
    mismatch: bool = eqx.field(static=True)
    adaptive: bool = eqx.field(static=True)


def perturbation(
    loop: ClosedLoop,
    *,
    noise,
    key,
    plant_disturbance,
    adaptive,
    dt0=None,
    burn_in=None,
) -> Optional[Perturbation]:
    """The `Perturbation` of a run, or `None` when it has neither noise nor a plant
    disturbance: host-side checks only, nothing compiles. `key` is the Brownian key
    (required with noise)."""
    if adaptive is not None:
        adaptive = check.boolean("adaptive", adaptive)
    if dt0 is not None and not check.is_traced(dt0):
        dt0 = check.positive("dt0", dt0)
    if noise is None and plant_disturbance is None:
        if adaptive is False:
            raise ValueError(
                "`adaptive=False` (a fixed step) is for noisy runs (`noise=`) and runs "
                "with a `plant_disturbance`; the nominal ODE is always solved with an "
                "adaptive step."
            )
        return None
    if noise is not None:
        check_noise(noise, loop)
        if key is None:
            raise ValueError(
                "`key` is required with `noise`: it draws the Brownian motion; pass "
                "`key=jax.random.key(0)`."
            )
    key_data = None if (key is None or noise is None) else check.prng_key("key", key)
    if adaptive is None:
        adaptive = noise is None
    if not adaptive and loop.network is not None:
        raise ValueError(
            "a fixed step would step across the switches of the time-varying graph; "
            "pass `adaptive=True` (a step-size controller that steps to every switch)."
        )
    plant = resolve_plant(plant_disturbance, loop)
    mismatch = plant is not None
    if plant is None:
        plant = model_plant(loop)
    dtype = jnp.result_type(float)
    return Perturbation(
        noise=noise,
        plant=plant,
        key=None if key_data is None else jnp.asarray(key_data),
        dt0=None if dt0 is None else check.to_device(dt0, dtype),
        burn_in=None if burn_in is None else check.to_device(burn_in, dtype),
        mismatch=mismatch,
        adaptive=adaptive,
    )


def plant_state(pert: Perturbation, w0, loop: ClosedLoop):
    """`(w0 for the LoopState, plant initial state)`: with a plant disturbance `w0`
    is its state (checked here) and the model exosystem starts at zero; without one
    `w0` is the model's, checked by `ClosedLoop.initial_state` as usual."""
    if pert.mismatch:
        return None, plant_initial_state(pert.plant, w0, loop)
    return w0, None


def levy_area(solver) -> type:
    """The cheapest Brownian increment type the solver accepts."""
    minimal = getattr(solver, "minimal_levy_area", diffrax.BrownianIncrement)
    for cls in (
        diffrax.BrownianIncrement,
        diffrax.SpaceTimeLevyArea,
        diffrax.SpaceTimeTimeLevyArea,
    ):
        if issubclass(cls, minimal):
            return cls
    return diffrax.SpaceTimeTimeLevyArea


def spectral_radius_bound(M: Array, squarings: int = 6) -> Array:
    """$\\|M^{2^s}\\|_F^{2^{-s}}$: an upper bound on the spectral radius of `M` that
    tends to it as `squarings` $= s$ grows (Gelfand's formula), from matrix products
    only (no eigen-decomposition: it runs on any device)."""
    norm = jnp.linalg.norm(M)
    scale = jnp.where(norm > 0, norm, 1.0)
    X, log_c = M / scale, jnp.log(scale)
    for _ in range(squarings):
        X = X @ X
        n = jnp.linalg.norm(X)
        s = jnp.where(n > 0, n, 1.0)
        X, log_c = X / s, 2.0 * log_c + jnp.log(s)
    return jnp.where(norm > 0, jnp.exp(log_c / 2.0**squarings), 0.0)


def fixed_step(drift, y0, plant: PlantDisturbance, t0, t1, intervals: Optional[int], dt0):
    """The fixed step: `dt0` (rounded down to divide the save interval) or the
    default rule of this module's docstring, and the number of steps it takes."""
    span = t1 - t0
    if dt0 is None:
        J = jax.jacfwd(lambda y: drift(t0, y, None))(y0)
        rho = spectral_radius_bound(J)
        if plant.state_size:
            rho = jnp.maximum(rho, jnp.max(jax.vmap(spectral_radius_bound)(plant.S)))
        need = jnp.ceil(span * rho / STEP_SAFETY)
    else:
        need = jnp.ceil(span / dt0 * (1 - 1e-12))
    need = jnp.maximum(need, 1.0)
    if intervals is not None:
        need = intervals * jnp.ceil(need / intervals)
    return span / need


def solve(
    loop: ClosedLoop,
    state0: LoopState,
    pert: Perturbation,
    w_plant: Array,
    key,
    t0,
    t1,
    ts,
    *,
    solver,
    saveat_fn,
    save_final: bool,
    rtol,
    atol,
    max_steps: int,
    adjoint,
    throw: bool,
    events,
    intervals: Optional[int],
):
    """One perturbed solve (inside `jit`), saving `saveat_fn(state)` at `ts` (and the
    final state when `save_final`). `events` is `None` or a pair of functions of the
    `LoopState` (left the domain, diverged). Returns diffrax's `Solution` and the
    step used (`nan` for an adaptive run)."""
    state0 = eqx.tree_at(lambda s: s.exosystem, state0, jnp.zeros_like(state0.exosystem))
    y0, unravel = ravel_pytree(state0)
    plant = pert.plant
    drift = _drift(loop, unravel, plant, w_plant, t0)
    if pert.adaptive:
        dt = pert.dt0
        step_dt = jnp.asarray(jnp.nan, y0.dtype)
    else:
        dt = fixed_step(drift, y0, plant, t0, t1, intervals, pert.dt0)
        step_dt = dt
    jump_ts = loop.jump_ts  # a time-varying graph's switches: stepped to, not across
    if pert.noise is not None:
        diffusion = _diffusion(loop, pert.noise, state0)
        k = noise_size(pert.noise, loop)
        controller, dt, tol = _sde_controller(pert, dt, t0, t1, ts, rtol, atol, jump_ts)
        brownian = diffrax.VirtualBrownianTree(
            t0, t1, tol=tol, shape=(k,), key=key, levy_area=levy_area(solver)
        )
        terms = diffrax.MultiTerm(
            diffrax.ODETerm(drift), diffrax.ControlTerm(diffusion, brownian)
        )
    else:
        terms = diffrax.ODETerm(drift)
        controller = _ode_controller(pert.adaptive, rtol, atol, jump_ts)
    saveat = _save_at(ts, saveat_fn, unravel, save_final)
    sol = diffrax.diffeqsolve(
        terms,
        solver,
        t0,
        t1,
        dt,
        y0,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
        event=_stop_event(events, unravel),
    )
    final = unravel(sol.ys[1][-1]) if save_final else None
    return sol, sol.ys[0], final, step_dt


def _drift(loop: ClosedLoop, unravel, plant: PlantDisturbance, w_plant, t0):
    """The drift on the flat state: the loop's vector field, with the plant's
    disturbance (its own model, started at `w_plant` at `t0`) at the chains' tops."""
    game = loop.game

    def drift(t, y, args):
        state = unravel(y)
        d = plant.disturbance(game, t - t0, w_plant)
        forced = top_injection(loop, d, state)
        return ravel_pytree(loop.vector_field(t, state))[0] + ravel_pytree(forced)[0]

    return drift


def _diffusion(loop: ClosedLoop, noise, state0: LoopState):
    """The diffusion $G$ as diffrax's `ControlTerm` reads it: constant, or following
    a time-varying graph (the communication noise's $G$)."""
    G = diffusion_matrix(loop, noise, state0)
    if loop.network is not None:

        def diffusion(t, y, args):
            return diffusion_matrix(loop, noise, state0, t)
    else:

        def diffusion(t, y, args):
            return G

    return diffusion


def _sde_controller(pert: Perturbation, dt, t0, t1, ts, rtol, atol, jump_ts):
    """`(controller, dt0, tol)` of a noisy solve: its step-size controller, first step
    and the Brownian tree's resolution."""
    if pert.adaptive:
        # The tree resolves 1/64 of the first step, and no step may be smaller.
        first = (t1 - t0) / 1000.0 if dt is None else jnp.minimum(dt, t1 - t0)
        tol = first / 64.0
        controller = diffrax.ClipStepSizeController(
            diffrax.PIDController(rtol=rtol, atol=atol, dtmin=tol),
            step_ts=ts,
            jump_ts=jump_ts,
        )
        return controller, first, tol
    tol = dt / 2.0  # diffrax's advice for a fixed step
    return diffrax.ConstantStepSize(), dt, tol  # `perturbation` refuses it with switches


def _ode_controller(adaptive: bool, rtol, atol, jump_ts):
    """A noise-free solve's step-size controller: error control, or the fixed step."""
    if adaptive:
        return diffrax.PIDController(rtol=rtol, atol=atol, jump_ts=jump_ts)
    return diffrax.ConstantStepSize()


def _save_at(ts, saveat_fn, unravel, save_final: bool) -> diffrax.SaveAt:
    """`saveat_fn(t, state)` at `ts`, and the final flat state when `save_final`."""
    subs = [diffrax.SubSaveAt(ts=ts, fn=lambda t, y, a: saveat_fn(t, unravel(y)))]
    if save_final:
        subs.append(diffrax.SubSaveAt(t1=True))
    return diffrax.SaveAt(subs=subs)


def _stop_event(events, unravel) -> Optional[diffrax.Event]:
    """`events` (left the domain, diverged; functions of the `LoopState`) as a
    `diffrax.Event` on the flat state, or `None`."""
    if events is None:
        return None
    left_domain, diverged = events
    return diffrax.Event(
        (
            lambda t, y, a, **kw: left_domain(unravel(y)),
            lambda t, y, a, **kw: diverged(unravel(y)),
        )
    )


@program("nejax.simulate.perturbed")
def simulate_solve(
    loop: ClosedLoop,
    start,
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
):
    """`nejax._loop.simulate._solve` for a perturbed run: `start` is `(y0, perturbation,
    plant initial state)`. Returns the `Solution` as a dict (`solution_to_plain`; its
    `disturbance` and `exosystem` are the plant's, its `stats` hold the fixed step
    `"dt"`, NaN when adaptive) and whether the costs are finite at the initial
    actions."""
    from .._core.progress import announce_compilation

    announce_compilation("the perturbed closed loop")
    y0, pert, w_plant = start
    game = loop.game
    if check_span:
        t1 = eqx.error_if(
            t1,
            ~(jnp.isfinite(t0) & jnp.isfinite(t1) & (t1 > t0)),
            "simulate: `t0` and `t1` must be finite with `t1` > `t0`.",
        )
    if relative:
        ts = t0 + ts * (t1 - t0)
    bound = None
    if divergence_bound is not None:
        bound = divergence_bound * (state_scale(y0, w_plant) + jnp.max(jnp.abs(x_star)))
    events = stop_conditions(game, bound)
    if dt0 is not None:
        pert = eqx.tree_at(lambda p: p.dt0, pert, jnp.asarray(dt0, ts.dtype), is_leaf=lambda x: x is None)
    sol, ys, _, step = solve(
        loop, y0, pert, w_plant, pert.key, t0, t1, ts,
        solver=solver, saveat_fn=lambda t, y: y, save_final=False, rtol=rtol, atol=atol,
        max_steps=max_steps, adjoint=adjoint, throw=throw, events=events,
        intervals=ts.shape[0] - 1 if relative else None,
    )
    outcome = outcome_code(sol.result, sol.event_mask if events is not None else None)
    x0_ok = initial_actions_ok(game, y0)
    stats = dict(sol.stats, dt=step)
    solution = solution_from_states(
        loop, sol.ts[0], ys, x_star, sol.result, stats, outcome=outcome
    )
    plant = pert.plant
    times = sol.ts[0] - t0
    w = jax.vmap(lambda t: plant.state(t, w_plant))(times)
    d = jax.vmap(lambda t: plant.disturbance(game, t, w_plant))(times)
    d = game.to_profile(game.padded_to_flat(d))
    solution = eqx.tree_at(lambda s: (s.exosystem, s.disturbance), solution, (w, d))
    return solution_to_plain(solution), x0_ok


# ----------------------------------------------------------------------------------
# montecarlo: one trajectory, and the noise statistics of a chunk.


def trajectory_key(pert: Perturbation, idx) -> Optional[Array]:
    """Trajectory `idx`'s Brownian key, `fold_in(fold_in(key, 2), idx)` (`montecarlo`
    folds 0 for the w(0) samples and 1 for random graphs): it depends on the
    trajectory's index only, never on the chunk it runs in."""
    if pert.noise is None:
        return None
    return jax.random.fold_in(jax.random.fold_in(pert.key, 2), idx)


def montecarlo_batch(problem, batch):
    """`nejax._ensembles.strategies`' per-chunk outputs (`ne`, `consensus`, `actions`, `code`,
    `outcome`, `lambda2`) for a perturbed problem: `jax.vmap` over the trajectories,
    each its own Brownian key, step and status; `w` is the plant exosystem's initial
    state (the model's without `plant_disturbance`)."""
    pert = problem.perturbation
    idx, w = batch
    ts = problem.ts

    def one(i, wi):
        loop = loop_for(problem, i)
        x_star = x_star_for(problem, i)
        y0 = problem.template
        bound = None
        if problem.divergence_bound is not None:
            scale = state_scale(y0, wi) + jnp.max(jnp.abs(problem.x_stars))
            bound = problem.divergence_bound * scale
        events = stop_conditions(loop.game, bound)
        if events is not None and not problem.check_domain:
            events = (lambda y: jnp.asarray(False), events[1])
        sol, ne, y1, _ = solve(
            loop, y0, pert, wi, trajectory_key(pert, i), ts[0], ts[-1], ts,
            solver=problem.solver,
            saveat_fn=lambda t, y: _ne_error(loop, y, x_star),
            save_final=True, rtol=problem.rtol, atol=problem.atol,
            max_steps=problem.max_steps, adjoint=diffrax.RecursiveCheckpointAdjoint(),
            throw=False, events=events, intervals=ts.shape[0] - 1,
        )
        return dict(
            ne=ne,
            consensus=jnp.linalg.norm(_consensus_vector(loop, y1)),
            actions=_final_actions(loop, y1),
            code=jnp.asarray(sol.result._value, jnp.int32),
            outcome=outcome_code(sol.result, sol.event_mask if events is not None else None),
            lambda2=_lambda2(problem, loop),
        )

    return jax.vmap(one)(idx, w)


def noise_chunk_statistics(problem, ne: Array, valid: Array):
    """`(per trajectory, per chunk)` noise statistics of a chunk's NE errors `ne`
    (shape `(B, T)`): each trajectory's mean of $\\|x - x^*\\|^2$ over the save times
    from `burn_in` on, and the chunk's sums of $e^2$ and $e^4$ and counts per save time
    (over the real trajectories whose error is finite there). The chunks' sums give
    the batch's mean square and its standard error (`nejax.NoiseStatistics`)."""
    ts = problem.ts
    e2 = ne**2
    window = ts >= problem.perturbation.burn_in
    per = dict(
        stationary_mean_square=jnp.sum(jnp.where(window, e2, 0.0), axis=1)
        / jnp.maximum(jnp.sum(window), 1)
    )
    use = valid[:, None] & jnp.isfinite(e2)
    safe = jnp.where(use, e2, 0.0)
    per_chunk = dict(
        ms_sum=jnp.sum(safe, axis=0),
        ms_sq_sum=jnp.sum(safe**2, axis=0),
        ms_count=jnp.sum(use, axis=0).astype(jnp.int32),
    )
    return per, per_chunk
