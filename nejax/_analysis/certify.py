"""`certify`: the paper's sufficient conditions, and the exact local test it lacks.

Two kinds of evidence about one closed loop:

- the constants of the paper's theory: the strong monotonicity $\\mu$ and Lipschitz
  constant $\\theta$ of $F$, the Lipschitz constant of the extended pseudo-gradient
  $\\mathbf{F}$, $\\lambda_2(L)$ and the sufficient condition
  $\\mu(\\lambda_2 - \\theta) > \\theta^2$; the observer and prediction checks per agent;
- the spectrum of the Jacobian of the whole closed loop at its equilibrium, which
  decides local exponential stability exactly (and global stability when the loop is
  linear, i.e. for quadratic games).
"""

from collections.abc import Callable
from typing import Any, Optional, Union

import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike
from .._core.program import program
from .._games.game import equilibrium_or_given, Game, pseudo_gradient
from .._games.graph import Graph
from .._games.network import refuse_time_varying
from .._laws.agent import Agents
from .._loop.closed_loop import ClosedLoop, LoopState
from .error_coordinates import (
    change_of_coordinates as _change_of_coordinates,
    coordinates as _coordinates,
)


_AFFINE_RTOL = 1e-8
_MARGINAL_TOL = 1e-9


class AgentCheck(eqx.Module):
    """The observer and prediction checks of one agent.

    - `agent`: its index; `order`: $r_i$.
    - `has_disturbance`: whether it has an exosystem (the observer fields are `None`
      otherwise).
    - `observable`: $(S_i, D_i)$ observable; `marginally_stable`: every eigenvalue of
      $S_i$ on the imaginary axis is semisimple and none lies to its right.
    - `observer_poles`: $\\sigma(S_i - K_i D_i)$; `slowest_pole`: its largest real part
      (the decay rate of the disturbance estimate error $\\rho_i$);
      `observer_hurwitz`: `slowest_pole < 0`.
    - `prediction_roots`: roots of $c_{r-1}s^{r-1} + \\dots + c_1 s + 1$ (empty for
      $r_i = 1$); `prediction_hurwitz`: all in the open left half-plane and
      $c_{r-1} > 0$.
    """

    agent: int
    order: int
    has_disturbance: bool
    observable: Optional[bool]
    marginally_stable: Optional[bool]
    observer_poles: Optional[np.ndarray]
    slowest_pole: Optional[float]
    observer_hurwitz: Optional[bool]
    prediction_roots: np.ndarray
    prediction_hurwitz: bool

    @property
    def ok(self) -> bool:
        """Every check of this agent passed (the observer ones only with a
        disturbance)."""
        observer = not self.has_disturbance or bool(
            self.observable and self.marginally_stable and self.observer_hurwitz
        )
        return observer and self.prediction_hurwitz


