"""Losses on one simulated `Solution`: functionals of the NE error $\\|x(t) - x^*\\|$ on
the save times, used by `nejax.tune` and `nejax.worst_case` (ascent path).

| name | loss | exact quadratic form (`nejax.exact_loss`) |
|---|---|---|
| `"ise"` | $\\int_{t_0}^{t_1} \\|x - x^*\\|^2 dt$ | yes |
| `"itse"` | $\\int_{t_0}^{t_1} (t - t_0) \\|x - x^*\\|^2 dt$ | yes |
| `"itae"` | $\\int_{t_0}^{t_1} (t - t_0) \\|x - x^*\\| dt$ | no (a norm, not a square) |
| `"terminal"` | $\\|x(t_1) - x^*\\|^2$ | no |

The integrals are trapezoid sums on the save times, so they approach the exact ones
as `num_saves` grows (error $O(\\Delta t^2)$).
"""

from collections.abc import Callable

import jax.numpy as jnp

from .._core.custom_types import Array
from .solution import Solution


def _trapezoid(ts: Array, values: Array) -> Array:
    return 0.5 * jnp.sum((values[1:] + values[:-1]) * jnp.diff(ts))


def integral_squared_error(solution: Solution) -> Array:
    """ISE: $\\int_{t_0}^{t_1} \\|x(t) - x^*\\|^2 dt$ (trapezoid on the save times)."""
    return _trapezoid(solution.ts, solution.ne_error**2)


def integral_time_squared_error(solution: Solution) -> Array:
    """ITSE: $\\int_{t_0}^{t_1} (t - t_0) \\|x(t) - x^*\\|^2 dt$ (trapezoid on the save
    times); `nejax.exact_loss(..., loss="itse")` is its exact value for a quadratic
    game."""
    t = solution.ts - solution.ts[0]
    return _trapezoid(solution.ts, t * solution.ne_error**2)


def integral_time_absolute_error(solution: Solution) -> Array:
    """ITAE: $\\int_{t_0}^{t_1} (t - t_0) \\|x(t) - x^*\\| dt$ (trapezoid on the save times)."""
    t = solution.ts - solution.ts[0]
    return _trapezoid(solution.ts, t * solution.ne_error)


def terminal_error(solution: Solution) -> Array:
    """$\\|x(t_1) - x^*\\|^2$."""
    return solution.ne_error[-1] ** 2


LOSSES = {
    "ise": integral_squared_error,
    "itse": integral_time_squared_error,
    "itae": integral_time_absolute_error,
    "terminal": terminal_error,
}
"""The named simulated losses."""


def loss_function(loss, *, where: str = "") -> Callable[[Solution], Array]:
    """`LOSSES[loss]` for a name, `loss` itself for a callable; a `ValueError` naming
    the choices otherwise (`where` ends the message's first sentence)."""
    if callable(loss):
        return loss
    if isinstance(loss, str) and loss in LOSSES:
        return LOSSES[loss]
    raise ValueError(
        f"`loss` must be one of {sorted(LOSSES)} or a callable `loss(solution) -> "
        f"scalar`{where}, got {loss!r}."
    )
