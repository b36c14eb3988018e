"""`ClosedLoop.vector_field` against the paper's closed loops written out literally.

Each reference below is one of the paper's equations (labels in the names) or the
general law of docs/paper-notes.md, per agent, with selection matrices R_i, S_i built
as explicit matrices and the neighbour sums as Python loops.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nejax as nx
from nejax.disturbance import bias_and_tones, constant, sinusoid


N, DIM = 4, 2


def _vectorised_cost():
    """A non-quadratic game: quadratic coupling plus a quartic and a log-sum-exp term."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(N, DIM, DIM))
    a = jnp.asarray(a @ np.swapaxes(a, 1, 2) + 2 * np.eye(DIM))
    b = jnp.asarray(0.4 * rng.normal(size=(N, DIM, N * DIM)))
    h = jnp.asarray(rng.normal(size=(N, DIM)))

    def cost(i, x):
        xi = x[i]
        quad = 0.5 * xi @ a[i] @ xi + xi @ (b[i] @ x.reshape(-1)) + h[i] @ xi
        return quad + 0.1 * jnp.sum(xi**4) + 0.5 * jax.nn.logsumexp(
            xi + 0.3 * jnp.sum(x, axis=0)
        )

    return cost


COST = _vectorised_cost()
GAME = nx.Game(COST, num_agents=N, dim=DIM)


def _list_costs():
    """Agents of action sizes 1, 2, 1 on the flat profile (n = 4)."""
    rng = np.random.default_rng(1)
    m = rng.normal(size=(4, 4))
    m = jnp.asarray(m @ m.T + 3 * np.eye(4))
    h = jnp.asarray(rng.normal(size=4))

    def j0(x):
        return 0.5 * m[0, 0] * x[0] ** 2 + x[0] * (m[0, 1:] @ x[1:]) + h[0] * x[0] + 0.2 * x[0] ** 4

    def j1(x):
        own = x[1:3]
        return (
            0.5 * own @ m[1:3, 1:3] @ own
            + own @ (m[1:3, [0, 3]] @ x[jnp.array([0, 3])])
            + h[1:3] @ own
            + jnp.log(jnp.sum(jnp.exp(own - 0.5 * x[0])))
        )

    def j2(x):
        return 0.5 * m[3, 3] * x[3] ** 2 + x[3] * (m[3, :3] @ x[:3]) + h[3] * x[3] + jnp.cosh(0.5 * x[3])

    return [j0, j1, j2]


LIST_COSTS = _list_costs()
LIST_GAME = nx.Game(LIST_COSTS, action_sizes=[1, 2, 1])


def _weighted_graph(n, seed):
    rng = np.random.default_rng(seed)
    a = np.zeros((n, n))
    for i in range(n - 1):
        a[i, i + 1] = rng.uniform(0.5, 2.0)
    a[0, n - 1] = rng.uniform(0.5, 2.0) if n > 2 else a[0, 1]
    a = a + a.T
    return nx.Graph(a)


GRAPH = _weighted_graph(N, 2)
GRAPH3 = _weighted_graph(3, 3)

def _vector_field(loop, state):
    # Eager: every configuration here is evaluated once, and eager ops are cached
    # across configurations, where a jit would compile each one.
    return loop.vector_field(0.0, state, None)


_GRADIENTS = {}


def _all_gradients(flat_costs):
    """One jitted function per game: row i is the full gradient of J_i at points[i]."""
    key = tuple(flat_costs)
    if key not in _GRADIENTS:
        _GRADIENTS[key] = jax.jit(
            lambda points: [jax.grad(f)(p) for f, p in zip(flat_costs, points)]
        )
    return _GRADIENTS[key]


# ---------------------------------------------------------------------------------
# The literal references.


