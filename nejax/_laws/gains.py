"""The admissible parameterisation of the gains that `tune` optimises: every value of
the unconstrained parameters gives agents whose observer matrix $S_i - K_i D_i$ is
Hurwitz and whose prediction polynomial $c_{r-1}s^{r-1} + \\dots + c_1 s + 1$ is
Hurwitz with $c_{r-1} > 0$, so no optimiser step can leave the set where the paper's
convergence argument holds and nothing is clipped after the fact."""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import validate as check
from .._core.custom_types import Array, Float
from .._games.disturbance import Exosystem, observer_gain
from .agent import Agents
from .law import NotTunable


class GainParameters(eqx.Module):
    """Unconstrained parameters of the agents' tunable gains.

    - `observer`: shape `(N, q)`, or `None` when the observer is not tuned. Agent
      `i`'s observer poles, the spectrum of $S_i - K_i D_i$, are
      $p_{ik} = -\\epsilon - \\mathrm{softplus}(\\theta_{ik})$, $k < q_i$ (real and
      strictly stable), and $K_i$ is placed on them by
      `nejax.disturbance.observer_gain`.
    - `prediction`: shape `(N, r_max - 1)`, or `None`. Agent `i` of order $r_i \\geq 2$
      has prediction polynomial $\\prod_{k < r_i - 1}(1 + \\tau_{ik} s)$ with time
      constants $\\tau_{ik} = \\epsilon + \\mathrm{softplus}(\\beta_{ik})$: Hurwitz, constant
      term 1 and $c_{r-1} = \\prod_k \\tau_{ik} > 0$. For order 2 this is
      $b_i = \\epsilon + \\mathrm{softplus}(\\beta_i)$.
    - `margin`: $\\epsilon > 0$ (static).

    Entries beyond an agent's $q_i$ or $r_i - 1$ are unused (zero gradient). Build one
    from agents with `gain_parameters` and map it back with `agents_from_gains`.
    """

    observer: Optional[Float[Array, "agents q"]]
    prediction: Optional[Float[Array, "agents order_minus_one"]]
    margin: float = eqx.field(static=True)


def _softplus_inverse(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, float)
    return np.where(y > 30.0, y, np.log(np.expm1(np.minimum(y, 30.0))))


def _real_spectrum(monic: np.ndarray, roots: np.ndarray) -> bool:
    """Whether the monic polynomial with these computed roots has real roots only.

    Repeated real roots come back from `eigvals`/`roots` as complex clusters, so
    compare the polynomial with the one of the roots' real parts instead of testing
    the imaginary parts.
    """
    rebuilt = np.poly(roots.real)
    scale = np.maximum(1.0, np.abs(monic))
    return bool(np.all(np.abs(rebuilt - np.real(monic)) <= 1e-7 * scale))


