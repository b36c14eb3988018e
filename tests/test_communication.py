"""Sampled-data and event-triggered communication (`nejax._loop.communication`)."""

import equinox as eqx
from helpers import COMPILES, quadratic_game
import jax
import jax.numpy as jnp
import numpy as np

import nejax as nx


def _sensor():
    s = nx.scenarios.sensor_network(information="partial")
    kw = dict(
        graph=s.graph, x0=s.x0, w0=s.w0, xi0=s.xi0, estimates0=s.estimates0,
        num_saves=41,
    )
    return s.game, s.agents["internal_model"], kw


class Clock(nx.AbstractLaw):
    """A law whose broadcast is a clock, $b_i(t) = t$ (its state, $\\dot s = 1$), and
    whose input is zero: its events can be counted by hand."""

    plant: nx.Plant
    measures = ()

    def init(self, ctx, plant, given):
        return jnp.zeros((ctx.num_agents, 1))

    def message(self, ctx, t, state, plant):
        return state

    def evaluation_points(self, ctx, t, state, plant, received, profile):
        return jnp.broadcast_to(profile, (ctx.num_agents, ctx.num_actions))

    def rhs(self, ctx, t, state, plant, measured, received):
        return jnp.ones_like(state), jnp.zeros_like(plant.actions)

    def equilibrium(self, ctx, x_star):
        return jnp.zeros((ctx.num_agents, 1))


def _clock_run(communication, t1=3.1):
    game = quadratic_game(2.0 * np.eye(2), np.zeros(2))
    return nx.simulate(
        game, Clock(nx.Plant(1)), graph=nx.Graph.complete(2),
        t1=t1, x_star=jnp.zeros(2), communication=communication, num_saves=5,
    )


def test_event_triggered_with_threshold_zero_is_the_continuous_run():
    game, agents, kw = _sensor()
    ref = nx.simulate(game, agents, t1=10.0, **kw)
    same = nx.simulate(game, agents, t1=10.0, communication=nx.EventTriggered(0.0), **kw)
    assert bool(jnp.all(same.actions == ref.actions))
    assert same.messages is None


def test_sampled_communication_converges_at_first_order_in_the_period():
    game, agents, kw = _sensor()
    ref = nx.simulate(game, agents, t1=10.0, rtol=1e-10, atol=1e-10, **kw)
    periods = np.array([0.04, 0.02, 0.01])
    errors = []
    for h in periods:
        sol = nx.simulate(
            game, agents, t1=10.0, rtol=1e-10, atol=1e-10,
            communication=nx.Sampled(h), **kw,
        )
        errors.append(float(jnp.max(jnp.abs(sol.actions - ref.actions))))
    order = np.polyfit(np.log(periods), np.log(errors), 1)[0]
    assert 0.9 < order < 1.1, (errors, order)


def test_event_triggered_approaches_the_continuous_run_and_sends_less():
    game, agents, kw = _sensor()
    ref = nx.simulate(game, agents, t1=10.0, **kw)
    coarse = nx.simulate(
        game, agents, t1=10.0, communication=nx.EventTriggered(0.05, min_interval=1e-3), **kw
    )
    fine = nx.simulate(
        game, agents, t1=10.0, communication=nx.EventTriggered(0.005, min_interval=1e-3), **kw
    )
    err = [float(jnp.max(jnp.abs(s.actions - ref.actions))) for s in (coarse, fine)]
    assert err[1] < err[0] / 3
    assert np.all(np.asarray(coarse.messages) < np.asarray(fine.messages))
    # The minimum interval holds for every agent.
    for i in range(5):
        assert np.min(fine.inter_event_times(i)) >= 1e-3 * (1 - 1e-12)