class Ctx:
    """Selection matrices, gradients and per-agent parameters, all as numpy."""

    def __init__(self, game, loop, flat_costs):
        self.N = game.num_agents
        self.sizes = list(game.action_sizes)
        self.offsets = [int(sum(self.sizes[:i])) for i in range(self.N)]
        self.n = sum(self.sizes)
        self.R, self.S_sel = [], []
        for i in range(self.N):
            o, s = self.offsets[i], self.sizes[i]
            eye = np.eye(self.n)
            self.R.append(eye[o : o + s])  # R_i = [0 I 0]
            self.S_sel.append(np.concatenate([eye[:o], eye[o + s :]]))  # S_i
            np.testing.assert_array_equal(
                self.R[i].T @ self.R[i] + self.S_sel[i].T @ self.S_sel[i], eye
            )
        self.a = None if loop.graph is None else np.asarray(loop.graph.adjacency)
        agents = loop.agents
        q = agents.exosystem_sizes
        S, D, K = (np.asarray(a) for a in (agents.S, agents.D, agents.K))
        self.Sx = [S[i, : q[i], : q[i]] for i in range(self.N)]
        self.Dx = [D[i, : self.sizes[i], : q[i]] for i in range(self.N)]
        self.K = [K[i, : q[i], : self.sizes[i]] for i in range(self.N)]
        self._grads = _all_gradients(flat_costs)

    def grad(self, i, point):
        """nabla_i J_i at the full profile `point`: R_i times the full gradient."""
        points = [jnp.asarray(point, float)] * self.N
        return self.R[i] @ np.asarray(self._grads(points)[i])

    def laplacian_sum(self, i, profiles):
        """sum_{j in N_i} a_ij (profiles[i] - profiles[j])."""
        out = np.zeros(self.n)
        for j in range(self.N):
            if j != i and self.a[i, j] != 0:
                out += self.a[i, j] * (profiles[i] - profiles[j])
        return out

    def estimates_with_own(self, i, own, est):
        """x^i = R_i^T x_i + S_i^T x^i_{-i}."""
        return self.R[i].T @ own + self.S_sel[i].T @ (self.S_sel[i] @ est[i])


def _vectorised_flat_costs(game):
    return [
        (lambda flat, i=i: game.costs(i, flat.reshape(game.profile_shape)))
        for i in range(game.num_agents)
    ]


GAME_FLAT_COSTS = _vectorised_flat_costs(GAME)


def _flat_costs(game):
    if game is GAME:
        return GAME_FLAT_COSTS
    return list(game.costs)


def grad_dyn(c, st):
    """GradDyn: x_i' = -nabla_i J_i(x_i, x_{-i}) (+ d_i)."""
    x = np.concatenate(st["x"])
    xd = [-c.grad(i, x) + c.Dx[i] @ st["w"][i] for i in range(c.N)]
    return dict(x=xd, v=[[] for _ in range(c.N)], xi=[np.zeros_like(z) for z in st["xi"]])


def grad_dyn_partial(c, st):
    """GradDynPartialInfo, plus d_i."""
    prof = [c.estimates_with_own(i, st["x"][i], st["est"]) for i in range(c.N)]
    xd, ed = [], []
    for i in range(c.N):
        lap = c.laplacian_sum(i, prof)
        ed.append(c.S_sel[i].T @ (-c.S_sel[i] @ lap))
        xd.append(-c.grad(i, prof[i]) - c.R[i] @ lap + c.Dx[i] @ st["w"][i])
    return dict(
        x=xd, v=[[] for _ in range(c.N)], xi=[np.zeros_like(z) for z in st["xi"]], est=ed
    )


def agent_full_info(c, st):
    """AgentFullInfo."""
    x = np.concatenate(st["x"])
    xd, xid = [], []
    for i in range(c.N):
        g = c.grad(i, x)
        zeta = c.K[i] @ st["x"][i] + st["xi"][i]
        xd.append(-g - c.Dx[i] @ zeta + c.Dx[i] @ st["w"][i])
        xid.append(c.Sx[i] @ zeta + c.K[i] @ g)
    return dict(x=xd, v=[[] for _ in range(c.N)], xi=xid)


