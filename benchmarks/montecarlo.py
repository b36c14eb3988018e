"""Monte-Carlo throughput: nejax against scipy, numpy and numba baselines.

    python benchmarks/montecarlo.py --json [--out benchmarks/montecarlo.json] [--quick]

Problems (all in one process, same w(0) samples for every method):

1. sensor network, order 1, partial information, constant disturbance, t1 = 40,
   batches of 1k, 10k, 100k (w(0) in a box of +-20 % around the paper's d = (0.5, 0));
2. OSNR game, order 1, full information, pilot tones, t1 = 10, batch 1k;
3. N = 10, 100, 1000 scalar agents, vectorised quadratic cost, ring graph, partial
   information: time per simulation and its growth with N.

Accuracy: every method's x(t_acc), at a time t_acc inside the transient (at t1 all
stable methods agree to rounding), on the first `REF` trajectories is compared with a
tight-tolerance diffrax reference (rtol = atol = 1e-12); fixed-step baselines use the
largest step (from a list) whose error is at most the adaptive nejax solves'. Timings
integrate to t1.
Timings are medians of `REPEATS` runs after a warm-up (compile) run; peak memory is
the process RSS high-water mark sampled during a run, minus the RSS before it.
"""

import argparse
import json
import os
import platform
import statistics
import sys
import threading
import time

import jax


jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

import nejax as nx  # noqa: E402
from nejax import _scenarios  # noqa: E402


REPEATS = 3
REF = 16
RTOL, ATOL = 1e-6, 1e-8
# Accuracy is measured at a time inside the transient: at t1 every stable method has
# converged to x* and agrees to rounding, whatever its step.
T_ACC = {"sensor": 2.0, "osnr": 0.5}
STEPS = (0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 0.001, 0.0005)


# ----------------------------------------------------------------------------------
# Measurement helpers.


class PeakRSS:
    """RSS high-water mark above the RSS at entry, sampled every 5 ms."""

    def __enter__(self):
        self.proc = psutil.Process()
        self.base = self.proc.memory_info().rss
        self.peak = self.base
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        return self

    def _run(self):
        while not self.stop:
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(0.005)

    def __exit__(self, *exc):
        self.stop = True
        self.thread.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)

    @property
    def mib(self):
        return (self.peak - self.base) / 2**20

    @property
    def absolute_mib(self):
        return self.peak / 2**20


def timed(fn, repeats=REPEATS):
    """(first-call seconds, median seconds of `repeats` later calls, peak MiB, output)."""
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    times, peak = [], 0.0
    global LAST_RSS_MIB
    LAST_RSS_MIB = 0.0
    for _ in range(repeats):
        with PeakRSS() as mem:
            t = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t)
        peak = max(peak, mem.mib)
        LAST_RSS_MIB = max(LAST_RSS_MIB, mem.absolute_mib)
    return first, statistics.median(times), peak, out


LAST_RSS_MIB = 0.0


def row(name, n, seconds, *, first=None, mib=None, error=None, note=""):
    r = {
        "method": name,
        "trajectories": n,
        "seconds": seconds,
        "trajectories_per_s": n / seconds,
        "compile_s": None if first is None else max(0.0, first - seconds),
        "peak_mib": mib,
        "peak_rss_mib": LAST_RSS_MIB if mib is not None else None,
        "max_error_x_t1": error,
        "note": note,
    }
    print(
        f"  {name:<34} n={n:<7} {n / seconds:12.1f} traj/s  t={seconds:8.3f}s"
        + ("" if first is None else f"  compile~{r['compile_s']:.2f}s")
        + ("" if mib is None else f"  peak+{mib:.0f}MiB (RSS {LAST_RSS_MIB:.0f})")
        + ("" if error is None else f"  err={error:.1e}")
        + (f"  ({note})" if note else ""),
        flush=True,
    )
    return r


# ----------------------------------------------------------------------------------
# Closed loops in numpy (batched) and numba (one trajectory), checked against nejax.


def loop_arrays(scenario):
    agents = scenario.agents["internal_model"].broadcast(scenario.game.num_agents)
    K = np.asarray(agents.K)  # (N, q, m)
    S = np.asarray(agents.S)
    D = np.asarray(agents.D)
    L = None if scenario.graph is None else np.asarray(scenario.graph.laplacian)
    return K, S, D, L


