"""Games: the agents' costs, pseudo-gradients and Nash equilibria."""

from collections.abc import Callable, Sequence
import numbers
from typing import Any, Optional, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._core import validate as check
from .._core.custom_types import (
    Array,
    ArrayLike,
    FlatProfile,
    PaddedActions,
    Profile,
    Stacked,
)
from .._core.program import program
from .._core.progress import announce_compilation


class NashEquilibriumError(RuntimeError):
    """Raised when no Nash equilibrium is found, or the root found is not one."""


class Game(eqx.Module):
    """A game of `N` agents, agent `i` minimising its cost $J_i(x_i, x_{-i})$.

    Costs come in one of two forms:

    - one vectorised callable `cost(i, x) -> scalar`, with `x` of shape `(N, dim)`
      (row `j` is agent `j`'s action) and `i` the agent's **0-based** index (agent 1
      of the paper is `i = 0`), passed as a *traced* integer scalar: the cost is
      traced once for all agents under `jax.vmap`, so index JAX arrays with it
      (`r[i]`, `x[i]`; make `r` a `jnp` array first, numpy arrays cannot be indexed
      by a tracer) and branch with `jnp.where` / `jax.lax.switch`, never a Python
      `if i == 0`. All agents then have action size `dim`, and tracing costs the
      same for `N = 5` or `N = 1000`;
    - a sequence of callables `[J_1, ..., J_N]`, each `J_i(x) -> scalar` on the
      stacked profile `x` of shape `(n,)`, `n = sum(action_sizes)` (agent `i`'s
      block is `x[o_i : o_i + n_i]`, `o_i` the sum of the earlier sizes), for agents
      of different action sizes. Each is traced on its own.

    With `params`, every cost takes them as a last argument, `cost(i, x, params)` or
    `J_i(x, params)`. They are data, not part of the compiled program: a sweep over
    parameter values reuses one compilation, and `jax.vmap` / `jax.grad` over them
    work through `nash_equilibrium`, `simulate` and `montecarlo`.

    **Arguments:**

    - `costs`: the vectorised cost or the sequence of per-agent costs.
    - `num_agents`: `N`, required with a vectorised cost.
    - `dim`: the common action size, with a vectorised cost (default 1).
    - `action_sizes`: the sizes $n_i$, with a sequence of costs (default all 1).
    - `params`: a pytree of arrays passed to every cost (default `None`: costs take
      no parameters). Python and numpy numbers in it become JAX arrays.

    Action profiles have shape `(N, dim)` for a vectorised cost and `(n,)` otherwise.

    For example, the paper's five robots in the plane, and two agents of action
    sizes 1 and 2:

    ```python
    r = jnp.array([[2., -2.], [-2., -2.], [-4., 2.], [2., -4.], [3., 3.]])

    def cost(i, x):                 # i: traced 0-based index; x: shape (5, 2)
        return x[i] @ x[i] + x[i] @ r[i] + jnp.sum((x[i][None, :] - x) ** 2)

    game = nx.Game(cost, num_agents=5, dim=2)

    def J1(x):                      # x: shape (3,); agent 1 owns x[0]
        return x[0] ** 2 + (x[0] - x[1]) ** 2

    def J2(x):                      # agent 2 owns x[1:3]
        return x[1:] @ x[1:] + jnp.sum((x[1:] - x[0] - 1.0) ** 2)

    game = nx.Game([J1, J2], action_sizes=[1, 2])
    ```
    """

    costs: Union[Callable, tuple[Callable, ...]] = eqx.field(static=True)
    params: Any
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
        params: Any = None,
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
            num_agents = check.integer("num_agents", num_agents, minimum=1)
            dim = 1 if dim is None else check.integer("dim", dim, minimum=1)
            self.costs = costs
            self.num_agents = num_agents
            self.action_sizes = (dim,) * num_agents
            self.vectorised = True
        else:
            if isinstance(costs, (str, bytes)) or not isinstance(costs, Sequence):
                raise TypeError(
                    "`costs` must be a callable `cost(i, x)` or a sequence of callables "
                    f"`J_i(x)`, got {type(costs).__name__}."
                )
            costs = tuple(costs)
            if len(costs) == 0 or not all(callable(c) for c in costs):
                raise TypeError(
                    "`costs` must be a callable `cost(i, x)` or a non-empty sequence of "
                    "callables `J_i(x)`."
                )
            if num_agents is not None:
                num_agents = check.integer("num_agents", num_agents, minimum=1)
                if num_agents != len(costs):
                    raise ValueError(
                        f"`num_agents`={num_agents} but {len(costs)} costs were given."
                    )
            if dim is not None:
                raise ValueError(
                    "`dim` goes with a vectorised cost; with a sequence of costs pass "
                    "`action_sizes=[n_1, ..., n_N]`."
                )
            if action_sizes is None:
                sizes = (1,) * len(costs)
            elif isinstance(action_sizes, Sequence) and not isinstance(action_sizes, str):
                sizes = tuple(
                    check.integer(f"action_sizes[{k}]", s, minimum=1)
                    for k, s in enumerate(action_sizes)
                )
            else:
                raise TypeError(
                    f"`action_sizes` must be a sequence of positive integers, one per "
                    f"cost, got {action_sizes!r}."
                )
            if len(sizes) != len(costs):
                raise ValueError(
                    f"`action_sizes` must hold one size per cost ({len(costs)}), got "
                    f"{len(sizes)}: {sizes}."
                )
            self.costs = costs
            self.num_agents = len(costs)
            self.action_sizes = sizes
            self.vectorised = False
        self.params = None if params is None else _as_arrays(params)
        hint = ""
        if not self.vectorised and action_sizes is None:
            hint = (
                " Every agent has action size 1 unless you pass "
                "`action_sizes=[n_1, ..., n_N]`; is that missing?"
            )
        _check_costs(self, hint)

    def cost(self, i, x: Profile) -> Array:
        """Agent `i`'s cost $J_i$ at the profile `x` (of the game's profile shape);
        `i` is 0-based."""
        if self.vectorised:
            if self.params is None:
                return self.costs(i, x)
            return self.costs(i, x, self.params)
        if self.params is None:
            return self.costs[i](x)
        return self.costs[i](x, self.params)

    @property
    def num_actions(self) -> int:
        """$n = \\sum_i n_i$."""
        return sum(self.action_sizes)

    @property
    def max_action_size(self) -> int:
        """$\\max_i n_i$, the padded action size of `LoopState`."""
        return max(self.action_sizes)

    @property
    def profile_shape(self) -> tuple[int, ...]:
        """The shape of an action profile: `(N, dim)` for a vectorised cost, `(n,)`
        otherwise."""
        if self.vectorised:
            return (self.num_agents, self.action_sizes[0])
        return (self.num_actions,)

    @property
    def offsets(self) -> tuple[int, ...]:
        """$o_i$, where agent `i`'s block starts in the flat `(n,)` profile."""
        return tuple(int(o) for o in np.cumsum((0,) + self.action_sizes[:-1]))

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
        xp = np if isinstance(flat, np.ndarray) else jnp
        return xp.where(mask, flat[..., idx], 0.0)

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

    def _program_description(self) -> str:
        """What a compiled program built on this game depends on: the jaxprs of the
        costs and of the own gradients (with their captured constants) at the
        profile shape, the parameters' shapes (`nejax._core.program`)."""
        return _game_description(self)

    def nash_equilibrium(
        self,
        x0: Optional[ArrayLike] = None,
        *,
        rtol: float = 1e-10,
        atol: float = 1e-10,
        max_steps: int = 256,
        tol: Optional[float] = None,
    ) -> Profile:
        """The Nash equilibrium; see `nejax.nash_equilibrium`."""
        return nash_equilibrium(
            self, x0, rtol=rtol, atol=atol, max_steps=max_steps, tol=tol
        )


