"""Axis limits for figures, from the data (numpy only): shared by the experiments'
figures and `MonteCarloResult.plot`."""

from typing import Optional

import numpy as np


def log_limits(*arrays, quantile: float = 1e-3) -> Optional[tuple[float, float]]:
    """Limits of a log axis chosen from the data: from half the `quantile` of the
    positive finite values to twice the largest. Values below the round-off floor
    (machine epsilon times the largest value; e.g. an error exactly 0 at $t = 0$
    stored as 1e-300) do not count, nor, through the quantile, do isolated dips.
    `None` when no value is positive and finite."""
    values = np.concatenate([np.asarray(a, float).ravel() for a in arrays])
    values = values[np.isfinite(values) & (values > 0)]
    if values.size == 0:
        return None
    top = float(values.max())
    values = values[values >= top * np.finfo(float).eps]
    bottom = float(np.quantile(values, quantile, method="inverted_cdf"))
    return bottom / 2, top * 2
