"""The problems of the work-precision benchmark (`benchmarks/work_precision.py`), as
nejax objects plus the flat arrays the hand-written baselines (`benchmarks/baselines.py`)
integrate.

Problems (issue 14):

- `sensor1`, `sensor2`: `nx.scenarios.get("sensor_velocity_partial")` /
  `"sensor_force_partial"`, internal-model agents, t1 = 40, error at t_acc = 2;
- `osnr_full`, `osnr_partial`: `"osnr_full"` / `"osnr_partial"`, t1 = 10, t_acc = 0.5;
- `random`: a non-quadratic game of 6 heterogeneous agents (orders 1, 2 and 3, action
  sizes 1 and 2, bias / sinusoid / bias-plus-tone exosystems, a random connected
  graph, quadratic costs plus log-cosh and log-sum-exp terms, strongly monotone),
  built once from `RANDOM_SEED`, t1 = 20, t_acc = 1.

In every problem $w(0)$ is drawn uniformly from the box that `nejax montecarlo` uses,
`nejax._cli.montecarlo_cli.disturbance_box(w0, 0.2)` around the nominal $w_0$.

The baselines' state is the closed loop of `docs/paper-notes.md` without padding: per
agent its chain $x_i, v_i^1, \\dots, v_i^{r_i-1}$ (each of size $n_i$), then per agent
$\\xi_i$ ($q_i$), then $w_i$ ($q_i$), then (partial information) per agent its
estimates of the *other* agents' blocks ($n - n_i$). `pack` maps a nejax `LoopState`
to that vector.
"""

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

import nejax as nx
from nejax._cli.montecarlo_cli import disturbance_box


SPREAD = 0.2  # `nejax montecarlo --spread` default
RANDOM_SEED = 20240614

# kind codes shared with baselines.py
GAME_SENSOR, GAME_OSNR, GAME_RANDOM = 0, 1, 2
DOMAIN_NONE, DOMAIN_OSNR = 0, 1


@dataclasses.dataclass
class Problem:
    """One benchmark problem: the nejax side and the baselines' arrays."""

    name: str
    title: str
    game: Any
    agents: Any  # nx.Agents (internal model), one entry per agent
    graph: Optional[Any]
    x0: Any
    xi0: Any
    v0: Optional[Any]
    estimates0: Optional[Any]
    w0: np.ndarray  # nominal exosystem state (N, q)
    x_star: np.ndarray  # profile shape
    t1: float
    t_acc: float
    divergence_bound: Optional[float]
    quadratic: bool
    # baselines
    params: tuple  # the `P` tuple of baselines.rhs
    state_size: int
    x_index: np.ndarray  # (n,) positions of the actions in the flat state
    domain: int
    info: dict  # JSON-ready description

    @property
    def loop(self):
        return nx.ClosedLoop(self.game, self.agents, self.graph)

    def template(self):
        """The initial `LoopState` with the nominal w(0)."""
        return self.loop.initial_state(
            self.x0, v0=self.v0, xi0=self.xi0, estimates0=self.estimates0, w0=self.w0
        )

    def W(self):
        return disturbance_box(self.w0, SPREAD)

    def sample_w(self, n: int, seed: int = 0) -> np.ndarray:
        """`n` draws of w(0), uniform in `W()`, shape (n, N, q); the same for every
        method (nejax gets them as an explicit array)."""
        box = self.W()
        lo, hi = np.asarray(box.low), np.asarray(box.high)
        u = np.random.default_rng(seed).uniform(size=(n,) + lo.shape)
        return lo[None] + (hi - lo)[None] * u

    def initial_states(self, w: np.ndarray) -> np.ndarray:
        """The baselines' flat initial states, one row per w(0), shape (n, d)."""
        y = pack(self, self.template())
        lay = layout(self)
        out = np.tile(y, (w.shape[0], 1))
        for i in range(self.game.num_agents):
            qi = lay["q"][i]
            out[:, lay["woff"][i] : lay["woff"][i] + qi] = w[:, i, :qi]
        return np.ascontiguousarray(out)

    def montecarlo_kwargs(self) -> dict:
        return dict(
            graphs=self.graph,
            x0=self.x0,
            v0=self.v0,
            xi0=self.xi0,
            estimates0=self.estimates0,
            x_star=self.x_star,
            divergence_bound=self.divergence_bound,
        )