_DESCRIPTIONS: dict = {}


def _game_description(game: Game) -> str:
    params = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), game.params
    )
    key = (game.costs, game.action_sizes, game.vectorised, str(params))
    text = _DESCRIPTIONS.get(key)
    if text is None:
        from .._core.program import jaxpr_text

        dtype = jnp.result_type(float)
        x = jax.ShapeDtypeStruct(game.profile_shape, dtype)
        stacked = jax.ShapeDtypeStruct((game.num_agents, game.num_actions), dtype)

        def with_params(p):
            return eqx.tree_at(lambda g: g.params, game, p, is_leaf=lambda v: v is None)

        costs = jax.make_jaxpr(lambda x, p: cost_values(with_params(p), x))(x, params)
        grads = jax.make_jaxpr(lambda s, p: own_gradients(with_params(p), s))(stacked, params)
        text = "\n".join(
            [
                f"game:{game.num_agents}:{game.action_sizes}:{game.vectorised}:{params}",
                jaxpr_text(costs),
                jaxpr_text(grads),
            ]
        )
        if len(_DESCRIPTIONS) > 256:
            _DESCRIPTIONS.clear()
        _DESCRIPTIONS[key] = text
    return text


def _check_costs(game: "Game", hint: str) -> None:
    """Evaluate the costs abstractly (`jax.eval_shape`, nothing compiles) with a traced
    agent index: each must return a floating scalar."""
    x = jax.ShapeDtypeStruct(game.profile_shape, jnp.result_type(float))
    index = jax.ShapeDtypeStruct((), jax.dtypes.canonicalize_dtype(np.int64))
    for k in range(1 if game.vectorised else game.num_agents):
            try:
                if game.vectorised:
                    out = jax.eval_shape(lambda i, x: game.cost(i, x), index, x)
                else:
                    out = jax.eval_shape(lambda x, k=k: game.cost(k, x), x)
            except jax.errors.TracerArrayConversionError as error:
                raise TypeError(
                    "`costs`: the cost converts a traced value to numpy "
                    f"({type(error).__name__}). The agent index `i` and the profile "
                    "`x` are JAX tracers: index JAX arrays with them (`r = "
                    "jnp.asarray(r)` outside the cost), not numpy arrays."
                ) from error
            except jax.errors.ConcretizationTypeError as error:
                raise TypeError(
                    "`costs`: the cost uses a traced value in Python control flow "
                    "(`if`, `int(...)`, ...). The agent index `i` and the profile `x` "
                    "are JAX tracers: use `jnp.where` / `jax.lax.cond` instead."
                ) from error
            except Exception as error:  # noqa: BLE001 - re-raised with context
                who = "the vectorised cost" if game.vectorised else f"agent {k}'s cost"
                raise ValueError(
                    f"`costs`: {who} could not be evaluated on a profile of shape "
                    f"{game.profile_shape}: {type(error).__name__}: {error}.{hint}"
                ) from error
            who = "the cost" if game.vectorised else f"agent {k}'s cost"
            if out.shape != ():
                raise ValueError(
                    f"`costs` must return a scalar, but {who} returned shape "
                    f"{out.shape}; reduce it to one number (for example with `jnp.sum`)."
                )
            if not jnp.issubdtype(out.dtype, jnp.floating):
                raise TypeError(
                    f"`costs` must return a floating-point scalar, but {who} returned "
                    f"dtype {out.dtype}; its gradient would not exist. Return a float "
                    "(e.g. `1.0 * value`, or use float arrays in the cost)."
                )