class Certificate(eqx.Module):
    """The report of `nejax.certify`; printed as text, and as Markdown in a notebook.

    Theory constants (over `region` unless `exact`):

    - `exact`: the pseudo-gradient is affine (the game is quadratic): its Jacobian is
      the same at every sample, so `mu`, `theta`, `theta_extended` are exact and
      global. Otherwise they are estimates over `region` from sampled Jacobians plus a
      local refinement: `mu` may be an over-estimate and the thetas under-estimates.
    - `region`: `(lower, upper)` of the box the estimates cover, profile-shaped.
    - `num_samples`, `num_dropped`: Jacobians sampled ($x^*$, the box's two extreme
      corners and the random points), and those dropped for not being finite (points
      outside the cost's domain).
    - `mu`: $\\min_x \\lambda_{\\min}(\\tfrac12(J_F + J_F^\\top))$, the strong
      monotonicity of $F$; `theta`: $\\max_x \\|J_F(x)\\|_2$, its Lipschitz constant.
    - `theta_extended`: the Lipschitz constant of $\\mathbf{F}$. Its Jacobian is
      block-diagonal in the agents (row block $i$ of $J_F$ at $\\mathbf{x}^i$), so this
      is $\\max_i \\max_x \\|(J_F(x))_{i,:}\\|_2$.
    - `lambda2`: $\\lambda_2(L)$ (`None` in full information).
    - `condition_theta`: $\\max(\\theta, \\theta_{\\mathbf{F}})$, the $\\theta$ that
      satisfies both Lipschitz assumptions of the paper.
    - `condition_margin`: $\\mu(\\lambda_2 - \\theta) - \\theta^2$ in partial
      information, $\\mu$ in full information (where $\\mu > 0$ is the condition);
      `condition_holds`: margin $> 0$.

    Observer checks: `agents`, one `AgentCheck` per agent.

    The exact local test (see `certify` for the coordinates):

    - `spectrum`: eigenvalues of the closed loop's Jacobian at its equilibrium, on the
      states that can move $x$ (actions, derivatives, others' estimates, observer
      errors $\\rho$); `game_spectrum`: the part without $\\rho$;
      `observer_spectrum`: $\\bigcup_i \\sigma(S_i - K_i D_i)$.
    - `set_aside`: how many states were set aside and why (exosystem states, unused
      own-estimate blocks, observer states without internal model).
    - `abscissa`: the largest real part of `spectrum`; `rate`: $-$`abscissa`, the
      local exponential convergence rate ($\\|x(t) - x^*\\| \\sim e^{-\\text{rate}\\,t}$).
    - `stable`: `abscissa < 0`; `global_verdict`: the verdict holds for every initial
      condition (the loop is linear: `exact`).
    - `x_star`: the Nash equilibrium linearised at; `internal_model`,
      `partial_information`: the configuration; `law`: the law's class name. The
      paper's condition (`condition_margin`, `condition_holds`) and the observer
      checks (`agents`) are the paper's law's: for another law they are NaN, `None`
      and empty, and the spectrum is that of the whole loop (its own coordinates).
    """

    exact: bool
    region: tuple[np.ndarray, np.ndarray]
    num_samples: int
    num_dropped: int
    mu: float
    theta: float
    theta_extended: float
    lambda2: Optional[float]
    condition_theta: float
    condition_margin: float
    condition_holds: Optional[bool]
    agents: tuple[AgentCheck, ...]
    spectrum: np.ndarray
    game_spectrum: np.ndarray
    observer_spectrum: np.ndarray
    set_aside: dict
    abscissa: float
    stable: bool
    global_verdict: bool
    x_star: np.ndarray
    internal_model: bool
    partial_information: bool
    law: str = "Agents"

    @property
    def rate(self) -> float:
        """$-$`abscissa`: the local exponential convergence rate."""
        return -self.abscissa

    @property
    def verdict(self) -> str:
        """The exact test's conclusion in words: converges (globally or locally, at
        which rate), marginal, or diverges."""
        a = self.abscissa
        if abs(a) <= _MARGINAL_TOL:
            return f"not exponentially stable: the spectral abscissa is {a:.3g} (marginal)."
        scope = (
            "globally (the loop is linear)"
            if self.global_verdict
            else "locally, near the equilibrium"
        )
        if a < 0:
            text = (
                f"converges to x* {scope}, at rate {-a:.4g} "
                f"(||x - x*|| ~ exp({a:.4g} t))."
            )
            if not self.internal_model and any(a.has_disturbance for a in self.agents):
                text += (
                    " Without internal model a disturbance w(0) != 0 shifts the "
                    "equilibrium away from x*."
                )
            return text
        return f"diverges {scope}: an eigenvalue has real part {a:.4g} > 0."

    def _rows(self) -> list[tuple[str, str]]:
        return [
            *self._constant_rows(),
            *self._condition_rows(),
            *(_agent_row(c) for c in self.agents),
            *self._spectrum_rows(),
        ]

    def _constant_rows(self) -> list[tuple[str, str]]:
        kind = (
            "exact (affine pseudo-gradient)"
            if self.exact
            else f"estimates over the box region [{_fmt_arr(self.region[0])}, "
            f"{_fmt_arr(self.region[1])}] ({self.num_samples} samples"
            + (
                f", {self.num_dropped} outside the domain dropped"
                if self.num_dropped
                else ""
            )
            + ", locally refined)"
        )
        return [
            ("constants", kind),
            ("mu (strong monotonicity of F)", f"{self.mu:.6g}"),
            ("theta (Lipschitz of F)", f"{self.theta:.6g}"),
            ("theta of extended F", f"{self.theta_extended:.6g}"),
        ]

    def _condition_rows(self) -> list[tuple[str, str]]:
        lambda2 = [("lambda2(L)", f"{self.lambda2:.6g}")] if self.partial_information else []
        if self.condition_holds is None:
            return lambda2 + [
                (
                    "paper's condition",
                    f"not applicable: it is the paper's law's, and the law is {self.law}",
                )
            ]
        holds = "holds" if self.condition_holds else "fails"
        if self.partial_information:
            return lambda2 + [
                (
                    "paper: mu (lambda2 - theta) > theta^2",
                    f"{holds} (margin {self.condition_margin:.6g}, theta = "
                    f"{self.condition_theta:.6g})",
                ),
            ]
        return [("paper: mu > 0 (full information)", holds)]

    def _spectrum_rows(self) -> list[tuple[str, str]]:
        return [
            (
                "closed-loop spectrum",
                f"{len(self.spectrum)} modes, abscissa {self.abscissa:.6g}; slowest "
                f"game modes {_fmt_arr(_slowest(self.game_spectrum, 4))}",
            ),
            (
                "set aside",
                ", ".join(f"{v} {k}" for k, v in self.set_aside.items() if v) or "none",
            ),
            ("verdict", self.verdict),
        ]

    def __str__(self) -> str:
        rows = self._rows()
        width = max(len(k) for k, _ in rows)
        return "nejax certificate\n" + "\n".join(
            f"  {k.ljust(width)}  {v}" for k, v in rows
        )

    def __repr__(self) -> str:
        return self.__str__()

    def _repr_markdown_(self) -> str:
        lines = ["**nejax certificate**", "", "| check | value |", "|---|---|"]
        lines += [f"| {k} | {v.replace('|', '/')} |" for k, v in self._rows()]
        return "\n".join(lines)