def gain_parameters(
    agents: Agents,
    num_agents: Optional[int] = None,
    *,
    observer: bool = True,
    prediction: bool = True,
    margin: float = 1e-3,
) -> GainParameters:
    """The `GainParameters` that reproduce the gains of `agents`.

    **Arguments:**

    - `agents`: the starting agents (concrete arrays).
    - `num_agents`: broadcast shared `agents` to this many agents first, so that every
      agent gets its own gains (default: `agents.num_agents`).
    - `observer`, `prediction`: which gains to parameterise (`False` keeps them fixed).
    - `margin`: $\\epsilon$; every pole stays left of $-\\epsilon$ and every prediction
      time constant above $\\epsilon$.

    **Returns:** a `GainParameters`.

    The observer poles are the eigenvalues of $S_i - K_i D_i$, which must be real: the
    parameterisation covers real observer spectra only (start from
    `Agents(observer_poles=[...])` with real poles). With a single-output exosystem, or
    a gain built from `observer_poles`, `agents_from_gains` gives back exactly the
    starting $K_i$; a multi-output $K_i$ given directly is replaced by the
    pole-placement gain with the same spectrum.
    """
    if not isinstance(agents, Agents):
        raise ValueError(
            f"`agents` must be a `nejax.Agents`, got {type(agents).__name__}."
        )
    margin = float(margin)
    if not margin > 0:
        raise ValueError(f"`margin` must be positive, got {margin}.")
    if num_agents is not None:
        agents = agents.broadcast(int(num_agents))
    n_a = agents.num_agents
    obs = None
    if observer and agents.internal_model and agents.exosystem_size > 0:
        obs = np.zeros((n_a, agents.exosystem_size))
        for i in range(n_a):
            exo = agents.exosystem(i)
            if exo is None:
                continue
            q, n = agents.exosystem_sizes[i], agents.disturbance_dims[i]
            A = np.asarray(exo.S) - np.asarray(agents.K[i, :q, :n]) @ np.asarray(exo.D)
            poles = np.linalg.eigvals(A)
            if not _real_spectrum(np.poly(A), poles):
                raise ValueError(
                    f"agent {i}: the observer poles sigma(S - K D) = {poles} are complex; "
                    "`tune` parameterises real observer poles. Start from "
                    "`Agents(observer_poles=[...])` with real poles."
                )
            depth = -poles.real - margin
            if np.any(depth <= 0):
                raise ValueError(
                    f"agent {i}: the observer poles {poles.real} must lie left of "
                    f"-`margin` = {-margin}; choose faster starting poles or a smaller "
                    "`margin`."
                )
            obs[i, :q] = _softplus_inverse(np.sort(depth))
        obs = jnp.asarray(obs)
    pred = None
    if prediction and agents.max_order >= 2:
        pred = np.zeros((n_a, agents.max_order - 1))
        for i, r in enumerate(agents.orders):
            if r < 2:
                continue
            c = np.asarray(agents.coefficients[i, : r - 1])
            poly = np.concatenate([c[::-1], [1.0]])
            roots = np.roots(poly)
            if not _real_spectrum(poly / poly[0], roots):
                raise ValueError(
                    f"agent {i}: the prediction polynomial with coefficients {c} has "
                    f"complex roots {roots}; `tune` parameterises products of real "
                    "stable factors (1 + tau s). Start from real-rooted coefficients, "
                    "e.g. the default (s + 1)^(r - 1)."
                )
            tau = np.sort(-1.0 / roots.real) - margin
            if np.any(tau <= 0):
                raise ValueError(
                    f"agent {i}: the prediction time constants {tau + margin} must "
                    f"exceed `margin` = {margin}; use a smaller `margin`."
                )
            pred[i, : r - 1] = _softplus_inverse(tau)
        pred = jnp.asarray(pred)
    if obs is None and pred is None:
        raise ValueError(
            "`agents` have no tunable gains: tuning needs an internal model with a "
            "`disturbance` (observer gains) or agents of order >= 2 (prediction gains)."
        )
    return GainParameters(observer=obs, prediction=pred, margin=margin)


def observer_poles(params: GainParameters) -> Float[Array, "agents q"]:
    """The observer poles $-\\epsilon - \\mathrm{softplus}(\\theta)$ (padded entries unused)."""
    return -params.margin - jax.nn.softplus(params.observer)


def _groups(keys) -> dict:
    out: dict = {}
    for i, k in enumerate(keys):
        out.setdefault(k, []).append(i)
    return out


def agents_from_gains(params: GainParameters, agents: Agents) -> Agents:
    """`agents` with the gains of `params` (differentiable in `params`).

    **Arguments:**

    - `params`: a `GainParameters`, e.g. from `gain_parameters(agents, N)`.
    - `agents`: the template agents, with one entry per agent (shared agents are
      broadcast to the parameters' number of agents).

    **Returns:** the `Agents` with tuned `K` and `coefficients`; every value of
    `params` gives a Hurwitz $S_i - K_i D_i$ and a Hurwitz prediction polynomial.
    Agents with the same exosystem size (or order) are placed together under one
    `vmap`.
    """
    if not isinstance(agents, Agents):  # another law: its own parameterisation
        return agents.with_parameters(params)
    leaves = [x for x in (params.observer, params.prediction) if x is not None]
    if not leaves:
        raise ValueError("`params` holds no gains (both fields are None).")
    return _agents_from_gains(params, agents.broadcast(leaves[0].shape[0]))


def law_parameters(law, num_agents: int, *, observer: bool, prediction: bool, margin: float):
    """What `tune` tunes of a law: the paper's `GainParameters` (`gain_parameters`),
    another law's `AbstractLaw.parameters()`."""
    if isinstance(law, Agents):
        return gain_parameters(
            law, num_agents, observer=observer, prediction=prediction, margin=margin
        )
    try:
        return law.parameters()
    except NotTunable as error:
        raise ValueError(str(error)) from None


