"""Integrators of the careful numba baselines: the template that
`benchmarks/baselines.py` appends to each problem's generated module.

Everything below the stubs refers to the problem through four globals that the
generated module defines before this text: `rhs(y, dy)` (the closed loop, in place),
`outside(y, bound)` (0, or 2 = left the cost's domain, 3 = diverged), `XIDX` (the
positions of the actions in the flat state) and `XSTAR` (the flat Nash equilibrium).
Numba freezes module-level arrays as compile-time constants, and every function is
`@njit(cache=True, fastmath=False)`, so each problem's machine code is cached on disk.

No allocation inside a step: one trajectory's stage buffers are allocated once per
chunk of trajectories (`*_chunk`) and reused for every trajectory of the chunk.

- `tsit5_*`: Tsitouras' 5(4) pair with the coefficients of diffrax's `Tsit5`, FSAL, and
  diffrax's `PIDController` defaults as an I controller: error norm
  $\\sqrt{\\mathrm{mean}((e / (atol + rtol \\max(|y_0|, |y_1|)))^2)}$, accept when < 1,
  step factor $0.9\\,\\varepsilon^{-1/5}$ clipped to [1, 10] after an accepted step and
  to [0.2, 0.9] after a rejected one, Hairer's initial step, the last step clipped to
  t_end (diffrax's `_clip_to_end` tolerance 1e-10), and the 4th-order (free)
  interpolant of diffrax's `_Tsit5Interpolation` at the save times.
- `rk4_*`: classic fixed-step RK4 (4 evaluations per step, the last one of a step being
  the next step's first), cubic Hermite interpolation at save times between steps.
- Outputs as nejax's `montecarlo`: NE error at the save times, final actions, status
  (0 ok, 1 max steps, 2 left domain, 3 diverged, 4 step-size underflow), steps
  accepted / rejected. The divergence and domain checks run after every accepted step.
"""

from numba import njit, prange
import numpy as np


# --- problem stubs (replaced in generated modules) ---
XIDX = np.zeros(1, np.int64)
XSTAR = np.zeros(1)


@njit(cache=False)
def rhs(y, dy):
    dy[:] = 0.0


@njit(cache=False)
def outside(y, bound):
    return 0


# --- end of problem stubs ---


@njit(cache=True, fastmath=False)
def rhs_new(y):
    """`rhs` into a new array (for `scipy.integrate.solve_ivp`)."""
    dy = np.empty_like(y)
    rhs(y, dy)
    return dy


@njit(cache=True, fastmath=False)
def ne_error(y):
    s = 0.0
    for p in range(XIDX.shape[0]):
        d = y[XIDX[p]] - XSTAR[p]
        s += d * d
    return np.sqrt(s)


@njit(cache=True, fastmath=False)
def _ne_error_x(x):
    s = 0.0
    for p in range(XSTAR.shape[0]):
        d = x[p] - XSTAR[p]
        s += d * d
    return np.sqrt(s)


A21 = 0.161
A31 = -0.8480655492356988544426874250230774675121177393430391537369234245294192976164141156943e-2
A32 = 0.3354806554923569885444268742502307746751211773934303915373692342452941929761641411569
A41 = 2.897153057105493432130432594192938764924887287701866490314866693455023795137503079289
A42 = -6.359448489975074843148159912383825625952700647415626703305928850207288721235210244366
A43 = 4.362295432869581411017727318190886861027813359713760212991062156752264926097707165077
A51 = 5.325864828439256604428877920840511317836476253097040101202360397727981648835607691791
A52 = -11.74888356406282787774717033978577296188744178259862899288666928009020615663593781589
A53 = 7.495539342889836208304604784564358155658679161518186721010132816213648793440552049753
A54 = -0.9249506636175524925650207933207191611349983406029535244034750452930469056411389539635e-1
A61 = 5.861455442946420028659251486982647890394337666164814434818157239052507339770711679748
A62 = -12.92096931784710929170611868178335939541780751955743459166312250439928519268343184452
A63 = 8.159367898576158643180400794539253485181918321135053305748355423955009222648673734986
A64 = -0.7158497328140099722453054252582973869127213147363544882721139659546372402303777878835e-1
A65 = -0.2826905039406838290900305721271224146717633626879770007617876201276764571291579142206e-1
B1 = 0.9646076681806522951816731316512876333711995238157997181903319145764851595234062815396e-1
B2 = 0.01
B3 = 0.4798896504144995747752495322905965199130404621990332488332634944254542060153074523509
B4 = 1.379008574103741893192274821856872770756462643091360525934940067397245698027561293331
B5 = -3.290069515436080679901047585711363850115683290894936158531296799594813811049925401677
B6 = 2.324710524099773982415355918398765796109060233222962411944060046314465391054716027841
E1 = B1 - 0.9468075576583945807478876255758922856117527357724631226139574065785592789071067303271e-1
E2 = B2 - 0.9183565540343253096776363936645313759813746240984095238905939532922955247253608687270e-2
E3 = B3 - 0.4877705284247615707855642599631228241516691959761363774365216240304071651579571959813
E4 = B4 - 1.234297566930478985655109673884237654035539930748192848315425833500484878378061439761
E5 = B5 + 2.707712349983525454881109975059321670689605166938197378763992255714444407154902012702
E6 = B6 - 1.866628418170587035753719399566211498666255505244122593996591602841258328965767580089
E7 = -1.0 / 66.0


