"""The three ways `montecarlo` integrates a chunk of trajectories (`linear`, `vmap`,
`batched`), as one compiled function of the problem and the chunk."""

import diffrax
import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array
from .._core.program import program
from .._core.progress import announce_compilation
from .._games.game import cost_values, Game
from .._games.quadratic import is_quadratic
from .._loop.closed_loop import (
    ClosedLoop,
    diverged,
    left_domain,
    state_scale,
    stop_conditions,
)
from .._loop.linear import (
    affine_parts,
    augmented_matrix,
    flat_vector_field,
    is_affine,
    propagate,
)
from .._loop.solution import (
    outcome_code,
    OUTCOME_DIVERGED,
    OUTCOME_LEFT_DOMAIN,
    OUTCOME_SUCCESSFUL,
)
from .._loop.trajectory import (  # noqa: F401  (re-exported: the strategies' vocabulary)
    _consensus_vector,
    _final_actions,
    _lambda2,
    _ne_error,
    _with_w,
    game_for,
    graph_for,
    loop_for,
    Problem,
    x_star_for,
)
from .sharding import shard_over_batch


SUCCESS = int(diffrax.RESULTS.successful._value)
METHODS = ("auto", "linear", "vmap", "batched")


# ----------------------------------------------------------------------------------
# Sub-batch computations: each maps (problem, (idx, w)) to per-trajectory outputs
# `ne` (B, T), `consensus` (B,), `actions` (B, *profile), `code` (B,), `lambda2` (B,).


def _step_rule(problem: Problem, norm=None, jump_ts=None):
    """`(stepsize_controller, dt0)` of the ODE path: the fixed step `problem.dt`, or
    a PID controller on `rtol`, `atol` (with `norm` for a batch carried in the
    state); either steps to every switch of a time-varying graph (`jump_ts`)."""
    if problem.dt is not None:  # refused on the host with a switching graph
        return diffrax.ConstantStepSize(), problem.dt
    options = {} if norm is None else dict(norm=norm)
    return (
        diffrax.PIDController(rtol=problem.rtol, atol=problem.atol, jump_ts=jump_ts, **options),
        None,
    )


def _diffrax_one(problem: Problem, idx, w):
    loop = loop_for(problem, idx)
    x_star = x_star_for(problem, idx)
    y0 = _with_w(problem.template, w)
    ts = problem.ts
    saveat = diffrax.SaveAt(
        subs=[
            diffrax.SubSaveAt(ts=ts, fn=lambda t, y, a: _ne_error(loop, y, x_star)),
            diffrax.SubSaveAt(t1=True),
        ]
    )
    event = None
    if problem.divergence_bound is not None:
        bound = problem.divergence_bound * (
            state_scale(y0) + jnp.max(jnp.abs(problem.x_stars))
        )
        left, beyond = stop_conditions(loop.game, bound)
        event = diffrax.Event(
            (lambda t, y, a, **kw: left(y), lambda t, y, a, **kw: beyond(y))
        )
    controller, dt0 = _step_rule(problem, jump_ts=loop.jump_ts)
    sol, ne, y1, outcome = _solve_saved(
        problem, loop.vector_field, dt0, y0, saveat, controller, event
    )
    return dict(
        ne=ne,
        consensus=jnp.linalg.norm(_consensus_vector(loop, y1)),
        actions=_final_actions(loop, y1),
        code=jnp.asarray(sol.result._value, jnp.int32),
        outcome=outcome,
        lambda2=_lambda2(problem, loop),
    )


def _solve_saved(problem: Problem, field, dt0, y0, saveat, controller, event):
    """`(sol, ne, y1, outcome)`: one diffrax solve over the problem's save times,
    unthrown, saving the NE error and the final state (`saveat`'s two sub-saves)."""
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        problem.solver,
        problem.ts[0],
        problem.ts[-1],
        dt0,
        y0,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=problem.max_steps,
        throw=False,
        event=event,
    )
    ne, y1 = sol.ys
    y1 = jax.tree_util.tree_map(lambda a: a[-1], y1)
    outcome = outcome_code(sol.result, sol.event_mask if event is not None else None)
    return sol, ne, y1, outcome


