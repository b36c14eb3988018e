"""Whether a game is quadratic: the property that makes every affine law's closed
loop affine, so that the exact tools and the linear Monte-Carlo path apply."""

import jax
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array
from .._core.program import program, run_now
from .game import Game, own_gradients


_AFFINE_RTOL = 1e-9


@program("nejax.gradient_second_difference")
def _gradient_second_difference(game: Game, draws: Array):
    y1, y2, v = draws[0], draws[1], draws[2]
    values = jax.vmap(lambda s: own_gradients(game, s))(
        jnp.stack([y1 + v, y1, y2 + v, y2])
    )
    return values[0] - values[1] - values[2] + values[3], jnp.max(jnp.abs(values))


def is_quadratic(game: Game, *, seed: int = 1234) -> bool:
    """Whether every agent's own gradient $\\nabla_i J_i$ is affine (the game is
    quadratic), so that the closed loop is affine.

    The same test as `nejax._loop.linear.is_affine`, on the part of the closed loop that can
    be nonlinear: the second difference $g(y_1 + v) - g(y_1) - g(y_2 + v) + g(y_2)$ of
    the own gradients $g$ at random stacked profiles (standard normal draws of numpy's
    generator seeded with `seed`) is zero (to `1e-9` of the largest $|g|$) for an
    affine $g$ and non-zero with probability one otherwise. Non-finite values (a cost
    evaluated outside its domain) count as not quadratic. Needs concrete game
    parameters.
    """
    shape = (3, game.num_agents, game.num_actions)
    draws = np.random.default_rng(seed).standard_normal(shape)
    # The game is static data: evaluated now, also inside a caller's jit.
    diff, size = run_now(_gradient_second_difference, game, draws)
    diff, size = np.asarray(diff), np.asarray(size)
    if not (np.all(np.isfinite(diff)) and np.isfinite(size)):
        return False
    return bool(
        np.max(np.abs(diff), initial=0.0) <= _AFFINE_RTOL * max(1.0, float(size))
    )
