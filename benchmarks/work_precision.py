"""Work-precision diagrams: nejax's Monte-Carlo strategies against careful baselines.

    python benchmarks/work_precision.py [--quick] [--problems sensor1 osnr_full ...]
        [--n 1000 10000] [--cores 1] [--out benchmarks/work_precision.json]
    python benchmarks/work_precision.py --table benchmarks/work_precision.json

Problems (`benchmarks/wp_problems.py`): the sensor network of order 1 and 2 in partial
information (t1 = 40, error at t_acc = 2), OSNR in full and partial information
(t1 = 10, t_acc = 0.5), and a non-quadratic random game of heterogeneous agents
(t1 = 20, t_acc = 1); w(0) uniform in `disturbance_box(w0, 0.2)`, the same draws for
every method.

Methods:

- nejax: `nx.montecarlo(..., method=m)` for m in `batched`, `vmap` (and `linear` on the
  quadratic sensor network), Tsit5, rtol = atol = tol for each tol of `--tols`, the
  scenario's `divergence_bound`, `num_saves` = 201, end to end (what a user calls);
- numba (`benchmarks/baselines.py`): Tsit5 with diffrax's controller at the same tols,
  and fixed-step RK4 at steps t_acc / k; serial, and `prange` over chunks of
  trajectories when more than one core is pinned;
- scipy: `solve_ivp` (RK45, DOP853) in a Python loop with the compiled right-hand side,
  timed on a subset of `--scipy-count` trajectories (its per-trajectory cost does not
  depend on n), n = the smallest `--n` only.

Every baseline's right-hand side is checked against `nx.ClosedLoop(...).vector_field`
at random states before anything is timed (relative difference < 1e-13, or the run
stops).

Error: max over the first 16 trajectories and all action components of
|x(t_acc) - reference|, from a solve of the same method, settings and batch stopped at
t1 = t_acc (for nejax the same compiled function: `ts` is traced, so this run is also
the warm-up); reference: nejax `vmap` at rtol = atol = 1e-12, checked against scipy
DOP853 at rtol = atol = 1e-13. Time: the solve to t1, median of `--repeats` runs after
the warm-up; compile time = first t_acc call minus a second one. A tolerance series
stops (tighter points skipped and reported) once a run takes more than `--max-run-s`.

Pinning: the process pins itself to `--cores` (`os.sched_setaffinity`) before jax or
numba start a thread, numba runs `len(cores)` threads, and XLA gets
`--xla_cpu_multi_thread_eigen=false` when one core is pinned (the only XLA:CPU
threading flag jax 0.10 accepts: `--intra_op_parallelism_threads` is rejected as an
unknown flag, the bare `intra_op_parallelism_threads=1` is silently ignored).
"""

import argparse
import os
import sys


def _early_cores(argv):
    """`--cores` before anything imports jax or numba, so that every thread they
    start inherits the affinity."""
    cores = "1"
    for k, a in enumerate(argv):
        if a == "--cores" and k + 1 < len(argv):
            cores = argv[k + 1]
        elif a.startswith("--cores="):
            cores = a.split("=", 1)[1]
    out = set()
    for part in cores.split(","):
        if "-" in part:
            lo, hi = part.split("-")
            out |= set(range(int(lo), int(hi) + 1))
        else:
            out.add(int(part))
    return sorted(out)


if __name__ == "__main__" and "--table" not in sys.argv:
    CORES = _early_cores(sys.argv[1:])
    available = os.sched_getaffinity(0)
    if not set(CORES) <= available:
        CORES = sorted(available)[: len(CORES)]
    os.sched_setaffinity(0, CORES)
    os.environ["NUMBA_NUM_THREADS"] = str(len(CORES))
    if len(CORES) == 1:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
else:
    CORES = sorted(os.sched_getaffinity(0))

import json  # noqa: E402
import logging  # noqa: E402
from pathlib import Path  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

