"""The exact analysis of any law whose closed loop is affine: its steady state by the
regulator equations, and its error dynamics.

`nejax.exact_loss`, `nejax.worst_case(method='exact')`, `nejax.stationary_covariance`
and `nejax.frequency_response` treat the paper's law in its own error coordinates
(`nejax._analysis.error_coordinates`). Any other law (`nejax.AbstractLaw`) whose closed loop on a
quadratic game is affine and time-invariant, $\\dot y = A y + c$ (checked, not
declared), is treated here, in the coordinates of its raw state.

1. **Relevant coordinates.** Split the flattened state into the live exosystem states
   $w$ (the library's, $\\dot w = S w$) and the rest. Of the rest keep the coordinates
   that can reach the actions through the sparsity pattern of $A$ (zero padding, unused
   blocks and states the actions never see are dropped: they cannot change the
   actions, and a neutral mode among them would make the kept block look unstable).
   The pattern is taken at perturbed (or, under a trace, stand-in) values of the law's
   parameters, so that it depends on the structure only, not on a gain that happens
   to be zero. With $z$ the kept coordinates, the actions first (flat profile order):
   $\\dot z = A_{zz} z + A_{zw} w + c_z$.
2. **Steady state.** With $A_{zz}$ Hurwitz, $z^* = -A_{zz}^{-1} c_z$, and $\\Pi$ solves
   the regulator (Sylvester) equation $A_{zz}\\Pi - \\Pi S + A_{zw} = 0$, one Kronecker
   solve of size $z q_i$ per agent's exosystem (unique: the spectra of a Hurwitz
   $A_{zz}$ and of the marginally stable $S$ are disjoint). Then
   $\\varepsilon = z - z^* - \\Pi w$ obeys $\\dot\\varepsilon = A_{zz}\\varepsilon$ and
   $x - x^* = C\\varepsilon + C\\Pi w + (C z^* - x^*)$.
3. **Rejection.** The loop rejects the disturbance when $C\\Pi = 0$ (the internal-model
   principle, read off the numbers) and seeks the Nash equilibrium when $C z^* = x^*$.
   Then $x - x^* = C\\varepsilon$ with $\\varepsilon(0) = z(0) - z^* - \\Pi w(0)$, affine
   in $w(0)$, and every quadratic cost is the quadratic form of `nejax._analysis.exact`.

For the paper's law this gives the same losses, covariances and responses as its error
coordinates (a test checks it to round-off).
"""

import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array
from .._core.program import program, run_now
from .._loop.closed_loop import ClosedLoop, LoopState
from .._loop.linear import affine_parts, flat_vector_field, is_affine, is_autonomous
from .error_coordinates import raw_index


class AffineStructure(eqx.Module):
    """Which raw coordinates of the flattened `LoopState` the exact analysis keeps
    (`relevant`, the live actions first in flat profile order) and how many are
    actions. Static data, built on the host by `affine_structure`."""

    relevant: tuple[int, ...] = eqx.field(static=True)
    num_actions: int = eqx.field(static=True)


def require_time_invariant(loop: ClosedLoop, template: LoopState, what: str) -> None:
    """Raise a `ValueError` naming the law unless its closed loop does not depend on
    time: the law declares it (`AbstractLaw.autonomous`), and its right-hand side at a
    random state agrees at random times."""
    name = type(loop.agents).__name__
    if not loop.agents.autonomous:
        why = f"`{name}` depends on time (a dither or a time-varying gain)"
    elif not is_autonomous(*_generic(loop, template)):
        why = (
            f"`{name}` declares `autonomous = True`, but its right-hand side changes "
            "with time at a fixed state"
        )
    else:
        return
    raise ValueError(
        f"{what} needs a time-invariant closed loop, but {why}: the loop has no constant "
        "matrix and no stationary behaviour. Simulate it instead (`nejax.simulate`, "
        "`nejax.montecarlo`, `nejax.worst_case(..., method='ascent', t1=...)`)."
    )


def require_affine_law(loop: ClosedLoop, template: LoopState, what: str) -> None:
    """Raise a `ValueError` naming the law unless its closed loop is time-invariant and
    affine in the state (checked at random states)."""
    require_time_invariant(loop, template, what)
    if not is_affine(*_generic(loop, template)):
        raise ValueError(
            f"{what} needs an affine closed loop, but `{type(loop.agents).__name__}` on "
            "this game is not affine in its state (the second difference of its vector "
            "field at random states is not zero); simulate it instead "
            "(`nejax.simulate`, `nejax.montecarlo`, `nejax.worst_case(..., "
            "method='ascent', t1=...)`), or use `nejax.certify` for its linearisation at "
            "the equilibrium."
        )


