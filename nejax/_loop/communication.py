"""How often the agents talk: sampled-data and event-triggered communication.

The paper's agents broadcast continuously: every neighbour reads every agent's
current value at every instant. Here the broadcasts are *held* between instants at
which each agent sends (zero-order hold); the rest of the loop (plant, observer, the
agent's own estimates and gradients) stays continuous. Over the graph, agent $i$
then uses $\\sum_j a_{ij}(\\hat b_i - \\hat b_j)$ with $\\hat b_j$ the last values sent:
its own last broadcast too, as in event-triggered consensus (Dimarogonas, Frazzoli
and Johansson, IEEE TAC 2012), so that the coupling keeps the Laplacian's structure.

- `Sampled`: agent $i$ sends at $t_0 + o_i + k h_i$ (period $h_i$, offset $o_i$).
- `EventTriggered`: agent $i$ sends when $\\|b_i(t) - \\hat b_i\\|$ reaches
  $\\varepsilon_i + \\sigma_i \\|b_i(t)\\|$, but never sooner than $\\tau_i$ after its last
  message (so no run is Zeno); an agent whose gap exceeds the threshold when its
  $\\tau_i$ runs out sends at once.

Every agent sends at $t_0$ (its first message, counted). The run is a sequence of
`diffrax.diffeqsolve` segments between communication instants, save times and the
instants at which an agent's minimum interval runs out; event times are located by
the solver's dense output and a Newton root finder, and the solve restarts after
every message (the right-hand side jumps there). Message counts and times per agent
come back in the `Solution` (`messages`, `broadcast_times`).

**Sampled data and $h \\to 0$.** A held broadcast differs from the current one by
at most $h \\sup\\|\\dot b\\|$, so over a finite horizon the sampled run approaches the
continuous one at first order in $h$ (Gronwall); the tests measure it.
"""

from collections.abc import Callable
import functools
import math
from typing import NamedTuple, Optional

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._core import validate as check
from .._core.custom_types import Array
from .._core.program import program
from .._core.progress import announce_compilation
from .closed_loop import ClosedLoop, LoopState, state_scale, stop_conditions
from .solution import (
    OUTCOME_DIVERGED,
    OUTCOME_LEFT_DOMAIN,
    OUTCOME_SOLVER,
    OUTCOME_SUCCESSFUL,
    results_from_code,
    solution_from_states,
    solution_to_plain,
)


class Sampled(eqx.Module):
    """Sampled-data communication: agent $i$ broadcasts at $t_0 + o_i + k h_i$,
    $k = 0, 1, \\dots$ (and at $t_0$), and its neighbours hold the last value.

    **Arguments:**

    - `period`: $h_i > 0$, one for all agents or one per agent.
    - `offset`: $o_i \\in [0, h_i)$, default 0 (all agents in phase).
    """

    period: Array
    offset: Array

    def __init__(self, period, offset=0.0):
        period = np.asarray(check.finite_array("Sampled: `period`", period), float)
        offset = np.asarray(check.finite_array("Sampled: `offset`", offset), float)
        if period.ndim > 1 or offset.ndim > 1:
            raise ValueError(
                "Sampled: `period` and `offset` must be scalars or one value per agent, "
                f"got shapes {period.shape} and {offset.shape}."
            )
        if np.any(period <= 0):
            raise ValueError(f"Sampled: `period` must be > 0, got {period}.")
        try:
            np.broadcast_shapes(period.shape, offset.shape)
        except ValueError:
            raise ValueError(
                f"Sampled: `period` {period.shape} and `offset` {offset.shape} must have "
                "the same length (one per agent)."
            ) from None
        if np.any(offset < 0) or np.any(offset >= period):
            raise ValueError(
                f"Sampled: `offset` must lie in [0, period), got offset {offset} with "
                f"period {period}."
            )
        self.period = period
        self.offset = offset