# ----------------------------------------------------------------------------------
# Flat layout of the baselines' state.


def layout(problem_or_parts) -> dict:
    p = problem_or_parts
    game, partial = p.game, p.graph is not None
    N = game.num_agents
    agents = p.agents.broadcast(N)
    size = np.asarray(game.action_sizes, np.int64)
    off = np.asarray(game.offsets, np.int64)
    order = np.asarray(agents.orders, np.int64)
    q = np.asarray(agents.exosystem_sizes, np.int64)
    n = int(size.sum())
    zoff = np.concatenate([[0], np.cumsum(order * size)])[:-1].astype(np.int64)
    nz = int((order * size).sum())
    xoff = nz + np.concatenate([[0], np.cumsum(q)])[:-1].astype(np.int64)
    nq = int(q.sum())
    woff = xoff + nq
    eoff = nz + 2 * nq + np.concatenate([[0], np.cumsum(n - size)])[:-1].astype(np.int64)
    d = nz + 2 * nq + (int((n - size).sum()) if partial else 0)
    return dict(
        N=N, n=n, size=size, off=off, order=order, q=q, zoff=zoff, xoff=xoff,
        woff=woff, eoff=eoff, d=d, partial=partial,
    )


def pack(problem, state) -> np.ndarray:
    """A nejax `LoopState` (or its derivative) to the baselines' flat vector."""
    lay = layout(problem)
    y = np.zeros(lay["d"])
    actions = np.asarray(state.actions)
    derivs = np.asarray(state.derivatives)
    for i in range(lay["N"]):
        ni, r, zo = lay["size"][i], lay["order"][i], lay["zoff"][i]
        for k in range(r):
            block = actions[i, :ni] if k == 0 else derivs[i, k - 1, :ni]
            y[zo + k * ni : zo + (k + 1) * ni] = block
        qi = lay["q"][i]
        y[lay["xoff"][i] : lay["xoff"][i] + qi] = np.asarray(state.observer)[i, :qi]
        y[lay["woff"][i] : lay["woff"][i] + qi] = np.asarray(state.exosystem)[i, :qi]
        if lay["partial"]:
            est = np.asarray(state.estimates)[i]
            o = lay["off"][i]
            others = np.concatenate([est[:o], est[o + ni :]])
            y[lay["eoff"][i] : lay["eoff"][i] + lay["n"] - ni] = others
    return y


def dropped(problem, state) -> float:
    """The largest |entry| of a nejax `LoopState` that `pack` leaves out (padding,
    unused own-estimate blocks): zero for a vector field."""
    lay = layout(problem)
    big = 0.0
    actions = np.asarray(state.actions)
    derivs = np.asarray(state.derivatives)
    for i in range(lay["N"]):
        ni, r, qi = lay["size"][i], lay["order"][i], lay["q"][i]
        big = max(big, np.abs(actions[i, ni:]).max(initial=0.0))
        for k in range(derivs.shape[1]):
            lim = ni if k + 1 < r else 0
            big = max(big, np.abs(derivs[i, k, lim:]).max(initial=0.0))
        big = max(big, np.abs(np.asarray(state.observer)[i, qi:]).max(initial=0.0))
        big = max(big, np.abs(np.asarray(state.exosystem)[i, qi:]).max(initial=0.0))
        if lay["partial"]:
            o = lay["off"][i]
            big = max(big, np.abs(np.asarray(state.estimates)[i, o : o + ni]).max())
    return float(big)


