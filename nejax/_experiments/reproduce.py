"""`nejax reproduce`: every comparison of the paper's Section VI, figures and numbers."""

import argparse
from collections.abc import Sequence
import json
import pathlib
import sys
import time
from typing import Any, Optional

import numpy as np

from .._core.progress import Stopwatch


FIGURE_TITLES = {
    "sensor_velocity_full": "Velocity-actuated robots, full information: AgentFullInfo vs GradDyn",
    "sensor_velocity_partial": "Velocity-actuated robots, partial information: AgentPartialInfo vs GradDynPartialInfo",
    "sensor_force_full": "Force-actuated robots, full information: doubleIntDynDist",
    "sensor_force_partial": "Force-actuated robots, partial information: doubleIntDynDistPart",
    "osnr_full": "OSNR game, full information: GradDyn vs AgentFullInfo",
    "osnr_partial": r"OSNR game, partial information over $G_c$: GradDynPartialInfo vs AgentPartialInfo",
}

# Each file and the figure(s) of the paper it stands for, with a caption.
PAPER_FIGURES = {
    "ne_error": ("not in the paper", "The NE error $\\|x(t) - x^*\\|$ (log scale) of "
                 "every scheme in every scenario run, one panel each: the paper's claim "
                 "as one number. The internal-model agents (dashed) go down to the "
                 "solver's accuracy; disturbed gradient play (dotted) keeps its offset "
                 "(sensor network) or its oscillation (OSNR). The dash-dot line is the "
                 "threshold of the check 'reaches the NE'."),
    "osnr_full": ("Figs. 3 and 4", "OSNR of each channel under gradient play (GradDyn, "
                  "Fig. 3) and the internal-model agents (AgentFullInfo, Fig. 4), both "
                  "disturbed by the pilot tones, full information. Gradient play's mean "
                  "sits above the NE: the grey dash-dot line is where it rests under the "
                  "disturbance's constant part $P^0$ alone (see the scenario's section)."),
    "osnr_graph": ("Fig. 5", "The random communication graph $G_c$ of the OSNR game."),
    "osnr_partial": ("Figs. 6 and 7", "OSNR of each channel under Laplacian-based "
                     "gradient play (GradDynPartialInfo, Fig. 6) and the internal-model "
                     "agents (AgentPartialInfo, Fig. 7) over $G_c$. Grey dash-dot line: "
                     "where gradient play rests under the disturbance's constant part "
                     "$P^0$ alone (see the scenario's section)."),
    "sensor_graph": ("Fig. 8", "The communication graph $G_c$ of the sensor network."),
    "sensor_velocity_full": ("Fig. 9", "Velocity-actuated robots, full information: "
                             "disturbance-free gradient play (wide pale line), disturbed gradient "
                             "play GradDyn (dotted) and AgentFullInfo (dashed)."),
    "sensor_velocity_partial": ("Fig. 10", "Velocity-actuated robots over $G_c$: "
                                "disturbance-free GradDynPartialInfo (wide pale line), disturbed "
                                "(dotted) and AgentPartialInfo (dashed)."),
    "sensor_force_full": ("Fig. 11", "Force-actuated robots, full information: "
                          "doubleIntDynDist (dashed) against gradient play with (dotted) "
                          "and without (wide pale line) the disturbance."),
    "sensor_force_partial": ("Fig. 12", "Force-actuated robots over $G_c$: "
                             "doubleIntDynDistPart (dashed) against gradient play with "
                             "(dotted) and without (wide pale line) the disturbance."),
}
# Said of every sensor figure: what each row shows.
SENSOR_ROWS = (
    " The disturbance acts on the first coordinate only (top row); the second "
    "coordinate (bottom row) is undisturbed and the same under every scheme, so it is "
    "drawn once (its row's title gives the largest difference between the schemes). "
    "The right-hand panels show where the schemes settle, on their own scale."
)
for _stem in PAPER_FIGURES:
    if _stem.startswith("sensor_") and _stem != "sensor_graph":
        PAPER_FIGURES[_stem] = (PAPER_FIGURES[_stem][0], PAPER_FIGURES[_stem][1] + SENSOR_ROWS)
# Where the sensor figures split their time axis, after the transient (the runs of
# more than 40 s split at 10 s by default).
SPLIT_AT = {"sensor_velocity_full": 2.0, "sensor_force_full": 6.0}

