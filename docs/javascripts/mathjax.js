// MathJax 3 for the site's maths: pymdownx.arithmatex (generic mode) wraps the pages'
// and docstrings' `$...$` as `\(...\)` in `.arithmatex` elements; the notebooks'
// Markdown cells (rendered by nbconvert, `.jp-RenderedMarkdown`) keep `$...$` and
// `$$...$$`. Only those elements are typeset, again after each instant navigation:
// an element with any class is ignored unless it has one of these two, and an element
// without a class inherits from its parent (so the paragraphs of a notebook cell are
// typeset, the rest of the page is not).
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"], ["$", "$"]],
    displayMath: [["\\[", "\\]"], ["$$", "$$"]],
    processEscapes: true,
    processEnvironments: true,
  },
  options: {
    ignoreHtmlClass: ".+",
    processHtmlClass: "arithmatex|jp-RenderedMarkdown",
  },
};

document$.subscribe(() => {
  MathJax.startup.output.clearCache();
  MathJax.typesetClear();
  MathJax.texReset();
  MathJax.typesetPromise();
});
