"""Games: the agents' costs, pseudo-gradients and Nash equilibria."""

from collections.abc import Callable, Sequence
from typing import Optional, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._custom_types import (
    Array,
    ArrayLike,
    FlatProfile,
    PaddedActions,
    Profile,
    Stacked,
)


class NashEquilibriumError(RuntimeError):
    """Raised when the Nash-equilibrium root finder does not converge."""


def _is_traced(x) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


class Game(eqx.Module):
    """A game of `N` agents, agent `i` minimising its cost $J_i(x_i, x_{-i})$.

    Costs come in one of two forms:

    - one vectorised callable `cost(i, x) -> scalar`, with `x` of shape `(N, dim)`
      (every agent's action) and `i` a traced integer; all agents then have action
      size `dim`, and tracing costs the same for `N = 5` or `N = 1000`;
    - a sequence of callables `[J_1, ..., J_N]`, each `J_i(x) -> scalar` on the
      stacked profile `x` of shape `(n,)`, `n = sum(action_sizes)`, for agents of
      different action sizes.

    **Arguments:**

    - `costs`: the vectorised cost or the sequence of per-agent costs.
    - `num_agents`: `N`, required with a vectorised cost.
    - `dim`: the common action size, with a vectorised cost (default 1).
    - `action_sizes`: the sizes $n_i$, with a sequence of costs (default all 1).

    Action profiles have shape `(N, dim)` for a vectorised cost and `(n,)` otherwise.
    """

    costs: Union[Callable, tuple[Callable, ...]] = eqx.field(static=True)
    num_agents: int = eqx.field(static=True)
    action_sizes: tuple[int, ...] = eqx.field(static=True)
    vectorised: bool = eqx.field(static=True)

    def __init__(
        self,
        costs: Union[Callable, Sequence[Callable]],
        num_agents: Optional[int] = None,
        dim: Optional[int] = None,
        *,
        action_sizes: Optional[Sequence[int]] = None,
    ):
        if callable(costs):
            if num_agents is None:
                raise ValueError(
                    "`num_agents` is required with a vectorised `cost(i, x)`; "
                    "pass `Game(cost, num_agents=N, dim=d)`."
                )
            if action_sizes is not None:
                raise ValueError(
                    "`action_sizes` goes with a sequence of per-agent costs; with a "
                    "vectorised cost every agent has action size `dim`."
                )
            dim = 1 if dim is None else int(dim)
            if int(num_agents) < 1 or dim < 1:
                raise ValueError(
                    f"`num_agents` and `dim` must be positive, got {num_agents} and {dim}."
                )
            self.costs = costs
            self.num_agents = int(num_agents)
            self.action_sizes = (dim,) * self.num_agents
            self.vectorised = True
        else:
            costs = tuple(costs)
            if len(costs) == 0 or not all(callable(c) for c in costs):
                raise ValueError(
                    "`costs` must be a callable `cost(i, x)` or a non-empty sequence of "
                    "callables `J_i(x)`."
                )
            if num_agents is not None and int(num_agents) != len(costs):
                raise ValueError(
                    f"`num_agents`={num_agents} but {len(costs)} costs were given."
                )
            if dim is not None:
                raise ValueError(
                    "`dim` goes with a vectorised cost; with a sequence of costs pass "
                    "`action_sizes=[n_1, ..., n_N]`."
                )
            sizes = (1,) * len(costs) if action_sizes is None else tuple(action_sizes)
            if len(sizes) != len(costs) or any(int(s) < 1 for s in sizes):
                raise ValueError(
                    f"`action_sizes` must hold one positive size per cost ({len(costs)}), "
                    f"got {sizes}."
                )
            self.costs = costs
            self.num_agents = len(costs)
            self.action_sizes = tuple(int(s) for s in sizes)
            self.vectorised = False

    def __check_init__(self):
        x = jax.ShapeDtypeStruct(self.profile_shape, jnp.result_type(float))
        for i in range(1 if self.vectorised else self.num_agents):
            try:
                out = jax.eval_shape(lambda x, i=i: self._cost(i, x), x)
            except Exception as error:  # noqa: BLE001 - re-raised with context
                raise ValueError(
                    f"`costs` could not be evaluated on a profile of shape "
                    f"{self.profile_shape} (agent {i}): {error}"
                ) from error
            if out.shape != ():
                raise ValueError(
                    f"`costs` must return a scalar, but agent {i}'s cost returned shape "
                    f"{out.shape}; reduce it to one number (for example with `jnp.sum`)."
                )

    @property
    def num_actions(self) -> int:
        """$n = \\sum_i n_i$."""
        return sum(self.action_sizes)

    @property
    def max_action_size(self) -> int:
        return max(self.action_sizes)

    @property
    def profile_shape(self) -> tuple[int, ...]:
        if self.vectorised:
            return (self.num_agents, self.action_sizes[0])
        return (self.num_actions,)

    @property
    def offsets(self) -> tuple[int, ...]:
        return tuple(int(o) for o in np.cumsum((0,) + self.action_sizes[:-1]))

    def _cost(self, i, x: Profile) -> Array:
        if self.vectorised:
            return self.costs(i, x)
        return self.costs[i](x)

    # Layout helpers: a flat profile (n,) <-> padded per-agent actions (N, max size).

    def padded_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Static index `(idx, mask)` of shape `(N, max size)` into the flat profile."""
        m = self.max_action_size
        idx = np.zeros((self.num_agents, m), dtype=np.int32)
        mask = np.zeros((self.num_agents, m), dtype=bool)
        for i, (o, s) in enumerate(zip(self.offsets, self.action_sizes)):
            idx[i, :s] = o + np.arange(s)
            mask[i, :s] = True
        return idx, mask

    def flat_to_padded(self, flat: Array) -> Array:
        """`(..., n)` flat profile to `(..., N, max size)`, zero-padded."""
        if self.vectorised:
            return flat.reshape(flat.shape[:-1] + (self.num_agents, self.max_action_size))
        idx, mask = self.padded_index()
        return jnp.where(mask, flat[..., idx], 0.0)

    def padded_to_flat(self, padded: Array) -> Array:
        """`(..., N, max size)` padded actions to the `(..., n)` flat profile."""
        if self.vectorised:
            return padded.reshape(padded.shape[:-2] + (self.num_actions,))
        idx, mask = self.padded_index()
        return padded[..., mask]

    def to_profile(self, flat: Array) -> Profile:
        """`(..., n)` flat profile to the game's profile shape."""
        return flat.reshape(flat.shape[:-1] + self.profile_shape)

    def to_flat(self, profile: Profile) -> FlatProfile:
        """The game's profile shape to a flat `(..., n)` profile."""
        nd = len(self.profile_shape)
        return profile.reshape(profile.shape[: profile.ndim - nd] + (self.num_actions,))

    def nash_equilibrium(
        self,
        x0: Optional[ArrayLike] = None,
        *,
        rtol: float = 1e-10,
        atol: float = 1e-10,
        max_steps: int = 256,
        tol: Optional[float] = None,
    ) -> Profile:
        """The Nash equilibrium; see [`nejax.nash_equilibrium`][]."""
        return nash_equilibrium(
            self, x0, rtol=rtol, atol=atol, max_steps=max_steps, tol=tol
        )


