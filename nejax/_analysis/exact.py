"""Exact quadratic losses of the closed loop of a quadratic game, without simulation.

For a quadratic game the closed loop with internal model is affine. In the error
coordinates of `nejax._analysis.error_coordinates`,
$e = (x - x^*, v, \\boldsymbol{x}_{-i} - 1_N \\otimes x^*_{-i}, \\rho)$ with
$\\rho_i = w_i - (K_i v_i^{r-1} + \\xi_i)$, it is autonomous, $\\dot e = A e$ (the
exosystem only enters through $\\rho$, and $\\dot\\rho = (S - K D)\\rho$), and $A$ is
Hurwitz exactly when the loop converges. The initial error is affine in $w(0)$,
$e(0) = e_0 + E\\,w(0)$ ($E$ writes $w(0)$ into $\\rho(0)$), so with $C e = x - x^*$
every quadratic cost of the error is a quadratic form in $w(0)$:

$$\\ell(w_0) = w_0^\\top M w_0 + 2 m^\\top w_0 + c, \\quad
M = E^\\top X E,\\; m = E^\\top X e_0,\\; c = e_0^\\top X e_0,$$

where $X$ solves a Lyapunov equation (`nejax.solve_lyapunov`):

| `loss` | `t1` | $\\ell$ | $X$ |
|---|---|---|---|
| `"ise"` | `None` | $\\int_0^\\infty \\|x - x^*\\|^2 dt$ | $A^\\top X + X A + C^\\top C = 0$ |
| `"ise"` | $t_1$ | $\\int_0^{t_1} \\|x - x^*\\|^2 dt$ | $X - e^{A^\\top t_1} X e^{A t_1}$ |
| `"itse"` | `None` | $\\int_0^\\infty t \\|x - x^*\\|^2 dt$ | $A^\\top X_1 + X_1 A + X = 0$ |
| `"itse"` | $t_1$ | $\\int_0^{t_1} t \\|x - x^*\\|^2 dt$ | $A^\\top X_1 + X_1 A + X(t_1) - t_1 e^{A^\\top t_1} C^\\top C e^{A t_1} = 0$ |

with $X(t_1) = X - e^{A^\\top t_1} X e^{A t_1}$ the finite-horizon ISE Gramian (the last
row from $\\int_0^{t_1} t\\, \\dot G\\, dt = t_1 G(t_1) - \\int_0^{t_1} G\\, dt$ with
$G = e^{A^\\top t} C^\\top C e^{A t}$, $\\dot G = A^\\top G + G A$). The ITAE
$\\int t \\|x - x^*\\| dt$ and other non-quadratic costs have no such form: they stay
simulated (`nejax.integral_time_absolute_error`).

Everything is a pure JAX function of `(game, agents, graph)`: `jit`, `vmap` (over
agents' gains, graphs, initial conditions) and `grad` (through `agents.K`,
`agents.coefficients` and hence `nejax.agents_from_gains`) all work. The Nash
equilibrium is exact too: the root of the affine pseudo-gradient, by a linear solve.
"""

import dataclasses
from typing import Any, Optional, Union

import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike, Float, Int, RealScalarLike
from .._core.options import (
    initial_conditions as merge_initial_conditions,
    InitialConditions,
)
from .._core.program import program
from .._games.game import Game, own_gradients
from .._games.graph import Graph
from .._games.network import refuse_time_varying
from .._games.quadratic import is_quadratic
from .._games.sets import Ball, Box, check_shape, live_entries
from .._laws.agent import Agents, structural_internal_model
from .._laws.law import AbstractLaw
from .._loop.closed_loop import ClosedLoop, require_finite_field
from .._loop.linear import affine_parts, expm, flat_vector_field
from .affine_loop import (
    affine_model,
    affine_structure,
    AffineStructure,
    relevant_state,
    require_affine_law,
    steady_state,
)
from .error_coordinates import coordinates, traced_change_of_coordinates
from .lyapunov import solve_lyapunov


EXACT_LOSSES = ("ise", "itse")
"""The losses with an exact quadratic form: `"ise"` $\\int \\|x - x^*\\|^2 dt$ and
`"itse"` $\\int t \\|x - x^*\\|^2 dt$."""