def sensor_rhs_numpy(r, K, S, D, L):
    """Order 1, partial information, batched: states x (B,N,m), xi (B,N,q),
    est (B,N,N,m), w (B,N,q)."""
    N = r.shape[0]
    eye = np.eye(N, dtype=bool)[None, :, :, None]
    ar = np.arange(N)

    def rhs(x, xi, est, w):
        stacked = np.where(eye, x[:, None, :, :], est)  # agent i's profile estimate
        e = np.einsum("ij,bjkm->bikm", L, stacked)
        own_e = e[:, ar, ar, :]
        z_own = x
        grads = 2 * z_own + r[None] + 2 * (N * z_own - stacked.sum(axis=2))
        fb = grads + own_e
        zeta = np.einsum("nqm,bnm->bnq", K, x) + xi
        x_dot = -fb - np.einsum("nmq,bnq->bnm", D, zeta) + np.einsum("nmq,bnq->bnm", D, w)
        xi_dot = np.einsum("nqp,bnp->bnq", S, zeta) + np.einsum("nqm,bnm->bnq", K, fb)
        est_dot = -np.where(eye, 0.0, e)
        w_dot = np.einsum("nqp,bnp->bnq", S, w)
        return x_dot, xi_dot, est_dot, w_dot

    return rhs


def osnr_rhs_numpy(p, K, S, D):
    """Order 1, full information, batched: x (B,N,1), xi (B,N,3), w (B,N,3)."""
    a, b, c, n0, G, P0 = (np.asarray(p[k], float) for k in ("a", "b", "c", "n0", "Gamma", "P0"))

    def rhs(x, xi, w):
        xs = x[..., 0]
        interference = n0[None] + xs @ G.T
        g = a[None] + 1.0 / (P0 - xs.sum(axis=1, keepdims=True)) ** 2 - b * c / (
            interference + c * xs
        )
        fb = g[..., None]
        zeta = np.einsum("nqm,bnm->bnq", K, x) + xi
        x_dot = -fb - np.einsum("nmq,bnq->bnm", D, zeta) + np.einsum("nmq,bnq->bnm", D, w)
        xi_dot = np.einsum("nqp,bnp->bnq", S, zeta) + np.einsum("nqm,bnm->bnq", K, fb)
        w_dot = np.einsum("nqp,bnp->bnq", S, w)
        return x_dot, xi_dot, w_dot

    return rhs


def check_rhs(scenario, rhs, state_fn):
    """The numpy right-hand side against `ClosedLoop.vector_field` at a random state."""
    loop = nx.ClosedLoop(scenario.game, scenario.agents["internal_model"], scenario.graph)
    rng = np.random.default_rng(0)
    y = loop.initial_state(
        scenario.x0, xi0=scenario.xi0, estimates0=scenario.estimates0, w0=scenario.w0
    )
    y = jax.tree_util.tree_map(lambda v: v + 0.05 * rng.standard_normal(v.shape), y)
    want = loop.vector_field(0.0, y)
    got = rhs(*state_fn(y))
    wants = state_fn(want)
    err = max(float(np.max(np.abs(g - np.asarray(w)))) for g, w in zip(got, wants))
    assert err < 1e-10, f"numpy right-hand side differs from nejax by {err}"
    return err


def rk4_numpy(rhs, state, t1, dt):
    steps = int(round(t1 / dt))
    h = t1 / steps
    y = list(state)
    for _ in range(steps):
        k1 = rhs(*y)
        k2 = rhs(*[a + 0.5 * h * k for a, k in zip(y, k1)])
        k3 = rhs(*[a + 0.5 * h * k for a, k in zip(y, k2)])
        k4 = rhs(*[a + h * k for a, k in zip(y, k3)])
        y = [a + h / 6 * (p + 2 * q + 2 * r_ + s) for a, p, q, r_, s in zip(y, k1, k2, k3, k4)]
    return y


