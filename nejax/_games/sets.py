"""Sets of initial exosystem states $w(0)$ and families of graphs for Monte-Carlo runs."""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array, ArrayLike, RealScalarLike
from .._core.program import program
from .._core.validate import finite_array, is_traced, real


def live_entries(sizes, q: int) -> np.ndarray:
    """`(N, q)` boolean: entry `(i, j)` exists when `j < sizes[i]` (the exosystem-state
    entries that are not padding)."""
    return np.arange(q)[None, :] < np.asarray(sizes, dtype=int).reshape(-1, 1)


def check_shape(W, shape: tuple[int, ...], name: str = "W") -> None:
    """A `ValueError` unless the bounds of `W` (a `Box` or a `Ball`) broadcast to the
    exosystem-state shape `shape`."""
    bounds = (("low", W.low), ("high", W.high)) if isinstance(W, Box) else (
        ("center", W.center),
    )
    shape = tuple(shape)
    for field, bound in bounds:
        try:
            ok = np.broadcast_shapes(np.shape(bound), shape) == shape
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(
                f"`{name}`: its `{field}` of shape {np.shape(bound)} does not broadcast "
                f"to the exosystem-state shape (N, q) = {shape}; give one bound per "
                "entry of w(0), or a scalar."
            )


class Box(eqx.Module):
    """The box $\\{w : \\mathrm{low} \\le w \\le \\mathrm{high}\\}$ of initial exosystem
    states, sampled uniformly.

    **Arguments:**

    - `low`, `high`: bounds broadcastable to the exosystem-state shape `(N, q)`
      (`q` the largest exosystem size; padded entries are ignored by the dynamics).
    """

    low: Array
    high: Array

    def __init__(self, low: ArrayLike, high: ArrayLike):
        dtype = jnp.result_type(float)
        if is_traced((low, high)):
            self.low, self.high = jnp.asarray(low, dtype), jnp.asarray(high, dtype)
            return
        lo = finite_array("Box: `low`", low)
        hi = finite_array("Box: `high`", high)
        try:
            np.broadcast_shapes(lo.shape, hi.shape)
        except ValueError:
            raise ValueError(
                f"`Box` bounds `low` and `high` must broadcast together, got shapes "
                f"{lo.shape} and {hi.shape}."
            ) from None
        if np.any(lo > hi):
            raise ValueError(
                "`Box` needs `low <= high` in every entry; swap the bounds where "
                "`low > high`."
            )
        self.low = jnp.asarray(lo, dtype)
        self.high = jnp.asarray(hi, dtype)

    def sample(
        self, key: Array, num: int, shape: tuple[int, ...], live: Optional[Array] = None
    ) -> Array:
        """`num` uniform samples of shape `shape`. The entries are independent, so
        `live` (the mask of entries that exist, see `Ball.sample`) changes nothing
        and is accepted for a common interface."""
        del live
        low = jnp.broadcast_to(self.low, shape)
        high = jnp.broadcast_to(self.high, shape)
        u = jax.random.uniform(key, (num,) + shape, low.dtype)
        return low[None] + (high - low)[None] * u

    def mean(self, shape: tuple[int, ...]) -> Array:
        """$\\mathbb{E}[w] = (\\mathrm{low} + \\mathrm{high}) / 2$, of shape `shape`."""
        return jnp.broadcast_to((self.low + self.high) / 2, shape)

    def second_moment(
        self, shape: tuple[int, ...], live: Optional[Array] = None
    ) -> Array:
        """$\\mathbb{E}[w w^\\top]$ under the uniform distribution, of shape
        `shape + shape`: $\\mathbb{E}[w]\\mathbb{E}[w]^\\top$ plus the diagonal
        variances $(\\mathrm{high} - \\mathrm{low})^2 / 12$ (independent entries, so
        `live` changes nothing on the live ones)."""
        del live
        mean = self.mean(shape).reshape(-1)
        var = jnp.broadcast_to((self.high - self.low) ** 2 / 12.0, shape).reshape(-1)
        return (jnp.outer(mean, mean) + jnp.diag(var)).reshape(shape + shape)


