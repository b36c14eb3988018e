"""nejax keeps a process under the system's limit on memory maps (`vm.max_map_count`):
XLA maps every compiled program's code, and at the limit the process dies of a
segmentation fault. Past `memory_maps.HIGH` of the limit nejax lets go of its least
recently used programs, down to `memory_maps.LOW` of it (`nejax._core.program`).

The tests set the two marks a few programs above the count at their start, after
letting go of every program compiled before (which only makes those build again)."""

import jax.numpy as jnp
import numpy as np
import pytest

import nejax as nx
from nejax._core import memory_maps, program as _program


pytestmark = pytest.mark.skipif(
    memory_maps.map_count() is None or memory_maps.map_limit() is None,
    reason="the system does not count memory maps (not Linux)",
)

def _game(k):
    """A game of its own for each `k` (a constant in the cost): its own programs."""

    def cost(i, x):
        return (1.0 + 0.1 * k) * x[i, 0] ** 2 + 0.3 * x[i, 0] * jnp.sum(x[:, 0])

    return nx.Game(cost, num_agents=2)


# Made once: a game made again is a new function, and so new programs.
GAMES = {k: _game(k) for k in range(5)}
NEWTON = "nejax.nash_equilibrium.newton"


def _solve(k):
    """Game `k`'s Nash equilibrium: one program per game, quick to build."""
    return np.asarray(GAMES[k].nash_equilibrium())


def _traces():
    return sum(s.traces + s.loaded for s in _program.statistics().values())


def _marks(monkeypatch, high, low):
    limit = memory_maps.map_limit()
    monkeypatch.setattr(memory_maps, "HIGH", high / limit)
    monkeypatch.setattr(memory_maps, "LOW", low / limit)


@pytest.fixture
def clean(monkeypatch):
    """No program compiled, and the maps of one game's programs measured."""
    monkeypatch.setattr(_program, "_warned_foreign", [False])
    _solve(0)  # the first program of a process also maps XLA's runtime: not counted
    _program.release_programs()
    start = memory_maps.map_count()
    first = _solve(1)
    one = memory_maps.map_count() - start
    assert one > 50, f"one game's programs took {one} memory maps"
    return start, one, first


def test_the_least_recently_used_programs_are_released(monkeypatch, clean):
    start, one, first = clean
    _solve(2)
    _solve(3)
    _solve(1)  # used again: now the most recent of the three
    _marks(monkeypatch, high=start + 3.5 * one, low=start + 2.5 * one)
    released = {name: s.released for name, s in _program.statistics().items()}
    with pytest.warns(RuntimeWarning) as caught:
        _solve(4)  # 4 games' programs > HIGH: games 2 and 3 go, the oldest
    message = str(caught[0].message)
    assert "vm.max_map_count" in message and "the process crashes" in message
    assert "released the 2 least recently used of nejax's compiled programs" in message
    now = {name: s.released for name, s in _program.statistics().items()}
    assert now[NEWTON] - released[NEWTON] == 2
    assert memory_maps.map_count() <= start + 2.5 * one + 0.5 * one
    # Game 1 was kept: nothing is built for it. Game 2 is built again.
    traces = _traces()
    assert np.array_equal(_solve(1), first)
    assert _traces() == traces
    _solve(2)
    assert _traces() == traces + 1


def test_a_released_program_gives_the_same_result(clean):
    # Built again, the same program: the same equilibrium, bit for bit.
    _, _, first = clean
    assert _program.release_programs() >= 1
    assert np.array_equal(_solve(1), first)


def test_releasing_all_returns_the_maps(clean):
    start, one, _ = clean
    _solve(2)
    before = memory_maps.map_count()
    count = _program.release_programs()
    assert count >= 2
    assert all(p.num_compiled == 0 for p in _program._REGISTRY.values())
    assert memory_maps.map_count() <= before - 1.5 * one


def test_maps_held_by_other_programs_are_named(monkeypatch, clean):
    start, one, _ = clean
    # Marks below what the libraries alone hold: releasing every nejax program
    # cannot get there, and the warning says whose maps are left.
    _marks(monkeypatch, high=100, low=50)
    with pytest.warns(RuntimeWarning) as caught:
        _solve(2)
    messages = [str(w.message) for w in caught]
    assert any("They belong to other compiled programs" in m and "jax.clear_caches()" in m
               for m in messages), messages
    # Said once per process.
    with pytest.warns(RuntimeWarning) as caught:
        _solve(3)
    assert not any("They belong to other" in str(w.message) for w in caught)


def test_without_a_map_count_nothing_is_released(monkeypatch, clean):
    monkeypatch.setattr(memory_maps, "map_count", lambda: None)
    _marks(monkeypatch, high=0, low=0)
    released = sum(s.released for s in _program.statistics().values())
    _solve(2)
    assert sum(s.released for s in _program.statistics().values()) == released