# What differs from the paper, and why.
DEVIATIONS = (
    "**OSNR parameters** ($a_i$, $b_i$, $c_i$, $n_i^0$, $P^0$, $\\Gamma$): the paper "
    "takes them from a reference whose numbers are not available; nejax uses the set of "
    "the documentation page \"The paper, in our words\" (`docs/paper-notes.md`; the "
    "values are in `summary.json` under `params`), chosen so that the NE is interior "
    "and F strongly monotone near it. OSNR values, hence the figures' scales, differ "
    "from the paper's.",
    "**OSNR graph**: the paper's random graph is not given; nejax draws "
    "`Graph.random(10, key=PRNGKey(30), edge_probability=0.35)`, whose "
    "$\\lambda_2 = 2.6136$ is the closest to the paper's 2.6158 over the seeds searched "
    "(0..199, p in 0.2..0.35).",
    "**Sensor graph**: the paper's random graph is not given either; nejax uses the "
    "ring 1-2-3-4-5-1 with chords 1-3 and 2-4 ($\\lambda_2 = 2$).",
    "**Line conventions**: one convention in every figure (solid, wide and pale: "
    "gradient play without disturbance, dotted: gradient play with it, dashed: the "
    "internal-model agents). The paper's text uses it for the velocity-actuated "
    "robots but calls the dotted lines 'the disturbance-free learning algorithm' for "
    "the force-actuated ones (Figs. 11-12).",
    "**OSNR drawing**: the pilot tones (10-100 kHz) oscillate far faster than a figure "
    "can show, so each channel gets its own panel and gradient play, which keeps "
    "oscillating, is drawn as its min-max band and mean over a 0.1 ms window (one "
    "period of the slowest tone); the internal-model agents, which settle, as raw "
    "curves (the paper plots raw curves for both).",
    "**Sensor drawing**: the disturbance-free run is a wide pale line under the "
    "others, so that the dashed internal-model curves stay visible where they reach "
    "it; the second coordinate, the same under every scheme, is drawn once; the time "
    "axis is split after the transient, the later part on its own scale.",
    "**Units and initial conditions** (not given in the paper): time in s and "
    "positions in m for the robots, starting at $x_i(0) = r_i / 2$ at rest; OSNR time "
    "in units of 100 µs ($\\omega_i = 2\\pi i$ per unit is $f_i = 10 i$ kHz; every "
    "figure of `nejax reproduce`, `nejax montecarlo` and `nejax tune` plots it in ms, "
    "while `t1` and the times in `summary.json` stay in the simulation's unit), "
    "powers in mW, $x_i(0) = 0.2$ mW; every "
    "observer starts with a zero disturbance estimate, $\\xi_i(0) = -K_i v_i^{r-1}(0)$.",
    "**Observer poles and horizons** (not given): $(-2, -2)$ for the robots, "
    "$(-30, -31, -32)$ for the OSNR channels; horizons long enough for the slowest "
    "closed-loop mode (see each scenario's docstring).",
    "**Gradient play** is simulated as the internal-model loop with $K_i = 0$ and "
    "$\\xi_i(0) = 0$, which is the same equation (tested against "
    "`internal_model=False` to 1e-10) and shares its compilation.",
)

# The paper's qualitative claims, as thresholds on the measured numbers.
SENSOR_OFFSET_MIN = 0.1  # gradient play's closed-form offset is sqrt(5) * 0.25 = 0.559
CONVERGED = 1e-3
OSNR_FLUCTUATION_MIN = 1e-3
OSNR_IM_FLUCTUATION_MAX = 1e-6


def _record(sol, t1: float) -> dict[str, Any]:
    from .scenarios import tail_fluctuation

    actions = np.asarray(sol.actions)
    finite = bool(np.all(np.isfinite(actions)))
    return {
        "t1": float(t1),
        "final_actions": actions[-1].tolist(),
        "final_ne_error": float(np.asarray(sol.ne_error)[-1]),
        "tail_fluctuation": tail_fluctuation(actions) if finite else float("nan"),
        "status": str(sol.status) if finite else f"{sol.status} (non-finite actions)",
    }


