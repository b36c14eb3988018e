"""Careful numba baselines for `benchmarks/work_precision.py`: the closed loop of the
documentation page "The paper, in our words" (`docs/paper-notes.md`) written out for
one problem, integrated trajectory by trajectory.

What an expert would write for a Monte-Carlo batch of one of these closed loops on a
CPU, and what this module generates from a `wp_problems.Problem`:

- the right-hand side `rhs(y, dy)` on the flat, unpadded state of
  `wp_problems.layout` as straight-line code: every size, index, gain, graph weight
  and game coefficient is a literal, zero entries of $S_i$, $D_i$, $K_i$, $\\Gamma$,
  $M$, ... are skipped, sums shared by all agents (full information) are computed
  once, and the pseudo-gradients are written by hand (sensor network, OSNR, the
  random game of `wp_problems`); no array is allocated, every temporary is a scalar;
- the integrators of `wp_integrators.py` (Tsit5 with diffrax's controller, fixed-step
  RK4; serial and `numba.prange` over chunks of trajectories), appended to the same
  module so that numba sees `rhs` as a compile-time constant and inlines it where it
  pays; every function `@njit(cache=True, fastmath=False)`;
- the module is written to `benchmarks/_generated/wp_<problem>.py` (rewritten only
  when its text changes, so numba's on-disk cache survives between runs) and
  imported.

`check` compares `rhs` with `nx.ClosedLoop(...).vector_field` at random states (see
`wp_problems.check_rhs`); `run` and `scipy_loop` are the Python-level drivers.
"""

import importlib.util
from pathlib import Path
import sys

import numpy as np


STATUS = ("ok", "max_steps", "left_domain", "diverged", "dt_underflow")
HERE = Path(__file__).resolve().parent
GENERATED = HERE / "_generated"
STUB_END = "# --- end of problem stubs ---"

GAME_SENSOR, GAME_OSNR, GAME_RANDOM = 0, 1, 2


def _f(c) -> str:
    """A float literal that reads back to the same double."""
    return repr(float(c))


def _lin(terms, const=None) -> str:
    """`const + sum c * e` with zero coefficients dropped ("0.0" when empty)."""
    parts = [] if const is None or float(const) == 0.0 else [_f(const)]
    for c, e in terms:
        c = float(c)
        if c == 0.0:
            continue
        parts.append(e if c == 1.0 else f"{_f(c)} * {e}")
    return " + ".join(parts) if parts else "0.0"


class _Layout:
    def __init__(self, P):
        meta, ints = P[0], P[1]
        self.N, self.n, self.partial, self.kind, self.d = (int(v) for v in meta[:5])
        self.size, self.off, self.order, self.zoff, self.q, self.xoff, self.woff, self.eoff = (
            [int(v) for v in row] for row in ints
        )
        self.coef, self.S, self.D, self.K = P[2], P[3], P[4], P[5]
        ptr, idx, w = P[6], P[7], P[8]
        self.nbrs = [
            [(int(idx[t]), float(w[t])) for t in range(ptr[i], ptr[i + 1])]
            for i in range(self.N)
        ]
        self.game = P[10:14]

    def owner(self, p):
        for i in range(self.N):
            if self.off[i] <= p < self.off[i] + self.size[i]:
                return i
        raise IndexError(p)

    def prof(self, i, p) -> str:
        """Agent i's profile entry p: its prediction on its own block, its estimate
        elsewhere (partial information); the prediction (full information)."""
        if not self.partial or self.off[i] <= p < self.off[i] + self.size[i]:
            return f"pr{p}"
        k = p if p < self.off[i] else p - self.size[i]
        return f"y[{self.eoff[i] + k}]"

    def top(self, i, a) -> str:
        return f"y[{self.zoff[i] + (self.order[i] - 1) * self.size[i] + a}]"

    def consensus(self, i, p) -> str:
        """$\\sum_j a_{ij} (\\gamma^i_p - \\gamma^j_p)$."""
        return " + ".join(
            f"{_f(w)} * ({self.prof(i, p)} - {self.prof(j, p)})" for j, w in self.nbrs[i]
        ) or "0.0"


