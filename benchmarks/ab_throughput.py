"""Warm Monte-Carlo throughput and a warm simulate (median of 5 and 9 runs after a
compile), for an A/B of two nejax commits on the same machine and core:

    git worktree add /tmp/old 9f93841
    PYTHONPATH=/tmp/old taskset -c 0 python benchmarks/ab_throughput.py   # before
    taskset -c 0 python benchmarks/ab_throughput.py                       # this tree

Prints one JSON line of seconds per configuration: the sensor network (order 2,
partial information, 256 trajectories, t1 = 40) by `vmap` and `batched`, the OSNR game
(full information, 256 trajectories, t1 = 2) batched, and one `simulate` of the sensor
network to t1 = 120.
"""

import json
import statistics
import time


def median_seconds(run, repeats=5):
    run()  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main():
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import nejax as nx

    out = {}
    s = nx.scenarios.sensor_network(2, "partial")
    W = nx.Box(s.w0 * 0.8, s.w0 * 1.2)
    for method in ("vmap", "batched"):
        def batch(method=method):
            r = nx.montecarlo(
                s.game, s.agents["internal_model"], W, 256, t1=40.0,
                key=jax.random.PRNGKey(0), graphs=s.graph, x0=s.x0, xi0=s.xi0,
                estimates0=s.estimates0, method=method, progress=False,
                rtol=1e-6, atol=1e-8,
            )
            np.asarray(r.final_ne_error)

        out[f"sensor2 partial MC 256 {method}"] = median_seconds(batch)
    o = nx.scenarios.osnr("full")
    Wo = nx.Box(o.w0 * 0.8, o.w0 * 1.2)

    def osnr_batch():
        r = nx.montecarlo(
            o.game, o.agents["internal_model"], Wo, 256, t1=2.0, key=jax.random.PRNGKey(0),
            x0=o.x0, xi0=o.xi0, method="batched", progress=False, rtol=1e-6, atol=1e-8,
        )
        np.asarray(r.final_ne_error)

    out["osnr full MC 256 batched"] = median_seconds(osnr_batch)

    def one():
        sol = nx.simulate(
            s.game, s.agents["internal_model"], graph=s.graph, x0=s.x0, w0=s.w0,
            xi0=s.xi0, estimates0=s.estimates0, t1=120.0, x_star=s.x_star,
        )
        jax.block_until_ready(sol.actions)

    out["sensor2 partial simulate"] = median_seconds(one, 9)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
