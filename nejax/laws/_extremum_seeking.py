"""Payoff-based Nash equilibrium seeking by extremum seeking (Frihauf, Krstić and
Başar). Written only with nejax's public names."""

from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import nejax as nx


class ExtremumSeeking(nx.AbstractLaw):
    """Nash equilibrium seeking from payoff measurements only: P. Frihauf, M. Krstić
    and T. Başar, *Nash Equilibrium Seeking in Noncooperative Games*, IEEE
    Transactions on Automatic Control 57(5), 2012, pp. 1192-1207.

    Agent $i$ knows nothing of the game: it measures its own cost $J_i$ at the actions
    played, perturbs its action with a sinusoidal dither and demodulates:

    $$x_i = \\hat x_i + a_i \\sin(\\omega_i t), \\qquad
    \\dot{\\hat x}_i = -k_i \\sin(\\omega_i t)\\,(J_i(x) - \\eta_i), \\qquad
    \\dot\\eta_i = h\\,(J_i(x) - \\eta_i),$$

    $\\eta_i$ a washout (high-pass) filter that removes the mean of $J_i$: without it
    the demodulated mean leaves a ripple of size $k_i J_i / \\omega_i$ in the
    estimate, whatever $a_i$ (the averaged dynamics are the same). With distinct frequencies and no resonances
    ($\\omega_i \\neq \\omega_j$, $2\\omega_i \\neq \\omega_j$,
    $\\omega_i \\neq \\omega_j + \\omega_k$, ...), averaging over the dither gives, for a
    quadratic game, exactly

    $$\\dot{\\hat x}_i = -\\frac{k_i a_i}{2} \\nabla_i J_i(\\hat x),$$

    so $\\hat x$ converges to the Nash equilibrium $x^*$ at the rate of the averaged
    system (the slowest eigenvalue of $-\\mathrm{diag}(k_i a_i / 2)\\,G$), and the
    actions played settle around it, in a neighbourhood of size $O(a)$ in
    $\\|x - x^*\\|$: their mean square is $\\sum_i a_i^2 / 2$ plus the estimate's
    ripple, i.e. $O(a^2)$ (the paper's Theorem 1, for quadratic games).

    The agents are single integrators (`nejax.Plant` of order 1, scalar actions):
    the law's input is $u_i = \\dot{\\hat x}_i + a_i\\omega_i\\cos(\\omega_i t)$, and its
    state is $(\\hat x_i, \\eta_i)$, starting at $\\hat x_i(0) = x_i(0)$ and
    $\\eta_i(0) = $ `law0` (default 0).

    **Arguments:**

    - `plant`: the agents' `nejax.Plant` (order 1).
    - `amplitudes`, `frequencies`, `gains`: $a_i$, $\\omega_i$, $k_i$, one per agent.
    - `washout`: $h \\ge 0$ (0: no filter).

    `tune` tunes $\\log k_i$.
    """

    plant: nx.Plant
    amplitudes: jax.Array
    frequencies: jax.Array
    log_gains: jax.Array
    washout: jax.Array
    measures: ClassVar[tuple[str, ...]] = ("cost",)
    autonomous: ClassVar[bool] = False

    def __init__(self, plant, *, amplitudes, frequencies, gains, washout: float = 0.0):
        if not isinstance(plant, nx.Plant):
            raise TypeError(
                f"ExtremumSeeking: `plant` must be a `nejax.Plant`, got {type(plant).__name__}."
            )
        if any(r != 1 for r in plant.orders):
            raise ValueError(
                f"ExtremumSeeking: the agents must be single integrators (order 1), got {plant.orders}."
            )
        values = {}
        for name, value in (("amplitudes", amplitudes), ("frequencies", frequencies), ("gains", gains)):
            array = np.asarray(value, float).reshape(-1)
            if not (np.all(np.isfinite(array)) and np.all(array > 0)):
                raise ValueError(f"ExtremumSeeking: `{name}` must be positive numbers, got {array}.")
            values[name] = array
        sizes = {a.size for a in values.values()}
        if len(sizes) != 1:
            raise ValueError(
                "ExtremumSeeking: `amplitudes`, `frequencies` and `gains` need one value "
                f"per agent each, got sizes {[a.size for a in values.values()]}."
            )
        if len(set(np.round(values["frequencies"], 12))) != values["frequencies"].size:
            raise ValueError(
                f"ExtremumSeeking: the `frequencies` must be distinct, got {values['frequencies']}."
            )
        if not (np.isfinite(washout) and washout >= 0):
            raise ValueError(f"ExtremumSeeking: `washout` must be >= 0, got {washout}.")
        self.plant = plant
        self.amplitudes = jnp.asarray(values["amplitudes"])
        self.frequencies = jnp.asarray(values["frequencies"])
        self.log_gains = jnp.log(jnp.asarray(values["gains"]))
        self.washout = jnp.asarray(float(washout))

    def _dither(self, t):
        return self.amplitudes * jnp.sin(self.frequencies * t)

    def init(self, ctx, plant, given: Any):
        if ctx.game.max_action_size != 1 or self.amplitudes.shape[0] != ctx.num_agents:
            raise ValueError(
                f"ExtremumSeeking needs scalar actions and one amplitude, frequency and "
                f"gain per agent ({ctx.num_agents}), got {self.amplitudes.shape[0]} for "
                f"actions of size {ctx.game.max_action_size}."
            )
        estimate = plant.actions[:, 0] - self._dither(0.0)
        eta = jnp.zeros_like(estimate) if given is None else jnp.asarray(given, estimate.dtype)
        return estimate, eta

    def evaluation_points(self, ctx, t, state, plant, received, profile):
        # A payoff: each agent measures its cost at the actions actually played.
        return jnp.broadcast_to(profile, (ctx.num_agents, ctx.num_actions))

    def rhs(self, ctx, t, state, plant, measured, received):
        _, eta = state
        demodulated = jnp.sin(self.frequencies * t) * (measured.cost - eta)
        estimate_dot = -jnp.exp(self.log_gains) * demodulated
        eta_dot = self.washout * (measured.cost - eta)
        dither_dot = self.amplitudes * self.frequencies * jnp.cos(self.frequencies * t)
        return (estimate_dot, eta_dot), (estimate_dot + dither_dot)[:, None]

    def equilibrium(self, ctx, x_star):
        # Time-varying: no equilibrium; the averaged system's is x_hat = x*.
        return x_star[:, 0], jnp.zeros_like(x_star[:, 0])

    def parameters(self):
        return self.log_gains

    def with_parameters(self, params):
        return eqx.tree_at(lambda law: law.log_gains, self, params)

    def averaged_rate(self, jacobian) -> float:
        """The decay rate of the averaged system at a pseudo-gradient Jacobian $G$
        (a numpy `(n, n)` array): the largest real part of the eigenvalues of
        $-\\mathrm{diag}(k_i a_i / 2) G$ (negative when it converges)."""
        scale = np.asarray(jnp.exp(self.log_gains) * self.amplitudes) / 2.0
        return float(np.max(np.linalg.eigvals(-scale[:, None] * np.asarray(jacobian)).real))