CONVERGED = 0
NOT_HURWITZ = 1
NOT_REJECTED = 2
NOT_FINITE = 3
NOT_AT_NASH = 4
STATUS_REASONS = {
    CONVERGED: "converged: the error dynamics are Hurwitz and the loss is finite.",
    NOT_HURWITZ: (
        "the closed loop does not converge: its error dynamics are not Hurwitz (an "
        "error mode does not decay), so the loss is infinite; `nejax.certify` shows "
        "the spectrum. Choose other gains, a better-connected graph, or a strongly "
        "monotone game."
    ),
    NOT_REJECTED: (
        "no internal model: the disturbance is not rejected (gradient play settles at "
        "F(x) = d or keeps oscillating), so the loss is reported as infinite for every "
        "w(0) != 0 (a disturbance that reaches the actions keeps x away from x*) and "
        "is exact only at w(0) = 0; use agents with `internal_model=True`."
    ),
    NOT_FINITE: (
        "the closed-loop matrix or the initial error holds NaN or inf (check the "
        "gains and the initial conditions), so the loss is reported as infinite."
    ),
    NOT_AT_NASH: (
        "the closed loop settles, but not at the Nash equilibrium: the law's "
        "equilibrium has x != x*, so the NE error does not decay and the loss is "
        "infinite; check the law's `equilibrium` and right-hand side."
    ),
}
"""`QuadraticLoss.status` codes and what they mean."""

class QuadraticLoss(eqx.Module):
    """An exact loss as a quadratic form in the initial exosystem state $w(0)$:
    $\\ell(w_0) = w_0^\\top M w_0 + 2 m^\\top w_0 + c$. Built by `nejax.exact_loss`.

    - `M`: shape `(N, q, N, q)`, symmetric positive semidefinite; `m`: shape `(N, q)`;
      `c`: a scalar. Padded entries of $w$ (beyond agent $i$'s $q_i$) have zero rows:
      they do not affect the loss.
    - `status`: a `STATUS_REASONS` code; `reason` says it in words and `finite` is
      `status == 0`. Unless `finite`, `M` and `m` are zero and the loss is `inf`
      (for `status == 2`, no internal model, it is `c` at $w_0 = 0$ and `inf`
      elsewhere).
    - `live`: shape `(N, q)`, the entries of $w$ that exist.
    - `x_star`: the Nash equilibrium (exact, by a linear solve).
    - `loss`: `"ise"` or `"itse"`; `t1`: the horizon (`inf` or `None`: infinite).

    Calling it on `w0` (shape `(N, q)`) gives the loss; `expectation(W)` its exact
    mean over the uniform distribution on a `Box` or `Ball`. Batched (`vmap`-ped)
    results hold a leading batch axis on every array.
    """

    M: Float[Array, "agents q agents q"]
    m: Float[Array, "agents q"]
    c: Float[Array, ""]
    status: Int[Array, ""]
    live: Array
    x_star: Array
    t1: Optional[Float[Array, ""]]
    loss: str = eqx.field(static=True)

    @property
    def finite(self) -> Array:
        """Whether the loss is finite for every $w(0)$ (`status == 0`)."""
        return self.status == CONVERGED

    @property
    def reason(self):
        """`STATUS_REASONS[status]` (an array of them for a batch)."""
        codes = np.asarray(self.status)
        if codes.ndim == 0:
            return STATUS_REASONS[int(codes)]
        return np.vectorize(lambda s: STATUS_REASONS[int(s)], otypes=[object])(codes)

    def __call__(self, w0: ArrayLike) -> Float[Array, ""]:
        """The loss at `w0`, shape `(N, q)` (padded entries are ignored)."""
        w0 = jnp.asarray(w0, self.m.dtype)
        if w0.shape != self.m.shape:
            raise ValueError(
                f"`w0` must have the exosystem-state shape (N, q) = {self.m.shape}, "
                f"got {w0.shape}; vmap over a batch."
            )
        return _value(self, w0)

    def expectation(self, W: Union[Box, Ball]) -> Float[Array, ""]:
        """$\\mathbb{E}[\\ell(w_0)]$ for $w_0$ uniform on `W` (a `Box` or a `Ball`, as
        `W.sample` draws): $\\operatorname{tr}(M\\,\\mathbb{E}[w_0 w_0^\\top]) +
        2 m^\\top \\mathbb{E}[w_0] + c$, from `W.mean` and `W.second_moment`."""
        _check_set(W, "W", "the exact expectation")
        check_shape(W, self.m.shape[-2:])
        return _expectation(self, W)