def _held_one(problem: Problem, idx, w):
    """One trajectory with sampled or event-triggered communication."""
    from .._loop.communication import held_broadcast_run

    loop = loop_for(problem, idx)
    x_star = x_star_for(problem, idx)
    y0 = _with_w(problem.template, w)
    ts = problem.ts
    bound = None
    if problem.divergence_bound is not None:
        bound = problem.divergence_bound * (
            state_scale(y0) + jnp.max(jnp.abs(problem.x_stars))
        )
    run = held_broadcast_run(
        loop, y0, ts[0], ts[-1], ts, problem.rtol, problem.atol, bound,
        problem.communication, solver=problem.solver, max_steps=problem.max_steps,
        capacity=problem.message_capacity, event_triggered=problem.event_triggered,
    )
    ne = jax.vmap(lambda y: _ne_error(loop, y, x_star))(run.ys)
    y1 = jax.tree_util.tree_map(lambda a: a[-1], run.ys)
    return dict(
        ne=ne,
        consensus=jnp.linalg.norm(_consensus_vector(loop, y1)),
        actions=_final_actions(loop, y1),
        code=jnp.asarray(run.result._value, jnp.int32),
        outcome=run.outcome,
        lambda2=_lambda2(problem, loop),
        messages=run.messages,
    )


def _vmap_batch(problem: Problem, batch):
    idx, w = batch
    one = _diffrax_one if problem.communication is None else _held_one
    return jax.vmap(lambda i, wi: one(problem, i, wi))(idx, w)


def _batch_max_rms(tree) -> Array:
    """Step-size control norm for a batch carried in the state: the worst element's
    RMS norm, so every trajectory meets the tolerance."""
    leaves = [x.reshape(x.shape[0], -1) for x in jax.tree_util.tree_leaves(tree)]
    flat = jnp.concatenate(leaves, axis=1)
    return jnp.max(jnp.sqrt(jnp.mean(flat**2, axis=1)))


def _batched_state(problem: Problem, batch):
    idx, w = batch
    base = loop_for(problem, idx[0])
    x_stars = jax.vmap(lambda i: x_star_for(problem, i))(idx)
    if problem.varying:
        loops = jax.vmap(lambda i: loop_for(problem, i))(idx)

        def field(t, ys, args):
            return jax.vmap(lambda loop, y: loop.vector_field(t, y))(loops, ys)

        lambda2 = jax.vmap(lambda loop: _lambda2(problem, loop))(loops)
        games = loops.game
    else:

        def field(t, ys, args):
            return jax.vmap(lambda y: base.vector_field(t, y))(ys)

        lambda2 = jnp.broadcast_to(_lambda2(problem, base), idx.shape)
        games = None

    def save_ne(t, ys, args):
        return jax.vmap(lambda y, x: _ne_error(base, y, x))(ys, x_stars)

    y0 = jax.vmap(lambda wi: _with_w(problem.template, wi))(w)
    saveat = diffrax.SaveAt(
        subs=[diffrax.SubSaveAt(ts=problem.ts, fn=save_ne), diffrax.SubSaveAt(t1=True)]
    )
    event = None
    if problem.divergence_bound is not None:
        # One solve for the chunk: stop at the first bad trajectory; the chunk is
        # then rerun with `vmap` so that only that trajectory is marked.
        bounds = problem.divergence_bound * (
            jax.vmap(state_scale)(y0) + jnp.max(jnp.abs(problem.x_stars))
        )

        def any_left(t, ys, a, **kw):
            if games is None:
                return jnp.any(jax.vmap(lambda y: left_domain(base.game, y))(ys))
            return jnp.any(jax.vmap(lambda y, g: left_domain(g, y))(ys, games))

        def any_diverged(t, ys, a, **kw):
            return jnp.any(jax.vmap(diverged)(ys, bounds))

        event = diffrax.Event((any_left, any_diverged))
    # One graph schedule for the chunk (per-trajectory failures run with `vmap`).
    controller, dt0 = _step_rule(problem, norm=_batch_max_rms, jump_ts=base.jump_ts)
    sol, ne, y1, outcome = _solve_saved(problem, field, dt0, y0, saveat, controller, event)
    return dict(
        ne=ne.T,
        outcome=jnp.broadcast_to(outcome, idx.shape),
        consensus=jax.vmap(lambda y: jnp.linalg.norm(_consensus_vector(base, y)))(y1),
        actions=jax.vmap(lambda y: _final_actions(base, y))(y1),
        code=jnp.full(idx.shape, sol.result._value, jnp.int32),
        lambda2=lambda2,
    )


