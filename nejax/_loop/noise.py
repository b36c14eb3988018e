"""Noisy feedback: additive white noise on what the agents measure, exchange and apply.

The closed loop of the documentation page "The paper, in our words" assumes that
agent $i$ measures its partial gradient
$\\nabla_i J_i(\\gamma^i)$ exactly, receives its neighbours' estimates exactly and
applies its input $u_i$ exactly. A `Noise` adds white noise at each of these three
points, each with its own intensity:

| channel | where it enters | enters the state through |
|---|---|---|
| `gradient` | the measured $\\nabla_i J_i(\\gamma^i) + \\sigma_g \\dot W^g_i$ | $u_i$ and the observer $\\dot\\xi_i$ (it is feedback) |
| `communication` | agent $j$ broadcasts $\\boldsymbol{\\gamma}^j + \\sigma_c \\dot W^c_j$ | the consensus term $e_i = \\sum_j a_{ij}(\\boldsymbol{\\gamma}^i - \\boldsymbol{\\gamma}^j - \\sigma_c \\dot W^c_j)$ |
| `actuation` | the applied input $u_i + \\sigma_a \\dot W^a_i$ | the top derivative $x_i^{(r_i)}$ only |

The loop stays the same law, with these inputs added; since it is affine in them, the
noisy closed loop is the SDE $dy = f(y)\\,dt + G\\,dW$ with a constant diffusion
matrix $G$ (additive noise), which `diffusion_matrix` builds column by column from
the linear maps below. Communication noise is one noise per *sender* (a broadcast
that every neighbour receives alike), of size $n$ per agent.
"""

from typing import Optional

import equinox as eqx
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array, ArrayLike
from .._core.validate import finite_array, is_traced, to_device
from .closed_loop import ClosedLoop, LoopState


CHANNELS = ("gradient", "communication", "actuation")


class Noise(eqx.Module):
    """Additive white noise on the agents' feedback: each channel's intensity is
    `None` (no noise there), a scalar, one value per agent or a matrix.

    **Arguments** (keyword only, all optional):

    - `gradient`: noise on what agent $i$ measures of its partial gradient
      $\\nabla_i J_i(\\gamma^i)$ (it enters both $u_i$ and the observer).
    - `communication`: noise on the estimates $\\boldsymbol{\\gamma}^j \\in R^n$ that
      agent $j$ broadcasts to its neighbours (partial information only).
    - `actuation`: noise on the input $u_i$ that agent $i$ applies.

    An intensity $\\sigma$ multiplies a standard Wiener process: the channel's noise
    is $\\sigma\\,dW$, so its integral over a time $\\Delta$ has variance
    $\\sigma^2 \\Delta$ (the white noise has power spectral density $\\sigma^2$). A
    scalar $\\sigma \\ge 0$ is shared by every entry; a 1-d array of `N` values
    $\\sigma_i \\ge 0$ is one per agent (agent $i$'s gradient and input entries, or
    all `n` entries of its broadcast); a 2-d matrix $\\Sigma$ of shape `(d, k)` maps
    `k` independent Wiener processes to the channel's `d` entries (`d = n` for the
    gradient and the actuation, in the flat profile order; `d = N n` for the
    communication, agent `j`'s broadcast in rows `j n .. (j + 1) n - 1`), so the
    noise is $\\Sigma\\, dW$ with covariance rate $\\Sigma \\Sigma^\\top$: correlated
    noise. Entries may be traced (`jax.vmap` over a noise level, `jax.grad` of
    `nejax.stationary_covariance`).

    A `Noise` has noise: at least one channel must be set, and not every intensity may
    be zero (a `ValueError` otherwise). The noise-free loop is `noise=None`, an ODE
    solved to `rtol`/`atol`; a zero noise would run the SDE solver at a fixed step
    chosen for the noise, not for that accuracy. (Traced intensities are not checked.)
    """

    gradient: Optional[Array]
    communication: Optional[Array]
    actuation: Optional[Array]

    def __init__(
        self,
        *,
        gradient: Optional[ArrayLike] = None,
        communication: Optional[ArrayLike] = None,
        actuation: Optional[ArrayLike] = None,
    ):
        given = dict(gradient=gradient, communication=communication, actuation=actuation)
        for name, value in given.items():
            setattr(self, name, _intensity(name, value))
        set_ = {name: value for name, value in given.items() if value is not None}
        if not set_:
            raise ValueError(
                "Noise: no channel is set; pass an intensity for at least one of "
                "`gradient`, `communication` and `actuation` (e.g. "
                "`nejax.Noise(gradient=0.1)`), or use `noise=None` for the noise-free loop."
            )
        if not is_traced(set_) and all(not np.asarray(getattr(self, c)).any() for c in set_):
            shown = ", ".join(f"`{name}`" for name in set_)
            raise ValueError(
                f"Noise: every intensity given ({shown}) is zero: that is the noise-free loop. "
                "Use `noise=None` (an ODE solved to `rtol`/`atol`; the SDE solver's fixed "
                "step is chosen for the noise, not for that accuracy), or a non-zero "
                "intensity."
            )

    @property
    def channels(self) -> tuple[str, ...]:
        """The channels with noise (intensity not `None`)."""
        return tuple(c for c in CHANNELS if getattr(self, c) is not None)


