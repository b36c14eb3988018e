"""MkDocs hook: typeset every formula at build time with KaTeX.

The maths reaches the HTML in three forms: `pymdownx.arithmatex` (generic mode) wraps
the pages' and docstrings' `$...$` and `$$...$$` as `\\(...\\)` and `\\[...\\]` in
`.arithmatex` elements; the notebooks' Markdown cells, rendered by nbconvert
(`.jp-RenderedMarkdown`), keep `$...$` and `$$...$$` as text; and the navigation holds
a heading's maths as plain text. After each page is rendered, this hook replaces all
three with KaTeX's HTML (and MathML, for screen readers). The site then runs no script
for its maths and fetches nothing from the network, and a formula that KaTeX cannot
typeset is a warning, which fails `mkdocs build --strict`.

KaTeX runs in an embedded V8 (the `mini-racer` package). `docs/katex/` holds KaTeX
0.19.1 as published in the npm package `katex`: `dist/katex.min.js` (run here, not
shipped), `dist/katex.min.css` and `dist/fonts/` (which the pages load) and its MIT
`LICENSE`. To update KaTeX, copy those files from a newer release.

On notebook pages the hook also drops two blocks of mkdocs-jupyter's template that
would fetch from a CDN: nbconvert's MathJax 2 loader (an empty `src` and its
configuration) and the Mermaid loader (the notebooks have no Mermaid diagrams).
"""

import html
import json
import logging
from pathlib import Path
import re


log = logging.getLogger("mkdocs.hooks.maths")
KATEX = Path(__file__).resolve().parents[1] / "katex"

_ARITHMATEX = re.compile(
    r'<(?P<tag>span|div) class="arithmatex">(?P<tex>[^<]*)</(?P=tag)>'
)
# The navigation's and the header's titles: plain text, with a heading's maths as
# arithmatex left it (`\\(...\\)`) or as the notebook has it (`$...$`).
_TITLE = re.compile(r'(<span class="md-ellipsis">)([^<]*)(</span>)')
_RENDERED_CELL = re.compile(
    r'<div\b[^>]*\bclass="[^"]*\bjp-Rendered(?:Markdown|Latex)\b[^"]*"[^>]*>'
)
_DIV = re.compile(r"<div\b|</div>")
_TAG = re.compile(r"(<[^>]*>)")
_SKIP = re.compile(r"<(/?)(code|pre|script|style|textarea)\b", re.IGNORECASE)
# The delimiters MathJax's defaults read in a notebook cell, display first.
_MATH_IN_TEXT = re.compile(
    r"(?<!\\)\$\$(?P<d1>.+?)(?<!\\)\$\$"
    r"|\\\[(?P<d2>.+?)\\\]"
    r"|\\\((?P<i1>.+?)\\\)"
    r"|(?<![\\$])\$(?P<i2>[^$]+?)(?<!\\)\$",
    re.DOTALL,
)
_NBCONVERT_MATHJAX = re.compile(
    r"<!-- Load mathjax -->.*?<!-- End of mathjax configuration -->", re.DOTALL
)
_MERMAID_LOADER = re.compile(
    r'<script type="module">(?:(?!</script>).)*?jp-Mermaid(?:(?!</script>).)*?</script>',
    re.DOTALL,
)

_context = None
_cache: dict[tuple[str, bool], tuple[str, str]] = {}


def _katex():
    global _context
    if _context is None:
        from py_mini_racer import MiniRacer

        _context = MiniRacer()
        _context.eval((KATEX / "katex.min.js").read_text(encoding="utf-8"))
        # One call per formula: the HTML, or KaTeX's message (a parse error, or TeX
        # that LaTeX itself would not accept: `strict` reports it instead of guessing).
        _context.eval(
            """
            var nejaxRender = function (tex, display) {
              var strict = [];
              try {
                var out = katex.renderToString(tex, {
                  displayMode: display,
                  throwOnError: true,
                  strict: function (code, message) {
                    strict.push(message);
                    return "ignore";
                  },
                });
                return JSON.stringify({html: out, error: strict.join("; ")});
              } catch (e) {
                return JSON.stringify({html: "", error: String(e.message)});
              }
            };
            """
        )
    return _context


def typeset(tex: str, display: bool) -> tuple[str, str]:
    """KaTeX's HTML for `tex` and its error message (empty when it has none)."""
    key = (tex, display)
    if key not in _cache:
        out = json.loads(_katex().call("nejaxRender", tex, display))
        _cache[key] = (out["html"], out["error"])
    return _cache[key]


def _render(tex: str, display: bool, where: str) -> str:
    """KaTeX's HTML, or `""` after a warning when KaTeX cannot typeset `tex`."""
    out, error = typeset(tex, display)
    if error:
        log.warning(f"{where}: KaTeX cannot typeset {tex!r}: {error}")
    return out


def _arithmatex(match: re.Match, where: str) -> str:
    tag, tex = match["tag"], html.unescape(match["tex"]).strip()
    if tex.startswith(("\\(", "\\[")) and tex.endswith(("\\)", "\\]")):
        tex = tex[2:-2].strip()
    out = _render(tex, tag == "div", where)
    return f'<{tag} class="arithmatex">{out}</{tag}>' if out else match[0]


def _text_maths(text: str, where: str) -> str:
    """`text` with its formulas typeset and `\\$` read as a dollar sign."""
    pieces, pos = [], 0
    for match in _MATH_IN_TEXT.finditer(text):
        display = match["d1"] is not None or match["d2"] is not None
        tex = next(g for g in match.groups() if g is not None)
        out = _render(html.unescape(tex).strip(), display, where)
        pieces += [text[pos : match.start()].replace("\\$", "$"), out or match[0]]
        pos = match.end()
    return "".join(pieces) + text[pos:].replace("\\$", "$")


def _cell(fragment: str, where: str) -> str:
    """The maths of one rendered Markdown cell, outside its code."""
    parts, skip = _TAG.split(fragment), 0
    for k, part in enumerate(parts):
        if k % 2:
            tag = _SKIP.match(part)
            if tag and not part.endswith("/>"):
                skip += -1 if tag[1] else 1
        elif not skip and part.strip():
            parts[k] = _text_maths(part, where)
    return "".join(parts)


def _cells(output: str, where: str) -> str:
    pieces, pos = [], 0
    for start in _RENDERED_CELL.finditer(output):
        if start.start() < pos:
            continue
        depth, end = 1, start.end()
        for tag in _DIV.finditer(output, start.end()):
            depth += 1 if tag[0] == "<div" else -1
            if depth == 0:
                end = tag.start()
                break
        pieces += [output[pos : start.end()], _cell(output[start.end() : end], where)]
        pos = end
    return "".join(pieces) + output[pos:]


def on_post_page(output: str, page, config) -> str:
    where = page.file.src_uri
    output = _ARITHMATEX.sub(lambda m: _arithmatex(m, where), output)
    output = _TITLE.sub(lambda m: m[1] + _text_maths(m[2], where) + m[3], output)
    if page.file.src_uri.endswith(".ipynb"):
        output = _NBCONVERT_MATHJAX.sub("", output)
        output = _MERMAID_LOADER.sub("", output)
        output = _cells(output, where)
    return output
