"""A JAX solver for the Lyapunov equation $A^\\top X + X A + Q = 0$ with $A$ Hurwitz.

**Method: the matrix-sign-function Newton iteration** (Roberts 1971; Byers 1987). For
$A$ Hurwitz,

$$\\operatorname{sign}\\begin{bmatrix} A^\\top & Q \\\\ 0 & -A \\end{bmatrix}
= \\begin{bmatrix} -I & 2X \\\\ 0 & I \\end{bmatrix},$$

and Newton's iteration $Z \\leftarrow \\tfrac12(\\mu Z + (\\mu Z)^{-1})$ keeps the block
triangle, so it runs on two $n \\times n$ matrices:

$$A_{k+1} = \\tfrac12\\big(\\mu_k A_k + \\mu_k^{-1} A_k^{-1}\\big), \\qquad
F_{k+1} = \\tfrac12\\big(\\mu_k F_k + \\mu_k^{-1} A_k^{-\\top} F_k A_k^{-1}\\big),$$

from $A_0 = A$, $F_0 = Q$, with the Frobenius-norm scaling
$\\mu_k = (\\|A_k^{-1}\\|_F / \\|A_k\\|_F)^{1/2}$ while far from convergence. Then
$A_k \\to \\operatorname{sign}(A)$ and $F_k \\to 2X$ quadratically. The same iterate
decides stability: $\\operatorname{sign}(A) = -I$ exactly when $A$ is Hurwitz, so the
solver also returns whether $A_k$ reached $-I$ (an eigenvalue on or right of the
imaginary axis leaves it away from $-I$; one on the axis stalls the iteration). One
iteration costs one LU inverse and two products, $\\approx 4 n^3$ flops, and it only
uses `inv` and `matmul`, so it runs on CPU and GPU alike (no Schur or
non-symmetric eigen-decomposition, which JAX has on CPU only) and batches under
`vmap`. It needs no diagonalisable $A$ (closed loops with repeated poles are
defective).

**Size limit.** Measured on one core of a shared 2-core CPU (float64, single-threaded
XLA, after compilation; about 8 iterations each): n = 20: 0.3 ms, n = 80: 2 ms,
n = 150: 18 ms, n = 400: 0.26 s, n = 1000: 2.8 s per solve (a gradient through it
costs about twice that), with a relative error against `scipy.linalg` below
$3 \\cdot 10^{-14}$ and a relative residual below $10^{-14}$ for these random Hurwitz
matrices. Memory is a few $n \\times n$ matrices. The cost is $O(n^3)$ per iteration,
so the practical limit for repeated use (tuning) is about n = 1000: the sensor
network has 20 to 70 error states, OSNR in partial information 130, a random game of
N = 30 scalar agents 60 in full and about 930 in partial information (its N (N - 1)
estimates). A Kronecker solve, $(I \\otimes A^\\top + A^\\top \\otimes I)\\,
\\mathrm{vec}\\,X = -\\mathrm{vec}\\,Q$, would need an $n^2 \\times n^2$ system: 4 GB
already for n = 150. Accuracy degrades with the condition number of $A$ and as its
spectrum approaches the imaginary axis (which also slows the iteration; at most 100
iterations are run, and a matrix that has not reached $-I$ by then is reported as not
Hurwitz).

**Derivatives** come from implicit differentiation in a `jax.custom_vjp`, not
through the iterations: with $L(X) = A^\\top X + X A$ and a cotangent $\\bar X$, the
adjoint equation $A Y + Y A^\\top = \\bar X$ (another Lyapunov equation, with
$A^\\top$) gives $\\bar A = -(X Y^\\top + X^\\top Y)$ and $\\bar Q = -Y$. Reverse mode
only (`jax.grad`, `jax.vjp`); `jax.jvp` is not defined for it.
"""

import jax
import jax.numpy as jnp

from .._core.custom_types import Array, Float
from .._core.program import Program


_MAX_ITERATIONS = 100
_SCALE_UNTIL = 1e-2  # scale while the relative step is larger than this
_HURWITZ_TOL = 1e-6  # ||sign(A) + I||_F at which A counts as Hurwitz