def flat_rhs(rhs, shapes):
    sizes = [int(np.prod(s)) for s in shapes]

    def split(v):
        out, k = [], 0
        for s, n in zip(shapes, sizes):
            out.append(v[k : k + n].reshape((1,) + s))
            k += n
        return out

    def f(t, v):
        return np.concatenate([a.reshape(-1) for a in rhs(*split(v))])

    return f, split


def scipy_loop(rhs, states, t1, count):
    from scipy.integrate import solve_ivp

    shapes = [s.shape[1:] for s in states]
    f, split = flat_rhs(rhs, shapes)
    finals = []
    for i in range(count):
        y0 = np.concatenate([s[i].reshape(-1) for s in states])
        sol = solve_ivp(f, (0.0, t1), y0, method="RK45", rtol=RTOL, atol=ATOL)
        finals.append(split(sol.y[:, -1])[0][0])
    return np.stack(finals)


def numba_sensor(r, K, L):
    """Order 1 partial information with S = 0, D = I: fused loops, RK4, one trajectory
    at a time."""
    import numba

    N, m = r.shape
    Kd = np.ascontiguousarray(np.stack([np.diag(K[i]) for i in range(N)]))
    assert all(np.allclose(K[i], np.diag(Kd[i])) for i in range(N)), "K_i must be diagonal"
    L = np.ascontiguousarray(L)

    @numba.njit(cache=False, fastmath=False)
    def rhs(x, xi, est, w, dx, dxi, dest, dw):
        # stacked_i = est_i with own block x_i
        for i in range(N):
            for k in range(m):
                s = 0.0
                for j in range(N):
                    s += x[j, k] if j == i else est[i, j, k]
                g = 2 * x[i, k] + r[i, k] + 2 * (N * x[i, k] - s)
                # consensus on the own block
                eo = 0.0
                for j in range(N):
                    if L[i, j] != 0.0:
                        eo += L[i, j] * (x[i, k] if j == i else est[j, i, k])
                fb = g + eo
                zeta = Kd[i, k] * x[i, k] + xi[i, k]
                dx[i, k] = -fb - zeta + w[i, k]
                dxi[i, k] = Kd[i, k] * fb
                dw[i, k] = 0.0
        for i in range(N):
            for j in range(N):
                for k in range(m):
                    if j == i:
                        dest[i, j, k] = 0.0
                        continue
                    e = 0.0
                    for ll in range(N):
                        if L[i, ll] != 0.0:
                            z = x[j, k] if ll == j else est[ll, j, k]
                            e += L[i, ll] * z
                    dest[i, j, k] = -e

    @numba.njit(cache=False)
    def integrate(x0, xi0, est0, w0, t1, steps):
        h = t1 / steps
        x, xi, est, w = x0.copy(), xi0.copy(), est0.copy(), w0.copy()
        kx = np.empty((4,) + x.shape)
        ki = np.empty((4,) + xi.shape)
        ke = np.empty((4,) + est.shape)
        kw = np.empty((4,) + w.shape)
        for _ in range(steps):
            rhs(x, xi, est, w, kx[0], ki[0], ke[0], kw[0])
            for s in range(1, 4):
                c = 0.5 * h if s < 3 else h
                rhs(x + c * kx[s - 1], xi + c * ki[s - 1], est + c * ke[s - 1],
                    w + c * kw[s - 1], kx[s], ki[s], ke[s], kw[s])
            x = x + h / 6 * (kx[0] + 2 * kx[1] + 2 * kx[2] + kx[3])
            xi = xi + h / 6 * (ki[0] + 2 * ki[1] + 2 * ki[2] + ki[3])
            est = est + h / 6 * (ke[0] + 2 * ke[1] + 2 * ke[2] + ke[3])
            w = w + h / 6 * (kw[0] + 2 * kw[1] + 2 * kw[2] + kw[3])
        return x

    @numba.njit(cache=False)
    def batch(x0, xi0, est0, w0, t1, steps):
        out = np.empty_like(x0)
        for b in range(x0.shape[0]):
            out[b] = integrate(x0[b], xi0[b], est0[b], w0[b], t1, steps)
        return out

    return batch


