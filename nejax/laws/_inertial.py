"""An inertial pseudo-gradient law: heavy ball, or Nesterov's damping, in full
information. Written only with nejax's public names."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import nejax as nx


class InertialGradient(nx.AbstractLaw):
    """Inertial (second-order) pseudo-gradient play: every agent's action obeys

    $$\\ddot x_i + \\beta(t)\\,\\dot x_i + \\nabla_i J_i(x) = 0,$$

    with constant damping $\\beta(t) = \\beta$ (the heavy ball with friction) or
    Nesterov's vanishing damping $\\beta(t) = r / (t + t_0)$, the continuous limit of
    Nesterov's accelerated gradient (Su, Boyd and Candès). Full information: agent
    $i$ measures $\\nabla_i J_i$ at the actions played.

    On a quadratic game with pseudo-gradient $F(x) = G x + c$ the loop is linear.
    With constant damping an eigenvalue $\\lambda = a + i b$ of $G$ gives the modes
    $s^2 + \\beta s + \\lambda = 0$, stable if and only if $a > 0$ and
    $b^2 < \\beta^2 a$: complex eigenvalues need enough friction, where first-order
    gradient play needs only $a > 0$. With Nesterov's damping, J. Paek, *Bessel
    Function Analysis of Nesterov's ODE in N-Player Quadratic Games*, arXiv:2602.16982
    (2026), shows that the equilibrium is unstable whenever an eigenvalue of $G$ lies
    off the non-negative real axis, and that for a diagonalizable $G$ with positive
    real eigenvalues the error decays like $t^{-3/2}$ (for $r = 3$).

    **Arguments:**

    - `plant`: a `nejax.Plant` of order-1 agents (the law's state is the velocity
      $p_i = \\dot x_i$, the input $u_i = p_i$) or order-2 agents (no state of its own,
      $u_i = -\\beta \\dot x_i - \\nabla_i J_i$).
    - `damping`: $\\beta > 0$ (constant) or $r > 0$ (Nesterov).
    - `nesterov`: `False` (default) for constant damping, `True` for $r / (t + t_0)$.
    - `t0`: the shift $t_0 > 0$ of Nesterov's damping (the ODE is singular at 0).

    Its initial state is the velocity `law0` (default zero). `tune` tunes
    $\\log\\beta$ (every value admissible).
    """

    plant: nx.Plant
    log_damping: jax.Array
    t0: jax.Array
    nesterov: bool = eqx.field(static=True)

    def __init__(
        self, plant: nx.Plant, *, damping: float = 1.0, nesterov: bool = False, t0: float = 1.0
    ):
        if not isinstance(plant, nx.Plant):
            raise TypeError(
                f"InertialGradient: `plant` must be a `nejax.Plant`, got {type(plant).__name__}."
            )
        if any(r not in (1, 2) for r in plant.orders):
            raise ValueError(
                f"InertialGradient: the agents must be of order 1 or 2, got orders {plant.orders}."
            )
        for name, value in (("damping", damping), ("t0", t0)):
            if not (np.ndim(value) == 0 and np.isfinite(value) and value > 0):
                raise ValueError(f"InertialGradient: `{name}` must be a number > 0, got {value!r}.")
        self.plant = plant
        self.log_damping = jnp.log(jnp.asarray(float(damping)))
        self.t0 = jnp.asarray(float(t0))
        self.nesterov = bool(nesterov)

    @property
    def autonomous(self) -> bool:
        """Constant damping is autonomous; Nesterov's depends on time."""
        return not self.nesterov

    def init(self, ctx, plant, given: Any):
        if ctx.partial_information:
            raise ValueError("InertialGradient is a full-information law: pass `graph=None`.")
        if given is None:
            return jnp.zeros_like(plant.actions)
        return jnp.asarray(given, plant.actions.dtype).reshape(plant.actions.shape)

    def evaluation_points(self, ctx, t, state, plant, received, profile):
        return jnp.broadcast_to(profile, (ctx.num_agents, ctx.num_actions))

    def rhs(self, ctx, t, state, plant, measured, received):
        # Order 1: the state is the velocity and the input; order 2: the plant's own
        # velocity, and the input is the acceleration (the state stays zero).
        first = np.asarray(self.plant.orders)[:, None] == 1
        beta = jnp.exp(self.log_damping)
        if self.nesterov:
            beta = beta / (t + self.t0)
        plant_velocity = plant.derivatives[:, 0] if plant.derivatives.shape[1] else state
        velocity = jnp.where(first, state, plant_velocity)
        acceleration = -beta * velocity - measured.gradient
        return jnp.where(first, acceleration, 0.0), jnp.where(first, state, acceleration)

    def equilibrium(self, ctx, x_star):
        return jnp.zeros_like(x_star)

    def parameters(self):
        return self.log_damping

    def with_parameters(self, params):
        return eqx.tree_at(lambda law: law.log_damping, self, params)
