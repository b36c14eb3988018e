"""The exact fast path for linear closed loops (quadratic games, linear agents).

For a quadratic game every closed loop of the paper (the documentation page "The
paper, in our words" states the law) is affine in its state,
$\\dot y = A y + c$, so with the augmented state $z = (y, 1)$ and
$\\bar A = [[A, c], [0, 0]]$ the trajectory is exactly $z(t) = e^{\\bar A t} z(0)$.
`A` comes from `jax.jacfwd` of `ClosedLoop.vector_field` on the flattened state.
"""

from collections.abc import Callable
import functools

import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array, Float
from .._core.program import program, run_now
from .closed_loop import ClosedLoop, LoopState


def flat_vector_field(
    loop: ClosedLoop, template: LoopState
) -> tuple[Callable[[Array], Array], Array, Callable[[Array], LoopState]]:
    """The vector field on the flattened state: `(f, y_flat, unravel)`."""
    y_flat, unravel = ravel_pytree(template)

    def f(z):
        return ravel_pytree(loop.vector_field(0.0, unravel(z)))[0]

    return f, y_flat, unravel


def affine_parts(f: Callable[[Array], Array], y: Array) -> tuple[Array, Array]:
    """`(A, c)` with $f(z) = A z + c$ for an affine `f`, from `f` at `y` and at
    `y + e_j` (one batched evaluation: exact for affine maps up to rounding, and far
    cheaper to compile than `jax.jacfwd`)."""
    d = y.shape[0]
    points = jnp.concatenate([y[None, :], y[None, :] + jnp.eye(d, dtype=y.dtype)])
    values = jax.vmap(f)(points)
    A = (values[1:] - values[:1]).T
    return A, values[0] - A @ y


def augmented_matrix(loop: ClosedLoop, template: LoopState) -> Float[Array, "d+1 d+1"]:
    """$\\bar A = [[A, c], [0, 0]]$ with $f(y) = A y + c$ (for an affine closed loop)."""
    f, y, _ = flat_vector_field(loop, template)
    A, c = affine_parts(f, y)
    d = y.shape[0]
    top = jnp.concatenate([A, c[:, None]], axis=1)
    return jnp.concatenate([top, jnp.zeros((1, d + 1), A.dtype)], axis=0)


@program("nejax.second_difference")
def _second_difference(loop: ClosedLoop, template: LoopState, draws: Array):
    f, y, _ = flat_vector_field(loop, template)
    scale = 1.0 + jnp.max(jnp.abs(y))
    y1, y2, v = y + scale * draws[0], y + scale * draws[1], scale * draws[2]
    values = jax.vmap(f)(jnp.stack([y1 + v, y1, y2 + v, y2]))
    return values[0] - values[1] - values[2] + values[3], jnp.max(jnp.abs(values))


def is_affine(
    loop: ClosedLoop, template: LoopState, *, seed: int = 1234, rtol: float = 1e-9
) -> bool:
    """Whether the closed loop is affine in its state, $f(y) = A y + c$.

    Checked by the second difference $f(y_1 + v) - f(y_1) - f(y_2 + v) + f(y_2)$ at
    random $y_1, y_2, v$ (standard normal draws from numpy's generator seeded with
    `seed`, at the state's own scale), which is zero (to rounding, `rtol` times the
    largest $|f|$) for an affine $f$ and non-zero with probability one otherwise. A
    quadratic game with nejax's (always linear) agents passes. Non-finite values (a
    cost evaluated outside its domain) count as not affine.
    """
    size = sum(int(np.size(leaf)) for leaf in jax.tree_util.tree_leaves(template))
    draws = np.random.default_rng(seed).standard_normal((3, size))
    diff, scale = jax.device_get(run_now(_second_difference, loop, template, draws))
    if not (np.all(np.isfinite(diff)) and np.isfinite(scale)):
        return False
    return bool(np.max(np.abs(diff), initial=0.0) <= rtol * max(1.0, float(scale)))


@program("nejax.time_difference")
def _time_difference(loop: ClosedLoop, template: LoopState, draws: Array, times: Array):
    f, y, unravel = flat_vector_field(loop, template)
    z = y + (1.0 + jnp.max(jnp.abs(y))) * draws

    def at(t):
        return ravel_pytree(loop.vector_field(t, unravel(z)))[0]

    values = jax.vmap(at)(times)
    return values - values[:1], jnp.max(jnp.abs(values))


