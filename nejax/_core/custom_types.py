"""Type aliases shared across nejax."""

from typing import Union

from jaxtyping import Array, ArrayLike, Bool, Float, Int
import numpy as np


RealScalarLike = Union[float, int, np.floating, np.integer, Float[ArrayLike, ""]]
Profile = Float[Array, "..."]
"""An action profile: shape `(N, dim)` for equal action sizes, `(n,)` otherwise."""
FlatProfile = Float[Array, " n"]
PaddedActions = Float[Array, "agents dim"]
Stacked = Float[Array, "agents n"]

__all__ = [
    "Array",
    "ArrayLike",
    "Bool",
    "FlatProfile",
    "Float",
    "Int",
    "PaddedActions",
    "Profile",
    "RealScalarLike",
    "Stacked",
]