def _agent_row(c: AgentCheck) -> tuple[str, str]:
    """One agent's observer and prediction checks, as a report row."""
    pred = (
        "none (order 1)"
        if c.order == 1
        else f"{'Hurwitz' if c.prediction_hurwitz else 'NOT Hurwitz'} "
        f"(roots {_fmt_arr(c.prediction_roots)})"
    )
    if c.has_disturbance:
        obs = (
            f"(S, D) {'observable' if c.observable else 'NOT observable'}, "
            f"S {'marginally stable' if c.marginally_stable else 'NOT marginally stable'}, "
            f"sigma(S - K D) = {_fmt_arr(c.observer_poles)}, slowest "
            f"{c.slowest_pole:.4g}"
        )
    else:
        obs = "no disturbance"
    return (f"agent {c.agent} (order {c.order})", f"{obs}; prediction {pred}")


def _fmt_arr(a) -> str:
    a = np.asarray(a).ravel()
    if a.size == 0:
        return "[]"
    if np.iscomplexobj(a) and np.any(np.abs(a.imag) > 1e-12):
        return "[" + ", ".join(f"{z.real:.3g}{z.imag:+.3g}j" for z in a) + "]"
    return "[" + ", ".join(f"{float(np.real(z)):.3g}" for z in a) + "]"


def _slowest(eig: np.ndarray, k: int) -> np.ndarray:
    return eig[np.argsort(-eig.real, kind="stable")][:k]


# --- theory constants ------------------------------------------------------------


def _flat_jacobian(game: Game, flat: Array) -> Array:
    def f(z):
        return game.to_flat(pseudo_gradient(game, game.to_profile(z)))

    return jax.jacfwd(f)(flat)


def _row_blocks(game: Game) -> list[np.ndarray]:
    return [o + np.arange(s) for o, s in zip(game.offsets, game.action_sizes)]


def _in_domain(game: Game, flat: Array) -> Array:
    """Whether $F$ is finite at `flat`. A cost that is NaN outside its domain can have
    a finite (zero) Jacobian there, so the Jacobian alone cannot tell."""
    return jnp.all(
        jnp.isfinite(game.to_flat(pseudo_gradient(game, game.to_profile(flat))))
    )


def _refine(game: Game, starts: np.ndarray, lower: np.ndarray, upper: np.ndarray, steps: int = 25, batch: int = 64):
    """Projected normalised-gradient steps from the worst samples: descent on $\\mu$,
    ascent on both thetas, keeping the best finite value reached. The constants are
    those of Jacobians by automatic differentiation (`_jacobians`, the program that
    sampled them); their gradients in the point, by central differences."""
    width = float(np.max(upper - lower))
    signs = np.array([-1.0, 1.0, 1.0])
    n = starts.shape[1]
    h_fd = 1e-6 * max(1.0, width)
    eye = np.eye(n)

    def values(points):
        """Each constant at each point (NaN outside the domain)."""
        out = []
        for lo in range(0, points.shape[0], batch):
            chunk = points[lo : lo + batch]
            padded = np.concatenate([chunk, np.repeat(chunk[:1], batch - chunk.shape[0], 0)])
            J, inside = (np.asarray(a) for a in _jacobians(game, padded))
            for k in range(chunk.shape[0]):
                c = _constants_np(game, J[k]) if inside[k] else (np.nan,) * 3
                out.append(c)
        return np.asarray(out)

    p = np.array(starts, float)
    best = values(p)[np.arange(3), np.arange(3)]
    for h in 0.1 * width * 0.8 ** np.arange(steps):
        probes = np.concatenate([p[:, None] + h_fd * eye[None], p[:, None] - h_fd * eye[None]], axis=1)
        v = values(probes.reshape(-1, n)).reshape(3, 2 * n, 3)
        grad = np.stack([(v[o, :n, o] - v[o, n:, o]) / (2 * h_fd) for o in range(3)])
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        q = np.clip(p + signs[:, None] * h * grad / (norm + 1e-30), lower, upper)
        vq = values(q)[np.arange(3), np.arange(3)]
        better = np.isfinite(vq) & np.all(np.isfinite(grad), axis=1) & (signs * vq > signs * best)
        p = np.where(better[:, None], q, p)
        best = np.where(better, vq, best)
    return tuple(float(b) for b in best)