def _linear_maps(problem: Problem, loop: ClosedLoop):
    """For one graph: `X` of shape (T, n, 1 + p) and `C`, `Xf` at $t_1$ such that, with
    $a = (1, \\mathrm{vec}\\,w(0))$, $x(t_k) = X_k a$, the consensus vector at $t_1$ is
    $C a$ and $x(t_1) = X_{T-1} a$. Exact (matrix exponential)."""
    template = problem.template
    A_aug = augmented_matrix(loop, template)
    _, y_base, unravel = flat_vector_field(loop, template)
    w_shape = template.exosystem.shape

    def embed(wflat):
        return ravel_pytree(_with_w(template, wflat.reshape(w_shape)))[0]

    p = int(np.prod(w_shape))
    zeros = jnp.zeros((p,), y_base.dtype)
    B, base = affine_parts(embed, zeros)
    d = base.shape[0]
    M0 = jnp.zeros((d + 1, 1 + p), base.dtype)
    M0 = M0.at[:d, 0].set(base).at[d, 0].set(1.0).at[:d, 1:].set(B)
    ts = problem.ts
    dt = ts[1] - ts[0] if ts.shape[0] > 1 else jnp.zeros((), ts.dtype)
    Ms = propagate(A_aug, dt, ts.shape[0], M0)[:, :d]  # (T, d, 1 + p)

    def actions(yflat):
        return loop.game.padded_to_flat(unravel(yflat).actions)

    def consensus(yflat):
        return _consensus_vector(loop, unravel(yflat))

    Cx = affine_parts(actions, y_base)[0]  # (n, d): linear maps of the state
    Cc = affine_parts(consensus, y_base)[0]
    X = jnp.einsum("nd,tdp->tnp", Cx, Ms)
    C = Cc @ Ms[-1]
    return X, C


def _linear_fixed(problem: Problem, batch, maps):
    idx, w = batch
    X, C = maps
    b = w.shape[0]
    a = jnp.concatenate([jnp.ones((b, 1), w.dtype), w.reshape(b, -1)], axis=1)
    x = jnp.einsum("bp,tnp->btn", a, X)
    ne = jnp.linalg.norm(x - problem.x_stars[0][None, None, :], axis=-1)
    loop = loop_for(problem, idx[0])
    game = problem.game
    return dict(
        ne=ne,
        consensus=jnp.linalg.norm(a @ C.T, axis=-1),
        actions=game.to_profile(x[:, -1]),
        code=jnp.full((b,), SUCCESS, jnp.int32),
        outcome=_linear_outcome(problem, game, x, a),
        lambda2=jnp.broadcast_to(_lambda2(problem, loop), (b,)),
    )