def _intensity(name: str, value) -> Optional[Array]:
    if value is None:
        return None
    where = f"Noise: `{name}`"
    dtype = jnp.result_type(float)
    if is_traced(value):
        array = jnp.asarray(value, dtype)
        if array.ndim > 2:
            raise ValueError(
                f"{where} must be a scalar, one value per agent or a matrix, got shape "
                f"{array.shape}."
            )
        return array
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise TypeError(
            f"{where} must be a non-negative number, one per agent, or a matrix; got "
            f"{value!r}."
        )
    try:
        array = finite_array(where, value)
    except ValueError:
        raise ValueError(
            f"{where} holds NaN or inf ({np.asarray(value, float).ravel()[:4]}...); "
            "noise intensities must be finite: use 0 for a channel without noise."
        ) from None
    if array.ndim > 2:
        raise ValueError(
            f"{where} must be a scalar, one value per agent (1-d) or a matrix (2-d), "
            f"got shape {array.shape}."
        )
    if array.ndim <= 1 and np.any(array < 0):
        raise ValueError(
            f"{where} must be >= 0 (an intensity, the standard deviation of the noise "
            f"per unit of sqrt(time)), got {array.tolist()}; the sign of white noise "
            "is meaningless: pass its absolute value."
        )
    return to_device(array, dtype)


def channel_size(loop: ClosedLoop, channel: str) -> int:
    """How many entries a channel's noise has: `n`, or `N b` for the communication
    (`b` the size of each agent's broadcast: `n` for the paper's law)."""
    game = loop.game
    if channel == "communication":
        return game.num_agents * message_size(loop)
    return game.num_actions


def message_size(loop: ClosedLoop) -> int:
    """The size of each agent's broadcast (0 when the law broadcasts nothing)."""
    if loop.paper_law:
        return loop.game.num_actions
    template = loop.initial_state()
    from .._laws.law import PlantState

    out = jax.eval_shape(
        lambda s: loop.agents.message(
            loop.context, 0.0, s.law, PlantState(s.actions, s.derivatives)
        ),
        template,
    )
    return 0 if out is None else int(np.prod(out.shape[1:]))


def _owners(loop: ClosedLoop, channel: str) -> np.ndarray:
    """The agent each entry of the channel belongs to."""
    game = loop.game
    sizes = np.asarray(game.action_sizes)
    if channel == "communication":
        return np.repeat(np.arange(game.num_agents), message_size(loop))
    return np.repeat(np.arange(game.num_agents), sizes)


