"""`nejax reproduce` end to end on two small scenarios, and its failure paths."""

import json

import numpy as np
import pytest

import nejax
from nejax._cli import cli as _cli
import nejax._experiments.scenarios


SCHEME_KEYS = {"t1", "final_actions", "final_ne_error", "tail_fluctuation", "status"}


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    code = _cli.main(
        ["reproduce", "--out", str(out), "--only", "sensor_velocity_full", "osnr_full"]
    )
    return code, out


def test_files_and_json_shape(reproduced, capsys):
    code, out = reproduced
    assert code == 0
    for name in ("sensor_velocity_full.png", "osnr_full.png", "sensor_velocity_full.pdf",
                 "osnr_full.pdf", "ne_error.png", "ne_error.pdf", "summary.json", "REPORT.md"):
        assert (out / name).stat().st_size > 1000, name
    assert (out / "sensor_velocity_full.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "osnr_full.pdf").read_bytes()[:5] == b"%PDF-"
    from PIL import Image

    with Image.open(out / "sensor_velocity_full.png") as image:  # 200 dpi
        assert abs(image.info["dpi"][0] - 200) < 1
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"nejax_version", "scenarios"}
    assert isinstance(summary["nejax_version"], str)
    assert set(summary["scenarios"]) == {"sensor_velocity_full", "osnr_full"}
    for name, entry in summary["scenarios"].items():
        extra = {"gradient_play_offset"} if name.startswith("osnr") else set()
        assert set(entry) == {"params", "ne", "graph", "runs"} | extra
        assert entry["graph"] is None  # full information
        assert isinstance(entry["params"], dict) and "K" in entry["params"]
        ne = np.asarray(entry["ne"])
        want = {"sensor_velocity_full": (5, 2), "osnr_full": (10, 1)}[name]
        assert ne.shape == want
        schemes = {"sensor_velocity_full": {"disturbance_free", "gradient_play", "internal_model"},
                   "osnr_full": {"gradient_play", "internal_model"}}[name]
        assert set(entry["runs"]) == schemes
        for run in entry["runs"].values():
            assert set(run) == SCHEME_KEYS
            assert np.asarray(run["final_actions"]).shape == want
            assert isinstance(run["final_ne_error"], float)
            assert isinstance(run["tail_fluctuation"], float)
            assert run["status"] == "successful"
            assert run["t1"] == entry["params"]["t1"]
    report = (out / "REPORT.md").read_text()
    assert "(sensor_velocity_full.png)" in report and "(osnr_full.png)" in report
    assert "FAIL" not in report
    # Each file mapped to its figure of the paper, each image shown once, deviations
    # listed, times labelled.
    assert "| Fig. 9 |" in report and "| Figs. 3 and 4 |" in report
    # The NE error of every scheme on a log axis, listed first.
    assert report.index("[ne_error.png]") < report.index("[sensor_velocity_full.png]")
    assert "## The NE error of every scheme" in report and "(ne_error.png)" in report
    assert report.count("![") == 3
    assert "## Deviations from the paper" in report and "2.6158" in report
    assert "- Time: " in report and "compiling" in report


def test_qualitative_results(reproduced):
    _, out = reproduced
    runs = json.loads((out / "summary.json").read_text())["scenarios"]
    sensor = runs["sensor_velocity_full"]["runs"]
    # gradient play settles at F(x) = d: x* + d / 2, an NE error of sqrt(5) / 4
    assert sensor["gradient_play"]["final_ne_error"] == pytest.approx(np.sqrt(5) / 4, abs=1e-6)
    ne = np.asarray(runs["sensor_velocity_full"]["ne"])
    np.testing.assert_allclose(
        np.asarray(sensor["gradient_play"]["final_actions"]) - ne, [[0.25, 0.0]] * 5, atol=1e-6
    )
    assert sensor["internal_model"]["final_ne_error"] < 1e-3
    assert sensor["disturbance_free"]["final_ne_error"] < 1e-3
    osnr = runs["osnr_full"]["runs"]
    assert osnr["gradient_play"]["tail_fluctuation"] > 1e-2
    assert osnr["gradient_play"]["final_ne_error"] > 1e-3
    assert osnr["internal_model"]["tail_fluctuation"] < 1e-6
    assert osnr["internal_model"]["final_ne_error"] < 1e-6


