"""The paper's Section VI scenarios, ready to simulate.

- `get(name, **overrides)`: the scenario called `name`, one of `NAMES`:
  `sensor_velocity_full`, `sensor_velocity_partial`, `sensor_force_full`,
  `sensor_force_partial`, `osnr_full`, `osnr_partial`.
- `sensor_network(order, information)`: five robots in the plane (Section VI-B).
- `osnr(information)`: ten channels on one optical link (Section VI-A).
- `Scenario`: what they return: the game, the agents of each of its `SCHEMES`, the
  graph, initial conditions, horizon, solver and every number used (`params`).
- `sensor_cost`, `osnr_cost`: the two games' vectorised costs (with `params`);
  `osnr_graph`: the OSNR communication graph; `osnr_ratio`: the OSNR of each channel;
  `tail_fluctuation`: the largest swing of the actions at the end of a run.

`nejax reproduce` runs every scenario and writes the paper's figures.
"""

from .._experiments.scenarios import (
    get as get,
    NAMES as NAMES,
    osnr as osnr,
    osnr_cost as osnr_cost,
    osnr_graph as osnr_graph,
    osnr_ratio as osnr_ratio,
    Scenario as Scenario,
    SCHEMES as SCHEMES,
    sensor_cost as sensor_cost,
    sensor_network as sensor_network,
    tail_fluctuation as tail_fluctuation,
)


__all__ = [
    "get",
    "NAMES",
    "SCHEMES",
    "Scenario",
    "sensor_network",
    "osnr",
    "sensor_cost",
    "osnr_cost",
    "osnr_graph",
    "osnr_ratio",
    "tail_fluctuation",
]