def _as_arrays(params: Any) -> Any:
    """`params` with every Python or numpy number turned into a JAX array."""

    def leaf(x):
        if isinstance(x, jax.Array):
            return x
        if isinstance(x, (bool, np.bool_)) or not isinstance(
            x, (numbers.Number, np.ndarray, np.generic, list, tuple)
        ):
            raise TypeError(
                f"`params` leaves must be arrays or numbers, got {type(x).__name__}; "
                "close over other objects in the cost instead."
            )
        a = np.asarray(x)
        if a.dtype.kind not in "iuf":
            raise TypeError(f"`params` leaves must be numeric, got dtype {a.dtype}.")
        return jnp.asarray(a, jnp.result_type(float) if a.dtype.kind == "f" else None)

    return jax.tree_util.tree_map(leaf, params)


def as_profile(game: Game, name: str, value: ArrayLike, *, finite: bool = False):
    """`value` as a numpy array of the game's profile shape (a traced value is only
    checked for its shape); a per-agent list of actions (sizes $n_i$) is stacked or
    concatenated into it. With `finite`, NaN and inf are refused."""
    if check.is_traced(value):
        if jnp.shape(value) != game.profile_shape:
            raise ValueError(
                f"`{name}` must have the game's profile shape {game.profile_shape}, got "
                f"{jnp.shape(value)}."
            )
        return value
    if isinstance(value, (list, tuple)) and len(value) == game.num_agents:
        try:
            parts = [np.asarray(v, dtype=float).reshape(-1) for v in value]
        except (TypeError, ValueError):
            parts = None
        if parts is not None and [p.size for p in parts] == list(game.action_sizes):
            return np.concatenate(parts).reshape(game.profile_shape)
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"`{name}` must be an array of the game's profile shape "
            f"{game.profile_shape} or a list of {game.num_agents} actions of sizes "
            f"{list(game.action_sizes)}, got {value!r:.80}."
        ) from None
    if array.shape != game.profile_shape:
        raise ValueError(
            f"`{name}` must have the game's profile shape {game.profile_shape} (or be "
            f"a list of {game.num_agents} actions of sizes {list(game.action_sizes)}), "
            f"got shape {array.shape}."
        )
    return check.finite_array(name, array) if finite else array