def _gradients(L: _Layout) -> list[str]:
    """Lines computing `gr{p}` = own partial gradient of the owner of p, at its
    profile."""
    out = []
    rows = range(L.N) if L.partial else [None]  # None: one profile for all
    if L.kind == GAME_SENSOR:
        r = L.game[0]
        N = L.N
        for i in rows:
            tag = "" if i is None else str(i)
            src = 0 if i is None else i
            for a in range(2):
                out.append(
                    f"sm{tag}_{a} = " + " + ".join(L.prof(src, 2 * j + a) for j in range(N))
                )
            for j in range(N) if i is None else [i]:
                for a in range(2):
                    z = L.prof(j if i is None else i, 2 * j + a)
                    out.append(
                        f"gr{2 * j + a} = 2.0 * {z} + {_f(r[j, a])} + 2.0 * "
                        f"({_f(N)} * {z} - sm{tag}_{a})"
                    )
    elif L.kind == GAME_OSNR:
        vec, G, P0 = L.game[0], L.game[1], float(L.game[2][0, 0])
        N = L.N
        for i in rows:
            tag = "" if i is None else str(i)
            src = 0 if i is None else i
            out.append(f"tot{tag} = " + " + ".join(L.prof(src, j) for j in range(N)))
            out.append(f"sl{tag} = {_f(P0)} - tot{tag}")
            for k in range(N) if i is None else [i]:
                prof = lambda p, k=k, i=i: L.prof(k if i is None else i, p)  # noqa: E731
                a, b, c, n0 = (float(vec[m, k]) for m in range(4))
                inter = _lin([(G[k, j], prof(j)) for j in range(N)], n0)
                out.append(f"in{k} = {inter}")
                out.append(f"ar{k} = 1.0 + {_f(c)} * {prof(k)} / in{k}")
                out.append(
                    f"gr{k} = {_f(a)} + 1.0 / (sl{tag} * sl{tag}) - {_f(b * c)} / "
                    f"(in{k} + {_f(c)} * {prof(k)})"
                )
                # outside the cost's domain nejax's cost and gradient are NaN
                out.append(f"if not (sl{tag} > 0.0 and ar{k} > 0.0):")
                out.append(f"    gr{k} = np.nan")
    elif L.kind == GAME_RANDOM:
        M, C, vec, ab = L.game
        n = L.n
        for i in range(L.N):
            src = i if L.partial else 0
            o, s = L.off[i], L.size[i]
            out.append(f"yc{i} = " + _lin([(C[i, p], L.prof(src, p)) for p in range(n)]))
            for a in range(s):
                out.append(f"z{i}_{a} = {L.prof(src, o + a)} + yc{i}")
            out.append(f"mx{i} = max(0.0, " + ", ".join(f"z{i}_{a}" for a in range(s)) + ")")
            out.append(
                f"den{i} = np.exp(-mx{i}) + "
                + " + ".join(f"np.exp(z{i}_{a} - mx{i})" for a in range(s))
            )
            for a in range(s):
                row = o + a
                lin = _lin([(M[row, p], L.prof(src, p)) for p in range(n)], vec[0, row])
                out.append(
                    f"gr{row} = {lin} + {_f(ab[0, i])} * np.tanh({L.prof(src, row)} - "
                    f"{_f(vec[1, row])}) + {_f(ab[1, i])} * np.exp(z{i}_{a} - mx{i}) / den{i}"
                )
    else:
        raise ValueError(f"unknown game kind {L.kind}")
    return out


