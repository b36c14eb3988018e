"""The paper's Section VI set-ups: the sensor network and the OSNR game, one call each.

Every scenario is a frozen `Scenario` holding the game, the agents of each scheme, the
communication graph (partial information), the initial conditions, the horizon and
solver settings, and a `params` dictionary with every number it used. The parameters the
paper does not give are documented in each function and, with the reason for each, on
the documentation page "The paper, in our words".
"""

from collections.abc import Sequence
import functools
from typing import Any, Optional, Union

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, ArrayLike
from .._games.disturbance import bias_and_tones, constant
from .._games.game import Game, nash_equilibrium
from .._games.graph import Graph
from .._laws.agent import Agents
from .._loop.simulate import simulate
from .._loop.solution import Solution
from .scenario_names import NAMES


SCHEMES = ("disturbance_free", "gradient_play", "internal_model")
"""`disturbance_free`: gradient play with $w(0) = 0$ (the paper's solid lines);
`gradient_play`: the disturbed baseline without internal model; `internal_model`: the
paper's agents."""


SENSOR_REFERENCES = ((2.0, -2.0), (-2.0, -2.0), (-4.0, 2.0), (2.0, -4.0), (3.0, 3.0))
# The ring 1-2-3-4-5-1 with chords 1-3 and 2-4 (0-based below): lambda_2 = 2. The plain
# ring (lambda_2 = 0.38 + ..., slowest closed-loop mode -0.067) needs twice the horizon.
SENSOR_EDGES = ((0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (0, 2), (1, 3))
# Seed and edge probability of `Graph.random(10, ...)` whose lambda_2 (2.6136) is the
# closest to the paper's 2.6158 among seeds 0..199 at edge probabilities 0.2..0.35.
OSNR_GRAPH_SEED = 30
OSNR_EDGE_PROBABILITY = 0.35
# The edges of that graph (0-based), kept so that the scenario does not change with
# JAX's random-number implementation and costs no compilation; `tests/test_scenarios.py`
# checks that `Graph.random` still draws exactly this graph.
OSNR_GRAPH_EDGES = (
    (0, 1), (0, 3), (0, 4), (0, 7), (0, 8), (1, 3), (1, 4), (1, 5), (1, 6), (1, 7),
    (1, 9), (2, 4), (2, 6), (2, 7), (2, 8), (2, 9), (3, 4), (3, 5), (3, 7), (3, 8),
    (4, 8), (5, 8), (5, 9), (6, 8), (6, 9),
)


class Scenario(eqx.Module):
    """One of the paper's experiments, ready to simulate.

    - `name`: e.g. `"osnr_partial"`.
    - `game`: the `Game`; `x_star`: its Nash equilibrium.
    - `agents`: `{scheme: Agents}` for the schemes in `schemes`
      (`"disturbance_free"` shares `"gradient_play"`'s agents and runs with $w(0) = 0$).
    - `graph`: the communication `Graph` (partial information) or `None`.
    - `x0`, `xi0`, `estimates0`, `w0`: initial conditions (see `nejax.simulate`).
    - `t1`, `num_saves`, `solver`, `rtol`, `atol`, `divergence_bound`: the solve.
    - `params`: every number the scenario used, JSON-ready (lists and floats).
    """

    name: str = eqx.field(static=True)
    schemes: tuple[str, ...] = eqx.field(static=True)
    game: Game
    agents: dict[str, Agents]
    graph: Optional[Graph]
    x0: Array
    xi0: Array
    estimates0: Optional[Array]
    w0: Array
    x_star: Array
    t1: float = eqx.field(static=True)
    num_saves: int = eqx.field(static=True)
    solver: diffrax.AbstractSolver
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    divergence_bound: Optional[float] = eqx.field(static=True)
    params: dict[str, Any]

    def simulate(self, scheme: str, *, exact_baseline: bool = False, **overrides) -> Solution:
        """Simulate one scheme.

        **Arguments:**

        - `scheme`: one of `self.schemes`.
        - `exact_baseline`: by default the gradient-play schemes run the
          internal-model loop with $K_i = 0$ and $\\xi(0) = 0$. That is gradient play
          exactly ($\\dot\\xi = S\\xi$ stays 0, so $u = -$feedback, and the observer
          state, zero in both, enters the step-size control alike), and it shares one
          compilation with `"internal_model"`. `True` runs `self.agents[scheme]`
          (`internal_model=False`) instead.
        - `overrides`: keyword arguments of `nejax.simulate` replacing the scenario's
          (`t1`, `num_saves`, `w0`, `rtol`, ...).

        **Returns:** the `Solution` (with `throw=False` by default: check `.status`).
        """
        if scheme not in self.schemes:
            raise ValueError(
                f"`scheme`={scheme!r} is not one of scenario {self.name!r}'s schemes "
                f"{self.schemes}."
            )
        agents, xi0 = self.agents[scheme], self.xi0
        if scheme != "internal_model" and not exact_baseline:
            im = self.agents["internal_model"]
            agents = eqx.tree_at(lambda a: a.K, im, jnp.zeros_like(im.K))
            xi0 = jnp.zeros_like(xi0)
        w0 = jnp.zeros_like(self.w0) if scheme == "disturbance_free" else self.w0
        kwargs = dict(
            t1=self.t1,
            graph=self.graph,
            x0=self.x0,
            xi0=xi0,
            estimates0=self.estimates0,
            w0=w0,
            num_saves=self.num_saves,
            solver=self.solver,
            rtol=self.rtol,
            atol=self.atol,
            x_star=self.x_star,
            divergence_bound=self.divergence_bound,
            throw=False,
        )
        kwargs.update(overrides)
        return simulate(self.game, agents, **kwargs)


def tail_fluctuation(actions: ArrayLike, fraction: float = 0.1) -> float:
    """$\\max_i (\\max - \\min)$ of the actions over the last `fraction` of the saves.

    **Arguments:**

    - `actions`: shape `(T, ...)`, e.g. `Solution.actions`.
    - `fraction`: the share of the saves at the end to look at.

    **Returns:** the largest peak-to-peak swing of one action component, a float.
    """
    a = np.asarray(actions)
    if a.ndim < 1 or a.shape[0] < 2:
        raise ValueError(f"`actions` needs a leading time axis of length >= 2, got {a.shape}.")
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"`fraction` must lie in (0, 1], got {fraction}.")
    tail = a[-max(2, int(round(fraction * a.shape[0]))) :]
    tail = tail.reshape(tail.shape[0], -1)
    return float(np.max(tail.max(axis=0) - tail.min(axis=0)))


