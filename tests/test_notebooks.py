"""Every notebook in notebooks/ runs top to bottom, and prints the numbers that
README.md and the notebook's own text quote from it.

**The quotes.** `QUOTES` lists, per notebook, the sentences of README.md and of the
notebook's markdown that quote its output: a regular expression whose groups are the
quoted numbers, and what each must equal in the printed output, read by the notebook's
`MEASURED` parser. A quoted number agrees with a measured one when they are equal to
the quoted precision (`0.1788` to 4 decimals, `3·10⁻⁹` to one significant digit). The
quotes are checked against the outputs committed with the notebook (fast, no kernel)
and against those of a fresh execution. When a notebook's numbers change (another key,
another step), rerun it, then update the sentences the failure names: the expressions
only need changing when a sentence is reworded.
"""

import json
import math
import pathlib
import re

import numpy as np
import pytest


ROOT = pathlib.Path(__file__).parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
README = " ".join((ROOT / "README.md").read_text().split())

# A number as the texts write it: 0.1788, 5.59e-01, 1.478·10⁻⁴, 5·10⁻⁶.
NUM = r"[0-9]+(?:\.[0-9]+)?(?:e[-+][0-9]+|·10[⁻⁰¹²³⁴⁵⁶⁷⁸⁹]+)?"
_SUPERSCRIPT = str.maketrans("⁻⁰¹²³⁴⁵⁶⁷⁸⁹", "-0123456789")


def _value_and_unit(text: str) -> tuple[float, float]:
    """The number `text` and the unit of its last digit."""
    if "·10" in text:
        mantissa, exponent = text.split("·10")
        exponent = int(exponent.translate(_SUPERSCRIPT))
    elif "e" in text:
        mantissa, exponent = text.split("e")
        exponent = int(exponent)
    else:
        mantissa, exponent = text, 0
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    return float(mantissa) * 10.0**exponent, 10.0 ** (exponent - decimals)


def agrees(quoted: str, measured: float) -> bool:
    """`measured` rounds to `quoted` at `quoted`'s precision."""
    value, unit = _value_and_unit(quoted)
    return abs(measured - value) <= 0.5 * unit * (1 + 1e-9) + 1e-15 * abs(value)


def stdout(nb) -> str:
    """The printed output of every code cell, in order."""
    parts = []
    for cell in nb["cells"]:
        for out in cell.get("outputs", []) if cell["cell_type"] == "code" else []:
            if out.get("output_type") == "stream" and out.get("name") == "stdout":
                text = out["text"]
                parts.append(text if isinstance(text, str) else "".join(text))
    return "".join(parts)


def markdown(nb) -> str:
    cells = [c for c in nb["cells"] if c["cell_type"] == "markdown"]
    text = "\n".join(
        c["source"] if isinstance(c["source"], str) else "".join(c["source"]) for c in cells
    )
    return " ".join(text.split())


def _find(pattern: str, text: str, what: str) -> list[re.Match]:
    matches = list(re.finditer(pattern, text, flags=re.M))
    assert matches, f"the output has no {what} (pattern {pattern!r})"
    return matches


# --------------------------------------------------------------------------------------
# What the notebooks print.


def measured_02(out: str) -> dict:
    return {"offset": float(_find(r"^(0\.5[0-9]+)$", out, "gradient-play offset")[0][1])}


def measured_04(out: str) -> dict:
    m = {}
    for match in _find(r"^(sensor|OSNR)\b.*?ISE (\S+) -> (\S+): ([0-9.]+) % lower; "
                       r"failed held-out solves ([0-9]+), skipped steps ([0-9]+)", out, "summary"):
        m[match[1]] = dict(
            improvement=float(match[4]), failed=int(match[5]), skipped=int(match[6])
        )
    b = [float(v) for v in _find(r"b_i after:\s+\[([^\]]*)\]", out, "tuned b_i")[0][1].split()]
    before = [float(v) for v in _find(r"b_i before:\s+\[([^\]]*)\]", out, "b_i")[0][1].split()]
    m["b"] = dict(before=set(before), low=min(b), high=max(b))
    return m


