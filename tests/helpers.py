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
        return x[i] @ x[i] + x[i] @ r[i] + jnp.sum((x[i][None, :] - x) ** 2)

    return cost


def quadratic_game(Q, r, action_sizes=None):
    """The quadratic game with pseudo-gradient $F(x) = Q x + r$ (flat profile), as a
    sequence of costs; `Q`'s diagonal blocks must be symmetric. Its NE is
    $-Q^{-1} r$."""
    import nejax as nx

    Q, r = jnp.asarray(Q), jnp.asarray(r)
    sizes = (1,) * Q.shape[0] if action_sizes is None else tuple(action_sizes)
    offsets = np.cumsum((0,) + sizes[:-1])

    def make(o, s):
        def cost(x):
            xi = x[o : o + s]
            return xi @ (Q[o : o + s] @ x) - 0.5 * xi @ Q[o : o + s, o : o + s] @ xi + r[o : o + s] @ xi

        return cost

    return nx.Game([make(int(o), s) for o, s in zip(offsets, sizes)], action_sizes=sizes)


class CompileCounter:
    """Counts XLA compilations (`jax.monitoring`'s backend-compile events) while
    active: `with COMPILES as c: ...; c.count`."""

    def __init__(self):
        self.count = 0
        self._active = False
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        if self._active and event == "/jax/core/compile/backend_compile_duration":
            self.count += 1

    def __enter__(self):
        self.count, self._active = 0, True
        return self

    def __exit__(self, *exc):
        self._active = False
        return False


COMPILES = CompileCounter()
