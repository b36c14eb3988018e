"""The names of the paper's scenarios, importable without JAX (the CLI checks its
arguments against them before anything heavy is imported)."""

NAMES = (
    "sensor_velocity_full",
    "sensor_velocity_partial",
    "sensor_force_full",
    "sensor_force_partial",
    "osnr_full",
    "osnr_partial",
)
