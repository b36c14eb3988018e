"""Figures: what a reader must be able to see in them."""

import equinox as eqx
import jax.numpy as jnp
from matplotlib.collections import PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.patches import Patch
import numpy as np
import pytest

import nejax as nx
from nejax._experiments import plot as _plot


def legends(fig):
    """Every legend of `fig` and of its subfigures."""
    found = list(fig.legends)
    for sub in getattr(fig, "subfigs", []):
        found += legends(sub)
    return found


def row_titles(fig):
    """The titles of the sensor figure's rows (subfigures), top first."""
    plots = fig.subfigs[0]
    return [row._suptitle.get_text() for row in plots.subfigs]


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
    assert len(legends(fig)) == 2  # one for the schemes, one for the robots
    assert "$" in axes[0].get_ylabel()
    # The right panel has its own scale, on where the schemes settle: the transient's
    # range (x(0) reaches -2) would squeeze gradient play's 0.25 m offset.
    assert axes[1].get_ylim()[0] > -1.0 > axes[0].get_ylim()[0]


def test_sensor_figure_says_which_coordinate_is_disturbed(sensor_runs):
    fig = nx.plot_sensor(sensor_runs, disturbance_unit="m/s")
    first, second = row_titles(fig)
    assert "disturbed, $d_{i,1} = 0.5$ m/s" in first and "coincide" not in first
    assert "undisturbed, $d_{i,2} = 0$" in second
    # The second coordinate is the same under every scheme (to the solver's
    # tolerance): drawn once, and said so with the difference measured.
    x = {s: np.asarray(sol.actions)[..., 1] for s, sol in sensor_runs.items()}
    gap = max(np.max(np.abs(v - x["disturbance_free"])) for v in x.values())
    assert 0 < gap < 1e-6 and f"largest difference {gap:.1e} m" in second
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes[0].get_lines()) == 15 and len(axes[2].get_lines()) == 5
    labels = [t.get_text() for leg in legends(fig) for t in leg.get_texts()]
    assert "every scheme, where they coincide" in labels
    # The dashed internal-model curves lie on top of the wide pale disturbance-free
    # ones, so that both stay visible where they meet.
    wide = [line for line in axes[0].get_lines() if line.get_linewidth() > 3]
    dashed = [line for line in axes[0].get_lines() if line.get_linestyle() == "--"]
    assert len(wide) == len(dashed) == 5
    assert min(line.get_zorder() for line in dashed) > max(line.get_zorder() for line in wide)
    assert all(line.get_alpha() < 1 for line in wide)

    # Schemes that differ in the second coordinate are all drawn.
    moved = dict(sensor_runs)
    moved["gradient_play"] = eqx.tree_at(
        lambda s: s.actions, moved["gradient_play"], moved["gradient_play"].actions + 0.1
    )
    fig = nx.plot_sensor(moved)
    assert "coincide" not in row_titles(fig)[1]
    assert len([ax for ax in fig.axes if ax.get_visible()][2].get_lines()) == 15


def test_short_runs_keep_one_time_axis(sensor_runs):
    short = {s: sol for s, sol in sensor_runs.items()}
    fig = nx.plot_sensor(short, split_at=100.0)  # beyond t1: no split
    assert len(fig.axes) == 2


@pytest.fixture(scope="module")
def osnr_runs():
    sc = nx.scenarios.get("osnr_full")
    return sc, {s: sc.simulate(s, t1=2.0, num_saves=401) for s in sc.schemes}


