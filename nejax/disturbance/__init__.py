"""Disturbance exosystems $\\dot w = S w$, $d = D w$, and observer-gain design.

- `Exosystem(S, D)`: any marginally stable, observable generator.
- `constant(dim)`: a constant unknown $d \\in R^{dim}$ ($S = 0$, $D = I$, $w = d$).
- `sinusoid(omega, dim)`: one tone of known angular frequency, unknown amplitude and
  phase.
- `bias_and_tones(omegas, dim)`: a constant bias plus tones (the OSNR pilot tones).
- `observer_gain(exosystem, poles)`: $K$ with $\\sigma(S - K D)$ = `poles`.

Pass an exosystem (or one per agent) to `nejax.Agents(disturbance=...)`; the agents
know $S$ and $D$, not $w(0)$, which is `nejax.simulate`'s `w0`.
"""

from .._games.disturbance import (
    bias_and_tones as bias_and_tones,
    constant as constant,
    Exosystem as Exosystem,
    observer_gain as observer_gain,
    sinusoid as sinusoid,
)


__all__ = ["Exosystem", "constant", "sinusoid", "bias_and_tones", "observer_gain"]