def _constants_np(game: Game, J: np.ndarray) -> tuple[float, float, float]:
    """`(mu, theta, theta_extended)` of one Jacobian (numpy)."""
    mu = float(np.linalg.eigvalsh(0.5 * (J + J.T))[0])
    theta = float(np.linalg.norm(J, 2))
    theta_ext = max(float(np.linalg.norm(J[rows], 2)) for rows in _row_blocks(game))
    return mu, theta, theta_ext


def _region_box(game: Game, x_star: Array, region) -> tuple[np.ndarray, np.ndarray]:
    shape = game.profile_shape
    x = np.asarray(x_star)
    if region is None:
        radius = 0.1 * max(1.0, float(np.max(np.abs(x))))
        return x - radius, x + radius
    if np.ndim(region) == 0 and not isinstance(region, (tuple, list)):
        radius = check.positive("region", region)
        return x - radius, x + radius
    if not isinstance(region, (tuple, list)) or len(region) != 2:
        raise ValueError(
            "`region` must be None, a positive radius around x*, or a pair "
            "`(lower, upper)` of arrays broadcastable to the game's profile shape "
            f"{shape}."
        )
    try:
        lower = np.broadcast_to(np.asarray(region[0], float), shape)
        upper = np.broadcast_to(np.asarray(region[1], float), shape)
    except ValueError as error:
        raise ValueError(
            f"`region` bounds must broadcast to the game's profile shape {shape}: {error}"
        ) from error
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError("`region` bounds must be finite.")
    if np.any(lower > upper):
        raise ValueError("`region` needs lower <= upper in every entry.")
    return lower.copy(), upper.copy()


# --- observer checks ---------------------------------------------------------------


def _agent_checks(agents: Agents, game: Game) -> tuple[AgentCheck, ...]:
    checks = []
    for i, r in enumerate(agents.orders):
        c = np.asarray(agents.coefficients[i, : r - 1])
        if r == 1:
            roots, pred_ok = np.zeros(0, complex), True
        else:
            roots = np.roots(np.concatenate([c[::-1], [1.0]]))
            pred_ok = bool(c[-1] > 0 and np.all(roots.real < 0))
        exo = agents.exosystem(i)
        if exo is None:
            checks.append(
                AgentCheck(i, r, False, None, None, None, None, None, roots, pred_ok)
            )
            continue
        S, D = np.asarray(exo.S), np.asarray(exo.D)
        q, n_i = S.shape[0], D.shape[0]
        K = np.asarray(agents.K[i, :q, :n_i])
        obs = np.concatenate([D @ np.linalg.matrix_power(S, k) for k in range(q)])
        observable = bool(
            np.linalg.matrix_rank(obs, tol=1e-9 * max(1.0, np.abs(obs).max())) == q
        )
        poles = np.linalg.eigvals(S - K @ D)
        slowest = float(np.max(poles.real)) if q else -np.inf
        checks.append(
            AgentCheck(
                i,
                r,
                True,
                observable,
                _marginally_stable(S),
                poles,
                slowest,
                bool(slowest < 0),
                roots,
                pred_ok,
            )
        )
    return tuple(checks)


def _marginally_stable(S: np.ndarray) -> bool:
    """No eigenvalue right of the imaginary axis, and those on it semisimple."""
    q = S.shape[0]
    if q == 0:
        return True
    eig = np.linalg.eigvals(S)
    scale = max(1.0, np.abs(eig).max())
    tol = 1e-8 * scale
    if np.any(eig.real > tol):
        return False
    for lam in eig[np.abs(eig.real) <= tol]:
        algebraic = int(np.sum(np.abs(eig - lam) <= 1e-6 * scale))
        geometric = q - np.linalg.matrix_rank(S - lam * np.eye(q), tol=1e-6 * scale)
        if geometric < algebraic:
            return False
    return True


