import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import nejax as nx
from nejax.disturbance import (
    bias_and_tones,
    constant,
    Exosystem,
    observer_gain,
    sinusoid,
)


def _sorted(z):
    z = np.asarray(z, complex)
    return z[np.lexsort((np.round(z.imag, 4), np.round(z.real, 4)))]


def _closed_loop_spectrum(exo, K):
    return _sorted(np.linalg.eigvals(np.asarray(exo.S - K @ exo.D)))


def test_constant_structure_and_gain():
    exo = constant(2)
    np.testing.assert_array_equal(exo.S, np.zeros((2, 2)))
    np.testing.assert_array_equal(exo.D, np.eye(2))
    assert exo.state_size == 2 and exo.output_size == 2
    K = observer_gain(exo, [-2.0, -2.0])
    np.testing.assert_allclose(K, 2 * np.eye(2), rtol=0, atol=1e-12)
    # Distinct poles on a constant disturbance: K = -diag(p).
    K = observer_gain(exo, [-1.0, -3.0])
    np.testing.assert_allclose(K, np.diag([1.0, 3.0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(observer_gain(constant(), [-0.5]), [[0.5]], atol=1e-12)


def test_osnr_exosystem_structure():
    omega = 2 * np.pi * 3
    exo = bias_and_tones([omega])
    S = np.zeros((3, 3))
    S[1, 2], S[2, 1] = omega, -omega
    np.testing.assert_array_equal(exo.S, S)
    np.testing.assert_array_equal(exo.D, [[1.0, 1.0, 0.0]])
    # Per component with dim = 2: block-diagonal copies.
    exo2 = bias_and_tones([1.0, 2.5], dim=2)
    assert exo2.S.shape == (10, 10) and exo2.D.shape == (2, 10)
    np.testing.assert_array_equal(exo2.D[0], [1, 1, 0, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(exo2.D[1], [0, 0, 0, 0, 0, 1, 1, 0, 1, 0])
    s = sinusoid(1.5)
    np.testing.assert_array_equal(s.S, [[0.0, 1.5], [-1.5, 0.0]])
    np.testing.assert_array_equal(s.D, [[1.0, 0.0]])


@pytest.mark.parametrize(
    "exo, poles",
    [
        (constant(2), [-2.0, -2.0]),
        (constant(3), [-1.0, -2.0, -0.5]),
        (sinusoid(1.3), [-1.0, -2.0]),
        (sinusoid(1.3), [-1.0 + 2.0j, -1.0 - 2.0j]),
        (sinusoid(0.7, dim=2), [-1.0, -2.0, -3.0, -4.0]),
        (sinusoid(0.7, dim=2), [-1.0 + 1.0j, -1.0 - 1.0j, -2.0 + 0.5j, -2.0 - 0.5j]),
        (sinusoid(0.7, dim=2), [-1.0, -1.0, -2.0 + 0.5j, -2.0 - 0.5j]),
        # The default of `Agents`: every pole at -1, more repeats than outputs.
        (sinusoid(0.7, dim=2), [-1.0, -1.0, -1.0, -1.0]),
        (bias_and_tones([1.0], dim=2), [-1.0] * 6),
        # A real pole sharing its real part with a pair; two pairs, two real poles.
        (bias_and_tones([1.0], dim=2), [-1.0, -1 + 0.5j, -1 - 0.5j, -2.0, -2 + 1j, -2 - 1j]),
        (bias_and_tones([2 * np.pi]), [-1.0, -2.0, -3.0]),
        (bias_and_tones([2 * np.pi]), [-1.5, -2.0 + 1.0j, -2.0 - 1.0j]),
        (bias_and_tones([1.0, 3.0]), [-1.0, -1.5, -2.0, -2.5, -3.0]),
        (bias_and_tones([1.0, 3.0]), [-1.0, -1.0 + 0.5j, -1.0 - 0.5j, -2.0 + 1j, -2.0 - 1j]),
    ],
)
def test_observer_gain_places_poles(exo, poles):
    K = observer_gain(exo, poles)
    assert K.shape == (exo.state_size, exo.output_size)
    assert np.isrealobj(np.asarray(K))
    want = _sorted(poles)
    # Repeated poles give a defective S - K D, whose eigenvalues are only accurate to
    # about sqrt(eps); its characteristic polynomial is exact either way.
    multiplicity = max(want.tolist().count(p) for p in want.tolist())
    atol = max(1e-9, 20 * np.finfo(float).eps ** (1 / multiplicity))
    np.testing.assert_allclose(_closed_loop_spectrum(exo, K), want, rtol=0, atol=atol)
    np.testing.assert_allclose(
        np.poly(np.asarray(exo.S - K @ exo.D)), np.real(np.poly(want)), rtol=1e-10, atol=1e-10
    )


def test_sinusoid_gain_closed_form():
    # S - K D = [[-k1, w], [-w - k2, 0]], char. poly s^2 + k1 s + w (w + k2).
    omega, p1, p2 = 1.3, -1.0, -2.5
    K = observer_gain(sinusoid(omega), [p1, p2])
    np.testing.assert_allclose(
        K, [[-(p1 + p2)], [p1 * p2 / omega - omega]], rtol=0, atol=1e-12
    )


def test_observer_gain_jit_and_grad():
    exo = bias_and_tones([2.0])
    poles = jnp.array([-1.0, -2.0, -3.0])
    K = observer_gain(exo, poles)
    np.testing.assert_allclose(
        jax.jit(lambda p: observer_gain(exo, p))(poles), K, rtol=0, atol=1e-12
    )
    # Complex poles under jit with one output.
    cpoles = jnp.array([-1.5 + 0j, -2.0 + 1.0j, -2.0 - 1.0j])
    np.testing.assert_allclose(
        jax.jit(lambda p: observer_gain(exo, p))(cpoles),
        observer_gain(exo, cpoles), rtol=0, atol=1e-12,
    )
    for e, p in [(exo, poles), (constant(2), jnp.array([-1.0, -3.0]))]:
        jac = jax.jit(jax.jacfwd(lambda p, e=e: observer_gain(e, p)))(p)
        h = 1e-6
        for k in range(p.shape[0]):
            dp = jnp.zeros_like(p).at[k].set(h)
            fd = (observer_gain(e, p + dp) - observer_gain(e, p - dp)) / (2 * h)
            np.testing.assert_allclose(jac[..., k], fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("omega, w0", [(2 * np.pi, (2.5, 0.0, 0.25)), (3.0, (1.0, -0.5, 0.7))])
def test_generated_disturbance_closed_form(omega, w0):
    exo = bias_and_tones([omega])
    ts = np.linspace(0.0, 3.0, 31)
    w0 = np.asarray(w0)
    d = np.array([(np.asarray(exo.D) @ scipy.linalg.expm(np.asarray(exo.S) * t) @ w0)[0] for t in ts])
    # w0 = (b, c, s): d(t) = b + c cos(wt) + s sin(wt); the pilot tone P0 [1 + m sin(wt)]
    # is w0 = (P0, 0, P0 m).
    want = w0[0] + w0[1] * np.cos(omega * ts) + w0[2] * np.sin(omega * ts)
    np.testing.assert_allclose(d, want, rtol=0, atol=1e-12)
    if w0[1] == 0.0:
        p0, m = w0[0], w0[2] / w0[0]
        np.testing.assert_allclose(d, p0 * (1 + m * np.sin(omega * ts)), atol=1e-12)


def test_custom_exosystem():
    # A marginally stable, observable pair given by hand.
    exo = Exosystem(np.array([[0.0, 1.0], [-4.0, 0.0]]), np.array([[1.0, 0.0]]))
    K = observer_gain(exo, [-1.0, -1.0])
    np.testing.assert_allclose(_closed_loop_spectrum(exo, K), [-1.0, -1.0], atol=1e-6)
    assert nx.disturbance.Exosystem is Exosystem


def test_disturbance_errors():
    with pytest.raises(ValueError, match="`S` must be a square"):
        Exosystem(np.zeros((2, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"`D` must have shape \(n_i, q\)"):
        Exosystem(np.zeros((2, 2)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="must be finite"):
        Exosystem(np.array([[np.nan]]), np.array([[1.0]]))
    with pytest.raises(ValueError, match="not observable"):
        Exosystem(np.zeros((2, 2)), np.array([[1.0, 0.0]]))
    with pytest.raises(ValueError, match="positive real part"):
        Exosystem(np.array([[0.5]]), np.array([[1.0]]))
    with pytest.raises(ValueError, match="`dim` must be positive"):
        constant(0)
    with pytest.raises(ValueError, match="`omegas` must be positive"):
        bias_and_tones([1.0, -2.0])
    with pytest.raises(ValueError, match="`omegas` must be distinct"):
        bias_and_tones([1.0, 1.0])
    with pytest.raises(ValueError, match="`dim` must be positive"):
        sinusoid(1.0, dim=0)
    with pytest.raises(ValueError, match="`poles` must hold q = 2 values"):
        observer_gain(constant(2), [-1.0])
    with pytest.raises(ValueError, match="open left half-plane"):
        observer_gain(constant(2), [-1.0, 0.0])
    with pytest.raises(ValueError, match="conjugate pairs"):
        observer_gain(sinusoid(1.0), [-1.0 + 1.0j, -2.0 + 1.0j])
    # Observable, but output 0 sees only the bias: the pair spread onto it cannot be
    # placed by the Sylvester construction.
    S = np.zeros((3, 3))
    S[1, 2], S[2, 1] = 1.0, -1.0
    coupled = Exosystem(S, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    with pytest.raises(ValueError, match=r"Pole placement .* failed \(eigenvalues reached non-finite.*pass the gain `K`"):
        observer_gain(coupled, [-1.0 + 1.0j, -1.0 - 1.0j, -2.0])
    # A gain placed by hand is accepted by `Agents` instead.
    K = np.array([[1.0, 0.0], [0.0, 3.0], [0.0, 0.0]])
    # (s + 1)(s^2 + 3 s + 1)
    np.testing.assert_allclose(np.poly(np.asarray(coupled.S - K @ coupled.D)), [1, 4, 4, 1], atol=1e-12)
    nx.Agents(disturbance=coupled, K=K)
    exo2 = sinusoid(1.0, dim=2)
    cpoles = jnp.array([-1 + 1j, -1 - 1j, -2 + 0.5j, -2 - 0.5j])
    with pytest.raises(ValueError, match="conjugate pairing must be known at trace time"):
        jax.jit(lambda p: observer_gain(exo2, p))(cpoles)



def test_pole_placement_and_scenarios_without_x64():
    # Without `jax_enable_x64` the fast OSNR observers are still placed (the
    # placement runs in float64 in numpy; only the gain is cast to float32), and the
    # paper's scenarios, whose tolerances need float64, say so.
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np, nejax as nx\n"
        "exo = nx.disturbance.bias_and_tones([2 * np.pi * 10.0])\n"
        "K = nx.disturbance.observer_gain(exo, [-30.0, -31.0, -32.0])\n"
        "closed = np.asarray(exo.S, float) - np.asarray(K, float) @ np.asarray(exo.D, float)\n"
        "print(K.dtype, *np.sort(np.linalg.eigvals(closed).real))\n"
        "try:\n"
        "    nx.scenarios.get('osnr_full')\n"
        "except RuntimeError as error:\n"
        "    print(error)\n"
    )
    env = dict(os.environ, JAX_ENABLE_X64="0")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    first, message = proc.stdout.splitlines()[:2]
    dtype, *eigs = first.split()
    assert dtype == "float32"
    np.testing.assert_allclose(np.asarray(eigs, float), [-32.0, -31.0, -30.0], rtol=1e-3)
    assert "The paper's scenarios need float64" in message and "jax_enable_x64" in message
