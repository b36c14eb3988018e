"""The guide "Write your own algorithm" (docs/guides/your-own-law.md) runs as shown:
its ```python blocks run in order in one namespace, each prints what the ```text
block after it shows (every number to the precision it is printed with), and the
numbers its prose quotes are the runs'."""

import contextlib
import io
import pathlib
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest


GUIDE = pathlib.Path(__file__).parents[1] / "docs" / "guides" / "your-own-law.md"
TEXT = GUIDE.read_text()
PROSE = " ".join(re.sub(r"```.*?```", "", TEXT, flags=re.S).split())


def _blocks() -> list[tuple[str, str | None]]:
    """`(code, shown output or None)` for every ```python block, in order: the output
    is the ```text block that follows it, if the next block is one."""
    fences = re.findall(r"```(\w+)\n(.*?)```", TEXT, flags=re.S)
    pairs = []
    for k, (lang, body) in enumerate(fences):
        if lang == "python":
            after = fences[k + 1] if k + 1 < len(fences) else None
            pairs.append((body, after[1] if after and after[0] == "text" else None))
    return pairs


BLOCKS = _blocks()
_namespace: dict = {}
_printed: list[str] = []


def run_through(k: int) -> dict:
    """The namespace after the guide's blocks 0..k (each run once, in order), with
    what each printed in `_printed`."""
    while len(_printed) <= k:
        i = len(_printed)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(BLOCKS[i][0], f"your-own-law.md python block {i}", "exec"), _namespace)
        _printed.append(out.getvalue())
    return _namespace


_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def _unit(text: str) -> float:
    """One unit of `text`'s last printed digit."""
    mantissa, _, exponent = text.partition("e")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    return 10.0 ** (int(exponent or 0) - decimals)


def same_output(printed: str, shown: str) -> list[str]:
    """The differences between what a block printed and what the guide shows: the
    words must match (up to whitespace), every number to one unit of its last
    printed digit (a last digit that rounds the other way on another machine)."""
    words = [" ".join(_NUMBER.sub("#", s).split()) for s in (printed, shown)]
    if words[0] != words[1]:
        return [f"text differs:\nprinted: {printed}\nshown:   {shown}"]
    problems = []
    for got, want in zip(_NUMBER.findall(printed), _NUMBER.findall(shown)):
        if abs(float(got) - float(want)) > _unit(want) * (1 + 1e-9):
            problems.append(f"{got} printed where the guide shows {want}")
    return problems


def test_every_python_block_shows_its_output():
    assert len(BLOCKS) == 6, "a new block needs a test of its own below"
    assert all(shown is not None for _, shown in BLOCKS[1:]), "show what each run prints"


def test_the_law_is_as_long_as_the_guide_says():
    ns = run_through(0)
    assert BLOCKS[0][1] is None and _printed[0] == ""
    code = BLOCKS[0][0]
    law = code[code.index("class ConsensusPI") :].rstrip("\n").split("\n")
    quoted = re.search(r"from scratch, in (\d+) lines", PROSE)
    assert quoted and len(law) == int(quoted[1]) <= 40
    nx = ns["nx"]
    assert issubclass(ns["ConsensusPI"], nx.AbstractLaw)


@pytest.mark.parametrize("k", range(1, 6))
def test_block_prints_what_the_guide_shows(k):
    run_through(k)
    problems = same_output(_printed[k], BLOCKS[k][1])
    assert not problems, f"block {k}: update the guide's output:\n" + "\n".join(problems)


def test_simulation_rejects_the_disturbance():
    ns = run_through(1)
    sol, w0 = ns["sol"], np.asarray(ns["w0"])
    assert sol.status == "successful"
    # "each integral has converged to its own d_i"
    np.testing.assert_allclose(np.asarray(sol.disturbance_estimate[-1]), w0, atol=1e-6)


def test_the_integral_is_not_determined_by_the_laws_own_derivative():
    """"nejax's fallback, a Newton root of the law's state derivative alone, cannot
    determine z: z does not appear in its own derivative"."""
    ns = run_through(1)
    nx, game, graph, law = ns["nx"], ns["game"], ns["graph"], ns["law"]
    loop = nx.ClosedLoop(game, law, graph)
    state = loop.initial_state(ns["x_star"], w0=np.asarray(ns["w0"]))

    def law_derivative(z):
        s = eqx.tree_at(lambda s: s.law, state, (state.law[0], z))
        return loop.vector_field(0.0, s).law

    z = jnp.ones_like(state.law[1])
    d_y, d_z = jax.jacfwd(law_derivative)(z)
    assert not np.any(np.asarray(d_z)) and not np.any(np.asarray(d_y))


def test_montecarlo_prose():
    ns = run_through(2)
    s, mc = ns["s"], ns["mc"]
    settle = s.quantiles["settling_time"]
    assert s.num_trajectories == 64 and "64 disturbances" in PROSE
    assert f"within {settle[0]:.2f} to {settle[-1]:.1f} time units" in PROSE
    assert mc.method == "batched" and '(`method="batched"`)' in PROSE


def test_certificate_prose():
    ns = run_through(3)
    cert = ns["cert"]
    assert cert.condition_holds is None and cert.stable
    assert cert.spectrum.size == 12 and "leave 12 modes, all stable" in PROSE
    assert f"The local rate is {cert.rate:.4f}." in PROSE


def test_tuning_prose():
    ns = run_through(4)
    tuned = ns["tuned"]
    drop = 100 * (1 - float(tuned.validation_after) / float(tuned.validation_before))
    assert f"cuts the held-out ISE by {drop:.0f} % in 20 Adam steps" in PROSE
    assert len(tuned.loss_history) == 20
    before, after = np.exp(np.asarray(ns["law"].log_gains)), np.exp(np.asarray(tuned.agents.log_gains))
    # "mostly by raising k_p and the consensus gain c"
    assert after[0] > 2 * before[0] and after[2] > 2 * before[2]


def test_exact_tools_prose():
    """The law's exact ISE is finite for every w(0) (the disturbance is rejected) and
    agrees with the simulated one to the trapezoid rule's error."""
    ns = run_through(5)
    quad, sol, w0 = ns["quad"], ns["sol"], np.asarray(ns["w0"])
    assert quad.reason.startswith("converged") and np.max(np.abs(np.asarray(quad.M))) > 0
    nx = ns["nx"]
    assert float(quad(w0)) == pytest.approx(float(nx.integral_squared_error(sol)), rel=1e-5)
    assert "agrees to its quadrature error" in PROSE


@pytest.fixture(autouse=True, scope="module")
def _free_namespace():
    yield
    _namespace.clear()
    _printed.clear()