def own_gradients(game: Game, stacked: Stacked) -> PaddedActions:
    """Row `i`: $\\nabla_i J_i$ evaluated at the profile `stacked[i]`, by automatic
    differentiation of the costs.

    **Arguments:**

    - `game`: the game.
    - `stacked`: shape `(N, n)`; row `i` is the profile at which agent `i` evaluates
      its own partial gradient (its estimates, in partial information).

    **Returns:** the partial gradients, shape `(N, max action size)`, zero-padded.

    When every action is scalar, each partial derivative is one forward-mode
    directional derivative (`jax.jvp`); otherwise it is `jax.grad`. The two agree to
    rounding; see `_scalar_own_derivatives` for why both exist.
    """
    if game.max_action_size == 1:
        scalar = _scalar_own_derivatives(game, stacked)
        if scalar is not None:
            return scalar
    if game.vectorised:
        profiles = stacked.reshape((game.num_agents,) + game.profile_shape)

        def one(i, x):
            return jax.grad(lambda xi: game.cost(i, x.at[i].set(xi)))(x[i])

        return jax.vmap(one)(jnp.arange(game.num_agents), profiles)
    m = game.max_action_size
    rows = []
    for i, (o, s) in enumerate(zip(game.offsets, game.action_sizes)):
        x = stacked[i]
        g = jax.grad(
            lambda xi, x=x, i=i, o=o: game.cost(
                i, jax.lax.dynamic_update_slice(x, xi, (o,))
            )
        )(x[o : o + s])
        rows.append(jnp.pad(g, (0, m - s)))
    return jnp.stack(rows)