def numba_osnr(p, K, S, D):
    import numba

    a, b, c, n0, G = (np.ascontiguousarray(np.asarray(p[k], float)) for k in ("a", "b", "c", "n0", "Gamma"))
    P0 = float(p["P0"])
    K1 = np.ascontiguousarray(K[:, :, 0])  # (N, 3)
    S = np.ascontiguousarray(S)
    D1 = np.ascontiguousarray(D[:, 0, :])  # (N, 3)
    N, q = K1.shape

    @numba.njit(cache=False)
    def rhs(x, xi, w, dx, dxi, dw):
        total = 0.0
        for i in range(N):
            total += x[i]
        pen = 1.0 / (P0 - total) ** 2
        for i in range(N):
            interference = n0[i]
            for j in range(N):
                interference += G[i, j] * x[j]
            fb = a[i] + pen - b[i] * c[i] / (interference + c[i] * x[i])
            dz = 0.0
            dwi = 0.0
            zeta = np.empty(q)
            for k in range(q):
                zeta[k] = K1[i, k] * x[i] + xi[i, k]
                dz += D1[i, k] * zeta[k]
                dwi += D1[i, k] * w[i, k]
            dx[i] = -fb - dz + dwi
            for k in range(q):
                s1 = 0.0
                s2 = 0.0
                for ll in range(q):
                    s1 += S[i, k, ll] * zeta[ll]
                    s2 += S[i, k, ll] * w[i, ll]
                dxi[i, k] = s1 + K1[i, k] * fb
                dw[i, k] = s2

    @numba.njit(cache=False)
    def integrate(x0, xi0, w0, t1, steps):
        h = t1 / steps
        x, xi, w = x0.copy(), xi0.copy(), w0.copy()
        k1x, k2x, k3x, k4x = np.empty_like(x), np.empty_like(x), np.empty_like(x), np.empty_like(x)
        k1i, k2i, k3i, k4i = np.empty_like(xi), np.empty_like(xi), np.empty_like(xi), np.empty_like(xi)
        k1w, k2w, k3w, k4w = np.empty_like(w), np.empty_like(w), np.empty_like(w), np.empty_like(w)
        for _ in range(steps):
            rhs(x, xi, w, k1x, k1i, k1w)
            rhs(x + 0.5 * h * k1x, xi + 0.5 * h * k1i, w + 0.5 * h * k1w, k2x, k2i, k2w)
            rhs(x + 0.5 * h * k2x, xi + 0.5 * h * k2i, w + 0.5 * h * k2w, k3x, k3i, k3w)
            rhs(x + h * k3x, xi + h * k3i, w + h * k3w, k4x, k4i, k4w)
            x = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
            xi = xi + h / 6 * (k1i + 2 * k2i + 2 * k3i + k4i)
            w = w + h / 6 * (k1w + 2 * k2w + 2 * k3w + k4w)
        return x

    @numba.njit(cache=False)
    def batch(x0, xi0, w0, t1, steps):
        out = np.empty_like(x0)
        for bb in range(x0.shape[0]):
            out[bb] = integrate(x0[bb], xi0[bb], w0[bb], t1, steps)
        return out

    return batch


def pick_step(run, ref, target):
    """The largest step of `STEPS` whose error on the reference trajectories is at most
    `target` (or the smallest step)."""
    for dt in STEPS:
        err = float(np.max(np.abs(run(dt) - ref)))
        if err <= target:
            return dt, err
    return dt, err


# ----------------------------------------------------------------------------------
# Problems.


def nejax_run(scenario, W, t1, **kw):
    agents = scenario.agents["internal_model"]
    options = dict(
        t1=t1,
        graphs=scenario.graph,
        x0=scenario.x0,
        xi0=scenario.xi0,
        estimates0=scenario.estimates0,
        x_star=scenario.x_star,
        divergence_bound=scenario.divergence_bound,
        num_saves=201,
        rtol=RTOL,
        atol=ATOL,
        progress=False,
    )
    options.update(kw)
    return nx.montecarlo(scenario.game, agents, W, **options)


