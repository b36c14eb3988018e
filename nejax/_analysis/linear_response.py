"""The closed loop's linear response to noise and to disturbances it does not model:
exact second moments (`stationary_covariance`) and the frequency response
(`frequency_response`).

For a quadratic game the closed loop is linear. In the error coordinates of
`nejax._analysis.error_coordinates`, $e = (x - x^*, v, \\boldsymbol{x}_{-i} -
1_N \\otimes x^*_{-i}, \\rho)$, the noisy loop with a plant disturbance $d(t)$ that
the agents do not model (their model exosystem at rest, `nejax._loop.mismatch`) is

$$de = (A e + B_d\\, d(t))\\,dt + B\\,dW, \\qquad x - x^* = C e,$$

$A$ the error dynamics (Hurwitz exactly when the loop converges), $B = P G$ the noise
input ($G$ = `nejax._loop.noise.diffusion_matrix`, $P$ the map to the error coordinates)
and $B_d$ the input of a disturbance at the agents' top derivatives. Then:

- **second moments.** The covariance $\\Sigma(t)$ of $e$ obeys
  $\\dot\\Sigma = A\\Sigma + \\Sigma A^\\top + B B^\\top$ whatever the mean does, so from
  a deterministic start $\\Sigma(t) = \\Sigma_\\infty - e^{A t}\\Sigma_\\infty e^{A^\\top t}$,
  with the stationary $\\Sigma_\\infty$ the solution of the Lyapunov equation
  $A\\Sigma_\\infty + \\Sigma_\\infty A^\\top + B B^\\top = 0$ (`nejax.solve_lyapunov`).
  When the noise-free loop settles at $x^*$ (an internal model, or no disturbance),
  $\\mathbb{E}\\|x - x^*\\|^2 \\to \\operatorname{tr}(C \\Sigma_\\infty C^\\top)$.
- **frequency response.** A tone $d(t) = \\mathrm{Re}(a\\,e^{j\\omega t})$ drives, once
  the transients have died out, $x(t) - x^* = \\mathrm{Re}(H(j\\omega)\\,a\\,e^{j\\omega t})$
  with $H(s) = C (sI - A)^{-1} B_d$. With an internal model of $\\omega$, $H(j\\omega) = 0$
  (the internal-model principle); a tone off by $\\delta\\omega$ leaves an error that
  grows with $\\delta\\omega$.

Both are exact for quadratic games. For any other game they are the loop's
linearisation at its equilibrium $(x^*, w = 0)$ (the Jacobian of
`ClosedLoop.vector_field` there), exact to first order in the noise intensity or the
disturbance: `exact` says which. Everything is a pure JAX function: `jit`, `vmap` and
`grad` (through the gains, the graph's weights and the noise intensities) work.
"""

from typing import Optional

import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike, Float
from .._core.program import program
from .._games.game import equilibrium_or_given, Game
from .._games.graph import Graph
from .._games.network import refuse_time_varying
from .._games.quadratic import is_quadratic
from .._laws.agent import structural_internal_model
from .._laws.law import AbstractLaw
from .._loop.closed_loop import ClosedLoop
from .._loop.linear import expm, flat_vector_field, is_affine
from .._loop.noise import check_noise, diffusion_matrix, Noise, top_injection
from .affine_loop import affine_structure, AffineStructure, require_time_invariant
from .error_coordinates import coordinates, traced_change_of_coordinates
from .lyapunov import solve_lyapunov


def law_error_model(loop: ClosedLoop, x_star: Array, structure: AffineStructure):
    """`error_model` for a law other than the paper's: the Jacobian at its equilibrium
    in the relevant coordinates of `nejax._analysis.affine_loop` (the actions first), `P` the
    selection of those coordinates."""
    equilibrium = loop.equilibrium(x_star)
    f, y_star, _ = flat_vector_field(loop, equilibrium)
    rows = np.asarray(structure.relevant, int)
    A = jax.jacfwd(f)(y_star)[np.ix_(rows, rows)]
    P = jnp.eye(y_star.shape[0], dtype=y_star.dtype)[rows]
    return A, P, structure.num_actions, equilibrium


def _model(loop: ClosedLoop, x_star: Array, structure: Optional[AffineStructure]):
    if structure is None:
        return error_model(loop, x_star)
    return law_error_model(loop, x_star, structure)


def _law_structure(loop: ClosedLoop, x_flat, exact: bool, what: str):
    """`(structure, exact)` for a law other than the paper's (`(None, exact)` for
    `nejax.Agents`): its loop must not depend on time, and the response is exact only
    if the loop is affine."""
    if loop.paper_law:
        return None, exact
    equilibrium = loop.equilibrium(loop.game.to_profile(x_flat))
    require_time_invariant(loop, equilibrium, what)
    exact = exact and is_affine(loop, equilibrium)
    return affine_structure(loop, equilibrium), exact