def test_osnr_figure_keeps_the_ne_lines_visible(osnr_runs):
    sc, runs = osnr_runs
    p = sc.params
    rest = np.asarray(sc.x_star) * 1.05
    fig = nx.plot_osnr(runs, np.asarray(p["n0"]), np.asarray(p["Gamma"]), rest_point=rest)
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 10  # one per channel
    ne = 10 * np.log10(np.asarray(nx.scenarios.osnr_ratio(sc.x_star[:, 0], p["n0"], p["Gamma"])))
    at_rest = 10 * np.log10(np.asarray(nx.scenarios.osnr_ratio(rest[:, 0], p["n0"], p["Gamma"])))
    for i, ax in enumerate(panels):
        black = [line for line in ax.get_lines() if line.get_color() == "k"]
        assert len(black) == 1 and np.isclose(black[0].get_ydata()[0], ne[i])
        grey = [line for line in ax.get_lines() if line.get_linestyle() == "-."]
        assert len(grey) == 1 and np.isclose(grey[0].get_ydata()[0], at_rest[i])
        low, high = ax.get_ylim()
        assert low < ne[i] < high
        assert ax.get_xlabel() in ("", "time $t$ (ms)")
    assert panels[-1].get_xlim()[1] == pytest.approx(0.2 * 1.05)  # 2 units of 100 µs


def test_osnr_legend_lists_exactly_what_is_drawn(osnr_runs):
    # Gradient play keeps oscillating: a band and its mean. The internal model
    # settles: its raw curve, and no band (before, a band that collapsed onto the
    # line was still in the legend, and two overlapping bands made a third colour).
    sc, runs = osnr_runs
    p = sc.params
    fig = nx.plot_osnr(runs, np.asarray(p["n0"]), np.asarray(p["Gamma"]))
    (legend,) = fig.legends
    patches = [h for h in legend.legend_handles if isinstance(h, Patch)]
    labels = [t.get_text() for t in legend.get_texts()]
    assert len(patches) == 1 and "gradient play" in labels[1] and "min-max" in labels[1]
    assert not any("internal model" in t and "min-max" in t for t in labels)
    band = to_rgba(_plot.SCHEME_COLORS["gradient_play"])[:3]
    for ax in (ax for ax in fig.axes if ax.get_visible()):
        fills = [c for c in ax.collections if isinstance(c, PolyCollection)]
        assert [tuple(np.round(f.get_facecolor()[0][:3], 6)) for f in fills] == [
            tuple(np.round(band, 6))
        ]
        im = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
        assert len(im) == 1 and len(im[0].get_xdata()) == 401  # raw, every save


def test_log_limits_come_from_the_data():
    err = np.concatenate([[0.0, 1e-300], np.logspace(-1, -12, 998)])
    low, high = _plot.log_limits(err)
    assert 1e-13 < low < 1e-12 and high == pytest.approx(0.2)
    # Values below the round-off floor (eps times the largest) do not count, however
    # many: the 1e-300 that stands for an error of exactly 0, say.
    low, _ = _plot.log_limits(np.concatenate([np.full(10, 1e-300), np.ones(10)]))
    assert low == 0.5
    assert _plot.log_limits(np.zeros(3), [np.nan]) is None


def test_ne_error_figure_is_on_a_log_axis_from_the_data(sensor_runs):
    panel = _plot.ErrorPanel("sensor", sensor_runs, "s", 1.0, "m")
    osnr = {s: eqx.tree_at(lambda r: r.ne_error, sol, sol.ne_error.at[0].set(0.0))
            for s, sol in sensor_runs.items()}
    fig = _plot.plot_ne_errors(
        [panel, _plot.ErrorPanel("osnr", osnr, "ms", 0.1, "mW")], threshold=1e-3
    )
    first, second = [ax for ax in fig.axes if ax.get_visible()]
    assert first.get_yscale() == "log" and first.get_xlabel() == "time $t$ (s)"
    assert second.get_xlabel() == "time $t$ (ms)" and second.get_xlim()[1] == pytest.approx(6.0)
    assert "(mW)" in second.get_ylabel()
    # The errors exactly 0 at t = 0 do not stretch the axis: it starts just below the
    # smallest positive error.
    errors = np.concatenate([np.asarray(s.ne_error) for s in osnr.values()])
    smallest = errors[errors > 0].min()
    low, high = second.get_ylim()
    assert smallest / 10 < low < smallest and high > errors.max()
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == [_plot.SCHEME_LABELS[s] for s in sensor_runs] + ["check threshold 0.001"]


