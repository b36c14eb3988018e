"""Shared test helpers."""

import jax
import jax.numpy as jnp
import numpy as np


def tree_allclose(a, b, *, rtol=1e-10, atol=1e-10) -> bool:
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        return False
    return all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
        for x, y in zip(la, lb)
    )


def sensor_cost():
    """The paper's sensor-network cost, vectorised."""
    r = jnp.array([[2.0, -2.0], [-2.0, -2.0], [-4.0, 2.0], [2.0, -4.0], [3.0, 3.0]])

    def cost(i, x):
        return x[i] @ x[i] + x[i] @ r[i] + jnp.sum((x[i] - x) ** 2)

    return cost