def error_model(loop: ClosedLoop, x_star: Array):
    """`(A, P, n_x)`: the error dynamics $A$ (the Jacobian of the closed loop at its
    equilibrium $(x^*, w = 0)$, in the error coordinates without $w$), the map $P$ from
    the raw flattened `LoopState` to them and the number $n_x$ of action coordinates
    (the first ones). For a quadratic game $A$ is `nejax._analysis.exact.error_dynamics`'s."""
    equilibrium = loop.equilibrium(x_star)
    f, y_star, _ = flat_vector_field(loop, equilibrium)
    A_raw = jax.jacfwd(f)(y_star)
    P, T, _ = traced_change_of_coordinates(loop, equilibrium)
    sizes = coordinates(loop).sizes()
    n_core = P.shape[0] - sizes["exosystem"]
    A = P[:n_core] @ A_raw @ T[:, :n_core]
    return A, P[:n_core], sizes["actions"], equilibrium


class StationaryCovariance(eqx.Module):
    """The exact second moments of the noisy closed loop (`stationary_covariance`).

    - `state`: $\\Sigma_\\infty$, the stationary covariance of the error coordinates
      $e = (x - x^*, v, \\boldsymbol{x}_{-i} - 1_N \\otimes x^*_{-i}, \\rho)$.
    - `ne_covariance`: $C\\Sigma_\\infty C^\\top$, the stationary covariance of the
      actions $x$ (flat profile order), shape `(n, n)`.
    - `A`, `B`: the error dynamics and the noise input ($de = A e\\,dt + B\\,dW$).
    - `x_star`: the Nash equilibrium.
    - `stable`: whether $A$ is Hurwitz. A loop that is not has no stationary law:
      `stationary_covariance` refuses it with a `ValueError`, and under `jit` or `vmap`
      (where it cannot raise) returns this flag `False` and NaN covariances.
    - `exact`: `True` for a quadratic game; `False` for the linearisation of another.

    `mean_square_ne_error` is $\\operatorname{tr}(C\\Sigma_\\infty C^\\top)$, the stationary
    $\\mathbb{E}\\|x - \\mathbb{E}x\\|^2$ (which is $\\mathbb{E}\\|x - x^*\\|^2$ once the
    noise-free loop has settled at $x^*$), and `rms_ne_error` its square root;
    `transient_mean_square(ts)` is the same from a deterministic start at $t = 0$.
    """

    state: Float[Array, "e e"]
    ne_covariance: Float[Array, "n n"]
    A: Float[Array, "e e"]
    B: Float[Array, "e k"]
    x_star: Array
    stable: Array
    num_actions: int = eqx.field(static=True)
    exact: bool = eqx.field(static=True)

    @property
    def mean_square_ne_error(self) -> Array:
        return jnp.trace(self.ne_covariance)

    @property
    def rms_ne_error(self) -> Array:
        return jnp.sqrt(self.mean_square_ne_error)

    def transient_mean_square(self, ts: ArrayLike) -> Array:
        """$\\operatorname{tr}\\,C\\Sigma(t)C^\\top$ at the times `ts` ($\\ge 0$) for a
        deterministic initial state at $t = 0$: $\\Sigma(t) = \\Sigma_\\infty -
        e^{At}\\Sigma_\\infty e^{A^\\top t}$, the solution of the covariance ODE
        $\\dot\\Sigma = A\\Sigma + \\Sigma A^\\top + BB^\\top$, $\\Sigma(0) = 0$."""
        if not check.is_traced(ts):
            times = check.finite_array("ts", ts)
            if np.any(times < 0):
                raise ValueError(
                    f"`ts` must be >= 0, got {times.min():g}: the times count from the "
                    "deterministic start at t = 0, before which the noise has not acted "
                    "(the formula would give negative mean squares there)."
                )
        return _transient(self, jnp.asarray(ts, self.A.dtype))


@program("nejax.linear_response.transient")
def _transient(cov: StationaryCovariance, ts: Array) -> Array:
    n = cov.num_actions

    def at(t):
        E = expm(cov.A * t)[:n]
        return jnp.trace(cov.ne_covariance) - jnp.sum((E @ cov.state) * E)

    return jax.vmap(at)(ts.reshape(-1)).reshape(ts.shape)


def _equilibrium(game: Game, x_star) -> tuple[Array, bool]:
    """The flat Nash equilibrium (given, or found) and whether the game is quadratic
    (so that the linear response is exact)."""
    dtype = jnp.result_type(float)
    exact = True if check.is_traced(game) else is_quadratic(game)
    x_star = equilibrium_or_given(game, x_star, dtype)
    return game.to_flat(jnp.asarray(x_star, dtype)), exact