class EventTriggered(eqx.Module):
    """Event-triggered communication: agent $i$ broadcasts when
    $\\|b_i(t) - \\hat b_i\\| \\ge \\varepsilon_i + \\sigma_i\\|b_i(t)\\|$ and at least
    $\\tau_i$ has passed since its last message; its neighbours hold the last value.

    **Arguments:**

    - `threshold`: $\\varepsilon_i \\ge 0$ (static part), one or one per agent.
    - `relative`: $\\sigma_i \\ge 0$ (relative to the broadcast value), default 0.
    - `min_interval`: $\\tau_i > 0$, required unless `threshold` and `relative` are
      both 0, which is continuous communication (the paper's loop, exactly).
    """

    threshold: Array
    relative: Array
    min_interval: Optional[Array]

    def __init__(self, threshold, *, relative=0.0, min_interval=None):
        threshold = np.asarray(
            check.finite_array("EventTriggered: `threshold`", threshold), float
        )
        relative = np.asarray(
            check.finite_array("EventTriggered: `relative`", relative), float
        )
        for name, value in (("threshold", threshold), ("relative", relative)):
            if value.ndim > 1 or np.any(value < 0):
                raise ValueError(
                    f"EventTriggered: `{name}` must be >= 0, a scalar or one per agent, "
                    f"got {value}."
                )
        continuous = not (np.any(threshold > 0) or np.any(relative > 0))
        if min_interval is None:
            if not continuous:
                raise ValueError(
                    "EventTriggered: a positive `threshold` or `relative` needs a "
                    "`min_interval` > 0, the least time between two messages of an "
                    "agent; without it a run can be Zeno (infinitely many messages in "
                    "finite time). Pass e.g. `min_interval=0.01`."
                )
        else:
            min_interval = np.asarray(
                check.finite_array("EventTriggered: `min_interval`", min_interval), float
            )
            if min_interval.ndim > 1 or np.any(min_interval <= 0):
                raise ValueError(
                    "EventTriggered: `min_interval` must be > 0, a scalar or one per "
                    f"agent, got {min_interval}."
                )
        self.threshold = threshold
        self.relative = relative
        self.min_interval = min_interval

    @property
    def continuous(self) -> bool:
        """Threshold 0 without a minimum interval: every change is sent at once."""
        return self.min_interval is None


Communication = (Sampled, EventTriggered)


class _Schedule(eqx.Module):
    """A communication model resolved for `N` agents (what the program reads)."""

    period: Array  # (N,): `inf` for event-triggered
    offset: Array  # (N,)
    threshold: Array  # (N,)
    relative: Array  # (N,)
    min_interval: Array  # (N,): 0 for sampled


def resolve_communication(communication, loop: ClosedLoop, t0: float, t1: float):
    """`(schedule, capacity, event_triggered)`, or `None` for continuous
    communication; the errors for models the loop cannot take, before compiling."""
    if communication is None:
        return None
    if not isinstance(communication, Communication):
        raise TypeError(
            "`communication` must be None, a `nejax.Sampled` or a `nejax.EventTriggered`, "
            f"got {type(communication).__name__}."
        )
    if isinstance(communication, EventTriggered) and communication.continuous:
        return None
    if loop.graph is None:
        raise ValueError(
            "`communication` models what the graph carries: it needs partial "
            "information (`graph=`); in full information every agent reads the "
            "others' actions directly."
        )
    n = loop.game.num_agents
    dtype = jnp.result_type(float)

    def per_agent(name, value):
        value = np.asarray(value, float)
        if value.ndim == 1 and value.shape[0] != n:
            raise ValueError(
                f"`communication`: `{name}` has {value.shape[0]} entries for {n} agents; "
                "give one value or one per agent."
            )
        return np.broadcast_to(value, (n,)).astype(float)

    span = t1 - t0
    if isinstance(communication, Sampled):
        period = per_agent("period", communication.period)
        offset = per_agent("offset", communication.offset)
        zeros = np.zeros(n)
        schedule = _Schedule(period, offset, zeros, zeros, zeros)
        most = int(np.max(np.ceil((span - offset) / period))) + 2
        event_triggered = False
    else:
        tau = per_agent("min_interval", communication.min_interval)
        schedule = _Schedule(
            np.full(n, np.inf),
            np.zeros(n),
            per_agent("threshold", communication.threshold),
            per_agent("relative", communication.relative),
            tau,
        )
        most = int(math.floor(span / float(np.min(tau)))) + 2
        event_triggered = True
    if most > 1 << 22:
        raise ValueError(
            f"`communication`: up to {most} messages per agent over [{t0:g}, {t1:g}]; "
            "raise the sampling period or `min_interval`, or shorten the horizon."
        )
    capacity = 1 << int(most - 1).bit_length()  # a power of two: horizons share programs
    schedule = jax.tree_util.tree_map(lambda x: check.to_device(x, dtype), schedule)
    return schedule, capacity, event_triggered