def test_sampled_messages_counted_by_hand():
    # Period 0.5 on [0, 3.1): instants 0, 0.5, ..., 3.0: 7; an offset 0.25 adds the
    # broadcast at t0 to 0.25, 0.75, ..., 2.75: 1 + 6 = 7 as well; period 1: 0,1,2,3: 4.
    sol = _clock_run(nx.Sampled(np.array([0.5, 1.0]), offset=np.array([0.25, 0.0])))
    assert np.asarray(sol.messages).tolist() == [7, 4]
    np.testing.assert_allclose(sol.inter_event_times(1), [1.0, 1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(sol.inter_event_times(0), [0.25] + [0.5] * 5, atol=1e-12)


def test_event_triggered_messages_counted_by_hand():
    # The clock's gap since its last message is t - t_last: threshold 0.3 sends at
    # 0.3, 0.6, ..., 3.0 (10, plus the one at t0); with a minimum interval of 0.5 the
    # gap is past the threshold when the interval runs out, so it sends every 0.5:
    # 0.5, ..., 3.0 (6, plus one).
    fast = _clock_run(nx.EventTriggered(0.3, min_interval=0.1))
    assert np.asarray(fast.messages).tolist() == [11, 11]
    np.testing.assert_allclose(fast.inter_event_times(0), np.full(10, 0.3), atol=1e-9)
    slow = _clock_run(nx.EventTriggered(0.3, min_interval=0.5))
    assert np.asarray(slow.messages).tolist() == [7, 7]
    np.testing.assert_allclose(slow.inter_event_times(1), np.full(6, 0.5), atol=1e-12)
    # Relative: |t - t_last| >= 0.5 t sends at t_k = 2 t_{k-1} from t = 0.2.
    rel = _clock_run(nx.EventTriggered(0.0, relative=0.5, min_interval=0.2), t1=3.3)
    times = np.asarray(rel.broadcast_times)[0]
    np.testing.assert_allclose(times[np.isfinite(times)], [0.0, 0.2, 0.4, 0.8, 1.6, 3.2], atol=1e-9)


def test_a_new_period_or_threshold_compiles_nothing():
    game, agents, kw = _sensor()
    nx.simulate(game, agents, t1=5.0, communication=nx.Sampled(0.1), **kw)
    nx.simulate(game, agents, t1=5.0, communication=nx.EventTriggered(0.1, min_interval=0.02), **kw)
    with COMPILES as c:
        nx.simulate(game, agents, t1=5.0, communication=nx.Sampled(0.12, offset=0.05), **kw)
        nx.simulate(
            game, agents, t1=5.0, communication=nx.EventTriggered(0.2, relative=0.1, min_interval=0.03), **kw
        )
    assert c.count == 0


def test_gradient_through_sampled_communication_matches_finite_differences():
    game, agents, kw = _sensor()

    def loss(scale):
        scaled = eqx.tree_at(lambda a: a.K, agents, agents.K * scale)
        sol = nx.simulate(
            game, scaled, t1=2.0, communication=nx.Sampled(0.25), throw=False, **kw
        )
        return jnp.sum(sol.ne_error**2)

    g = jax.grad(loss)(1.0)
    eps = 1e-5
    fd = (loss(1.0 + eps) - loss(1.0 - eps)) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_montecarlo_with_communication_reports_messages_per_trajectory():
    game, agents, kw = _sensor()
    res = nx.montecarlo(
        game, agents, nx.Box(-1.0, 1.0), 4, key=jax.random.key(0),
        t1=5.0, graphs=kw["graph"], x0=kw["x0"], xi0=kw["xi0"], estimates0=kw["estimates0"],
        communication=nx.EventTriggered(0.05, min_interval=0.01), num_saves=11,
    )
    assert np.all(res.succeeded)
    messages = np.asarray(res.messages)
    assert messages.shape == (4, 5)
    assert np.all(messages >= 1) and len({tuple(m) for m in messages}) > 1
    one = nx.simulate(
        game, agents, t1=5.0, graph=kw["graph"], x0=kw["x0"], xi0=kw["xi0"],
        estimates0=kw["estimates0"], w0=res.w0[2], num_saves=11,
        communication=nx.EventTriggered(0.05, min_interval=0.01),
    )
    np.testing.assert_array_equal(np.asarray(one.messages), messages[2])
    # No message times are kept in a batch, so another minimum interval (which sizes
    # simulate's buffer of times) is the same program.
    with COMPILES as c:
        again = nx.montecarlo(
            game, agents, nx.Box(-1.0, 1.0), 4, key=jax.random.key(0), t1=5.0,
            graphs=kw["graph"], x0=kw["x0"], xi0=kw["xi0"], estimates0=kw["estimates0"],
            communication=nx.EventTriggered(0.2, min_interval=0.003), num_saves=11,
            progress=False,
        )
    assert c.count == 0
    fewer = np.asarray(again.messages)
    assert np.all(again.succeeded) and np.all(fewer <= messages) and fewer.sum() < messages.sum()
