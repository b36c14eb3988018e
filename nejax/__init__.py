"""nejax: Nash-equilibrium seeking for networked multi-integrator agents with disturbance rejection."""

import importlib.metadata

from . import disturbance as disturbance
from ._agent import Agents as Agents, default_coefficients as default_coefficients
from ._closed_loop import ClosedLoop as ClosedLoop, LoopState as LoopState
from ._game import (
    cost_values as cost_values,
    extended_pseudo_gradient as extended_pseudo_gradient,
    Game as Game,
    nash_equilibrium as nash_equilibrium,
    NashEquilibriumError as NashEquilibriumError,
    own_gradients as own_gradients,
    pseudo_gradient as pseudo_gradient,
)
from ._graph import (
    algebraic_connectivity as algebraic_connectivity,
    apply_laplacian as apply_laplacian,
    Graph as Graph,
    is_connected as is_connected,
    laplacian as laplacian,
)
from ._simulate import simulate as simulate
from ._solution import Solution as Solution, status_name as status_name


try:
    __version__ = importlib.metadata.version("nejax")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"