def check_noise(noise, loop: ClosedLoop) -> None:
    """Host-side checks of `noise` against the loop: its type, the shape of every
    intensity, and that communication noise has a graph to act on."""
    if not isinstance(noise, Noise):
        raise TypeError(
            "`noise` must be a `nejax.Noise` (e.g. `nejax.Noise(gradient=0.1)`) or "
            f"None, got {type(noise).__name__}."
        )
    game = loop.game
    for channel in CHANNELS:
        value = getattr(noise, channel)
        if value is None:
            continue
        where = f"`noise.{channel}`"
        d = channel_size(loop, channel)
        shape = tuple(value.shape)
        if channel == "communication" and loop.graph is None:
            raise ValueError(
                f"{where}: communication noise acts on the estimates exchanged over "
                "the graph, and full information (`graph=None`) exchanges none; drop "
                "it or pass a `graph`."
            )
        if channel == "communication" and message_size(loop) == 0:
            raise ValueError(
                f"{where}: `{type(loop.agents).__name__}` broadcasts nothing, so there "
                "is no communication to make noisy; drop it."
            )
        if len(shape) == 1 and shape[0] != game.num_agents:
            raise ValueError(
                f"{where} as a 1-d array holds one intensity per agent: it needs "
                f"{game.num_agents} entries, got {shape[0]}."
            )
        if len(shape) == 2 and (shape[0] != d or shape[1] < 1):
            rows = "N n" if channel == "communication" else "n"
            raise ValueError(
                f"{where} as a matrix maps k independent Wiener processes to the "
                f"channel's {rows} = {d} entries: it needs shape ({d}, k) with k >= 1, "
                f"got {shape}."
            )


def channel_matrix(noise: Noise, channel: str, loop: ClosedLoop) -> Optional[Array]:
    """The channel's noise as a matrix $\\Sigma_c$ of shape `(d, k)`: the noise is
    $\\Sigma_c\\,dW$ with $W$ a standard `k`-dimensional Wiener process."""
    value = getattr(noise, channel)
    if value is None:
        return None
    d = channel_size(loop, channel)
    if value.ndim == 0:
        return value * jnp.eye(d, dtype=value.dtype)
    if value.ndim == 1:
        return jnp.diag(value[_owners(loop, channel)])
    return value


def noise_size(noise: Optional[Noise], loop: ClosedLoop) -> int:
    """The dimension `k` of the Wiener process driving every channel together."""
    if noise is None:
        return 0
    total = 0
    for channel in noise.channels:
        value = getattr(noise, channel)
        total += value.shape[1] if value.ndim == 2 else channel_size(loop, channel)
    return total


# The linear maps from each channel's noise to the derivative of the state.


def top_injection(loop: ClosedLoop, padded: Array, template: LoopState) -> LoopState:
    """The derivative of the state when `padded` (shape `(N, m)`) is added to every
    agent's top derivative $x_i^{(r_i)} = u_i + d_i$ (zero elsewhere): how a
    disturbance or an actuation noise enters."""
    _, _, top_sel, _ = loop._order_structure()
    z = jnp.asarray(top_sel)[:, :, None] * padded[:, None, :]
    zero = jax.tree_util.tree_map(jnp.zeros_like, template)
    return eqx.tree_at(lambda s: (s.actions, s.derivatives), zero, (z[:, 0], z[:, 1:]))


def channel_response(
    loop: ClosedLoop, channel: str, eta: Array, template: LoopState, t=0.0
) -> LoopState:
    """The derivative of the state caused by the channel's noise value `eta` (a
    vector of `channel_size` entries): the closed loop's vector field is affine in
    the noise where it enters (`ClosedLoop.vector_field`'s `perturbation`), so this is
    its derivative in that direction, by `jax.jvp`, for any law."""
    zero = jnp.zeros_like(eta)

    def field(e):
        return loop.vector_field(t, template, perturbation={channel: _shaped(loop, channel, e)})

    return jax.jvp(field, (zero,), (eta,))[1]


def _shaped(loop: ClosedLoop, channel: str, eta: Array) -> Array:
    if channel != "communication":
        return eta
    return eta.reshape((loop.game.num_agents, -1))


def diffusion_matrix(loop: ClosedLoop, noise: Noise, template: LoopState, t=0.0) -> Array:
    """$G$ of shape `(d, k)`: the noisy closed loop is $dy = f(y)\\,dt + G\\,dW$ on the
    flattened state $y$ (`jax.flatten_util.ravel_pytree` of `template`'s structure),
    at time `t` (it changes with the graph of a time-varying network)."""
    blocks = []
    for channel in noise.channels:
        sigma = channel_matrix(noise, channel, loop)

        def column(eta, channel=channel):
            return ravel_pytree(channel_response(loop, channel, eta, template, t))[0]

        blocks.append(jax.vmap(column, in_axes=1, out_axes=1)(sigma))
    return jnp.concatenate(blocks, axis=1)
