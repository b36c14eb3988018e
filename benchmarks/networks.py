"""What a time-varying network or a communication model costs at run time, against
the fixed graph: the sensor network in partial information (the internal-model law,
t1 = 150, 401 saves, rtol = atol = 1e-8), each configuration compiled once and then
timed warm (median of `--repeats`), with its step and segment counts.

    python benchmarks/networks.py [--repeats 5] [--cores 0] [--json out.json]

Configurations: the fixed graph; a `GraphSchedule` of that one graph (the same
solve); periodic switching between a ring and a star, switching every 0.25 (599 switches); link
failures (fail rate 0.1, recovery 1.0 per unit time); sampled communication
(h = 0.1); event-triggered (threshold 0.01, minimum interval 0.01). And a
Monte-Carlo batch of 16 trajectories per trajectory (`method="vmap"`), fixed graph
against link failures (each trajectory its own history).
"""

import argparse
import json
import os
import sys


sys.path.insert(0, os.path.dirname(__file__))
from _pin import pin_to_cores  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cores", default="0")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    cores = pin_to_cores(args.cores)

    import jax

    jax.config.update("jax_enable_x64", True)
    from _timing import median_time
    import numpy as np

    import nejax as nx

    s = nx.scenarios.sensor_network(information="partial")
    agents = s.agents["internal_model"]
    kw = dict(
        x0=s.x0, w0=s.w0, xi0=s.xi0, estimates0=s.estimates0, t1=150.0, num_saves=401
    )
    ring, star = nx.Graph.ring(5), nx.Graph.star(5)
    failures = nx.LinkFailures(nx.Graph.complete(5), fail_rate=0.1, recover_rate=1.0)
    configs = {
        "fixed graph": dict(graph=s.graph),
        "schedule of that graph": dict(graph=nx.GraphSchedule([s.graph], [])),
        "periodic ring/star (599 switches)": dict(
            graph=nx.GraphSchedule([ring, star], [0.25], period=0.5)
        ),
        "link failures (0.1 / 1.0)": dict(graph=failures, key=jax.random.key(0)),
        "sampled h = 0.1": dict(graph=s.graph, communication=nx.Sampled(0.1)),
        "event-triggered 0.01": dict(
            graph=s.graph, communication=nx.EventTriggered(0.01, min_interval=0.01)
        ),
    }
    rows = []
    base = None
    for name, extra in configs.items():
        def run(extra=extra):
            sol = nx.simulate(s.game, agents, **kw, **extra)
            jax.block_until_ready(sol.actions)
            return sol

        sol = run()  # compile
        seconds = median_time(run, repeats=args.repeats)
        base = seconds if base is None else base
        row = dict(
            name=name,
            ms=1e3 * seconds,
            ratio=seconds / base,
            steps=int(sol.stats["num_steps"]),
            segments=int(sol.stats.get("num_segments", 1)),
            final_ne_error=float(sol.final_ne_error),
            messages_per_agent=None
            if sol.messages is None
            else float(np.mean(np.asarray(sol.messages))),
        )
        rows.append(row)
        print(row, flush=True)

    mc_rows = []
    mc_base = None
    for name, graphs in (("fixed graph", s.graph), ("link failures", failures)):
        def batch(graphs=graphs):
            res = nx.montecarlo(
                s.game, agents, nx.Box(-1.0, 1.0), 16, key=jax.random.key(0), t1=150.0,
                graphs=graphs, x0=s.x0, xi0=s.xi0, estimates0=s.estimates0,
                method="vmap", progress=False, rtol=1e-8, atol=1e-8,
            )
            return res

        batch()
        seconds = median_time(batch, repeats=args.repeats)
        mc_base = seconds if mc_base is None else mc_base
        mc_rows.append(dict(name=name, s=seconds, ratio=seconds / mc_base))
        print(mc_rows[-1], flush=True)

    print("\n| configuration | warm run (ms) | vs fixed | steps | segments | messages/agent |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        m = "continuous" if r["messages_per_agent"] is None else f"{r['messages_per_agent']:.0f}"
        print(
            f"| {r['name']} | {r['ms']:.0f} | {r['ratio']:.2f} | {r['steps']} | "
            f"{r['segments']} | {m} |"
        )
    print("\n| Monte-Carlo, 16 trajectories, vmap | s | vs fixed |")
    print("|---|---|---|")
    for r in mc_rows:
        print(f"| {r['name']} | {r['s']:.2f} | {r['ratio']:.2f} |")
    load = os.getloadavg()
    print(f"\ncores {cores}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(simulate=rows, montecarlo=mc_rows, cores=cores, load=load), f, indent=1)


if __name__ == "__main__":
    main()