REF_TRAJ = 16
TOLS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10)
# dt = t_acc / k (so that t_acc and t1 = 20 t_acc are whole numbers of steps), a
# sqrt(2) ladder
RK4_DIVISORS = (10, 14, 20, 28, 40, 56, 80, 113, 160, 226, 320, 452, 640, 905, 1280)
# A series stops once its error is below this: the tightest matched accuracy is 1e-10.
ENOUGH = 1e-11
TARGETS = (1e-4, 1e-6, 1e-8, 1e-10)
NUM_SAVES = 201
NEJAX_SOURCE: dict = {}


# ----------------------------------------------------------------------------------
# Measurement helpers.


class CompileCounter(logging.Handler):
    """Counts XLA compilations (jax logs them under `jax.log_compiles`)."""

    def __init__(self):
        super().__init__(level=logging.DEBUG)
        self.count = 0

    def emit(self, record):
        if "Finished XLA compilation" in record.getMessage():
            self.count += 1


def load_average():
    return [round(v, 2) for v in os.getloadavg()]


def cpu_model():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def thread_affinities():
    """The CPU list of every thread of this process (to check the pinning)."""
    out = set()
    for status in Path("/proc/self/task").glob("*/status"):
        try:
            for line in status.read_text().splitlines():
                if line.startswith("Cpus_allowed_list"):
                    out.add(line.split(":", 1)[1].strip())
        except OSError:
            pass
    return sorted(out), len(list(Path("/proc/self/task").glob("*")))


def error_of(x, ref):
    x = np.asarray(x)
    return float(np.max(np.abs(x.reshape(x.shape[0], -1)[: ref.shape[0]] - ref)))


def status_counts(codes):
    vals, counts = np.unique(np.asarray(codes), return_counts=True)
    return {str(int(v)): int(c) for v, c in zip(vals, counts)}


# ----------------------------------------------------------------------------------
# Runners: each returns (seconds list, first-call seconds, compile seconds, error,
# extra dict).


class Bench:
    def __init__(self, args):
        import jax

        jax.config.update("jax_enable_x64", True)
        import nejax as nx

        self.jax, self.nx = jax, nx
        self.args = args
        self.counter = CompileCounter()
        logging.getLogger("jax").addHandler(self.counter)
        logging.getLogger("jax").setLevel(logging.WARNING)

    def montecarlo(self, problem, w, t1, method, tol):
        res = self.nx.montecarlo(
            problem.game,
            problem.agents,
            w,
            t1=t1,
            method=method,
            rtol=tol,
            atol=tol,
            num_saves=self.args.num_saves,
            progress=False,
            **problem.montecarlo_kwargs(),
        )
        np.asarray(res.final_actions)  # results are numpy already; be explicit
        return res

    def nejax_point(self, problem, w, method, tol, ref):
        t = time.perf_counter()
        acc = self.montecarlo(problem, w, problem.t_acc, method, tol)
        first = time.perf_counter() - t
        t = time.perf_counter()
        acc = self.montecarlo(problem, w, problem.t_acc, method, tol)
        second = time.perf_counter() - t
        error = error_of(acc.final_actions, ref)
        times = []
        before = self.counter.count
        with self.jax.log_compiles(True):
            for _ in range(self.args.repeats):
                t = time.perf_counter()
                res = self.montecarlo(problem, w, problem.t1, method, tol)
                times.append(time.perf_counter() - t)
        extra = dict(
            compiles_during_timing=self.counter.count - before,
            status_t1=status_counts(np.asarray(res.outcome) * 100 + np.asarray(res.result)),
            status_t_acc=status_counts(np.asarray(acc.outcome) * 100 + np.asarray(acc.result)),
            resolved_method=res.method,
            max_final_ne_error=float(np.nanmax(res.final_ne_error)),
        )
        return times, first, max(0.0, first - second), error, extra

    def numba_point(self, problem, Y0, method, param, ref, parallel):
        import baselines

        nthreads = len(CORES)
        kw = dict(parallel=parallel, num_chunks=4 * nthreads if parallel else 1)
        if method == "tsit5":
            kw.update(rtol=param, atol=param)
        else:
            kw.update(dt=param)
        t = time.perf_counter()
        acc = baselines.run(method, problem, Y0[:REF_TRAJ], problem.t_acc, self.args.num_saves, **kw)
        first = time.perf_counter() - t
        error = error_of(acc["x"], ref)
        times = []
        for _ in range(self.args.repeats):
            t = time.perf_counter()
            res = baselines.run(method, problem, Y0, problem.t1, self.args.num_saves, **kw)
            times.append(time.perf_counter() - t)
        extra = dict(
            status_t1=status_counts(res["status"]),
            status_t_acc=status_counts(acc["status"]),
            mean_steps_t1=float(res["steps"][:, 0].mean()),
            mean_rejected_t1=float(res["steps"][:, 1].mean()),
            max_final_ne_error=float(np.nanmax(res["ne"][:, -1])),
        )
        return times, first, None, error, extra

    def scipy_point(self, problem, Y0, method, tol, ref):
        import baselines

        count = min(self.args.scipy_count, Y0.shape[0])
        acc = baselines.scipy_loop(problem, Y0[:REF_TRAJ], problem.t_acc, self.args.num_saves,
                                   method=method, rtol=tol, atol=tol)
        error = error_of(acc["x"], ref)
        times = []
        for _ in range(self.args.repeats):
            t = time.perf_counter()
            res = baselines.scipy_loop(problem, Y0[:count], problem.t1, self.args.num_saves,
                                       method=method, rtol=tol, atol=tol)
            times.append(time.perf_counter() - t)
        extra = dict(
            timed_trajectories=count,
            status_t1=status_counts(res["status"]),
            mean_nfev_t1=float(res["steps"][:, 0].mean()),
        )
        return times, None, None, error, extra