def _linear_outcome(problem: Problem, game: Game, x, a) -> Array:
    """`simulate`'s verdicts at the save times: `"left_domain"` when a cost is not
    finite at the actions, `"diverged"` when the actions pass the divergence bound."""
    b = x.shape[0]
    if problem.divergence_bound is None:
        return jnp.zeros((b,), jnp.int32)
    scale = 1.0 + jnp.maximum(
        jnp.max(jnp.abs(a[:, 1:]), axis=1, initial=0.0),
        jnp.max(jnp.abs(problem.template.actions)),
    )
    bound = problem.divergence_bound * (scale + jnp.max(jnp.abs(problem.x_stars)))
    size = jnp.max(jnp.abs(x.reshape(b, -1)), axis=1)
    diverged = ~(size <= bound)
    outcome = jnp.where(diverged, OUTCOME_DIVERGED, OUTCOME_SUCCESSFUL)
    if problem.check_domain:
        costs = jax.vmap(jax.vmap(lambda xt: cost_values(game, game.to_profile(xt))))(x)
        left = ~jnp.all(jnp.isfinite(costs.reshape(b, -1)), axis=1)
        outcome = jnp.where(left, OUTCOME_LEFT_DOMAIN, outcome)
    return outcome.astype(jnp.int32)


def _linear_varying(problem: Problem, batch):
    idx, w = batch

    def one(i, wi):
        loop = loop_for(problem, i)
        X, C = _linear_maps(problem, loop)
        a = jnp.concatenate([jnp.ones((1,), wi.dtype), wi.reshape(-1)])
        x = X @ a
        return dict(
            ne=jnp.linalg.norm(x - x_star_for(problem, i)[None, :], axis=-1),
            consensus=jnp.linalg.norm(C @ a),
            actions=problem.game.to_profile(x[-1]),
            code=jnp.asarray(SUCCESS, jnp.int32),
            outcome=_linear_outcome(problem, loop.game, x[None], a[None])[0],
            lambda2=_lambda2(problem, loop),
        )

    return jax.vmap(one)(idx, w)


def _settling(ts, ne, tol):
    below = ne < tol
    bad_after = jnp.flip(jnp.cumsum(jnp.flip(~below, axis=-1), axis=-1), axis=-1)
    ok_after = bad_after == 0
    first = jnp.argmax(ok_after, axis=-1)
    return jnp.where(ok_after[..., -1], ts[first], jnp.inf)


def compute_chunk(problem: Problem, idx, w, valid, maps):
    """One chunk of trajectories (padded to the chunk size; `valid` marks real ones)."""
    method = problem.method
    announce_compilation(
        f"the {method} strategy for chunks of {idx.shape[0]} trajectories"
    )
    if problem.perturbation is not None:  # noise or a plant disturbance
        from .._loop.perturbed import montecarlo_batch

        def sub(params, batch):
            return montecarlo_batch(params, batch)

        params = problem
    elif method == "linear" and not problem.varying:
        def sub(params, batch):
            prob, mp = params
            return _linear_fixed(prob, batch, mp)
        params = (problem, maps)
    else:
        fn = {"linear": _linear_varying, "vmap": _vmap_batch, "batched": _batched_state}[method]

        def sub(params, batch):
            return fn(params, batch)

        params = problem
    dyn, static = eqx.partition(params, eqx.is_array)

    def sharded(dyn, batch):
        return sub(eqx.combine(dyn, static), batch)

    out = shard_over_batch(sharded, problem.num_devices)(dyn, (idx, w))
    ne = out["ne"]
    ts, tol = problem.ts, problem.tol
    final = ne[:, -1]
    per = dict(
        final_ne_error=final,
        settling_time=_settling(ts, ne, tol),
        peak_ne_error=jnp.max(ne, axis=1),
        final_consensus_error=out["consensus"],
        final_actions=out["actions"],
        result=out["code"],
        outcome=out["outcome"],
        lambda2=out["lambda2"],
    )
    if "messages" in out:
        per["messages"] = out["messages"]
    per["ne_error"] = ne
    v = valid[:, None]
    # An error of exactly 0 (a start at the NE) enters the geometric mean as 1e-300.
    safe = jnp.where(jnp.isfinite(ne), ne, 1.0)
    use_log = v & jnp.isfinite(ne)
    final_key = jnp.where(valid, jnp.where(jnp.isnan(final), jnp.inf, final), -jnp.inf)
    worst = jnp.argmax(final_key)
    per_chunk = dict(
        env_min=jnp.min(jnp.where(v, jnp.where(jnp.isnan(ne), jnp.inf, ne), jnp.inf), axis=0),
        env_max=jnp.max(jnp.where(v, jnp.where(jnp.isnan(ne), jnp.inf, ne), -jnp.inf), axis=0),
        env_logsum=jnp.sum(jnp.where(use_log, jnp.log(jnp.maximum(safe, 1e-300)), 0.0), axis=0),
        env_count=jnp.sum(use_log, axis=0),
        worst_key=final_key[worst],
        worst_curve=ne[worst],
    )
    if problem.perturbation is not None and problem.perturbation.noise is not None:
        from .._loop.perturbed import noise_chunk_statistics

        extra, extra_chunk = noise_chunk_statistics(problem, ne, valid)
        per.update(extra)
        per_chunk.update(extra_chunk)
    return per, per_chunk


