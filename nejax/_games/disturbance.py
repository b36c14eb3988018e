"""Disturbance exosystems $\\dot w = S w$, $d = D w$, and observer-gain design."""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from .._core.custom_types import Array, ArrayLike, Float
from .._core.validate import to_device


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
        dtype = jnp.result_type(float)
        S, D = to_device(S, dtype), to_device(D, dtype)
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
    the pole polynomial (K is then unique); for several outputs the poles (conjugate
    pairs together) are spread over the outputs, about `q / dim` each, $\\Lambda$ is
    block diagonal with one companion block per output and $G$ drives each block
    through its output, which gives $K = -\\mathrm{diag}(p)$ for a constant
    disturbance. Differentiable in `poles`.

    **Arguments:**

    - `exosystem`: the $(S, D)$ pair.
    - `poles`: `q` values in the open left half-plane; complex values come in
      conjugate pairs.

    **Returns:** $K$, shape `(q, dim)`.
    """
    S, D = exosystem.S, exosystem.D
    q, dim = S.shape[0], D.shape[0]
    poles = _read_poles(poles, q)
    if q == 0:
        return to_device(np.zeros((0, dim)), S.dtype)
    concrete = not isinstance(poles, jax.core.Tracer)
    _check_poles(poles, dim, concrete)
    # Concrete inputs (the common case: building `Agents`) are solved in numpy, which
    # saves compiling a dozen small XLA ops per exosystem size; traced ones in jnp.
    numeric = concrete and not any(isinstance(a, jax.core.Tracer) for a in (S, D))
    xp = np if numeric else jnp
    dtype = S.dtype
    # In numpy the placement runs in float64 even without x64: fast exosystems (the
    # OSNR pilot tones, poles near -30) are too ill-conditioned for float32.
    work = np.float64 if numeric else dtype
    P, Sx, Dx = (
        (np.asarray(poles), np.asarray(S, work), np.asarray(D, work))
        if numeric
        else (poles, S, D)
    )
    K_work = _sylvester_gain(P, Sx, Dx, dim, work, xp)
    K = to_device(K_work, dtype)
    if numeric:
        _check_placement(poles, Sx, Dx, K_work, K)
    return K


def _read_poles(poles, q: int):
    """`poles` as an array of `q` numbers (numpy when concrete, jnp when traced)."""
    if isinstance(poles, jax.core.Tracer):
        poles = jnp.asarray(poles)
    else:
        try:
            poles = np.asarray(poles)
        except (TypeError, ValueError):
            raise TypeError(f"`poles` must be an array of q = {q} numbers, got {poles!r}.") from None
        if poles.dtype.kind not in "iufc":
            raise TypeError(f"`poles` must be numbers, got dtype {poles.dtype}.")
    if poles.ndim != 1 or poles.shape[0] != q:
        raise ValueError(
            f"`poles` must hold q = {q} values (the exosystem's state size), got shape "
            f"{poles.shape}."
        )
    return poles


def _check_poles(poles, dim: int, concrete: bool) -> None:
    """Raise unless concrete `poles` are finite, stable and closed under conjugation;
    traced complex ones only for one output (their pairing is needed at trace time)."""
    if concrete:
        p = np.asarray(poles)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"`poles` must be finite, got {p}.")
        if np.any(p.real >= 0):
            raise ValueError(
                f"`poles` must lie in the open left half-plane, got {p}; "
                "sigma(S - K D) must be Hurwitz for the observer to converge."
            )
        if np.iscomplexobj(p) and not np.allclose(
            np.sort_complex(p), np.sort_complex(p.conj()), atol=1e-12
        ):
            raise ValueError(f"Complex `poles` must come in conjugate pairs, got {p}.")
    if not concrete and dim > 1 and jnp.iscomplexobj(poles):
        raise ValueError(
            "Complex `poles` under `jit`/`grad`/`vmap` with several outputs "
            f"(dim = {dim}): their conjugate pairing must be known at trace time. "
            "Pass concrete poles, real poles, or the gain `K` directly."
        )


def _sylvester_gain(P, Sx, Dx, dim: int, work, xp):
    """$K = T^{-1} G$ with $T S - \\Lambda T = G D$ (in `work` precision; NaNs when
    numpy finds $T$ singular)."""
    q = Sx.shape[0]
    if dim == 1:
        lam, G = _companion(P, work, xp)
    else:
        lam, G = _modal(P, dim, work, xp)
    # Solve T S - Lam T = G D for T, via vec(T S) = (S^T (x) I) vec(T).
    eye = xp.eye(q, dtype=work)
    op = xp.kron(Sx.T, eye) - xp.kron(eye, lam)
    try:
        T = xp.linalg.solve(op, (G @ Dx).T.reshape(-1)).reshape(q, q).T
        return xp.linalg.solve(T, G)
    except np.linalg.LinAlgError:  # numpy only; jnp returns non-finite values
        return np.full((q, dim), np.nan)


def _check_placement(poles, Sx, Dx, K_work, K) -> None:
    """Raise unless $\\sigma(S - K D)$ matches `poles` (characteristic polynomials
    within 1e-8) and `K` is finite."""
    closed = Sx - np.asarray(K_work) @ Dx
    want = np.sort_complex(np.asarray(poles, complex))
    if np.all(np.isfinite(closed)):
        got = np.sort_complex(np.linalg.eigvals(closed))
        # Compare characteristic polynomials: repeated poles make S - K D
        # defective, and its eigenvalues are then accurate to eps^(1/multiplicity).
        want_poly = np.real(np.poly(want))
        err = np.max(np.abs(np.poly(closed) - want_poly)) / np.abs(want_poly).max()
    else:
        got, err = "non-finite values: T is singular", np.inf
    if not err <= 1e-8 or not np.all(np.isfinite(K)):
        raise ValueError(
            f"Pole placement for `poles`={np.asarray(poles)} failed (eigenvalues "
            f"reached {got}). With several outputs the poles are spread over the "
            "outputs, about q / dim each, which not every (S, D) can host: try "
            "other poles, or pass the gain `K` directly."
        )


def _companion(poles: Array, dtype, xp=jnp) -> tuple[Array, Array]:
    q = poles.shape[0]
    coeffs = xp.real(xp.poly(poles)).astype(dtype)  # [1, a_{q-1}, ..., a_0]
    shift = xp.concatenate(
        [xp.zeros((q - 1, 1), dtype), xp.eye(q - 1, dtype=dtype)], axis=1
    )
    lam = xp.concatenate([shift, -coeffs[1:][::-1][None, :]], axis=0)
    G = np.zeros((q, 1))
    G[-1, 0] = 1.0
    return lam, xp.asarray(G, dtype)


def _modal(poles: Array, dim: int, dtype, xp=jnp) -> tuple[Array, Array]:
    q = poles.shape[0]
    is_complex = xp.iscomplexobj(poles)
    if is_complex and not isinstance(poles, jax.core.Tracer):
        # Sorted so that each conjugate pair is adjacent.
        p = np.asarray(poles)
        poles = xp.asarray(p[np.lexsort((p.imag, np.abs(p.imag), p.real))])
    # Units: a real pole or a conjugate pair (kept together), spread over the outputs,
    # pairs first, so that each output hosts about q / dim modes: a pair takes two
    # modes of one output, which per-component exosystems (one block per output) need.
    units, k = [], 0
    while k < q:
        pair = is_complex and abs(complex(poles[k]).imag) > 0
        units.append(list(range(k, k + (2 if pair else 1))))
        k += len(units[-1])
    units.sort(key=len, reverse=True)
    capacity = [q // dim + (j < q % dim) for j in range(dim)]
    groups = [[] for _ in range(dim)]
    for unit in units:
        j = int(np.argmax(capacity))
        groups[j] += unit
        capacity[j] -= len(unit)
    # One companion block per output, driven through that output (repeated poles of
    # one output are then placeable too).
    blocks = []
    G = np.zeros((q, dim))
    k = 0
    for j, idx in enumerate(groups):
        if not idx:
            continue
        blocks.append(_companion(poles[np.asarray(idx)], dtype, xp)[0])
        k += len(idx)
        G[k - 1, j] = 1.0
    block_diag = scipy.linalg.block_diag if xp is np else jax.scipy.linalg.block_diag
    return block_diag(*blocks), xp.asarray(G, dtype)