def unpack_to_template(problem, y: np.ndarray, template):
    """The inverse of `pack` onto the structure of `template` (dropped entries taken
    from it); used to evaluate nejax's vector field at a random flat state."""
    lay = layout(problem)
    actions = np.array(template.actions)
    derivs = np.array(template.derivatives)
    observer = np.array(template.observer)
    exo = np.array(template.exosystem)
    est = None if template.estimates is None else np.array(template.estimates)
    for i in range(lay["N"]):
        ni, r, zo = lay["size"][i], lay["order"][i], lay["zoff"][i]
        for k in range(r):
            block = y[zo + k * ni : zo + (k + 1) * ni]
            if k == 0:
                actions[i, :ni] = block
            else:
                derivs[i, k - 1, :ni] = block
        qi = lay["q"][i]
        observer[i, :qi] = y[lay["xoff"][i] : lay["xoff"][i] + qi]
        exo[i, :qi] = y[lay["woff"][i] : lay["woff"][i] + qi]
        if est is not None:
            o = lay["off"][i]
            others = y[lay["eoff"][i] : lay["eoff"][i] + lay["n"] - ni]
            est[i, :o] = others[:o]
            est[i, o + ni :] = others[o:]
    return nx.LoopState(
        actions=jnp.asarray(actions),
        derivatives=jnp.asarray(derivs),
        observer=jnp.asarray(observer),
        estimates=None if est is None else jnp.asarray(est),
        exosystem=jnp.asarray(exo),
    )


def loop_params(game, agents, graph, kind: int, game_arrays: tuple, partial_override=None):
    """The `P` tuple of `baselines.rhs`: structure, loop matrices, graph and game."""
    parts = dataclasses.make_dataclass("Parts", ["game", "agents", "graph"])(
        game, agents, graph
    )
    lay = layout(parts)
    N, n = lay["N"], lay["n"]
    ag = agents.broadcast(N)
    if not ag.internal_model:
        raise ValueError("the baselines implement internal-model agents only")
    rmax = int(lay["order"].max())
    coef = np.zeros((N, rmax))
    coef[:, 0] = 1.0
    c = np.asarray(ag.coefficients)
    for i in range(N):
        coef[i, 1 : lay["order"][i]] = c[i, : lay["order"][i] - 1]
    qmax = max(1, int(lay["q"].max()))
    mmax = int(lay["size"].max())
    S = np.zeros((N, qmax, qmax))
    D = np.zeros((N, mmax, qmax))
    K = np.zeros((N, qmax, mmax))
    for i in range(N):
        qi, ni = lay["q"][i], lay["size"][i]
        S[i, :qi, :qi] = np.asarray(ag.S)[i, :qi, :qi]
        D[i, :ni, :qi] = np.asarray(ag.D)[i, :ni, :qi]
        K[i, :qi, :ni] = np.asarray(ag.K)[i, :qi, :ni]
    partial = lay["partial"]
    if partial:
        A = np.asarray(graph.adjacency, float)
        ptr, idx, wts = [0], [], []
        for i in range(N):
            nb = np.nonzero(A[i])[0]
            idx += list(nb)
            wts += list(A[i, nb])
            ptr.append(len(idx))
        deg = A.sum(axis=1)
    else:
        ptr, idx, wts, deg = [0] * (N + 1), [0], [0.0], np.zeros(N)
    meta = np.array([N, n, int(partial), kind, lay["d"]], np.int64)
    ints = np.stack(
        [lay[k] for k in ("size", "off", "order", "zoff", "q", "xoff", "woff", "eoff")]
    ).astype(np.int64)
    arrays = tuple(np.ascontiguousarray(np.asarray(a, float)) for a in game_arrays)
    while len(arrays) < 4:
        arrays += (np.zeros((1, 1)),)
    return (
        meta,
        np.ascontiguousarray(ints),
        np.ascontiguousarray(coef),
        np.ascontiguousarray(S),
        np.ascontiguousarray(D),
        np.ascontiguousarray(K),
        np.asarray(ptr, np.int64),
        np.asarray(idx, np.int64),
        np.asarray(wts, float),
        np.asarray(deg, float),
    ) + arrays, lay


def _x_index(lay) -> np.ndarray:
    idx = []
    for i in range(lay["N"]):
        idx += list(lay["zoff"][i] + np.arange(lay["size"][i]))
    return np.asarray(idx, np.int64)


# ----------------------------------------------------------------------------------
# The scenarios.