def own_gradients(game: Game, stacked: Stacked) -> PaddedActions:
    """Row `i`: $\\nabla_i J_i$ evaluated at the profile `stacked[i]`.

    **Arguments:**

    - `game`: the game.
    - `stacked`: shape `(N, n)`; row `i` is the profile at which agent `i` evaluates
      its own partial gradient (its estimates, in partial information).

    **Returns:** the partial gradients, shape `(N, max action size)`, zero-padded.
    """
    if game.vectorised:
        profiles = stacked.reshape((game.num_agents,) + game.profile_shape)

        def one(i, x):
            return jax.grad(lambda xi: game.costs(i, x.at[i].set(xi)))(x[i])

        return jax.vmap(one)(jnp.arange(game.num_agents), profiles)
    m = game.max_action_size
    rows = []
    for i, (o, s) in enumerate(zip(game.offsets, game.action_sizes)):
        x = stacked[i]
        g = jax.grad(
            lambda xi, x=x, i=i, o=o: game.costs[i](
                jax.lax.dynamic_update_slice(x, xi, (o,))
            )
        )(x[o : o + s])
        rows.append(jnp.pad(g, (0, m - s)))
    return jnp.stack(rows)


def pseudo_gradient(game: Game, x: Profile) -> Profile:
    """The pseudo-gradient $F(x) = \\mathrm{col}(\\nabla_i J_i(x))$, from `jax.grad`.

    **Arguments:**

    - `game`: the game.
    - `x`: an action profile, of the game's profile shape.

    **Returns:** $F(x)$, of the same shape as `x`.
    """
    flat = game.to_flat(jnp.asarray(x))
    stacked = jnp.broadcast_to(flat, (game.num_agents, game.num_actions))
    return game.to_profile(game.padded_to_flat(own_gradients(game, stacked)))