def agent_partial_info(c, st):
    """AgentPartialInfo."""
    prof = [c.estimates_with_own(i, st["x"][i], st["est"]) for i in range(c.N)]
    xd, xid, ed = [], [], []
    for i in range(c.N):
        lap = c.laplacian_sum(i, prof)
        g = c.grad(i, prof[i])
        zeta = c.K[i] @ st["x"][i] + st["xi"][i]
        xd.append(-g - c.R[i] @ lap - c.Dx[i] @ zeta + c.Dx[i] @ st["w"][i])
        ed.append(c.S_sel[i].T @ (-c.S_sel[i] @ lap))
        xid.append(c.Sx[i] @ zeta + c.K[i] @ g + c.K[i] @ c.R[i] @ lap)
    return dict(x=xd, v=[[] for _ in range(c.N)], xi=xid, est=ed)


def double_int_full(c, st, b):
    """doubleIntDynDist (with its typo xi -> xi_i fixed)."""
    v = [st["v"][i][0] for i in range(c.N)]
    pred = np.concatenate([st["x"][i] + b[i] * v[i] for i in range(c.N)])
    xd, vd, xid = [], [], []
    for i in range(c.N):
        g = c.grad(i, pred)
        zeta = c.K[i] @ v[i] + st["xi"][i]
        xd.append(v[i])
        vd.append([-g - v[i] / b[i] - c.Dx[i] @ zeta + c.Dx[i] @ st["w"][i]])
        xid.append(c.Sx[i] @ zeta + c.K[i] @ (g + v[i] / b[i]))
    return dict(x=xd, v=vd, xi=xid)


def double_int_partial(c, st, b):
    """doubleIntDynDistPart: estimates gamma^i of the predictions x_j + b_j v_j."""
    v = [st["v"][i][0] for i in range(c.N)]
    prof = [
        c.estimates_with_own(i, st["x"][i] + b[i] * v[i], st["est"]) for i in range(c.N)
    ]
    xd, vd, xid, ed = [], [], [], []
    for i in range(c.N):
        lap = c.laplacian_sum(i, prof)
        g = c.grad(i, prof[i])
        zeta = c.K[i] @ v[i] + st["xi"][i]
        ed.append(c.S_sel[i].T @ (-c.S_sel[i] @ lap))
        xd.append(v[i])
        vd.append(
            [-g - v[i] / b[i] - c.R[i] @ lap - c.Dx[i] @ zeta + c.Dx[i] @ st["w"][i]]
        )
        xid.append(c.Sx[i] @ zeta + c.K[i] @ g + c.K[i] @ (v[i] / b[i] + c.R[i] @ lap))
    return dict(x=xd, v=vd, xi=xid, est=ed)


def multi_int(c, st, r, cvec):
    """multiIntDyn: A_i, B_i, C_i, gamma_i = x_i + [c^T (x) I, I] v_i, c_{r-1} = 1.

    `cvec` is (c_1, ..., c_{r-2}).
    """
    xd, vd, xid, ed = [], [], [], []
    pred, vstack, mats = [], [], []
    for i in range(c.N):
        ni = c.sizes[i]
        eye = np.eye(ni)
        A = np.zeros((ni * (r - 1), ni * (r - 1)))
        A[: ni * (r - 2), ni:] = np.eye(ni * (r - 2))
        B = np.concatenate([np.zeros((ni * (r - 2), ni)), eye])
        C = np.concatenate([eye, np.zeros((ni, ni * (r - 2)))], axis=1)
        ct = np.asarray(cvec, float).reshape(1, -1)
        pred_row = np.concatenate([np.kron(ct, eye), eye], axis=1)  # [c^T (x) I, I]
        damp_row = np.concatenate([eye, np.kron(ct, eye)], axis=1)  # [I, c^T (x) I]
        vi = np.concatenate(st["v"][i])
        vstack.append(vi)
        mats.append((A, B, C, damp_row))
        pred.append(st["x"][i] + pred_row @ vi)
    prof = [c.estimates_with_own(i, pred[i], st["est"]) for i in range(c.N)]
    for i in range(c.N):
        A, B, C, damp_row = mats[i]
        ni, vi = c.sizes[i], vstack[i]
        top = vi[-ni:]  # v_i^{r-1}
        lap = c.laplacian_sum(i, prof)
        g = c.grad(i, prof[i])
        zeta = c.K[i] @ top + st["xi"][i]
        ed.append(c.S_sel[i].T @ (-c.S_sel[i] @ lap))
        xd.append(C @ vi)
        vdot = A @ vi - B @ (
            g + damp_row @ vi + c.R[i] @ lap - c.Dx[i] @ st["w"][i] + c.Dx[i] @ zeta
        )
        vd.append(list(vdot.reshape(r - 1, ni)))
        xid.append(c.Sx[i] @ zeta + c.K[i] @ (g + c.R[i] @ lap + damp_row @ vi))
    return dict(x=xd, v=vd, xi=xid, est=ed)


