"""Where nejax's Monte-Carlo time goes, next to the careful baseline (issue 14).

    python benchmarks/wp_profile.py [--problems sensor1 osnr_full] [--n 1000]
        [--tol 1e-6] [--cores 1] [--out benchmarks/wp_profile.json]

Per problem, pinned like `work_precision.py` (one core by default):

- the vector field: equations in the jaxpr of `ClosedLoop.vector_field` (one state,
  and `vmap`-ped), by primitive; instructions and fusions of the optimised XLA module
  of the `vmap`-ped field at batch n; its time per trajectory-evaluation at batch
  64 / n / 4096, against the generated numba `rhs`;
- the solver: a bare batched Tsit5 solve (`diffeqsolve` of the `vmap`-ped field, the
  batch-max RMS norm of nejax's `batched`, `SaveAt(t1=True)`, no events) to t1: steps,
  time per step, and the share of six field evaluations in a step;
- `montecarlo(method="batched")` end to end, then without events
  (`divergence_bound=None`), then also with `num_saves=2`, and at chunk sizes 64, 256
  and n: what events, saving and the batch size cost;
- compilations of one `montecarlo` call at a new tolerance (`jax.log_compiles`).
"""

import os
import sys


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from work_precision import _early_cores

    CORES = _early_cores(sys.argv[1:])
    os.sched_setaffinity(0, CORES)
    os.environ["NUMBA_NUM_THREADS"] = str(len(CORES))
    if len(CORES) == 1:
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
        ).strip()

import argparse  # noqa: E402
from collections import Counter  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402

from _timing import median_time, numba_rhs_ns  # noqa: E402


def count_eqns(jaxpr, hist):
    """Equations of a jaxpr, sub-jaxprs (pjit, cond, while, custom_jvp) included."""
    total = 0
    for eqn in jaxpr.eqns:
        total += 1
        hist[eqn.primitive.name] += 1
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else [v]:
                inner = getattr(sub, "jaxpr", None)
                if inner is not None and hasattr(inner, "eqns"):
                    total += count_eqns(inner, hist)
                elif hasattr(sub, "eqns"):
                    total += count_eqns(sub, hist)
    return total


def hlo_stats(text):
    entry = text[text.index("ENTRY") :]
    entry = entry[: entry.index("\n}\n") if "\n}\n" in entry else len(entry)]
    entry_ops = [ln for ln in entry.splitlines()[1:] if "=" in ln]
    kinds = Counter()
    for ln in entry_ops:
        m = re.search(r"=\s*\S+\s+([a-z\-]+)\(", ln)
        if m:
            kinds[m.group(1)] += 1
    total = sum(1 for ln in text.splitlines() if re.match(r"\s+\S+ = ", ln))
    return dict(entry_instructions=len(entry_ops), entry_by_kind=dict(kinds.most_common()),
                all_instructions=total, fusion_computations=text.count("fused_computation"))