@njit(cache=True, fastmath=False)
def _tsit5_b(t, b):
    """diffrax's `_Tsit5Interpolation` weights at the rescaled time t in [0, 1]."""
    t2 = t * t
    b[0] = -1.0530884977290216 * t * (t - 1.3299890189751412) * (
        t2 - 1.4364028541716351 * t + 0.7139816917074209
    )
    b[1] = 0.1017 * t2 * (t2 - 2.1966568338249754 * t + 1.2949852507374631)
    b[2] = 2.490627285651252793 * t2 * (t2 - 2.38535645472061657 * t + 1.57803468208092486)
    b[3] = -16.54810288924490272 * (t - 1.21712927295533244) * (t - 0.61620406037800089) * t2
    b[4] = 47.37952196281928122 * (t - 1.203071208372362603) * (t - 0.658047292653547382) * t2
    b[5] = -34.87065786149660974 * (t - 1.2) * (t - 0.666666666666666667) * t2
    b[6] = 2.5 * (t - 1.0) * (t - 0.6) * t2


@njit(cache=True, fastmath=False)
def _initial_step(y, f0, y1, f1, rtol, atol):
    """diffrax's `_select_initial_step` (Hairer, Norsett & Wanner II.4), error order 5."""
    d = y.shape[0]
    s0 = 0.0
    s1 = 0.0
    for k in range(d):
        sc = atol + rtol * abs(y[k])
        s0 += (y[k] / sc) ** 2
        s1 += (f0[k] / sc) ** 2
    d0 = np.sqrt(s0 / d)
    d1 = np.sqrt(s1 / d)
    if d0 < 1e-5 or d1 < 1e-5:
        h0 = 1e-6
    else:
        h0 = 0.01 * d0 / d1
    for k in range(d):
        y1[k] = y[k] + h0 * f0[k]
    rhs(y1, f1)
    s2 = 0.0
    for k in range(d):
        s2 += ((f1[k] - f0[k]) / (atol + rtol * abs(y[k]))) ** 2
    d2 = np.sqrt(s2 / d) / h0
    mx = max(d1, d2)
    if mx <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / mx) ** (1.0 / 5.0)
    return min(100.0 * h0, h1)


