"""The documentation site builds with `mkdocs build --strict`: a broken link or
cross-reference, a missing page, a docstring mkdocstrings cannot render, an API name
that no longer exists or a formula KaTeX cannot typeset fails the suite. The built
site loads nothing from the network and has no TeX left untypeset."""

import ast
import html
from html.parser import HTMLParser
import json
import os
from pathlib import Path
import re
import subprocess
import sys

import pytest


ROOT = Path(__file__).parents[1]

pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The site, built once for this module's tests: `(site_dir, returncode, log)`."""
    site = tmp_path_factory.mktemp("docs") / "site"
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
            str(site),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return site, proc.returncode, proc.stdout + proc.stderr


def _built(site):
    """The site directory; a strict build that only warned still wrote the site, and
    `test_site_builds_strictly` reports the warnings."""
    site, returncode, log = site
    if not (site / "index.html").is_file():
        pytest.fail(f"mkdocs build failed:\n{log[-3000:]}")
    return site


def test_site_builds_strictly(site):
    site, returncode, log = site
    warnings = [line for line in log.splitlines() if line.startswith(("WARNING", "ERROR"))]
    assert returncode == 0 and not warnings, "\n".join(warnings) or log[-3000:]
    # The API pages render the docstrings, the notebooks are pages, the CLI page
    # holds the parser's help.
    assert "Simulate the closed loop" in (site / "api" / "simulate" / "index.html").read_text()
    for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert (site / "notebooks" / notebook.stem / "index.html").is_file(), notebook.name
    assert "usage: nejax montecarlo" in (site / "cli" / "index.html").read_text()


# What a browser would fetch from elsewhere: a `src` or `href` of a script,
# stylesheet, font, image or frame, an `import("...")` or `src = "..."` in an inline
# script, a `url(...)` in a stylesheet. Only `http(s)://` and `//` are remote.
_REMOTE = r"(?:https?:)?//"
_REMOTE_ATTR = re.compile(
    r"<(script|link|img|iframe|source|audio|video|embed)\b[^>]*?\s(?:src|href)\s*=\s*"
    rf"[\"']?({_REMOTE}[^\"'\s>]*)",
    re.IGNORECASE,
)
_INLINE_SCRIPT = re.compile(r"<script\b[^>]*>(.*?)</script>", re.DOTALL | re.IGNORECASE)
_REMOTE_IN_SCRIPT = re.compile(rf"(?:import\s*\(|src\s*=|fetch\s*\()\s*[\"'`]{_REMOTE}")
_REMOTE_CSS = re.compile(rf"(?:url\(\s*[\"']?|@import\s+[\"']){_REMOTE}", re.IGNORECASE)


def test_site_loads_nothing_from_the_network(site):
    site = _built(site)
    found = []
    for page in sorted(site.rglob("*.html")):
        text = page.read_text(encoding="utf-8")
        name = page.relative_to(site).as_posix()
        found += [f"{name}: <{tag}> {url}" for tag, url in _REMOTE_ATTR.findall(text)]
        for script in _INLINE_SCRIPT.findall(text):
            found += [f"{name}: inline script {m!r}" for m in _REMOTE_IN_SCRIPT.findall(script)]
        found += [f"{name}: {m!r}" for m in _REMOTE_CSS.findall(text)]
    for sheet in sorted(site.rglob("*.css")):
        found += [
            f"{sheet.relative_to(site).as_posix()}: {m!r}"
            for m in _REMOTE_CSS.findall(sheet.read_text(encoding="utf-8"))
        ]
    assert not found, "\n".join(found)


def test_katex_files_are_in_the_site(site):
    """Every page with maths links KaTeX's stylesheet, which is in the site with every
    font it names."""
    site = _built(site)
    sheet = site / "katex" / "katex.min.css"
    assert sheet.is_file() and (site / "katex" / "LICENSE").is_file()
    fonts = re.findall(r"url\(([^)]+)\)", sheet.read_text(encoding="utf-8"))
    assert fonts and all((sheet.parent / f.strip("\"'")).is_file() for f in fonts)
    for page in sorted(site.rglob("*.html")):
        text = page.read_text(encoding="utf-8")
        if 'class="katex"' in text:
            links = re.findall(r'<link rel="stylesheet" href="([^"]*katex\.min\.css)"', text)
            assert links, page
            assert (page.parent / links[0]).resolve() == sheet.resolve(), page