def notes_law(c, st, orders, coeffs, internal_model):
    """The single law of docs/paper-notes.md, any orders r_i and coefficients
    c_i,1..c_i,r-1."""
    pred, sigma, top = [], [], []
    for i in range(c.N):
        r, ci = orders[i], list(coeffs[i])
        chain = [st["x"][i]] + list(st["v"][i])  # x, v^1, ..., v^{r-1}
        pred.append(chain[0] + sum(ci[k - 1] * chain[k] for k in range(1, r)))
        sig = np.zeros(c.sizes[i])
        if r >= 2:
            sig = chain[1] + sum(ci[k - 2] * chain[k] for k in range(2, r))
        sigma.append(sig)
        top.append(chain[r - 1])
    if c.a is None:
        full = np.concatenate(pred)
        prof = [full for _ in range(c.N)]
    else:
        prof = [c.estimates_with_own(i, pred[i], st["est"]) for i in range(c.N)]
    out = dict(x=[], v=[], xi=[], est=[])
    for i in range(c.N):
        r, ci = orders[i], list(coeffs[i])
        lap = np.zeros(c.n) if c.a is None else c.laplacian_sum(i, prof)
        divisor = ci[-1] if r >= 2 else 1.0
        fb = c.grad(i, prof[i]) + sigma[i] / divisor + c.R[i] @ lap
        if internal_model:
            zeta = c.K[i] @ top[i] + st["xi"][i]
            u = -fb - c.Dx[i] @ zeta
            out["xi"].append(c.Sx[i] @ zeta + c.K[i] @ fb)
        else:
            u = -fb
            out["xi"].append(np.zeros_like(st["xi"][i]))
        d = c.Dx[i] @ st["w"][i]
        chain = [st["x"][i]] + list(st["v"][i])
        dots = chain[1:] + [u + d]
        out["x"].append(dots[0])
        out["v"].append(dots[1:])
        out["est"].append(c.S_sel[i].T @ (-c.S_sel[i] @ lap))
    if c.a is None:
        del out["est"]
    return out


# ---------------------------------------------------------------------------------
# Random states and comparison.


def _random_state(loop, seed):
    game, agents = loop.game, loop.agents
    rng = np.random.default_rng(seed)
    shape = game.profile_shape
    r, q = agents.max_order, agents.exosystem_size
    xi0 = np.zeros((game.num_agents, q))
    w0 = []
    for i, qi in enumerate(agents.exosystem_sizes):
        xi0[i, :qi] = rng.normal(size=qi)
        w0.append(rng.normal(size=qi))
    est = None if loop.graph is None else rng.normal(size=(game.num_agents,) + shape)
    return loop.initial_state(
        rng.normal(size=shape),
        v0=rng.normal(size=(r - 1,) + shape),
        xi0=xi0,
        estimates0=est,
        w0=w0,
    )