@njit(cache=True, fastmath=False)
def tsit5_one(y, t_end, ts, rtol, atol, buf, bound, max_steps, ne_out):
    """Integrate `y` in place from 0 to `t_end`; `ne_out[j]` = NE error at `ts[j]`.
    Returns (status, accepted steps, rejected steps)."""
    ks, ytmp, ynew, xbuf, bw = buf
    k1 = ks[0]
    k2 = ks[1]
    k3 = ks[2]
    k4 = ks[3]
    k5 = ks[4]
    k6 = ks[5]
    k7 = ks[6]
    d = y.shape[0]
    nx = XIDX.shape[0]
    T = ts.shape[0]
    ne_out[0] = ne_error(y)
    js = 1
    rhs(y, k1)
    h = _initial_step(y, k1, ytmp, k2, rtol, atol)
    t = 0.0
    accepted = 0
    rejected = 0
    status = 0
    while t < t_end:
        if accepted + rejected >= max_steps:
            status = 1
            break
        last = False
        if t + h > t_end - 1e-10:  # diffrax's `_clip_to_end` (float64 tolerance)
            h = t_end - t
            last = True
        for k in range(d):
            ytmp[k] = y[k] + h * A21 * k1[k]
        rhs(ytmp, k2)
        for k in range(d):
            ytmp[k] = y[k] + h * (A31 * k1[k] + A32 * k2[k])
        rhs(ytmp, k3)
        for k in range(d):
            ytmp[k] = y[k] + h * (A41 * k1[k] + A42 * k2[k] + A43 * k3[k])
        rhs(ytmp, k4)
        for k in range(d):
            ytmp[k] = y[k] + h * (A51 * k1[k] + A52 * k2[k] + A53 * k3[k] + A54 * k4[k])
        rhs(ytmp, k5)
        for k in range(d):
            ytmp[k] = y[k] + h * (
                A61 * k1[k] + A62 * k2[k] + A63 * k3[k] + A64 * k4[k] + A65 * k5[k]
            )
        rhs(ytmp, k6)
        for k in range(d):
            ynew[k] = y[k] + h * (
                B1 * k1[k] + B2 * k2[k] + B3 * k3[k] + B4 * k4[k] + B5 * k5[k]
                + B6 * k6[k]
            )
        rhs(ynew, k7)
        finite = True
        for k in range(d):
            if not np.isfinite(ynew[k]):
                finite = False
        s = 0.0
        for k in range(d):
            err = h * (
                E1 * k1[k] + E2 * k2[k] + E3 * k3[k] + E4 * k4[k] + E5 * k5[k]
                + E6 * k6[k] + E7 * k7[k]
            )
            yk = max(abs(y[k]), abs(ynew[k])) if finite else abs(y[k])
            e = err / (atol + rtol * yk)
            s += e * e
        en = np.sqrt(s / d)
        if en < 1.0:
            accepted += 1
            # dense output at the save times in (t, t + h]
            while js < T and (ts[js] <= t + h or (last and js == T - 1)):
                if last and js == T - 1:
                    ne_out[js] = ne_error(ynew)
                else:
                    _tsit5_b((ts[js] - t) / h, bw)
                    for p in range(nx):
                        q = XIDX[p]
                        xbuf[p] = y[q] + h * (
                            bw[0] * k1[q] + bw[1] * k2[q] + bw[2] * k3[q]
                            + bw[3] * k4[q] + bw[4] * k5[q] + bw[5] * k6[q]
                            + bw[6] * k7[q]
                        )
                    ne_out[js] = _ne_error_x(xbuf)
                js += 1
            t = t_end if last else t + h
            for k in range(d):
                y[k] = ynew[k]
                k1[k] = k7[k]
            status = outside(y, bound)
            if status != 0:
                break
            if en == 0.0:
                factor = 10.0
            else:
                factor = min(10.0, max(1.0, 0.9 * en ** (-0.2)))
        else:
            rejected += 1
            if en != en or en == np.inf:
                factor = 0.2
            else:
                factor = min(0.9, max(0.2, 0.9 * en ** (-0.2)))
        h = h * factor
        if h < 1e-14 * max(1.0, t_end):
            status = 4
            break
    while js < T:
        ne_out[js] = np.nan
        js += 1
    return status, accepted, rejected


@njit(cache=True, fastmath=False)
def _tsit5_chunk(lo, hi, Y0, t_end, ts, rtol, atol, bounds, max_steps, x_out, ne_out,
                 status, steps):
    d = Y0.shape[1]
    nx = XIDX.shape[0]
    buf = (np.zeros((7, d)), np.zeros(d), np.zeros(d), np.zeros(nx), np.zeros(7))
    y = np.zeros(d)
    for b in range(lo, hi):
        for k in range(d):
            y[k] = Y0[b, k]
        st, acc, rej = tsit5_one(y, t_end, ts, rtol, atol, buf, bounds[b], max_steps,
                                 ne_out[b])
        status[b] = st
        steps[b, 0] = acc
        steps[b, 1] = rej
        for p in range(nx):
            x_out[b, p] = y[XIDX[p]]


@njit(cache=True, fastmath=False)
def tsit5_serial(Y0, t_end, ts, rtol, atol, bounds, max_steps, x_out, ne_out, status,
                 steps):
    _tsit5_chunk(0, Y0.shape[0], Y0, t_end, ts, rtol, atol, bounds, max_steps, x_out,
                 ne_out, status, steps)


