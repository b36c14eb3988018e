"""Ensembles of runs: `montecarlo`, its strategies, sets, results, checkpoints and sharding."""