def _scalar_own_derivatives(game: Game, stacked: Stacked) -> Optional[PaddedActions]:
    """$\\partial J_i / \\partial x_i$ at `stacked[i]` for scalar actions, as the
    directional derivative along agent `i`'s unit vector, shape `(N, 1)`; `None` when
    a cost has no forward-mode rule (a `jax.custom_vjp`), for `jax.grad` to take over.

    Forward mode needs no scatter into the profile, which reverse mode makes for the
    agent's own entry under `vmap`: on the OSNR game it took the closed loop's
    vector field from 497 to 262 ns per trajectory-evaluation
    (`benchmarks/wp_floor.py`, `benchmarks/RESULTS.md`)."""
    n_agents = game.num_agents
    units = jnp.asarray(np.eye(n_agents), stacked.dtype)
    try:
        if game.vectorised:
            profiles = stacked.reshape((n_agents,) + game.profile_shape)

            def one(i, x, unit):
                tangent = unit.reshape(game.profile_shape)
                return jax.jvp(lambda x: game.cost(i, x), (x,), (tangent,))[1]

            values = jax.vmap(one)(jnp.arange(n_agents), profiles, units)
        else:
            values = jnp.stack(
                [
                    jax.jvp(lambda x, i=i: game.cost(i, x), (stacked[i],), (units[i],))[1]
                    for i in range(n_agents)
                ]
            )
    except TypeError as error:
        if "custom_vjp" not in str(error):
            raise
        return None
    return values.reshape(n_agents, 1)