@njit(cache=True, fastmath=False, parallel=True)
def tsit5_parallel(Y0, t_end, ts, rtol, atol, bounds, max_steps, x_out, ne_out, status,
                   steps, num_chunks):
    B = Y0.shape[0]
    for c in prange(num_chunks):
        _tsit5_chunk((c * B) // num_chunks, ((c + 1) * B) // num_chunks, Y0, t_end, ts,
                     rtol, atol, bounds, max_steps, x_out, ne_out, status, steps)


@njit(cache=True, fastmath=False)
def rk4_one(y, t_end, num_steps, ts, buf, bound, ne_out):
    """Fixed-step RK4 from 0 to `t_end` in `num_steps` steps, in place.
    Returns (status, steps done)."""
    k1, k2, k3, k4, ytmp, xbuf = buf
    d = y.shape[0]
    nx = XIDX.shape[0]
    T = ts.shape[0]
    h = t_end / num_steps
    ne_out[0] = ne_error(y)
    js = 1
    rhs(y, k1)
    status = 0
    done = 0
    for step in range(num_steps):
        t = step * h
        for k in range(d):
            ytmp[k] = y[k] + 0.5 * h * k1[k]
        rhs(ytmp, k2)
        for k in range(d):
            ytmp[k] = y[k] + 0.5 * h * k2[k]
        rhs(ytmp, k3)
        for k in range(d):
            ytmp[k] = y[k] + h * k3[k]
        rhs(ytmp, k4)
        for k in range(d):
            ytmp[k] = y[k] + h / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
        rhs(ytmp, k2)  # f(y_new): the next step's k1 and the Hermite end slope
        last = step == num_steps - 1
        t_next = t_end if last else (step + 1) * h
        while js < T and (ts[js] <= t_next or (last and js == T - 1)):
            if (last and js == T - 1) or ts[js] == t_next:
                ne_out[js] = ne_error(ytmp)
            else:
                th = (ts[js] - t) / h
                h00 = (1.0 + 2.0 * th) * (1.0 - th) * (1.0 - th)
                h10 = th * (1.0 - th) * (1.0 - th)
                h01 = th * th * (3.0 - 2.0 * th)
                h11 = th * th * (th - 1.0)
                for p in range(nx):
                    q = XIDX[p]
                    xbuf[p] = (h00 * y[q] + h10 * h * k1[q] + h01 * ytmp[q]
                               + h11 * h * k2[q])
                ne_out[js] = _ne_error_x(xbuf)
            js += 1
        for k in range(d):
            y[k] = ytmp[k]
            k1[k] = k2[k]
        done += 1
        status = outside(y, bound)
        if status != 0:
            break
    while js < T:
        ne_out[js] = np.nan
        js += 1
    return status, done


@njit(cache=True, fastmath=False)
def _rk4_chunk(lo, hi, Y0, t_end, num_steps, ts, bounds, x_out, ne_out, status, steps):
    d = Y0.shape[1]
    nx = XIDX.shape[0]
    buf = (np.zeros(d), np.zeros(d), np.zeros(d), np.zeros(d), np.zeros(d), np.zeros(nx))
    y = np.zeros(d)
    for b in range(lo, hi):
        for k in range(d):
            y[k] = Y0[b, k]
        st, done = rk4_one(y, t_end, num_steps, ts, buf, bounds[b], ne_out[b])
        status[b] = st
        steps[b, 0] = done
        steps[b, 1] = 0
        for p in range(nx):
            x_out[b, p] = y[XIDX[p]]


@njit(cache=True, fastmath=False)
def rk4_serial(Y0, t_end, num_steps, ts, bounds, x_out, ne_out, status, steps):
    _rk4_chunk(0, Y0.shape[0], Y0, t_end, num_steps, ts, bounds, x_out, ne_out, status,
               steps)


@njit(cache=True, fastmath=False, parallel=True)
def rk4_parallel(Y0, t_end, num_steps, ts, bounds, x_out, ne_out, status, steps,
                 num_chunks):
    B = Y0.shape[0]
    for c in prange(num_chunks):
        _rk4_chunk((c * B) // num_chunks, ((c + 1) * B) // num_chunks, Y0, t_end,
                   num_steps, ts, bounds, x_out, ne_out, status, steps)
