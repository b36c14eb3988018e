"""Disturbance exosystems $\\dot w = S w$, $d = D w$, and observer-gain design."""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Float


class Exosystem(eqx.Module):
    """A disturbance generator $\\dot w = S w$, $d = D w$, $w \\in R^q$, $d \\in R^{n_i}$.

    **Arguments:**

    - `S`: shape `(q, q)`, marginally stable.
    - `D`: shape `(n_i, q)`, with $(S, D)$ observable.

    The agent knows `S` and `D`, not $w(0)$.
    """

    S: Float[Array, "q q"]
    D: Float[Array, "dim q"]

    def __init__(self, S: ArrayLike, D: ArrayLike):
        S = jnp.asarray(S, jnp.result_type(float))
        D = jnp.asarray(D, jnp.result_type(float))
        if S.ndim != 2 or S.shape[0] != S.shape[1]:
            raise ValueError(f"`S` must be a square (q, q) matrix, got shape {S.shape}.")
        if D.ndim != 2 or D.shape[1] != S.shape[0]:
            raise ValueError(
                f"`D` must have shape (n_i, q) = (n_i, {S.shape[0]}) to match `S`, got "
                f"{D.shape}."
            )
        if not isinstance(S, jax.core.Tracer) and not isinstance(D, jax.core.Tracer):
            _check_exosystem(np.asarray(S), np.asarray(D))
        self.S = S
        self.D = D

    @property
    def state_size(self) -> int:
        return self.S.shape[0]

    @property
    def output_size(self) -> int:
        return self.D.shape[0]


def _check_exosystem(S: np.ndarray, D: np.ndarray) -> None:
    q = S.shape[0]
    if q == 0:
        return
    if not (np.all(np.isfinite(S)) and np.all(np.isfinite(D))):
        raise ValueError("`S` and `D` must be finite.")
    obs = np.concatenate([D @ np.linalg.matrix_power(S, k) for k in range(q)])
    if np.linalg.matrix_rank(obs, tol=1e-9 * max(1.0, np.abs(obs).max())) < q:
        raise ValueError(
            "The exosystem (S, D) is not observable, so no observer gain K can place "
            "sigma(S - K D); remove the unobservable modes of `S` (they never reach d)."
        )
    eig = np.linalg.eigvals(S)
    scale = max(1.0, np.abs(eig).max())
    if np.any(eig.real > 1e-9 * scale):
        raise ValueError(
            f"`S` has eigenvalues with positive real part {eig[eig.real > 0]}: the "
            "exosystem must be marginally stable (eigenvalues on the imaginary axis)."
        )


def constant(dim: int = 1) -> Exosystem:
    """A constant unknown disturbance $d \\in R^{dim}$: $S = 0$, $D = I$, $w = d$."""
    dim = int(dim)
    if dim < 1:
        raise ValueError(f"`dim` must be positive, got {dim}.")
    return Exosystem(np.zeros((dim, dim)), np.eye(dim))


def _rotation(omega: float) -> np.ndarray:
    return np.array([[0.0, omega], [-omega, 0.0]])


def sinusoid(omega: float, dim: int = 1) -> Exosystem:
    """A sinusoid of known angular frequency `omega`, unknown amplitude and phase, per
    component: $w \\in R^{2 dim}$, $d_k = w_{2k}$ with $\\dot w = [[0, \\omega], [-\\omega, 0]] w$.
    """
    return bias_and_tones([omega], dim=dim, bias=False)


def bias_and_tones(omegas: Sequence[float], dim: int = 1, *, bias: bool = True) -> Exosystem:
    """A constant bias plus tones of known angular frequencies, per component.

    Per component $w = (b, c_1, s_1, \\dots)$ with $S = \\mathrm{blkdiag}(0,
    [[0, \\omega_k], [-\\omega_k, 0]])$ and $d = b + \\sum_k c_k$; the pilot tone
    $P^0[1 + m \\sin(\\omega t)]$ is $w(0) = (P^0, 0, P^0 m)$.
    """
    omegas = [float(o) for o in omegas]
    if any(o <= 0 for o in omegas):
        raise ValueError(f"`omegas` must be positive angular frequencies, got {omegas}.")
    if len(set(omegas)) != len(omegas):
        raise ValueError(f"`omegas` must be distinct, got {omegas}.")
    blocks = ([np.zeros((1, 1))] if bias else []) + [_rotation(o) for o in omegas]
    row = ([1.0] if bias else []) + [1.0, 0.0] * len(omegas)
    s1 = _block_diag(blocks)
    dim = int(dim)
    if dim < 1:
        raise ValueError(f"`dim` must be positive, got {dim}.")
    S = np.kron(np.eye(dim), s1)
    D = np.kron(np.eye(dim), np.array([row]))
    return Exosystem(S, D)


def _block_diag(blocks: Sequence[np.ndarray]) -> np.ndarray:
    size = sum(b.shape[0] for b in blocks)
    out = np.zeros((size, size))
    k = 0
    for b in blocks:
        out[k : k + b.shape[0], k : k + b.shape[0]] = b
        k += b.shape[0]
    return out


