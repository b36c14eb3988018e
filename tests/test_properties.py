"""Property tests: random strongly monotone quadratic games, random agents and random
connected graphs. Whenever the certificate says the loop is stable, the simulated
internal-model loop reaches the linear-solve NE $-Q^{-1} r$ at the certificate's rate.

A game's costs are static, so every example compiles `certify` once and then certifies
several loops (agents, graphs and initial conditions drawn afresh reuse the compiled
code). Each loop is checked against the exact solution of the linear closed loop,
$y(t) = y^* + e^{A t}(y(0) - y^*)$ with $A$ the Jacobian of `ClosedLoop.vector_field`
on the raw state (no change of coordinates, so independent of `certify`'s). The first
examples with at most `SIMULATE_UP_TO_ACTIONS` actions (among them hypothesis's first,
minimal, example) also run `nx.simulate` on all their loops, in one `vmap` (one diffrax
compilation per example, the expensive part).
"""

from helpers import quadratic_game
from hypothesis import given, HealthCheck, settings, strategies as st
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.stats

import nejax as nx


LOOPS_PER_EXAMPLE = 4
SIMULATE_UP_TO_ACTIONS = 4


def random_quadratic(rng, sizes, mu):
    """$Q = \\mu I + C C^\\top / n + A$, $A$ antisymmetric with zero diagonal blocks (so
    the diagonal blocks of $Q$ are symmetric): $\\tfrac12(Q + Q^\\top) \\succeq \\mu I$."""
    n = sum(sizes)
    C = rng.normal(size=(n, n))
    A = rng.normal(size=(n, n))
    A = A - A.T
    o = 0
    for s in sizes:
        A[o : o + s, o : o + s] = 0.0
        o += s
    return mu * np.eye(n) + C @ C.T / n + A, rng.normal(size=n)


def random_agents(rng, orders, sizes):
    """Order-r agents with random Hurwitz prediction polynomials and a constant
    disturbance each. For $S = 0$, $D = I$ the gain $K = \\mathrm{diag}(k)$ gives
    $\\sigma(S - K D) = -k$."""
    coefficients, gains = [], []
    for r, s in zip(orders, sizes):
        # c_{r-1} s^{r-1} + ... + 1 with positive coefficients is Hurwitz for r <= 3.
        coefficients.append(list(rng.uniform(0.5, 2.0, size=r - 1)))
        gains.append(np.diag(rng.uniform(0.5, 3.0, size=s)))
    return nx.Agents(
        order=list(orders),
        coefficients=coefficients,
        disturbance=[nx.disturbance.constant(s) for s in sizes],
        K=gains,
    )


def random_graph(rng, n):
    """A random connected graph: a random spanning tree plus each other pair with
    probability 0.4, weights in [1, 3]. Its edge list holds every ordered pair (zero
    weight off the graph), so all graphs on `n` nodes share one compilation."""
    order = rng.permutation(n)
    a = np.zeros((n, n))
    for k in range(1, n):
        parent = order[rng.integers(k)]
        a[order[k], parent] = a[parent, order[k]] = 1.0
    extra = np.triu(rng.random((n, n)) < 0.4, 1)
    a = np.maximum(a, extra + extra.T)
    w = rng.uniform(1.0, 3.0, size=(n, n))
    s, r = np.nonzero(~np.eye(n, dtype=bool))
    return nx.Graph(a * (w + w.T) / 2, senders=s, receivers=r)


def rate_measurable(cert):
    """Whether a decay rate can be read off a window of `6 / rate`: the slowest mode is
    real, or oscillates at least twice in the window (a slower oscillation makes the
    slope over the window depend on its phase)."""
    slow = cert.spectrum[cert.spectrum.real >= cert.abscissa - 1e-9]
    omega = np.max(np.abs(slow.imag))
    return omega == 0.0 or omega >= 2 * np.pi * abs(cert.abscissa) / 3


def envelope_slope(ts, err):
    """Slope of the log of an envelope that ignores the oscillation of complex modes
    (the running maximum towards the far end: from the end for a decay, from the start
    for a growth), fitted over the second half."""
    growing = err[-1] > err[0]
    env = (
        np.maximum.accumulate(err)
        if growing
        else np.maximum.accumulate(err[::-1])[::-1]
    )
    keep = (ts >= ts[-1] / 2) & np.isfinite(env) & (env > 0)
    return scipy.stats.linregress(ts[keep], np.log(env[keep])).slope


def exact_ne_error(game, A, equilibrium, unravel, y0, x_star, ts):
    """$\\|x(t) - x^*\\|$ of the linear loop, by powers of $e^{A\\,dt}$ (numpy)."""
    flat_eq = np.asarray(ravel_pytree(equilibrium)[0])
    where = unravel(jnp.arange(flat_eq.shape[0], dtype=flat_eq.dtype))
    actions = np.asarray(where.actions)[game.padded_index()[1]].round().astype(int)
    d = np.asarray(ravel_pytree(y0)[0]) - flat_eq
    step = scipy.linalg.expm(np.asarray(A) * (ts[1] - ts[0]))
    errs = []
    for _ in ts:
        errs.append(np.linalg.norm(flat_eq[actions] + d[actions] - x_star))
        d = step @ d
    return np.array(errs)