def affine_structure(loop: ClosedLoop, template: LoopState) -> AffineStructure:
    """The `AffineStructure` of `loop` (see this module's docstring, step 1): from the
    sparsity of the closed loop's Jacobian at `template` for perturbed values of the
    law's parameters (for a loop that is not affine, the linearisation's). Runs on the
    host; the game must be concrete."""
    if check.is_traced(loop.game):
        raise ValueError(
            "the exact analysis of a law other than `nejax.Agents` needs the game's "
            "parameters concrete (they fix which states the actions depend on); call it "
            "outside `jax.jit`/`jax.vmap` over the game, or simulate."
        )
    index, size = raw_index(template)
    sizes = np.asarray(loop.game.action_sizes)
    live_actions = np.arange(loop.game.max_action_size)[None, :] < sizes[:, None]
    actions = np.sort(np.asarray(index.actions)[live_actions])
    everything_w = np.asarray(index.exosystem).reshape(-1)
    A = np.asarray(run_now(_pattern_matrix, *_generic(loop, template, always=True)))
    pattern = (A != 0) | ~np.isfinite(A)
    allowed = np.ones(size, bool)
    allowed[everything_w] = False
    keep = np.zeros(size, bool)
    keep[actions] = True
    while True:  # every coordinate that reaches a kept one
        grown = keep | (allowed & pattern[keep].any(axis=0))
        if (grown == keep).all():
            break
        keep = grown
    others = np.setdiff1d(np.nonzero(keep)[0], actions)
    return AffineStructure(
        relevant=tuple(int(j) for j in np.concatenate([actions, others])),
        num_actions=len(actions),
    )


@program("nejax.affine_loop.pattern")
def _pattern_matrix(loop: ClosedLoop, template: LoopState) -> Array:
    f, y, _ = flat_vector_field(loop, template)
    return jax.jacfwd(f)(y)


def _generic(loop: ClosedLoop, template: LoopState, *, always: bool = False):
    """`(loop, template)` as they are when concrete (unless `always`), else a generic
    concrete point of their structure: the law's floating-point parameters perturbed at
    random (traced ones replaced by stand-ins near 1), the graph's traced weights by
    ones, the template's traced leaves by zeros. Built eagerly, also inside a caller's
    trace, so that host-side checks can read it."""
    if not always and not check.is_traced((loop, template)):
        return loop, template
    rng = np.random.default_rng(20121)

    def perturbed(leaf):
        if not eqx.is_inexact_array(leaf):
            return leaf
        u = rng.uniform(-1.0, 1.0, np.shape(leaf))
        base = np.ones(np.shape(leaf)) if check.is_traced(leaf) else np.asarray(leaf)
        return np.asarray(base * (1.0 + 0.25 * u) + 0.01 * u, leaf.dtype)

    def concrete(fill):
        return lambda x: fill(np.shape(x), x.dtype) if check.is_traced(x) else x

    with jax.ensure_compile_time_eval():
        law = jax.tree_util.tree_map(perturbed, loop.agents)
        graph = jax.tree_util.tree_map(concrete(np.ones), loop.graph)
        generic = ClosedLoop(loop.game, law, graph)
    return generic, jax.tree_util.tree_map(concrete(np.zeros), template)


def affine_model(
    loop: ClosedLoop, template: LoopState, structure: AffineStructure
) -> tuple[Array, Array, Array, Array]:
    """`(A, A_w, S, c)`: the affine closed loop in its relevant coordinates,
    $\\dot z = A z + \\sum_i A_{w,i} w_i + c$, $\\dot w_i = S_i w_i$, with `A_w` of shape
    `(N, z, q)` and `S` of shape `(N, q, q)` (padded exosystem entries included: their
    columns are zero). Pure JAX: differentiable in the law's parameters."""
    f, y, _ = flat_vector_field(loop, template)
    A_raw, c_raw = affine_parts(f, jnp.zeros_like(y))
    rows = np.asarray(structure.relevant, int)
    blocks, _ = raw_index(template)
    blocks = np.asarray(blocks.exosystem)  # (N, q) raw positions
    A_w = jnp.stack([A_raw[np.ix_(rows, b)] for b in blocks])
    S = jnp.stack([A_raw[np.ix_(b, b)] for b in blocks])
    return A_raw[np.ix_(rows, rows)], A_w, S, c_raw[rows]


def steady_state(A: Array, A_w: Array, S: Array, c: Array, hurwitz: Array):
    """`(z_star, Pi)`: the steady state $z^* + \\Pi w$ of `affine_model`'s loop, from
    the regulator equations $A\\Pi_i - \\Pi_i S_i + A_{w,i} = 0$ (one Kronecker solve of
    size $z q$ per agent) and $A z^* + c = 0$; `Pi` has shape `(z, N q)`, the columns in
    `(N, q)` row-major order. Where `hurwitz` is false a stand-in stable matrix keeps
    the result finite (it is not used, and gradients stay zero, not NaN)."""
    z_dim, q = A.shape[0], S.shape[-1]
    A = jnp.where(hurwitz, A, -jnp.eye(z_dim, dtype=A.dtype))
    z_star = jnp.linalg.solve(A, -c)

    def block(A_wi, S_i):
        # vec(A P - P S) = (I (x) A - S^T (x) I) vec(P), vec stacking columns.
        lhs = jnp.kron(jnp.eye(q, dtype=A.dtype), A) - jnp.kron(
            S_i.T, jnp.eye(z_dim, dtype=A.dtype)
        )
        return jnp.linalg.solve(lhs, -A_wi.T.reshape(-1)).reshape(q, z_dim).T

    Pi = jax.vmap(block)(A_w, S)  # (N, z, q)
    return z_star, jnp.transpose(Pi, (1, 0, 2)).reshape(z_dim, -1)


def relevant_state(structure: AffineStructure, state: LoopState) -> Array:
    """The relevant coordinates $z$ of a `LoopState`."""
    return ravel_pytree(state)[0][np.asarray(structure.relevant, int)]
