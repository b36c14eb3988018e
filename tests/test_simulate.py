"""`simulate` on a quadratic game, whose closed loops are linear with closed-form answers.

Compilation dominates the cost here, so each compiled solve is built once and reused:
one jit(vmap) solve for full information (orders 1, 2, 3 as decoupled copies of the
game), one value-and-gradient solve (its values give the finite differences), one jit(vmap over graph
and w0) solve per order in partial information (order 1 also serves the batches over
w0 and over graphs), one single-run solve for the loop-of-singles comparisons and the
compile-once check (with simulate's defaults), and one for plain gradient play. The
batched solves turn the divergence check off (`divergence_bound=None`): these loops
converge, and the check's event adds a fifth to each compile.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import nejax as nx
from nejax.disturbance import bias_and_tones, constant


N = 4
Q = np.array(
    [
        [3.0, 0.5, -0.4, 0.2],
        [0.3, 2.5, 0.6, -0.2],
        [-0.5, 0.4, 2.8, 0.3],
        [0.2, -0.3, 0.5, 2.2],
    ]
)
H = np.array([1.0, -2.0, 0.5, 1.5])
_Qj, _Hj = jnp.asarray(Q), jnp.asarray(H)


def cost(i, x):
    x = x[:, 0]
    return (
        0.5 * _Qj[i, i] * x[i] ** 2 + x[i] * (_Qj[i] @ x - _Qj[i, i] * x[i]) + _Hj[i] * x[i]
    )


GAME = nx.Game(cost, num_agents=N, dim=1)
X_STAR = np.linalg.solve(Q, -H).reshape(N, 1)  # F(x) = Q x + h = 0
OMEGA = 1.3
EXO = bias_and_tones([OMEGA])  # d = b + c cos(wt) + s sin(wt)
POLES = [-1.0, -1.5, -2.0]
P0 = 2.5
M = np.array([0.1, 0.2, 0.3, 0.4])
# Rows: a constant disturbance, a pure sinusoid, the pilot tone P0 [1 + m sin(wt)].
W0 = np.stack(
    [
        np.tile([0.5, 0.0, 0.0], (N, 1)) * np.arange(1, N + 1)[:, None],
        np.stack([np.zeros(N), 0.4 * np.ones(N), -0.3 * np.arange(N)], axis=1),
        np.stack([P0 * np.ones(N), np.zeros(N), P0 * M], axis=1),
    ]
)
X0 = np.array([[1.0], [-1.0], [0.5], [2.0]])
RTOL = ATOL = 1e-10
T1 = 60.0
NUM_SAVES = 31

# The graphs: single runs use GRAPH0, cut from the batch so that the edge list (and
# hence the compiled solve) is shared; a complete graph in the batch makes the union
# of edges every ordered pair, which is also what a traced `Graph.random` carries.
_ring = 3 * np.array(
    [[0, 1.5, 0, 0.8], [1.5, 0, 1.2, 0], [0, 1.2, 0, 2.0], [0.8, 0, 2.0, 0]], float
)
GRAPHS = nx.Graph.stack([nx.Graph(_ring), nx.Graph.complete(N), nx.Graph.path(N)])


def _index(tree, b):
    return jax.tree_util.tree_map(lambda x: x[b], tree)


GRAPH0 = _index(GRAPHS, 0)


def _agents(order):
    return nx.Agents(order=order, disturbance=EXO, observer_poles=POLES)


def _run(agents, graph, w0, x0=X0, game=None, x_star=X_STAR, **kwargs):
    opts = dict(t1=T1, num_saves=NUM_SAVES, rtol=RTOL, atol=ATOL, x_star=x_star)
    opts.update(kwargs)
    game = GAME if game is None else game
    return nx.simulate(game, agents, graph=graph, x0=x0, w0=w0, **opts)


# Full information, orders 1, 2 and 3 in one compiled solve: three decoupled copies of
# the game (agent N k + j plays copy k), copy k run by agents of order k + 1. Without
# a graph agent i's law only sees its own copy, so each copy follows exactly the
# pure-order closed loop.
COPIES_ORDERS = [1] * N + [2] * N + [3] * N


def copies_cost(i, x):
    xc = jax.lax.dynamic_slice(x[:, 0], (N * (i // N),), (N,))
    j = i % N
    return (
        0.5 * _Qj[j, j] * xc[j] ** 2
        + xc[j] * (_Qj[j] @ xc - _Qj[j, j] * xc[j])
        + _Hj[j] * xc[j]
    )


COPIES = nx.Game(copies_cost, num_agents=3 * N, dim=1)
COPIES_AGENTS = nx.Agents(order=COPIES_ORDERS, disturbance=EXO, observer_poles=POLES)
COPIES_X0 = np.tile(X0, (3, 1))
COPIES_X_STAR = np.tile(X_STAR, (3, 1))
COPIES_W0 = np.tile(W0, (1, 3, 1))


@functools.cache
def _copies_batched():
    """jit(vmap over w0) of the full-information copies, compiled once (checked)."""

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(agents, w0):
        return jax.vmap(
            lambda w: _run(
                agents, None, w, x0=COPIES_X0, game=COPIES, x_star=COPIES_X_STAR,
                divergence_bound=None,
            )
        )(w0)

    return run


@functools.cache
def _partial_batched(order):
    """jit(vmap over (graph, w0)) of the partial-information loop of one order."""

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(agents, graphs, w0):
        return jax.vmap(lambda g, w: _run(agents, g, w, divergence_bound=None))(graphs, w0)

    return run


SAME_GRAPH = nx.Graph.stack([GRAPH0] * 3)


def _observer_error(sol, agents, orders):
    """rho_i = w_i - (K_i v_i^{r-1} + xi_i), built from the saved Solution fields."""
    K = np.asarray(agents.K)[:, :, :1]
    K = np.broadcast_to(K, (len(orders),) + K.shape[1:])
    actions, derivs = np.asarray(sol.actions), np.asarray(sol.derivatives)
    top = np.stack(
        [actions[:, i] if r == 1 else derivs[:, r - 2, i] for i, r in enumerate(orders)],
        axis=1,
    )  # v^{r-1}, shape (T, N, 1)
    return np.asarray(sol.exosystem) - (
        np.einsum("iqm,tim->tiq", K, top) + np.asarray(sol.observer)
    )


def _check_convergence(sols, w0, x_star, x0, agents, orders, partial):
    n_agents = len(orders)
    assert np.all(np.asarray(sols.succeeded))
    assert list(sols.status) == ["successful"] * len(w0)
    ts = np.asarray(sols.ts[0])
    np.testing.assert_allclose(ts, np.linspace(0.0, T1, NUM_SAVES), atol=1e-12)
    err = np.asarray(sols.ne_error)
    assert np.all(err[:, 0] > 1.0)
    # Constant, sinusoidal and pilot-tone disturbances are all rejected: x -> x*.
    np.testing.assert_allclose(
        sols.actions[:, -1], np.broadcast_to(x_star, (len(w0),) + x_star.shape), atol=1e-6
    )
    np.testing.assert_allclose(err[:, -1], 0.0, atol=1e-6)
    if partial:
        np.testing.assert_allclose(np.asarray(sols.consensus_error)[:, -1], 0.0, atol=1e-6)
        assert np.all(np.asarray(sols.consensus_error)[:, 0] > 0.1)
    else:
        assert sols.estimates is None
    # The disturbance generated is the closed form b + c cos(wt) + s sin(wt); the pilot
    # tone w0 = (P0, 0, P0 m) gives P0 [1 + m sin(wt)].
    d = np.asarray(sols.disturbance)[..., 0]  # (batch, T, N)
    want = (
        w0[:, None, :, 0]
        + w0[:, None, :, 1] * np.cos(OMEGA * ts)[None, :, None]
        + w0[:, None, :, 2] * np.sin(OMEGA * ts)[None, :, None]
    )
    np.testing.assert_allclose(d, want, rtol=0, atol=1e-8)
    pilot = P0 * (1 + M[None, :] * np.sin(OMEGA * ts)[:, None])
    np.testing.assert_allclose(d[2], np.tile(pilot, (1, n_agents // N)), rtol=0, atol=1e-8)
    # ...and estimated: D (K v^{r-1} + xi) -> d.
    np.testing.assert_allclose(
        np.asarray(sols.disturbance_estimate)[:, -1, :, 0], d[:, -1], atol=1e-6
    )
    # rho(t) = expm((S - K D) t) rho(0) exactly, whatever the game does.
    A = np.asarray(agents.S - agents.K @ agents.D)[0]
    expm = [scipy.linalg.expm(A * t) for t in ts]
    K = np.asarray(agents.K)[0]
    for b in range(len(w0)):
        rho = _observer_error(_index(sols, b), agents, orders)
        # xi(0) = 0 and v(0) = 0, so rho(0) = w(0) - K x(0) for order 1, w(0) else.
        top0 = np.where(np.asarray(orders)[:, None] == 1, x0, 0.0)
        np.testing.assert_allclose(rho[0], w0[b] - top0 @ K.T, atol=1e-14)
        for k in range(len(ts)):
            np.testing.assert_allclose(rho[k], rho[0] @ expm[k].T, rtol=0, atol=1e-7)


def test_full_information_orders_1_2_3_reach_ne():
    sols = _copies_batched()(COPIES_AGENTS, jnp.asarray(COPIES_W0))
    _check_convergence(
        sols, COPIES_W0, COPIES_X_STAR, COPIES_X0, COPIES_AGENTS, COPIES_ORDERS, False
    )


@pytest.mark.parametrize("order", [1, 2, 3])
def test_partial_information_reaches_ne(order):
    agents = _agents(order)
    sols = _partial_batched(order)(agents, SAME_GRAPH, jnp.asarray(W0))
    _check_convergence(sols, W0, X_STAR, X0, agents, [order] * N, True)


def test_observer_error_matches_closed_loop_method():
    """`ClosedLoop.observer_error` on saved states equals the one built from Solution."""
    agents = _agents(1)
    sol = _run(agents, GRAPH0, W0[1])
    loop = nx.ClosedLoop(GAME, agents, GRAPH0)
    rho = _observer_error(sol, agents, [1] * N)
    for k in (0, 10, 30):
        y = loop.initial_state(
            sol.actions[k], xi0=sol.observer[k], w0=sol.exosystem[k],
            estimates0=sol.estimates[k],
        )
        np.testing.assert_allclose(loop.observer_error(y), rho[k], rtol=0, atol=1e-12)


def test_vmap_over_w0_equals_loop():
    agents = _agents(1)
    sols = _partial_batched(1)(agents, SAME_GRAPH, jnp.asarray(W0))
    for b in range(len(W0)):
        single = _run(agents, GRAPH0, W0[b])
        for name in ("actions", "estimates", "observer", "exosystem", "ne_error"):
            np.testing.assert_allclose(
                getattr(_index(sols, b), name), getattr(single, name), rtol=1e-9, atol=1e-9
            )


def test_vmap_over_graphs():
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    random_graphs = jax.vmap(lambda k: nx.Graph.random(N, key=k))(keys)
    agents = _agents(1)
    w0 = jnp.asarray(np.stack([W0[2]] * 3))
    for batch in (GRAPHS, random_graphs):
        # The same compiled solve as for the batch over w0.
        sols = _partial_batched(1)(agents, batch, w0)
        assert np.all(np.asarray(sols.succeeded))
        for b in range(3):
            single = _run(agents, _index(batch, b), W0[2])
            for name in ("actions", "estimates", "observer", "consensus_error"):
                np.testing.assert_allclose(
                    getattr(_index(sols, b), name), getattr(single, name),
                    rtol=1e-9, atol=1e-9,
                )
            assert float(single.ne_error[-1]) < 1e-3
        # Different graphs, different transients.
        gap = jnp.max(jnp.abs(sols.consensus_error[0] - sols.consensus_error[1]))
        assert float(gap) > 1e-3


def test_gradient_play_settles_at_offset():
    """Plain gradient play (GradDyn) with a constant d settles where F(x_d) = d."""
    agents = nx.Agents(order=1, disturbance=constant(1), internal_model=False)
    d = np.array([0.5, -0.3, 0.8, 0.2])
    sol = nx.simulate(
        GAME, agents, t1=40.0, x0=X0, w0=d[:, None], rtol=RTOL, atol=ATOL, num_saves=5,
        x_star=X_STAR, divergence_bound=None,
    )
    x_d = np.linalg.solve(Q, d - H)
    np.testing.assert_allclose(sol.actions[-1, :, 0], x_d, rtol=0, atol=1e-8)
    np.testing.assert_allclose(
        nx.pseudo_gradient(GAME, sol.actions[-1])[:, 0], d, rtol=0, atol=1e-8
    )
    # The offset is real: x* is not reached.
    np.testing.assert_allclose(sol.ne_error[-1], np.linalg.norm(x_d - X_STAR[:, 0]), atol=1e-8)
    assert float(sol.ne_error[-1]) > 0.1
    np.testing.assert_array_equal(sol.disturbance_estimate, 0.0)


def _count_compiles():
    events = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    return events, listener


def _stop_counting(listener):
    from jax._src import monitoring

    monitoring.unregister_event_duration_listener(listener)


def test_compiles_once():
    agents = _agents(1)
    # Inputs are prepared first: an eager op (an index, a product) compiles too.
    graph1 = _index(GRAPHS, 1)
    k2 = eqx.tree_at(lambda a: a.K, agents, 2 * agents.K)
    w0_batch = jnp.asarray(W0[::-1])
    _run(agents, GRAPH0, W0[0])  # warm
    _partial_batched(1)(agents, SAME_GRAPH, jnp.asarray(W0))
    events, listener = _count_compiles()
    try:
        # New values of w0, x0, the graph's weights and the agents' gains: no compile.
        _run(agents, GRAPH0, W0[1], x0=-X0)
        _run(agents, graph1, W0[2])
        _run(k2, GRAPH0, W0[0])
        _partial_batched(1)(k2, GRAPHS, w0_batch)
    finally:
        _stop_counting(listener)
    assert events == []


def _loss(agents):
    sol = _run(
        agents, None, COPIES_W0[2], x0=COPIES_X0, game=COPIES, x_star=COPIES_X_STAR,
        t1=10.0, num_saves=11, max_steps=4096, divergence_bound=None,
    )
    return jnp.mean(sol.ne_error**2)


def test_grad_wrt_gains_and_coefficients():
    """`jax.grad` through the solve w.r.t. `agents.K` and `agents.coefficients`."""
    # One compiled function gives the gradient and, for the finite differences, the loss.
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(_loss))
    _, grads = value_and_grad(COPIES_AGENTS)
    assert grads.K.shape == COPIES_AGENTS.K.shape
    assert grads.coefficients.shape == COPIES_AGENTS.coefficients.shape
    # Order-1 agents have no coefficients, order-2 agents only c_1 (padding).
    np.testing.assert_array_equal(grads.coefficients[:N], 0.0)
    np.testing.assert_array_equal(grads.coefficients[N : 2 * N, 1], 0.0)
    h = 1e-5
    checks = [
        (lambda a: a.coefficients, (N, 0)),  # b of an order-2 agent
        (lambda a: a.coefficients, (2 * N + 1, 1)),  # c_2 of an order-3 agent
        (lambda a: a.K, (1, 0, 0)),
        (lambda a: a.K, (2 * N, 2, 0)),
    ]
    for where, idx in checks:
        base = where(COPIES_AGENTS)
        plus = eqx.tree_at(where, COPIES_AGENTS, base.at[idx].add(h))
        minus = eqx.tree_at(where, COPIES_AGENTS, base.at[idx].add(-h))
        fd = (value_and_grad(plus)[0] - value_and_grad(minus)[0]) / (2 * h)
        assert abs(float(fd)) > 1e-4
        np.testing.assert_allclose(where(grads)[idx], fd, rtol=1e-4)


def _priced_cost(i, x, p):
    return 0.5 * x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) - p["a"][i] * x[i, 0]


def test_vmap_and_grad_over_game_parameters():
    agents = nx.Agents(order=1, disturbance=nx.disturbance.constant(1))
    prices = jnp.array([[1.0, 0.5], [0.2, -0.3], [2.0, 1.0]])
    w0 = jnp.array([[0.3], [-0.2]])

    def final_actions(a):
        game = nx.Game(_priced_cost, num_agents=2, params={"a": a})
        sol = nx.simulate(game, agents, t1=3.0, w0=w0, num_saves=4, rtol=1e-10, atol=1e-10)
        return sol.actions[-1, :, 0]

    batch = jax.vmap(final_actions)(prices)
    for k in range(3):
        np.testing.assert_allclose(batch[k], final_actions(prices[k]), rtol=0, atol=1e-12)
    # d x_1(t1) / d a_2 against central differences (the NE moves with a too).
    g = jax.grad(lambda a: final_actions(a)[0])(prices[0])
    h = 1e-5
    e = jnp.array([0.0, h])
    fd = (final_actions(prices[0] + e)[0] - final_actions(prices[0] - e)[0]) / (2 * h)
    np.testing.assert_allclose(g[1], fd, rtol=1e-5)


def _traces():
    from nejax._core import program as _program

    return sum(s.traces for s in _program.statistics().values())


def _same_arrays(a, b) -> bool:
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b) and all(
        bool(jnp.array_equal(x, y, equal_nan=True)) for x, y in zip(leaves_a, leaves_b)
    )


def test_option_objects_are_the_keyword_forms():
    """`initial=` and `stepsize_controller=` give the keyword forms' solution bit for
    bit, from the program compiled for them: nothing is traced or compiled again."""
    import diffrax

    agents = _agents(1)
    keywords = _run(agents, GRAPH0, W0[1], x0=-X0, xi0="zero_estimate")
    opts = dict(graph=GRAPH0, t1=T1, num_saves=NUM_SAVES, x_star=X_STAR)
    everything = nx.InitialConditions(x=-X0, w=W0[1], xi="zero_estimate")
    controller = diffrax.PIDController(rtol=RTOL, atol=ATOL)
    traces = _traces()
    events, listener = _count_compiles()
    try:
        objects = nx.simulate(
            GAME, agents, initial=everything, stepsize_controller=controller, **opts
        )
        mixed = nx.simulate(
            GAME, agents, initial=nx.InitialConditions(x=-X0, xi="zero_estimate"),
            w0=W0[1], rtol=RTOL, atol=ATOL, **opts,
        )
    finally:
        _stop_counting(listener)
    assert events == [] and _traces() == traces
    assert _same_arrays(objects, keywords) and _same_arrays(mixed, keywords)
    # Not a comparison that cannot fail: another initial state differs.
    assert not _same_arrays(_run(agents, GRAPH0, W0[1], x0=X0), keywords)


def test_a_constant_step_size_is_the_fixed_step_of_a_noisy_run():
    import diffrax

    agents = _agents(1)
    opts = dict(t1=2.0, num_saves=5, x0=X0, w0=W0[0], x_star=X_STAR, dt0=0.01,
                noise=nx.Noise(gradient=0.05), key=jax.random.PRNGKey(1))
    keywords = nx.simulate(GAME, agents, adaptive=False, **opts)
    traces = _traces()
    events, listener = _count_compiles()
    try:
        constant = nx.simulate(
            GAME, agents, stepsize_controller=diffrax.ConstantStepSize(), **opts
        )
    finally:
        _stop_counting(listener)
    assert events == [] and _traces() == traces
    assert _same_arrays(constant, keywords)
    assert float(constant.stats["dt"]) == 0.01


def _option_errors():
    import diffrax

    pid = diffrax.PIDController(rtol=1e-6, atol=1e-8)
    return [
        (dict(x0=X0, initial=nx.InitialConditions(x=X0)), ValueError,
         "the initial x is given twice, as `x0` and as `initial.x`"),
        (dict(initial={"x": X0}), TypeError,
         "`initial` must be a `nejax.InitialConditions`, got dict"),
        (dict(stepsize_controller=diffrax.PIDController), TypeError,
         "must be an instance.*not the class `PIDController`"),
        (dict(stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8, pcoeff=0.3)),
         ValueError, "not its `pcoeff`"),
        (dict(stepsize_controller=pid, rtol=1e-4), ValueError,
         "the tolerances are given twice"),
        (dict(stepsize_controller=pid, adaptive=True), ValueError,
         "`adaptive` and `stepsize_controller` both choose the step"),
        (dict(stepsize_controller=diffrax.ConstantStepSize()), ValueError,
         "solves the nominal closed loop .* with an adaptive step only; pass "
         "`diffrax.PIDController"),
    ]


@pytest.mark.parametrize("kwargs, error, match", _option_errors())
def test_option_objects_are_checked(kwargs, error, match):
    with pytest.raises(error, match=match):
        nx.simulate(GAME, _agents(1), t1=1.0, **kwargs)