# --- the closed loop in coordinates (x, v, other estimates, rho | w) ---------------
# `_coordinates` and `_change_of_coordinates` live in `error_coordinates.py`, shared
# with the exact losses of `exact.py`.


@program("nejax.loop_jacobian")
def _raw_jacobian(loop: ClosedLoop, state: LoopState):
    """$\\partial f / \\partial y$ and $f$ on the flattened `LoopState`, at `state`."""
    flat, unravel = ravel_pytree(state)

    def f(y):
        return ravel_pytree(loop.vector_field(0.0, unravel(y)))[0]

    return jax.jacfwd(f)(flat), f(flat)


@program("nejax.pseudo_gradient_jacobians")
def _jacobians(game: Game, points):
    """$J_F$ at every point (flat profiles, by `jax.jacfwd`), and whether $F$ is
    finite there."""
    return jax.vmap(lambda p: (_flat_jacobian(game, p), _in_domain(game, p)))(points)


def _sample_points(game: Game, x_star, lower, upper, key, num_samples: int) -> np.ndarray:
    """$x^*$, the box's corners and `num_samples` uniform points of it (numpy's
    generator seeded by the key's bits)."""
    seed = np.asarray(key, np.uint32).astype(np.uint64)
    u = np.random.default_rng(seed).uniform(size=(num_samples, game.num_actions))
    return np.concatenate(
        [np.asarray(x_star).reshape(1, -1), lower[None], upper[None], lower[None] + u * (upper - lower)[None]]
    )


def _all_pairs(loop: ClosedLoop) -> ClosedLoop:
    """The same loop with every ordered pair in the graph's edge list (zero weights
    where there is no edge): the Laplacian is unchanged, and graphs on the same nodes
    then share one compilation."""
    if loop.graph is None:
        return loop
    n = loop.graph.num_nodes
    s, r = np.nonzero(~np.eye(n, dtype=bool))
    graph = Graph(loop.graph.adjacency, senders=s, receivers=r)
    return eqx.tree_at(lambda lp: lp.graph, loop, graph)


# --- the report ---------------------------------------------------------------------


def certify(
    game: Game,
    agents: Agents,
    graph: Optional[Graph] = None,
    *,
    region: Union[None, float, tuple[ArrayLike, ArrayLike]] = None,
    x_star: Optional[ArrayLike] = None,
    num_samples: int = 64,
    key: Optional[Array] = None,
) -> Certificate:
    """Certify a closed loop: the paper's conditions, and the exact local test.

    **Theory constants.** $\\mu$, $\\theta$ and $\\theta_{\\mathbf F}$ come from
    Jacobians $J_F(x)$ (by `jax.jacfwd`) at $x^*$, the box's lower and upper corners
    and `num_samples` uniform points of the box `region`; on a convex region, $\\mu = \\min \\lambda_{\\min}$ of the
    symmetric part and $\\theta = \\max \\|J_F\\|_2$. If every Jacobian agrees with the
    one at $x^*$ (relative `1e-8`) the pseudo-gradient is affine and the constants are
    exact and global. Otherwise the extreme samples are refined by 25 projected
    normalised-gradient steps, and the report labels the values as estimates over the
    region. Jacobians that are not finite (outside the cost's domain) are dropped.

    **The exact local test.** The closed loop $\\dot y = f(y)$ is linearised at its
    equilibrium ($x = x^*$, zero derivatives, estimates $1_N \\otimes x^*$, $w = 0$,
    $\\rho = 0$; see `ClosedLoop.equilibrium`) in the coordinates $(x, v, \\boldsymbol{x}_{-i}, \\rho \\mid w)$ with
    $\\rho_i = w_i - (K_i v_i^{r-1} + \\xi_i)$ replacing $\\xi_i$. In them
    $u_i + d_i = -(\\text{feedback}) + D_i\\rho_i$, so

    - the exosystem $\\dot w = S w$ is autonomous and nothing else depends on it: its
      marginally stable modes are an invariant, decoupled block and are set aside (this
      is checked numerically on the Jacobian);
    - $\\dot\\rho = (S - K D)\\rho$ is a triangular block: its modes are
      $\\sigma(S_i - K_i D_i)$, and they do move $x$ (through $D\\rho$), so they stay;
    - an agent's own-estimate block is never read (its real prediction replaces it)
      and its derivative is identically zero: dropped. So are the observer states
      without internal model (constant, never read), and the zero padding of
      `LoopState` (entries beyond an agent's action size, order or exosystem size:
      nothing reads them; padded derivatives of order-$r$ agents relax on their own at
      $-1/c_{r-1}$).

    Without internal model, $w$ drives $x$ through $D w$; the modes of $x$ are still
    those of the remaining block, but a disturbance shifts the equilibrium.

    The remaining spectrum decides local exponential stability, and its abscissa is
    the rate. For quadratic games the loop is linear, so the verdict is global.

    **Arguments:**

    - `game`, `agents`, `graph`: the closed loop, as for `nejax.simulate`
      (`graph=None`: full information).
    - `region`: where the non-quadratic estimates hold: `None` (a box of half-width
      $0.1 \\max(1, \\|x^*\\|_\\infty)$ around $x^*$, halved, up to 7 times, until
      every sampled Jacobian is finite, i.e. until it fits in the cost's domain), a
      positive half-width around $x^*$, or `(lower, upper)` broadcastable to the
      profile shape.
    - `x_star`: the Nash equilibrium (default `game.nash_equilibrium()`).
    - `num_samples`: sampled Jacobians.
    - `key`: PRNG key of the samples (default `jax.random.key(0)`).

    **Returns:** a `Certificate`.
    """
    refuse_time_varying(graph, "`certify`")
    loop = ClosedLoop(game, agents, graph)
    num_samples = check.integer("num_samples", num_samples, minimum=1)
    # `jax.random.PRNGKey(0)`'s data, without a compiled call to make it.
    key = np.zeros(2, np.uint32) if key is None else check.prng_key("key", key)
    _refuse_time_dependent(loop)
    x_star = equilibrium_or_given(game, x_star, jnp.result_type(float))
    constants = _theory_constants(game, x_star, region, num_samples, key)
    evidence = _law_evidence(loop, x_star, constants)
    spectrum = evidence["spectrum"]
    abscissa = float(np.max(spectrum.real)) if spectrum.size else -np.inf
    return Certificate(
        **constants,
        lambda2=_lambda2(loop),
        **evidence,
        abscissa=abscissa,
        stable=bool(abscissa < -_MARGINAL_TOL),
        global_verdict=constants["exact"],
        x_star=np.asarray(x_star),
        partial_information=loop.partial_information,
        law=type(loop.agents).__name__,
    )