# ----------------------------------------------------------------------------------
# One problem.


def reference(bench, problem, w16, Y16):
    """nejax `vmap` at rtol = atol = 1e-12, and scipy DOP853 at 1e-13, at t_acc."""
    import baselines

    t = time.perf_counter()
    res = bench.nx.montecarlo(
        problem.game, problem.agents, w16, t1=problem.t_acc, method="vmap",
        rtol=1e-12, atol=1e-12, num_saves=bench.args.num_saves, progress=False,
        max_steps=1_000_000, **problem.montecarlo_kwargs(),
    )
    ref = np.asarray(res.final_actions).reshape(w16.shape[0], -1)
    t_ref = time.perf_counter() - t
    sp = baselines.scipy_loop(problem, Y16, problem.t_acc, 2, method="DOP853", rtol=1e-13,
                              atol=1e-13)
    return ref, {
        "reference": "nejax montecarlo vmap, Tsit5, rtol = atol = 1e-12",
        "check": "scipy solve_ivp DOP853, rtol = atol = 1e-13 (compiled baseline rhs)",
        "max_abs_difference": float(np.max(np.abs(sp["x"] - ref))),
        "reference_status": status_counts(np.asarray(res.result)),
        "seconds": t_ref,
    }


def measure(bench, problem, name, n, family, method, param, w, Y0, ref, points, log):
    """One point of a work-precision curve, appended to `points`; returns why the
    series should stop (or None)."""
    args = bench.args
    load_before = load_average()
    try:
        if family == "nejax":
            out = bench.nejax_point(problem, w, method, 1e-6 if param is None else param, ref)
        elif family == "numba":
            kind, mode = method.split("_")
            out = bench.numba_point(problem, Y0, kind, param, ref, mode == "prange")
        else:
            out = bench.scipy_point(problem, Y0, method, param, ref)
    except Exception as error:  # noqa: BLE001 - recorded, the run goes on
        log(f"  {family} {method} n={n} {param}: FAILED {type(error).__name__}: {error}")
        points.append(dict(problem=name, n=n, family=family, method=method, param=param,
                           failed=f"{type(error).__name__}: {error}"))
        return "failed"
    times, first, compile_s, error, extra = out
    timed_n = extra.pop("timed_trajectories", n)
    med = statistics.median(times)
    pt = dict(
        problem=name, n=n, family=family, method=method, param=param, error=error,
        seconds=times, median_s=med, timed_trajectories=timed_n, traj_per_s=timed_n / med,
        us_per_traj=med / timed_n * 1e6, first_call_s=first, compile_s=compile_s,
        load_before=load_before, load_after=load_average(), **extra,
    )
    points.append(pt)
    if param is None:
        label = ""
    elif method.startswith("rk4"):
        label = f"dt {param:.3g}"
    else:
        label = f"tol {param:.0e}"
    log(f"  {family:5} {method:12} n={n:<6} {label:11} err {error:.2e} "
        f"{pt['traj_per_s']:10.1f} traj/s ({med:.3f} s"
        + ("" if compile_s is None else f", compile {compile_s:.1f} s")
        + f") load {load_before[0]:.1f}")
    if med > args.max_run_s:
        return f"a run took {med:.1f} s > --max-run-s {args.max_run_s:g}"
    if error < ENOUGH:
        return f"error {error:.1e} already below {ENOUGH:g}"
    return None