def _checks(name: str, runs: dict[str, dict]) -> list[tuple[str, bool]]:
    gp, im = runs["gradient_play"], runs["internal_model"]
    out = []
    if name.startswith("sensor"):
        out.append(
            (
                f"gradient play keeps an offset: final NE error {gp['final_ne_error']:.3g} "
                f"> {SENSOR_OFFSET_MIN}",
                gp["final_ne_error"] > SENSOR_OFFSET_MIN,
            )
        )
        free = runs["disturbance_free"]
        out.append(
            (
                f"disturbance-free gradient play reaches the NE: "
                f"{free['final_ne_error']:.3g} < {CONVERGED}",
                free["final_ne_error"] < CONVERGED,
            )
        )
    else:
        out.append(
            (
                f"gradient play keeps fluctuating: tail fluctuation "
                f"{gp['tail_fluctuation']:.3g} > {OSNR_FLUCTUATION_MIN}",
                gp["tail_fluctuation"] > OSNR_FLUCTUATION_MIN,
            )
        )
        out.append(
            (
                f"internal model stops fluctuating: tail fluctuation "
                f"{im['tail_fluctuation']:.3g} < {OSNR_IM_FLUCTUATION_MAX}",
                im["tail_fluctuation"] < OSNR_IM_FLUCTUATION_MAX,
            )
        )
    out.append(
        (
            f"internal model reaches the NE: final NE error {im['final_ne_error']:.3g} "
            f"< {CONVERGED}",
            im["final_ne_error"] < CONVERGED,
        )
    )
    return out