@program("nejax.simulate.communicating")
def communicating_solve(
    loop: ClosedLoop,
    y0: LoopState,
    t0,
    t1,
    ts,
    x_star,
    rtol,
    atol,
    divergence_bound,
    schedule: _Schedule,
    *,
    solver,
    max_steps,
    capacity,
    event_triggered,
    relative,
):
    """`(solution fields, messages (N,), broadcast times (N, capacity))` of `simulate`
    with held broadcasts."""

    announce_compilation()
    if relative:
        ts = t0 + ts * (t1 - t0)
    bound = None
    if divergence_bound is not None:
        bound = divergence_bound * (state_scale(y0) + jnp.max(jnp.abs(x_star)))
    run = held_broadcast_run(
        loop, y0, t0, t1, ts, rtol, atol, bound, schedule, solver=solver,
        max_steps=max_steps, capacity=capacity, event_triggered=event_triggered,
    )
    solution = solution_from_states(
        loop, ts, run.ys, x_star, run.result, run.stats, outcome=run.outcome
    )
    return solution_to_plain(solution), run.messages, run.times


class HeldRun(eqx.Module):
    """A run with held broadcasts: the states at the save times (a `LoopState` with a
    leading time axis, `inf` after a stop), diffrax's `result`, nejax's `outcome`,
    summed step statistics, and each agent's message count and times."""

    ys: LoopState
    result: diffrax.RESULTS
    outcome: Array
    stats: dict
    messages: Array
    times: Array


class _Held(NamedTuple):
    """What every segment of a held-broadcast run reads (static structure and the
    run's fixed arrays), passed explicitly to the loop's body."""

    loop: ClosedLoop
    unravel: Callable
    schedule: _Schedule
    conditions: Optional[tuple]
    ts: Array
    t1: Array
    rtol: Array
    atol: Array
    solver: diffrax.AbstractSolver
    max_steps: int
    capacity: int
    event_triggered: bool

    @property
    def num_agents(self) -> int:
        return self.loop.game.num_agents


def held_broadcast_run(
    loop: ClosedLoop,
    y0: LoopState,
    t0,
    t1,
    ts,
    rtol,
    atol,
    bound,
    schedule: _Schedule,
    *,
    solver,
    max_steps: int,
    capacity: int,
    event_triggered: bool,
) -> HeldRun:
    """The closed loop with broadcasts held between communication instants, as a
    sequence of `diffeqsolve` segments (traceable; `jax.vmap` runs a batch).

    `capacity > 0` records each agent's first `capacity` message times and bounds the
    segments statically (reverse-mode differentiable, for `simulate`); `capacity = 0`
    records none and bounds the segments by a traced count, so that periods,
    thresholds and minimum intervals share one program (`montecarlo`)."""
    flat0, unravel = ravel_pytree(y0)
    held = _Held(
        loop, unravel, schedule, stop_conditions(loop.game, bound), ts, t1, rtol, atol,
        solver, max_steps, capacity, event_triggered,
    )
    held0 = _broadcast(held, t0, flat0)
    agents = jnp.arange(held.num_agents)
    init = _initial_carry(held, t0, flat0, held0)
    segment_limit = _segment_limit(held, t0)
    running = functools.partial(_running, held, segment_limit)
    segment = functools.partial(_segment, held, agents)
    if capacity > 0:
        final = eqxi.while_loop(
            running, segment, init, max_steps=segment_limit, kind="checkpointed"
        )
    else:
        final = jax.lax.while_loop(running, segment, init)
    return _held_run(held, final)


def _broadcast(held: _Held, t, flat):
    return held.loop.broadcast(t, held.unravel(flat))


def _excess(held: _Held, t, flat, sent):
    """Each agent's gap past its threshold, `(N,)`, with `sent` the held broadcasts."""
    n = held.num_agents
    b = _broadcast(held, t, flat).reshape(n, -1)
    gap = jnp.linalg.norm(b - sent.reshape(n, -1), axis=1)
    level = held.schedule.threshold + held.schedule.relative * jnp.linalg.norm(b, axis=1)
    return gap - level


def _field(held: _Held, t, y, sent):
    return ravel_pytree(held.loop.vector_field(t, held.unravel(y), broadcasts=sent))[0]