class Ball(eqx.Module):
    """The Euclidean ball $\\{w : \\|w - \\mathrm{center}\\| \\le \\mathrm{radius}\\}$ of
    initial exosystem states, sampled uniformly.

    The norm runs over the *live* entries of $w$, those that exist: when agents'
    exosystems differ in size, the `(N, q)` state pads the smaller ones, and the
    padded entries (which affect nothing) stay at the centre's values, so the whole
    radius goes to the live ones. `nejax.montecarlo`, `nejax.tune`, `nejax.worst_case`
    and the exact mean `QuadraticLoss.expectation` (of `nejax.exact_loss`) pass that
    mask (`live`) to `sample` and `second_moment`; called without it, those two treat
    all `N q` entries as live.

    **Arguments:**

    - `center`: broadcastable to the exosystem-state shape `(N, q)`.
    - `radius`: a non-negative scalar.
    """

    center: Array
    radius: Array

    def __init__(self, center: ArrayLike, radius: RealScalarLike):
        dtype = jnp.result_type(float)
        if is_traced((center, radius)):
            self.center, self.radius = jnp.asarray(center, dtype), jnp.asarray(radius, dtype)
            return
        center = finite_array("Ball: `center`", center)
        radius = real("Ball: `radius`", radius, minimum=0.0)
        self.center = jnp.asarray(center, dtype)
        self.radius = jnp.asarray(radius, dtype)

    def sample(
        self, key: Array, num: int, shape: tuple[int, ...], live: Optional[Array] = None
    ) -> Array:
        """`num` uniform samples of shape `shape`.

        `live`, a boolean mask of shape `shape`, names the entries that exist (agents
        with smaller exosystems pad theirs): the draw is then uniform on the ball in
        those $d$ = `sum(live)` coordinates, and the padded entries are the centre's.
        Without it every entry is live.
        """
        center = jnp.broadcast_to(self.center, shape)
        mask = jnp.ones(shape, bool) if live is None else jnp.asarray(live, bool)
        k_dir, k_rad = jax.random.split(key)
        axes = tuple(range(1, len(shape) + 1))
        direction = jnp.where(
            mask, jax.random.normal(k_dir, (num,) + shape, center.dtype), 0.0
        )
        norm = jnp.sqrt(jnp.sum(direction**2, axis=axes, keepdims=True))
        direction = direction / jnp.where(norm > 0, norm, 1.0)
        size = jnp.maximum(jnp.sum(mask), 1).astype(center.dtype)
        rho = self.radius * jax.random.uniform(k_rad, (num,), center.dtype) ** (1.0 / size)
        return center[None] + rho.reshape((num,) + (1,) * len(shape)) * direction

    def mean(self, shape: tuple[int, ...]) -> Array:
        """$\\mathbb{E}[w] = \\mathrm{center}$, of shape `shape`."""
        return jnp.broadcast_to(self.center, shape)

    def second_moment(
        self, shape: tuple[int, ...], live: Optional[Array] = None
    ) -> Array:
        """$\\mathbb{E}[w w^\\top]$ under the uniform distribution on the ball in the
        $d$ live coordinates (as `sample` draws; all `prod(shape)` entries without
        `live`), of shape `shape + shape`: $c c^\\top + \\frac{r^2}{d + 2} I$ on the
        live entries (the padded ones are the centre's, with no variance)."""
        center = self.mean(shape).reshape(-1)
        if live is None:
            mask = jnp.ones(center.shape, center.dtype)
        else:
            mask = jnp.asarray(live, bool).reshape(-1).astype(center.dtype)
        d = jnp.maximum(jnp.sum(mask), 1.0)
        return (
            jnp.outer(center, center) + self.radius**2 / (d + 2) * jnp.diag(mask)
        ).reshape(shape + shape)


class RandomGraphs(eqx.Module):
    """A seeded family of random connected graphs, one drawn per trajectory with
    `Graph.random(N, key=fold_in(key, i), edge_probability=...)`."""

    edge_probability: float = eqx.field(static=True, default=0.3)

    def __check_init__(self):
        p = real("RandomGraphs: `edge_probability`", self.edge_probability, minimum=0.0)
        if p > 1.0:
            raise ValueError(
                f"RandomGraphs: `edge_probability` must lie in [0, 1], got {p:g}."
            )


SAMPLE_BLOCK = 256
"""Samples drawn per call of the compiled sampler: any number of samples reuses it."""


MAX_SALTS = 4
"""The most salts `sample_w` folds into its key (one compiled sampler for all)."""


def _one_sample(W, key, salt, i, shape, live):
    # `salt`: MAX_SALTS integers and how many of them to fold, so that every number
    # of salts runs the same program.
    values, count = salt
    for k in range(MAX_SALTS):
        key = jnp.where(k < count, jax.random.fold_in(key, values[k]), key)
    return W.sample(jax.random.fold_in(key, i), 1, shape, live)[0]


def _salt(salt, xp):
    salts = [] if salt is None else [int(s) for s in np.ravel(salt)]
    if len(salts) > MAX_SALTS:
        raise ValueError(f"`salt` holds at most {MAX_SALTS} integers, got {len(salts)}.")
    padded = xp.asarray(salts + [0] * (MAX_SALTS - len(salts)), dtype=np.int32)
    return padded, xp.asarray(len(salts), dtype=np.int32)


@program("nejax.sample_w")
def _sample_block(W, key, salt, start, live, *, shape: tuple[int, ...]) -> Array:
    index = start + jnp.arange(SAMPLE_BLOCK)
    return jax.vmap(lambda i: _one_sample(W, key, salt, i, shape, live))(index)


def sample_w(
    W, key, num: int, shape: tuple[int, ...], live=None, *, salt=None
) -> np.ndarray:
    """`num` samples of `W` (a `Box` or a `Ball`) of shape `shape`, uniform over the
    `live` entries (all when `None`): sample `i` is `W.sample(fold_in(key, i), 1,
    shape, live)[0]` (with `key` first folded with each integer of `salt`, in order,
    when given: `salt=(0, s)` is `fold_in(fold_in(key, 0), s)`), so it depends on
    `key` and `i` only (not on `num`, nor on how the samples are split), and one
    compiled sampler serves every `num` and every salt of the same length."""
    if is_traced((W, key, live)):
        salt = _salt(salt, jnp)
        return jax.vmap(lambda i: _one_sample(W, key, salt, i, shape, live))(
            jnp.arange(num)
        )
    if jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)  # the raw data: the same draws
    key = np.asarray(key)
    live = None if live is None else np.asarray(live, bool)
    salt = _salt(salt, np)
    blocks = [
        np.asarray(_sample_block(W, key, salt, np.int32(start), live, shape=tuple(shape)))
        for start in range(0, num, SAMPLE_BLOCK)
    ]
    if not blocks:
        return np.zeros((0,) + tuple(shape))
    return np.concatenate(blocks)[:num]