def _refuse_time_dependent(loop: ClosedLoop) -> None:
    if not loop.agents.autonomous:
        raise ValueError(
            f"`certify` linearises the closed loop at its equilibrium, but "
            f"`{type(loop.agents).__name__}` depends on time (a dither or a time-varying "
            "gain), so its Jacobian at one time decides nothing: simulate it "
            "(`nejax.simulate`, `nejax.montecarlo`)."
        )


def _law_evidence(loop: ClosedLoop, x_star, constants: dict) -> dict:
    """What depends on the law: for the paper's, its local test in the coordinates
    of `certify`, its condition and the agents' checks; for another, the spectrum of
    its loop, and no condition."""
    if not loop.paper_law:
        return dict(
            **_law_local_test(loop, x_star),
            condition_margin=float("nan"),
            condition_holds=None,
            agents=(),
            internal_model=False,
        )
    return dict(
        **_paper_local_test(loop, x_star),
        **_paper_condition(loop, constants),
        agents=_agent_checks(loop.agents, loop.game),
        internal_model=bool(np.asarray(loop.agents.internal_model)),
    )


def _lambda2(loop: ClosedLoop) -> Optional[float]:
    """$\\lambda_2(L)$ of the loop's graph (`None` in full information)."""
    if not loop.partial_information:
        return None
    a = np.asarray(loop.graph.adjacency)
    return float(np.linalg.eigvalsh(np.diag(a.sum(axis=1)) - a)[1])