def _unpack(loop, state):
    game, agents = loop.game, loop.agents
    sizes, orders, q = game.action_sizes, agents.orders, agents.exosystem_sizes
    x, v, xi, w = (
        np.asarray(a)
        for a in (state.actions, state.derivatives, state.observer, state.exosystem)
    )
    out = dict(
        x=[x[i, : sizes[i]] for i in range(game.num_agents)],
        v=[[v[i, k, : sizes[i]] for k in range(orders[i] - 1)] for i in range(game.num_agents)],
        xi=[xi[i, : q[i]] for i in range(game.num_agents)],
        w=[w[i, : q[i]] for i in range(game.num_agents)],
    )
    if state.estimates is not None:
        out["est"] = list(np.asarray(state.estimates))
    return out


def _assert_padding_zero(loop, dot):
    game, agents = loop.game, loop.agents
    actions, derivs, obs = (np.asarray(a) for a in (dot.actions, dot.derivatives, dot.observer))
    for i in range(game.num_agents):
        s, r, q = game.action_sizes[i], agents.orders[i], agents.exosystem_sizes[i]
        assert np.all(actions[i, s:] == 0)
        assert np.all(derivs[i, r - 1 :] == 0)
        assert np.all(derivs[i, :, s:] == 0)
        assert np.all(obs[i, q:] == 0)


def _compare(loop, state, want, tol=1e-10):
    dot = _vector_field(loop, state)
    got = _unpack(loop, dot)
    st = _unpack(loop, state)
    S = np.asarray(loop.agents.S)
    n_agents = loop.game.num_agents
    for i in range(n_agents):
        np.testing.assert_allclose(got["x"][i], want["x"][i], rtol=tol, atol=tol)
        assert len(got["v"][i]) == len(want["v"][i])
        for a, b in zip(got["v"][i], want["v"][i]):
            np.testing.assert_allclose(a, b, rtol=tol, atol=tol)
        np.testing.assert_allclose(got["xi"][i], want["xi"][i], rtol=tol, atol=tol)
        # The exosystem w_i' = S_i w_i rides along.
        qi = len(st["w"][i])
        np.testing.assert_allclose(
            got["w"][i], S[i, :qi, :qi] @ st["w"][i], rtol=tol, atol=tol
        )
        if "est" in want:
            np.testing.assert_allclose(got["est"][i], want["est"][i], rtol=tol, atol=tol)
    if "est" not in want:
        assert dot.estimates is None
    _assert_padding_zero(loop, dot)
    return dot


_DISTURBANCES = {
    None: lambda: None,
    "constant": lambda: constant(DIM),
    "sinusoid": lambda: sinusoid(1.7, dim=DIM),
}


def _agents(order, dist, internal_model, seed, coefficients=None, b=None):
    rng = np.random.default_rng(seed)
    exo = _DISTURBANCES[dist]()
    kwargs = {}
    if exo is not None:
        exos = [exo] * N
        kwargs["disturbance"] = exos
        if internal_model:
            kwargs["observer_poles"] = [
                list(-rng.uniform(0.5, 3.0, size=exo.state_size)) for _ in range(N)
            ]
    return nx.Agents(
        order=order, b=b, coefficients=coefficients, internal_model=internal_model, **kwargs
    )


PAPER_CASES = [
    ("GradDyn", 1, False, False, None),
    ("GradDyn", 1, False, False, "constant"),
    ("GradDyn", 1, False, False, "sinusoid"),
    ("GradDynPartialInfo", 1, True, False, None),
    ("GradDynPartialInfo", 1, True, False, "constant"),
    ("GradDynPartialInfo", 1, True, False, "sinusoid"),
    ("AgentFullInfo", 1, False, True, "constant"),
    ("AgentFullInfo", 1, False, True, "sinusoid"),
    ("AgentPartialInfo", 1, True, True, "constant"),
    ("AgentPartialInfo", 1, True, True, "sinusoid"),
    ("doubleIntDynDist", 2, False, True, "constant"),
    ("doubleIntDynDist", 2, False, True, "sinusoid"),
    ("doubleIntDynDistPart", 2, True, True, "constant"),
    ("doubleIntDynDistPart", 2, True, True, "sinusoid"),
    ("multiIntDyn", 3, True, True, "constant"),
    ("multiIntDyn", 3, True, True, "sinusoid"),
]