def _osnr_offset(scenario, solutions) -> dict[str, Any]:
    """Why gradient play's mean OSNR sits above the NE's, measured: gradient play run
    again with the constant part of $d_i$ alone (the tones off; the same compiled
    loop), where it rests at $\\bar x$; the OSNR shift that rest point makes, and what
    the tones add on top over the last period of the slowest tone (the time average of
    a nonlinear response is not the response at the average)."""
    from .scenarios import osnr_ratio

    p = scenario.params
    n0, Gamma = np.asarray(p["n0"]), np.asarray(p["Gamma"])

    def decibel(x):
        return 10 * np.log10(np.asarray(osnr_ratio(x, n0, Gamma)))

    w_bias = np.array(scenario.w0)
    w_bias[:, 1:] = 0.0  # w_i = (bias, tone, tone): the tones off
    bias = scenario.simulate("gradient_play", w0=w_bias)
    rest = np.asarray(bias.actions)[-1, :, 0]
    sol = solutions["gradient_play"]
    ts, x = np.asarray(sol.ts), np.asarray(sol.actions)[..., 0]
    last = (ts >= ts[-1] - 1.0) & (ts < ts[-1])  # one period of the slowest tone
    mean_db = decibel(x[last]).mean(axis=0)
    ne_db, rest_db = decibel(np.asarray(scenario.x_star)[:, 0]), decibel(rest)
    return {
        "bias": float(w_bias[0, 0]),
        "rest_point": rest.tolist(),
        "rest_point_status": str(bias.status),
        "rest_point_tail_fluctuation": float(
            np.max(np.ptp(np.asarray(bias.actions)[-max(2, len(ts) // 10):], axis=0))
        ),
        "rest_point_ne_error": float(np.linalg.norm(rest - np.asarray(scenario.x_star)[:, 0])),
        "ne_osnr_db": ne_db.tolist(),
        "rest_osnr_db": rest_db.tolist(),
        "mean_osnr_db": mean_db.tolist(),
        "bias_shift_db": (rest_db - ne_db).tolist(),
        "tone_shift_db": (mean_db - rest_db).tolist(),
        "total_shift_db": (mean_db - ne_db).tolist(),
    }


def _offset_text(offset: dict) -> str:
    """The paragraph of REPORT.md that says why gradient play's mean sits above the NE."""

    def span(key):
        v = np.asarray(offset[key])
        return f"{v.min():+.3f} to {v.max():+.3f} dB"

    return (
        "**Why gradient play's mean sits above the NE.** The pilot-tone disturbance "
        "$d_i = P^0[1 + m_i \\sin(\\omega_i t)]$ has a constant part "
        f"$P^0$ = {offset['bias']:g} (mW per 100 µs), which gradient play does not "
        "cancel. Run with that part alone (the tones off, the same loop), gradient play "
        "rests at $\\bar x$ (with full information $F(\\bar x) = P^0 \\mathbf 1$ "
        "there), "
        f"$\\|\\bar x - x^*\\|$ = {offset['rest_point_ne_error']:.4f} mW (status "
        f"{offset['rest_point_status']}, tail fluctuation "
        f"{offset['rest_point_tail_fluctuation']:.1e} mW), where the OSNRs differ from "
        f"the NE's by {span('bias_shift_db')}: the sensor network's offset, here from "
        "the tones' bias. The tones act on top through the nonlinear cost (the time "
        "average of a nonlinear response is not the response at the average): over "
        "the last 0.1 ms the mean OSNR differs from that at $\\bar x$ by "
        f"{span('tone_shift_db')}, and from the NE's by {span('total_shift_db')} in all."
    )


def _figure_stems(name: str, has_graph: bool) -> list[str]:
    """The file stems of a scenario's figures: its own, then its graph's."""
    if not has_graph:
        return [name]
    return [name, "osnr_graph" if name.startswith("osnr") else "sensor_graph"]


def _figure_job(name, scenario, solutions, out: pathlib.Path, rest_point=None) -> tuple:
    """The arguments of `_figures` as numpy data, which pickles cheaply (the scenario
    itself holds the user's cost closures, which do not pickle)."""
    import jax

    def host(tree):
        return jax.tree_util.tree_map(np.asarray, tree)

    osnr = None
    if name.startswith("osnr"):
        osnr = (np.asarray(scenario.params["n0"]), np.asarray(scenario.params["Gamma"]),
                rest_point)
    return name, host(solutions), osnr, scenario.graph, out


def _figures(name, solutions, osnr, graph, out: pathlib.Path) -> list[str]:
    """Write the scenario's figure (and its graph's) as PNG and PDF; returns the file
    stems. `osnr` is `(n0, Gamma, rest_point)` for the OSNR scenarios, else None."""
    import matplotlib

    matplotlib.use("Agg")
    from .plot import plot_graph, plot_osnr, plot_sensor, save_figure

    title = FIGURE_TITLES.get(name, name)
    if osnr is not None:
        n0, Gamma, rest = osnr
        fig = plot_osnr(
            solutions, n0, Gamma, title=title, rest_point=rest,
            rest_label="OSNR where gradient play rests\nunder the bias $P^0$ of $d_i$ "
            "alone\n(tones off)",
        )
    else:
        unit = "m/s" if "velocity" in name else "m/s$^2$"
        fig = plot_sensor(
            solutions, title=title, split_at=SPLIT_AT.get(name), disturbance_unit=unit
        )
    stems = _figure_stems(name, graph is not None)
    save_figure(fig, out, name)
    if graph is not None:
        label = "Random communication graph $G_c$" if osnr is not None else "Sensor graph $G_c$"
        save_figure(plot_graph(graph, title=label), out, stems[1])
    return stems


def _error_panel(name, solutions):
    """The NE-error panel of scenario `name`: only the times and errors travel."""
    import types

    from .plot import ErrorPanel, time_axis

    unit, scale = time_axis(name)
    runs = {
        s: types.SimpleNamespace(ts=np.asarray(sol.ts), ne_error=np.asarray(sol.ne_error))
        for s, sol in solutions.items()
    }
    return ErrorPanel(name, runs, unit, scale, "mW" if name.startswith("osnr") else "m")


def _error_figure(panels, out: pathlib.Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    from .plot import plot_ne_errors, save_figure

    fig = plot_ne_errors(
        panels, threshold=CONVERGED,
        title=r"NE error $\|x(t) - x^*\|$: the internal model reaches $x^*$, "
        "gradient play does not",
    )
    save_figure(fig, out, "ne_error")
    return ["ne_error"]


def _import_plotting() -> None:
    import matplotlib

    matplotlib.use("Agg")
    from . import plot as _plot  # noqa: F401


class _FigureProcess:
    """Draws the figures in a second process while the next scenario compiles and
    runs, on the other core (in a warm `nejax reproduce` the figures took 7.6 of 17 s
    before). Falls back to drawing here if the process fails."""

    def __init__(self):
        import concurrent.futures
        import multiprocessing

        # `spawn`: forking a process that runs XLA's threads is unsafe.
        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn")
        )
        self._jobs: dict[str, tuple] = {}
        self._futures: dict[str, Any] = {}
        try:  # start the process and its imports now, while the first scenario runs
            self._pool.submit(_import_plotting)
        except RuntimeError:
            pass

    def submit(self, job: tuple, function=None, name: Optional[str] = None) -> None:
        """Draw `function(*job)` (default `_figures`), reported under `name` (default
        `job[0]`, the scenario)."""
        function = _figures if function is None else function
        name = job[0] if name is None else name
        self._jobs[name] = (function, job)
        try:
            self._futures[name] = self._pool.submit(function, *job)
        except RuntimeError:  # the pool broke or cannot start a process
            self._futures[name] = None

    def wait(self) -> dict[str, Optional[BaseException]]:
        """Every submitted scenario's error while drawing, or None."""
        import concurrent.futures.process

        errors = {}
        for name, future in self._futures.items():
            try:
                if future is None:
                    raise concurrent.futures.process.BrokenProcessPool
                future.result()
                errors[name] = None
            except concurrent.futures.process.BrokenProcessPool:
                try:
                    function, job = self._jobs[name]
                    function(*job)
                    errors[name] = None
                except Exception as error:  # noqa: BLE001 - reported by the caller
                    errors[name] = error
            except Exception as error:  # noqa: BLE001 - reported by the caller
                errors[name] = error
        self._pool.shutdown()
        return errors


def run_reproduce(args: argparse.Namespace) -> int:
    """Run `nejax reproduce`: simulate the chosen scenarios, write figures,
    `summary.json` and `REPORT.md` into `args.out`.

    **Returns:** 0 when every scenario ran and matched the paper's qualitative
    claims, 1 otherwise (2 for an unknown scenario name).
    """
    from .. import __version__
    from .scenarios import NAMES

    start = time.perf_counter()
    names = list(NAMES) if not args.only else list(dict.fromkeys(args.only))
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        print(
            f"nejax reproduce: unknown scenario(s) {', '.join(unknown)}; choose from "
            f"{', '.join(NAMES)}.",
            file=sys.stderr,
        )
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"nejax_version": __version__, "scenarios": {}}
    report: dict[str, dict] = {}
    failures: list[str] = []
    drawing = _FigureProcess()
    panels = []  # of the NE-error figure, one per scenario that ran
    for k, name in enumerate(names, 1):
        print(f"[{k}/{len(names)}] {name}", flush=True)
        try:
            _reproduce_scenario(name, out, summary, report, failures, drawing, panels)
        except Exception as error:  # noqa: BLE001 - reported, then the exit code says so
            failures.append(f"{name}: {type(error).__name__}: {error}")
            print(f"    FAILED: {type(error).__name__}: {error}", file=sys.stderr, flush=True)
    overview = _finish_figures(drawing, panels, out, failures)
    total = time.perf_counter() - start
    (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=True))
    (out / "REPORT.md").write_text(
        _report_markdown(summary, report, failures, total, overview)
    )
    print(f"wrote {out / 'summary.json'} and {out / 'REPORT.md'} in {total:.1f} s")
    if failures:
        print("nejax reproduce: FAILED:\n  " + "\n  ".join(failures), file=sys.stderr)
        return 1
    return 0


def _reproduce_scenario(
    name: str, out: pathlib.Path, summary: dict, report: dict, failures: list,
    drawing: "_FigureProcess", panels: list,
) -> None:
    """Simulate scenario `name`'s schemes, check them and submit its figures; fills in
    `summary`, `report`, `failures` and `panels` as it goes (so that what ran before
    an error is kept)."""
    from .scenarios import get

    t_start = time.perf_counter()
    watch = Stopwatch("    " + name, "the closed loop", stream=sys.stdout)
    with watch:
        scenario = get(name)
        solutions, runs = _run_schemes(name, scenario, failures)
        offset = _timed_offset(scenario, solutions) if name.startswith("osnr") else None
    summary["scenarios"][name] = _scenario_summary(scenario, runs, offset)
    checks = _checks(name, runs)
    failures.extend(f"{name}: check failed: {text}" for text, ok in checks if not ok)
    rest = None if offset is None else np.asarray(offset["rest_point"])
    drawing.submit(_figure_job(name, scenario, solutions, out, rest))
    panels.append(_error_panel(name, solutions))
    files = _figure_stems(name, scenario.graph is not None)
    extra = _largest_powers(scenario, solutions) if name.startswith("osnr") else {}
    seconds = time.perf_counter() - t_start
    report[name] = dict(
        checks=checks, files=files, seconds=seconds, compile_seconds=watch.compile_s,
        **extra,
    )
    print(
        f"    {name}: {seconds:.1f} s in all ({watch.compile_s:.1f} s compiling, "
        f"{watch.run_s:.1f} s simulating); figures "
        f"{', '.join(f + '.png/.pdf' for f in files)} drawn in the background",
        flush=True,
    )


def _run_schemes(name: str, scenario, failures: list) -> tuple[dict, dict]:
    """`(solutions, runs)`: every scheme of `scenario` simulated, and its record."""
    solutions, runs = {}, {}
    for scheme in scenario.schemes:
        t = time.perf_counter()
        sol = scenario.simulate(scheme)
        runs[scheme] = _record(sol, scenario.t1)
        solutions[scheme] = sol
        r = runs[scheme]
        print(
            f"    {scheme:<17} {r['status']:<12} final NE error "
            f"{r['final_ne_error']:.2e}  tail fluctuation "
            f"{r['tail_fluctuation']:.2e}  ({time.perf_counter() - t:.1f} s)",
            flush=True,
        )
        if r["status"] != "successful":
            failures.append(f"{name}/{scheme}: solver status {r['status']}")
    return solutions, runs


def _timed_offset(scenario, solutions) -> dict[str, Any]:
    """`_osnr_offset`, with the time it took printed."""
    t = time.perf_counter()
    offset = _osnr_offset(scenario, solutions)
    print(
        f"    gradient play with the bias P0 alone rests "
        f"{offset['rest_point_ne_error']:.4f} mW from the NE "
        f"({time.perf_counter() - t:.1f} s)",
        flush=True,
    )
    return offset


def _scenario_summary(scenario, runs: dict, offset: Optional[dict]) -> dict[str, Any]:
    """A scenario's entry of `summary.json`."""
    graph = None
    if scenario.graph is not None:
        graph = {
            "adjacency": np.asarray(scenario.graph.adjacency).tolist(),
            "lambda2": float(np.asarray(scenario.graph.lambda2)),
        }
    entry = {
        "params": scenario.params,
        "ne": np.asarray(scenario.x_star).tolist(),
        "graph": graph,
        "runs": runs,
    }
    if offset is not None:
        entry["gradient_play_offset"] = offset
    return entry


def _largest_powers(scenario, solutions) -> dict[str, dict]:
    """OSNR: each scheme's largest total power over the run, and (partial
    information) the largest in any agent's estimate of the profile."""
    extra = {}
    extra["max_total_power"] = {
        s: float(np.max(np.sum(np.asarray(sol.actions), axis=(1, 2))))
        for s, sol in solutions.items()
    }
    if scenario.graph is not None:
        extra["max_estimated_power"] = {
            s: float(np.max(np.sum(np.asarray(sol.estimates), axis=(2, 3))))
            for s, sol in solutions.items()
        }
    return extra


def _finish_figures(drawing: "_FigureProcess", panels: list, out: pathlib.Path, failures: list) -> list[str]:
    """Submit the NE-error figure of every scenario that ran, wait for all figures and
    record their failures; returns the overview figures' stems."""
    overview = []
    if panels:
        drawing.submit((panels, out), _error_figure, name="ne_error")
        overview.append("ne_error")
    t_wait = time.perf_counter()
    for name, error in drawing.wait().items():
        if error is not None:
            failures.append(f"{name}: figures: {type(error).__name__}: {error}")
            print(f"    FAILED: {name} figures: {error}", file=sys.stderr, flush=True)
    print(f"figures done {time.perf_counter() - t_wait:.1f} s after the last scenario", flush=True)
    return overview


def _report_markdown(
    summary: dict,
    report: dict,
    failures: list[str],
    total: Optional[float],
    overview: Sequence[str] = (),
) -> str:
    """REPORT.md: the figures (the `overview` ones, drawn from every scenario, first),
    the deviations from the paper, and per scenario its figures, numbers and checks."""
    lines = [
        "# nejax reproduce: Romano & Pavel, Section VI",
        "",
        f"nejax {summary['nejax_version']}; wall time {total:.1f} s. `final NE error` is "
        "$\\|x(t_1) - x^*\\|$; `tail fluctuation` is the largest (max - min) of one "
        "action over the last 10 % of the run. Every figure is written as PNG (200 dpi) "
        "and PDF.",
        "",
    ]
    lines += _figure_table(summary, report, overview)
    lines += ["", "## Deviations from the paper", ""]
    lines += [f"- {text}" for text in DEVIATIONS]
    lines.append("")
    for stem in overview:
        figure, caption = PAPER_FIGURES.get(stem, ("", ""))
        lines += [
            "## The NE error of every scheme",
            "",
            f"![{caption}]({stem}.png)",
            "",
            f"*{stem}.png ({figure}): {caption}*",
            "",
        ]
    placed = set()
    for name, entry in summary["scenarios"].items():
        lines += _scenario_section(name, entry, report.get(name, {}), placed)
    if failures:
        lines.append("## Failures")
        lines.append("")
        lines += [f"- {f}" for f in failures]
        lines.append("")
    return "\n".join(lines)


def _figure_table(summary: dict, report: dict, overview: Sequence[str]) -> list[str]:
    """REPORT.md's table of figures, each once: the overview ones first."""
    lines = [
        "## Figures",
        "",
        "| file | paper | caption |",
        "|---|---|---|",
    ]
    shown = set()
    stems = list(overview) + [
        stem for name in summary["scenarios"] for stem in report.get(name, {}).get("files", [])
    ]
    for stem in stems:
        if stem in shown:
            continue
        shown.add(stem)
        figure, caption = PAPER_FIGURES.get(stem, ("", ""))
        lines.append(f"| [{stem}.png]({stem}.png), [pdf]({stem}.pdf) | {figure} | {caption} |")
    return lines


def _scenario_section(name: str, entry: dict, rep: dict, placed: set) -> list[str]:
    """REPORT.md's section of one scenario: its figures not `placed` yet (added to
    `placed`), its runs, powers (OSNR), gradient-play offset, checks and time."""
    lines = [f"## {name}: {FIGURE_TITLES.get(name, name)}", ""]
    for stem in rep.get("files", []):
        if stem in placed:
            continue
        placed.add(stem)
        figure, caption = PAPER_FIGURES.get(stem, ("", ""))
        lines.append(f"![{figure}: {caption}]({stem}.png)")
        lines.append("")
        lines.append(f"*{stem}.png ({figure} of the paper): {caption}*")
        lines.append("")
    if entry["graph"] is not None:
        lines.append(f"Graph: $\\lambda_2$ = {entry['graph']['lambda2']:.4f}.")
        lines.append("")
    lines.append("| scheme | t1 | final NE error | tail fluctuation | status |")
    lines.append("|---|---|---|---|---|")
    for scheme, r in entry["runs"].items():
        lines.append(
            f"| {scheme} | {r['t1']:g} | {r['final_ne_error']:.3e} | "
            f"{r['tail_fluctuation']:.3e} | {r['status']} |"
        )
    lines.append("")
    if "max_total_power" in rep:
        lines += _power_lines(entry, rep)
    if "gradient_play_offset" in entry:
        lines.append(_offset_text(entry["gradient_play_offset"]))
        lines.append("")
    for text, ok in rep.get("checks", []):
        lines.append(f"- {'PASS' if ok else 'FAIL'}: {text}")
    if "seconds" in rep:
        lines.append(
            f"- Time: {rep['seconds']:.1f} s in all, of which "
            f"{rep.get('compile_seconds', float('nan')):.1f} s compiling."
        )
    lines.append("")
    return lines


def _power_lines(entry: dict, rep: dict) -> list[str]:
    """OSNR: the largest total powers, real and estimated, against the budget P0."""
    lines = []
    powers = ", ".join(f"{s} {p:.3f}" for s, p in rep["max_total_power"].items())
    lines.append(
        f"Largest total power sum_i x_i(t) over the run (mW; P0 = "
        f"{entry['params']['P0']}): {powers}."
    )
    if "max_estimated_power" in rep:
        powers = ", ".join(
            f"{s} {p:.3f}" for s, p in rep["max_estimated_power"].items()
        )
        lines.append(
            f"Largest total power in any agent's estimate of the profile: {powers}."
        )
    over = [s for s, p in rep["max_total_power"].items() if p >= entry["params"]["P0"]]
    if over:
        est = rep.get("max_estimated_power", {})
        inside = est and all(p < entry["params"]["P0"] for p in est.values())
        lines.append(
            f"For {', '.join(over)} the real total power exceeds P0 during the "
            "transient, where the cost at the real powers is undefined; the agents "
            "evaluate their costs at their estimates only, which "
            + ("stay inside the domain." if inside else "do NOT all stay inside it.")
        )
    lines.append("")
    return lines