def _theory_constants(game: Game, x_star, region, num_samples: int, key) -> dict:
    """$\\mu$, $\\theta$, $\\theta_{\\mathbf F}$ from sampled Jacobians of $F$ (exact for
    an affine $F$, else refined estimates over the region) and the region."""
    lower, upper = _region_box(game, x_star, region)
    flat_x = np.asarray(game.to_flat(x_star))
    for _ in range(8 if region is None else 1):
        flat_lo = np.asarray(lower, float).reshape(-1)
        flat_hi = np.asarray(upper, float).reshape(-1)
        points = _sample_points(game, flat_x, flat_lo, flat_hi, key, int(num_samples))
        J, in_domain = (np.asarray(a) for a in _jacobians(game, points))
        J = np.where(in_domain[:, None, None], J, np.nan)
        inside = np.all(np.isfinite(J.reshape(J.shape[0], -1)))
        if inside or not np.isfinite(J[0]).all():
            break
        # The default box reaches out of the cost's domain: halve it around x*.
        lower = ((flat_x + flat_lo) / 2).reshape(game.profile_shape)
        upper = ((flat_x + flat_hi) / 2).reshape(game.profile_shape)
    finite = np.all(np.isfinite(J.reshape(J.shape[0], -1)), axis=1)
    if not finite[0]:
        raise ValueError(
            "The pseudo-gradient's Jacobian is not finite at `x_star`; pass the Nash "
            "equilibrium of the game (inside the cost's domain)."
        )
    constants = [_constants_np(game, j) if np.all(np.isfinite(j)) else (np.nan,) * 3 for j in J]
    mus, thetas, theta_exts = (np.asarray(c) for c in zip(*constants))
    J0 = J[0]
    spread = np.max(np.abs(J[finite] - J0[None]))
    exact = bool(spread <= _AFFINE_RTOL * max(1.0, np.abs(J0).max()))
    mu = float(np.min(mus[finite]))
    theta = float(np.max(thetas[finite]))
    theta_ext = float(np.max(theta_exts[finite]))
    if not exact:
        masked = [
            np.where(finite, v, s * np.inf)
            for v, s in ((mus, 1), (thetas, -1), (theta_exts, -1))
        ]
        starts = np.stack(
            [
                points[int(np.argmin(masked[0]))],
                points[int(np.argmax(masked[1]))],
                points[int(np.argmax(masked[2]))],
            ]
        )
        r_mu, r_th, r_te = _refine(game, starts, flat_lo, flat_hi, batch=points.shape[0])
        mu = min(mu, r_mu) if np.isfinite(r_mu) else mu
        theta = max(theta, r_th) if np.isfinite(r_th) else theta
        theta_ext = max(theta_ext, r_te) if np.isfinite(r_te) else theta_ext
    return dict(
        exact=exact,
        region=(np.asarray(lower), np.asarray(upper)),
        num_samples=int(points.shape[0]),
        num_dropped=int(np.sum(~finite)),
        mu=mu,
        theta=theta,
        theta_extended=theta_ext,
        condition_theta=max(theta, theta_ext),
    )


def _paper_condition(loop: ClosedLoop, constants: dict) -> dict:
    """The paper's sufficient condition: $\\mu(\\lambda_2 - \\theta) > \\theta^2$ in
    partial information, $\\mu > 0$ in full information."""
    mu, theta = constants["mu"], constants["condition_theta"]
    if loop.partial_information:
        lam2 = _lambda2(loop)
        margin = mu * (lam2 - theta) - theta**2
        holds = bool(mu > 0 and lam2 > theta and margin > 0)
    else:
        margin, holds = mu, bool(mu > 0)
    return dict(condition_margin=float(margin), condition_holds=holds)


def _paper_local_test(loop: ClosedLoop, x_star) -> dict:
    """The spectrum of the paper's loop at its equilibrium in the coordinates
    $(x, v, \\boldsymbol{x}_{-i}, \\rho \\mid w)$ (see `certify`)."""
    game = loop.game
    equilibrium = loop.equilibrium(x_star)
    A_raw, f_raw = (np.asarray(a) for a in _raw_jacobian(_all_pairs(loop), equilibrium))
    P, T = _change_of_coordinates(loop, equilibrium)
    A, residual = P @ A_raw @ T, P @ f_raw
    co = _coordinates(loop)
    sizes = co.sizes()
    n_w = sizes["exosystem"]
    n_core = A.shape[0] - n_w
    n_rho = sizes["observer"]
    core = A[:n_core, :n_core]
    scale = max(1.0, np.abs(core).max())
    if not np.all(np.isfinite(A)):
        raise ValueError(
            "The closed loop's Jacobian at the equilibrium is not finite; check that "
            "`x_star` lies inside the cost's domain."
        )
    internal_model = bool(np.asarray(loop.agents.internal_model))
    if internal_model and n_w and np.abs(A[:n_core, n_core:]).max() > 1e-8 * scale:
        raise RuntimeError(
            "internal error: the exosystem states are not decoupled in the "
            "(x, v, estimates, rho) coordinates."
        )
    if n_rho and np.abs(core[n_core - n_rho :, : n_core - n_rho]).max() > 1e-8 * scale:
        raise RuntimeError("internal error: rho does not obey rho' = (S - K D) rho.")
    _check_residual(residual[:n_core], x_star, scale)
    spectrum = np.linalg.eigvals(core) if n_core else np.zeros(0, complex)
    game_part = core[: n_core - n_rho, : n_core - n_rho]
    n_own = game.num_actions if loop.partial_information else 0
    return dict(
        spectrum=spectrum,
        game_spectrum=np.linalg.eigvals(game_part) if game_part.size else np.zeros(0, complex),
        observer_spectrum=(
            np.linalg.eigvals(core[n_core - n_rho :, n_core - n_rho :])
            if n_rho
            else np.zeros(0, complex)
        ),
        set_aside={
            "exosystem states w (autonomous, decoupled)": n_w,
            "unused own-estimate entries": n_own,
            "observer states without internal model": 0 if internal_model else n_w,
        },
    )