@program("nejax.exact.value")
def _value(quad: QuadraticLoss, w0: Array) -> Array:
    w = jnp.where(quad.live, w0, 0.0)
    value = (
        jnp.einsum("ia,iajb,jb->", w, quad.M, w) + 2.0 * jnp.sum(quad.m * w) + quad.c
    )
    return _by_status(quad.status, value, quad.c, jnp.any(w != 0.0))


@program("nejax.exact.expectation")
def _expectation(quad: QuadraticLoss, W) -> Array:
    shape = quad.m.shape
    mean = jnp.where(quad.live, W.mean(shape), 0.0)
    live2 = quad.live[:, :, None, None] & quad.live[None, None, :, :]
    second = jnp.where(live2, W.second_moment(shape, quad.live), 0.0)
    value = jnp.sum(quad.M * second) + 2.0 * jnp.sum(quad.m * mean) + quad.c
    # w0 = 0 almost surely (on the live entries) iff E ||w0||^2 = 0 there.
    excited = jnp.einsum("iaia->", second) > 0.0
    return _by_status(quad.status, value, quad.c, excited)


def _by_status(status, value, c, excited):
    inf = jnp.asarray(jnp.inf, value.dtype)
    rejected_case = jnp.where(excited, inf, c)
    return jnp.where(
        status == CONVERGED,
        value,
        jnp.where(status == NOT_REJECTED, rejected_case, inf),
    )


def _check_set(W, name: str, what: str) -> None:
    if not isinstance(W, (Box, Ball)):
        raise TypeError(
            f"`{name}` must be a `nejax.Box` or `nejax.Ball` for {what}, got "
            f"{type(W).__name__}. For another distribution of w(0), average the exact "
            "loss over samples instead: `jnp.mean(jax.vmap(loss)(w0s))` with "
            "`loss = nejax.exact_loss(...)`."
        )


# --------------------------------------------------------------------------------------
# Checks on the host.


def require_quadratic(game: Game, what: str = "the exact loss") -> None:
    """Raise a `ValueError` that says what to use instead unless `game` is quadratic
    (skipped when the game's parameters are traced)."""
    if not isinstance(game, Game):
        raise TypeError(f"`game` must be a `nejax.Game`, got {type(game).__name__}.")
    if check.is_traced(game):
        return
    if not is_quadratic(game):
        raise ValueError(
            f"`game`: {what} needs a quadratic game (an affine pseudo-gradient, so that "
            "the closed loop is linear), but this game's gradients are not affine (or "
            "not finite at random profiles). Use the simulation-based losses instead: "
            "`nejax.simulate` with `nejax.integral_squared_error`, `nejax.tune`, or "
            "`nejax.worst_case(..., method='ascent', t1=...)`."
        )


def _loss_name(loss) -> str:
    if not isinstance(loss, str) or loss not in EXACT_LOSSES:
        raise ValueError(
            f"`loss` must be one of {', '.join(repr(n) for n in EXACT_LOSSES)} for the "
            f"exact path, got {loss!r}. Other losses (ITAE, terminal error, a callable) "
            "have no exact quadratic form: simulate them (`nejax.tune`, "
            "`nejax.worst_case(..., method='ascent')`)."
        )
    return loss


def _horizon(t1) -> Array:
    """`t1` as an array, `inf` for the infinite horizon (one compilation for both)."""
    dtype = jnp.result_type(float)
    if t1 is None:
        return jnp.asarray(jnp.inf, dtype)
    if not check.is_traced(t1):
        check.positive("t1", t1)
    return jnp.asarray(t1, dtype)


def _initial_observer(xi0) -> tuple[Optional[Array], bool]:
    if isinstance(xi0, str):
        if xi0 != "zero_estimate":
            raise ValueError(
                f"`xi0` must be None, an array of shape (N, q) or 'zero_estimate', got "
                f"{xi0!r}."
            )
        return None, True
    return xi0, False


# --------------------------------------------------------------------------------------
# The maths.