def _from_scenario(name, scenario_name, title, t1, t_acc, kind, game_arrays, domain):
    sc = nx.scenarios.get(scenario_name)
    agents = sc.agents["internal_model"]
    agents_b = agents.broadcast(sc.game.num_agents)
    params, lay = loop_params(sc.game, agents_b, sc.graph, kind, game_arrays)
    info = {
        "scenario": scenario_name,
        "num_agents": sc.game.num_agents,
        "orders": list(agents_b.orders),
        "action_sizes": list(sc.game.action_sizes),
        "exosystem_sizes": list(agents_b.exosystem_sizes),
        "partial_information": sc.graph is not None,
        "state_size_baseline": lay["d"],
        "W": f"disturbance_box(w0, {SPREAD})",
        "divergence_bound": sc.divergence_bound,
    }
    return Problem(
        name=name,
        title=title,
        game=sc.game,
        agents=agents,
        graph=sc.graph,
        x0=sc.x0,
        xi0=sc.xi0,
        v0=None,
        estimates0=sc.estimates0,
        w0=np.asarray(sc.w0),
        x_star=np.asarray(sc.x_star),
        t1=t1,
        t_acc=t_acc,
        divergence_bound=sc.divergence_bound,
        quadratic=kind == GAME_SENSOR,
        params=params,
        state_size=lay["d"],
        x_index=_x_index(lay),
        domain=domain,
        info=info,
    )


def sensor(order: int) -> Problem:
    kind = "velocity" if order == 1 else "force"
    scenario = f"sensor_{kind}_partial"
    r = np.asarray(nx.scenarios.get(scenario).params["references"], float)
    return _from_scenario(
        f"sensor{order}",
        f"sensor_{kind}_partial",
        f"sensor network, order {order}, partial information",
        40.0,
        2.0,
        GAME_SENSOR,
        (r,),
        DOMAIN_NONE,
    )


def osnr(information: str) -> Problem:
    sc_params = nx.scenarios.get(f"osnr_{information}").params
    p = {k: np.asarray(sc_params[k], float) for k in ("a", "b", "c", "n0", "Gamma")}
    if np.any(np.diag(p["Gamma"]) != 0):
        raise ValueError("the OSNR baseline assumes Gamma_ii = 0")
    vec = np.stack([p["a"], p["b"], p["c"], p["n0"]])
    P0 = np.array([[float(sc_params["P0"])]])
    return _from_scenario(
        f"osnr_{information}",
        f"osnr_{information}",
        f"OSNR, {information} information",
        10.0,
        0.5,
        GAME_OSNR,
        (vec, p["Gamma"], P0),
        DOMAIN_OSNR if information == "full" else DOMAIN_NONE,
    )


# ----------------------------------------------------------------------------------
# The non-quadratic random game.

RANDOM_ORDERS = (1, 2, 3, 2, 1, 2)
RANDOM_SIZES = (1, 2, 1, 2, 2, 1)
RANDOM_EXOSYSTEMS = ("bias", "sinusoid", "bias_tone", "sinusoid", "bias", "bias_tone")