@pytest.mark.parametrize("label, order, partial, internal_model, dist", PAPER_CASES)
def test_vector_field_equals_paper(label, order, partial, internal_model, dist):
    seed = PAPER_CASES.index((label, order, partial, internal_model, dist))
    rng = np.random.default_rng(100 + seed)
    b = None
    coefficients = None
    if order == 2:
        b = list(rng.uniform(0.3, 2.0, size=N))  # per-agent b_i
    if order == 3:
        c1 = rng.uniform(0.5, 2.0)
        coefficients = [c1, 1.0]  # multiIntDyn: c_{r-1} = 1
    agents = _agents(order, dist, internal_model, seed, coefficients=coefficients, b=b)
    loop = nx.ClosedLoop(GAME, agents, GRAPH if partial else None)
    assert loop.partial_information == partial
    state = _random_state(loop, seed)
    st = _unpack(loop, state)
    c = Ctx(GAME, loop, _flat_costs(GAME))
    if label == "GradDyn":
        want = grad_dyn(c, st)
    elif label == "GradDynPartialInfo":
        want = grad_dyn_partial(c, st)
    elif label == "AgentFullInfo":
        want = agent_full_info(c, st)
    elif label == "AgentPartialInfo":
        want = agent_partial_info(c, st)
    elif label == "doubleIntDynDist":
        want = double_int_full(c, st, b)
    elif label == "doubleIntDynDistPart":
        want = double_int_partial(c, st, b)
    else:
        want = multi_int(c, st, 3, [coefficients[0]])
    _compare(loop, state, want)
    # The general law of docs/paper-notes.md gives the same right-hand side.
    if order == 1:
        coeffs = [[]] * N
    elif order == 2:
        coeffs = [[bi] for bi in b]
    else:
        coeffs = [coefficients] * N
    _compare(loop, state, notes_law(c, st, [order] * N, coeffs, internal_model))


@pytest.mark.parametrize(
    "order, coefficients, partial, internal_model",
    [
        (2, [0.6], False, False),  # heavy-ball baseline without internal model
        (3, [1.4, 0.8], False, True),  # c_{r-1} != 1, full information
        (3, [1.4, 0.8], True, True),
        (4, [2.0, 1.5, 0.3], True, True),
    ],
)
def test_vector_field_equals_notes_law(order, coefficients, partial, internal_model):
    agents = nx.Agents(
        order=order,
        coefficients=coefficients,
        disturbance=bias_and_tones([0.9], dim=DIM),
        observer_poles=None if not internal_model else [-1.0, -2.0, -3.0, -1.5, -2.5, -0.5],
        internal_model=internal_model,
    )
    loop = nx.ClosedLoop(GAME, agents, GRAPH if partial else None)
    state = _random_state(loop, 7 + order)
    c = Ctx(GAME, loop, _flat_costs(GAME))
    want = notes_law(c, _unpack(loop, state), [order] * N, [coefficients] * N, internal_model)
    _compare(loop, state, want)


HETERO_CASES = [
    # (disturbances, partial, internal_model)
    ("all", True, True),
    ("all", False, True),
    ("mixed", True, True),
    ("mixed", False, False),
]


