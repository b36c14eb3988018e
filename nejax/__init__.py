"""nejax: Nash-equilibrium seeking for networked multi-integrator agents with
disturbance rejection (Romano & Pavel), in JAX.

Every public name is listed in `_EXPORTS` with the private module that defines it and
is imported from there on first use, so that `import nejax` (and the `nejax` command,
which checks its arguments before anything heavy is loaded) does not pay for JAX,
diffrax and matplotlib until they are needed. `dir(nejax)` and `nejax.__all__` list
them all. The private modules live in one folder per layer, from the bottom up:
`_core`, `_games`, `_laws`, `_loop`, `_analysis`, `_ensembles`, `_experiments`,
`_tuning` and `_cli`. Each layer imports only the layers before it.
"""

import importlib
import importlib.metadata
from typing import Any


_EXPORTS = {
    "_laws.agent": ("Agents", "default_coefficients"),
    "_core.cache": ("enable_compilation_cache",),
    "_analysis.certify": ("AgentCheck", "Certificate", "certify", "loop_jacobian"),
    "_ensembles.checkpoint": ("CheckpointError",),
    "_loop.closed_loop": ("ClosedLoop", "LoopState"),
    "_loop.communication": ("EventTriggered", "Sampled"),
    "_analysis.exact": ("exact_loss", "QuadraticLoss"),
    "_laws.gains": ("agents_from_gains", "gain_parameters", "GainParameters", "observer_poles"),
    "_games.game": (
        "cost_values",
        "extended_pseudo_gradient",
        "Game",
        "nash_equilibrium",
        "NashEquilibriumError",
        "own_gradients",
        "pseudo_gradient",
    ),
    "_games.graph": (
        "algebraic_connectivity",
        "apply_laplacian",
        "Graph",
        "is_connected",
        "laplacian",
    ),
    "_loop.losses": (
        "integral_squared_error",
        "integral_time_absolute_error",
        "integral_time_squared_error",
        "terminal_error",
    ),
    "_laws.law": (
        "AbstractLaw",
        "Context",
        "Measured",
        "NotTunable",
        "Plant",
        "PlantState",
        "Received",
    ),
    "_analysis.lyapunov": ("solve_lyapunov",),
    "_analysis.linear_response": (
        "frequency_response",
        "FrequencyResponse",
        "stationary_covariance",
        "StationaryCovariance",
    ),
    "_ensembles.montecarlo": ("montecarlo",),
    "_ensembles.montecarlo_result": ("MonteCarloResult", "MonteCarloSummary"),
    "_games.network": ("GraphSchedule", "LinkFailures"),
    "_loop.noise": ("Noise",),
    "_core.options": ("InitialConditions",),
    "_ensembles.noise_statistics": ("NoiseStatistics",),
    "_experiments.plot": ("plot_graph", "plot_osnr", "plot_sensor"),
    "_games.sets": ("Ball", "Box", "RandomGraphs"),
    "_loop.simulate": ("simulate",),
    "_loop.solution": ("Solution", "status_name"),
    "_tuning.tune": ("tune", "TuneResult"),
    "_tuning.tune_compiled": ("tuning_loss_and_grad",),
    "_analysis.worst_case": ("worst_case", "WorstCase"),
}
_SUBPACKAGES = ("disturbance", "laws", "scenarios")
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE, key=str.lower) + list(_SUBPACKAGES) + ["__version__"]

try:
    __version__ = importlib.metadata.version("nejax")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"


def __getattr__(name: str) -> Any:
    if name in _SUBPACKAGES:
        value = importlib.import_module(f".{name}", __name__)
    elif name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    else:
        raise AttributeError(f"module 'nejax' has no attribute {name!r}")
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