def random_game_data(seed: int = RANDOM_SEED) -> dict:
    """Every number of the random game, drawn once from `seed` (numpy).

    $J_i(x) = \\tfrac12 x_i^T Q_i x_i + x_i^T \\sum_{j \\ne i} B_{ij} x_j + q_i^T x_i
    + \\alpha_i \\sum_k \\log\\cosh(x_{ik} - s_{ik})
    + \\beta_i \\log(1 + \\sum_k e^{x_{ik} + c_i^T x})$
    ($c_i$ zero on agent $i$'s block), so
    $F_i(x) = (M x)_i + q_i + \\alpha_i \\tanh(x_i - s_i) + \\beta_i\\,\\mathrm{softmax}_i$
    with $M$ the block matrix of the $Q_i$ and $B_{ij}$.
    """
    rng = np.random.default_rng(seed)
    sizes = np.asarray(RANDOM_SIZES)
    N, n = len(sizes), int(sizes.sum())
    off = np.concatenate([[0], np.cumsum(sizes)])[:-1]
    M = 0.35 * rng.standard_normal((n, n)) / np.sqrt(n)
    for i in range(N):
        o, s = off[i], sizes[i]
        A = rng.standard_normal((s, s)) * 0.3
        M[o : o + s, o : o + s] = (1.5 + rng.uniform(0, 1)) * np.eye(s) + A @ A.T
    qvec = rng.uniform(-1.0, 1.0, n)
    svec = rng.uniform(-0.5, 0.5, n)
    alpha = rng.uniform(0.5, 1.0, N)
    beta = rng.uniform(0.5, 1.0, N)
    C = 0.3 * rng.standard_normal((N, n)) / np.sqrt(n)
    for i in range(N):
        C[i, off[i] : off[i] + sizes[i]] = 0.0
    # A random connected graph: a random spanning tree plus edges w.p. 0.3.
    perm = rng.permutation(N)
    A = np.zeros((N, N))
    for k in range(1, N):
        parent = perm[rng.integers(0, k)]
        A[perm[k], parent] = A[parent, perm[k]] = 1.0
    extra = np.triu(rng.uniform(size=(N, N)) < 0.3, 1)
    A = np.maximum(A, (extra | extra.T).astype(float))
    np.fill_diagonal(A, 0.0)
    omegas = rng.uniform(0.5, 2.0, N)
    x0 = rng.uniform(-1.0, 1.0, n)
    return dict(
        sizes=sizes, off=off, M=M, q=qvec, s=svec, alpha=alpha, beta=beta, C=C,
        adjacency=A, omegas=omegas, x0=x0, seed=seed,
    )


def _random_costs(data):
    sizes, off = data["sizes"], data["off"]
    M, qv, sv, C = (jnp.asarray(data[k]) for k in ("M", "q", "s", "C"))
    costs = []
    for i in range(len(sizes)):
        o, s = int(off[i]), int(sizes[i])
        al, be = float(data["alpha"][i]), float(data["beta"][i])
        Qi = M[o : o + s, o : o + s]
        Bi = M[o : o + s, :].at[:, o : o + s].set(0.0)

        def J(x, o=o, s=s, al=al, be=be, Qi=Qi, Bi=Bi, i=i):
            xi = x[o : o + s]
            y = C[i] @ x
            z = jnp.concatenate([jnp.zeros(1, x.dtype), xi + y])
            lc = jnp.sum(jnp.logaddexp(xi - sv[o : o + s], -(xi - sv[o : o + s])))
            return (
                0.5 * xi @ Qi @ xi + xi @ (Bi @ x) + qv[o : o + s] @ xi + al * lc
                + be * jax.nn.logsumexp(z)
            )

        costs.append(J)
    return costs