def measured_06(out: str) -> dict:
    m = {"unit": {}, "mc": {}, "osnr": {}, "delta": {}, "tone": {}}
    for match in _find(r"(\w+) noise, per unit intensity: internal model (\S+), "
                       r"gradient play (\S+)$", out, "unit mean squares"):
        m["unit"][match[1]] = {"internal model": float(match[2]), "gradient play": float(match[3])}
    m["offset"] = float(_find(r"gradient play's offset from x\*: (\S+)$", out, "offset")[0][1])
    for match in _find(r"^\s*(gradient|actuation)\s+(internal model|gradient play)\s+(\S+)"
                       r"\s+(\S+)\s+(\S+)\s+(\S+)\s+\S+$", out, "noise table"):
        key = (match[1], match[2], round(float(match[3]), 6))
        m["mc"][key] = dict(exact=float(match[4]), rms=float(match[5]), se=float(match[6]))
    for match in _find(r"^\s*(internal model|gradient play)\s+([0-9.]+)\s+(\S+|\(tones\))"
                       r"\s+(\S+) ± (\S+)$", out, "OSNR noise table"):
        linear = None if match[3] == "(tones)" else float(match[3])
        m["osnr"][match[1], round(float(match[2]), 6)] = dict(
            linear=linear, rms=float(match[4]), se=float(match[5])
        )
    for match in _find(r"^\s*(0\.[0-9]+)\s+(\S+e\S+)\s+(\S+e\S+)\s+(\S+e\S+)$", out, "OSNR mismatch"):
        m["delta"][round(float(match[1]), 6)] = dict(
            simulated=float(match[2]), response=float(match[3]), relative=float(match[4])
        )
    for match in _find(r"sensor, (internal model|gradient play): RMS at w_d = (\S+): (\S+), at "
                       r"(\S+): (\S+); largest relative difference to the frequency response "
                       r"(\S+)$", out, "sensor mismatch"):
        m["tone"][match[1]] = {
            float(match[2]): float(match[3]), float(match[4]): float(match[5]),
            "relative": float(match[6]),
        }
    return m


def measured_09(out: str) -> dict:
    rows = {}
    pattern = r"^(internal model|gradient play)\s+(eps|h) = (\S+)\s+(\d+)\s+(\S+)\s+(\S+)\s+(\S+)"
    for match in _find(pattern, out, "communication rows"):
        rows[match[1], match[2], float(match[3])] = dict(
            messages=float(match[4]), settle=float(match[6]), final=float(match[7])
        )
    pattern = r"^(internal model|gradient play)\s+([0-9.]+)\s+([0-9.]+)\s+\S+\s+(\S+)\s+(\S+)$"
    for match in _find(pattern, out, "failure rows"):
        rows[match[1], "up", float(match[3])] = dict(settle=float(match[4]), final=float(match[5]))
    continuous = _find(r"^(internal model|gradient play)\s+continuous: ISE \S+, settling (\S+), "
                       r"error at T (\S+)$", out, "continuous rows")
    for match in continuous:
        rows[match[1], "continuous", 0.0] = dict(settle=float(match[2]), final=float(match[3]))
    return rows


MEASURED = {
    "02_sensor_network.ipynb": measured_02,
    "04_gain_tuning.ipynb": measured_04,
    "06_robustness.ipynb": measured_06,
    "09_networks.ipynb": measured_09,
}


# --------------------------------------------------------------------------------------
# What README and the notebooks' text quote: (where, pattern, check). `check(m, q)`
# gets the measured values and the quoted strings (the pattern's groups) and returns
# pairs (quoted string, measured number) that must agree, or `(False, reason)`.


def _noise_at(m, q):
    sigma = float(q[0])
    im = m["mc"]["gradient", "internal model", sigma]
    gp = m["mc"]["gradient", "gradient play", sigma]
    return [(q[1], im["rms"]), (q[2], im["se"]), (q[3], im["exact"]),
            (q[4], gp["rms"]), (q[5], gp["se"]), (q[6], gp["exact"]), (q[7], m["offset"])]