def _initial_carry(held: _Held, t0, flat0, held0) -> dict:
    """The loop's carry at `t0`: every agent has just sent its first message."""
    n, schedule, ts = held.num_agents, held.schedule, held.ts
    dtype = flat0.dtype
    times0 = jnp.full((n, max(held.capacity, 1)), jnp.inf, dtype).at[:, 0].set(t0)
    first = jnp.where(schedule.offset > 0, t0 + schedule.offset, t0 + schedule.period)
    saved = ts <= t0
    ys0 = jnp.where(saved[:, None], flat0[None, :], jnp.inf)
    return dict(
        t=t0,
        y=flat0,
        held=held0,
        last=jnp.full((n,), t0, dtype),
        next=first,
        count=jnp.ones((n,), jnp.int32),
        times=times0,
        ys=ys0,
        num_saved=jnp.sum(saved).astype(jnp.int32),
        result=jnp.asarray(0, jnp.int32),
        outcome=jnp.asarray(OUTCOME_SUCCESSFUL, jnp.int32),
        steps=jnp.zeros((3,), jnp.int32),
        segments=jnp.asarray(0, jnp.int32),
    )


def _segment_limit(held: _Held, t0):
    """How many segments cover the horizon: static with `capacity > 0`, traced else.

    Each segment ends at a message, a save time or a minimum interval's end, so this
    many segments cover the horizon; the loop stops at `t1` long before."""
    n, schedule, num_saves = held.num_agents, held.schedule, held.ts.shape[0]
    if held.capacity > 0:
        return num_saves + 2 * n * held.capacity + 2
    span = held.t1 - t0
    per_agent = jnp.where(
        jnp.isfinite(schedule.period),
        jnp.ceil(span / schedule.period),
        jnp.floor(span / jnp.where(schedule.min_interval > 0, schedule.min_interval, jnp.inf)),
    )
    return num_saves + 2 * n * (jnp.max(per_agent) + 2) + 2


def _running(held: _Held, segment_limit, c) -> Array:
    go = (c["t"] < held.t1) & (c["outcome"] == OUTCOME_SUCCESSFUL)
    return go if held.capacity > 0 else go & (c["segments"] < segment_limit)


def _segment(held: _Held, agents, c) -> dict:
    """One `diffeqsolve` from `c["t"]` to the next communication instant, save time or
    stop, then the messages sent there."""
    t_end, eligible = _segment_end(held, c)
    event = _segment_event(held, eligible, c["held"])
    sol = _solve_segment(held, c, t_end, event)
    t_e, y_e = sol.ts[-1], sol.ys[-1]
    steps, code, outcome = _segment_status(held, c, sol)
    sends = _senders(held, agents, c, t_e, y_e, sol.event_mask, outcome)
    return _after_messages(held, agents, c, t_e, y_e, sends, steps, code, outcome)


def _segment_end(held: _Held, c):
    """`(t_end, eligible)`: where the segment ends at the latest, and (event-triggered
    only, else `None`) which agents may send during it."""
    t, schedule, ts, num_saves = c["t"], held.schedule, held.ts, held.ts.shape[0]
    next_save = jnp.where(c["num_saved"] < num_saves, ts[jnp.minimum(c["num_saved"], num_saves - 1)], held.t1)
    t_end = jnp.minimum(held.t1, next_save)
    if not held.event_triggered:
        return jnp.minimum(t_end, jnp.min(c["next"])), None
    ready_at = c["last"] + schedule.min_interval
    eligible = ready_at <= t
    t_end = jnp.minimum(t_end, jnp.min(jnp.where(eligible, jnp.inf, ready_at)))
    return t_end, eligible


def _segment_event(held: _Held, eligible, sent) -> Optional[diffrax.Event]:
    """The segment's `diffrax.Event`: an eligible agent's threshold crossing (event-
    triggered), leaving the domain and diverging (with a bound); `None` for neither."""
    conds = []
    if held.event_triggered:
        def trigger(t, y, args, **kwargs):
            return jnp.max(jnp.where(eligible, _excess(held, t, y, sent), -1.0))

        conds.append(trigger)
    if held.conditions is not None:
        left, beyond = held.conditions
        unravel = held.unravel
        conds += [
            lambda t, y, args, **kw: left(unravel(y)),
            lambda t, y, args, **kw: beyond(unravel(y)),
        ]
    if not conds:
        return None
    return diffrax.Event(
        tuple(conds),
        root_finder=optx.Newton(rtol=1e-12, atol=1e-12) if held.event_triggered else None,
    )