def exact_loss(
    game: Game,
    agents: AbstractLaw,
    graph: Optional[Graph] = None,
    *,
    loss: str = "ise",
    t1: Optional[RealScalarLike] = None,
    x0: Optional[ArrayLike] = None,
    v0: Optional[ArrayLike] = None,
    xi0: Union[None, str, ArrayLike] = None,
    estimates0: Optional[ArrayLike] = None,
    law0: Any = None,
    initial: Optional[InitialConditions] = None,
) -> QuadraticLoss:
    """The exact loss of a quadratic game's closed loop as a quadratic form in $w(0)$.

    See this module's docstring for the maths: the closed loop in error coordinates is
    $\\dot e = A e$, and the loss is $e(0)^\\top X e(0)$ with $X$ from a Lyapunov
    equation (`nejax.solve_lyapunov`), no simulation.

    **Arguments:**

    - `game`: a quadratic `Game` (checked: a `ValueError` otherwise, pointing to the
      simulated losses).
    - `agents`, `graph`: the closed loop, as for `nejax.simulate` (`graph=None`:
      full information). `agents` is the paper's law (`nejax.Agents`) or any other
      `nejax.AbstractLaw` whose closed loop on this game is affine and time-invariant
      (checked at random states and times; a `ValueError` that names the law
      otherwise): that one is solved through its regulator equations
      (`nejax._analysis.affine_loop`), and a law that does not reject the disturbance or
      settles away from $x^*$ gets the status that says so.
    - `loss`: `"ise"`, $\\int \\|x(t) - x^*\\|^2 dt$, or `"itse"`,
      $\\int t\\,\\|x(t) - x^*\\|^2 dt$.
    - `t1`: the horizon $[0, t_1]$; `None` (default) for $[0, \\infty)$.
    - `x0`, `v0`, `estimates0`: initial conditions as for `nejax.simulate` (zero by
      default).
    - `xi0`: the observer's initial state: `None` (zero, as `simulate`), an array of
      shape `(N, q)`, or `"zero_estimate"` for $\\xi_i(0) = -K_i v_i^{r-1}(0)$ (a zero
      initial disturbance estimate, as the scenarios start; then $\\rho(0) = w(0)$).
    - `law0`: the initial state of a law other than the paper's (as for `simulate`).
    - `initial`: the same initial conditions as one `nejax.InitialConditions`
      (without `w`: the loss is a form in $w(0)$), instead of the keywords.

    **Returns:** a `QuadraticLoss`; call it on $w(0)$ or take its `expectation` over a
    `Box` / `Ball`. Its `status` says whether the loop converges: the loss is `inf`
    (with the `reason`) for a loop that does not, e.g. gradient play under a
    disturbance or unstable gains, also on a finite horizon (where the integral is
    finite but not given by these formulas: simulate it).

    `jit`-, `vmap`- and `grad`-able; the quadratic check runs on the host when the
    game's parameters are concrete.
    """
    if not isinstance(agents, AbstractLaw):
        raise TypeError(
            "`agents` must be a `nejax.Agents` or another `nejax.AbstractLaw`, got "
            f"{type(agents).__name__}."
        )
    refuse_time_varying(graph, "`exact_loss`")
    given = merge_initial_conditions(
        initial, with_w=False, x0=x0, v0=v0, xi0=xi0, estimates0=estimates0, law0=law0
    )
    x0, v0, xi0, estimates0, law0 = (
        given.x, given.v, given.xi, given.estimates, given.law
    )
    loss = _loss_name(loss)
    horizon = _horizon(t1)
    # The structure (game, agents, graph: sizes, connectivity) on the host, before the
    # quadratic check compiles anything.
    loop = ClosedLoop(game, agents, graph)
    require_quadratic(game)
    itse = jnp.asarray(loss == "itse")
    if not isinstance(agents, Agents):
        start = law_initial_state(loop, x0, v0, xi0, estimates0, law0)
        quad = law_exact_loss(loop, start, horizon, itse, "`exact_loss`")
        return dataclasses.replace(quad, loss=loss)
    if law0 is not None:
        raise ValueError(
            "`law0` is the initial state of a law other than `nejax.Agents`; the "
            "paper's law starts from `xi0` and `estimates0`."
        )
    initial = initial_conditions(
        game, agents, graph is not None, x0, v0, xi0, estimates0
    )
    # Shapes are checked while tracing, before anything compiles.
    quad = _exact_loss(
        game, structural_internal_model(agents), graph, initial, horizon, itse
    )
    return dataclasses.replace(quad, loss=loss)


