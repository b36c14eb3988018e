"""Bad input, across the API and the command line: each row is a call a user might
make, the exception it must raise, a phrase of its message, and whether the mistake is
structural (seen from the arguments alone), in which case nothing may have been
compiled by the time it is reported. A failing element of a batch is marked in its
status and the rest is returned."""

import re
import subprocess
import sys
import types

import diffrax
import equinox as eqx
from helpers import COMPILES, quadratic_game
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import nejax as nx
from nejax._cli import cli as _cli
from nejax._experiments import plot as _plot


KEY = jax.random.PRNGKey(0)
GAME3 = quadratic_game(2.0 * np.eye(3) + 0.5, np.ones(3))
X3 = -np.linalg.solve(2.0 * np.eye(3) + 0.5, np.ones(3))
CONSTANT1 = nx.disturbance.constant(1)
AGENTS1 = nx.Agents(order=1, disturbance=CONSTANT1)
AGENTS2 = nx.Agents(order=2, disturbance=CONSTANT1)
RING3 = nx.Graph.ring(3)
BOX3 = nx.Box(np.zeros((3, 1)), np.ones((3, 1)))
RING_BATCH = nx.Graph.stack([RING3, RING3])
W3 = np.zeros((4, 3, 1))
# What the figures read of a run (no simulation needed to reach their checks).
RUN3 = types.SimpleNamespace(ts=np.linspace(0.0, 1.0, 3), ne_error=np.ones(3),
                             x_star=np.ones((3, 1)), actions=np.ones((3, 3, 1)))


def _vectorised_cost(i, x):
    return x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) + x[i, 0]


VGAME = nx.Game(_vectorised_cost, num_agents=3)
VQUARTIC = nx.Game(lambda i, x: x[i, 0] ** 4 + x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) + x[i, 0], num_agents=3)


def simulate(**kw):
    options = dict(t1=1.0, x_star=X3)
    options.update(kw)
    game = options.pop("game", GAME3)
    agents = options.pop("agents", AGENTS1)
    return nx.simulate(game, agents, **options)


def montecarlo(**kw):
    options = dict(n=4, t1=1.0, key=KEY, x_star=X3, progress=False)
    options.update(kw)
    game = options.pop("game", GAME3)
    agents = options.pop("agents", AGENTS1)
    W = options.pop("W", BOX3)
    return nx.montecarlo(game, agents, W, **options)


def tune(**kw):
    options = dict(steps=1, key=KEY, t1=1.0, W=W3, validation=W3, x_star=X3, progress=False)
    options.update(kw)
    game = options.pop("game", GAME3)
    agents = options.pop("agents", AGENTS1)
    return nx.tune(game, agents, **options)


def certify(**kw):
    options = dict(x_star=X3)
    options.update(kw)
    graph = options.pop("graph", None)
    return nx.certify(GAME3, AGENTS1, graph, **options)


def disconnected(n=3):
    a = np.zeros((n, n))
    a[0, 1] = a[1, 0] = 1.0
    return nx.Graph(a)


SPLIT_BATCH = nx.Graph.stack([RING3, disconnected()])
# F(x) = -(2 I + 0.5) x + 1: x' = -F(x) runs away from the NE.
UNSTABLE3 = quadratic_game(-(2.0 * np.eye(3) + 0.5), np.ones(3))
PGAME3 = nx.Game(lambda i, x, p: x[i, 0] ** 2 + p["a"][i] * x[i, 0], num_agents=3, params={"a": np.ones(3)})


def _transient_before_the_start():
    cov = nx.stationary_covariance(GAME3, AGENTS1, None, nx.Noise(gradient=0.1), x_star=X3)
    return cov.transient_mean_square([-1.0, 1.0])


def _growing_graph_batches():
    sizes = iter([1, 2])
    return lambda key: nx.Graph.stack([RING3] * next(sizes))


def _log_barrier(i, x):
    return jnp.sum(x[i] ** 2) - jnp.log(1.0 - jnp.sum(x))


def _no_root(x):
    return x[0] ** 3 / 3 + x[0]  # F(x) = x^2 + 1 has no root


def _python_if(i, x):
    return x[i, 0] ** 2 if x[i, 0] > 0 else -x[i, 0]