def extended_pseudo_gradient(game: Game, estimates: Array) -> Profile:
    """The extended pseudo-gradient $\\mathbf{F}(\\mathbf{x}) = \\mathrm{col}(\\nabla_i J_i(\\mathbf{x}^i))$.

    **Arguments:**

    - `game`: the game.
    - `estimates`: shape `(N, *profile_shape)`; entry `i` is agent `i`'s full profile
      $\\mathbf{x}^i$ (own block included).

    **Returns:** $\\mathbf{F}(\\mathbf{x})$, of the game's profile shape. It satisfies
    $\\mathbf{F}(1_N \\otimes x) = F(x)$.
    """
    estimates = jnp.asarray(estimates)
    if estimates.shape != (game.num_agents,) + game.profile_shape:
        raise ValueError(
            f"`estimates` must have shape {(game.num_agents,) + game.profile_shape}, "
            f"got {jnp.shape(estimates)}."
        )
    stacked = game.to_flat(estimates)
    return game.to_profile(game.padded_to_flat(own_gradients(game, stacked)))


def nash_equilibrium(
    game: Game,
    x0: Optional[ArrayLike] = None,
    *,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 256,
    tol: Optional[float] = None,
) -> Profile:
    """The Nash equilibrium $x^*$, the root of $F$, by `optimistix.Newton`.

    **Arguments:**

    - `game`: the game.
    - `x0`: initial guess (default zeros), of the game's profile shape. Pick one inside
      the cost's domain.
    - `rtol`, `atol`, `max_steps`: passed to `optimistix.Newton` / `root_find`.
    - `tol`: the largest accepted residual $\\|F(x^*)\\|$ (default
      `1e3 * atol`, at least `1e-6` in single precision).

    **Returns:** $x^*$, of the game's profile shape.

    **Raises:** `NashEquilibriumError` (outside `jit`; an `EqxRuntimeError` inside)
    when the residual $\\|F(x^*)\\|$ stays above `tol`, with the residual reached.
    """
    dtype = jnp.result_type(float)
    if x0 is None:
        x0 = jnp.zeros(game.profile_shape, dtype)
    x0 = jnp.asarray(x0, dtype)
    if x0.shape != game.profile_shape:
        raise ValueError(
            f"`x0` must have the game's profile shape {game.profile_shape}, got {x0.shape}."
        )
    if tol is None:
        tol = max(1e3 * atol, 1e-6 if dtype == jnp.float32 else 0.0)

    x_star, res = _newton(game, x0, rtol, atol, max_steps)
    ok = jnp.isfinite(res) & (res <= tol)
    if _is_traced((x_star, res)):
        return eqx.error_if(
            x_star,
            ~ok,
            "nash_equilibrium: the root finder did not reach ||F(x)|| <= tol; "
            "pass a better `x0` inside the cost's domain or raise `max_steps`.",
        )
    if not bool(ok):
        raise NashEquilibriumError(
            f"nash_equilibrium did not converge: residual ||F(x)|| = {float(res):.3e} "
            f"> tol = {tol:.1e} after at most {max_steps} Newton steps. Pass a better "
            "`x0` (inside the cost's domain), raise `max_steps`, or check that F is "
            "strongly monotone (`nejax.certify`)."
        )
    return x_star


def equilibrium_or_given(game: Game, x_star: Optional[ArrayLike], dtype) -> Array:
    """`x_star` checked against the game's profile shape, or the NE when it is `None`."""
    if x_star is None:
        x_star = nash_equilibrium(game)
    x_star = jnp.asarray(x_star, dtype)
    if x_star.shape != game.profile_shape:
        raise ValueError(
            f"`x_star` must have the game's profile shape {game.profile_shape}, got "
            f"{x_star.shape}."
        )
    return x_star


@eqx.filter_jit
def _newton(game: Game, x0: Array, rtol: float, atol: float, max_steps: int):
    def residual(x, _):
        return pseudo_gradient(game, x)

    sol = optx.root_find(
        residual,
        optx.Newton(rtol=rtol, atol=atol),
        x0,
        max_steps=max_steps,
        throw=False,
    )
    return sol.value, jnp.linalg.norm(residual(sol.value, None))


def cost_values(game: Game, x: Profile) -> Array:
    """Every agent's cost $J_i(x)$, shape `(N,)`."""
    x = jnp.asarray(x)
    if game.vectorised:
        return jax.vmap(lambda i: game.costs(i, x))(jnp.arange(game.num_agents))
    return jnp.stack([c(x) for c in game.costs])

