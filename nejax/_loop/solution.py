"""The result of a simulation."""

import dataclasses
from typing import Any, Optional, TYPE_CHECKING

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array, Float


if TYPE_CHECKING:
    from .closed_loop import ClosedLoop, LoopState


STATUS_NAMES = {
    int(item._value): name for name, item in diffrax.RESULTS._name_to_item.items()
}


OUTCOME_SUCCESSFUL = 0
OUTCOME_SOLVER = 1
OUTCOME_LEFT_DOMAIN = 2
OUTCOME_DIVERGED = 3
OUTCOME_NAMES = {
    OUTCOME_SUCCESSFUL: "successful",
    OUTCOME_LEFT_DOMAIN: "left_domain",
    OUTCOME_DIVERGED: "diverged",
}
"""`Solution.outcome` codes; `OUTCOME_SOLVER` defers to diffrax's `result` name."""


def outcome_code(result, event_mask) -> Array:
    """`Solution.outcome` from diffrax's `result` and the `event_mask` of the stop
    conditions `(left_domain, diverged)` (None without them)."""
    ok = result == diffrax.RESULTS.successful
    outcome = jnp.where(ok, OUTCOME_SUCCESSFUL, OUTCOME_SOLVER)
    if event_mask is not None:
        domain_hit, diverged_hit = event_mask
        outcome = jnp.where(diverged_hit, OUTCOME_DIVERGED, outcome)
        outcome = jnp.where(domain_hit, OUTCOME_LEFT_DOMAIN, outcome)
    return outcome.astype(jnp.int32)


def status_name(result: Any) -> str:
    """A readable name for a (single) `diffrax.RESULTS` value."""
    code = int(np.asarray(result._value if hasattr(result, "_value") else result))
    return STATUS_NAMES.get(code, f"failed ({code})")


class Solution(eqx.Module):
    """A simulated closed loop, saved at `ts`. Profiles have the game's profile shape.

    - `ts`: save times, shape `(T,)`.
    - `actions`: $x(t)$, shape `(T, *profile)`.
    - `derivatives`: $x^{(k)}(t)$, $k = 1..r-1$, shape `(T, r - 1, *profile)`.
    - `predictions`: $\\gamma(t) = x + \\sum_k c_k x^{(k)}$, shape `(T, *profile)`.
    - `estimates`: $\\boldsymbol{\\gamma}^i(t)$ with own block the real prediction,
      shape `(T, N, *profile)`, or `None` in full information.
    - `observer`: $\\xi(t)$, shape `(T, N, q)`; `exosystem`: $w(t)$, shape `(T, N, q)`.
    - `disturbance`: $d(t)$ and `disturbance_estimate`: $D(K v^{r-1} + \\xi)$, shape
      `(T, *profile)`.
    - `ne_error`: $\\|x(t) - x^*\\|$, shape `(T,)`; `consensus_error`:
      $\\|\\boldsymbol{\\gamma} - 1_N \\otimes \\gamma\\|$, shape `(T,)`.
    - `x_star`: the Nash equilibrium used for `ne_error`.
    - `result`: diffrax's `RESULTS` code; `succeeded` is `result == successful`
      (per element when `vmap`-ped); `status` names it.
    - `stats`: diffrax's statistics (steps taken, rejected, ...).
    - `outcome`: nejax's verdict per element (`None` when not computed): 0 successful,
      1 a solver failure named by `result` (e.g. `"max_steps_reached"`), 2 the
      trajectory left the cost's domain (a cost turned NaN/inf at the actions), 3 it
      diverged (a state grew past `simulate`'s `divergence_bound` or became
      non-finite). `status` names it.
    - `messages`: with sampled or event-triggered communication (`communication=`),
      the broadcasts each agent sent over the horizon, shape `(N,)` (the one at $t_0$
      included); `None` for continuous communication.
    - `broadcast_times`: their times, shape `(N, capacity)`, padded with `inf`;
      `inter_event_times(i)` lists agent `i`'s intervals.
    """

    ts: Float[Array, " times"]
    actions: Array
    derivatives: Array
    predictions: Array
    estimates: Optional[Array]
    observer: Array
    exosystem: Array
    disturbance: Array
    disturbance_estimate: Array
    ne_error: Float[Array, " times"]
    consensus_error: Float[Array, " times"]
    x_star: Array
    result: diffrax.RESULTS
    stats: dict
    outcome: Optional[Array] = None
    messages: Optional[Array] = None
    broadcast_times: Optional[Array] = None

    def inter_event_times(self, agent: int) -> np.ndarray:
        """The intervals between agent `agent`'s consecutive broadcasts (host, numpy)."""
        if self.broadcast_times is None:
            raise ValueError(
                "inter_event_times: this run communicated continuously; simulate with "
                "`communication=nejax.Sampled(...)` or `nejax.EventTriggered(...)`."
            )
        times = np.asarray(self.broadcast_times)
        if times.ndim != 2:
            raise ValueError(
                "inter_event_times: this `Solution` is a batch; index one element first "
                "(`jax.tree_util.tree_map(lambda x: x[k], solution)`)."
            )
        agent = int(agent)
        if not 0 <= agent < times.shape[0]:
            raise ValueError(
                f"inter_event_times: `agent` must be in [0, {times.shape[0]}), got {agent}."
            )
        row = times[agent]
        return np.diff(row[np.isfinite(row)])

    @property
    def succeeded(self) -> Array:
        """Whether diffrax's solve succeeded (`result == successful`), per element of a
        batch."""
        code = self.result._value
        if isinstance(code, jax.core.Tracer):
            return self.result == diffrax.RESULTS.successful
        # On the host: numpy (an eager comparison would compile a kernel).
        return np.asarray(code) == int(diffrax.RESULTS.successful._value)

    @property
    def status(self) -> Any:
        """`"successful"`, `"max_steps_reached"`, `"left_domain"`, `"diverged"`, ...;
        an array of names for a batch."""
        codes = np.asarray(self.result._value)
        if self.outcome is None:
            outcome = np.full(codes.shape, OUTCOME_SOLVER)
        else:
            outcome = np.broadcast_to(np.asarray(self.outcome), codes.shape)

        def name(code, out):
            return OUTCOME_NAMES.get(int(out)) or status_name(code)

        if codes.ndim == 0:
            return name(codes, outcome)
        return np.vectorize(name, otypes=[object])(codes, outcome)

    @property
    def final_ne_error(self) -> Array:
        """$\\|x(t_1) - x^*\\|$, the last saved NE error."""
        return self.ne_error[..., -1]