def run_problem(bench, name, ns, log):
    import baselines
    import wp_problems

    args = bench.args
    t0 = time.perf_counter()
    problem = wp_problems.get(name)
    build_s = time.perf_counter() - t0
    t = time.perf_counter()
    baselines.load(problem)
    check = wp_problems.check_rhs(problem, num=16)
    check["seconds_incl_numba_rhs_compile"] = time.perf_counter() - t
    log(f"{name}: {problem.title}; state {problem.state_size}; rhs check "
        f"{check['max_relative_difference']:.1e} (relative)")
    if not check["max_relative_difference"] < 1e-13 or check["max_dropped_entry"] != 0.0:
        raise SystemExit(f"{name}: the baseline right-hand side differs from nejax: {check}")
    # numba compile (or cache load) of the integrators, once
    t = time.perf_counter()
    Yc = problem.initial_states(problem.sample_w(2))
    for method, kw in (("tsit5", dict(rtol=1e-3, atol=1e-3)), ("rk4", dict(dt=problem.t_acc / 10))):
        baselines.run(method, problem, Yc, problem.t_acc, 3, **kw)
        if len(CORES) > 1:
            baselines.run(method, problem, Yc, problem.t_acc, 3, parallel=True, num_chunks=2, **kw)
    numba_load_s = time.perf_counter() - t

    w_all = problem.sample_w(max(ns), seed=args.seed)
    Y_all = problem.initial_states(w_all)
    ref, ref_info = reference(bench, problem, w_all[:REF_TRAJ], Y_all[:REF_TRAJ])
    log(f"  reference vs DOP853: {ref_info['max_abs_difference']:.1e}")

    points = []
    dts = [problem.t_acc / k for k in RK4_DIVISORS]
    series = []
    for n in ns:
        large = n >= args.large_n
        methods = [m for m in args.methods if not large or m in args.large_methods]
        tols = list(args.large_tols if large else args.tols)
        if not problem.quadratic and "linear" in methods:
            methods.remove("linear")
        for m in methods:
            if m == "linear":
                series.append((n, "nejax", "linear", [None]))
            elif m in ("batched", "vmap"):
                series.append((n, "nejax", m, tols))
            elif m in ("numba_tsit5", "numba_rk4"):
                kind = m.split("_")[1]
                params = tols if kind == "tsit5" else dts
                series.append((n, "numba", kind + "_serial", params))
                if len(CORES) > 1:
                    series.append((n, "numba", kind + "_prange", params))
            elif m in ("scipy_RK45", "scipy_DOP853") and n == min(ns):
                series.append((n, "scipy", m.split("_")[1], tols))
    # Round robin over the series of one n (k-th point of each in turn), so that the
    # methods compared at similar settings run minutes apart, under similar load.
    for n in sorted({s[0] for s in series}):
        active = [list(s) + [True] for s in series if s[0] == n]
        w, Y0 = w_all[:n], Y_all[:n]
        for k in range(max(len(s[3]) for s in active)):
            for entry in active:
                _, family, method, params, alive = entry
                if not alive or k >= len(params):
                    continue
                param = params[k]
                reason = measure(bench, problem, name, n, family, method, param, w, Y0, ref,
                                 points, log)
                if reason and k + 1 < len(params):
                    skipped = params[k + 1 :]
                    points.append(dict(problem=name, n=n, family=family, method=method,
                                       skipped=skipped, reason=reason))
                    log(f"  {family} {method} n={n}: skipped {len(skipped)} tighter points "
                        f"({reason})")
                    entry[4] = False
    return dict(
        name=name, title=problem.title, t1=problem.t1, t_acc=problem.t_acc,
        info=problem.info, build_s=build_s, rhs_check=check, numba_load_s=numba_load_s,
        reference=ref_info, points=points,
    )