def random_game(seed: int = RANDOM_SEED, *, sample_monotonicity: bool = True) -> Problem:
    data = random_game_data(seed)
    sizes = data["sizes"]
    game = nx.Game(_random_costs(data), action_sizes=list(map(int, sizes)))
    exos, poles = [], []
    for i, kind in enumerate(RANDOM_EXOSYSTEMS):
        ni, om = int(sizes[i]), float(data["omegas"][i])
        if kind == "bias":
            exo = nx.disturbance.constant(ni)
        elif kind == "sinusoid":
            exo = nx.disturbance.sinusoid(om, ni)
        else:
            exo = nx.disturbance.bias_and_tones([om], ni)
        exos.append(exo)
        poles.append([-1.5 - 0.25 * k for k in range(exo.state_size)])
    agents = nx.Agents(
        order=list(RANDOM_ORDERS), disturbance=exos, observer_poles=poles
    )
    graph = nx.Graph(data["adjacency"])
    N = len(sizes)
    x0 = jnp.asarray(data["x0"])
    loop = nx.ClosedLoop(game, agents, graph)
    # xi(0) = -K v^{r-1}(0): a zero disturbance estimate (v(0) = 0, so only order-1
    # agents, whose top state is x itself, get a non-zero xi(0)).
    state = loop.initial_state(x0)
    xi0 = loop.observer_error(state)  # with w = 0 and xi = 0 this is -K v^{r-1}(0)
    estimates0 = jnp.tile(x0[None], (N, 1))
    # Nominal w(0): unit-ish amplitudes, drawn from the same seed.
    rng = np.random.default_rng(seed + 1)
    qmax = loop.agents.exosystem_size
    w0 = np.zeros((N, qmax))
    for i, exo in enumerate(exos):
        w0[i, : exo.state_size] = rng.uniform(0.3, 1.0, exo.state_size) * rng.choice(
            [-1.0, 1.0], exo.state_size
        )
    x_star = random_game_equilibrium(data)
    vec = np.stack([data["q"], data["s"]])
    ab = np.stack([data["alpha"], data["beta"]])
    params, lay = loop_params(game, agents, graph, GAME_RANDOM, (data["M"], data["C"], vec, ab))
    info = {
        "seed": seed,
        "num_agents": N,
        "orders": list(RANDOM_ORDERS),
        "action_sizes": list(map(int, sizes)),
        "exosystems": list(RANDOM_EXOSYSTEMS),
        "omegas": data["omegas"].tolist(),
        "exosystem_sizes": [e.state_size for e in exos],
        "graph_edges": int(np.count_nonzero(np.triu(data["adjacency"]))),
        "lambda2": float(nx.algebraic_connectivity(graph)),
        "partial_information": True,
        "state_size_baseline": lay["d"],
        "W": f"disturbance_box(w0, {SPREAD})",
        "cost": "J_i = x_i'Q_i x_i/2 + x_i' sum_j B_ij x_j + q_i'x_i + alpha_i sum_k logcosh(x_ik - s_ik) + beta_i log(1 + sum_k exp(x_ik + c_i'x))",
        "divergence_bound": 1e6,
    }
    if sample_monotonicity:
        info.update(monotonicity(game, x_star))
        info["nejax_residual_at_x_star"] = float(
            np.max(np.abs(np.asarray(nx.pseudo_gradient(game, jnp.asarray(x_star)))))
        )
    return Problem(
        name="random",
        title="random non-quadratic game, 6 heterogeneous agents, partial information",
        game=game,
        agents=agents,
        graph=graph,
        x0=x0,
        xi0=xi0,
        v0=None,
        estimates0=estimates0,
        w0=w0,
        x_star=x_star,
        t1=20.0,
        t_acc=1.0,
        divergence_bound=1e6,
        quadratic=False,
        params=params,
        state_size=lay["d"],
        x_index=_x_index(lay),
        domain=DOMAIN_NONE,
        info=info,
    )


def random_game_pseudo_gradient(data, x: np.ndarray) -> np.ndarray:
    """$F(x)$ of the random game in numpy (the formula of `random_game_data`)."""
    F = data["M"] @ x + data["q"]
    for i, (o, s) in enumerate(zip(data["off"], data["sizes"])):
        xi = x[o : o + s]
        z = np.concatenate([[0.0], xi + data["C"][i] @ x])
        p = np.exp(z - z.max())
        F[o : o + s] += data["alpha"][i] * np.tanh(xi - data["s"][o : o + s])
        F[o : o + s] += data["beta"][i] * (p / p.sum())[1:]
    return F


def random_game_equilibrium(data) -> np.ndarray:
    """$x^*$ with $F(x^*) = 0$ by `scipy.optimize.root` on the numpy pseudo-gradient
    (F is strongly monotone, so the root is unique; nejax's Newton solve gives the
    same point but costs seconds of compilation)."""
    import scipy.optimize

    sol = scipy.optimize.root(
        lambda x: random_game_pseudo_gradient(data, x), np.zeros(int(np.sum(data["sizes"]))),
        method="hybr", tol=1e-15,
    )
    res = np.max(np.abs(random_game_pseudo_gradient(data, sol.x)))
    if not res < 1e-12:
        raise RuntimeError(f"random game: no Nash equilibrium found (residual {res:.1e})")
    return sol.x