# (id, call, exception, phrase of the message, structural)
S, C = True, False
CASES = [
    # simulate: the solve's arguments
    ("simulate t1 < 0", lambda: simulate(t1=-1.0), ValueError, "`t1` must be greater than `t0`", S),
    ("simulate t1 nan", lambda: simulate(t1=np.nan), ValueError, "`t1` must be a finite number", S),
    ("simulate t1 = 0", lambda: simulate(t1=0.0), ValueError, "`t1` must be greater than `t0`", S),
    ("simulate t0 > t1", lambda: simulate(t0=2.0, t1=1.0), ValueError, "greater than `t0` = 2", S),
    ("simulate t1 string", lambda: simulate(t1="10"), TypeError, "`t1` must be a real number", S),
    ("simulate num_saves 1", lambda: simulate(num_saves=1), ValueError, "`num_saves` must be an integer >= 2", S),
    ("simulate num_saves 0", lambda: simulate(num_saves=0), ValueError, "`num_saves` must be an integer >= 2", S),
    ("simulate num_saves float", lambda: simulate(num_saves=20.5), TypeError, "`num_saves` must be an integer", S),
    ("simulate tolerances < 0", lambda: simulate(rtol=-1.0, atol=-1.0), ValueError, "`rtol` must be >= 0", S),
    ("simulate tolerances 0", lambda: simulate(rtol=0.0, atol=0.0), ValueError, "are both 0", S),
    ("simulate rtol nan", lambda: simulate(rtol=np.nan), ValueError, "`rtol` must be a finite", S),
    ("simulate max_steps 0", lambda: simulate(max_steps=0), ValueError, "`max_steps` must be an integer >= 1", S),
    ("simulate max_steps float", lambda: simulate(max_steps=1e4), TypeError, r"`max_steps` must be an integer.*pass 10000", S),
    ("simulate solver string", lambda: simulate(solver="tsit5"), TypeError, "not the string 'tsit5'", S),
    ("simulate solver class", lambda: simulate(solver=diffrax.Tsit5), TypeError, r"pass `diffrax.Tsit5\(\)`, not the class", S),
    ("simulate adjoint", lambda: simulate(adjoint="backsolve"), TypeError, "`adjoint` must be a diffrax adjoint", S),
    ("simulate ts outside", lambda: simulate(ts=np.linspace(0, 2, 5)), ValueError, r"`ts` must lie in \[t0, t1\] = \[0, 1\]", S),
    ("simulate ts unsorted", lambda: simulate(ts=np.array([0.5, 0.1])), ValueError, "`ts` must be sorted", S),
    ("simulate ts 2-d", lambda: simulate(ts=np.zeros((2, 2))), ValueError, "`ts` must be a non-empty 1-d array", S),
    ("simulate ts empty", lambda: simulate(ts=np.zeros(0)), ValueError, "`ts` must be a non-empty 1-d array", S),
    ("simulate ts nan", lambda: simulate(ts=np.array([0.0, np.nan])), ValueError, "`ts` holds NaN or inf", S),
    ("simulate dt0 < 0", lambda: simulate(dt0=-0.1), ValueError, "`dt0` must be > 0", S),
    ("simulate divergence_bound < 0", lambda: simulate(divergence_bound=-1.0), ValueError, "`divergence_bound` must be > 0", S),
    ("simulate throw string", lambda: simulate(throw="no"), TypeError, "`throw` must be True or False", S),
    # simulate: initial conditions and structure
    ("simulate x0 shape", lambda: simulate(x0=np.zeros(2)), ValueError, r"`x0` must have the game's profile shape \(3,\)", S),
    ("simulate x0 nan", lambda: simulate(x0=np.array([0.0, np.nan, 0.0])), ValueError, "`x0` holds NaN or inf", S),
    ("simulate x0 ragged", lambda: simulate(x0=[0.0, [1.0, 2.0], 0.0]), ValueError, "`x0` must be an array of the game's profile shape", S),
    ("simulate w0 shape", lambda: simulate(w0=np.zeros((3, 2))), ValueError, r"`w0` must have shape \(3, 1\)", S),
    ("simulate w0 list", lambda: simulate(w0=[np.zeros(1), np.zeros(2), np.zeros(1)]), ValueError, r"`w0\[1\]` must have the size", S),
    ("simulate w0 list length", lambda: simulate(w0=[np.zeros(1)] * 2), ValueError, "`w0` as a list needs one entry per agent", S),
    ("simulate w0 inf", lambda: simulate(w0=np.full((3, 1), np.inf)), ValueError, "`w0` holds NaN or inf", S),
    ("simulate xi0 nan", lambda: simulate(xi0=np.full((3, 1), np.nan)), ValueError, "`xi0` holds NaN or inf", S),
    ("simulate xi0 string", lambda: simulate(xi0="zero"), ValueError, "`xi0` must be None, an array of shape \\(N, q\\) or 'zero_estimate'", S),
    ("simulate v0 shape", lambda: simulate(agents=AGENTS2, v0=np.zeros(3)), ValueError, r"`v0` must have shape \(1, 3\)", S),
    ("simulate estimates0 full info", lambda: simulate(estimates0=np.zeros((3, 3))), ValueError, "`estimates0` is for partial information", S),
    ("simulate estimates0 shape", lambda: simulate(graph=RING3, estimates0=np.zeros(3)), ValueError, r"`estimates0` must have shape \(3, 3\)", S),
    ("simulate x_star shape", lambda: simulate(x_star=np.zeros(4)), ValueError, "`x_star` must have the game's profile shape", S),
    ("simulate x_star nan", lambda: simulate(x_star=np.full(3, np.nan)), ValueError, "`x_star` holds NaN or inf", S),
    ("simulate game type", lambda: simulate(game="game"), TypeError, "`game` must be a `nejax.Game`", S),
    ("simulate agents type", lambda: simulate(agents=None), TypeError, "`agents` must be a `nejax.Agents`", S),
    ("simulate graph type", lambda: simulate(graph=np.ones((3, 3))), TypeError, "`graph` must be a `nejax.Graph` or None", S),
    ("simulate graph size", lambda: simulate(graph=nx.Graph.ring(4)), ValueError, "`graph` has 4 nodes but the game has 3 agents", S),
    ("simulate graph disconnected", lambda: simulate(graph=disconnected()), ValueError, "`graph` is disconnected", S),
    ("simulate graph batch", lambda: simulate(graph=RING_BATCH), ValueError, "`graph` is a batch of 2 graphs", S),
    ("simulate agents count", lambda: simulate(agents=nx.Agents(order=[1, 2])), ValueError, "`agents` describes 2 agents but the game has 3", S),
    ("simulate disturbance size", lambda: simulate(agents=nx.Agents(disturbance=nx.disturbance.constant(2))), ValueError, "disturbance has 2 outputs but its action size is 1", S),
    ("simulate x0 outside domain", lambda: simulate(game=nx.Game(_log_barrier, num_agents=2), x0=np.full((2, 1), 0.6), x_star=np.zeros((2, 1)), agents=nx.Agents()), ValueError, "`x0`: the costs or their gradients are not finite", C),
    # Game
    ("Game num_agents float", lambda: nx.Game(_vectorised_cost, num_agents=2.7), TypeError, r"`num_agents` must be an integer, got 2.7", S),
    ("Game num_agents 0", lambda: nx.Game(_vectorised_cost, num_agents=0), ValueError, "`num_agents` must be an integer >= 1", S),
    ("Game dim 0", lambda: nx.Game(_vectorised_cost, num_agents=2, dim=0), ValueError, "`dim` must be an integer >= 1", S),
    ("Game num_agents missing", lambda: nx.Game(_vectorised_cost), ValueError, "`num_agents` is required with a vectorised", S),
    ("Game action_sizes vectorised", lambda: nx.Game(_vectorised_cost, num_agents=2, action_sizes=[1, 1]), ValueError, "`action_sizes` goes with a sequence", S),
    ("Game empty", lambda: nx.Game([]), TypeError, "`costs` must be a callable", S),
    ("Game not callable", lambda: nx.Game([lambda x: x[0], 3.0]), TypeError, "`costs` must be a callable", S),
    ("Game string", lambda: nx.Game("cost"), TypeError, "`costs` must be a callable", S),
    ("Game count mismatch", lambda: nx.Game([_no_root, _no_root], num_agents=3), ValueError, "`num_agents`=3 but 2 costs were given", S),
    ("Game dim with list", lambda: nx.Game([_no_root], dim=2), ValueError, "`dim` goes with a vectorised cost", S),
    ("Game action_sizes length", lambda: nx.Game([_no_root, _no_root], action_sizes=[1]), ValueError, "`action_sizes` must hold one size per cost", S),
    ("Game action_sizes 0", lambda: nx.Game([_no_root, _no_root], action_sizes=[1, 0]), ValueError, r"`action_sizes\[1\]` must be an integer >= 1", S),
    ("Game action_sizes float", lambda: nx.Game([_no_root, _no_root], action_sizes=[1, 1.5]), TypeError, r"`action_sizes\[1\]` must be an integer", S),
    ("Game cost vector", lambda: nx.Game(lambda i, x: x[i] ** 2, num_agents=3), ValueError, r"must return a scalar, but the cost returned shape \(1,\)", S),
    ("Game cost int", lambda: nx.Game(lambda i, x: 1, num_agents=3), TypeError, "must return a floating-point scalar", S),
    ("Game cost numpy index", lambda: nx.Game(lambda i, x: np.ones(3)[i] * x[i, 0] ** 2, num_agents=3), TypeError, "converts a traced value to numpy", S),
    ("Game cost python if", lambda: nx.Game(_python_if, num_agents=3), TypeError, "Python control flow", S),
    ("Game action_sizes forgotten", lambda: nx.Game([lambda x: x[0:2] @ jnp.ones(2), lambda x: x[2:4] @ jnp.ones(2)]), ValueError, "is that missing", S),
    ("Game params string", lambda: nx.Game(lambda i, x, p: x[i, 0] ** 2, num_agents=2, params={"a": "x"}), TypeError, "`params` leaves must be", S),
    # nash_equilibrium
    ("NE constant cost", lambda: nx.Game(lambda i, x: 0.0 * jnp.sum(x) + 1.0, num_agents=2).nash_equilibrium(), nx.NashEquilibriumError, "Jacobian of F is singular", C),
    ("NE concave game", lambda: nx.Game(lambda i, x: -x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) + x[i, 0], num_agents=2).nash_equilibrium(), nx.NashEquilibriumError, "maximum or saddle for agent 0", C),
    ("NE no root", lambda: nx.Game([_no_root]).nash_equilibrium(np.ones(1), max_steps=20), nx.NashEquilibriumError, r"did not converge: no root with \|\|F\(x\)\|\| <= tol", C),
    ("NE x0 shape", lambda: VGAME.nash_equilibrium(np.zeros(3)), ValueError, r"`x0` must have the game's profile shape \(3, 1\)", S),
    ("NE x0 nan", lambda: VGAME.nash_equilibrium(np.full((3, 1), np.nan)), ValueError, "`x0` holds NaN or inf", S),
    ("NE x0 outside domain", lambda: nx.Game(_log_barrier, num_agents=2).nash_equilibrium(np.full((2, 1), 0.6)), ValueError, "is NaN or inf at the initial guess", C),
    ("NE max_steps 0", lambda: VGAME.nash_equilibrium(max_steps=0), ValueError, "`max_steps` must be an integer >= 1", S),
    ("NE tolerances", lambda: VGAME.nash_equilibrium(rtol=-1.0), ValueError, "`rtol` must be >= 0", S),
    ("NE game type", lambda: nx.nash_equilibrium("game"), TypeError, "`game` must be a `nejax.Game`", S),
    # Agents and exosystems
    ("Agents K nan", lambda: nx.Agents(disturbance=CONSTANT1, K=np.full((1, 1), np.nan)), ValueError, "`K` holds NaN or inf", S),
    ("Agents K shape", lambda: nx.Agents(disturbance=CONSTANT1, K=np.ones((2, 1))), ValueError, r"`K` must have shape \(q_i, n_i\) = \(1, 1\)", S),
    ("Agents K not Hurwitz", lambda: nx.Agents(disturbance=CONSTANT1, K=np.zeros((1, 1))), ValueError, "`K` does not make S - K D Hurwitz", S),
    ("Agents poles count", lambda: nx.Agents(disturbance=CONSTANT1, observer_poles=[-1.0, -2.0]), ValueError, "`poles` must hold q = 1 values", S),
    ("Agents poles unstable", lambda: nx.Agents(disturbance=CONSTANT1, observer_poles=[0.5]), ValueError, "`poles` must lie in the open left half-plane", S),
    ("Agents poles nan", lambda: nx.Agents(disturbance=CONSTANT1, observer_poles=[np.nan]), ValueError, "`poles` must be finite", S),
    ("Agents poles strings", lambda: nx.Agents(disturbance=CONSTANT1, observer_poles=["a"]), TypeError, "`poles` must be numbers", S),
    ("Agents b < 0", lambda: nx.Agents(order=2, b=-1.0), ValueError, "`b` must have c_1 > 0", S),
    ("Agents b = 0", lambda: nx.Agents(order=2, b=0.0), ValueError, "`b` must have c_1 > 0", S),
    ("Agents b nan", lambda: nx.Agents(order=2, b=np.nan), ValueError, "`coefficients` holds NaN or inf", S),
    ("Agents coefficients unstable", lambda: nx.Agents(order=3, coefficients=[-1.0, 1.0]), ValueError, "is not Hurwitz", S),
    ("Agents coefficients count", lambda: nx.Agents(order=3, coefficients=[1.0]), ValueError, "needs 2 finite prediction coefficients", S),
    ("Agents c_(r-1) = 0", lambda: nx.Agents(order=3, coefficients=[1.0, 0.0]), ValueError, "`coefficients` must have c_2 > 0", S),
    ("Agents order 0", lambda: nx.Agents(order=0), ValueError, "`order` must be an integer >= 1", S),
    ("Agents order float", lambda: nx.Agents(order=1.5), TypeError, "`order` must be an integer", S),
    ("Agents order bool", lambda: nx.Agents(order=True), TypeError, "`order` must be an integer, got the boolean", S),
    ("Agents per-agent lengths", lambda: nx.Agents(order=[1, 2], b=[1.0, 1.0, 1.0]), ValueError, "one entry per agent", S),
    ("Agents empty", lambda: nx.Agents(order=[]), ValueError, "Per-agent arguments must not be empty", S),
    ("Agents b for order 1", lambda: nx.Agents(order=1, b=1.0), ValueError, "`b` is the prediction gain of order-2 agents", S),
    ("Agents b and coefficients", lambda: nx.Agents(order=2, b=1.0, coefficients=[1.0]), ValueError, "pass `b` or `coefficients`, not both", S),
    ("Agents disturbance type", lambda: nx.Agents(disturbance=[CONSTANT1, 3.0]), TypeError, "agent 1: `disturbance` must be an `nejax.disturbance.Exosystem`", S),
    ("Agents K without exosystem", lambda: nx.Agents(K=np.eye(1)), ValueError, "need a `disturbance` exosystem", S),
    ("Agents K and poles", lambda: nx.Agents(disturbance=CONSTANT1, K=np.eye(1), observer_poles=[-1.0]), ValueError, "pass `K` or `observer_poles`, not both", S),
    ("Agents internal_model string", lambda: nx.Agents(internal_model="yes"), TypeError, "`internal_model` must be True or False", S),
    ("Exosystem unobservable", lambda: nx.disturbance.Exosystem(np.zeros((2, 2)), [[1.0, 0.0]]), ValueError, r"\(S, D\) is not observable", S),
    ("Exosystem unstable", lambda: nx.disturbance.Exosystem(np.eye(2), np.eye(2)), ValueError, "must be marginally stable", S),
    ("Exosystem D shape", lambda: nx.disturbance.Exosystem(np.zeros((2, 2)), np.eye(3)), ValueError, "`D` must have shape", S),
    ("tones not distinct", lambda: nx.disturbance.bias_and_tones([1.0, 1.0]), ValueError, "`omegas` must be distinct", S),
    ("tone frequency < 0", lambda: nx.disturbance.sinusoid(-1.0), ValueError, "`omegas` must be positive", S),
    # Graph
    ("Graph not symmetric", lambda: nx.Graph(np.array([[0.0, 1, 0], [0, 0, 1], [0, 1, 0]])), ValueError, "not symmetric", S),
    ("Graph negative", lambda: nx.Graph(np.array([[0.0, -1], [-1, 0]])), ValueError, "negative weights", S),
    ("Graph self-loop", lambda: nx.Graph(np.eye(2)), ValueError, "self-loops", S),
    ("Graph not square", lambda: nx.Graph(np.ones((3, 2))), ValueError, r"square \(N, N\)", S),
    ("Graph nan", lambda: nx.Graph(np.array([[0.0, np.nan], [np.nan, 0.0]])), ValueError, "NaN or inf", S),
    ("Graph strings", lambda: nx.Graph([["a", "b"], ["c", "d"]]), TypeError, "`adjacency` must be a square", S),
    ("Graph ring 1", lambda: nx.Graph.ring(1), ValueError, "`n` must be an integer >= 2", S),
    ("Graph ring float", lambda: nx.Graph.ring(2.5), TypeError, "`n` must be an integer", S),
    ("Graph star center", lambda: nx.Graph.star(3, center=3), ValueError, r"`center` must be a node index in \[0, 3\)", S),
    ("Graph random p", lambda: nx.Graph.random(4, key=KEY, edge_probability=1.5), ValueError, r"`edge_probability` must lie in \[0, 1\]", S),
    ("Graph random key int", lambda: nx.Graph.random(4, key=3), TypeError, r"pass `key=jax.random.key\(3\)`", S),
    ("Graph stack empty", lambda: nx.Graph.stack([]), ValueError, "at least one graph", S),
    ("Graph stack sizes", lambda: nx.Graph.stack([RING3, nx.Graph.ring(4)]), ValueError, "same number of nodes", S),
    # Sets
    ("Box nan", lambda: nx.Box(np.array([0.0, np.nan]), 1.0), ValueError, "Box: `low` holds NaN or inf", S),
    ("Box low > high", lambda: nx.Box(np.ones(2), np.zeros(2)), ValueError, "`Box` needs `low <= high`", S),
    ("Box shapes", lambda: nx.Box(np.zeros(2), np.ones(3)), ValueError, "must broadcast together", S),
    ("Ball center nan", lambda: nx.Ball(np.array([np.nan, 0.0]), 1.0), ValueError, "Ball: `center` holds NaN or inf", S),
    ("Ball radius < 0", lambda: nx.Ball(np.zeros(2), -1.0), ValueError, "Ball: `radius` must be >= 0", S),
    ("RandomGraphs p", lambda: nx.RandomGraphs(1.5), ValueError, r"`edge_probability` must lie in \[0, 1\]", S),
    # montecarlo
    ("montecarlo n float", lambda: montecarlo(n=2.7), TypeError, r"`n` must be an integer, got 2.7", S),
    ("montecarlo n 0", lambda: montecarlo(n=0), ValueError, "`n` must be an integer >= 1", S),
    ("montecarlo n missing", lambda: montecarlo(n=None), ValueError, "`n` is required when `W` is a `Box`", S),
    ("montecarlo key missing", lambda: montecarlo(key=None), ValueError, "`key` is required to sample `W`", S),
    ("montecarlo key int", lambda: montecarlo(key=0), TypeError, r"pass `key=jax.random.key\(0\)`", S),
    ("montecarlo t1 inf", lambda: montecarlo(t1=np.inf), ValueError, "`t1` must be a finite number", S),
    ("montecarlo t1 0", lambda: montecarlo(t1=0.0), ValueError, "`t1` must be > 0", S),
    ("montecarlo tol 0", lambda: montecarlo(tol=0.0), ValueError, "`tol` must be > 0", S),
    ("montecarlo num_saves 1", lambda: montecarlo(num_saves=1), ValueError, "`num_saves` must be an integer >= 2", S),
    ("montecarlo method", lambda: montecarlo(method="rk4"), ValueError, "`method` must be one of", S),
    ("montecarlo chunk 0", lambda: montecarlo(chunk_size=0), ValueError, "`chunk_size` must be an integer >= 1", S),
    ("montecarlo chunk float", lambda: montecarlo(chunk_size=1.5), TypeError, "`chunk_size` must be an integer", S),
    ("montecarlo divergence_bound", lambda: montecarlo(divergence_bound=-1.0), ValueError, "`divergence_bound` must be > 0", S),
    ("montecarlo rtol", lambda: montecarlo(rtol=-1.0), ValueError, "`rtol` must be >= 0", S),
    ("montecarlo max_steps", lambda: montecarlo(max_steps=0), ValueError, "`max_steps` must be an integer >= 1", S),
    ("montecarlo solver", lambda: montecarlo(solver="dopri5"), TypeError, "not the string 'dopri5'", S),
    ("montecarlo progress", lambda: montecarlo(progress="no"), TypeError, "`progress` must be True or False", S),
    ("montecarlo keep_ne_error", lambda: montecarlo(keep_ne_error=1), TypeError, "`keep_ne_error` must be True or False", S),
    ("montecarlo devices", lambda: montecarlo(devices=3), ValueError, "only 1 local device", S),
    ("montecarlo W shape", lambda: montecarlo(W=nx.Box(np.zeros(3), np.ones(3))), ValueError, "does not broadcast to the exosystem-state shape", S),
    ("montecarlo W array shape", lambda: montecarlo(W=np.zeros((3, 5)), n=None), ValueError, r"`W` as an array must have shape \(n, N, q\)", S),
    ("montecarlo W nan", lambda: montecarlo(W=np.full((2, 3, 1), np.nan), n=None), ValueError, "`W` holds NaN or inf", S),
    ("montecarlo W n mismatch", lambda: montecarlo(W=W3, n=3), ValueError, "`n`=3 but `W` holds 4", S),
    ("montecarlo W None", lambda: montecarlo(W=None), TypeError, "`W` must be a `nejax.Box`", S),
    ("montecarlo graphs type", lambda: montecarlo(graphs="ring"), TypeError, "`graphs` must be None, a `nejax.Graph`", S),
    ("montecarlo graphs size", lambda: montecarlo(graphs=nx.Graph.ring(4)), ValueError, "`graphs` have 4 nodes but the game has 3", S),
    ("montecarlo graphs disconnected", lambda: montecarlo(graphs=SPLIT_BATCH), ValueError, "`graphs`: graph 1 is disconnected", S),
    ("montecarlo graph disconnected", lambda: montecarlo(graphs=disconnected()), ValueError, "`graphs` is disconnected: partial information", S),
    ("montecarlo random graphs key", lambda: montecarlo(W=W3, n=None, key=None, graphs=nx.RandomGraphs()), ValueError, "`key` is required with `RandomGraphs`", S),
    ("montecarlo batched implicit", lambda: montecarlo(method="batched", solver=diffrax.Kvaerno5()), ValueError, "implicit solver", S),
    ("montecarlo agents type", lambda: montecarlo(agents="agents"), TypeError, "`agents` must be a `nejax.Agents`", S),
    # tune
    ("tune t1 < 0", lambda: tune(t1=-1.0), ValueError, "`t1` must be > 0", S),
    ("tune steps < 0", lambda: tune(steps=-1), ValueError, "`steps` must be an integer >= 0", S),
    ("tune steps float", lambda: tune(steps=10.0), TypeError, "`steps` must be an integer", S),
    ("tune key", lambda: tune(key=None), TypeError, "`key` must be a PRNG key", S),
    ("tune optimizer", lambda: tune(optimizer="adam"), TypeError, "`optimizer` must be an `optax.GradientTransformation`", S),
    ("tune loss", lambda: tune(loss="mse"), ValueError, "`loss` must be one of", S),
    ("tune batch_size 0", lambda: tune(batch_size=0), ValueError, "`batch_size` must be an integer >= 1", S),
    ("tune validation_size 0", lambda: tune(validation_size=0), ValueError, "`validation_size` must be an integer >= 1", S),
    ("tune validate_every 0", lambda: tune(validate_every=0), ValueError, "`validate_every` must be an integer >= 1", S),
    ("tune margin 0", lambda: tune(margin=0.0), ValueError, "`margin` must be > 0", S),
    ("tune no validation", lambda: tune(validation=None), ValueError, "pass held-out disturbances as `validation=`", S),
    ("tune xi0", lambda: tune(xi0="zero"), ValueError, "`xi0` must be None, an array", S),
    ("tune num_saves", lambda: tune(num_saves=1), ValueError, "`num_saves` must be an integer >= 2", S),
    ("tune rtol", lambda: tune(rtol=-1.0), ValueError, "`rtol` must be >= 0", S),
    ("tune dt0", lambda: tune(dt0=0.0), ValueError, "`dt0` must be > 0", S),
    ("tune game type", lambda: tune(game=None), TypeError, "`game` must be a `nejax.Game`", S),
    ("tune agents type", lambda: tune(agents="agents"), TypeError, "`agents` must be a `nejax.Agents`", S),
    ("tune W shape", lambda: tune(W=np.zeros((3, 3, 2))), ValueError, re.escape("`W` must give disturbance states w(0) of shape"), C),
    ("tune validation shape", lambda: tune(validation=np.zeros((2, 2))), ValueError, "`validation` must give", C),
    ("tune graphs type", lambda: tune(graphs="ring"), ValueError, "`graphs` must be None, a `nejax.Graph`", C),
    ("tune graphs size", lambda: tune(graphs=nx.Graph.ring(4)), ValueError, "`graphs` have 4 nodes but the game has 3", C),
    ("tune graph disconnected", lambda: tune(graphs=disconnected()), ValueError, "graph 0 is disconnected", C),
    ("tune objective", lambda: tune(objective="robust"), ValueError, "`objective` must be one of 'mean', 'expected', 'worst'", S),
    ("tune method", lambda: tune(method="lyapunov"), ValueError, "`method` must be one of 'auto', 'exact', 'simulated'", S),
    ("tune worst W array", lambda: tune(objective="worst"), TypeError, r"`W` must be a `nejax.Box` or `nejax.Ball` for `objective='worst'`.*use `objective='mean'`", S),
    ("tune expected W sampler", lambda: tune(objective="expected", W=lambda key: W3), TypeError, r"for `objective='expected'` \(the expectation over the set\), got function", S),
    ("tune worst W shape", lambda: tune(objective="worst", W=nx.Box(np.zeros(2), np.ones(2)), validation=None), ValueError, "does not broadcast to the exosystem-state shape", S),
    ("tune expected simulated", lambda: tune(objective="expected", method="simulated", W=BOX3, validation=None), ValueError, "not available with `method='simulated'`; use `objective='mean'`", S),
    ("tune exact itae", lambda: tune(method="exact", loss="itae"), ValueError, "`loss` 'itae' has no exact quadratic form.*'itse' is the exact time-weighted loss", S),
    ("tune expected callable loss", lambda: tune(objective="expected", loss=nx.terminal_error, W=BOX3, validation=None), ValueError, r"`objective='expected'` needs the exact loss.*Use `method='simulated'`", S),
    ("tune exact no internal model", lambda: tune(method="exact", agents=nx.Agents(order=2, disturbance=CONSTANT1, internal_model=False)), ValueError, "the agents have no internal model", S),
    ("tune exact non-quadratic", lambda: tune(game=VQUARTIC, method="exact"), ValueError, r"`tune\(method='exact'\)` needs a quadratic game", C),
    ("tune expected non-quadratic", lambda: tune(game=VQUARTIC, objective="expected", W=BOX3, validation=None), ValueError, "the game is not quadratic", C),
    ("tune num_starts 0", lambda: tune(num_starts=0), ValueError, "`num_starts` must be an integer >= 1", S),
    ("tune inner_steps 0", lambda: tune(inner_steps=0), ValueError, "`inner_steps` must be an integer >= 1", S),
    ("tune inner_warmup < 0", lambda: tune(inner_warmup=-1), ValueError, "`inner_warmup` must be an integer >= 0", S),
    ("tune inner_optimizer", lambda: tune(inner_optimizer="adam"), TypeError, "`inner_optimizer` must be an `optax.GradientTransformation`", S),
    ("tune max_enumeration 31", lambda: tune(max_enumeration=31), ValueError, "`max_enumeration` must be at most 30", S),
    ("tuning_loss_and_grad method", lambda: nx.tuning_loss_and_grad(None, GAME3, AGENTS1, W3, t1=1.0, method="auto"), ValueError, "`method` must be one of 'simulated', 'exact'", S),
    # certify
    ("certify num_samples 0", lambda: certify(num_samples=0), ValueError, "`num_samples` must be an integer >= 1", S),
    ("certify num_samples float", lambda: certify(num_samples=2.5), TypeError, "`num_samples` must be an integer", S),
    ("certify region < 0", lambda: certify(region=-1.0), ValueError, "`region` must be > 0", S),
    ("certify region inf", lambda: certify(region=np.inf), ValueError, "`region` must be a finite number", S),
    ("certify region shape", lambda: certify(region=(np.zeros(2), np.ones(2))), ValueError, "`region` bounds must broadcast", S),
    ("certify region order", lambda: certify(region=(np.ones(3), np.zeros(3))), ValueError, "`region` needs lower <= upper", S),
    ("certify key", lambda: certify(key=3), TypeError, "`key` must be a PRNG key", S),
    ("certify x_star shape", lambda: certify(x_star=np.zeros(2)), ValueError, "`x_star` must have the game's profile shape", S),
    ("certify graph disconnected", lambda: certify(graph=disconnected()), ValueError, "`graph` is disconnected", S),
    ("certify x_star not an NE", lambda: certify(graph=RING3, x_star=X3 + 1.0), ValueError, "`x_star` is not an equilibrium", C),
    ("pseudo-gradient estimates shape", lambda: nx.extended_pseudo_gradient(VGAME, np.zeros((3, 3))), ValueError, r"`estimates` must have shape \(3, 3, 1\)", S),
    ("is_connected batch", lambda: nx.is_connected(RING_BATCH), ValueError, "single graph, not a batch", S),
    ("tune sampler without batch_size", lambda: tune(W=BOX3, validation=None, batch_size=None), ValueError, "is a sampler: pass `batch_size`", C),
    ("tune graph batches change size", lambda: tune(graphs=_growing_graph_batches()), ValueError, "must give batches of the same size every time", C),
    ("montecarlo linear nonlinear", lambda: montecarlo(game=nx.Game(lambda i, x: 0.25 * x[i, 0] ** 4 + x[i, 0] * jnp.sum(x), num_agents=3), method="linear", x_star=np.zeros((3, 1))), ValueError, "`method='linear'` needs an affine closed loop", C),
    # noise (SDEs) and disturbance-model mismatch
    ("Noise < 0", lambda: nx.Noise(gradient=-0.1), ValueError, r"Noise: `gradient` must be >= 0", S),
    ("Noise per agent < 0", lambda: nx.Noise(actuation=[0.1, -0.2, 0.1]), ValueError, r"Noise: `actuation` must be >= 0", S),
    ("Noise nan", lambda: nx.Noise(actuation=np.nan), ValueError, r"Noise: `actuation` holds NaN or inf", S),
    ("Noise inf matrix", lambda: nx.Noise(gradient=np.full((3, 3), np.inf)), ValueError, r"Noise: `gradient` holds NaN or inf", S),
    ("Noise boolean", lambda: nx.Noise(gradient=True), TypeError, r"Noise: `gradient` must be a non-negative number", S),
    ("Noise 3-d", lambda: nx.Noise(gradient=np.ones((3, 3, 1))), ValueError, "must be a scalar, one value per agent", S),
    ("Noise no channel", lambda: nx.Noise(), ValueError, "Noise: no channel is set; pass an intensity for at least one", S),
    ("Noise all zero", lambda: nx.Noise(gradient=0.0), ValueError, r"Noise: every intensity given \(`gradient`\) is zero: that is the noise-free loop. Use `noise=None`", S),
    ("Noise all zero arrays", lambda: nx.Noise(gradient=np.zeros((3, 2)), actuation=[0.0, 0.0, 0.0]), ValueError, r"every intensity given \(`gradient`, `actuation`\) is zero", S),
    ("simulate noise type", lambda: simulate(noise=0.1, key=KEY), TypeError, "`noise` must be a `nejax.Noise`", S),
    ("simulate noise per agent", lambda: simulate(noise=nx.Noise(gradient=[0.1, 0.2]), key=KEY), ValueError, "`noise.gradient` as a 1-d array holds one intensity per agent: it needs 3", S),
    ("simulate noise matrix", lambda: simulate(noise=nx.Noise(actuation=np.eye(2)), key=KEY), ValueError, r"`noise.actuation` as a matrix .* shape \(3, k\)", S),
    ("simulate communication full info", lambda: simulate(noise=nx.Noise(communication=0.1), key=KEY), ValueError, "`noise.communication`: communication noise acts on the estimates", S),
    ("simulate noise without key", lambda: simulate(noise=nx.Noise(gradient=0.1)), ValueError, "`key` is required with `noise`", S),
    ("simulate noise key int", lambda: simulate(noise=nx.Noise(gradient=0.1), key=3), TypeError, r"pass `key=jax.random.key\(3\)`", S),
    ("simulate key without noise", lambda: simulate(key=KEY), ValueError, "`key` draws the Brownian motion of a noisy run", S),
    ("simulate adaptive string", lambda: simulate(noise=nx.Noise(gradient=0.1), key=KEY, adaptive="yes"), TypeError, "`adaptive` must be True or False", S),
    ("simulate fixed step nominal", lambda: simulate(adaptive=False), ValueError, r"`adaptive=False` \(a fixed step\) is for noisy runs", S),
    ("simulate noise dt0 < 0", lambda: simulate(noise=nx.Noise(gradient=0.1), key=KEY, dt0=-1.0), ValueError, "`dt0` must be > 0", S),
    ("plant exosystem size", lambda: simulate(plant_disturbance=nx.disturbance.constant(2)), ValueError, r"`plant_disturbance\[0\]` has 2 outputs .* action size is 1", S),
    ("plant list length", lambda: simulate(plant_disturbance=[CONSTANT1, CONSTANT1]), ValueError, r"needs one exosystem \(or None\) per agent \(3\), got 2", S),
    ("plant w0 shape", lambda: simulate(plant_disturbance=nx.disturbance.sinusoid(1.0), w0=np.zeros((3, 1))), ValueError, r"`w0` is the state of the plant's exosystems .* \(3, 2\), got \(3, 1\)", S),
    ("plant w0 list", lambda: simulate(plant_disturbance=nx.disturbance.sinusoid(1.0), w0=[np.zeros(2), np.zeros(1), np.zeros(2)]), ValueError, r"`w0\[1\]` must have the size of agent 1's plant exosystem state \(2\)", S),
    ("plant d(t) shape", lambda: simulate(plant_disturbance=lambda t: jnp.zeros(2)), ValueError, r"d\(t\) returns shape \(2,\) but the game's profile shape is \(3,\)", S),
    ("plant d(t) numpy", lambda: simulate(plant_disturbance=lambda t: np.sin(t) * np.ones(3)), TypeError, r"calling d\(t\) on a traced scalar time failed", S),
    ("plant d(t) integer", lambda: simulate(plant_disturbance=lambda t: jnp.zeros(3, jnp.int32)), TypeError, r"d\(t\) returns dtype int32", S),
    ("plant d(t) with w0", lambda: simulate(plant_disturbance=lambda t: jnp.zeros(3), w0=np.zeros((3, 1))), ValueError, r"`plant_disturbance` is a callable d\(t\), which has none", S),
    ("plant type", lambda: simulate(plant_disturbance="tone"), TypeError, "`plant_disturbance` must be None, a `nejax.disturbance.Exosystem`", S),
    ("montecarlo noise linear", lambda: montecarlo(noise=nx.Noise(gradient=0.1), method="linear"), ValueError, "`method='linear'` is for the nominal closed loop", S),
    ("montecarlo noise without key", lambda: montecarlo(W=W3, n=None, key=None, noise=nx.Noise(gradient=0.1)), ValueError, "`key` is required with `noise`", S),
    ("montecarlo burn_in >= t1", lambda: montecarlo(noise=nx.Noise(gradient=0.1), burn_in=2.0), ValueError, "`burn_in` must be < `t1` = 1", S),
    ("montecarlo burn_in without noise", lambda: montecarlo(burn_in=0.5), ValueError, "`burn_in` is for noisy runs", S),
    ("montecarlo dt0 without noise", lambda: montecarlo(dt0=0.1), ValueError, "`dt0` is for noisy runs", S),
    ("montecarlo dt <= 0", lambda: montecarlo(dt=0.0), ValueError, "`dt` must be > 0", S),
    ("montecarlo accuracy 0", lambda: montecarlo(accuracy=0.0), ValueError, "`accuracy` must be > 0", S),
    ("montecarlo accuracy too fine", lambda: montecarlo(accuracy=1e-12), ValueError, r"`accuracy` must lie in \[1e-10, 0.1\], got 1e-12", S),
    ("montecarlo accuracy with dt", lambda: montecarlo(accuracy=1e-6, dt=0.1), ValueError, "with a fixed step `dt` there is none", S),
    ("montecarlo accuracy with noise", lambda: montecarlo(accuracy=1e-6, noise=nx.Noise(gradient=0.1)), ValueError, "`accuracy` is for the nominal ODE path", S),
    ("montecarlo dt nan", lambda: montecarlo(dt=np.nan), ValueError, "`dt`", S),
    ("montecarlo dt linear", lambda: montecarlo(dt=0.1, method="linear"), ValueError, "`method='linear'` is exact and has no step", S),
    ("montecarlo dt with noise", lambda: montecarlo(dt=0.1, noise=nx.Noise(gradient=0.1)), ValueError, "takes its step from `dt0`", S),
    ("montecarlo dt max_steps", lambda: montecarlo(dt=1e-3, max_steps=10), ValueError, r"`dt`=0.001 needs 1000 steps to reach `t1`=1, more than `max_steps`=10", S),
    ("montecarlo dt > t1", lambda: montecarlo(dt=2.0), ValueError, r"`dt`=2 is longer than the horizon `t1`=1: the solve would take a single step", S),
    ("montecarlo params empty", lambda: montecarlo(game=PGAME3, params={"a": np.zeros((0, 3))}, x_star=None), ValueError, "`params` holds no parameter set", S),
    ("montecarlo noise dt0 0", lambda: montecarlo(noise=nx.Noise(gradient=0.1), dt0=0.0), ValueError, "`dt0` must be > 0", S),
    ("montecarlo plant W shape", lambda: montecarlo(plant_disturbance=nx.disturbance.sinusoid(1.0), W=nx.Box(np.zeros((3, 3)), np.ones((3, 3)))), ValueError, r"does not broadcast to the exosystem-state shape \(N, q\) = \(3, 2\)", S),
    ("montecarlo plant d(t) with W", lambda: montecarlo(plant_disturbance=lambda t: jnp.zeros(3)), ValueError, "`W`: a callable `plant_disturbance` d\\(t\\) has no exosystem state", S),
    ("montecarlo plant d(t) without n", lambda: montecarlo(W=None, n=None, plant_disturbance=lambda t: jnp.zeros(3)), ValueError, "`n` is required with `W=None`", S),
    ("stationary_covariance no noise", lambda: nx.stationary_covariance(GAME3, AGENTS1), TypeError, "`noise` is required", S),
    ("stationary_covariance communication", lambda: nx.stationary_covariance(GAME3, AGENTS1, None, nx.Noise(communication=0.1)), ValueError, "communication noise acts on the estimates", S),
    ("frequency_response omegas < 0", lambda: nx.frequency_response(GAME3, AGENTS1, None, [-1.0]), ValueError, "`omegas` must be >= 0", S),
    ("frequency_response omegas empty", lambda: nx.frequency_response(GAME3, AGENTS1, None, []), ValueError, "`omegas` is empty", S),
    ("stationary_covariance unstable", lambda: nx.stationary_covariance(UNSTABLE3, AGENTS1, None, nx.Noise(gradient=0.1), x_star=-X3), ValueError, r"`stationary_covariance`: the closed loop does not converge .* there is no stationary covariance", C),
    ("frequency_response unstable", lambda: nx.frequency_response(UNSTABLE3, AGENTS1, None, [0.0, 1.0], x_star=-X3), ValueError, r"`frequency_response`: the closed loop does not converge .* there is no steady-state response", C),
    ("transient_mean_square t < 0", _transient_before_the_start, ValueError, "`ts` must be >= 0, got -1: the times count from the deterministic start", C),
    ("exact_loss graph disconnected", lambda: nx.exact_loss(GAME3, AGENTS1, disconnected()), ValueError, "`graph` is disconnected", S),
    ("QuadraticLoss expectation W shape", lambda: nx.exact_loss(GAME3, AGENTS1, x0=X3).expectation(nx.Box(np.zeros(2), np.ones(2))), ValueError, r"`W`: its `low` of shape \(2,\) does not broadcast to the exosystem-state shape \(N, q\) = \(3, 1\)", C),
    # time-varying networks and communication
    ("GraphSchedule unsorted", lambda: nx.GraphSchedule([RING3, RING3, RING3], [2.0, 1.0]), ValueError, r"`times` must be strictly increasing \(no overlapping or unsorted", S),
    ("GraphSchedule overlapping", lambda: nx.GraphSchedule([RING3, RING3, RING3], [1.0, 1.0]), ValueError, "strictly increasing", S),
    ("GraphSchedule times count", lambda: nx.GraphSchedule([RING3, RING3], [1.0, 2.0]), ValueError, "2 graphs need 1 switching times, got 2", S),
    ("GraphSchedule sizes", lambda: nx.GraphSchedule([RING3, nx.Graph.ring(4)], [1.0]), ValueError, "the graphs must be single graphs on the same nodes", S),
    ("GraphSchedule disconnected union", lambda: nx.GraphSchedule([disconnected(), disconnected()], [1.0]), ValueError, "the union of the graphs is disconnected", S),
    ("GraphSchedule period <= 0", lambda: nx.GraphSchedule([RING3, RING3], [1.0], period=-1.0), ValueError, "`period` must be > 0", S),
    ("GraphSchedule times outside period", lambda: nx.GraphSchedule([RING3, RING3], [3.0], period=2.0), ValueError, r"must lie in \(0, period\)", S),
    ("GraphSchedule nodes vs game", lambda: simulate(graph=nx.GraphSchedule([nx.Graph.ring(4), nx.Graph.ring(4)], [0.5])), ValueError, "4", S),
    ("LinkFailures fail_rate < 0", lambda: nx.LinkFailures(RING3, fail_rate=-1.0, recover_rate=1.0), ValueError, "`fail_rate`", S),
    ("LinkFailures recover_rate 0", lambda: nx.LinkFailures(RING3, fail_rate=1.0, recover_rate=0.0), ValueError, "`recover_rate`", S),
    ("LinkFailures disconnected", lambda: nx.LinkFailures(disconnected(), fail_rate=1.0, recover_rate=1.0), ValueError, "the base `graph` is disconnected", S),
    ("LinkFailures without key", lambda: simulate(graph=nx.LinkFailures(RING3, fail_rate=1.0, recover_rate=1.0)), ValueError, "`key` is required with `LinkFailures`", S),
    ("certify schedule", lambda: nx.certify(GAME3, AGENTS1, nx.GraphSchedule([RING3, RING3], [1.0])), ValueError, "not covered", S),
    ("montecarlo dt with schedule", lambda: montecarlo(graphs=nx.GraphSchedule([RING3, RING3], [0.5]), dt=0.01), ValueError, "would step across the switches", S),
    ("worst_case failures", lambda: nx.worst_case(GAME3, AGENTS1, BOX3, graphs=nx.LinkFailures(RING3, fail_rate=1.0, recover_rate=1.0), t1=1.0), ValueError, "`LinkFailures` makes it random", S),
    ("tune exact with schedule", lambda: tune(graphs=nx.GraphSchedule([RING3, RING3], [0.5]), method="exact"), ValueError, "`tune\\(method='exact'\\)` needs one fixed graph", S),
    ("tune failures", lambda: tune(graphs=nx.LinkFailures(RING3, fail_rate=1.0, recover_rate=1.0)), ValueError, "LinkFailures", S),
    ("Sampled period 0", lambda: nx.Sampled(0.0), ValueError, "Sampled: `period` must be > 0", S),
    ("Sampled offset", lambda: nx.Sampled(0.1, offset=0.2), ValueError, r"`offset` must lie in \[0, period\)", S),
    ("EventTriggered no min_interval", lambda: nx.EventTriggered(0.1), ValueError, "needs a `min_interval` > 0", S),
    ("EventTriggered threshold < 0", lambda: nx.EventTriggered(-0.1, min_interval=0.1), ValueError, "`threshold` must be >= 0", S),
    ("EventTriggered min_interval 0", lambda: nx.EventTriggered(0.1, min_interval=0.0), ValueError, "`min_interval` must be > 0", S),
    ("simulate communication type", lambda: simulate(graph=RING3, communication=0.1), TypeError, "`communication` must be None, a `nejax.Sampled`", S),
    ("simulate communication per agent", lambda: simulate(graph=RING3, communication=nx.Sampled([0.1, 0.2])), ValueError, "has 2 entries for 3 agents", S),
    ("simulate communication full information", lambda: simulate(communication=nx.Sampled(0.1)), ValueError, "needs partial information", S),
    ("simulate communication noise", lambda: simulate(graph=RING3, communication=nx.Sampled(0.1), noise=nx.Noise(gradient=0.1), key=KEY), ValueError, "a held sample of white noise", S),
    ("simulate communication too many", lambda: simulate(graph=RING3, t1=1e6, communication=nx.Sampled(0.01)), ValueError, "messages per agent", S),
    ("montecarlo communication batched", lambda: montecarlo(graphs=RING3, communication=nx.Sampled(0.1), method="batched"), ValueError, "`method` must be 'auto' or 'vmap'", S),
    # scenarios
    ("scenario name", lambda: nx.scenarios.get("osnr"), ValueError, "Unknown scenario 'osnr'", S),
    ("scenario sensor order", lambda: nx.scenarios.sensor_network(order=3), ValueError, "`order` must be 1", S),
    ("scenario osnr channels", lambda: nx.scenarios.osnr(num_channels=1), ValueError, "`num_channels` must be an integer >= 2", S),
    ("scenario osnr x0", lambda: nx.scenarios.osnr(x0=1.0), ValueError, "`x0` must lie inside the cost's domain", S),
    # figures
    ("plot_osnr rest_point shape", lambda: nx.plot_osnr({"gradient_play": RUN3}, np.ones(3), np.zeros((3, 3)), rest_point=np.ones(4)), ValueError, r"`rest_point` must hold one power per channel \(3\), got shape \(4,\)", S),
    ("plot_ne_errors no panels", lambda: _plot.plot_ne_errors([]), ValueError, "`panels` is empty", S),
    ("plot_ne_errors threshold 0", lambda: _plot.plot_ne_errors([_plot.ErrorPanel("a", {"gradient_play": RUN3})], threshold=0.0), ValueError, r"`threshold` must be > 0 \(it is drawn on a log axis\), got 0.0", S),
]