def _unit(m, q):
    u = m["unit"]
    return [(q[0], u["gradient"]["internal model"]), (q[0], u["gradient"]["gradient play"]),
            (q[1], u["actuation"]["gradient play"]), (q[2], u["actuation"]["internal model"])]


def _osnr(m, q):
    run = m["osnr"]["internal model", float(q[2])]
    return [(q[0], run["rms"]), (q[1], run["se"]), (q[3], run["linear"])]


def _delta(m, q):
    pairs = [(q[k], m["delta"][round(float(q[k + 1]) / 100, 6)]["simulated"]) for k in (0, 2, 4)]
    return pairs + [(q[6], max(d["relative"] for d in m["delta"].values()))]


def _tone(m, q):
    im, gp = m["tone"]["internal model"], m["tone"]["gradient play"]
    w_low, w_high = float(q[1]), float(q[3])
    return [(q[0], im[w_low]), (q[2], im[w_high]), (q[4], gp[w_low]), (q[5], gp[w_high]),
            (q[6], max(im["relative"], gp["relative"]))]


def _tuning(m, q):
    return [(q[0], m["sensor"]["improvement"]), (q[1], m["OSNR"]["improvement"])]


def _clean_runs(m, q):
    clean = all(m[k]["failed"] == 0 and m[k]["skipped"] == 0 for k in ("sensor", "OSNR"))
    return [(True, "")] if clean else [(False, f"failed or skipped steps: {m}")]


def _b_range(m, q):
    return [(q[0], v) for v in m["b"]["before"]] + [(q[1], m["b"]["low"]), (q[2], m["b"]["high"])]


def _sampling_limit(m, q):
    low, high = float(q[0]), float(q[1])
    stable = [h for (law, kind, h), r in m.items() if kind == "h" and np.isfinite(r["final"])]
    unstable = [h for (law, kind, h), r in m.items() if kind == "h" and not np.isfinite(r["final"])]
    ok = low in stable and high in unstable and max(stable) < min(unstable)
    return [(ok, f"stable periods {sorted(set(stable))}, diverged {sorted(set(unstable))}")]


def _sampled_settling(m, q):
    im = m["internal model", "h", float(q[0])]
    same = abs(im["settle"] - m["internal model", "continuous", 0.0]["settle"]) <= 0.5
    return [(q[1], im["messages"]), (same, f"settling {im['settle']} against continuous")]


def _gradient_play_floor(m, q):
    finals = [r["final"] for (law, kind, _), r in m.items() if law == "gradient play"
              and kind in ("eps", "h", "continuous") and np.isfinite(r["final"])]
    return [(q[0], min(finals)), (q[1], max(finals))]


def _failures(m, q):
    up_a, up_b = float(q[0]) / 100, float(q[1]) / 100
    a, b = m["internal model", "up", up_a], m["internal model", "up", up_b]
    ok = np.isfinite(a["settle"]) and not np.isfinite(b["settle"])
    return [(ok, f"settling {a['settle']} at {up_a}, {b['settle']} at {up_b}")]


def _threshold_to_settle(m, q):
    settles = [e for (law, kind, e), r in m.items()
               if law == "internal model" and kind == "eps" and np.isfinite(r["settle"])]
    never = [e for (law, kind, e), r in m.items()
             if law == "internal model" and kind == "eps" and not np.isfinite(r["settle"])]
    ok = bool(settles) and max(settles) < float(q[0]) < min(never)
    return [(ok, f"settles at thresholds {settles}, not at {never}")]


