"""nejax: Nash-equilibrium seeking for networked multi-integrator agents with disturbance rejection."""

import importlib.metadata

from . import disturbance as disturbance, scenarios as scenarios
from ._agent import Agents as Agents, default_coefficients as default_coefficients
from ._certify import (
    AgentCheck as AgentCheck,
    Certificate as Certificate,
    certify as certify,
    loop_jacobian as loop_jacobian,
)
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
from ._checkpoint import CheckpointError as CheckpointError
from ._montecarlo import montecarlo as montecarlo
from ._montecarlo_result import (
    MonteCarloResult as MonteCarloResult,
    MonteCarloSummary as MonteCarloSummary,
)
from ._plot import (
    plot_graph as plot_graph,
    plot_osnr as plot_osnr,
    plot_sensor as plot_sensor,
)
from ._sets import Ball as Ball, Box as Box, RandomGraphs as RandomGraphs
from ._simulate import simulate as simulate
from ._solution import Solution as Solution, status_name as status_name
from ._tune import (
    agents_from_gains as agents_from_gains,
    gain_parameters as gain_parameters,
    GainParameters as GainParameters,
    integral_squared_error as integral_squared_error,
    integral_time_absolute_error as integral_time_absolute_error,
    observer_poles as observer_poles,
    terminal_error as terminal_error,
    tune as tune,
    TuneResult as TuneResult,
    tuning_loss_and_grad as tuning_loss_and_grad,
)


try:
    __version__ = importlib.metadata.version("nejax")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"
