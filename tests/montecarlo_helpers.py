"""Small Monte-Carlo problems shared by test_montecarlo.py and test_sharding.py (also
imported by their subprocesses)."""

import jax
import jax.numpy as jnp

import nejax as nx


def _cost(i, x):
    # Two scalar agents, a quadratic cost defined for x_i < 2 (NaN outside marks it).
    value = 0.5 * x[i, 0] ** 2 + 0.1 * x[i, 0] * jnp.sum(x) - x[i, 0]
    return jnp.where(x[i, 0] < 2.0, value, jnp.nan)


TINY_GAME = nx.Game(_cost, num_agents=2, dim=1)
TINY_AGENTS = nx.Agents(order=1, disturbance=nx.disturbance.constant(1))
TINY_X_STAR = jnp.full((2, 1), 1 / 1.3)  # x_i + 0.1 (x_i + sum_j x_j) - 1 = 0


def tiny_run(n=8, **kw):
    """A small, fast Monte-Carlo run: 2 agents, full information, w(0) in a box."""
    W = kw.pop("W", nx.Box(-1.0, 1.0))
    options = dict(
        t1=10.0,
        key=jax.random.PRNGKey(0),
        num_saves=11,
        method="linear",
        progress=False,
        x_star=TINY_X_STAR,
    )
    options.update(kw)
    return nx.montecarlo(TINY_GAME, TINY_AGENTS, W, n, **options)