def rhs_source(P) -> str:
    """The straight-line right-hand side of the closed loop described by `P`
    (`wp_problems.loop_params`)."""
    L = _Layout(P)
    body = []
    # predictions gamma_i = x_i + sum_k c_k v^k, and sigma_i / c_{r-1}
    for i in range(L.N):
        ni, r, zo = L.size[i], L.order[i], L.zoff[i]
        for a in range(ni):
            p = L.off[i] + a
            chain = [f"y[{zo + k * ni + a}]" for k in range(r)]
            body.append(f"pr{p} = " + _lin([(L.coef[i, k], chain[k]) for k in range(r)]))
            if r > 1:
                sig = _lin([(L.coef[i, k - 1] / L.coef[i, r - 1], chain[k]) for k in range(1, r)])
                body.append(f"sd{p} = {sig}")
    body += _gradients(L)
    for i in range(L.N):
        ni, r, zo, qi = L.size[i], L.order[i], L.zoff[i], L.q[i]
        xo, wo, o = L.xoff[i], L.woff[i], L.off[i]
        for a in range(ni):
            p = o + a
            terms = [f"gr{p}"]
            if r > 1:
                terms.append(f"sd{p}")
            if L.partial:
                terms.append(L.consensus(i, p))
            body.append(f"fb{p} = " + " + ".join(terms))
        for c in range(qi):
            body.append(
                f"ze{i}_{c} = "
                + _lin([(L.K[i, c, a], L.top(i, a)) for a in range(ni)])
                + f" + y[{xo + c}]"
            )
        for c in range(qi):
            terms = [(L.S[i, c, c2], f"ze{i}_{c2}") for c2 in range(qi)]
            terms += [(L.K[i, c, a], f"fb{o + a}") for a in range(ni)]
            body.append(f"dy[{xo + c}] = " + _lin(terms))
            body.append(
                f"dy[{wo + c}] = " + _lin([(L.S[i, c, c2], f"y[{wo + c2}]") for c2 in range(qi)])
            )
        for k in range(r - 1):
            for a in range(ni):
                body.append(f"dy[{zo + k * ni + a}] = y[{zo + (k + 1) * ni + a}]")
        for a in range(ni):
            dist = _lin([(L.D[i, a, c], f"(y[{wo + c}] - ze{i}_{c})") for c in range(qi)])
            body.append(f"dy[{zo + (r - 1) * ni + a}] = {dist} - fb{o + a}")
    if L.partial:
        for i in range(L.N):
            o, ni = L.off[i], L.size[i]
            for p in range(L.n):
                if o <= p < o + ni:
                    continue
                k = p if p < o else p - ni
                body.append(f"dy[{L.eoff[i] + k}] = -({L.consensus(i, p)})")
    return "\n".join(["@njit(cache=True, fastmath=False)", "def rhs(y, dy):"] + [
        "    " + line for line in body
    ])


def outside_source(P, x_index, domain: int) -> str:
    L = _Layout(P)
    lines = [
        "@njit(cache=True, fastmath=False)",
        "def outside(y, bound):",
        f"    for k in range({L.d}):",
        "        if not (abs(y[k]) <= bound):",
        "            return 3",
    ]
    if domain == 1:  # the OSNR cost at the actions
        vec, G, P0 = L.game[0], L.game[1], float(L.game[2][0, 0])
        x = [f"y[{int(x_index[j])}]" for j in range(L.N)]
        lines.append(f"    if not ({_f(P0)} - ({' + '.join(x)}) > 0.0):")
        lines.append("        return 2")
        for i in range(L.N):
            inter = _lin([(G[i, j], x[j]) for j in range(L.N)], vec[3, i])
            lines.append(f"    if not (1.0 + {_f(vec[2, i])} * {x[i]} / ({inter}) > 0.0):")
            lines.append("        return 2")
    lines.append("    return 0")
    return "\n".join(lines)


def module_source(problem) -> str:
    template = (HERE / "wp_integrators.py").read_text()
    integrators = template[template.index(STUB_END) + len(STUB_END) :]
    xidx = ", ".join(str(int(v)) for v in problem.x_index)
    xstar = ", ".join(_f(v) for v in np.asarray(problem.x_star, float).reshape(-1))
    return "\n".join(
        [
            f'"""Generated by benchmarks/baselines.py for the problem {problem.name!r}; '
            'do not edit."""',
            "",
            "import numpy as np",
            "from numba import njit, prange",
            "",
            f"XIDX = np.array([{xidx}], dtype=np.int64)",
            f"XSTAR = np.array([{xstar}])",
            f"STATE_SIZE = {problem.state_size}",
            "",
            "",
            rhs_source(problem.params),
            "",
            "",
            outside_source(problem.params, problem.x_index, problem.domain),
            integrators,
        ]
    )