def sensor_problem(sizes, results):
    print("problem 1: sensor network, order 1, partial information, t1 = 40", flush=True)
    sc = _scenarios.get("sensor_velocity_partial", t1=40.0)
    t1 = 40.0
    N = sc.game.num_agents
    K, S, D, L = loop_arrays(sc)
    r = np.asarray(sc.params["references"], float)
    assert np.all(S == 0) and np.allclose(D, np.eye(2)), "a constant disturbance"
    nominal = np.asarray(sc.w0)
    W = nx.Box(nominal - 0.2 * np.abs(nominal) - 0.02, nominal + 0.2 * np.abs(nominal) + 0.02)
    w_all = np.asarray(W.sample(jax.random.PRNGKey(0), max(sizes), nominal.shape))

    rhs = sensor_rhs_numpy(r, K, S, D, L)

    def states(y):
        est = np.asarray(y.estimates).reshape(N, N, 2)
        return (np.asarray(y.actions)[None], np.asarray(y.observer)[None], est[None], np.asarray(y.exosystem)[None])

    err = check_rhs(sc, rhs, states)
    print(f"  numpy right-hand side matches nejax to {err:.1e}")

    def batch_states(w):
        b = w.shape[0]
        x = np.broadcast_to(np.asarray(sc.x0), (b, N, 2)).copy()
        xi = np.broadcast_to(np.asarray(sc.xi0), (b, N, 2)).copy()
        est = np.broadcast_to(np.asarray(sc.estimates0).reshape(N, N, 2), (b, N, N, 2)).copy()
        return x, xi, est, w.copy()

    t_acc = T_ACC["sensor"]
    ref = nejax_run(sc, w_all[:REF], t_acc, method="vmap", rtol=1e-12, atol=1e-12).final_actions
    out = {"problem": "sensor", "t1": t1, "accuracy_time": t_acc, "rows": []}
    n_ode = min(1000, max(sizes))

    def nejax_error(method):
        res = nejax_run(sc, w_all[:n_ode], t_acc, method=method)  # same compilation
        return float(np.max(np.abs(res.final_actions[:REF] - ref)))

    # nejax, default (auto = exact linear path). The accuracy run is the first call at
    # n_ode trajectories, so it carries that size's compilation.
    t = time.perf_counter()
    e = nejax_error("auto")
    acc_first = time.perf_counter() - t
    for n in sizes:
        first, sec, mib, res = timed(lambda n=n: nejax_run(sc, w_all[:n], t1))
        first = acc_first if n == n_ode else first
        out["rows"].append(row(f"nejax auto ({res.method})", n, sec, first=first, mib=mib, error=e))
    # nejax, diffrax strategies.
    errs = {}
    for method in ("batched", "vmap"):
        t = time.perf_counter()
        errs[method] = nejax_error(method)
        first = time.perf_counter() - t
        _, sec, mib, res = timed(lambda m=method: nejax_run(sc, w_all[:n_ode], t1, method=m))
        out["rows"].append(row(f"nejax diffrax {method}", n_ode, sec, first=first, mib=mib, error=errs[method]))
    target = max(errs.values())

    # numba, fixed-step RK4, one trajectory at a time.
    nb = numba_sensor(r, K, L)
    x, xi, est, w = batch_states(w_all[:REF])
    dt, e_nb = pick_step(lambda dt: nb(x, xi, est, w, t_acc, int(round(t_acc / dt))), ref, target)
    xs, xis, ests, ws = batch_states(w_all[:n_ode])
    first, sec, mib, _ = timed(lambda: nb(xs, xis, ests, ws, t1, int(round(t1 / dt))))
    out["rows"].append(row("numba RK4 loop", n_ode, sec, mib=mib, error=e_nb, note=f"dt={dt}"))

    # numpy batched fixed-step RK4.
    e = float(np.max(np.abs(rk4_numpy(rhs, batch_states(w_all[:REF]), t_acc, dt)[0] - ref)))
    first, sec, mib, fin = timed(lambda: rk4_numpy(rhs, batch_states(w_all[:n_ode]), t1, dt), repeats=1)
    out["rows"].append(row("numpy batched RK4", n_ode, sec, mib=mib, error=e, note=f"dt={dt}"))

    # scipy solve_ivp in a loop (a subset: it is slow).
    count = 10
    e = float(np.max(np.abs(scipy_loop(rhs, batch_states(w_all[:count]), t_acc, count) - ref[:count])))
    t = time.perf_counter()
    scipy_loop(rhs, batch_states(w_all[:count]), t1, count)
    sec = time.perf_counter() - t
    out["rows"].append(row("scipy solve_ivp RK45 loop", count, sec, error=e, note=f"rtol={RTOL}, atol={ATOL}"))
    results.append(out)