@pytest.mark.parametrize("dists, partial, internal_model", HETERO_CASES)
def test_vector_field_heterogeneous(dists, partial, internal_model):
    if dists == "all":
        disturbance = [constant(1), sinusoid(1.1, dim=2), bias_and_tones([0.8])]
        poles = [[-1.5], [-1.0, -2.0, -3.0, -0.7], [-1.0, -2.0 + 0.5j, -2.0 - 0.5j]]
    else:
        disturbance = [bias_and_tones([0.8]), None, constant(1)]
        poles = [[-1.0, -2.0, -0.5], None, [-1.2]]
    orders = [1, 2, 3]
    coefficients = [[], [0.7], [1.3, 0.6]]
    agents = nx.Agents(
        order=orders,
        coefficients=coefficients,
        disturbance=disturbance,
        observer_poles=poles if internal_model else None,
        internal_model=internal_model,
    )
    assert agents.orders == (1, 2, 3)
    loop = nx.ClosedLoop(LIST_GAME, agents, GRAPH3 if partial else None)
    state = _random_state(loop, HETERO_CASES.index((dists, partial, internal_model)))
    c = Ctx(LIST_GAME, loop, LIST_COSTS)
    want = notes_law(c, _unpack(loop, state), orders, coefficients, internal_model)
    _compare(loop, state, want)
    # An agent without disturbance has no exosystem: q_i = 0 and d_i = 0.
    if dists == "mixed":
        assert agents.exosystem_sizes[1] == 0 and agents.exosystem(1) is None
        np.testing.assert_array_equal(loop.disturbance(state)[1], 0.0)


def test_observer_error_obeys_its_own_ode():
    """rho_i' = (S_i - K_i D_i) rho_i exactly, along any state (chain rule on the field)."""
    agents = nx.Agents(
        order=[1, 2, 3],
        coefficients=[[], [0.7], [1.3, 0.6]],
        disturbance=[constant(1), sinusoid(1.1, dim=2), bias_and_tones([0.8])],
        observer_poles=[[-1.5], [-1.0, -2.0, -3.0, -0.7], [-1.0, -2.0, -0.5]],
    )
    loop = nx.ClosedLoop(LIST_GAME, agents, GRAPH3)
    state = _random_state(loop, 11)
    dot = _vector_field(loop, state)
    # observer_error is linear in the state, so its derivative is observer_error(dot)
    # up to the w-term: rho' = w' - (K v^{r-1}' + xi').
    rho = np.asarray(loop.observer_error(state))
    rho_dot = np.asarray(loop.observer_error(dot))
    A = np.asarray(agents.S - agents.K @ agents.D)
    for i, qi in enumerate(agents.exosystem_sizes):
        np.testing.assert_allclose(
            rho_dot[i, :qi], A[i, :qi, :qi] @ rho[i, :qi], rtol=1e-10, atol=1e-10
        )
        # rho_i = w_i - (K_i v_i^{r-1} + xi_i), literally.
        st = _unpack(loop, state)
        top = st["x"][i] if agents.orders[i] == 1 else st["v"][i][-1]
        K = np.asarray(agents.K)[i, :qi, : LIST_GAME.action_sizes[i]]
        np.testing.assert_allclose(
            rho[i, :qi], st["w"][i] - (K @ top + st["xi"][i]), rtol=1e-12, atol=1e-12
        )
    # The disturbance estimate D_i (K_i v^{r-1} + xi_i) equals d_i - D_i rho_i.
    d_hat = np.asarray(loop.disturbance_estimate(state))
    d = np.asarray(loop.disturbance(state))
    D = np.asarray(agents.D)
    for i in range(3):
        s = LIST_GAME.action_sizes[i]
        np.testing.assert_allclose(d_hat[i, :s], d[i, :s] - (D[i] @ rho[i])[:s], atol=1e-12)