def monotonicity(game, x_star, num: int = 256, scale: float = 5.0) -> dict:
    """The smallest eigenvalue of the symmetric part of the Jacobian of F over `num`
    random profiles around x* (a sampled strong-monotonicity constant)."""
    key = jax.random.PRNGKey(7)
    pts = jnp.asarray(x_star)[None] + scale * jax.random.normal(key, (num,) + x_star.shape)
    jac = jax.vmap(jax.jacfwd(lambda x: nx.pseudo_gradient(game, x)))(pts)
    sym = 0.5 * (jac + jnp.swapaxes(jac, 1, 2))
    mu = float(jnp.min(jnp.linalg.eigvalsh(sym)[:, 0]))
    return {"sampled_mu": mu, "sampled_mu_points": num, "sampled_mu_scale": scale}


PROBLEMS = ("sensor1", "sensor2", "osnr_full", "osnr_partial", "random")


def get(name: str) -> Problem:
    if name == "sensor1":
        return sensor(1)
    if name == "sensor2":
        return sensor(2)
    if name == "osnr_full":
        return osnr("full")
    if name == "osnr_partial":
        return osnr("partial")
    if name == "random":
        return random_game()
    raise ValueError(f"unknown problem {name!r}; choose from {PROBLEMS}")


# ----------------------------------------------------------------------------------
# The baselines' right-hand side against nejax's.


def random_flat_states(problem, num: int, seed: int = 0) -> np.ndarray:
    """`num` random flat states around the nominal initial state (inside the OSNR
    cost's domain: actions and estimates perturbed by 10 % of their size)."""
    rng = np.random.default_rng(seed)
    lay = layout(problem)
    base = pack(problem, problem.template())
    ys = np.tile(base, (num, 1))
    scale_x = 0.1 * max(1e-3, np.abs(np.asarray(problem.x0)).max())
    osnr = problem.domain == DOMAIN_OSNR or problem.params[0][3] == GAME_OSNR
    for i in range(lay["N"]):
        ni, r, zo = lay["size"][i], lay["order"][i], lay["zoff"][i]
        sx = scale_x if osnr else 1.0
        ys[:, zo : zo + ni] += sx * rng.standard_normal((num, ni))
        ys[:, zo + ni : zo + r * ni] = 0.5 * rng.standard_normal((num, (r - 1) * ni))
        q = lay["q"][i]
        ys[:, lay["xoff"][i] : lay["xoff"][i] + q] += rng.standard_normal((num, q))
        ys[:, lay["woff"][i] : lay["woff"][i] + q] += rng.standard_normal((num, q))
        if lay["partial"]:
            e0, m = lay["eoff"][i], lay["n"] - ni
            ys[:, e0 : e0 + m] += sx * rng.standard_normal((num, m))
    return ys


def check_rhs(problem, num: int = 8, seed: int = 0, *, compiled: bool = True) -> dict:
    """The generated baseline `rhs` (`baselines.load(problem).rhs`) against
    `nx.ClosedLoop(...).vector_field` at `num` random states: the largest relative
    difference max|f_b - f_nx| / max|f_nx| (and the largest entry of nejax's vector
    field that the flat layout drops, which must be zero). `compiled=False` runs the
    generated source in Python (the code numba compiles, without its compile time)."""
    import baselines

    loop = problem.loop
    template = problem.template()
    field = jax.jit(lambda y: loop.vector_field(0.0, y))
    rhs = baselines.load(problem).rhs
    if not compiled:  # the generated source run by Python: no numba compilation
        rhs = rhs.py_func
    worst, worst_abs, worst_dropped = 0.0, 0.0, 0.0
    for y in random_flat_states(problem, num, seed):
        state = unpack_to_template(problem, y, template)
        want = field(state)
        w = pack(problem, want)
        got = np.empty_like(y)
        rhs(y, got)
        diff = float(np.max(np.abs(got - w)))
        worst = max(worst, diff / float(np.max(np.abs(w))))
        worst_abs = max(worst_abs, diff)
        worst_dropped = max(worst_dropped, dropped(problem, want))
    return {
        "states": num,
        "max_relative_difference": worst,
        "max_abs_difference": worst_abs,
        "max_dropped_entry": worst_dropped,
    }