def law_initial_state(loop: ClosedLoop, x0, v0, xi0, estimates0, law0):
    """The `LoopState` a law other than `nejax.Agents` starts from (its `w` is zero:
    exact losses are forms in $w(0)$)."""
    if xi0 is not None or estimates0 is not None:
        raise ValueError(
            f"`xi0` and `estimates0` are the paper's law's initial states; "
            f"`{type(loop.agents).__name__}` starts from `law0` (its "
            "`nejax.AbstractLaw.init` reads it)."
        )
    start = loop.initial_state(
        None if x0 is None else _initial_array("x0", x0),
        v0=None if v0 is None else _initial_array("v0", v0),
        law0=law0,
    )
    require_finite_field(loop, start)
    return start


def initial_conditions(
    game: Game, agents: Agents, partial: bool, x0, v0, xi0, estimates0
) -> dict:
    """The keyword initial conditions of `quadratic_loss`, every one an array (zeros
    by default) and `xi0="zero_estimate"` as the flag `zero_estimate`, so that every
    choice shares one compilation."""
    xi0, zero_estimate = _initial_observer(xi0)
    agents = agents.broadcast(game.num_agents)
    dtype = jnp.result_type(float)
    shape = game.profile_shape
    defaults = dict(
        x0=shape,
        v0=(agents.max_order - 1,) + shape,
        xi0=(game.num_agents, agents.exosystem_size),
        estimates0=(game.num_agents,) + shape if partial else None,
    )
    given = dict(x0=x0, v0=v0, xi0=xi0, estimates0=estimates0)
    out = {}
    for name, value in given.items():
        if value is None:
            default = defaults[name]
            out[name] = None if default is None else jnp.zeros(default, dtype)
        else:
            out[name] = _initial_array(name, value)
    out["zero_estimate"] = jnp.asarray(zero_estimate)
    return out


def _initial_array(name: str, value):
    if value is None or check.is_traced(value):
        return value
    return jnp.asarray(check.finite_array(name, value), jnp.result_type(float))


@program("nejax.exact.exact_loss")
def _exact_loss(game, agents, graph, initial, horizon, itse) -> QuadraticLoss:
    # ISE and ITSE, finite and infinite horizons share this one compilation.
    return quadratic_loss(game, agents, graph, loss=itse, t1=horizon, **initial)


def affine_nash_equilibrium(game: Game) -> Array:
    """The Nash equilibrium of a quadratic game, the root of its affine
    pseudo-gradient by one linear solve (differentiable in the game's parameters)."""
    n = game.num_actions

    def flat_gradient(x):
        stacked = jnp.broadcast_to(x, (game.num_agents, n))
        return game.padded_to_flat(own_gradients(game, stacked))

    J, F0 = affine_parts(flat_gradient, jnp.zeros(n, jnp.result_type(float)))
    return game.to_profile(jnp.linalg.solve(J, -F0))


def error_dynamics(loop: ClosedLoop):
    """The closed loop of a quadratic game in error coordinates, as JAX arrays.

    **Returns:** `(A, coupling, P, raw_w, x_star, y_star)`: `A` the matrix of the
    error states $(x, v, \\boldsymbol{x}_{-i}, \\rho)$, `coupling` the columns of the
    live exosystem states $w$ in their derivative (zero with an internal model), `P`
    the map from the raw flattened `LoopState` to the live coordinates, `raw_w` the
    raw positions of $w$, `x_star` the Nash equilibrium and `y_star` the raw
    equilibrium state. Differentiable in the agents' gains.
    """
    x_star = affine_nash_equilibrium(loop.game)
    equilibrium = loop.equilibrium(x_star)
    f, y_star, _ = flat_vector_field(loop, equilibrium)
    A_raw, _ = affine_parts(f, jnp.zeros_like(y_star))
    P, T, raw_w = traced_change_of_coordinates(loop, equilibrium)
    n_w = coordinates(loop).sizes()["exosystem"]
    n_core = P.shape[0] - n_w
    A = P[:n_core] @ A_raw @ T
    return A[:, :n_core], A[:, n_core:], P[:n_core], raw_w, x_star, y_star