_LOADED: dict = {}


def load(problem):
    """The compiled module of `problem` (generated, written and imported once)."""
    text = module_source(problem)
    key = (problem.name, hash(text))
    if key in _LOADED:
        return _LOADED[key]
    GENERATED.mkdir(exist_ok=True)
    ignore = GENERATED / ".gitignore"
    if not ignore.exists():
        ignore.write_text("*\n")
    path = GENERATED / f"wp_{problem.name}.py"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)
    name = f"_wp_generated_{problem.name}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    _LOADED[key] = module
    return module


# ----------------------------------------------------------------------------------
# Python-level drivers.


def bounds_for(Y0, x_star, divergence_bound):
    """nejax's divergence bound per trajectory:
    `divergence_bound * (1 + max|y(0)| + max|x*|)` (infinite when `None`)."""
    if divergence_bound is None:
        return np.full(Y0.shape[0], np.inf)
    return divergence_bound * (1.0 + np.max(np.abs(Y0), axis=1) + np.max(np.abs(x_star)))


def run(method, problem, Y0, t_end, num_saves, *, rtol=None, atol=None, dt=None,
        parallel=False, num_chunks=1, max_steps=100_000):
    """Integrate the rows of `Y0` from 0 to `t_end`: returns a dict with `x` (final
    actions, flat), `ne` (NE error at `num_saves` times), `status`, `steps`
    (accepted, rejected)."""
    mod = load(problem)
    B = Y0.shape[0]
    n = problem.x_index.shape[0]
    ts = np.linspace(0.0, t_end, num_saves)
    bounds = bounds_for(Y0, np.asarray(problem.x_star), problem.divergence_bound)
    x_out = np.zeros((B, n))
    ne_out = np.zeros((B, num_saves))
    status = np.zeros(B, np.int64)
    steps = np.zeros((B, 2), np.int64)
    if method == "tsit5":
        args = (Y0, float(t_end), ts, float(rtol), float(atol), bounds, int(max_steps),
                x_out, ne_out, status, steps)
        if parallel:
            mod.tsit5_parallel(*args, int(num_chunks))
        else:
            mod.tsit5_serial(*args)
    elif method == "rk4":
        num_steps = int(round(t_end / dt))
        args = (Y0, float(t_end), num_steps, ts, bounds, x_out, ne_out, status, steps)
        if parallel:
            mod.rk4_parallel(*args, int(num_chunks))
        else:
            mod.rk4_serial(*args)
    else:
        raise ValueError(f"unknown method {method!r}")
    return dict(x=x_out, ne=ne_out, status=status, steps=steps)


def scipy_loop(problem, Y0, t_end, num_saves, *, method, rtol, atol):
    """`solve_ivp` per trajectory with the compiled right-hand side (one call of the
    generated `rhs_new` per evaluation) and `t_eval` at the save times."""
    from scipy.integrate import solve_ivp

    mod = load(problem)
    rhs_new = mod.rhs_new
    ts = np.linspace(0.0, t_end, num_saves)
    xstar = np.asarray(problem.x_star, float).reshape(-1)
    xidx = problem.x_index

    def f(t, y):
        return rhs_new(y)

    B = Y0.shape[0]
    x_out = np.zeros((B, xidx.shape[0]))
    ne_out = np.full((B, num_saves), np.nan)
    status = np.zeros(B, np.int64)
    steps = np.zeros((B, 2), np.int64)
    for b in range(B):
        sol = solve_ivp(f, (0.0, t_end), Y0[b], method=method, rtol=rtol, atol=atol,
                        t_eval=ts)
        status[b] = 0 if sol.success else 1
        xs = sol.y[xidx]
        ne_out[b, : xs.shape[1]] = np.linalg.norm(xs - xstar[:, None], axis=0)
        x_out[b] = sol.y[xidx, -1]
        steps[b, 0] = sol.nfev
    return dict(x=x_out, ne=ne_out, status=status, steps=steps)