_RESULTS_TREE = jax.tree_util.tree_structure(diffrax.RESULTS.successful)


def results_from_code(code) -> diffrax.RESULTS:
    """The `diffrax.RESULTS` item of a code (an integer array, traced or not)."""
    return jax.tree_util.tree_unflatten(_RESULTS_TREE, [code])


def solution_to_plain(solution: Solution) -> dict:
    """The fields of a `Solution` as a dict of arrays (`result` as its code): what a
    compiled program returns (`nejax._core.program` stores plain containers only)."""
    fields = {f.name: getattr(solution, f.name) for f in dataclasses.fields(solution)}
    fields["result"] = solution.result._value
    return fields


def solution_from_plain(fields: dict) -> Solution:
    """The inverse of `solution_to_plain`."""
    return Solution(**dict(fields, result=results_from_code(fields["result"])))


def solution_from_states(
    loop: "ClosedLoop", ts, ys: "LoopState", x_star, result, stats, *, outcome=None
) -> Solution:
    """Package saved `LoopState`s (leading time axis) as a `Solution`."""
    game = loop.game
    n_agents = game.num_agents

    def profile(padded):
        return game.to_profile(game.padded_to_flat(padded))

    def per_time(y: "LoopState"):
        derivs = jnp.moveaxis(y.derivatives, 1, 0)
        est = None
        if y.estimates is not None:
            est = loop.stacked_predictions(y).reshape((n_agents,) + game.profile_shape)
        x = profile(y.actions)
        return dict(
            actions=x,
            derivatives=jax.vmap(profile)(derivs),
            predictions=profile(loop.predictions(y)),
            estimates=est,
            disturbance=profile(loop.disturbance(y)),
            disturbance_estimate=profile(loop.disturbance_estimate(y)),
            ne_error=jnp.linalg.norm(game.to_flat(x - x_star)),
            consensus_error=loop.consensus_error(y),
        )

    out = jax.vmap(per_time)(ys)
    return Solution(
        ts=ts,
        observer=ys.observer,
        exosystem=ys.exosystem,
        x_star=x_star,
        result=result,
        stats=stats,
        outcome=outcome,
        **out,
    )