def broadcast_law(law, num_agents: int):
    """The paper's `Agents` broadcast to `num_agents` (one entry each); another law
    as it is (its plant is broadcast by `ClosedLoop`)."""
    return law.broadcast(num_agents) if isinstance(law, Agents) else law


def _agents_from_gains(params: GainParameters, agents: Agents) -> Agents:
    if check.is_traced((params, agents)):
        return traced_agents_from_gains(params, agents)
    return _host_agents_from_gains(params, agents)


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, x)


def _host_agents_from_gains(params: GainParameters, agents: Agents) -> Agents:
    """`traced_agents_from_gains` in numpy, on the host (no compiled call): the same
    poles and time constants, `observer_gain`'s numpy pole placement, the same
    polynomial products (`tests/test_tune.py` checks the two agree)."""
    n_a = agents.num_agents
    dtype = agents.K.dtype
    K, coefficients = np.array(agents.K), np.array(agents.coefficients)
    if params.observer is not None:
        _check_gain_shape("observer", params.observer, (n_a, agents.exosystem_size))
        poles = -params.margin - _softplus(np.asarray(params.observer))
        for i in range(n_a):
            q, n = agents.exosystem_sizes[i], agents.disturbance_dims[i]
            if q > 0:
                exo = Exosystem(np.asarray(agents.S[i, :q, :q]), np.asarray(agents.D[i, :n, :q]))
                K[i, :q, :n] = np.asarray(observer_gain(exo, poles[i, :q]))
    if params.prediction is not None:
        _check_gain_shape("prediction", params.prediction, (n_a, agents.max_order - 1))
        tau = params.margin + _softplus(np.asarray(params.prediction))
        for i, r in enumerate(agents.orders):
            poly = np.ones(1)
            for k in range(r - 1):  # prod_k (1 + tau_k s), lowest power first
                poly = np.concatenate([poly, [0.0]]) + np.concatenate([[0.0], poly]) * tau[i, k]
            coefficients[i, : r - 1] = poly[1:]
    return eqx.tree_at(
        lambda a: (a.K, a.coefficients),
        agents,
        (check.to_device(K, dtype), check.to_device(coefficients, dtype)),
    )


def _check_gain_shape(name: str, value, want: tuple) -> None:
    if value.shape != want:
        raise ValueError(
            f"`params.{name}` has shape {value.shape}, but the agents need {want}; "
            "build it with `gain_parameters`."
        )


def traced_agents_from_gains(params: GainParameters, agents: Agents) -> Agents:
    """`agents_from_gains` without a compiled call (inside a traced function)."""
    if not isinstance(agents, Agents):
        return agents.with_parameters(params)
    n_a = agents.num_agents
    dtype = agents.K.dtype
    K, coefficients = agents.K, agents.coefficients
    if params.observer is not None:
        _check_gain_shape("observer", params.observer, (n_a, agents.exosystem_size))
        poles = observer_poles(params)
        keys = [
            (q, n) if q > 0 else None
            for q, n in zip(agents.exosystem_sizes, agents.disturbance_dims)
        ]
        for key, idx in _groups(keys).items():
            if key is None:
                continue
            q, n = key
            idx = np.asarray(idx)

            def place(S, D, p):
                return observer_gain(Exosystem(S, D), p)

            gains = jax.vmap(place)(
                agents.S[idx, :q, :q], agents.D[idx, :n, :q], poles[idx, :q]
            ).astype(dtype)
            K = K.at[idx, :q, :n].set(gains)
    if params.prediction is not None:
        _check_gain_shape("prediction", params.prediction, (n_a, agents.max_order - 1))
        tau = params.margin + jax.nn.softplus(params.prediction)
        for r, idx in _groups(agents.orders).items():
            if r < 2:
                continue
            idx = np.asarray(idx)
            # prod_k (1 + tau_k s): coefficients of s^1..s^(r-1), built by convolution.
            poly = jnp.ones((len(idx), 1), dtype)
            for k in range(r - 1):
                t = tau[idx, k][:, None]
                poly = jnp.concatenate([poly, jnp.zeros_like(poly[:, :1])], axis=1) + (
                    jnp.concatenate([jnp.zeros_like(poly[:, :1]), poly], axis=1) * t
                )
            coefficients = coefficients.at[idx, : r - 1].set(poly[:, 1:].astype(dtype))
    return eqx.tree_at(lambda a: (a.K, a.coefficients), agents, (K, coefficients))