def test_osnr_figures_plot_the_simulation_unit_in_ms():
    # omega_i = 2 pi i per time unit is f_i = 10 i kHz: the unit is 100 µs = 0.1 ms.
    sc = nx.scenarios.get("osnr_full")
    assert sc.params["time_unit"] == "100 us"
    assert np.allclose(np.asarray(sc.params["omegas"]) / (2 * np.pi), np.arange(1, 11))
    assert _plot.time_axis("osnr_partial") == ("ms", 0.1)
    assert _plot.time_axis("sensor_force_full") == ("s", 1.0)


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


def synthetic_batch(final, *, step, start_at_zero=True, n=4, T=41):
    """A `MonteCarloResult` by hand: `n` trajectories whose NE error decays from 0.1
    (the same peak for all) to `final` (one value per trajectory), exactly 0 at t = 0
    when `start_at_zero`."""
    import diffrax

    ts = np.linspace(0.0, 10.0, T)
    final = np.asarray(final, float)
    err = 0.1 * (final[:, None] / 0.1) ** (ts[None, :] / ts[-1])
    if start_at_zero:
        err[:, 0] = 0.0
    settle = np.full(n, ts[1 + np.argmax(err[0, 1:] < 1e-3)])
    return nx.MonteCarloResult(
        w0=np.zeros((n, 2, 1)), final_ne_error=final, settling_time=settle,
        peak_ne_error=np.full(n, 0.1), final_consensus_error=np.zeros(n),
        final_actions=np.full((n, 2, 1), 0.25), lambda2=np.full(n, np.nan),
        result=np.full(n, int(diffrax.RESULTS.successful._value)), outcome=np.zeros(n, int),
        ts=ts, envelope=np.stack([err.min(0), np.exp(np.log(np.maximum(err, 1e-300)).mean(0)),
                                  err.max(0)]),
        worst_ne_error=err[np.argmax(final)], ne_error=None, tol=1e-3, method="batched",
        graphs=None, graph_key=None, wall_time=0.0, step=step,
    )


def test_montecarlo_notes_do_not_report_round_off_as_a_finding():
    # Final errors of 1e-16 to 7e-16 (an OSNR batch from the NE): an 81 % spread of
    # round-off, far below the solver tolerance.
    tiny = synthetic_batch([1.4e-16, 3e-16, 5e-16, 7.3e-16], step=dict(rtol=1e-6, atol=1e-6))
    notes = " ".join(tiny.remarks())
    assert "below the solver tolerance (atol + rtol max|x(t1)| = 1e-06 + 1e-06 x 0.25" in notes
    assert "final_ne_error" not in notes and "varies most" not in notes
    assert "No output varies with w(0) beyond what the run resolves" in notes
    assert tiny.resolution()[0] == pytest.approx(1e-6 + 1e-6 * 0.25)
    # The exact linear path resolves down to round-off: a spread of 1e-9 is one.
    real = synthetic_batch([2.0e-8, 2.2e-8, 2.4e-8, 2.6e-8], step=None)
    notes = " ".join(real.remarks())
    assert "varies by 6e-09 < tol = 0.001" in notes and "not resolved" not in notes
    assert real.resolution()[1].startswith("round-off")
    assert "The output that varies most with w(0) is final_ne_error" in notes


def test_montecarlo_envelope_axis_ignores_the_exact_zero_at_the_start(tmp_path):
    from matplotlib.figure import Figure

    from nejax._cli.montecarlo_cli import plotted

    batch = synthetic_batch([1e-12, 2e-12, 3e-12, 4e-12], step=None)
    ax = Figure().subplots()
    batch.plot_envelope(ax)
    low, high = ax.get_ylim()  # the error is exactly 0 at t = 0, then 1e-12 to 0.1
    assert 1e-13 < low < 1e-12 and 0.1 < high < 1.0
    # `nejax montecarlo` plots OSNR times in ms (the simulation's unit is 100 µs).
    shown, unit = plotted(batch, "osnr_full")
    assert unit == "ms" and shown.ts[-1] == pytest.approx(1.0)
    assert shown.settling_time[0] == pytest.approx(0.1 * batch.settling_time[0])
    assert plotted(batch, "sensor_velocity_full") == (batch, "s")