# ----------------------------------------------------------------------------------
# Matched-accuracy ratios.


def pareto(points):
    """(error, seconds per trajectory) of the points no other point beats in both."""
    pts = sorted((p["error"], p["us_per_traj"]) for p in points if p.get("error") is not None
                 and np.isfinite(p["error"]) and p["error"] > 0)
    front = []
    for e, t in pts:
        if not front or t < front[-1][1]:
            front.append((e, t))
    return front


def time_at(front, target):
    """us/traj needed for error <= target: log-log interpolation on the Pareto front;
    `how` says 'interpolated', 'extrapolated' (target beyond the most accurate point,
    at most one decade, slope of the last two points) or 'capped' (even the loosest
    point is more accurate than target: its time, an upper bound)."""
    if not front:
        return None, "no points"
    errs = np.log10([e for e, _ in front])
    ts = np.log10([t for _, t in front])
    lt = np.log10(target)
    if lt >= errs[-1]:
        return float(10 ** ts[-1]), "capped"
    if lt >= errs[0]:
        k = int(np.searchsorted(errs, lt))
        f = (lt - errs[k - 1]) / (errs[k] - errs[k - 1])
        return float(10 ** (ts[k - 1] + f * (ts[k] - ts[k - 1]))), "interpolated"
    if len(front) >= 2 and errs[0] - lt <= 1.0:
        slope = (ts[1] - ts[0]) / (errs[1] - errs[0])
        return float(10 ** (ts[0] + slope * (lt - errs[0]))), "extrapolated"
    return None, "unreachable"


def ratios(problem_out, cores):
    rows = []
    pts = [p for p in problem_out["points"] if "error" in p]
    ns = sorted({p["n"] for p in pts})
    for n in ns:
        by = {}
        for p in pts:
            if p["n"] == n or (p["family"] == "scipy"):
                by.setdefault(f"{p['family']} {p['method']}", []).append(p)
        fronts = {k: pareto(v) for k, v in by.items()}
        for target in TARGETS:
            row = dict(problem=problem_out["name"], n=n, accuracy=target, methods={})
            for k, front in fronts.items():
                us, how = time_at(front, target)
                # per core: serial loops use one core, the others all pinned cores
                ncores = 1 if ("serial" in k or k.startswith("scipy")) else len(cores)
                row["methods"][k] = dict(
                    us_per_traj=us, how=how,
                    traj_per_s_per_core=None if us is None else 1e6 / us / ncores,
                )

            def best(prefixes, row=row):
                cands = [(v["traj_per_s_per_core"], k, v["how"]) for k, v in row["methods"].items()
                         if any(k.startswith(p) for p in prefixes) and v["traj_per_s_per_core"]]
                return max(cands) if cands else (None, None, None)

            ode = best(["nejax batched", "nejax vmap"])
            careful = best(["numba"])
            row["best_nejax_ode"] = ode
            row["best_numba"] = careful
            row["ratio_nejax_ode_over_numba"] = (
                ode[0] / careful[0] if ode[0] and careful[0] else None)
            lin = row["methods"].get("nejax linear")
            row["ratio_linear_over_numba"] = (
                lin["traj_per_s_per_core"] / careful[0]
                if lin and lin["traj_per_s_per_core"] and careful[0] else None)
            rows.append(row)
    return rows


# ----------------------------------------------------------------------------------
# Figures and tables.

