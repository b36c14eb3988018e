"""NE-seeking laws beyond the paper's, each written only with nejax's public
interface (`nejax.AbstractLaw`, `nejax.Plant`, ...): every tool takes them as it takes
`nejax.Agents`.

- `ExtremumSeeking`: payoff-based NE seeking with sinusoidal dithers (Frihauf,
  Krstić and Başar, IEEE TAC 2012).
- `InertialGradient`: heavy-ball or Nesterov-damped pseudo-gradient play (Paek,
  arXiv:2602.16982, 2026, for the Nesterov damping in quadratic games).
"""

from ._extremum_seeking import ExtremumSeeking as ExtremumSeeking
from ._inertial import InertialGradient as InertialGradient


__all__ = ["ExtremumSeeking", "InertialGradient"]