def quadratic_loss(
    game: Game,
    agents: Agents,
    graph: Optional[Graph] = None,
    *,
    loss: Union[str, Array] = "ise",
    t1: Optional[Array] = None,
    x0=None,
    v0=None,
    xi0=None,
    estimates0=None,
    zero_estimate: Union[bool, Array] = False,
) -> QuadraticLoss:
    """`exact_loss` without the host-side checks: a pure function to call inside
    `jit` / `vmap` / `grad` once `exact_loss` (or `require_quadratic`) has checked the
    arguments.

    `loss` is `"ise"` or `"itse"` (or a traced boolean, true for the ITSE); `t1` is
    `None` or `inf` for the infinite horizon, else the horizon (an array, may be
    traced); `xi0` an array or `None`; `zero_estimate` (a bool, or a traced boolean
    scalar) replaces `xi0` by $-K v^{r-1}(0)$ where true. One compilation covers
    every value of the traced arguments.
    """
    if isinstance(loss, str):
        name = _loss_name(loss)
        itse = jnp.asarray(name == "itse")
    else:  # a traced flag: True for the ITSE
        name, itse = "ise", jnp.asarray(loss)
    loop = ClosedLoop(game, agents, graph)
    A, coupling, P, raw_w, x_star, y_star = error_dynamics(loop)
    n_x = coordinates(loop).sizes()["actions"]
    matrix_ok = jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(coupling))

    start = loop.initial_state(x0, v0=v0, xi0=xi0, estimates0=estimates0)
    if loop.agents.internal_model and zero_estimate is not False:
        # With w = 0 and xi = 0 the observer error is -K v^{r-1}: xi(0) = -K v^{r-1}(0).
        unobserved = eqx.tree_at(
            lambda s: s.observer, start, jnp.zeros_like(start.observer)
        )
        xi = jnp.where(zero_estimate, loop.observer_error(unobserved), start.observer)
        start = eqx.tree_at(lambda s: s.observer, start, xi)
    y0 = ravel_pytree(start)[0]
    e0 = P @ (y0 - y_star)
    E = P[:, raw_w]  # w(0) -> rho(0)

    X, hurwitz, t1 = loss_gramian(A, n_x, t1, itse)
    rejected = loop.agents.internal_model or not any(loop.agents.disturbance_dims)
    shape = (game.num_agents, loop.agents.exosystem_size)
    live = jnp.asarray(live_entries(loop.agents.exosystem_sizes, shape[1]))
    return quadratic_form(
        X, e0, E, matrix_ok=matrix_ok, hurwitz=hurwitz, rejected=rejected,
        at_nash=True, shape=shape, live=live, x_star=x_star, t1=t1, name=name,
    )


def loss_gramian(A: Array, n_x: int, t1: Optional[Array], itse: Array):
    """`(X, hurwitz, t1)`: the Gramian $X$ of the ISE or, where `itse`, the ITSE of
    $\\dot e = A e$ with output the first `n_x` coordinates, on $[0, t_1]$ (`t1`
    `None` or `inf`: $[0, \\infty)$), by Lyapunov equations (this module's table);
    zero where $A$ is not Hurwitz."""
    n_core = A.shape[0]
    dtype = A.dtype
    C2 = jnp.diag((jnp.arange(n_core) < n_x).astype(dtype))
    X, hurwitz = solve_lyapunov(A, C2)
    # Past a loop that does not converge nothing below is used; a stand-in stable
    # matrix keeps e^{A t1} finite there, so that gradients are zero, not NaN.
    A = jnp.where(hurwitz, A, -jnp.eye(n_core, dtype=dtype))
    X = jnp.where(hurwitz, X, 0.0)
    if t1 is None:
        t1 = jnp.asarray(jnp.inf, dtype)
    t1 = jnp.asarray(t1, dtype)
    finite_t1 = jnp.isfinite(t1)
    t_eff = jnp.where(finite_t1, t1, 0.0)
    Phi = expm(A * t_eff)
    # ISE on [0, t1]: X - e^{A^T t1} X e^{A t1}; on [0, inf): X.
    X = jnp.where(finite_t1, X - Phi.T @ X @ Phi, X)

    def time_weighted(X):
        source = jnp.where(finite_t1, X - t_eff * (Phi.T @ C2 @ Phi), X)
        return solve_lyapunov(A, source)

    X, ok = jax.lax.cond(itse, time_weighted, lambda X: (X, jnp.asarray(True)), X)
    return 0.5 * (X + X.T), hurwitz & ok, t1