def _law_local_test(loop: ClosedLoop, x_star) -> dict:
    """The spectrum of another law's loop at its equilibrium, by automatic
    differentiation of the vector field: the exosystem states (autonomous) and the
    plant's zero padding set aside, and the states that neither move nor are read
    by any other (a zero row and column of the Jacobian)."""
    equilibrium = loop.equilibrium(x_star)
    A, f = (np.asarray(a) for a in _raw_jacobian(loop, equilibrium))
    if not np.all(np.isfinite(A)):
        raise ValueError(
            "The closed loop's Jacobian at the equilibrium is not finite; check that "
            "`x_star` lies inside the cost's domain."
        )
    keep, n_w, n_pad = _live_law_coordinates(loop, equilibrium)
    core = A[np.ix_(keep, keep)]
    dead = np.all(core == 0.0, axis=0) & np.all(core == 0.0, axis=1)
    core = core[np.ix_(~dead, ~dead)]
    scale = max(1.0, np.abs(core).max(initial=0.0))
    _check_residual(f[keep], x_star, scale)
    spectrum = np.linalg.eigvals(core) if core.size else np.zeros(0, complex)
    return dict(
        spectrum=spectrum,
        game_spectrum=spectrum,
        observer_spectrum=np.zeros(0, complex),
        set_aside={
            "exosystem states w (autonomous)": n_w,
            "padding of the plant": n_pad,
            "states that neither move nor are read": int(np.sum(dead)),
        },
    )


def _live_law_coordinates(loop: ClosedLoop, state: LoopState):
    """`(indices kept, number of exosystem states, number of padding entries)` in the
    flattened `state` of another law."""
    game, plant = loop.game, loop.plant
    sizes = np.asarray(game.action_sizes)
    orders = np.asarray(plant.orders)
    m, r = game.max_action_size, plant.max_order
    act = np.arange(m)[None, :] < sizes[:, None]
    der = (np.arange(r - 1)[None, :, None] < (orders[:, None, None] - 1)) & act[:, None, :]
    masks = LoopState(
        actions=act,
        derivatives=der,
        observer=np.zeros(state.observer.shape, bool),
        estimates=None,
        exosystem=np.zeros(state.exosystem.shape, bool),
        law=jax.tree_util.tree_map(lambda a: np.ones(np.shape(a), bool), state.law),
    )
    keep = np.nonzero(np.asarray(ravel_pytree(masks)[0], bool))[0]
    n_w = int(np.size(state.exosystem))
    n_pad = int(act.size - act.sum() + der.size - der.sum())
    return keep, n_w, n_pad


def _check_residual(residual, x_star, scale) -> None:
    if np.abs(residual).max(initial=0.0) > 1e-6 * max(1.0, float(np.abs(x_star).max())) * scale:
        raise ValueError(
            "`x_star` is not an equilibrium of the closed loop (the vector field there "
            f"has size {np.abs(residual).max():.3g}); pass the game's Nash equilibrium."
        )


def loop_jacobian(
    game: Game, agents: Agents, graph: Optional[Graph] = None, *, x_star: Any = None
) -> tuple[Array, LoopState, Callable[[Array], LoopState]]:
    """The Jacobian of `ClosedLoop.vector_field` on the flattened `LoopState`
    (`jax.flatten_util.ravel_pytree` order), at the equilibrium of `certify`.

    **Returns:** `(A, equilibrium, unravel)`. For a quadratic game the loop is affine,
    so $y(t) = y^* + e^{A t}(y(0) - y^*)$ exactly, with
    $y^* = $ `ravel_pytree(equilibrium)[0]`; `unravel` maps a flat state back to a
    `LoopState`. Shares its compilation with `certify`.
    """
    loop = ClosedLoop(game, agents, graph)
    x_star = equilibrium_or_given(game, x_star, jnp.result_type(float))
    equilibrium = loop.equilibrium(x_star)
    A, _ = _raw_jacobian(_all_pairs(loop), equilibrium)
    return A, equilibrium, ravel_pytree(equilibrium)[1]