STYLE = {
    "nejax batched": dict(color="C0", marker="o"),
    "nejax vmap": dict(color="C1", marker="s"),
    "nejax linear": dict(color="C2", marker="*", markersize=14, linestyle="none"),
    "numba tsit5_serial": dict(color="C3", marker="^"),
    "numba tsit5_prange": dict(color="C3", marker="^", linestyle="--"),
    "numba rk4_serial": dict(color="C4", marker="v"),
    "numba rk4_prange": dict(color="C4", marker="v", linestyle="--"),
    "scipy RK45": dict(color="C5", marker="x"),
    "scipy DOP853": dict(color="C6", marker="+"),
}


def figure(problem_out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [p for p in problem_out["points"] if "error" in p]
    ns = sorted({p["n"] for p in pts if p["family"] != "scipy"})
    fig, axes = plt.subplots(1, len(ns), figsize=(6.2 * len(ns), 4.8), squeeze=False)
    for ax, n in zip(axes[0], ns):
        groups = {}
        for p in pts:
            if p["n"] == n or p["family"] == "scipy":
                groups.setdefault(f"{p['family']} {p['method']}", []).append(p)
        for key, group in groups.items():
            group = sorted(group, key=lambda p: -1 if p["param"] is None else -p["param"])
            err = [max(p["error"], 1e-16) for p in group]
            us = [p["us_per_traj"] for p in group]
            label = key + (f" ({group[0]['timed_trajectories']} traj)" if key.startswith("scipy") else "")
            ax.loglog(err, us, label=label, **STYLE.get(key, {}))
        for t in TARGETS:
            ax.axvline(t, color="0.85", lw=0.8, zorder=0)
        ax.set_xlabel("max |x(t_acc) - reference| over 16 trajectories")
        ax.set_ylabel("time per trajectory to t1 [µs]  (lower is faster)")
        ax.set_title(f"{problem_out['title']}\nt1 = {problem_out['t1']:g}, "
                     f"t_acc = {problem_out['t_acc']:g}, n = {n}", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v, fmt=".0f"):
    return "–" if v is None else format(v, fmt)


def markdown(report) -> str:
    lines = []
    meta = report["meta"]
    lines.append(f"Command: `{meta['command']}`  ")
    lines.append(
        f"Machine: {meta['machine']['cpu_model']}, {meta['machine']['cpu_count']} CPUs, "
        f"pinned to cores {meta['cores']}; load average (1 min) from "
        f"{meta['load']['min_1min']:.1f} to {meta['load']['max_1min']:.1f} "
        f"(start {meta['load']['start']}, end {meta['load']['end']}); "
        f"{meta['total_s'] / 60:.0f} min."
    )
    v = meta["versions"]
    lines.append(
        "Versions: " + ", ".join(f"{k} {v[k]}" for k in v) + f"; XLA_FLAGS=`{meta['xla_flags']}`."
    )
    lines.append("")
    lines.append("Throughput per core (traj/s) at matched accuracy, interpolated on each "
                 "method's work-precision curve; `*` extrapolated (≤ 1 decade beyond its "
                 "most accurate point), `≥` capped (its loosest point is already more "
                 "accurate: an upper bound on its time), `–` unreachable.")
    lines.append("")
    lines.append("| problem | n | accuracy | nejax batched | nejax vmap | nejax linear | "
                 "numba Tsit5 | numba RK4 | scipy RK45 | scipy DOP853 | best nejax ODE / best numba |")
    lines.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    mark = {"interpolated": "", "extrapolated": "*", "capped": "≥", "unreachable": "", "no points": ""}
    for prob in report["problems"]:
        for row in prob["ratios"]:
            cells = []
            for key in ("nejax batched", "nejax vmap", "nejax linear", "numba tsit5_serial",
                        "numba rk4_serial", "scipy RK45", "scipy DOP853"):
                m = row["methods"].get(key)
                if m is None:
                    cells.append("")
                    continue
                val = m["traj_per_s_per_core"]
                cells.append("–" if val is None else f"{mark[m['how']]}{val:,.0f}".replace(",", " "))
            ratio = row["ratio_nejax_ode_over_numba"]
            lin = row["ratio_linear_over_numba"]
            rtxt = "–" if ratio is None else f"{ratio:.2f}"
            if lin is not None:
                rtxt += f" (linear {lin:.0f}×)"
            lines.append(f"| {prob['name']} | {row['n']} | {row['accuracy']:.0e} | "
                         + " | ".join(cells) + f" | {rtxt} |")
    lines.append("")
    lines.append("Checks per problem (baseline rhs vs `ClosedLoop.vector_field`, reference "
                 "vs DOP853), compile times:")
    lines.append("")
    lines.append("| problem | baseline state | rhs rel. diff | ref vs DOP853 | nejax compile s (batched / vmap, median over tols) |")
    lines.append("|---|---:|---:|---:|---|")
    for prob in report["problems"]:
        comp = {}
        for p in prob["points"]:
            if p.get("compile_s") is not None and p["method"] in ("batched", "vmap"):
                comp.setdefault(p["method"], []).append(p["compile_s"])
        ctxt = " / ".join(f"{statistics.median(comp[m]):.1f}" if m in comp else "–" for m in ("batched", "vmap"))
        lines.append(f"| {prob['name']} | {prob['info']['state_size_baseline']} | "
                     f"{prob['rhs_check']['max_relative_difference']:.1e} | "
                     f"{prob['reference']['max_abs_difference']:.1e} | {ctxt} |")
    skipped = [p for prob in report["problems"] for p in prob["points"] if "skipped" in p]
    failed = [p for prob in report["problems"] for p in prob["points"] if "failed" in p]
    if skipped:
        lines.append("")
        lines.append("Series stopped early: " + "; ".join(
            f"{p['problem']} {p['family']} {p['method']} n={p['n']}: {len(p['skipped'])} tighter "
            f"point(s) skipped, {p['reason']}" for p in skipped))
    if failed:
        lines.append("")
        lines.append("Failed: " + "; ".join(
            f"{p['problem']} {p['family']} {p['method']} n={p['n']} {p['param']}: {p['failed']}"
            for p in failed))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    import wp_problems

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=list(wp_problems.PROBLEMS),
                        choices=wp_problems.PROBLEMS)
    parser.add_argument("--n", nargs="+", type=int, default=[1000, 10_000])
    parser.add_argument("--tols", nargs="+", type=float, default=list(TOLS))
    parser.add_argument("--large-n", type=int, default=10_000,
                        help="from this n on, run only `--large-methods` at `--large-tols`")
    parser.add_argument("--large-tols", nargs="+", type=float, default=[1e-4, 1e-6, 1e-8, 1e-10])
    parser.add_argument("--large-methods", nargs="+",
                        default=["linear", "batched", "numba_tsit5", "numba_rk4"])
    parser.add_argument("--methods", nargs="+",
                        default=["linear", "batched", "vmap", "numba_tsit5", "numba_rk4",
                                 "scipy_RK45", "scipy_DOP853"])
    parser.add_argument("--cores", default="1", help="cores to pin to, e.g. 1 or 0,1")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-run-s", type=float, default=60.0)
    parser.add_argument("--scipy-count", type=int, default=20)
    parser.add_argument("--num-saves", type=int, default=NUM_SAVES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run in under a minute: sensor1, n = 64, 2 tolerances, "
                             "1 repeat (other flags still apply)")
    parser.add_argument("--out", default=str(HERE / "work_precision.json"))
    parser.add_argument("--figures", default=str(HERE),
                        help="folder for work_precision_<problem>.png")
    parser.add_argument("--table", default=None, metavar="JSON",
                        help="print the Markdown tables of a saved run and exit")
    args = parser.parse_args(argv)
    if args.table:
        print(markdown(json.loads(Path(args.table).read_text())))
        return 0
    if args.quick:
        if "--problems" not in argv:
            args.problems = ["sensor1"]
        if "--n" not in argv:
            args.n = [64]
        if "--tols" not in argv:
            args.tols = [1e-4, 1e-8]
        args.repeats = 1 if "--repeats" not in argv else args.repeats
        args.scipy_count = min(args.scipy_count, 4)
        args.max_run_s = min(args.max_run_s, 5.0)
        global RK4_DIVISORS
        RK4_DIVISORS = (20, 80, 320)

    start = time.perf_counter()
    loads = [os.getloadavg()[0]]

    def log(msg):
        loads.append(os.getloadavg()[0])
        print(msg, flush=True)

    bench = Bench(args)
    global NEJAX_SOURCE
    NEJAX_SOURCE = nejax_source()  # at the start: others may commit during a long run
    log(f"nejax from {NEJAX_SOURCE['path']} (snapshot of {NEJAX_SOURCE['snapshot_commit']}; "
        f"repository HEAD {NEJAX_SOURCE['repository_head'][:7]}, repository nejax/ dirty: "
        f"{NEJAX_SOURCE['repository_nejax_dirty']})")
    import numba

    numba.set_num_threads(len(CORES))
    log(f"pinned to cores {CORES} (affinity {sorted(os.sched_getaffinity(0))}), numba threads "
        f"{numba.get_num_threads()}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, "
        f"load {load_average()}")
    problems = []
    for name in args.problems:
        out = run_problem(bench, name, sorted(args.n), log)
        out["ratios"] = ratios(out, CORES)
        problems.append(out)
        figure(out, Path(args.figures) / f"work_precision_{name}.png")
        write(args, argv, problems, start, loads, partial=True)
    report = write(args, argv, problems, start, loads, partial=False)
    print()
    print(markdown(report))
    return 0


