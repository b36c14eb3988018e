"""The result of a simulation."""

from typing import Any, Optional

import diffrax
import equinox as eqx
import numpy as np

from ._custom_types import Array, Float


STATUS_NAMES = {
    int(item._value): name for name, item in diffrax.RESULTS._name_to_item.items()
}


def status_name(result: Any) -> str:
    """A readable name for a (single) `diffrax.RESULTS` value."""
    code = int(np.asarray(result._value if hasattr(result, "_value") else result))
    return STATUS_NAMES.get(code, f"failed ({code})")


class Solution(eqx.Module):
    """A simulated closed loop, saved at `ts`. Profiles have the game's profile shape.

    - `ts`: save times, shape `(T,)`.
    - `actions`: $x(t)$, shape `(T, *profile)`.
    - `derivatives`: $x^{(k)}(t)$, $k = 1..r-1$, shape `(T, r - 1, *profile)`.
    - `predictions`: $\\gamma(t) = x + \\sum_k c_k x^{(k)}$, shape `(T, *profile)`.
    - `estimates`: $\\boldsymbol{\\gamma}^i(t)$ with own block the real prediction,
      shape `(T, N, *profile)`, or `None` in full information.
    - `observer`: $\\xi(t)$, shape `(T, N, q)`; `exosystem`: $w(t)$, shape `(T, N, q)`.
    - `disturbance`: $d(t)$ and `disturbance_estimate`: $D(K v^{r-1} + \\xi)$, shape
      `(T, *profile)`.
    - `ne_error`: $\\|x(t) - x^*\\|$, shape `(T,)`; `consensus_error`:
      $\\|\\boldsymbol{\\gamma} - 1_N \\otimes \\gamma\\|$, shape `(T,)`.
    - `x_star`: the Nash equilibrium used for `ne_error`.
    - `result`: diffrax's `RESULTS` code; `succeeded` is `result == successful`
      (per element when `vmap`-ped); `status` names it.
    - `stats`: diffrax's statistics (steps taken, rejected, ...).
    """

    ts: Float[Array, " times"]
    actions: Array
    derivatives: Array
    predictions: Array
    estimates: Optional[Array]
    observer: Array
    exosystem: Array
    disturbance: Array
    disturbance_estimate: Array
    ne_error: Float[Array, " times"]
    consensus_error: Float[Array, " times"]
    x_star: Array
    result: diffrax.RESULTS
    stats: dict

    @property
    def succeeded(self) -> Array:
        return self.result == diffrax.RESULTS.successful

    @property
    def status(self) -> Any:
        """`"successful"`, `"max_steps_reached"`, ...; an array of names for a batch."""
        codes = np.asarray(self.result._value)
        if codes.ndim == 0:
            return status_name(codes)
        return np.vectorize(status_name, otypes=[object])(codes)

    @property
    def final_ne_error(self) -> Array:
        return self.ne_error[..., -1]