def _sign_iteration(A: Array, Q: Array) -> tuple[Array, Array]:
    """`(X, hurwitz)` by the scaled Newton iteration (not differentiated)."""
    n = A.shape[-1]
    dtype = A.dtype
    eye = jnp.eye(n, dtype=dtype)
    eps = jnp.finfo(dtype).eps
    tol = 10.0 * n * eps

    def cond(carry):
        k, _, _, step, previous = carry
        stalled = (step >= previous) & (previous < 1e3 * tol)
        return (k < _MAX_ITERATIONS) & (step > tol) & ~stalled & ~jnp.isnan(step)

    def body(carry):
        k, Ak, Fk, step, _ = carry
        inv = jnp.linalg.inv(Ak)
        mu = jnp.sqrt(jnp.linalg.norm(inv) / jnp.linalg.norm(Ak))
        mu = jnp.where((step > _SCALE_UNTIL) & jnp.isfinite(mu) & (mu > 0), mu, 1.0)
        A_next = 0.5 * (mu * Ak + inv / mu)
        F_next = 0.5 * (mu * Fk + (inv.T @ Fk @ inv) / mu)
        new_step = jnp.linalg.norm(A_next - Ak) / jnp.maximum(
            jnp.linalg.norm(A_next), jnp.finfo(dtype).tiny
        )
        return k + 1, A_next, F_next, new_step, step

    inf = jnp.asarray(jnp.inf, dtype)
    _, Ak, Fk, _, _ = jax.lax.while_loop(cond, body, (0, A, Q, inf, inf))
    hurwitz = jnp.linalg.norm(Ak + eye) <= _HURWITZ_TOL
    hurwitz = hurwitz & jnp.all(jnp.isfinite(Fk))
    return 0.5 * Fk, hurwitz


@jax.custom_vjp
def _solve(A: Array, Q: Array) -> tuple[Array, Array]:
    return _sign_iteration(A, Q)


def _solve_fwd(A, Q):
    X, hurwitz = _sign_iteration(A, Q)
    return (X, hurwitz), (A, X, hurwitz)


def _solve_bwd(residuals, cotangents):
    A, X, hurwitz = residuals
    X_bar, _ = cotangents
    X_bar = jnp.where(hurwitz, X_bar, 0.0)
    # Y solves A Y + Y A^T = X_bar, i.e. (A^T)^T Y + Y A^T + (-X_bar) = 0.
    Y, _ = _sign_iteration(A.T, -X_bar)
    A_bar = -(X @ Y.T + X.T @ Y)
    Q_bar = -Y
    zero = jnp.zeros_like
    return jnp.where(hurwitz, A_bar, zero(A_bar)), jnp.where(
        hurwitz, Q_bar, zero(Q_bar)
    )


_solve.defvjp(_solve_fwd, _solve_bwd)


def solve_lyapunov(
    A: Float[Array, "n n"], Q: Float[Array, "n n"]
) -> tuple[Float[Array, "n n"], Array]:
    """Solve the Lyapunov equation $A^\\top X + X A + Q = 0$ for a Hurwitz $A$.

    For $A$ Hurwitz, $X = \\int_0^\\infty e^{A^\\top t} Q e^{A t} dt$ (the observability
    Gramian of $\\dot e = A e$ when $Q = C^\\top C$). The method, its size limit and its
    derivatives are described in this module's docstring: the matrix-sign-function
    Newton iteration, with gradients by the adjoint Lyapunov equation.

    **Arguments:**

    - `A`: a real square matrix, shape `(n, n)`.
    - `Q`: a real matrix of the same shape (symmetric or not).

    **Returns:** `(X, hurwitz)`: the solution and a boolean scalar, whether the
    iteration certified $A$ Hurwitz ($\\operatorname{sign}(A) = -I$). When `hurwitz`
    is `False` the equation has no Gramian solution and `X` is meaningless; its
    gradient is then zero. `jit`-, `vmap`- and `grad`-able (reverse mode).
    """
    A = jnp.asarray(A)
    Q = jnp.asarray(Q)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"`A` must be a square matrix, got shape {A.shape}.")
    if Q.shape != A.shape:
        raise ValueError(
            f"`Q` must have the shape of `A` {A.shape}, got {Q.shape}; the equation "
            "is A^T X + X A + Q = 0."
        )
    dtype = jnp.result_type(A, Q, float)
    if A.shape[0] == 0:
        return jnp.zeros(A.shape, dtype), jnp.asarray(True)
    return _solve_jit(A.astype(dtype), Q.astype(dtype))


_solve_jit = Program(_solve, "nejax.lyapunov.solve")
