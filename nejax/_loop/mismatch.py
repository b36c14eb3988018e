"""Disturbance-model mismatch: the disturbance that acts on the plant, given apart from
the agents' internal model.

The agents' `Agents(disturbance=...)` exosystems are their *model* $(S_i, D_i)$: the
observer $\\xi_i$ is built on them. `plant_disturbance` says what really acts on
$x_i^{(r_i)} = u_i + d_i$:

- `None`: the model itself, $d_i = D_i e^{S_i t} w_i(0)$ (no mismatch);
- an `Exosystem`, or one per agent (`None` for an undisturbed agent): the *true*
  generator $(S^p_i, D^p_i)$, e.g. `bias_and_tones([1.02 * omega])` for a tone 2 %
  off, `bias_and_tones([omega, 3 * omega])` for an unmodelled harmonic, or a ramp
  $S = [[0, 1], [0, 0]]$, $D = [1, 0]$ for a drifting bias; `w0` (`W` in
  `montecarlo`) are then *its* states, of shape `(N, q_p)`;
- a callable `d(t)` returning the disturbance in the game's profile shape (any
  signal: a chirp, a step, measured data).

The closed loop keeps the agents' law: only the $d_i$ in the plant changes. In
`simulate` and `montecarlo` the plant's disturbance is evaluated in closed form at
every time, $d(t) = D^p e^{S^p (t - t_0)} w(0)$ (the model exosystem's state in
`LoopState.exosystem` is then held at zero): tones are exact, however long the horizon
and whatever the step (a fixed-step solver would otherwise let an undamped tone drift
in amplitude).
"""

from collections.abc import Callable, Sequence
from typing import Optional, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array
from .._core.validate import finite_array, to_device
from .._games.disturbance import Exosystem
from .closed_loop import ClosedLoop
from .linear import expm


class PlantDisturbance(eqx.Module):
    """The disturbance acting on the plant, resolved against a closed loop.

    - `S`: shape `(N, q, q)`; `D`: shape `(N, m, q)`, zero-padded (`m` the largest
      action size); both empty (`q = 0`) for a callable.
    - `function`: the callable `d(t)`, or `None`.
    - `sizes`: the state size $q_i$ of each agent's plant exosystem.

    $e^{S t}$ is `nejax._loop.linear.expm` (scaling and squaring, the number of squarings
    chosen from $\\|S t\\|$ at run time), so plants of the same sizes share one
    compilation whatever their frequencies.
    """

    S: Array
    D: Array
    function: Optional[Callable] = eqx.field(static=True)
    sizes: tuple[int, ...] = eqx.field(static=True)

    @property
    def state_size(self) -> int:
        return self.S.shape[-1]

    def state(self, t, w0: Array) -> Array:
        """$w(t) = e^{S t} w(0)$, shape `(N, q)` (`t` measured from the start)."""
        if self.state_size == 0 or self.function is not None:
            return w0
        E = jax.vmap(lambda S: expm(S * t))(self.S)
        return jnp.einsum("nqp,np->nq", E, w0)

    def disturbance(self, game, t, w0: Array) -> Array:
        """$d(t)$ as padded actions, shape `(N, m)`."""
        if self.function is not None:
            return game.flat_to_padded(game.to_flat(jnp.asarray(self.function(t))))
        if self.state_size == 0:
            return jnp.zeros((game.num_agents, game.max_action_size), w0.dtype)
        return jnp.einsum("nmq,nq->nm", self.D, self.state(t, w0))


def model_plant(loop: ClosedLoop) -> PlantDisturbance:
    """The agents' own exosystems as the plant (no mismatch)."""
    return PlantDisturbance(
        S=loop.plant.S,
        D=loop.plant.D,
        function=None,
        sizes=tuple(loop.plant.exosystem_sizes),
    )


