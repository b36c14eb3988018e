"""The floor under nejax's batched ODE path, per trajectory and step (issue 14).

    python benchmarks/wp_floor.py [--problems sensor1 osnr_full random] [--batch 64]
        [--tol 1e-6] [--cores 1] [--out benchmarks/wp_floor.json]

Per problem, on one pinned core, at the default chunk of the batched path (64):

- the vector field inside one compiled loop (`lax.fori_loop` of 2000 evaluations, so
  no Python dispatch is timed), and as separate jitted calls (what the first profile,
  `wp_profile.py`, timed: each call pays about 20 us of dispatch); and six evaluations
  unrolled in one loop body, each on the last one's output, against six times one;
- a bare batched diffrax Tsit5 solve to t1 (the batch-max RMS norm of `batched`,
  `SaveAt(t1=True)`, no events) with nejax's vector field, and with a free one
  (`dy = -y` on the same state): time per step and per trajectory-step. The second
  is the cost of diffrax's step alone, a floor no vector field can go under;
- the same two solves with `UnrolledTsit5` below, Tsit5 with its six stages unrolled
  in one step (diffrax runs them in an inner loop), to see what fusing the stages buys;
- the numba loop of `baselines.py`: its right-hand side per evaluation, and its
  Tsit5 per trajectory-step (total time over total steps, rejected ones included).
"""

import os
import sys


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _pin import pin_to_cores

    _spec = next(
        (a.split("=", 1)[1] for a in sys.argv if a.startswith("--cores=")),
        sys.argv[sys.argv.index("--cores") + 1] if "--cores" in sys.argv else "1",
    )
    pin_to_cores(_spec)

import argparse  # noqa: E402
import json  # noqa: E402

from _timing import median_time, numba_rhs_ns  # noqa: E402


LOOP_EVALUATIONS = 2000


def unrolled_tsit5():
    """`diffrax.Tsit5` whose `step` evaluates the stages in straight-line code (ODE
    terms only; same tableau, error estimate and dense output)."""
    import diffrax
    import equinox.internal as eqxi
    import jax
    import jax.numpy as jnp
    import jax.tree_util as jtu

    class UnrolledTsit5(diffrax.Tsit5):
        def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
            tableau = self.tableau
            first_step, f0 = solver_state
            h = t1 - t0
            redo = eqxi.unvmap_any(first_step | made_jump)
            f0 = jax.lax.cond(redo, lambda: terms.vf(t0, y0, args), lambda: f0)
            fs, yi = [f0], y0
            for row, c in zip(tableau.a_lower, tableau.c):
                coefficients = [float(a) for a in row]

                def combine(y, *f, coefficients=coefficients):
                    return y + h * sum(a * fj for a, fj in zip(coefficients, f) if a)

                yi = jax.lax.optimization_barrier(jtu.tree_map(combine, y0, *fs))
                fs.append(terms.vf(t0 + float(c) * h, yi, args))
            errors = [float(b) for b in tableau.b_error]
            y_error = jtu.tree_map(
                lambda *f: h * sum(b * fj for b, fj in zip(errors, f) if b), *fs
            )
            ks = jtu.tree_map(lambda *f: h * jnp.stack(f), *fs)
            dense = dict(y0=y0, y1=yi, k=ks)
            return yi, y_error, dense, (jnp.array(False), fs[-1]), diffrax.RESULTS.successful

    return UnrolledTsit5()