@program("nejax.montecarlo.chunk")
def run_chunk(problem: Problem, idx, w, valid, maps):
    return compute_chunk(problem, idx, w, valid, maps)


@program("nejax.montecarlo.linear_maps")
def fixed_graph_linear_maps(problem: Problem):
    announce_compilation("the closed loop's matrix exponential (the linear path)")
    return _linear_maps(problem, loop_for(problem, jnp.zeros((), jnp.int32)))


@program("nejax.costs_finite")
def _costs_finite_at(game: Game, profiles):
    return jnp.all(jnp.isfinite(jax.vmap(lambda x: cost_values(game, x))(profiles)))


def has_domain(game: Game, x_star, template) -> bool:
    """Whether the costs are NaN/inf somewhere near the trajectories: 16 random
    profiles around $x^*$ at three times the initial state's scale. A quadratic cost
    without a marked domain is finite everywhere, and the linear path then skips the
    (costly: every cost at every save time) domain check."""
    leaves = jax.tree_util.tree_leaves(template)
    scale = 3.0 * (1.0 + max(float(np.max(np.abs(np.asarray(v)), initial=0.0)) for v in leaves))
    x_star = np.asarray(x_star)
    draws = np.random.default_rng(4321).standard_normal((16,) + x_star.shape)
    probes = (x_star[None] + scale * draws).astype(x_star.dtype)
    return not bool(_costs_finite_at(game, probes))


def resolve_method(method, loop, template, solver, state_size, max_linear_size, fixed_step=False):
    """The strategy `method` stands for (`"auto"` resolved; a fixed step never
    resolves to the exact linear path, which has no step)."""
    implicit = isinstance(solver, diffrax.AbstractImplicitSolver)
    autonomous = loop.agents.autonomous
    if method == "linear":
        if not autonomous:
            raise ValueError(
                f"`method='linear'` needs an autonomous closed loop, but "
                f"`{type(loop.agents).__name__}` depends on time; use `method='auto'`."
            )
        if not is_affine(loop, template):
            raise ValueError(
                "`method='linear'` needs an affine closed loop (a quadratic game), but "
                "its Jacobian differs between two random states; use `method='auto'`."
            )
        return "linear"
    if method == "batched" and loop.network is not None and _per_trajectory_network(loop):
        raise ValueError(
            "`method='batched'` shares one step size over a chunk, but every trajectory "
            "has its own link failures (switching times); use `method='vmap'` or "
            "'auto'."
        )
    if method != "auto":
        return method
    # The loop reads the game's gradients, so it can only be affine for a quadratic
    # game: that check is the smaller program (and `tune` shares it).
    if (
        not fixed_step
        and autonomous
        and state_size <= max_linear_size
        and is_quadratic(loop.game)
        and is_affine(loop, template)
    ):
        return "linear"
    if implicit or (loop.network is not None and _per_trajectory_network(loop)):
        return "vmap"
    return "batched"


def _per_trajectory_network(loop) -> bool:
    from .._games.network import FailureHistory

    return isinstance(loop.network, FailureHistory)