QUOTES = {
    "02_sensor_network.ipynb": [
        ("markdown", rf"an NE error of \$\\sqrt 5 / 4 \\approx ({NUM})\$",
         lambda m, q: [(q[0], m["offset"]), (q[0], math.sqrt(5) / 4)]),
    ],
    "04_gain_tuning.ipynb": [
        ("markdown", rf"fell by \*\*({NUM}) %\*\* for the sensor network .*? and by "
                     rf"\*\*({NUM}) %\*\* for the OSNR game", _tuning),
        ("markdown", r"with no failed solves and no skipped steps", _clean_runs),
        ("markdown", rf"prediction gains \$b_i\$ \(from ({NUM}) to ({NUM}) to ({NUM})\)", _b_range),
    ],
    "09_networks.ipynb": [
        ("README.md", rf"sampling diverges beyond a period between ({NUM}) and ({NUM})",
         _sampling_limit),
        ("markdown", rf"down to a period somewhere between ({NUM}) and ({NUM})", _sampling_limit),
        ("markdown", rf"Sampling every ({NUM}) \(({NUM}) messages per agent\) settles as fast",
         _sampled_settling),
        ("markdown", rf"its error at \$T\$ stays between ({NUM}) and ({NUM})", _gradient_play_floor),
        ("markdown", rf"a link up ({NUM}) % of the time costs nothing visible; at ({NUM}) %",
         _failures),
        ("markdown", rf"the internal model needs \$\\varepsilon \\lesssim ({NUM})\$",
         _threshold_to_settle),
    ],
    "06_robustness.ipynb": [
        ("README.md", rf"gradient noise σ = ({NUM}): RMS NE error ({NUM}) ± ({NUM}) with the "
                      rf"internal model \(exact ({NUM})\), ({NUM}) ± ({NUM}) under gradient play "
                      rf"\(exact ({NUM}), offset ({NUM})\)", _noise_at),
        ("README.md", rf"({NUM}) σ² either way\. It lowers the actuation-noise mean square "
                      rf"from ({NUM}) σ² to ({NUM}) σ²", _unit),
        ("README.md", rf"OSNR, gradient noise: Monte-Carlo ({NUM}) ± ({NUM}) at σ = ({NUM}) "
                      rf"against the linearised ({NUM})", _osnr),
        ("README.md", rf"steady-state RMS error ({NUM}) mW at δ = ({NUM}) %, ({NUM}) at ({NUM}) "
                      rf"%, ({NUM}) at ({NUM}) %, matching the frequency response to ({NUM})",
         _delta),
        ("README.md", rf"({NUM}) at ω_d = ({NUM}) and ({NUM}) at ω_d = ({NUM}) \(gradient play "
                      rf"({NUM}) and ({NUM})\), matching the frequency response to ({NUM})", _tone),
    ],
}


def check_quotes(name: str, nb) -> None:
    measured = MEASURED[name](stdout(nb))
    texts = {"README.md": README, "markdown": markdown(nb)}
    for where, pattern, check in QUOTES[name]:
        match = re.search(pattern, texts[where])
        assert match, f"{where} no longer has the sentence {pattern!r} quoting {name}"
        for quoted, value in check(measured, match.groups()):
            if isinstance(quoted, bool):
                assert quoted, f"{where} quotes {name}: {value}"
                continue
            assert agrees(quoted, value), (
                f"{where} quotes {quoted} from {name}, which printed {value!r}: update the "
                f"sentence {match[0]!r}"
            )


def test_every_notebook_with_quotes_has_a_parser():
    assert set(QUOTES) == set(MEASURED) <= {p.name for p in NOTEBOOKS}


def test_agrees_at_the_quoted_precision():
    assert agrees("0.1788", 0.17884) and not agrees("0.1788", 0.17886)
    assert agrees("3·10⁻⁹", 3.3e-9) and not agrees("3·10⁻⁹", 3.6e-9)
    assert agrees("1.478·10⁻⁴", 1.4783e-4) and not agrees("1.478·10⁻⁴", 1.4786e-4)
    assert agrees("34.5", 34.5) and agrees("9.88e-03", 0.009884) and not agrees("0.09", 0.096)


@pytest.mark.parametrize("name", sorted(QUOTES))
def test_quotes_match_the_committed_outputs(name):
    check_quotes(name, json.loads((ROOT / "notebooks" / name).read_text()))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    if path.name in QUOTES:  # the numbers quoted are the numbers this run prints
        check_quotes(path.name, nb)