def match_multiset(got, want, tol):
    got = list(np.asarray(got))
    for w in np.asarray(want):
        k = int(np.argmin([abs(g - w) for g in got]))
        assert abs(got[k] - w) < tol * max(1.0, abs(w)), (w, got[k])
        got.pop(k)
    return np.array(got)


@st.composite
def structures(draw):
    n_agents = draw(st.integers(2, 6))
    sizes = draw(st.lists(st.integers(1, 3), min_size=n_agents, max_size=n_agents))
    orders = draw(st.lists(st.integers(1, 3), min_size=n_agents, max_size=n_agents))
    seed = draw(st.integers(0, 2**31 - 1))
    return tuple(sizes), tuple(orders), seed


@settings(
    max_examples=3,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)
@given(structures())
def test_certified_loops_reach_the_linear_solve_ne_at_the_certified_rate(structure):
    sizes, orders, seed = structure
    rng = np.random.default_rng(seed)
    n_agents, n = len(sizes), sum(sizes)
    Q, r = random_quadratic(rng, sizes, mu=rng.uniform(0.3, 1.0))
    game = quadratic_game(Q, r, sizes)
    x_star = -np.linalg.solve(Q, r)

    loops = []
    for _ in range(LOOPS_PER_EXAMPLE):
        agents, graph = random_agents(rng, orders, sizes), random_graph(rng, n_agents)
        cert = nx.certify(game, agents, graph, x_star=x_star)
        assert cert.exact and cert.global_verdict
        assert cert.mu == pytest.approx(np.linalg.eigvalsh((Q + Q.T) / 2)[0], rel=1e-8)
        assert cert.theta == pytest.approx(np.linalg.norm(Q, 2), rel=1e-8)
        lap = np.asarray(graph.laplacian)
        assert cert.lambda2 == pytest.approx(np.linalg.eigvalsh(lap)[1])
        assert all(c.ok for c in cert.agents)
        if abs(cert.abscissa) < 0.02:
            continue  # too close to marginal for a rate to be measured
        x0 = rng.normal(size=n)
        est0 = rng.normal(size=(n_agents, n))
        w0 = rng.normal(size=(n_agents, max(sizes)))
        loops.append((agents, graph, cert, x0, est0, w0))

        # The exact linear solution in the raw coordinates.
        A, eq, unravel = nx.loop_jacobian(game, agents, graph, x_star=x_star)
        # Every certified mode is a mode of the raw loop; what was set aside (sigma(S)
        # = 0, unused own estimates, and the padding entries, which relax at -1/c)
        # is never unstable.
        rest = match_multiset(np.linalg.eigvals(np.asarray(A)), cert.spectrum, 1e-6)
        assert np.all(rest.real < 1e-6)
        ts = np.linspace(0.0, 12.0 / abs(cert.abscissa), 241)
        y0 = nx.ClosedLoop(game, agents, graph).initial_state(
            x0, estimates0=est0, w0=w0
        )
        err = exact_ne_error(game, A, eq, unravel, y0, x_star, ts)
        if cert.stable:
            assert err[-1] < 1e-3 * max(1.0, err.max())
        else:
            assert err[-1] > 100.0 * err[0]
        if rate_measurable(cert):
            assert envelope_slope(ts, err) == pytest.approx(cert.abscissa, rel=0.15)

    fast = [loop for loop in loops if abs(loop[2].abscissa) >= 0.05]
    if n > SIMULATE_UP_TO_ACTIONS or not fast:
        return
    stack = lambda *xs: jnp.stack([jnp.asarray(x) for x in xs])  # noqa: E731
    agents = jax.tree_util.tree_map(stack, *[loop[0] for loop in fast])
    graphs = nx.Graph.stack([loop[1] for loop in fast])
    t1 = jnp.array([10.0 / abs(loop[2].abscissa) for loop in fast])
    x0, est0, w0 = (stack(*[loop[k] for loop in fast]) for k in (3, 4, 5))

    def run(agents, graph, t1, x0, est0, w0):
        return nx.simulate(
            game,
            agents,
            t1=t1,
            graph=graph,
            x0=x0,
            estimates0=est0,
            w0=w0,
            x_star=x_star,
            num_saves=121,
            rtol=1e-9,
            atol=1e-9,
            throw=False,
        )

    sol = jax.vmap(run)(agents, graphs, t1, x0, est0, w0)
    for j, loop in enumerate(fast):
        cert = loop[2]
        ts, err = np.asarray(sol.ts[j]), np.asarray(sol.ne_error[j])
        if cert.stable:
            assert sol.status[j] == "successful"
            assert err[-1] < 1e-3 * max(1.0, err.max())
            if rate_measurable(cert):
                slope = envelope_slope(ts, err)
                assert slope == pytest.approx(cert.abscissa, rel=0.15)
        else:
            assert sol.status[j] in ("diverged", "successful")
            assert err[np.isfinite(err)][-1] > 100.0 * err[0]