def profile(name, args, log):
    import baselines
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import wp_problems

    import nejax as nx

    problem = wp_problems.get(name)
    loop = problem.loop
    n, tol = args.n, args.tol
    out = dict(problem=name, n=n, tol=tol)
    w = problem.sample_w(max(n, 4096), seed=0)
    template = problem.template()

    # 1. the vector field's jaxpr
    hist = Counter()
    jx = jax.make_jaxpr(lambda y: loop.vector_field(0.0, y))(template)
    out["jaxpr_eqns"] = count_eqns(jx.jaxpr, hist)
    out["jaxpr_by_primitive"] = dict(hist.most_common())
    states = jax.vmap(lambda wi: eqx.tree_at(lambda s: s.exosystem, template, wi))(
        jnp.asarray(w[:n])
    )
    histv = Counter()
    jv = jax.make_jaxpr(jax.vmap(lambda y: loop.vector_field(0.0, y)))(states)
    out["jaxpr_eqns_vmapped"] = count_eqns(jv.jaxpr, histv)
    out["jaxpr_by_primitive_vmapped"] = dict(histv.most_common())
    field = jax.jit(jax.vmap(lambda y: loop.vector_field(0.0, y)))
    out["hlo"] = hlo_stats(field.lower(states).compile().as_text())
    log(f"{name}: vector field jaxpr {out['jaxpr_eqns']} eqns ({out['jaxpr_eqns_vmapped']} "
        f"vmapped); optimised HLO: {out['hlo']['entry_instructions']} entry instructions, "
        f"{out['hlo']['fusion_computations']} fusions")

    # 2. time per evaluation, nejax (batched) vs numba (one state)
    evals = {}
    for b in sorted({64, n, 4096}):
        sb = jax.vmap(lambda wi: eqx.tree_at(lambda s: s.exosystem, template, wi))(
            jnp.asarray(w[:b])
        )
        jax.block_until_ready(field(sb))
        sec = median_time(lambda sb=sb: jax.block_until_ready(field(sb)), repeats=7, inner=20)
        evals[b] = sec / b * 1e9
    out["nejax_field_ns_per_trajectory_eval"] = evals
    out["numba_rhs_ns"] = numba_rhs_ns(problem, problem.initial_states(w[:1])[0])
    log(f"  field: nejax {', '.join(f'B={b}: {v:.0f}' for b, v in evals.items())} ns per "
        f"trajectory-evaluation; numba rhs {out['numba_rhs_ns']:.0f} ns")

    # 3. a bare batched Tsit5 solve
    def batch_max_rms(tree):
        leaves = [x.reshape(x.shape[0], -1) for x in jax.tree_util.tree_leaves(tree)]
        flat = jnp.concatenate(leaves, axis=1)
        return jnp.max(jnp.sqrt(jnp.mean(flat**2, axis=1)))

    @jax.jit
    def bare(ys):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, a: jax.vmap(lambda yi: loop.vector_field(t, yi))(y)),
            diffrax.Tsit5(), 0.0, problem.t1, None, ys,
            stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol, norm=batch_max_rms),
            saveat=diffrax.SaveAt(t1=True), max_steps=100_000, throw=False,
        )
        return sol.ys, sol.stats["num_steps"], sol.stats["num_accepted_steps"]

    t = time.perf_counter()
    _, steps, acc = jax.block_until_ready(bare(states))
    bare_compile = time.perf_counter() - t
    sec = median_time(lambda: jax.block_until_ready(bare(states)), repeats=3)
    steps = int(steps)
    per_step = sec / steps
    out["bare_solve"] = dict(seconds=sec, steps=steps, accepted=int(acc),
                             us_per_step=per_step * 1e6,
                             share_of_6_field_evals=6 * evals[n] * 1e-9 * n / per_step,
                             first_call_s=bare_compile, traj_per_s=n / sec)
    Y = problem.initial_states(w[:n])
    r = baselines.run("tsit5", problem, Y, problem.t1, 2, rtol=tol, atol=tol)
    t = time.perf_counter()
    baselines.run("tsit5", problem, Y, problem.t1, 2, rtol=tol, atol=tol)
    nb_sec = time.perf_counter() - t
    out["numba_tsit5"] = dict(seconds=nb_sec, traj_per_s=n / nb_sec,
                              mean_steps=float(r["steps"][:, 0].mean() + r["steps"][:, 1].mean()),
                              max_steps=int(r["steps"].sum(axis=1).max()))
    log(f"  bare batched diffrax solve: {steps} steps, {per_step * 1e6:.0f} us/step, "
        f"{n / sec:.0f} traj/s; 6 field evals = {100 * out['bare_solve']['share_of_6_field_evals']:.0f} % "
        f"of a step; numba Tsit5 {n / nb_sec:.0f} traj/s, "
        f"{out['numba_tsit5']['mean_steps']:.0f} steps/trajectory (max {out['numba_tsit5']['max_steps']})")

    # 4. montecarlo variants
    def mc(**kw):
        opts = problem.montecarlo_kwargs()
        opts.update(kw)
        return nx.montecarlo(problem.game, problem.agents, w[:n], t1=problem.t1, method="batched",
                             rtol=tol, atol=tol, num_saves=kw.get("num_saves", 201), progress=False,
                             **{k: v for k, v in opts.items() if k != "num_saves"})

    variants = {
        "montecarlo batched (as benchmarked)": {},
        "  without events (divergence_bound=None)": dict(divergence_bound=None),
        "  without events, num_saves=2": dict(divergence_bound=None, num_saves=2),
        "  chunk_size=64": dict(chunk_size=64),
        "  chunk_size=256": dict(chunk_size=256),
    }
    out["montecarlo"] = {}
    for label, kw in variants.items():
        t = time.perf_counter()
        mc(**kw)
        first = time.perf_counter() - t
        sec = median_time(lambda kw=kw: mc(**kw), repeats=3)
        out["montecarlo"][label.strip()] = dict(seconds=sec, traj_per_s=n / sec,
                                                first_call_s=first)
        log(f"  {label:42} {n / sec:8.0f} traj/s ({sec:.2f} s; first call {first:.1f} s)")

    # 5. compilations of one call at a new tolerance
    records = []

    class Grab(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if "Finished XLA compilation" in msg or "Finished tracing" in msg:
                records.append(msg)

    handler = Grab(level=logging.DEBUG)
    logging.getLogger("jax").addHandler(handler)
    with jax.log_compiles(True):
        t = time.perf_counter()
        nx.montecarlo(problem.game, problem.agents, w[:n], t1=problem.t1, method="batched",
                      rtol=tol * 0.5, atol=tol * 0.5, num_saves=201, progress=False,
                      **problem.montecarlo_kwargs())
        total = time.perf_counter() - t
    logging.getLogger("jax").removeHandler(handler)
    comp = [m for m in records if "Finished XLA compilation" in m]
    secs = [float(re.search(r"in ([0-9.e\-]+) sec", m).group(1)) for m in comp]
    names = [re.search(r"compilation of (.*) in", m).group(1) for m in comp]
    out["compiles_new_tolerance"] = dict(
        call_s=total, xla_compilations=len(comp), xla_compile_s=sum(secs),
        largest=sorted(zip(secs, names), reverse=True)[:5],
        tracing_s=sum(float(re.search(r"in ([0-9.e\-]+) sec", m).group(1)) for m in records
                      if "Finished tracing" in m and re.search(r"in ([0-9.e\-]+) sec", m)),
    )
    log(f"  new tolerance: call {total:.1f} s, {len(comp)} XLA compilations "
        f"({sum(secs):.1f} s), largest {out['compiles_new_tolerance']['largest'][:2]}")
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=["sensor1", "osnr_full"])
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--tol", type=float, default=1e-6)
    parser.add_argument("--cores", default="1")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                      "wp_profile.json"))
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)

    def log(msg):
        print(msg, flush=True)

    log(f"cores {sorted(os.sched_getaffinity(0))}, load {os.getloadavg()}")
    results = [profile(name, args, log) for name in args.problems]
    meta = dict(command="python benchmarks/wp_profile.py " + " ".join(sys.argv[1:]),
                cores=sorted(os.sched_getaffinity(0)), load_end=os.getloadavg(),
                xla_flags=os.environ.get("XLA_FLAGS", ""))
    with open(args.out, "w") as f:
        json.dump(dict(meta=meta, problems=results), f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