def test_equilibrium_is_a_rest_point():
    """For a quadratic game the state `equilibrium(x*)` (w = 0) is a rest point."""
    rng = np.random.default_rng(5)
    m = rng.normal(size=(N * DIM, N * DIM))
    m = m @ m.T + N * DIM * np.eye(N * DIM)  # F(x) = M x + h, strongly monotone
    h = rng.normal(size=N * DIM)
    mj, hj = jnp.asarray(m), jnp.asarray(h)

    def cost(i, x):
        # Own block of M x + h is the gradient: 1/2 x_i' M_ii x_i + x_i' M_i,-i x_-i.
        flat = x.reshape(-1)
        rows = jax.lax.dynamic_slice(mj, (DIM * i, 0), (DIM, N * DIM))
        own = jax.lax.dynamic_slice(rows, (0, DIM * i), (DIM, DIM))
        hi = jax.lax.dynamic_slice(hj, (DIM * i,), (DIM,))
        return x[i] @ (rows @ flat) - 0.5 * x[i] @ own @ x[i] + hi @ x[i]

    game = nx.Game(cost, num_agents=N, dim=DIM)
    x_star = np.linalg.solve(m, -h).reshape(N, DIM)
    np.testing.assert_allclose(nx.pseudo_gradient(game, x_star), 0.0, atol=1e-12)
    for graph in (None, GRAPH):
        for order in (1, 3):
            agents = nx.Agents(order=order, disturbance=bias_and_tones([1.0], dim=DIM))
            loop = nx.ClosedLoop(game, agents, graph)
            eq = loop.equilibrium(x_star)
            dot = _vector_field(loop, eq)
            for leaf in jax.tree_util.tree_leaves(dot):
                np.testing.assert_allclose(leaf, 0.0, atol=1e-12)
            assert float(loop.consensus_error(eq)) == 0.0
            # ...and only there: a perturbed state moves.
            moved = _vector_field(loop, eqx.tree_at(lambda s: s.actions, eq, eq.actions + 0.1))
            assert float(jnp.max(jnp.abs(moved.actions if order == 1 else moved.derivatives))) > 1e-3


def test_consensus_error_and_predictions():
    agents = nx.Agents(order=2, b=0.5)
    loop = nx.ClosedLoop(GAME, agents, GRAPH)
    state = _random_state(loop, 3)
    st = _unpack(loop, state)
    pred = [st["x"][i] + 0.5 * st["v"][i][0] for i in range(N)]
    np.testing.assert_allclose(loop.predictions(state), np.stack(pred), atol=1e-14)
    flat = np.concatenate(pred)
    c = Ctx(GAME, loop, _flat_costs(GAME))
    total = 0.0
    stacked = np.asarray(loop.stacked_predictions(state))
    for i in range(N):
        prof = c.estimates_with_own(i, pred[i], st["est"])
        np.testing.assert_allclose(stacked[i], prof, atol=1e-14)
        total += np.sum((c.S_sel[i] @ (prof - flat)) ** 2)
    np.testing.assert_allclose(loop.consensus_error(state), np.sqrt(total), atol=1e-12)
    full = nx.ClosedLoop(GAME, agents)
    assert float(full.consensus_error(full.initial_state())) == 0.0


def test_initial_state_layout():
    agents = nx.Agents(
        order=[1, 2, 3],
        coefficients=[[], [0.7], [1.3, 0.6]],
        disturbance=[constant(1), None, bias_and_tones([0.8])],
        observer_poles=[[-1.0], None, [-1.0, -2.0, -3.0]],
    )
    loop = nx.ClosedLoop(LIST_GAME, agents, GRAPH3)
    x0 = np.array([1.0, 2.0, 3.0, 4.0])
    v0 = np.arange(8.0).reshape(2, 4) + 10
    st = loop.initial_state(x0, v0=v0, w0=[[0.5], np.zeros(0), [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(st.actions, [[1, 0], [2, 3], [4, 0]])
    # Derivatives beyond an agent's order are dropped.
    np.testing.assert_array_equal(st.derivatives[0], 0.0)
    np.testing.assert_array_equal(st.derivatives[1], [[11, 12], [0, 0]])
    np.testing.assert_array_equal(st.derivatives[2], [[13, 0], [17, 0]])
    np.testing.assert_array_equal(st.exosystem, [[0.5, 0, 0], [0, 0, 0], [1, 2, 3]])
    assert st.estimates.shape == (3, 4) and st.observer.shape == (3, 3)