def stationary_covariance(
    game: Game,
    agents: AbstractLaw,
    graph: Optional[Graph] = None,
    noise: Optional[Noise] = None,
    *,
    x_star: Optional[ArrayLike] = None,
) -> StationaryCovariance:
    """The stationary covariance of the closed loop under `noise`, by a Lyapunov
    equation: exact for a quadratic game, the linearisation at $x^*$ otherwise (see
    this module's docstring).

    **Arguments:**

    - `game`, `agents`, `graph`: as for `nejax.simulate`.
    - `noise`: the `nejax.Noise` (required).
    - `x_star`: the Nash equilibrium (default: `game.nash_equilibrium()`).

    **Returns:** a `StationaryCovariance`; `.mean_square_ne_error` and
    `.rms_ne_error` are what `nejax.montecarlo(..., noise=noise)` estimates in its
    `noise_statistics` once the transients have died out. A loop that does not
    converge has none: a `ValueError` (`stable=False` and NaN under `jit`/`vmap`).
    """
    refuse_time_varying(graph, "`stationary_covariance`")
    loop = ClosedLoop(game, agents, graph)
    if noise is None:
        raise TypeError(
            "`noise` is required: the covariance of the closed loop under which noise; "
            "pass e.g. `nejax.Noise(gradient=0.1)`."
        )
    check_noise(noise, loop)
    x_flat, exact = _equilibrium(game, x_star)
    structure, exact = _law_structure(loop, x_flat, exact, "`stationary_covariance`")
    cov = _stationary_covariance(_structural(loop), noise, x_flat, exact, structure)
    refuse_unstable(cov.A, cov.stable, "stationary_covariance", "no stationary covariance")
    return cov


def refuse_unstable(A, stable, where: str, what: str) -> None:
    """The `ValueError` of a loop that does not converge, when `stable` is concrete
    (under `jit`/`vmap` the result's `stable` flag and its NaN say so instead)."""
    if check.is_traced(stable) or bool(stable):
        return
    A = np.asarray(A)
    if np.all(np.isfinite(A)):
        abscissa = np.max(np.linalg.eigvals(A).real)
        why = f"the largest real part of the eigenvalues of its error dynamics is {abscissa:.3g}"
    else:
        why = "its error dynamics are not finite"
    raise ValueError(
        f"`{where}`: the closed loop does not converge to its equilibrium ({why}), so "
        f"there is {what}. Choose gains that stabilise it (`nejax.certify` checks "
        "them), or simulate the loop."
    )


def _structural(loop: ClosedLoop) -> ClosedLoop:
    """`loop` with its `internal_model` flag as structure (the error coordinates'
    layout depends on it); another law's loop as it is."""
    if not loop.paper_law:
        return loop
    agents = structural_internal_model(loop.agents)
    return eqx.tree_at(lambda lp: lp.agents, loop, agents)


@program("nejax.linear_response.stationary_covariance")
def _stationary_covariance(loop, noise, x_flat, exact, structure=None):
    x_star = loop.game.to_profile(x_flat)
    A, P, n_x, equilibrium = _model(loop, x_star, structure)
    B = P @ diffusion_matrix(loop, noise, equilibrium)
    X, stable = solve_lyapunov(A.T, B @ B.T)
    X = jnp.where(stable, 0.5 * (X + X.T), jnp.nan)
    return StationaryCovariance(
        state=X,
        ne_covariance=X[:n_x, :n_x],
        A=A,
        B=B,
        x_star=x_star,
        stable=stable,
        num_actions=n_x,
        exact=bool(exact),
    )