def resolve_plant(
    value: Union[None, Exosystem, Sequence[Optional[Exosystem]], Callable],
    loop: ClosedLoop,
) -> Optional[PlantDisturbance]:
    """`plant_disturbance` checked against the loop (host side, nothing compiled) and
    resolved to a `PlantDisturbance`, or `None` when not given."""
    if value is None:
        return None
    game = loop.game
    n_agents, m = game.num_agents, game.max_action_size
    if isinstance(value, Exosystem) or (
        isinstance(value, (list, tuple))
        and all(v is None or isinstance(v, Exosystem) for v in value)
    ):
        exos = [value] * n_agents if isinstance(value, Exosystem) else list(value)
        if len(exos) != n_agents:
            raise ValueError(
                f"`plant_disturbance` as a list needs one exosystem (or None) per agent "
                f"({n_agents}), got {len(exos)}."
            )
        for i, (exo, n_i) in enumerate(zip(exos, game.action_sizes)):
            if exo is not None and exo.output_size != n_i:
                raise ValueError(
                    f"`plant_disturbance[{i}]` has {exo.output_size} outputs (`D` of "
                    f"shape {tuple(exo.D.shape)}) but agent {i}'s action size is {n_i}; "
                    f"give it `D` of shape ({n_i}, q)."
                )
        q = max([e.state_size for e in exos if e is not None], default=0)
        S = np.zeros((n_agents, q, q))
        D = np.zeros((n_agents, m, q))
        for i, exo in enumerate(exos):
            if exo is not None:
                qi, ni = exo.state_size, exo.output_size
                S[i, :qi, :qi] = np.asarray(exo.S)
                D[i, :ni, :qi] = np.asarray(exo.D)
        dtype = jnp.result_type(float)
        return PlantDisturbance(
            S=to_device(S, dtype),
            D=to_device(D, dtype),
            function=None,
            sizes=tuple(0 if e is None else e.state_size for e in exos),
        )
    if callable(value):
        _check_function(value, game)
        dtype = jnp.result_type(float)
        empty = (to_device(np.zeros((n_agents, 0, 0)), dtype), to_device(np.zeros((n_agents, m, 0)), dtype))
        return PlantDisturbance(S=empty[0], D=empty[1], function=value, sizes=(0,) * n_agents)
    raise TypeError(
        "`plant_disturbance` must be None, a `nejax.disturbance.Exosystem`, a list of "
        f"one per agent (None for none), or a callable d(t); got {type(value).__name__}."
    )


def _check_function(function: Callable, game) -> None:
    """`d(t)` must return a real array of the game's profile shape: checked by tracing
    it abstractly (`jax.eval_shape`, nothing compiles)."""
    t = jax.ShapeDtypeStruct((), jnp.result_type(float))
    try:
        out = jax.eval_shape(function, t)
    except Exception as error:  # noqa: BLE001 - report what the callable raised
        raise TypeError(
            "`plant_disturbance`: calling d(t) on a traced scalar time failed "
            f"({type(error).__name__}: {error}); write it with `jax.numpy` (`jnp.sin(t)`"
            ", not `math.sin(t)`) and return an array of the game's profile shape "
            f"{game.profile_shape}."
        ) from None
    leaves = jax.tree_util.tree_leaves(out)
    if len(leaves) != 1 or not hasattr(leaves[0], "shape"):
        raise TypeError(
            "`plant_disturbance`: d(t) must return one array of the game's profile "
            f"shape {game.profile_shape}, got {out}."
        )
    shape, dtype = tuple(leaves[0].shape), leaves[0].dtype
    if shape != tuple(game.profile_shape):
        raise ValueError(
            f"`plant_disturbance`: d(t) returns shape {shape} but the game's profile "
            f"shape is {game.profile_shape}; return one disturbance entry per action."
        )
    if not jnp.issubdtype(dtype, jnp.floating):
        raise TypeError(
            f"`plant_disturbance`: d(t) returns dtype {dtype}; return floating-point "
            "values (e.g. `0.5 * jnp.sin(t) * jnp.ones(shape)`)."
        )


def plant_initial_state(plant: PlantDisturbance, w0, loop: ClosedLoop) -> np.ndarray:
    """The plant exosystem's initial state, shape `(N, q_p)`: `w0` checked (host
    side), zero when not given; rows of smaller exosystems are zero-padded, and a list
    of `N` arrays of sizes $q_i$ is padded for you."""
    n_agents = loop.game.num_agents
    q = plant.state_size
    if plant.function is not None:
        if w0 is not None:
            raise ValueError(
                "`w0` is the initial state of an exosystem, but `plant_disturbance` is "
                "a callable d(t), which has none; drop `w0`."
            )
        return np.zeros((n_agents, 0))
    if w0 is None:
        return np.zeros((n_agents, q))
    if isinstance(w0, (list, tuple)):
        if len(w0) != n_agents:
            raise ValueError(
                f"`w0` as a list needs one entry per agent ({n_agents}), got {len(w0)}."
            )
        rows = []
        for i, wi in enumerate(w0):
            wi = finite_array(f"w0[{i}]", wi).reshape(-1)
            if wi.shape[0] != plant.sizes[i]:
                raise ValueError(
                    f"`w0[{i}]` must have the size of agent {i}'s plant exosystem state "
                    f"({plant.sizes[i]}), got {wi.shape[0]}."
                )
            rows.append(np.pad(wi, (0, q - wi.shape[0])))
        return np.stack(rows)
    array = finite_array("w0", w0)
    if array.shape != (n_agents, q):
        raise ValueError(
            f"`w0` is the state of the plant's exosystems (`plant_disturbance`): it "
            f"must have shape (N, q_p) = ({n_agents}, {q}), got {array.shape}."
        )
    return array
