"""What `montecarlo(..., noise=...)` measures of the noisy NE error: the mean square
over the batch at every save time with its standard error, and the stationary RMS.

**Statistics.** Trajectories are independent (each its own Brownian key), so at a
save time $t$ the batch mean of $e_i(t)^2 = \\|x_i(t) - x^*\\|^2$ estimates
$\\mathbb{E}\\|x(t) - x^*\\|^2$ with standard error $s(t)/\\sqrt{n}$, $s$ the sample
standard deviation of the $e_i(t)^2$. The stationary mean square is estimated from
each trajectory's *time average* $\\bar e_i^2$ of $e_i^2$ over the save times from
`burn_in` to $t_1$: the $\\bar e_i^2$ are again independent and identically
distributed, so their mean and its standard error $s/\\sqrt{n}$ are honest whatever
the autocorrelation along a trajectory (no correction is needed, and none is made:
the correlation between save times only makes each $\\bar e_i^2$ less variable than
independent samples would, which $s$ measures). The RMS and its standard error follow
by the delta method, $\\mathrm{se}(\\sqrt{m}) = \\mathrm{se}(m) / (2\\sqrt{m})$. Only
trajectories whose error is finite enter (a diverged one is counted in `status`, not
here): `count` says how many.
"""

from typing import Optional

import equinox as eqx
import numpy as np


class NoiseStatistics(eqx.Module):
    """The NE error of a noisy Monte-Carlo batch (`MonteCarloResult.noise_statistics`),
    as numpy arrays.

    - `ts`: the save times, shape `(T,)`.
    - `mean_square`: $\\frac1n\\sum_i \\|x_i(t) - x^*\\|^2$ per save time, shape `(T,)`;
      `mean_square_stderr`: its standard error; `count`: the trajectories used.
    - `burn_in`: the time from which `stationary_mean_square_per_trajectory` averages.
    - `stationary_mean_square_per_trajectory`: each trajectory's time average of
      $\\|x_i(t) - x^*\\|^2$ over the save times $t \\ge$ `burn_in`, shape `(n,)`.

    Properties: `stationary_mean_square` and `stationary_mean_square_stderr` (over the
    trajectories with a finite average), `stationary_rms` and `stationary_rms_stderr`;
    `band(z)` is the confidence band `mean_square` $\\pm z$ standard errors.
    """

    ts: np.ndarray
    mean_square: np.ndarray
    mean_square_stderr: np.ndarray
    count: np.ndarray
    burn_in: float
    stationary_mean_square_per_trajectory: np.ndarray

    def _finite(self) -> np.ndarray:
        v = self.stationary_mean_square_per_trajectory
        return v[np.isfinite(v)]

    @property
    def num_stationary(self) -> int:
        """How many trajectories have a finite stationary average."""
        return int(self._finite().size)

    @property
    def stationary_mean_square(self) -> float:
        v = self._finite()
        return float(np.mean(v)) if v.size else float("nan")

    @property
    def stationary_mean_square_stderr(self) -> float:
        v = self._finite()
        return float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")

    @property
    def stationary_rms(self) -> float:
        return float(np.sqrt(self.stationary_mean_square))

    @property
    def stationary_rms_stderr(self) -> float:
        return self.stationary_mean_square_stderr / (2.0 * self.stationary_rms)

    def band(self, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
        """`(low, high)`: `mean_square` $\\mp z$ standard errors (1.96: a 95 % band)."""
        half = z * self.mean_square_stderr
        return self.mean_square - half, self.mean_square + half

    def plot(self, ax=None, *, exact: Optional[float] = None, z: float = 1.96, time_unit: str = ""):
        """The mean-square NE error over time with its band, the burn-in, and (when
        given) an exact stationary value (`nejax.stationary_covariance`)."""
        if ax is None:
            import matplotlib.pyplot as plt

            _, ax = plt.subplots()
        unit = f" ({time_unit})" if time_unit else ""
        low, high = self.band(z)
        ax.fill_between(self.ts, np.maximum(low, 0.0), high, color="#56B4E9", alpha=0.4,
                        label=f"Monte-Carlo $\\pm${z:g} s.e.")
        ax.plot(self.ts, self.mean_square, color="#0072B2", label="Monte-Carlo mean")
        if exact is not None:
            ax.axhline(exact, color="#D55E00", ls="--", label="exact (Lyapunov)")
        ax.axvline(self.burn_in, color="0.5", lw=0.8, ls=":", label="burn-in")
        ax.set_xlabel(f"time $t${unit}")
        ax.set_ylabel(r"$\mathbb{E}\,\|x(t) - x^*\|^2$")
        ax.legend()
        return ax


def from_chunks(ts, chunks, per_trajectory, burn_in) -> NoiseStatistics:
    """Combine the chunks' sums (`chunk_ms_sum`, `chunk_ms_sq_sum`, `chunk_ms_count`)."""
    total = sum(c["chunk_ms_sum"] for c in chunks)
    total_sq = sum(c["chunk_ms_sq_sum"] for c in chunks)
    count = sum(c["chunk_ms_count"] for c in chunks)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        var = (total_sq - count * mean**2) / (count - 1)
        stderr = np.sqrt(np.maximum(var, 0.0) / count)
    return NoiseStatistics(
        ts=np.asarray(ts),
        mean_square=mean,
        mean_square_stderr=stderr,
        count=np.asarray(count),
        burn_in=float(burn_in),
        stationary_mean_square_per_trajectory=np.asarray(per_trajectory),
    )