def osnr_problem(n, results):
    print("problem 2: OSNR, order 1, full information, pilot tones, t1 = 10", flush=True)
    sc = _scenarios.get("osnr_full")
    t1 = sc.t1
    N = sc.game.num_agents
    K, S, D, _ = loop_arrays(sc)
    p = sc.params
    nominal = np.asarray(sc.w0)
    W = nx.Box(nominal * 0.95 - 0.01, nominal * 1.05 + 0.01)
    w_all = np.asarray(W.sample(jax.random.PRNGKey(1), n, nominal.shape))
    rhs = osnr_rhs_numpy(p, K, S, D)

    def states(y):
        return (np.asarray(y.actions)[None], np.asarray(y.observer)[None], np.asarray(y.exosystem)[None])

    err = check_rhs(sc, rhs, states)
    print(f"  numpy right-hand side matches nejax to {err:.1e}")

    def batch_states(w):
        b = w.shape[0]
        x = np.broadcast_to(np.asarray(sc.x0), (b, N, 1)).copy()
        xi = np.broadcast_to(np.asarray(sc.xi0), (b, N, 3)).copy()
        return x, xi, w.copy()

    t_acc = T_ACC["osnr"]
    ref = nejax_run(sc, w_all[:REF], t_acc, method="vmap", rtol=1e-12, atol=1e-12).final_actions
    out = {"problem": "osnr", "t1": t1, "accuracy_time": t_acc, "rows": []}
    errs = {}
    for method in ("auto", "batched", "vmap"):
        first, sec, mib, res = timed(lambda m=method: nejax_run(sc, w_all, t1, method=m))
        acc = nejax_run(sc, w_all, t_acc, method=method)
        errs[method] = float(np.max(np.abs(acc.final_actions[:REF] - ref)))
        ok = int(np.sum(res.succeeded))
        out["rows"].append(row(f"nejax {method} ({res.method})", n, sec, first=first, mib=mib, error=errs[method], note=f"{ok}/{n} successful"))
    target = max(errs.values())
    nb = numba_osnr(p, K, S, D)
    x, xi, w = batch_states(w_all[:REF])
    dt, e_nb = pick_step(lambda dt: nb(x[..., 0], xi, w, t_acc, int(round(t_acc / dt)))[..., None], ref, target)
    xs, xis, ws = batch_states(w_all)
    first, sec, mib, _ = timed(lambda: nb(xs[..., 0], xis, ws, t1, int(round(t1 / dt))))
    out["rows"].append(row("numba RK4 loop", n, sec, mib=mib, error=e_nb, note=f"dt={dt}"))
    e = float(np.max(np.abs(rk4_numpy(rhs, batch_states(w_all[:REF]), t_acc, dt)[0] - ref)))
    first, sec, mib, fin = timed(lambda: rk4_numpy(rhs, batch_states(w_all), t1, dt), repeats=1)
    out["rows"].append(row("numpy batched RK4", n, sec, mib=mib, error=e, note=f"dt={dt}"))
    count = 10
    e = float(np.max(np.abs(scipy_loop(rhs, batch_states(w_all[:count]), t_acc, count) - ref[:count])))
    t = time.perf_counter()
    scipy_loop(rhs, batch_states(w_all[:count]), t1, count)
    sec = time.perf_counter() - t
    out["rows"].append(row("scipy solve_ivp RK45 loop", count, sec, error=e, note=f"rtol={RTOL}, atol={ATOL}"))
    results.append(out)


