"""Figures: what a reader must be able to see in them."""

import jax.numpy as jnp
import numpy as np
import pytest

import nejax as nx
from nejax import _plot


def test_rolling_envelope_matches_a_direct_computation():
    v = np.random.default_rng(0).normal(size=(300, 3))
    low, mean, high = _plot.rolling_envelope(v, 25)
    for t in (0, 7, 24, 25, 199, 299):
        part = v[max(0, t - 24) : t + 1]
        np.testing.assert_allclose(low[t], part.min(axis=0))
        np.testing.assert_allclose(high[t], part.max(axis=0))
        np.testing.assert_allclose(mean[t], part.mean(axis=0))


@pytest.fixture(scope="module")
def sensor_runs():
    sc = nx.scenarios.get("sensor_velocity_partial")
    return {s: sc.simulate(s, t1=60.0, num_saves=121) for s in sc.schemes}


def test_sensor_figure_shows_every_robot_and_splits_a_long_run(sensor_runs):
    fig = nx.plot_sensor(sensor_runs, title="test")
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 4  # two coordinates, transient and the rest
    assert axes[0].get_xlim() == (0.0, 10.0)
    # Robots 1 and 4 share their first coordinate (x_i(0) = r_i / 2 and r_1 = (2, -2),
    # r_4 = (2, -4)): they are told apart by their markers, which must differ and be
    # staggered along the curves.
    lines = [line for line in axes[0].get_lines() if line.get_marker() not in ("None", None)]
    markers = {line.get_marker() for line in lines}
    assert len(markers) == 5
    offsets = {line.get_markevery()[0] for line in lines}
    assert len(offsets) == 5
    assert len(fig.legends) == 2  # one for the schemes, one for the robots
    assert "$" in axes[0].get_ylabel()


def test_short_runs_keep_one_time_axis(sensor_runs):
    short = {s: sol for s, sol in sensor_runs.items()}
    fig = nx.plot_sensor(short, split_at=100.0)  # beyond t1: no split
    assert len(fig.axes) == 2


def test_osnr_figure_keeps_the_ne_lines_visible():
    sc = nx.scenarios.get("osnr_full")
    runs = {s: sc.simulate(s, t1=2.0, num_saves=401) for s in sc.schemes}
    p = sc.params
    fig = nx.plot_osnr(runs, np.asarray(p["n0"]), np.asarray(p["Gamma"]))
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 10  # one per channel
    ne = 10 * np.log10(np.asarray(nx.scenarios.osnr_ratio(sc.x_star[:, 0], p["n0"], p["Gamma"])))
    for i, ax in enumerate(panels):
        black = [line for line in ax.get_lines() if line.get_color() == "k"]
        assert len(black) == 1 and np.isclose(black[0].get_ydata()[0], ne[i])
        low, high = ax.get_ylim()
        assert low < ne[i] < high


def test_save_figure_writes_png_and_pdf(tmp_path):
    fig = nx.plot_graph(nx.Graph.ring(4), title="ring")
    assert _plot.save_figure(fig, tmp_path, "g") == ["g.png", "g.pdf"]
    assert (tmp_path / "g.pdf").read_bytes()[:5] == b"%PDF-"


def test_montecarlo_says_when_an_output_does_not_vary(tmp_path):
    sc = nx.scenarios.get("sensor_velocity_partial")
    box = nx.Box(jnp.asarray(sc.w0) * 0.9, jnp.asarray(sc.w0) * 1.1)
    import jax

    options = dict(t1=100.0, num_saves=201, key=jax.random.PRNGKey(0), graphs=sc.graph,
                   x_star=sc.x_star, progress=False)
    # From the scenario's x0 the initial error dominates: every settling time is equal.
    same = nx.montecarlo(sc.game, sc.agents["internal_model"], box, 50, x0=sc.x0,
                         xi0=sc.xi0, estimates0=sc.estimates0, **options)
    remarks = " ".join(same.summary().remarks)
    assert np.ptp(same.settling_time) == 0
    assert "does not change the settling time" in remarks and "varies most" in remarks
    paths = same.save_plots(tmp_path, time_unit="s")
    assert {p.name for p in paths} == {"settling_histogram.png", "envelope.png"}
    # From the equilibrium the disturbance alone drives the error: they vary.
    loop = nx.ClosedLoop(sc.game, sc.agents["internal_model"], sc.graph)
    rest = loop.equilibrium(sc.x_star)
    varied = nx.montecarlo(sc.game, sc.agents["internal_model"], box, 50, x0=sc.x_star,
                           xi0=rest.observer, estimates0=rest.estimates.reshape(5, 5, 2),
                           **options)
    assert np.ptp(varied.settling_time) > 0
    assert "does not change the settling time" not in " ".join(varied.summary().remarks)