class _Text(HTMLParser):
    """The text a reader sees, outside code and outside KaTeX's output, with whether it
    sits in a list item."""

    VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta",
            "source", "track", "wbr"}
    SKIP = {"script", "style", "code", "pre", "kbd", "samp", "textarea", "svg", "math"}

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack: list[tuple[str, bool]] = []
        self.texts: list[tuple[bool, str]] = []

    def handle_starttag(self, tag, attrs):
        if tag in self.VOID:
            return
        classes = (dict(attrs).get("class") or "").split()
        # KaTeX's output (its MathML holds the TeX source) and the hidden copy of a
        # notebook's code cell (for its copy button) are not text to check.
        skip = tag in self.SKIP or any(
            c.startswith("katex") or c == "clipboard-copy-txt" for c in classes
        )
        self.stack.append((tag, skip))

    def handle_endtag(self, tag):
        if any(open_tag == tag for open_tag, _ in self.stack):
            while self.stack.pop()[0] != tag:
                pass

    def handle_data(self, data):
        if not any(skip for _, skip in self.stack):
            self.texts.append((any(t == "li" for t, _ in self.stack), data))


_TEX_DELIMITER = re.compile(r"\$|\\[()\[\]]")
_NOT_TEXT = re.compile(r"<(style|script|pre|svg)\b.*?</\1>", re.DOTALL | re.IGNORECASE)
_KATEX = re.compile(r'<span class="katex">')
_SPAN = re.compile(r"<span\b|</span>")


def _without_code_and_katex(page: str) -> str:
    """`page` less its styles, scripts, code blocks, SVGs and KaTeX's output (which
    `_Text` would skip too, but more slowly: they are most of a notebook page)."""
    page = _NOT_TEXT.sub("", page)
    pieces, pos = [], 0
    for start in _KATEX.finditer(page):
        if start.start() < pos:
            continue
        depth = 1
        for span in _SPAN.finditer(page, start.end()):
            depth += 1 if span[0] == "<span" else -1
            if depth == 0:
                pieces.append(page[pos : start.start()])
                pos = span.end()
                break
    return "".join(pieces) + page[pos:]


def test_every_formula_is_typeset(site):
    """No TeX delimiter is left in any page's text: every formula of the pages, the
    docstrings (API pages), the notebooks and the tables of contents went through
    KaTeX. A formula that Markdown split (a line that starts with `- ` or `+ ` reads
    as a new list item) leaves an unmatched `$` behind."""
    site = _built(site)
    left = []
    for page in sorted(site.rglob("*.html")):
        parser = _Text()
        parser.feed(_without_code_and_katex(page.read_text(encoding="utf-8")))
        for in_list, text in parser.texts:
            if _TEX_DELIMITER.search(text):
                where = " (in a list item: an equation split across items?)" * in_list
                left.append(f"{page.relative_to(site).as_posix()}{where}: {text.strip()!r:.160}")
    assert not left, "raw TeX left in the site's text:\n" + "\n".join(left)
    # Each kind of source is typeset: a page, a docstring, a notebook's Markdown cell.
    tex = {
        "concepts/closed-loops": r"\dot\rho_i = (S_i - K_i D_i)\,\rho_i",
        "api/closed-loop": r"\dot\rho_i = (S_i - K_i D_i)\rho_i",
        "notebooks/06_robustness": r"\dot\rho_i = (S_i - K_i D_i)\rho_i",
    }
    for path, formula in tex.items():
        text = html.unescape((site / path / "index.html").read_text(encoding="utf-8"))
        assert f'<annotation encoding="application/x-tex">{formula}</annotation>' in text, path


# A Markdown list marker at the start of a line inside `$...$`: Markdown reads it as a
# new list item and splits the formula (`- D_i(...)`, `+ \sigma_i`).
_LIST_MARKER = re.compile(r"^\s*(?:[-+*]|\d+[.)])(?:\s|$)")
_INLINE_MATH = re.compile(r"(?<![\\$])\$(?!\$)(.+?)(?<![\\$])\$(?!\$)", re.DOTALL)


def _markdown_sources():
    """Every Markdown text the site renders: the pages, the notebooks' Markdown cells
    and the docstrings."""
    for path in sorted((ROOT / "docs").rglob("*.md")):
        yield path.relative_to(ROOT).as_posix(), path.read_text(encoding="utf-8")
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
        for k, cell in enumerate(cells):
            if cell["cell_type"] == "markdown":
                yield f"{path.relative_to(ROOT).as_posix()} cell {k}", "".join(cell["source"])
    for path in sorted((ROOT / "nejax").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                doc = ast.get_docstring(node)
                if doc:
                    yield f"{path.relative_to(ROOT).as_posix()}:{getattr(node, 'name', '')}", doc


def test_no_formula_line_starts_like_a_list_item():
    split = []
    for where, text in _markdown_sources():
        text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
        for match in _INLINE_MATH.finditer(text):
            lines = match[1].split("\n")[1:]
            split += [f"{where}: {line.strip()!r}" for line in lines if _LIST_MARKER.match(line)]
    assert not split, (
        "move the operator to the end of the previous line:\n" + "\n".join(split)
    )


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