def scaling_problem(sizes, results):
    print("problem 3: N scalar agents, quadratic cost, ring graph, partial information", flush=True)
    out = {"problem": "scaling", "rows": []}
    t1 = 10.0
    for N in sizes:
        r = jnp.linspace(-1.0, 1.0, N)

        def cost(i, x, r=r):
            return 0.5 * x[i, 0] ** 2 - r[i] * x[i, 0] + 0.5 * x[i, 0] * jnp.mean(x[:, 0])

        game = nx.Game(cost, num_agents=N, dim=1)
        agents = nx.Agents(order=1, disturbance=nx.disturbance.constant(1))
        graph = nx.Graph.ring(N)
        # F(x) = (I + J / (2N) + I / (2N)) x - r: x* in closed form.
        A = np.eye(N) * (1 + 0.5 / N) + 0.5 / N
        x_star = jnp.asarray(np.linalg.solve(A, np.asarray(r)))[:, None]
        W = nx.Box(0.4, 0.6)
        n = 2
        for method in (["auto", "batched"] if N <= 10 else ["auto"]):
            def run(method=method, game=game, agents=agents, graph=graph, x_star=x_star):
                return nx.montecarlo(game, agents, W, n, t1=t1, key=jax.random.PRNGKey(0),  # noqa: B023
                                     graphs=graph, x_star=x_star, method=method,
                                     num_saves=101, rtol=RTOL, atol=ATOL, progress=False)

            first, sec, mib, res = timed(run)
            state = N + N + N * N + N
            out["rows"].append(row(f"N={N} nejax {method} ({res.method})", n, sec, first=first, mib=mib, note=f"state {state} per trajectory; {sec / n * 1e3:.2f} ms per simulation; final NE error {float(res.final_ne_error.max()):.2e}"))
            out["rows"][-1]["N"] = N
    results.append(out)


def markdown(report) -> str:
    lines = []
    for prob in report["problems"]:
        rows = prob["rows"]
        lines.append(f"### {prob['problem']}" + (f" (t1 = {prob['t1']}, accuracy at t = {prob['accuracy_time']})" if "t1" in prob else ""))
        lines.append("")
        lines.append("| method | trajectories | traj/s | s | compile s | peak +MiB | peak RSS MiB | max error | note |")
        lines.append("|---|---:|---:|---:|---:|---:|---:|---:|---|")
        for r in rows:
            def f(v, fmt):
                return "" if v is None else format(v, fmt)

            lines.append(
                f"| {r['method']} | {r['trajectories']} | {r['trajectories_per_s']:.1f} | "
                f"{r['seconds']:.3f} | {f(r['compile_s'], '.1f')} | {f(r['peak_mib'], '.0f')} | "
                f"{f(r.get('peak_rss_mib'), '.0f')} | "
                f"{f(r['max_error_x_t1'], '.1e')} | {r['note']} |"
            )
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    parser.add_argument("--only", nargs="+", default=None, choices=("sensor", "osnr", "scaling"))
    parser.add_argument("--table", default=None, metavar="JSON", help="print a saved run as Markdown tables")
    args = parser.parse_args(argv)
    if args.table:
        with open(args.table) as f:
            print(markdown(json.load(f)))
        return 0
    sizes = [200, 1000] if args.quick else [1000, 10_000, 100_000]
    results = []
    only = set(args.only or ("sensor", "osnr", "scaling"))
    start = time.perf_counter()
    if "sensor" in only:
        sensor_problem(sizes, results)
    if "osnr" in only:
        osnr_problem(200 if args.quick else 1000, results)
    if "scaling" in only:
        scaling_problem([10, 100] if args.quick else [10, 100, 1000], results)
    import numba

    meta = {
        "command": "python " + " ".join([os.path.relpath(__file__)] + (argv or sys.argv[1:])),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "memory_gib": psutil.virtual_memory().total / 2**30,
            "load_average_at_end": os.getloadavg(),
        },
        "versions": {
            "python": platform.python_version(),
            "jax": jax.__version__,
            "numpy": np.__version__,
            "numba": numba.__version__,
            "nejax": nx.__version__,
        },
        "devices": [str(d) for d in jax.devices()],
        "total_s": time.perf_counter() - start,
        "repeats": REPEATS,
        "reference_trajectories": REF,
        "rtol": RTOL,
        "atol": ATOL,
    }
    report = {"meta": meta, "problems": results}
    text = json.dumps(report, indent=2, default=float)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    if args.json:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
