"""The documentation site builds with `mkdocs build --strict`: a broken link or
cross-reference, a missing page, a docstring mkdocstrings cannot render or an API
name that no longer exists fails the suite."""

import os
from pathlib import Path
import subprocess
import sys

import pytest


ROOT = Path(__file__).parents[1]

pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")


def test_site_builds_strictly(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--config-file",
            str(ROOT / "mkdocs.yml"),
            "--site-dir",
            str(tmp_path / "site"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    log = proc.stdout + proc.stderr
    warnings = [line for line in log.splitlines() if line.startswith(("WARNING", "ERROR"))]
    assert proc.returncode == 0 and not warnings, "\n".join(warnings) or log[-3000:]
    site = tmp_path / "site"
    # The API pages render the docstrings, the notebooks are pages, the CLI page
    # holds the parser's help.
    assert "Simulate the closed loop" in (site / "api" / "simulate" / "index.html").read_text()
    for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert (site / "notebooks" / notebook.stem / "index.html").is_file(), notebook.name
    assert "usage: nejax montecarlo" in (site / "cli" / "index.html").read_text()


def _api_entries() -> set[str]:
    """The objects the API pages render (`::: path`)."""
    entries = set()
    for page in (ROOT / "docs" / "api").glob("*.md"):
        for line in page.read_text().splitlines():
            if line.startswith("::: "):
                entries.add(line[4:].strip())
    return entries


def test_every_public_name_is_on_an_api_page():
    import nejax

    entries = _api_entries()
    missing = [
        f"nejax.{module}.{name}"
        for module, names in nejax._EXPORTS.items()
        for name in names
        if f"nejax.{module}.{name}" not in entries
    ]
    for sub in ("disturbance", "scenarios"):
        package = getattr(nejax, sub)
        missing += [
            f"nejax.{sub}.{name}"
            for name in package.__all__
            if f"nejax.{sub}.{name}" not in entries and name != "NAMES"
        ]
    assert not missing, f"add these to a page of docs/api/: {missing}"


@pytest.mark.parametrize("sub", ["disturbance", "scenarios"])
def test_subpackages_declare_and_show_their_names(sub):
    import pydoc

    import nejax

    package = getattr(nejax, sub)
    public = {n for n in vars(package) if not n.startswith("_")} - {"annotations"}
    assert set(package.__all__) == public
    text = pydoc.render_doc(package, renderer=pydoc.plaintext)
    for name in package.__all__:
        assert name in text, name