def _solve_segment(held: _Held, c, t_end, event) -> diffrax.Solution:
    return diffrax.diffeqsolve(
        diffrax.ODETerm(functools.partial(_field, held)),
        held.solver,
        c["t"],
        t_end,
        None,
        c["y"],
        args=c["held"],
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.PIDController(
            rtol=held.rtol, atol=held.atol, jump_ts=held.loop.jump_ts
        ),
        max_steps=held.max_steps,
        throw=False,
        event=event,
    )


def _segment_status(held: _Held, c, sol):
    """`(steps, code, outcome)` after the segment: the summed step counts, diffrax's
    result code (a solver failure, or the step budget spent) and nejax's outcome."""
    failed = (sol.result != diffrax.RESULTS.successful) & (
        sol.result != diffrax.RESULTS.event_occurred
    )
    steps = c["steps"] + jnp.stack(
        [
            sol.stats["num_steps"],
            sol.stats["num_accepted_steps"],
            sol.stats["num_rejected_steps"],
        ]
    ).astype(jnp.int32)
    too_many = steps[0] > held.max_steps
    code = jnp.where(failed, sol.result._value, 0)
    code = jnp.where(
        too_many & ~failed, diffrax.RESULTS.max_steps_reached._value, code
    ).astype(jnp.int32)
    outcome = jnp.where(failed | too_many, OUTCOME_SOLVER, OUTCOME_SUCCESSFUL)
    if held.conditions is not None:
        left_hit, diverged_hit = sol.event_mask[-2], sol.event_mask[-1]
        outcome = jnp.where(diverged_hit, OUTCOME_DIVERGED, outcome)
        outcome = jnp.where(left_hit, OUTCOME_LEFT_DOMAIN, outcome)
    return steps, code, outcome.astype(jnp.int32)


def _senders(held: _Held, agents, c, t_e, y_e, mask, outcome) -> Array:
    """Who sends at `t_e`, `(N,)` booleans: none after a stop or at `t1`."""
    schedule = held.schedule
    if held.event_triggered:
        ready = c["last"] + schedule.min_interval <= t_e
        over = _excess(held, t_e, y_e, c["held"])
        tolerance = 1e-9 * (1.0 + schedule.threshold)
        sends = ready & (over >= -tolerance)
        # The agent whose crossing stopped the solve sends, round-off aside.
        crossing = jnp.argmax(jnp.where(ready, over, -jnp.inf))
        sends = sends | (mask[0] & (agents == crossing))
    else:
        sends = c["next"] <= t_e
    return sends & (outcome == OUTCOME_SUCCESSFUL) & (t_e < held.t1)


def _after_messages(held: _Held, agents, c, t_e, y_e, sends, steps, code, outcome) -> dict:
    """The carry at `t_e`: the senders' broadcasts held and their times recorded, the
    save times passed filled in."""
    ts, num_saves = held.ts, held.ts.shape[0]
    b = _broadcast(held, t_e, y_e)
    shape = (held.num_agents,) + (1,) * (b.ndim - 1)
    sent = jnp.where(sends.reshape(shape), b, c["held"])
    slot = jnp.minimum(c["count"], max(held.capacity, 1) - 1)
    times = c["times"].at[agents, slot].set(
        jnp.where(sends, t_e, c["times"][agents, slot])
    )
    now_saved = (ts <= t_e) & (jnp.arange(num_saves) >= c["num_saved"])
    ys = jnp.where(now_saved[:, None], y_e[None, :], c["ys"])
    return dict(
        t=t_e,
        y=y_e,
        held=sent,
        last=jnp.where(sends, t_e, c["last"]),
        next=jnp.where(sends, c["next"] + held.schedule.period, c["next"]),
        count=c["count"] + sends.astype(jnp.int32),
        times=times,
        ys=ys,
        num_saved=jnp.sum(ts <= t_e).astype(jnp.int32),
        result=code,
        outcome=outcome,
        steps=steps,
        segments=c["segments"] + 1,
    )


def _held_run(held: _Held, final: dict) -> HeldRun:
    stats = dict(
        num_steps=final["steps"][0],
        num_accepted_steps=final["steps"][1],
        num_rejected_steps=final["steps"][2],
        max_steps=jnp.asarray(held.max_steps),
        num_segments=final["segments"],
    )
    return HeldRun(
        ys=jax.vmap(held.unravel)(final["ys"]),
        result=results_from_code(final["result"]),
        outcome=final["outcome"],
        stats=stats,
        messages=final["count"],
        times=final["times"],
    )
