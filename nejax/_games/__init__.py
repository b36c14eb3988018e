"""Games, graphs, time-varying networks and the disturbances' exosystems."""
