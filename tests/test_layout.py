"""The package's layout: one private subpackage per layer, modules that import one
another without cycles (deferred imports inside functions included; only imports for
type checkers may point back), and functions short enough to read as named steps."""

import ast
import pathlib


PACKAGE = pathlib.Path(__file__).parents[1] / "nejax"
# Bottom to top: a layer imports only the layers before it.
ORDER = [
    "_core", "_games", "_laws", "_loop", "_analysis", "_ensembles", "_experiments",
    "_tuning", "_cli",
]
LAYERS = set(ORDER)
PUBLIC = {"disturbance", "laws", "scenarios"}
MAX_CODE_LINES = 100


def _name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _exists(name: str) -> bool:
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _imports(path: pathlib.Path) -> set[str]:
    """The nejax modules `path` imports (relative imports resolved)."""
    tree = ast.parse(path.read_text())
    type_only = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            type_only |= {id(sub) for sub in ast.walk(node)}
    package = _name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found = set()
    for node in ast.walk(tree):
        if id(node) in type_only or not isinstance(node, ast.ImportFrom) or node.level == 0:
            continue
        base = package[: len(package) - (node.level - 1)]
        module = base + (node.module.split(".") if node.module else [])
        for alias in node.names:
            sub = ".".join(module + [alias.name])
            found.add(sub if _exists(sub) else ".".join(module))
    return found - {"nejax"}


def _graph() -> dict[str, set[str]]:
    return {_name(p): _imports(p) for p in PACKAGE.rglob("*.py")}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v] & graph.keys():
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles():
    graph = _graph()
    assert {"nejax._loop.simulate", "nejax._ensembles.strategies"} <= graph.keys()
    assert "nejax._loop.perturbed" in graph["nejax._loop.simulate"]  # imports resolved
    assert _cycles(graph) == []


def test_every_private_module_lives_in_its_layer():
    top = {p.name for p in PACKAGE.iterdir() if not p.name.startswith((".", "__pycache__"))}
    assert top == LAYERS | PUBLIC | {"__init__.py", "py.typed"}
    for layer in LAYERS:
        init = PACKAGE / layer / "__init__.py"
        assert ast.get_docstring(ast.parse(init.read_text())), f"{layer} says what it holds"


def test_each_layer_imports_only_the_layers_below_it():
    upward = []
    for module, imported in _graph().items():
        layer = module.split(".")[1] if module.count(".") >= 2 else None
        if layer not in LAYERS:
            continue
        for other in imported:
            below = other.split(".")[1] if other.count(".") >= 1 else None
            if below in LAYERS and ORDER.index(below) > ORDER.index(layer):
                upward.append(f"{module} -> {other}")
    assert upward == []


def _code_lines(node) -> int:
    lines = node.end_lineno - node.lineno + 1
    if ast.get_docstring(node, clean=False) is not None:
        doc = node.body[0]
        lines -= doc.end_lineno - doc.lineno + 1
    return lines


def test_no_function_is_longer_than_a_page_of_code():
    """At most `MAX_CODE_LINES` lines of code per function, its docstring not counted."""
    long = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if _code_lines(node) > MAX_CODE_LINES:
                    long.append(f"{_name(path)}.{node.name}: {_code_lines(node)}")
    assert long == []


def test_the_program_fingerprint_reads_every_layer():
    """A stored program is keyed by nejax's whole source, not only its own layer's."""
    from nejax._core.program import source_files

    names = {str(p.relative_to(PACKAGE)) for p in source_files()}
    assert {"_loop/simulate.py", "_analysis/exact.py", "laws/_inertial.py"} <= names
    assert names == {str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")}