class FrequencyResponse(eqx.Module):
    """The closed loop's frequency response from a plant disturbance to the NE error
    (`frequency_response`).

    - `omegas`: the angular frequencies, shape `(F,)`.
    - `H`: $H(j\\omega)$, complex, shape `(F, n, n)`: a disturbance tone
      $d(t) = \\mathrm{Re}(a\\,e^{j\\omega t})$ ($a \\in C^n$, flat profile order) leaves
      $x(t) - x^* = \\mathrm{Re}(H(j\\omega)\\,a\\,e^{j\\omega t})$ in steady state.
    - `x_star`, `stable` ($A$ Hurwitz), `exact`. A loop that is not Hurwitz has no
      steady state: `frequency_response` refuses it with a `ValueError`, and under
      `jit` or `vmap` (where it cannot raise) returns `stable=False` and a NaN `H`.

    `amplitude(a)` is $c = H(j\\omega) a$ per frequency (the complex amplitude of
    $x - x^*$); `peak_ne_error(a)` and `rms_ne_error(a)` are the largest value and the
    RMS over a period of $\\|x(t) - x^*\\|$: $\\sqrt{(\\|c\\|^2 + |c^\\top c|)/2}$ and
    $\\|c\\| / \\sqrt 2$. A sine $A_k \\sin(\\omega t + \\varphi_k)$ on entry $k$ is
    $a_k = A_k e^{j(\\varphi_k - \\pi/2)}$.
    """

    omegas: Float[Array, " F"]
    H: Array
    x_star: Array
    stable: Array
    exact: bool = eqx.field(static=True)

    def amplitude(self, a: ArrayLike) -> Array:
        """$H(j\\omega) a$ for every frequency, shape `(F, n)`; `a` of shape `(n,)` or
        `(F, n)` (one amplitude per frequency)."""
        a = jnp.asarray(a, self.H.dtype)
        a = jnp.broadcast_to(a, self.H.shape[:2])
        return jnp.einsum("fkl,fl->fk", self.H, a)

    def peak_ne_error(self, a: ArrayLike) -> Array:
        c = self.amplitude(a)
        return jnp.sqrt(0.5 * (jnp.sum(jnp.abs(c) ** 2, -1) + jnp.abs(jnp.sum(c * c, -1))))

    def rms_ne_error(self, a: ArrayLike) -> Array:
        c = self.amplitude(a)
        return jnp.sqrt(0.5 * jnp.sum(jnp.abs(c) ** 2, -1))


def frequency_response(
    game: Game,
    agents: AbstractLaw,
    graph: Optional[Graph] = None,
    omegas: ArrayLike = (),
    *,
    x_star: Optional[ArrayLike] = None,
) -> FrequencyResponse:
    """$H(j\\omega) = C (j\\omega I - A)^{-1} B_d$: the steady-state response of the NE
    error to a disturbance tone that acts on the plant (and that the agents' internal
    model may or may not contain). Exact for a quadratic game, the linearisation at
    $x^*$ otherwise (see this module's docstring).

    **Arguments:**

    - `game`, `agents`, `graph`: as for `nejax.simulate`.
    - `omegas`: angular frequencies $\\omega \\ge 0$, a 1-d array (or a number).
    - `x_star`: the Nash equilibrium (default: `game.nash_equilibrium()`).

    **Returns:** a `FrequencyResponse`: `H` of shape `(F, n, n)` maps the complex
    amplitude of a disturbance on the actions (flat profile order) to that of
    $x - x^*$. `nejax.simulate(..., plant_disturbance=...)` reaches this response
    once the transients have died out. A loop that does not converge has no steady
    state: a `ValueError` (`stable=False` and a NaN `H` under `jit`/`vmap`).
    """
    refuse_time_varying(graph, "`frequency_response`")
    loop = ClosedLoop(game, agents, graph)
    if check.is_traced(omegas):
        w = jnp.asarray(omegas, jnp.result_type(float)).reshape(-1)
    else:
        w = check.finite_array("omegas", omegas).reshape(-1)
        if w.size == 0:
            raise ValueError("`omegas` is empty: pass the angular frequencies to evaluate.")
        if np.any(w < 0):
            raise ValueError(f"`omegas` must be >= 0 (angular frequencies), got {w}.")
        w = check.to_device(w, jnp.result_type(float))
    x_flat, exact = _equilibrium(game, x_star)
    structure, exact = _law_structure(loop, x_flat, exact, "`frequency_response`")
    fr, A = _frequency_response(_structural(loop), w, x_flat, exact, structure)
    refuse_unstable(A, fr.stable, "frequency_response", "no steady-state response")
    return fr


@program("nejax.linear_response.frequency_response")
def _frequency_response(loop, omegas, x_flat, exact, structure=None):
    game = loop.game
    x_star = game.to_profile(x_flat)
    A, P, n_x, equilibrium = _model(loop, x_star, structure)

    def column(a):
        padded = game.flat_to_padded(a)
        return ravel_pytree(top_injection(loop, padded, equilibrium))[0]

    eye_n = jnp.eye(game.num_actions, dtype=A.dtype)
    B_d = P @ jax.vmap(column, in_axes=1, out_axes=1)(eye_n)
    eig_ok = jnp.all(jnp.isfinite(A))
    _, stable = solve_lyapunov(A.T, jnp.eye(A.shape[0], dtype=A.dtype))
    eye = jnp.eye(A.shape[0], dtype=jnp.complex128 if A.dtype == jnp.float64 else jnp.complex64)

    def at(w):
        X = jnp.linalg.solve(1j * w * eye - A, B_d.astype(eye.dtype))
        return X[:n_x]

    stable = stable & eig_ok
    H = jnp.where(stable, jax.vmap(at)(omegas), jnp.nan)
    response = FrequencyResponse(
        omegas=omegas, H=H, x_star=x_star, stable=stable, exact=bool(exact)
    )
    return response, A