def nejax_source() -> dict:
    """Which nejax was measured: its folder, the repository's HEAD, and whether the
    repository's `nejax/` had uncommitted changes. Others may be editing the tree; to
    measure a commit, extract it and put it first on the path:
    `git archive HEAD nejax | tar -x -C /tmp/snap && git rev-parse HEAD > /tmp/snap/COMMIT`,
    then `PYTHONPATH=/tmp/snap python benchmarks/work_precision.py` (the `COMMIT` file
    names the snapshot in the output)."""
    import subprocess

    import nejax

    path = str(Path(nejax.__file__).resolve().parent)
    repo = HERE.parent

    def git(*cmd):
        try:
            return subprocess.run(["git", "-C", str(repo), *cmd], capture_output=True,
                                  text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    from_repo = path == str((repo / "nejax").resolve())
    stamp = Path(path).parent / "COMMIT"  # written beside a `git archive` snapshot
    return dict(path=path, repository_head=git("rev-parse", "HEAD"),
                imported_from_repository=from_repo,
                snapshot_commit=None if from_repo or not stamp.exists()
                else stamp.read_text().strip(),
                repository_nejax_dirty=bool(git("status", "--porcelain", "--", "nejax")))


def write(args, argv, problems, start, loads, partial):
    import diffrax
    import equinox
    import jax
    import numba
    import scipy

    import nejax

    affinities, nthreads = thread_affinities()
    meta = dict(
        nejax_source=NEJAX_SOURCE,
        command="python benchmarks/work_precision.py " + " ".join(argv),
        complete=not partial,
        machine=dict(cpu_model=cpu_model(), cpu_count=os.cpu_count(),
                     platform=platform.platform()),
        cores=CORES,
        thread_affinities=affinities,
        threads=nthreads,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        numba_threads=numba.get_num_threads(),
        load=dict(start=[round(loads[0], 2)], end=load_average(), min_1min=min(loads),
                  max_1min=max(loads), samples=len(loads)),
        total_s=time.perf_counter() - start,
        versions=dict(python=platform.python_version(), jax=jax.__version__,
                      jaxlib=__import__("jaxlib").__version__,
                      diffrax=diffrax.__version__, equinox=equinox.__version__,
                      numba=numba.__version__, numpy=np.__version__, scipy=scipy.__version__,
                      nejax=nejax.__version__),
        settings=dict(tols=args.tols, n=args.n, repeats=args.repeats, max_run_s=args.max_run_s,
                      scipy_count=args.scipy_count, num_saves=args.num_saves, seed=args.seed,
                      reference_trajectories=REF_TRAJ, rk4_dt="t_acc / k, k in "
                      + str(list(RK4_DIVISORS)), targets=list(TARGETS)),
    )
    report = dict(meta=meta, problems=problems)
    Path(args.out).write_text(json.dumps(report, indent=1, default=float))
    return report


if __name__ == "__main__":
    sys.exit(main())
