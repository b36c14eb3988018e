"""The paper's Section VI scenarios: `sensor_network`, `osnr`, or `get(name)`."""

from .._scenarios import (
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
