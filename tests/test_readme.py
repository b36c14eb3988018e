"""Every ```python block of README.md runs, in order and in one namespace (later
blocks build on the quickstart's `game`, `agents` and `graph`), and does what README
says it does, numbers included."""

import pathlib
import re

import jax
import numpy as np
import pytest


README = pathlib.Path(__file__).parents[1] / "README.md"
TEXT = README.read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, flags=re.S)

_namespace: dict = {}
_done: list[int] = []


def run_through(k: int) -> dict:
    """The namespace after README's blocks 0..k (each run once per process, in order;
    under pytest-xdist a worker runs the blocks before `k` itself)."""
    while len(_done) <= k:
        i = len(_done)
        # README's quickstart cost broadcasts `x[i] - x`, as users write it; the suite
        # otherwise forbids implicit rank promotion.
        with jax.numpy_rank_promotion("allow"):
            exec(compile(BLOCKS[i], f"README.md python block {i}", "exec"), _namespace)
        _done.append(i)
    return _namespace


def says(text: str) -> bool:
    """README states `text` (with README's minus sign for a negative number)."""
    return text.replace("-", "\N{MINUS SIGN}") in TEXT or text in TEXT


def test_every_python_block_is_checked():
    # One test below per block: a new block needs its own checks.
    assert len(BLOCKS) == len(CHECKS), (
        f"README.md has {len(BLOCKS)} python blocks but tests/test_readme.py checks "
        f"{len(CHECKS)}; add a test for the new one."
    )


def sci(value: float) -> str:
    """`value` as README writes it: 2.9e-5, 1.2e-2."""
    return f"{value:.1e}".replace("e-0", "e-").replace("e+00", "")


def test_quickstart_runs_and_reaches_the_ne():
    ns = run_through(0)
    sol, x_star = ns["sol"], ns["x_star"]
    assert sol.status == "successful"
    # "x(150) ≈ x_star despite the disturbance", "‖x(150) − x*‖ = 2.9e-5, from
    # ‖x(0) − x*‖ = 1.0"
    np.testing.assert_allclose(np.asarray(sol.actions[-1]), np.asarray(x_star), atol=1e-4)
    final, start = float(sol.ne_error[-1]), float(sol.ne_error[0])
    assert final < 1e-4 and float(sol.ts[-1]) == 150.0
    assert says(f"‖x(150) − x*‖ = {sci(final)}, from ‖x(0) − x*‖ = {start:.1f}")
    # "at t = 60 the error is still 1.2e-2": on the same trajectory.
    at_60 = float(np.interp(60.0, np.asarray(sol.ts), np.asarray(sol.ne_error)))
    assert says(f"at t = 60\nthe error is still {sci(at_60)}") or says(
        f"at t = 60 the error is still {sci(at_60)}"
    )
    # "decays as e^{−0.0667 t}": the rate `nx.certify` proves (block 2 checks it there).
    assert says("decays as e^{-0.0667 t}")


def test_nejax_quickstart_runs_readmes_example():
    # "`nejax quickstart` runs exactly this": the same horizon (the rest of the
    # example is written out in `nejax._cli.cli._quickstart`).
    from nejax._cli import cli as _cli

    t1 = float(re.search(r"t1=([0-9.]+)", BLOCKS[0]).group(1))
    quickstart = _cli.build_parser().commands["quickstart"]
    assert quickstart.get_default("t1") == t1


def test_nejax_quickstart_says_that_it_compiles(capsys, tmp_path, monkeypatch):
    from nejax._cli import cli as _cli

    # An empty cache folder: the first run compiles (a filled one loads the programs
    # stored there and compiles nothing).
    monkeypatch.setenv("NEJAX_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("NEJAX_NO_CACHE", raising=False)
    with jax.numpy_rank_promotion("allow"):  # README's cost broadcasts `x[i] - x`
        assert _cli.main(["quickstart", "--t1", "5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("quickstart: README's example") and "t1 = 5" in lines[0]
    # Each compilation is announced before it starts, the times after.
    said = [k for k, line in enumerate(lines) if "compiling the closed loop" in line]
    done = [k for k, line in enumerate(lines) if line.startswith("quickstart: compiled in")]
    result = [k for k, line in enumerate(lines) if line.startswith("x* =")]
    assert said and done and result and said[0] < done[0] < result[0]
    assert "||x(t1) - x*||" in lines[-1] and "(successful)" in lines[-1]


def test_scenario_block_gives_a_ready_scenario():
    ns = run_through(1)
    nx, sc = ns["nx"], ns["scenario"]
    # "game, agents per scheme, graph, x0, w0, ..."
    assert sc.name == "osnr_partial"
    assert isinstance(sc.game, nx.Game) and sc.game.num_agents == 10
    assert set(sc.agents) == set(sc.schemes) == {"gradient_play", "internal_model"}
    assert isinstance(sc.graph, nx.Graph)
    assert sc.x0.shape == (10, 1) and sc.w0.shape == (10, 3)


def test_beyond_the_paper_block_gives_what_readme_says():
    ns = run_through(2)
    report, mc, summary, tuned = ns["report"], ns["mc"], ns["summary"], ns["tuned"]

    # certify: the paper's condition fails, the spectrum proves global convergence.
    assert not report.condition_holds and report.exact
    assert says(f"margin -{abs(report.condition_margin):.1f}")
    assert report.stable and report.global_verdict
    assert says(f"rate {report.rate:.4f}") and says(f"e^{{-{report.rate:.4f} t}}")
    assert "verdict" in str(report)

    # montecarlo: 1000 trajectories, every one successful and settled, at t ~ 97.
    assert summary is not mc.summary  # a summary object, not the bound method
    assert summary.num_trajectories == 1000 and says("all 1000")
    assert summary.fraction_converged == 1.0 and summary.num_failed == 0
    assert summary.status_counts == {"successful": 1000}
    assert mc.tol == 1e-3 and says("`tol = 1e-3`")
    settle = summary.quantiles["settling_time"]
    assert says(f"{settle[0]:g} to {settle[-1]:g} on the save grid")
    assert abs(float(np.median(mc.settling_time)) - 97) <= 1 and says("t ≈ 97")

    # tune: the held-out ISE before and after, and the improvement.
    before, after = float(tuned.validation_before), float(tuned.validation_after)
    assert int(tuned.validation_failures_after) == 0
    assert says(f"from {before:.2f} to {after:.2f} ({100 * float(tuned.improvement):.1f} %)")
    assert says("40 Adam steps") and len(tuned.loss_history) == 40


CHECKS = (
    test_quickstart_runs_and_reaches_the_ne,
    test_scenario_block_gives_a_ready_scenario,
    test_beyond_the_paper_block_gives_what_readme_says,
)


@pytest.fixture(autouse=True, scope="module")
def _free_namespace():
    yield
    _namespace.clear()
    _done.clear()