def measure(name, batch, tol, log):
    import baselines
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import wp_problems

    problem = wp_problems.get(name)
    loop, template = problem.loop, problem.template()
    w = problem.sample_w(batch, seed=0)
    states = jax.vmap(lambda wi: eqx.tree_at(lambda s: s.exosystem, template, wi))(
        jnp.asarray(w)
    )
    field = jax.vmap(lambda y: loop.vector_field(0.0, y))
    out = dict(problem=name, batch=batch, tol=tol)

    def in_loop_seconds(evaluate, reps):
        @jax.jit
        def run(y):
            def body(k, y):
                return jax.tree_util.tree_map(lambda a, b: a + 1e-300 * b, y, evaluate(y))

            return jax.lax.fori_loop(0, reps, body, y)

        jax.block_until_ready(run(states))
        return median_time(lambda: jax.block_until_ready(run(states))) / reps

    def six(y):
        total, yi = jax.tree_util.tree_map(jnp.zeros_like, y), y
        for _ in range(6):
            f = field(yi)
            yi = jax.tree_util.tree_map(lambda a, b: a + 1e-3 * b, y, f)
            total = jax.tree_util.tree_map(jnp.add, total, f)
        return total

    one = in_loop_seconds(field, LOOP_EVALUATIONS)
    out["field_in_loop_ns"] = one / batch * 1e9
    out["six_unrolled_over_six_single"] = in_loop_seconds(six, LOOP_EVALUATIONS // 6) / (6 * one)
    once = jax.jit(field)
    jax.block_until_ready(once(states))
    sec = median_time(lambda: jax.block_until_ready(once(states)), repeats=7, inner=50)
    out["field_per_call_ns"] = sec / batch * 1e9

    def batch_max_rms(tree):
        leaves = [x.reshape(x.shape[0], -1) for x in jax.tree_util.tree_leaves(tree)]
        return jnp.max(jnp.sqrt(jnp.mean(jnp.concatenate(leaves, axis=1) ** 2, axis=1)))

    def bare(vf, solver=diffrax.Tsit5()):
        @jax.jit
        def solve(y0):
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(vf), solver, 0.0, problem.t1, None, y0,
                stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol, norm=batch_max_rms),
                saveat=diffrax.SaveAt(t1=True), max_steps=100_000, throw=False,
            )
            return sol.stats["num_steps"]

        steps = int(jax.block_until_ready(solve(states)))
        sec = median_time(lambda: jax.block_until_ready(solve(states)))
        return dict(steps=steps, us_per_step=sec / steps * 1e6,
                    ns_per_trajectory_step=sec / steps / batch * 1e9)

    out["diffrax_nejax_field"] = bare(lambda t, y, a: field(y))
    free = lambda t, y, a: jax.tree_util.tree_map(lambda v: -v, y)  # noqa: E731
    out["diffrax_free_field"] = bare(free)
    out["unrolled_nejax_field"] = bare(lambda t, y, a: field(y), unrolled_tsit5())
    out["unrolled_free_field"] = bare(free, unrolled_tsit5())

    out["numba_rhs_ns"] = numba_rhs_ns(problem, problem.initial_states(w[:1])[0])
    Y = problem.initial_states(w)
    r = baselines.run("tsit5", problem, Y, problem.t1, 2, rtol=tol, atol=tol)  # compiles
    sec = median_time(
        lambda: baselines.run("tsit5", problem, Y, problem.t1, 2, rtol=tol, atol=tol),
        repeats=3,
    )
    total_steps = int(r["steps"].sum())
    out["numba_tsit5"] = dict(
        mean_steps=total_steps / batch, ns_per_trajectory_step=sec / total_steps * 1e9
    )
    n, f = out["numba_tsit5"], out["diffrax_free_field"]
    log(
        f"{name}: field {out['field_in_loop_ns']:.0f} ns/traj-eval in a loop "
        f"({out['field_per_call_ns']:.0f} per call; six unrolled cost "
        f"{out['six_unrolled_over_six_single']:.2f}x six single) vs numba rhs "
        f"{out['numba_rhs_ns']:.0f}; "
        f"diffrax step {out['diffrax_nejax_field']['ns_per_trajectory_step']:.0f} ns/traj-step "
        f"with the field, {f['ns_per_trajectory_step']:.0f} with a free one (unrolled: "
        f"{out['unrolled_nejax_field']['ns_per_trajectory_step']:.0f} / "
        f"{out['unrolled_free_field']['ns_per_trajectory_step']:.0f}); numba Tsit5 "
        f"{n['ns_per_trajectory_step']:.0f} ns/traj-step"
    )
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=["sensor1", "osnr_full", "random"])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--tol", type=float, default=1e-6)
    parser.add_argument("--cores", default="1")
    parser.add_argument(
        "--out",
        default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "wp_floor.json"),
    )
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    load_start = os.getloadavg()
    results = [measure(p, args.batch, args.tol, print) for p in args.problems]
    meta = dict(
        command="python benchmarks/wp_floor.py " + " ".join(sys.argv[1:]),
        cores=sorted(os.sched_getaffinity(0)),
        load_start=load_start,
        load_end=os.getloadavg(),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        versions={m: __import__(m).__version__ for m in ("jax", "diffrax", "numba")},
    )
    with open(args.out, "w") as f:
        json.dump(dict(meta=meta, problems=results), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