def quadratic_form(
    X, e0, E, *, matrix_ok, hurwitz, rejected, at_nash, shape, live, x_star, t1, name
) -> QuadraticLoss:
    """The `QuadraticLoss` $e(0)^\\top X e(0)$ with $e(0) = e_0 + E w(0)$, and its
    status from the flags (`rejected`, `at_nash`: booleans, or traced scalars)."""
    # A NaN matrix (NaN gains, say) is NOT_FINITE; a finite one that is not Hurwitz
    # is NOT_HURWITZ (also when x* is not finite: a singular game makes A singular).
    start_ok = jnp.all(jnp.isfinite(e0))
    X = jnp.where(matrix_ok & start_ok & hurwitz, X, 0.0)
    e0 = jnp.where(start_ok, e0, 0.0)
    settled = jnp.where(
        at_nash, jnp.where(rejected, CONVERGED, NOT_REJECTED), NOT_AT_NASH
    )
    status = jnp.where(
        ~matrix_ok,
        NOT_FINITE,
        jnp.where(~hurwitz, NOT_HURWITZ, jnp.where(~start_ok, NOT_FINITE, settled)),
    ).astype(jnp.int32)
    ok = status == CONVERGED
    M = jnp.where(ok, E.T @ X @ E, 0.0).reshape(shape + shape)
    m = jnp.where(ok, E.T @ (X @ e0), 0.0).reshape(shape)
    c = jnp.where((status == NOT_HURWITZ) | (status == NOT_AT_NASH), jnp.inf, e0 @ X @ e0)
    c = jnp.where(status == NOT_FINITE, jnp.inf, c)
    return QuadraticLoss(
        M=0.5 * (M + jnp.einsum("iajb->jbia", M)),
        m=m,
        c=c,
        status=status,
        live=live,
        x_star=x_star,
        t1=t1,
        loss=name,
    )


# --------------------------------------------------------------------------------------
# Any other law whose closed loop is affine (`nejax._analysis.affine_loop`).

_REJECTION_RTOL = 1e-7


def law_exact_loss(
    loop: ClosedLoop, start, horizon: Array, itse: Array, what: str
) -> QuadraticLoss:
    """The exact loss of a law other than `nejax.Agents`, from its `LoopState` `start`
    (its `w` is ignored: the form is in $w(0)$): host-side checks, then one compiled
    program per structure."""
    require_affine_law(loop, start, what)
    structure = affine_structure(loop, start)
    return _law_exact_loss(loop, start, structure, horizon, itse)


@program("nejax.exact.law_exact_loss")
def _law_exact_loss(loop, start, structure, horizon, itse) -> QuadraticLoss:
    return affine_quadratic_loss(loop, start, structure, horizon, itse)


def affine_quadratic_loss(
    loop: ClosedLoop, start, structure: AffineStructure, t1, itse, name: str = "ise"
) -> QuadraticLoss:
    """`quadratic_loss` for any law whose closed loop is affine: the error
    $\\varepsilon = z - z^* - \\Pi w$ of `nejax._analysis.affine_loop` starts at
    $z(0) - z^* - \\Pi w(0)$, and the disturbance is rejected where $C\\Pi = 0$. Pure
    JAX: `jit`, `vmap` and `grad` (through the law's parameters) work."""
    game = loop.game
    x_flat = game.to_flat(affine_nash_equilibrium(game))
    A, A_w, S, c = affine_model(loop, start, structure)
    matrix_ok = jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(A_w)) & jnp.isfinite(
        jnp.sum(c)
    )
    n_x = structure.num_actions
    X, hurwitz, t1 = loss_gramian(A, n_x, t1, itse)
    z_star, Pi = steady_state(A, A_w, S, c, hurwitz)
    e0 = relevant_state(structure, start) - z_star
    scale = 1.0 + jnp.max(jnp.abs(Pi), initial=0.0)
    rejected = jnp.max(jnp.abs(Pi[:n_x]), initial=0.0) <= _REJECTION_RTOL * scale
    at_nash = jnp.max(jnp.abs(z_star[:n_x] - x_flat), initial=0.0) <= (
        _REJECTION_RTOL * (1.0 + jnp.max(jnp.abs(x_flat), initial=0.0))
    )
    plant = loop.plant
    shape = (game.num_agents, plant.exosystem_size)
    return quadratic_form(
        X, e0, -Pi, matrix_ok=matrix_ok, hurwitz=hurwitz, rejected=rejected,
        at_nash=at_nash, shape=shape,
        live=jnp.asarray(live_entries(plant.exosystem_sizes, shape[1])),
        x_star=game.to_profile(x_flat), t1=t1, name=name,
    )