def observer_gain(exosystem: Exosystem, poles: ArrayLike) -> Float[Array, "q dim"]:
    """$K$ with $\\sigma(S - K D)$ equal to `poles`, by Sylvester-equation pole placement.

    With a real target $\\Lambda$ of spectrum `poles` and a fixed $G$ of shape
    `(q, dim)`, $T$ solves $T S - \\Lambda T = G D$ and $K = T^{-1} G$, so that
    $S - K D = T^{-1} \\Lambda T$. For one output $\\Lambda$ is the companion matrix of
    the pole polynomial (K is then unique); for several outputs $\\Lambda$ is diagonal
    in real form and $G$ cycles through the outputs, which gives $K = -\\mathrm{diag}(p)$
    for a constant disturbance. Differentiable in `poles`.

    **Arguments:**

    - `exosystem`: the $(S, D)$ pair.
    - `poles`: `q` values in the open left half-plane; complex values come in
      conjugate pairs.

    **Returns:** $K$, shape `(q, dim)`.
    """
    S, D = exosystem.S, exosystem.D
    q, dim = S.shape[0], D.shape[0]
    poles = jnp.asarray(poles)
    if poles.ndim != 1 or poles.shape[0] != q:
        raise ValueError(
            f"`poles` must hold q = {q} values (the exosystem's state size), got shape "
            f"{poles.shape}."
        )
    if q == 0:
        return jnp.zeros((0, dim), S.dtype)
    concrete = not isinstance(poles, jax.core.Tracer)
    if concrete:
        p = np.asarray(poles)
        if np.any(p.real >= 0):
            raise ValueError(
                f"`poles` must lie in the open left half-plane, got {p}; "
                "sigma(S - K D) must be Hurwitz for the observer to converge."
            )
        if np.iscomplexobj(p) and not np.allclose(
            np.sort_complex(p), np.sort_complex(p.conj()), atol=1e-12
        ):
            raise ValueError(f"Complex `poles` must come in conjugate pairs, got {p}.")
    if dim == 1:
        lam, G = _companion(poles, S.dtype)
    else:
        lam, G = _modal(poles, dim, S.dtype)
    # Solve T S - Lam T = G D for T, via vec(T S) = (S^T (x) I) vec(T).
    eye = jnp.eye(q, dtype=S.dtype)
    op = jnp.kron(S.T, eye) - jnp.kron(eye, lam)
    T = jnp.linalg.solve(op, (G @ D).T.reshape(-1)).reshape(q, q).T
    K = jnp.linalg.solve(T, G)
    if concrete:
        got = np.sort_complex(np.linalg.eigvals(np.asarray(S - K @ D)))
        want = np.sort_complex(np.asarray(poles, complex))
        err = np.max(np.abs(got - want)) if np.all(np.isfinite(got)) else np.inf
        if not err <= 1e-6 * max(1.0, np.abs(want).max()) or not np.all(np.isfinite(K)):
            raise ValueError(
                f"Pole placement for `poles`={np.asarray(poles)} failed (eigenvalues "
                f"reached {got}). With several outputs, repeat a pole at most `dim` "
                "times, or pass the gain `K` directly."
            )
    return K


def _companion(poles: Array, dtype) -> tuple[Array, Array]:
    q = poles.shape[0]
    coeffs = jnp.real(jnp.poly(poles)).astype(dtype)  # [1, a_{q-1}, ..., a_0]
    lam = jnp.zeros((q, q), dtype).at[:-1, 1:].set(jnp.eye(q - 1, dtype=dtype))
    lam = lam.at[-1, :].set(-coeffs[1:][::-1])
    G = jnp.zeros((q, 1), dtype).at[-1, 0].set(1.0)
    return lam, G


def _modal(poles: Array, dim: int, dtype) -> tuple[Array, Array]:
    q = poles.shape[0]
    poles = jnp.asarray(poles)
    lam = jnp.zeros((q, q), dtype)
    G = np.zeros((q, dim))
    is_complex = jnp.iscomplexobj(poles)
    if is_complex and not isinstance(poles, jax.core.Tracer):
        poles = jnp.asarray(np.sort_complex(np.asarray(poles)))
    k, row = 0, 0
    while k < q:
        p = poles[k]
        pairs = is_complex and not isinstance(p, jax.core.Tracer) and abs(
            complex(p).imag
        ) > 0
        if pairs:
            a, b = jnp.real(p), jnp.abs(jnp.imag(p))
            lam = lam.at[k, k].set(a).at[k + 1, k + 1].set(a)
            lam = lam.at[k, k + 1].set(b).at[k + 1, k].set(-b)
            G[k, row % dim] = 1.0
            G[k + 1, row % dim] = 1.0
            k += 2
        else:
            lam = lam.at[k, k].set(jnp.real(p).astype(dtype))
            G[k, row % dim] = 1.0
            k += 1
        row += 1
    return lam, jnp.asarray(G, dtype)
