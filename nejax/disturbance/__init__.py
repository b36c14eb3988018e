"""Disturbance exosystems: `constant`, `sinusoid`, `bias_and_tones`, or any `Exosystem(S, D)`."""

from .._disturbance import (
    bias_and_tones as bias_and_tones,
    constant as constant,
    Exosystem as Exosystem,
    observer_gain as observer_gain,
    sinusoid as sinusoid,
)