def pseudo_gradient(game: Game, x: Profile) -> Profile:
    """The pseudo-gradient $F(x) = \\mathrm{col}(\\nabla_i J_i(x))$, by automatic
    differentiation of the costs (see `own_gradients`).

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
    """The Nash equilibrium $x^*$: the root of the pseudo-gradient $F$ at which every
    agent's own Hessian $\\nabla^2_{ii} J_i$ is positive definite.

    The root is found by `optimistix.Newton`; when Newton stalls (it can cycle on
    strongly monotone games with strongly curved costs) by the trust-region
    `optimistix.Dogleg` from `x0`, and, failing that, by integrating the
    pseudo-gradient flow $\\dot x = -F(x)$ (diffrax, to a steady state) and polishing
    with Newton. The root is then checked: $\\|F(x^*)\\| \\le$ `tol`, a finite and
    non-singular Jacobian $J_F(x^*)$ (an isolated equilibrium), and positive definite
    own Hessians (the diagonal blocks of $J_F$; otherwise the point is a maximum or
    saddle of some agent's cost).

    **Arguments:**

    - `game`: the game.
    - `x0`: initial guess (default zeros), of the game's profile shape or a list of
      the agents' actions. Pick one inside the cost's domain.
    - `rtol`, `atol`, `max_steps`: passed to the optimistix solvers.
    - `tol`: the largest accepted residual $\\|F(x^*)\\|$ (default `1e3 * atol`, at
      least `1e-6` in single precision).

    **Returns:** $x^*$, of the game's profile shape.

    **Raises:** `NashEquilibriumError` when no root is found (with the residual each
    method reached), when the Jacobian there is singular or not finite, or when the
    root is a maximum or saddle of an agent's cost. Under `jit`/`vmap` (a traced game
    or `x0`) only Newton and the trust region run, and a residual above `tol` raises
    an `EqxRuntimeError`.
    """
    if not isinstance(game, Game):
        raise TypeError(f"`game` must be a `nejax.Game`, got {type(game).__name__}.")
    rtol, atol = check.tolerances(rtol, atol)
    max_steps = check.integer("max_steps", max_steps, minimum=1)
    dtype = jnp.result_type(float)
    if x0 is None:
        x0 = check.to_device(np.zeros(game.profile_shape), dtype)
    else:
        x0 = check.to_device(as_profile(game, "x0", x0, finite=True), dtype)
    if tol is None:
        tol = max(1e3 * atol, 1e-6 if dtype == jnp.float32 else 0.0)
    tol = check.positive("tol", tol)

    if check.is_traced((game, x0)):
        x_star, res = _solve_traced(game, x0, rtol, atol, max_steps, tol)
        return eqx.error_if(
            x_star,
            ~(jnp.all(jnp.isfinite(x_star)) & jnp.isfinite(res) & (res <= tol)),
            "nash_equilibrium: no root of F with ||F(x)|| <= tol was found (Newton and "
            "a trust region); pass a better `x0` inside the cost's domain or raise "
            "`max_steps`.",
        )

    # Tolerances are data: another tolerance reuses the compiled solver.
    rtol_a, atol_a = check.to_device(rtol, dtype), check.to_device(atol, dtype)
    x_star, res, inside, J, res0 = jax.device_get(
        _newton(game, x0, rtol_a, atol_a, max_steps)
    )
    if not np.isfinite(res0):
        raise ValueError(
            "`x0`: a cost or the pseudo-gradient F is NaN or inf at the initial guess; "
            "start inside the cost's domain (pass `x0`)."
        )

    def found(x, res) -> bool:
        return bool(np.all(np.isfinite(x)) and np.isfinite(res) and res <= tol)

    tried = [f"Newton: {float(res):.3e}"]
    if not found(x_star, res):
        x_star, res, inside, J = jax.device_get(
            _trust_region(game, x0, rtol_a, atol_a, max_steps)
        )
        tried.append(f"trust-region dogleg: {float(res):.3e}")
    if not found(x_star, res):
        x_flow = _gradient_flow(game, x0, rtol_a, atol_a)
        x_star, res, inside, J, _ = jax.device_get(
            _newton(game, x_flow, rtol_a, atol_a, max_steps)
        )
        tried.append(f"pseudo-gradient flow + Newton: {float(res):.3e}")
    if not found(x_star, res):
        raise NashEquilibriumError(
            f"nash_equilibrium did not converge: no root with ||F(x)|| <= tol = {tol:.1e} "
            f"(residuals reached: {'; '.join(tried)}). Pass a better `x0` (inside the "
            "cost's domain), raise `max_steps`, or check that the game has an "
            "equilibrium (`nejax.certify` reports the monotonicity of F)."
        )
    if not inside:
        raise NashEquilibriumError(
            "nash_equilibrium: F vanishes at a point where a cost is NaN or inf, outside "
            "the cost's domain; it is not an equilibrium. Start elsewhere (`x0`)."
        )
    _check_second_order(game, np.asarray(J))
    return jnp.asarray(x_star)


def _flat_residual(game: Game):
    def residual(flat, _):
        return game.to_flat(pseudo_gradient(game, game.to_profile(flat)))

    return residual


def _jacobian_at(game: Game, x: Array) -> Array:
    return jax.jacfwd(lambda z: _flat_residual(game)(z, None))(game.to_flat(x))


def _root_find(game: Game, solver, x0: Array, max_steps: int):
    """`(root, ||F(root)||, costs finite at the root, Jacobian of F at the root)`."""
    residual = _flat_residual(game)
    sol = optx.root_find(
        residual, solver, game.to_flat(x0), max_steps=max_steps, throw=False
    )
    x = game.to_profile(sol.value)
    inside = jnp.all(jnp.isfinite(cost_values(game, x)))
    return x, jnp.linalg.norm(residual(sol.value, None)), inside, _jacobian_at(game, x)


@program("nejax.nash_equilibrium.newton")
def _newton(game: Game, x0: Array, rtol: Array, atol: Array, max_steps: int):
    """The Newton root (see `_root_find`) and the residual at `x0`, NaN when a cost is
    not finite there (outside its domain)."""
    announce_compilation("Newton's method for the Nash equilibrium")
    out = _root_find(game, optx.Newton(rtol=rtol, atol=atol), x0, max_steps)
    res0 = jnp.linalg.norm(_flat_residual(game)(game.to_flat(x0), None))
    res0 = jnp.where(jnp.all(jnp.isfinite(cost_values(game, x0))), res0, jnp.nan)
    return out + (res0,)


@program("nejax.nash_equilibrium.trust_region")
def _trust_region(game: Game, x0: Array, rtol: Array, atol: Array, max_steps: int):
    announce_compilation("a trust-region method for the Nash equilibrium (Newton stalled)")
    return _root_find(game, optx.Dogleg(rtol=rtol, atol=atol), x0, 4 * max_steps)


@program("nejax.game.solve_traced")
def _solve_traced(game: Game, x0, rtol, atol, max_steps, tol):
    x, res, _, _ = _root_find(game, optx.Newton(rtol=rtol, atol=atol), x0, max_steps)
    return jax.lax.cond(
        jnp.all(jnp.isfinite(x)) & jnp.isfinite(res) & (res <= tol),
        lambda: (x, res),
        lambda: _root_find(game, optx.Dogleg(rtol=rtol, atol=atol), x0, 4 * max_steps)[:2],
    )


@program("nejax.nash_equilibrium.flow")
def _gradient_flow(game: Game, x0: Array, rtol: Array, atol: Array) -> Array:
    """$x$ at the steady state of $\\dot x = -F(x)$ from `x0` (or where the solve
    stopped)."""
    import diffrax

    announce_compilation("the pseudo-gradient flow for the Nash equilibrium")
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, x, args: -pseudo_gradient(game, x)),
        diffrax.Tsit5(),
        0.0,
        1e8,
        None,
        x0,
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
        event=diffrax.Event(diffrax.steady_state_event(rtol=rtol, atol=atol)),
        max_steps=100_000,
        throw=False,
    )
    return sol.ys[-1]


def _check_second_order(game: Game, J: np.ndarray) -> None:
    """Raise `NashEquilibriumError` unless the Jacobian at the root is finite and
    non-singular and every agent's own Hessian block is positive definite."""
    if not np.all(np.isfinite(J)):
        raise NashEquilibriumError(
            "nash_equilibrium: the Jacobian of F is not finite at the root found; the "
            "costs are not twice differentiable there (or it lies on the edge of their "
            "domain)."
        )
    eps = np.finfo(J.dtype).eps
    singular = np.linalg.svd(J, compute_uv=False)
    scale = max(float(singular[0]), np.finfo(J.dtype).tiny)
    if singular[-1] <= eps**0.75 * scale:
        raise NashEquilibriumError(
            "nash_equilibrium: the Jacobian of F is singular at the root found "
            f"(smallest singular value {singular[-1]:.3g}, largest {singular[0]:.3g}), so "
            "the equilibrium is not isolated: some agent's cost does not depend on its "
            "own action there (a constant cost gives F = 0 everywhere). Check the costs."
        )
    for i, (o, size) in enumerate(zip(game.offsets, game.action_sizes)):
        block = J[o : o + size, o : o + size]
        lowest = float(np.linalg.eigvalsh(0.5 * (block + block.T))[0])
        if lowest <= eps**0.75 * scale:
            kind = "a maximum or saddle" if lowest < 0 else "degenerate (not strict)"
            raise NashEquilibriumError(
                f"nash_equilibrium: the root of F found is {kind} for agent {i}: its own "
                f"Hessian has eigenvalue {lowest:.3g} <= 0, so agent {i} would move "
                "away. It is not a Nash equilibrium of costs that are minimised; check "
                "the sign of the costs, or start elsewhere (`x0`)."
            )


def equilibrium_or_given(game: Game, x_star: Optional[ArrayLike], dtype) -> Array:
    """`x_star` checked against the game's profile shape, or the NE when it is `None`."""
    if x_star is None:
        return nash_equilibrium(game)
    return check.to_device(as_profile(game, "x_star", x_star, finite=True), dtype)


def stacked_cost_values(game: Game, stacked: Stacked) -> Array:
    """Row `i`: agent `i`'s cost $J_i$ at the flat profile `stacked[i]` (what a
    payoff-based law measures), shape `(N,)`."""
    if game.vectorised:
        profiles = stacked.reshape((game.num_agents,) + game.profile_shape)
        return jax.vmap(game.cost)(jnp.arange(game.num_agents), profiles)
    return jnp.stack([game.cost(i, stacked[i]) for i in range(game.num_agents)])


def cost_values(game: Game, x: Profile) -> Array:
    """Every agent's cost $J_i(x)$, shape `(N,)`."""
    x = jnp.asarray(x)
    if game.vectorised:
        return jax.vmap(lambda i: game.cost(i, x))(jnp.arange(game.num_agents))
    return jnp.stack([game.cost(i, x) for i in range(game.num_agents)])

