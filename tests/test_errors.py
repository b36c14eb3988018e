"""Bad input gets an error naming the argument and the fix, before any long computation;
a failing element of a batch is marked in its status and the rest is returned."""

from helpers import quadratic_game
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nejax as nx


def game3():
    return quadratic_game(2.0 * np.eye(3) + 0.5, np.ones(3))


CONSTANT1 = nx.disturbance.constant(1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x0=np.zeros(2)), r"`x0` must have shape \(3,\)"),
        (dict(w0=np.zeros((3, 2))), r"`w0` must have shape \(3, 1\)"),
        (
            dict(w0=[np.zeros(1), np.zeros(2), np.zeros(1)]),
            r"`w0\[1\]` must have the size",
        ),
        (dict(x0=np.array([0.0, np.nan, 0.0])), r"`x0` holds NaN or inf"),
        (dict(w0=np.full((3, 1), np.inf)), r"`w0` holds NaN or inf"),
        (dict(xi0=np.full((3, 1), np.nan)), r"`xi0` holds NaN or inf"),
        (dict(ts=np.zeros((2, 2))), r"`ts` must be a 1-d array"),
        (dict(x_star=np.zeros(4)), r"`x_star` must have the game's profile shape"),
        (dict(estimates0=np.zeros((3, 3))), r"`estimates0` is for partial information"),
    ],
)
def test_initial_conditions_and_shapes(kwargs, match):
    agents = nx.Agents(order=1, disturbance=CONSTANT1)
    with pytest.raises(ValueError, match=match):
        nx.simulate(game3(), agents, t1=1.0, **kwargs)


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: nx.Agents(disturbance=CONSTANT1, K=np.ones((2, 1))),
            r"`K` must have shape \(q_i, n_i\) = \(1, 1\)",
        ),
        (
            lambda: nx.Agents(disturbance=CONSTANT1, K=np.zeros((1, 1))),
            r"`K` does not make S - K D Hurwitz",
        ),
        (
            lambda: nx.Agents(disturbance=CONSTANT1, observer_poles=[-1.0, -2.0]),
            r"`poles` must hold q = 1 values",
        ),
        (
            lambda: nx.Agents(disturbance=CONSTANT1, observer_poles=[0.5]),
            r"`poles` must lie in the open left half-plane",
        ),
        (lambda: nx.Agents(order=2, b=-1.0), r"`b` must have c_1 > 0"),
        (lambda: nx.Agents(order=2, b=0.0), r"`b` must have c_1 > 0"),
        (lambda: nx.Agents(order=3, coefficients=[-1.0, 1.0]), r"is not Hurwitz"),
        (
            lambda: nx.Agents(order=3, coefficients=[1.0]),
            r"needs 2 finite prediction coefficients",
        ),
        (lambda: nx.Agents(order=[1, 2], b=[1.0, 1.0, 1.0]), r"one entry per agent"),
        (
            lambda: nx.Agents(order=1, b=1.0),
            r"`b` is the prediction gain of order-2 agents",
        ),
        (
            lambda: nx.disturbance.Exosystem(np.zeros((2, 2)), [[1.0, 0.0]]),
            r"\(S, D\) is not observable",
        ),
        (
            lambda: nx.disturbance.Exosystem(np.eye(2), np.eye(2)),
            r"must be marginally stable",
        ),
        (
            lambda: nx.disturbance.Exosystem(np.zeros((2, 2)), np.eye(3)),
            r"`D` must have shape",
        ),
    ],
)
def test_agent_and_exosystem_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_agents_of_the_wrong_size_for_the_game():
    with pytest.raises(
        ValueError, match="`agents` describes 2 agents but the game has 3"
    ):
        nx.simulate(game3(), nx.Agents(order=[1, 2]), t1=1.0)
    with pytest.raises(
        ValueError, match="disturbance has 2 outputs but its action size is 1"
    ):
        nx.simulate(game3(), nx.Agents(disturbance=nx.disturbance.constant(2)), t1=1.0)


@pytest.mark.parametrize(
    "adjacency, match",
    [
        (np.array([[0.0, 1, 0], [0, 0, 1], [0, 1, 0]]), "not symmetric"),
        (np.array([[0.0, -1, 1], [-1, 0, 1], [1, 1, 0]]), "negative weights"),
        (np.array([[1.0, 1, 1], [1, 0, 1], [1, 1, 0]]), "self-loops"),
        (np.ones((3, 2)), r"square \(N, N\)"),
        (np.array([[0.0, np.nan, 1], [np.nan, 0, 1], [1, 1, 0]]), "NaN or inf"),
    ],
)
def test_bad_adjacency(adjacency, match):
    with pytest.raises(ValueError, match=match):
        nx.Graph(adjacency)


def test_graph_of_the_wrong_size_or_disconnected():
    agents = nx.Agents(order=1)
    with pytest.raises(
        ValueError, match="`graph` has 4 nodes but the game has 3 agents"
    ):
        nx.simulate(game3(), agents, t1=1.0, graph=nx.Graph.ring(4))
    disconnected = nx.Graph(np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="`graph` is disconnected"):
        nx.simulate(game3(), agents, t1=1.0, graph=disconnected)
    with pytest.raises(ValueError, match="`graph` is disconnected"):
        nx.certify(game3(), agents, disconnected)


def test_bad_costs():
    with pytest.raises(ValueError, match="must return a scalar"):
        nx.Game(lambda i, x: x[i], num_agents=2, dim=2)
    with pytest.raises(ValueError, match="`costs` could not be evaluated"):
        nx.Game([lambda x: x @ np.ones(3)], action_sizes=[2])

    def log_barrier(i, x):
        return jnp.sum(x[i] ** 2) - jnp.log(1.0 - jnp.sum(x))

    game = nx.Game(log_barrier, num_agents=2, dim=1)
    with pytest.raises(
        ValueError, match="`x0`: the costs or their gradients are not finite"
    ):
        nx.simulate(
            game, nx.Agents(), t1=1.0, x0=np.full((2, 1), 0.6), x_star=np.zeros((2, 1))
        )


def test_nash_equilibrium_not_converging_reports_the_residual():
    game = nx.Game([lambda x: x[0] ** 3 / 3 + x[0]])  # F(x) = x^2 + 1 has no root
    with pytest.raises(
        nx.NashEquilibriumError, match=r"residual \|\|F\(x\)\|\| = [0-9.e+]+ > tol"
    ):
        game.nash_equilibrium(np.ones(1), max_steps=20)
    with pytest.raises(nx.NashEquilibriumError, match="did not converge"):
        nx.simulate(game, nx.Agents(), t1=1.0)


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
