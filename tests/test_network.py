"""Time-varying graphs: switching schedules and random link failures
(`nejax._games.network`)."""

from helpers import COMPILES, quadratic_game
import jax
import jax.numpy as jnp
import numpy as np

import nejax as nx


def _sensor():
    s = nx.scenarios.sensor_network(information="partial")
    kw = dict(x0=s.x0, w0=s.w0, xi0=s.xi0, estimates0=s.estimates0, num_saves=41)
    return s, s.agents["internal_model"], kw


def _graph(n, edges):
    a = np.zeros((n, n))
    for i, j in edges:
        a[i, j] = a[j, i] = 1.0
    return nx.Graph(a)


def test_a_schedule_of_one_graph_is_the_fixed_graph_bit_for_bit():
    s, agents, kw = _sensor()
    fixed = nx.simulate(s.game, agents, graph=s.graph, t1=20.0, **kw)
    schedule = nx.simulate(
        s.game, agents, graph=nx.GraphSchedule([s.graph], []), t1=20.0, **kw
    )
    assert bool(jnp.all(schedule.actions == fixed.actions))
    assert bool(jnp.all(schedule.estimates == fixed.estimates))


def test_switching_between_connected_graphs_reaches_the_equilibrium():
    s, agents, kw = _sensor()
    ring, star = nx.Graph.ring(5), nx.Graph.star(5)
    schedule = nx.GraphSchedule([ring, star, ring], [3.0, 7.5])
    sol = nx.simulate(s.game, agents, graph=schedule, t1=150.0, **kw)
    assert sol.status == "successful"
    assert float(sol.final_ne_error) < 1e-4 * float(sol.ne_error[0])
    # Periodic switching too, and the graph in force at t is the one scheduled.
    periodic = nx.GraphSchedule([ring, star], [0.4], period=1.0)
    resolved = periodic.resolve(0.0, 3.0)
    np.testing.assert_allclose(resolved.jump_ts[:6], [0.4, 1.0, 1.4, 2.0, 2.4, np.inf])
    for t, graph in ((0.1, ring), (0.5, star), (1.2, ring), (2.9, star)):
        np.testing.assert_array_equal(resolved.adjacency_at(t), graph.adjacency)
    sol = nx.simulate(s.game, agents, graph=periodic, t1=150.0, **kw)
    assert float(sol.final_ne_error) < 1e-4 * float(sol.ne_error[0])


def test_graphs_disconnected_at_every_instant_but_jointly_connected_converge():
    # Four agents, a quadratic game: {0-1, 2-3} then {1-2, 3-0}, each disconnected,
    # their union the ring. Switching every 0.5 time units, gradient play over the
    # estimates still reaches the NE (the union is connected; the paper's theorem
    # does not cover this, `certify` refuses it).
    Q = 2.0 * np.eye(4) + 0.3 * (np.ones((4, 4)) - np.eye(4))
    r = np.arange(1.0, 5.0)
    game = quadratic_game(Q, r)
    x_star = -np.linalg.solve(Q, r)
    a, b = _graph(4, [(0, 1), (2, 3)]), _graph(4, [(1, 2), (3, 0)])
    schedule = nx.GraphSchedule([a, b], [0.5], period=1.0)
    agents = nx.Agents(order=1)
    sol = nx.simulate(game, agents, graph=schedule, t1=80.0, x_star=x_star, num_saves=9)
    assert sol.status == "successful"
    ne = np.asarray(sol.ne_error)
    assert ne[-1] < 1e-5 * ne[0] and ne[-1] < 0.1 * ne[4]  # still decaying geometrically


def test_a_new_schedule_of_the_same_size_compiles_nothing():
    s, agents, kw = _sensor()
    ring, star, path = nx.Graph.ring(5), nx.Graph.star(5), nx.Graph.path(5)
    nx.simulate(s.game, agents, graph=nx.GraphSchedule([ring, star], [2.0]), t1=10.0, **kw)
    with COMPILES as c:
        nx.simulate(
            s.game, agents, graph=nx.GraphSchedule([path, ring], [6.5]), t1=12.0, **kw
        )
    assert c.count == 0


def test_link_failures_are_reproducible_and_independent_per_trajectory():
    s, agents, kw = _sensor()
    failures = nx.LinkFailures(nx.Graph.complete(5), fail_rate=0.5, recover_rate=1.0)
    run = dict(graph=failures, t1=10.0, **kw)
    one = nx.simulate(s.game, agents, key=jax.random.key(1), **run)
    same = nx.simulate(s.game, agents, key=jax.random.key(1), **run)
    other = nx.simulate(s.game, agents, key=jax.random.key(2), **run)
    assert bool(jnp.all(one.actions == same.actions))
    assert not bool(jnp.all(one.actions == other.actions))
    # In a batch every trajectory draws its own history: with one w(0) for all, the
    # final actions still differ.
    w = np.broadcast_to(np.asarray(s.w0), (4,) + np.shape(s.w0))
    res = nx.montecarlo(
        s.game, agents, w, t1=10.0, graphs=failures, key=jax.random.key(0),
        x0=s.x0, xi0=s.xi0, estimates0=s.estimates0, num_saves=11, progress=False,
    )
    assert np.all(res.succeeded)
    finals = np.asarray(res.final_actions).reshape(4, -1)
    assert len({tuple(np.round(f, 12)) for f in finals}) == 4


def test_links_are_up_the_stationary_fraction_of_the_time():
    failures = nx.LinkFailures(nx.Graph.complete(4), fail_rate=1.0, recover_rate=0.5)
    t1 = 200.0
    capacity = failures.capacity(t1)
    keys = jax.random.split(jax.random.key(0), 20)
    histories = jax.vmap(lambda k: failures.history(k, t1, capacity))(keys)
    assert bool(jnp.all(histories.complete))
    grid = jnp.linspace(0.0, t1, 20001)
    up = jax.vmap(lambda h: jax.vmap(h.up_at)(grid))(histories)  # (keys, times, links)
    fraction = float(jnp.mean(up))
    # 20 histories x 6 links x 200 time units, correlation time 1/1.5: the standard
    # error of the fraction is about 0.004.
    assert abs(fraction - failures.up_probability) < 0.02
    assert abs(failures.up_probability - 1.0 / 3.0) < 1e-15


def test_tune_and_worst_case_simulate_a_fixed_schedule():
    # A quadratic game would get the exact (fixed-graph) loss; a schedule is simulated.
    game = quadratic_game(2.0 * np.eye(3) + 0.5, np.ones(3))
    agents = nx.Agents(order=1, disturbance=nx.disturbance.constant(1))
    W = nx.Box(np.zeros((3, 1)), np.ones((3, 1)))
    schedule = nx.GraphSchedule([nx.Graph.ring(3), nx.Graph.path(3)], [1.0])
    result = nx.tune(game, agents, W, graphs=schedule, t1=3.0, steps=2, key=jax.random.key(0), progress=False)
    assert result.loss_kind == "simulated"
    assert np.all(np.isfinite(result.validation_history))
    wc = nx.worst_case(game, agents, W, graphs=schedule, t1=3.0, steps=2, num_starts=2)
    assert wc.method == "projected_ascent" and np.isfinite(float(wc.value))
