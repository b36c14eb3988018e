"""Disturbance-model mismatch (`plant_disturbance`): the simulated steady state of the
NE error under a disturbance the agents do not model is the closed form of
`nejax.frequency_response`, for tones (off the model's frequency, or modelled: then
rejected exactly) and for a drifting bias; a callable d(t) is the exosystem it
describes; `montecarlo` runs the same loop.

The closed form: a tone $d(t) = \\mathrm{Re}(a e^{j\\omega t})$ leaves
$x(t) - x^* = \\mathrm{Re}(H(j\\omega) a e^{j\\omega t})$ once the transients
($e^{-0.4 t}$ at the slowest here) have died out; a ramp $d = c\\,t$ on a loop whose
internal model holds constants leaves the constant $H'(0) c$, with $H'(0)$ the limit of
$H(j\\varepsilon) / (j\\varepsilon)$. Tolerances are relative to the amplitude and far
below any plausible modelling error (the tones here give errors of 0.01 to 0.3).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_noise import heterogeneous_loop

import nejax as nx


SENSOR = nx.scenarios.sensor_network(1, "full")
SENSOR_AGENTS = SENSOR.agents["internal_model"]  # internal model of a constant


def tone_amplitude(w0):
    """The complex amplitudes $a_k = c_k - j s_k$ of $d_k = c_k(t)$ for exosystem
    states $(c_k, s_k)$ of `sinusoid` (per component), in flat profile order."""
    w = np.asarray(w0).reshape(w0.shape[:-1] + (-1, 2))
    return (w[..., 0] - 1j * w[..., 1]).reshape(w0.shape[:-2] + (-1,))


def test_montecarlo_final_errors_are_the_frequency_response():
    # The sensor robots model a constant disturbance; a tone at omega = 0.7 of random
    # amplitude and phase (per robot and axis) acts instead.
    omega, t1 = 0.7, 30.0
    fr = nx.frequency_response(SENSOR.game, SENSOR_AGENTS, None, [omega, 0.0], x_star=SENSOR.x_star)
    assert fr.exact and bool(fr.stable)
    assert np.max(np.abs(np.asarray(fr.H[1]))) < 1e-12  # constants are rejected
    W = nx.Box(-np.ones((5, 4)), np.ones((5, 4)))
    result = nx.montecarlo(
        SENSOR.game, SENSOR_AGENTS, W, 6, t1=t1, num_saves=31, key=jax.random.PRNGKey(0),
        plant_disturbance=nx.disturbance.sinusoid(omega, 2), x0=SENSOR.x0,
        xi0=SENSOR.xi0, x_star=SENSOR.x_star, rtol=1e-10, atol=1e-10, progress=False,
    )
    assert result.method == "vmap" and list(result.status) == ["successful"] * 6
    c = tone_amplitude(result.w0) @ np.asarray(fr.H[0]).T  # x - x* = Re(c e^{j w t})
    predicted = np.real(c * np.exp(1j * omega * t1))
    final = result.final_actions.reshape(6, -1) - np.asarray(SENSOR.x_star).reshape(-1)
    np.testing.assert_allclose(final, predicted, atol=1e-8 * np.abs(c).max())
    assert np.abs(c).max() > 0.05  # the tone is not rejected: a real test


def test_an_off_frequency_tone_leaves_the_frequency_response_and_a_modelled_one_none():
    # Heterogeneous loop in partial information: agent 0 models a bias and two tones;
    # its first tone really runs 3 % fast. The other agents' disturbances are modelled.
    game, agents, graph, _, _, x_star = heterogeneous_loop()
    exo = agents.exosystem(0)
    S = np.array(exo.S)  # blkdiag(0, rot(omega_1), rot(omega_2))
    omega = float(S[1, 2])
    S[1:3, 1:3] *= 1.03
    true = nx.disturbance.Exosystem(S, exo.D)
    plant = [true, agents.exosystem(1), agents.exosystem(2)]
    rng = np.random.default_rng(5)
    w0 = [rng.normal(size=5), rng.normal(size=4), rng.normal(size=1)]
    fr = nx.frequency_response(game, agents, graph, [1.03 * omega, omega], x_star=x_star)
    assert bool(fr.stable)
    # The internal-model principle: the modelled tone is rejected on agent 0's input.
    assert np.max(np.abs(np.asarray(fr.H[1])[:, 0])) < 1e-10
    period = 2 * np.pi / (1.03 * omega)
    t1 = 60.0 + 3 * period
    ts = np.linspace(t1 - 3 * period, t1, 301)
    sol = nx.simulate(
        game, agents, t1=t1, graph=graph, ts=ts, w0=w0, x_star=x_star,
        plant_disturbance=plant, rtol=1e-11, atol=1e-11,
    )
    assert sol.status == "successful"
    # Only agent 0's mismatched tone is left: d_0 = c(t) of its (c, s) pair.
    a = np.zeros(4, complex)
    a[0] = w0[0][1] - 1j * w0[0][2]
    c = np.asarray(fr.amplitude(a))[0]
    predicted = np.real(c[None, :] * np.exp(1j * 1.03 * omega * ts)[:, None])
    error = np.asarray(sol.actions) - np.asarray(x_star)
    np.testing.assert_allclose(error, predicted, atol=1e-7 * np.abs(c).max())
    assert np.abs(c).max() > 1e-3
    # The largest NE error over three periods sampled 100 times each: just below the
    # peak of the closed form (by the curvature at the peak, (2 pi / 100)^2 / 8).
    peak, sampled = float(fr.peak_ne_error(a)[0]), float(np.max(np.asarray(sol.ne_error)))
    assert 0.0 <= peak - sampled <= 1e-3 * peak


def test_a_drifting_bias_leaves_a_constant_error_and_a_callable_is_its_exosystem():
    # d_i = b_i + c_i t (S a Jordan block), which the constant model cannot reject.
    ramp = nx.disturbance.Exosystem([[0.0, 1.0], [0.0, 0.0]], [[1.0, 0.0]])
    drift = nx.disturbance.Exosystem(np.kron(np.eye(2), ramp.S), np.kron(np.eye(2), ramp.D))
    rng = np.random.default_rng(2)
    w0 = rng.normal(size=(5, 4)) * 0.3
    sol = nx.simulate(
        SENSOR.game, SENSOR_AGENTS, t1=40.0, num_saves=41, x0=SENSOR.x0, xi0=SENSOR.xi0,
        w0=w0, x_star=SENSOR.x_star, plant_disturbance=drift, rtol=1e-11, atol=1e-11,
    )
    slope = w0.reshape(5, 2, 2)[..., 1].reshape(-1)
    eps = 1e-6
    fr = nx.frequency_response(SENSOR.game, SENSOR_AGENTS, None, [eps, 0.0], x_star=SENSOR.x_star)
    limit = np.real(np.asarray(fr.H[0]) / (1j * eps)) @ slope
    final = np.asarray(sol.actions[-1]).reshape(-1) - np.asarray(SENSOR.x_star).reshape(-1)
    np.testing.assert_allclose(final, limit, atol=1e-6 * np.abs(limit).max())
    np.testing.assert_allclose(np.asarray(sol.disturbance[-1, :, 0]), w0[:, 0] + 40.0 * w0[:, 1], rtol=1e-12)
    # The same disturbance as a callable d(t).
    b = w0.reshape(5, 2, 2)[..., 0]
    c = w0.reshape(5, 2, 2)[..., 1]
    again = nx.simulate(
        SENSOR.game, SENSOR_AGENTS, t1=40.0, num_saves=41, x0=SENSOR.x0, xi0=SENSOR.xi0,
        x_star=SENSOR.x_star, plant_disturbance=lambda t: jnp.asarray(b) + jnp.asarray(c) * t,
        rtol=1e-11, atol=1e-11,
    )
    np.testing.assert_allclose(np.asarray(again.actions), np.asarray(sol.actions), atol=1e-8)
    assert again.exosystem.shape == (41, 5, 0)


def test_montecarlo_checkpoints_cover_the_plant_disturbance(tmp_path):
    from montecarlo_helpers import TINY_AGENTS, TINY_GAME, TINY_X_STAR

    def run(amplitude):
        return nx.montecarlo(
            TINY_GAME, TINY_AGENTS, None, 2, t1=2.0, num_saves=11, x_star=TINY_X_STAR,
            plant_disturbance=lambda t: amplitude * jnp.sin(t) * jnp.ones((2, 1)),
            checkpoint=tmp_path, progress=False,
        )

    first = run(0.1)
    assert first.method == "vmap" and first.w0.shape == (2, 2, 0)
    assert np.array_equal(run(0.1).final_ne_error, first.final_ne_error)  # resumed
    with pytest.raises(nx.CheckpointError):
        run(0.2)  # another d(t): another run