@pytest.mark.parametrize(
    "call, error, match, structural", [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input_is_named_before_any_work(call, error, match, structural):
    with COMPILES as compiled:
        with pytest.raises(error, match=match):
            call()
    if structural:
        assert compiled.count == 0, f"{compiled.count} compilation(s) before the error"


def test_the_table_is_large():
    assert len(CASES) >= 80


def test_a_traced_time_span_is_checked_inside_jit():
    def run(t1):
        return nx.simulate(GAME3, AGENTS1, t1=t1, x_star=X3, num_saves=3).ne_error

    assert np.isfinite(np.asarray(jax.jit(run)(1.0))).all()
    with pytest.raises(Exception, match="`t1` > `t0`"):
        jax.block_until_ready(jax.jit(run)(-1.0))


def test_nash_equilibrium_inside_jit_raises_on_no_root():
    game = nx.Game([_no_root])
    with pytest.raises(Exception, match="no root of F with"):
        jax.block_until_ready(
            eqx.filter_jit(lambda x0: nx.nash_equilibrium(game, x0, max_steps=20))(
                jnp.ones(1)
            )
        )


# The command line: argparse conventions, checked before JAX is imported.

CLI_CASES = [
    (["montecarlo", "sensor_velocity_partial", "--n", "10", "--ou", "x"], "montecarlo", "unrecognized arguments: --n 10 --ou x"),
    (["montecarlo", "sensor_velocity_partial", "-n", "-5"], "montecarlo", "argument -n: must be an integer >= 1, got -5"),
    (["montecarlo", "sensor_velocity_partial", "-n", "2.7"], "montecarlo", "argument -n: '2.7' is not an integer"),
    (["montecarlo", "sensor_velocity_partial", "--t1", "0"], "montecarlo", "argument --t1: must be > 0, got 0"),
    (["montecarlo", "sensor_velocity_partial", "--t1", "-1"], "montecarlo", "argument --t1: must be > 0"),
    (["montecarlo", "sensor_velocity_partial", "--t1", "inf"], "montecarlo", "'inf' is not a finite number"),
    (["montecarlo", "sensor_velocity_partial", "--num-saves", "0"], "montecarlo", "argument --num-saves: must be an integer >= 2"),
    (["montecarlo", "sensor_velocity_partial", "--spread", "-1"], "montecarlo", "argument --spread: must be >= 0"),
    (["montecarlo", "no_such_scenario"], "montecarlo", "invalid choice: 'no_such_scenario'"),
    (["montecarlo", "osnr_full", "--method", "rk4"], "montecarlo", "argument --method: invalid choice"),
    (["montecarlo", "osnr_full", "--dt", "0"], "montecarlo", "argument --dt: must be > 0, got 0"),
    (["montecarlo", "osnr_full", "--accuracy", "1.0"], "montecarlo", "argument --accuracy: must lie in [1e-10, 0.1], got 1.0"),
    (["montecarlo", "osnr_full", "--accuracy", "0"], "montecarlo", "argument --accuracy: must lie in [1e-10, 0.1], got 0"),
    (["tune", "no_such_scenario"], "tune", "invalid choice: 'no_such_scenario'"),
    (["tune", "osnr_full", "--batch-size", "0"], "tune", "argument --batch-size: must be an integer >= 1, got 0"),
    (["tune", "osnr_full", "--lr", "-1"], "tune", "argument --lr: must be > 0"),
    (["tune", "osnr_full", "--steps", "-3"], "tune", "argument --steps: must be an integer >= 1"),
    (["tune", "osnr_full", "--steps", "0"], "tune", "argument --steps: must be an integer >= 1, got 0"),
    (["tune", "osnr_full", "--validation-size", "x"], "tune", "'x' is not an integer"),
    (["reproduce", "--only", "osnr"], "reproduce", "argument --only: invalid choice: 'osnr'"),
    (["quickstart", "--t1", "nan"], "quickstart", "'nan' is not a finite number"),
]


@pytest.mark.parametrize("argv, command, match", CLI_CASES, ids=[" ".join(a) for a, _, _ in CLI_CASES])
def test_cli_errors(argv, command, match, capsys):
    with COMPILES as compiled:
        with pytest.raises(SystemExit) as exit:
            _cli.main(argv)
    assert exit.value.code == 2
    err = capsys.readouterr().err
    assert f"nejax {command}: error: " in err and match in err, err
    assert "Traceback" not in err
    assert compiled.count == 0


@pytest.mark.parametrize("name", ["out", "checkpoint"])
def test_cli_output_folders_are_checked_before_the_run(name, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    argv = ["montecarlo", "sensor_velocity_full", f"--{name}", str(blocker / "sub")]
    with pytest.raises(SystemExit) as exit:
        _cli.main(argv)
    assert exit.value.code == 2
    assert f"argument --{name}: " in capsys.readouterr().err


def test_cli_accuracy_range_is_the_library_one():
    from nejax._ensembles import montecarlo as _montecarlo

    low, high = _cli.ACCURACY_RANGE
    for value in (low, high):
        assert _cli.accuracy_target(repr(value)) == value
        assert _montecarlo._accuracy(value, None, None, None) == value
    for value in (0.99 * low, 1.01 * high):
        with pytest.raises(ValueError, match="`accuracy` must lie in"):
            _montecarlo._accuracy(value, None, None, None)
        with pytest.raises(Exception, match="must lie in"):
            _cli.accuracy_target(repr(value))


def test_cli_checks_arguments_before_importing_jax():
    script = (
        "import sys\n"
        "from nejax._cli.cli import main\n"
        "try:\n"
        "    main(['montecarlo', 'osnr_full', '-n', '-5'])\n"
        "except SystemExit as e:\n"
        "    print(e.code, 'jax' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.stdout.split() == ["2", "False"], out.stderr


def test_tune_checks_arguments_before_compiling():
    # The case: `tune(t1=-1)` used to run for 87 s and return a result.
    with COMPILES as compiled:
        with pytest.raises(ValueError, match="`t1` must be > 0"):
            tune(t1=-1.0, optimizer=optax.sgd(1.0))
    assert compiled.count == 0


def test_batch_marks_failed_elements_and_keeps_the_rest():
    # F(x) = x - x^3 / 4, defined for x > -2.5: x' = -F(x) blows up in finite time from
    # |x(0)| > 2, and u = x^-2 solves u' = 2u - 1/2 in closed form.
    def cost(x):
        j = 0.5 * x[0] ** 2 - x[0] ** 4 / 16
        return jnp.where(x[0] > -2.5, j, jnp.nan)

    game = nx.Game([cost])
    agents = nx.Agents(
        order=1, disturbance=nx.disturbance.sinusoid(1.0), internal_model=False
    )
    x0 = jnp.array([0.5, -2.4, 3.0, 0.5])
    w0 = jnp.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.3, 0.0]])
    t1 = jnp.array([2.0, 2.0, 2.0, 1e4])

    def run(x0, w0, t1):
        return nx.simulate(
            game,
            agents,
            t1=t1,
            x0=x0[None],
            w0=w0[None],
            x_star=jnp.zeros(1),
            num_saves=21,
            max_steps=300,
            throw=False,
        )

    sol = jax.vmap(run)(x0, w0, t1)
    assert list(sol.status) == [
        "successful",
        "left_domain",
        "diverged",
        "max_steps_reached",
    ]
    assert list(np.asarray(sol.succeeded)) == [True, False, False, False]
    assert np.asarray(sol.outcome).tolist() == [0, 2, 3, 1]
    # The good element is intact and exact.
    ts = np.asarray(sol.ts[0])
    exact = 1.0 / np.sqrt(0.25 + 3.75 * np.exp(2.0 * ts))
    np.testing.assert_allclose(np.asarray(sol.actions[0, :, 0]), exact, rtol=1e-6)
    # The stopped elements: finite up to the stop (t ~ 0.08 and t ~ 0.29), inf after.
    for k in (1, 2):
        err = np.asarray(sol.ne_error[k])
        assert np.isfinite(err[0]) and np.all(np.isinf(err[-5:]))