def is_autonomous(
    loop: ClosedLoop, template: LoopState, *, seed: int = 4321, rtol: float = 1e-9
) -> bool:
    """Whether the closed loop's vector field does not depend on time: `f(t, y)` at
    a random state $y$ and four random times in $[0, 100]$ agree (to `rtol` times the
    largest $|f|$). The paper's law passes; a law with dithers or schedules does not."""
    size = sum(int(np.size(leaf)) for leaf in jax.tree_util.tree_leaves(template))
    rng = np.random.default_rng(seed)
    draws, times = rng.standard_normal(size), np.concatenate([[0.0], rng.uniform(0, 100, 3)])
    diff, scale = jax.device_get(
        run_now(_time_difference, loop, template, draws, times)
    )
    if not (np.all(np.isfinite(diff)) and np.isfinite(scale)):
        return False
    return bool(np.max(np.abs(diff), initial=0.0) <= rtol * max(1.0, float(scale)))


def propagate(
    A_aug: Float[Array, "d d"], dt: Array, num_times: int, M0: Float[Array, "d k"]
) -> Float[Array, "times d k"]:
    """$M_k = e^{\\bar A k\\,dt} M_0$ for $k = 0..T-1$: one `expm`, then `T - 1` matrix
    products (uniform save times)."""
    E = expm(A_aug * dt)

    def step(M, _):
        return E @ M, M

    _, Ms = jax.lax.scan(step, M0, None, length=num_times)
    return Ms


def _expm_taylor(A: Array, degree: int) -> Array:
    norm = jnp.max(jnp.sum(jnp.abs(A), axis=-2))
    s = jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300)))
    s = jnp.clip(jnp.where(jnp.isfinite(s), s, 0.0), 0.0, 1023.0).astype(jnp.int32)
    X = A * jnp.exp2(-s.astype(A.dtype))
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    E = eye
    for k in range(degree, 0, -1):
        E = eye + (X @ E) / k
    return jax.lax.fori_loop(0, s, lambda _, M: M @ M, E)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _expm(A: Array, degree: int) -> Array:
    return _expm_taylor(A, degree)


def _expm_fwd(A, degree):
    return _expm_taylor(A, degree), A


def _expm_bwd(degree, A, G):
    # d<G, e^A> = <L(A^T, G), dA>, with the Frechet derivative L(A^T, G) the top-right
    # block of exp([[A^T, G], [0, A^T]]) (Higham, "Functions of Matrices", 2008,
    # thm. 3.6). G is scaled to A's norm first, so that it adds no squarings.
    n = A.shape[-1]
    scale = jnp.max(jnp.abs(G))
    size = jnp.maximum(jnp.max(jnp.sum(jnp.abs(A), axis=-2)), 1.0)
    unit = jnp.where(scale > 0, size / jnp.where(scale > 0, scale, 1.0), 0.0)
    zero = jnp.zeros_like(A)
    block = jnp.block([[A.T, G * unit], [zero, A.T]])
    L = _expm_taylor(block, degree)[:n, n:]
    return (jnp.where(scale > 0, L / jnp.where(unit > 0, unit, 1.0), zero),)


_expm.defvjp(_expm_fwd, _expm_bwd)


def expm(A: Float[Array, "d d"], *, degree: int = 18) -> Float[Array, "d d"]:
    """$e^A$ by scaling and squaring with a degree-18 Taylor polynomial.

    $A$ is scaled by $2^{-s}$ to 1-norm at most 1, where the Taylor remainder is below
    $1/19! < 10^{-17}$, then squared back $s$ times (a `fori_loop` over the traced
    count $s$). Only matrix products, so it compiles in a fraction of the time of
    `jax.scipy.linalg.expm` (whose Pade branches dominated the fast path's compile
    time) and batches under `vmap`.

    Reverse-mode differentiable (`jax.grad`, `jax.vjp`; a `jax.custom_vjp`, so not
    `jax.jvp`): the cotangent of $A$ for a cotangent $G$ of $e^A$ is the Frechet
    derivative $L(A^\\top, G)$, the top-right block of
    $\\exp\\begin{bmatrix} A^\\top & G \\\\ 0 & A^\\top \\end{bmatrix}$, computed by the
    same routine (the loop over $s$ itself is never differentiated). One routine serves
    the linear Monte-Carlo path (`propagate`) and the exact finite-horizon losses
    (`nejax._analysis.exact`).
    """
    return _expm(A, int(degree))