def _information(information: str) -> bool:
    """Checks `information` (and float64, which every scenario's tolerances need)."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "The paper's scenarios need float64 (their tolerances and the OSNR "
            "equilibrium are below float32's resolution); call "
            "`jax.config.update(\"jax_enable_x64\", True)` right after importing jax."
        )
    if information not in ("full", "partial"):
        raise ValueError(
            f"`information` must be 'full' or 'partial', got {information!r}."
        )
    return information == "partial"


def _tolist(x) -> Any:
    return np.asarray(x).tolist()


def _initial_observer(agents: Agents, top: np.ndarray) -> np.ndarray:
    """$\\xi(0) = -K v^{r-1}(0)$: every agent starts with a zero disturbance estimate."""
    return -np.einsum("nqm,nm->nq", np.asarray(agents.K), top)


def _device(x) -> Array:
    return check.to_device(x, jnp.result_type(float))


def sensor_cost(i, x, params):
    """The sensor-network cost $J_i(x) = x_i^T x_i + x_i^T r_i + \\sum_j \\|x_i -
    x_j\\|^2$, vectorised: `x` of shape `(N, 2)`, `params = {"references": r}` with
    `r` of shape `(N, 2)`. Use it as `Game(sensor_cost, num_agents=N, dim=2,
    params={"references": r})`: other references reuse the same compilation."""
    r = params["references"]
    return x[i] @ x[i] + x[i] @ r[i] + jnp.sum((x[i][None, :] - x) ** 2)


def sensor_network(
    order: int = 1,
    information: str = "full",
    *,
    references: ArrayLike = SENSOR_REFERENCES,
    disturbance: ArrayLike = (0.5, 0.0),
    b: float = 1.0,
    observer_poles: Sequence[float] = (-2.0, -2.0),
    graph: Optional[Graph] = None,
    x0: Optional[ArrayLike] = None,
    t1: Optional[float] = None,
    num_saves: int = 401,
    solver: Optional[diffrax.AbstractSolver] = None,
    rtol: float = 1e-8,
    atol: float = 1e-8,
) -> Scenario:
    """Five robots in the plane (paper Section VI-B), velocity- or force-actuated.

    Cost $J_i(x) = x_i^T x_i + x_i^T r_i + \\sum_j \\|x_i - x_j\\|^2$ with the paper's
    $r_i$; constant disturbance $d_i = (0.5, 0)$ ($S_i = 0$, $D_i = I_2$, $w_i(0) = d_i$).

    **Arguments:**

    - `order`: 1 (velocity-actuated robots) or 2 (force-actuated).
    - `information`: `"full"` or `"partial"` (consensus over `graph`).
    - `references`: the $r_i$, shape `(N, 2)`.
    - `disturbance`: the constant $d_i$, shared by all robots.
    - `b`: the prediction gain of order-2 robots (default 1).
    - `observer_poles`: $\\sigma(S_i - K_i D_i)$ (default $(-2, -2)$, so $K_i = 2 I$).
    - `graph`: the partial-information graph (default: the ring 1-2-3-4-5-1 with chords
      1-3 and 2-4, $\\lambda_2 = 2$; the paper's random graph is not given).
    - `x0`: initial positions (default $r_i / 2$); velocities, observers
      ($\\xi(0) = -K v^{r-1}(0)$, a zero disturbance estimate) and estimates
      ($1_N \\otimes x(0)$) follow from it.
    - `t1`: the horizon (default 10 for order 1 and 15 for order 2 in full
      information, whose slowest modes are $e^{-2t}$ and $e^{-t}$; 120 in partial
      information, whose slowest mode is $e^{-0.095 t}$ for the default graph).
    - `num_saves`, `solver` (default `Tsit5`), `rtol`, `atol`: the solve.

    **Returns:** a `Scenario` with schemes `disturbance_free`, `gradient_play`,
    `internal_model`.
    """
    partial = _information(information)
    r, d = _sensor_inputs(order, references, disturbance)
    n_agents = r.shape[0]
    game = Game(sensor_cost, num_agents=n_agents, dim=2, params={"references": r})
    graph = _scenario_graph(partial, graph, lambda: _sensor_default_graph(n_agents))
    x0 = check.finite_array("x0", r / 2 if x0 is None else x0)
    if x0.shape != (n_agents, 2):
        raise ValueError(f"`x0` must have shape ({n_agents}, 2), got {x0.shape}.")
    exo = constant(2)
    agents, K = _sensor_agents(order, b, observer_poles, exo)
    im = agents["internal_model"].broadcast(n_agents)
    # Order 2 starts at rest, so v^{r-1}(0) = 0; order 1's top state is x itself.
    top = x0 if order == 1 else np.zeros_like(x0)
    xi0 = _initial_observer(im, top)
    w0 = np.tile(d, (n_agents, 1))
    if t1 is None:
        t1 = 120.0 if partial else (10.0 if order == 1 else 15.0)
    x_star = nash_equilibrium(game, x0)
    kind = "velocity" if order == 1 else "force"
    params = {
        **_sensor_record(r, order, information, d, exo, w0, observer_poles, K, b, graph),
        **_start_and_solve_record(x0, xi0, partial, t1, num_saves, solver, rtol, atol),
    }
    return _scenario(
        f"sensor_{kind}_{information}", SCHEMES, game, agents, graph, x0, xi0, w0,
        x_star, partial, (t1, num_saves, solver, rtol, atol), 1e6, params,
    )


def _scenario(
    name, schemes, game, agents, graph, x0, xi0, w0, x_star, partial, solve,
    divergence_bound, params,
) -> Scenario:
    """The `Scenario` of both builders: initial states on the device (every agent's
    estimates start at `x0` in partial information), `solve` is `(t1, num_saves,
    solver, rtol, atol)` (`solver=None`: `diffrax.Tsit5()`)."""
    t1, num_saves, solver, rtol, atol = solve
    return Scenario(
        name=name,
        schemes=schemes,
        game=game,
        agents=agents,
        graph=graph,
        x0=_device(x0),
        xi0=_device(xi0),
        estimates0=_device(np.tile(x0[None], (len(x0), 1, 1))) if partial else None,
        w0=_device(w0),
        x_star=x_star,
        t1=float(t1),
        num_saves=int(num_saves),
        solver=diffrax.Tsit5() if solver is None else solver,
        rtol=float(rtol),
        atol=float(atol),
        divergence_bound=divergence_bound,
        params=params,
    )


def _sensor_inputs(order, references, disturbance) -> tuple[np.ndarray, np.ndarray]:
    """`(r, d)`: the sensor network's references `(N, 2)` and disturbance `(2,)`,
    checked with its `order`."""
    if isinstance(order, bool) or order not in (1, 2):
        raise ValueError(
            f"`order` must be 1 (velocity-actuated) or 2 (force-actuated), got {order}."
        )
    r = np.asarray(references, float)
    if r.ndim != 2 or r.shape[1] != 2:
        raise ValueError(f"`references` must have shape (N, 2), got {r.shape}.")
    d = np.asarray(disturbance, float)
    if d.shape != (2,):
        raise ValueError(f"`disturbance` must be a pair (d_x, d_y), got shape {d.shape}.")
    return r, d


def _sensor_default_graph(n_agents: int) -> Graph:
    """The ring 1-2-3-4-5-1 with chords 1-3 and 2-4 (`SENSOR_EDGES`)."""
    a = np.zeros((n_agents, n_agents))
    if n_agents != 5:
        raise ValueError(
            f"The default graph has 5 nodes but there are {n_agents} robots; pass "
            "`graph`."
        )
    for i, j in SENSOR_EDGES:
        a[i, j] = a[j, i] = 1.0
    return Graph(a)


def _scenario_graph(partial: bool, graph: Optional[Graph], default) -> Optional[Graph]:
    """The graph of a scenario: `default()` in partial information unless given, and
    none in full information (where passing one is an error)."""
    if partial and graph is None:
        graph = default()
    if not partial and graph is not None:
        raise ValueError("`graph` is for partial information; pass `information='partial'`.")
    return graph


def _sensor_agents(order: int, b: float, observer_poles, exo) -> tuple[dict, np.ndarray]:
    """`(agents, K)`: the robots' agents of every scheme, shared by all robots, and the
    internal model's observer gain."""
    extra = {"b": float(b)} if order == 2 else {}
    im = Agents(order=order, disturbance=exo, observer_poles=list(observer_poles), **extra)
    # The baseline reuses K (unused without internal model) instead of placing poles.
    K = np.asarray(im.K)[0]
    gp = Agents(order=order, disturbance=exo, K=K, internal_model=False, **extra)
    return {"disturbance_free": gp, "gradient_play": gp, "internal_model": im}, K


def _sensor_record(r, order, information, d, exo, w0, observer_poles, K, b, graph) -> dict:
    """The first entries of the sensor network's `params`: its cost, agents and graph."""
    return {
        "cost": "J_i(x) = x_i^T x_i + x_i^T r_i + sum_j ||x_i - x_j||^2",
        "num_agents": r.shape[0],
        "references": _tolist(r),
        "order": order,
        "information": information,
        "disturbance": _tolist(d),
        "S": _tolist(exo.S),
        "D": _tolist(exo.D),
        "w0": _tolist(w0),
        "observer_poles": [float(p) for p in observer_poles],
        "K": _tolist(K),
        "b": float(b) if order == 2 else None,
        "graph": None if graph is None else _tolist(graph.adjacency),
    }


def _start_and_solve_record(x0, xi0, partial, t1, num_saves, solver, rtol, atol) -> dict:
    """The last entries of a scenario's `params`: its initial state and its solve."""
    return {
        "x0": _tolist(x0),
        "xi0": _tolist(xi0),
        "estimates0": "1_N (x) x0" if partial else None,
        "t1": float(t1),
        "num_saves": int(num_saves),
        "solver": type(solver or diffrax.Tsit5()).__name__,
        "rtol": rtol,
        "atol": atol,
    }


def osnr_cost(i, x, params):
    """The OSNR cost $J_i(x) = a_i x_i + 1/(P^0 - \\sum_j x_j) - b_i \\ln(1 + c_i x_i /
    (n_i^0 + \\sum_{j \\neq i} \\Gamma_{ij} x_j))$, vectorised on `x` of shape `(N, 1)`,
    with `params` a dict of `a`, `b`, `c`, `n0` (shape `(N,)`), `Gamma` (`(N, N)`, zero
    diagonal) and `P0` (a scalar).

    Outside its domain ($\\sum_j x_j < P^0$ and a positive log argument) the cost and its
    gradient are NaN: `nejax.simulate` reports `"left_domain"` when the actions leave
    it, and a NaN gradient at an agent's estimates makes the solve fail. Other
    parameter values (a sweep over the prices $a_i$, say) reuse one compilation.
    """
    p = params
    x = x[:, 0]
    slack = p["P0"] - jnp.sum(x)
    arg = 1.0 + p["c"][i] * x[i] / (p["n0"][i] + p["Gamma"][i] @ x)
    inside = (slack > 0) & (arg > 0)
    # Safe `where`s keep the gradient finite inside the domain; the NaN factor makes
    # both the cost and its gradient NaN outside it (never a silent zero).
    value = p["a"][i] * x[i] + 1.0 / jnp.where(inside, slack, 1.0) - p["b"][i] * jnp.log(
        jnp.where(inside, arg, 1.0)
    )
    return value * jnp.where(inside, 1.0, jnp.nan)


def osnr_ratio(x: ArrayLike, n0: ArrayLike, Gamma: ArrayLike) -> Array:
    """$\\mathrm{OSNR}_i = x_i / (n_i^0 + \\sum_{j \\neq i} \\Gamma_{ij} x_j)$ (linear, not dB)
    for `x` of shape `(..., N)` or `(..., N, 1)`."""
    x = jnp.asarray(x)
    squeeze = x.shape[-1] == 1 and x.ndim >= 2
    if squeeze:
        x = x[..., 0]
    n0 = jnp.reshape(jnp.asarray(n0), (1,) * (x.ndim - 1) + (-1,))
    return x / (n0 + x @ jnp.asarray(Gamma).T)


def osnr(
    information: str = "full",
    *,
    num_channels: int = 10,
    P0: float = 2.5,
    a: Optional[ArrayLike] = None,
    b: Optional[ArrayLike] = None,
    c: Optional[ArrayLike] = None,
    n0: Optional[ArrayLike] = None,
    Gamma: Optional[ArrayLike] = None,
    modulation: Optional[ArrayLike] = None,
    omegas: Optional[ArrayLike] = None,
    observer_poles: Sequence[float] = (-30.0, -31.0, -32.0),
    graph: Optional[Graph] = None,
    graph_seed: int = OSNR_GRAPH_SEED,
    edge_probability: float = OSNR_EDGE_PROBABILITY,
    x0: Union[None, float, ArrayLike] = None,
    t1: Optional[float] = None,
    num_saves: Optional[int] = None,
    solver: Optional[diffrax.AbstractSolver] = None,
    rtol: float = 1e-6,
    atol: float = 1e-6,
) -> Scenario:
    """Ten channels on one optical link (paper Section VI-A), single integrators.

    Cost: see `osnr_cost`. Defaults are the set of the documentation page "The paper,
    in our words" (with the reasons), $i = 1..N$, powers in mW and
    time in units of 100 µs: $P^0 = 2.5$, $a_i = 0.5 + 0.05 i$, $b_i = 1 + 0.1 i$,
    $c_i = 1$, $n_i^0 = 0.05 + 0.005 i$, $\\Gamma_{ij} = 0.02 + 0.001 |i - j|$
    ($\\Gamma_{ii} = 0$). Pilot tones $d_i = P^0 [1 + m_i \\sin(\\omega_i t)]$ with
    $m_i = 0.1 i$, $\\omega_i = 2\\pi i$ ($f_i = 10 i$ kHz): exosystem
    $S_i = \\mathrm{blkdiag}(0, [[0, \\omega_i], [-\\omega_i, 0]])$, $D_i = [1, 1, 0]$,
    $w_i(0) = (P^0, 0, P^0 m_i)$.

    **Arguments:**

    - `information`: `"full"` or `"partial"`.
    - `num_channels`, `P0`, `a`, `b`, `c`, `n0`, `Gamma`, `modulation` ($m_i$),
      `omegas` ($\\omega_i$): override the defaults above.
    - `observer_poles`: $\\sigma(S_i - K_i D_i)$ (default $(-30, -31, -32)$: the
      disturbance estimate settles in about 0.2 time units, before the consensus
      transient drives the powers far).
    - `graph`: the partial-information graph (default
      `Graph.random(N, key=jax.random.PRNGKey(graph_seed), edge_probability=...)`,
      seed 30 and probability 0.35, $\\lambda_2 = 2.6136$ against the paper's 2.6158).
    - `x0`: the initial powers (default 0.2 mW per channel, total 2.0 < $P^0$); the
      initial estimates are $1_N \\otimes x(0)$ and $\\xi(0) = -K_i x_i(0)$ (a zero
      disturbance estimate).
    - `t1`: the horizon (default 10 = 1 ms in full, 100 = 10 ms in partial information,
      whose slowest mode is $e^{-0.128 t}$).
    - `num_saves`: default 200 per time unit in full and 100 in partial information,
      enough to resolve the fastest tone (period 0.1).
    - `solver` (default `Tsit5`: the tones, not stiffness, set the step; in
      `benchmarks/osnr_solver.py` `Kvaerno5` took as many or more steps, 12-20x the
      run time, and was less accurate at the same tolerance), `rtol`, `atol`.

    In partial information agents evaluate their costs at their estimates only; the
    real total power may exceed $P^0$ during gradient play's transient (the cost at
    the real powers is then undefined), so the action-domain stop of `nejax.simulate`
    is off there (`divergence_bound=None`); `nejax reproduce` reports the largest
    total power.

    **Returns:** a `Scenario` with schemes `gradient_play` and `internal_model`.
    """
    partial = _information(information)
    n = check.integer("num_channels", num_channels, minimum=2)
    a, b, c, n0, m, omegas, Gamma = _osnr_link(n, a, b, c, n0, modulation, omegas, Gamma)
    P0 = float(P0)
    x0 = _osnr_initial_powers(n, x0, P0)
    params = dict(a=a, b=b, c=c, n0=n0, Gamma=Gamma, P0=P0)
    game = Game(osnr_cost, num_agents=n, dim=1, params=params)
    x0 = x0[:, None]
    exos, agents = _osnr_agents(omegas, observer_poles)
    im = agents["internal_model"]
    xi0 = _initial_observer(im, x0)
    w0 = np.stack([[P0, 0.0, P0 * mi] for mi in m])
    graph = _scenario_graph(
        partial, graph, lambda: osnr_graph(n, seed=graph_seed, edge_probability=edge_probability)
    )
    t1, num_saves = _osnr_horizon(partial, t1, num_saves)
    x_star = nash_equilibrium(game, x0)
    params = {
        **_osnr_record(
            params, m, omegas, exos, w0, observer_poles, np.asarray(im.K)[:, :, 0],
            information, graph, graph_seed, edge_probability,
        ),
        **_start_and_solve_record(x0[:, 0], xi0, partial, t1, num_saves, solver, rtol, atol),
    }
    return _scenario(
        f"osnr_{information}", ("gradient_play", "internal_model"), game, agents, graph,
        x0, xi0, w0, x_star, partial, (t1, num_saves, solver, rtol, atol),
        None if partial else 1e6, params,
    )


def _osnr_record(
    link, m, omegas, exos, w0, observer_poles, K, information, graph, graph_seed,
    edge_probability,
) -> dict:
    """The first entries of the OSNR scenario's `params`: its cost and link (`link`,
    the game's parameters), disturbances, agents and graph."""
    return {
        "cost": "J_i(x) = a_i x_i + 1/(P0 - sum_j x_j) - b_i ln(1 + c_i x_i / (n0_i + sum_{j!=i} Gamma_ij x_j))",
        "time_unit": "100 us",
        "power_unit": "mW",
        "num_channels": len(link["a"]),
        "P0": link["P0"],
        "a": _tolist(link["a"]),
        "b": _tolist(link["b"]),
        "c": _tolist(link["c"]),
        "n0": _tolist(link["n0"]),
        "Gamma": _tolist(link["Gamma"]),
        "modulation": _tolist(m),
        "omegas": _tolist(omegas),
        "S": [_tolist(e.S) for e in exos],
        "D": [_tolist(e.D) for e in exos],
        "w0": _tolist(w0),
        "observer_poles": [float(p) for p in observer_poles],
        "K": _tolist(K),
        "information": information,
        "graph": None if graph is None else _tolist(graph.adjacency),
        "graph_seed": int(graph_seed) if graph is not None else None,
        "edge_probability": float(edge_probability) if graph is not None else None,
    }


def _osnr_link(n: int, a, b, c, n0, modulation, omegas, Gamma) -> tuple:
    """`(a, b, c, n0, m, omegas, Gamma)` of an `n`-channel link: the given values
    (numbers broadcast to all channels) or the defaults, checked for their shapes."""
    i1 = np.arange(1, n + 1, dtype=float)

    def vec(name, value, default):
        v = np.asarray(default if value is None else value, float)
        v = np.broadcast_to(v, (n,)) if v.ndim == 0 else v
        if v.shape != (n,):
            raise ValueError(f"`{name}` must have shape ({n},), got {v.shape}.")
        return np.array(v)

    a = vec("a", a, 0.5 + 0.05 * i1)
    b = vec("b", b, 1.0 + 0.1 * i1)
    c = vec("c", c, np.ones(n))
    n0 = vec("n0", n0, 0.05 + 0.005 * i1)
    m = vec("modulation", modulation, 0.1 * i1)
    omegas = vec("omegas", omegas, 2 * np.pi * i1)
    if Gamma is None:
        Gamma = 0.02 + 0.001 * np.abs(i1[:, None] - i1[None, :])
        np.fill_diagonal(Gamma, 0.0)
    Gamma = np.asarray(Gamma, float)
    if Gamma.shape != (n, n):
        raise ValueError(f"`Gamma` must have shape ({n}, {n}), got {Gamma.shape}.")
    return a, b, c, n0, m, omegas, Gamma


def _osnr_agents(omegas, observer_poles) -> tuple[list, dict]:
    """`(exosystems, agents)`: each channel's pilot tone at its `omegas` entry, and the
    agents of both schemes (gradient play reuses the internal model's gains)."""
    exos = [bias_and_tones([float(o)]) for o in omegas]
    im = Agents(order=1, disturbance=exos, observer_poles=[list(observer_poles)] * len(exos))
    gp = Agents(order=1, disturbance=exos, K=list(np.asarray(im.K)), internal_model=False)
    return exos, {"gradient_play": gp, "internal_model": im}


def _osnr_initial_powers(n: int, x0, P0: float) -> np.ndarray:
    """The initial powers `(n,)` (default 0.2 mW each), inside the cost's domain."""
    x0 = np.broadcast_to(np.asarray(0.2 if x0 is None else x0, float), (n,)).copy()
    if not (np.all(x0 > 0) and x0.sum() < P0):
        raise ValueError(
            f"`x0` must lie inside the cost's domain: positive powers with total "
            f"{x0.sum():.4g} < P0 = {P0}; lower the initial powers."
        )
    return x0


def _osnr_horizon(partial: bool, t1, num_saves) -> tuple:
    """`(t1, num_saves)`, defaulting to 10 (full) or 100 (partial information) time
    units, saved 200 or 100 times per unit."""
    if t1 is None:
        t1 = 100.0 if partial else 10.0
    if num_saves is None:
        num_saves = int(round((100 if partial else 200) * t1)) + 1
    return t1, num_saves


def osnr_graph(
    num_channels: int = 10,
    *,
    seed: int = OSNR_GRAPH_SEED,
    edge_probability: float = OSNR_EDGE_PROBABILITY,
) -> Graph:
    """The OSNR scenario's default communication graph,
    `Graph.random(num_channels, key=jax.random.PRNGKey(seed), edge_probability=...)`
    ($\\lambda_2 = 2.6136$ for the defaults; the paper's graph had 2.6158).

    The default graph is stored (`OSNR_GRAPH_EDGES`); others are drawn under one
    `jit` (op by op it compiles dozens of small kernels), then rebuilt from the
    concrete adjacency for its sparse edge list.
    """
    n, p = int(num_channels), float(edge_probability)
    if (n, int(seed), p) == (10, OSNR_GRAPH_SEED, OSNR_EDGE_PROBABILITY):
        a = np.zeros((n, n))
        for i, j in OSNR_GRAPH_EDGES:
            a[i, j] = a[j, i] = 1.0
        return Graph(a)
    key = jax.random.PRNGKey(int(seed))
    return Graph(np.asarray(_random_adjacency(key, n, p)))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _random_adjacency(key, n: int, p: float):
    return Graph.random(n, key=key, edge_probability=p).adjacency


def get(name: str, **overrides) -> Scenario:
    """The scenario called `name` (one of `NAMES`), with keyword `overrides` passed to
    `sensor_network` or `osnr`."""
    table = {
        "sensor_velocity_full": lambda **k: sensor_network(1, "full", **k),
        "sensor_velocity_partial": lambda **k: sensor_network(1, "partial", **k),
        "sensor_force_full": lambda **k: sensor_network(2, "full", **k),
        "sensor_force_partial": lambda **k: sensor_network(2, "partial", **k),
        "osnr_full": lambda **k: osnr("full", **k),
        "osnr_partial": lambda **k: osnr("partial", **k),
    }
    if name not in table:
        raise ValueError(f"Unknown scenario {name!r}; choose one of {', '.join(NAMES)}.")
    return table[name](**overrides)