def test_report_says_why_gradient_play_sits_above_the_ne(reproduced):
    _, out = reproduced
    entry = json.loads((out / "summary.json").read_text())["scenarios"]["osnr_full"]
    offset = entry["gradient_play_offset"]
    # The claim: over the last period, gradient play's mean OSNR is above the NE's in
    # every channel, and mostly for the bias P0 of d_i: with the bias alone it rests
    # at x_bar, where F(x_bar) = P0 1 (full information).
    total, bias = np.asarray(offset["total_shift_db"]), np.asarray(offset["bias_shift_db"])
    assert np.all(total > 0) and np.all(bias > 0)
    np.testing.assert_allclose(total, bias + np.asarray(offset["tone_shift_db"]), atol=1e-12)
    assert np.all(np.abs(offset["tone_shift_db"]) < bias)
    assert offset["bias"] == entry["params"]["P0"] and offset["rest_point_status"] == "successful"
    sc = nejax._experiments.scenarios.get("osnr_full")
    rest = np.asarray(offset["rest_point"]).reshape(10, 1)
    F = np.asarray(nejax.pseudo_gradient(sc.game, rest))
    # (to 1e-3: at t1 the run still moves by its tail fluctuation, ~1e-5 mW)
    np.testing.assert_allclose(F, entry["params"]["P0"], atol=1e-3)
    report = (out / "REPORT.md").read_text()
    text = report[report.index("**Why gradient play's mean sits above the NE.**"):]
    lo, hi = min(offset["total_shift_db"]), max(offset["total_shift_db"])
    assert f"from the NE's by {lo:+.3f} to {hi:+.3f} dB in all" in text
    assert f"{offset['rest_point_ne_error']:.4f} mW" in text


def test_failing_scenario_exits_nonzero(tmp_path, capsys, monkeypatch):
    def broken(name, **kwargs):
        raise ValueError("`x0` must lie inside the cost's domain")

    monkeypatch.setattr(nejax._experiments.scenarios, "get", broken)
    code = _cli.main(["reproduce", "--out", str(tmp_path), "--only", "osnr_partial"])
    assert code == 1
    err = capsys.readouterr().err
    assert "nejax reproduce: FAILED" in err and "osnr_partial: ValueError" in err
    assert "## Failures" in (tmp_path / "REPORT.md").read_text()


_COUNT_CACHE = """
import collections, contextlib, io, sys
import jax
counts = collections.Counter()
jax.monitoring.register_event_listener(lambda event, **kw: counts.update([event]))
from nejax._cli.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    code = main(sys.argv[1:])
print(code, counts["/jax/compilation_cache/cache_misses"], counts["/jax/compilation_cache/cache_hits"])
"""


def test_a_second_reproduce_compiles_nothing(tmp_path):
    # The CLI turns JAX's persistent compilation cache on: the second process finds
    # every program of the first one there.
    import os
    import subprocess
    import sys

    env = dict(os.environ, NEJAX_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("NEJAX_NO_CACHE", None)
    env.pop("EQX_ON_ERROR", None)
    argv = ["reproduce", "--out", str(tmp_path / "out"), "--only", "sensor_velocity_full"]
    runs = []
    for _ in range(2):
        proc = subprocess.run(
            [sys.executable, "-c", _COUNT_CACHE, *argv], capture_output=True, text=True, env=env
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs.append([int(v) for v in proc.stdout.split()])
    (code1, misses1, _), (code2, misses2, hits2) = runs
    assert code1 == code2 == 0
    assert misses1 > 0  # the first run compiled (and stored) its programs
    # The second compiles nothing: it loads nejax's programs without tracing them
    # (so it also skips the small compilations that tracing them made) and finds
    # their executables in JAX's cache.
    assert misses2 == 0 and hits2 > 0
