"""The work-precision baselines (`benchmarks/baselines.py`) against nejax: their
generated right-hand sides equal `ClosedLoop.vector_field` to 1e-13 (relative) on
random states, and the compiled Tsit5 / RK4 integrators reach the reference solution.

numba is part of the `dev` install, so the suite always runs these (an import error
without it, not a skip). The right-hand sides of all problems are checked as Python
(the source numba compiles); one problem is compiled and integrated (numba compile
times would otherwise dominate).
"""

from pathlib import Path
import sys

import numba  # noqa: F401
import numpy as np
import pytest


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import baselines  # noqa: E402
import wp_problems  # noqa: E402


_BUILT = {}


def _problem(name):
    if name not in _BUILT:
        if name == "random":
            _BUILT[name] = wp_problems.random_game(sample_monotonicity=False)
        else:
            _BUILT[name] = wp_problems.get(name)
    return _BUILT[name]


@pytest.mark.parametrize("name", wp_problems.PROBLEMS)
def test_rhs_matches_vector_field(name):
    problem = _problem(name)
    check = wp_problems.check_rhs(problem, num=3, seed=1, compiled=False)
    assert check["max_relative_difference"] < 1e-13, check
    assert check["max_dropped_entry"] == 0.0, check
    y = wp_problems.random_flat_states(problem, 1, seed=2)[0]
    state = wp_problems.unpack_to_template(problem, y, problem.template())
    np.testing.assert_array_equal(wp_problems.pack(problem, state), y)


def test_random_game_equilibrium():
    data = wp_problems.random_game_data()
    x_star = _problem("random").x_star
    assert np.max(np.abs(wp_problems.random_game_pseudo_gradient(data, x_star))) < 1e-12


def test_compiled_integrators_converge():
    """Compiled rhs equals nejax; Tsit5 at a tight tolerance and RK4 at a small step
    agree at t = t_acc / 4; the saved NE error at the end is the final state's."""
    problem = _problem("sensor1")
    check = wp_problems.check_rhs(problem, num=2, seed=3)
    assert check["max_relative_difference"] < 1e-13, check
    Y0 = problem.initial_states(problem.sample_w(2, seed=3))
    t_end = problem.t_acc / 4
    tight = baselines.run("tsit5", problem, Y0, t_end, 5, rtol=1e-11, atol=1e-11)
    loose = baselines.run("tsit5", problem, Y0, t_end, 5, rtol=1e-5, atol=1e-5)
    rk4 = baselines.run("rk4", problem, Y0, t_end, 5, dt=t_end / 200)
    for out in (tight, loose, rk4):
        assert np.all(out["status"] == 0)
    assert np.max(np.abs(rk4["x"] - tight["x"])) < 1e-8
    assert 0 < np.max(np.abs(loose["x"] - tight["x"])) < 1e-3
    x_star = np.asarray(problem.x_star).reshape(-1)
    np.testing.assert_allclose(
        tight["ne"][:, -1], np.linalg.norm(tight["x"] - x_star, axis=1), rtol=1e-12
    )
