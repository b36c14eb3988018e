"""Compiled programs: every computation nejax compiles is built once per structure and
kept, in this process and (with `nejax.enable_compilation_cache`) on disk for the next.

A `Program` wraps a pure function of pytrees. Like `equinox.filter_jit`, the array
leaves of its arguments are inputs of the compiled program and everything else
(sizes, flags, functions, solvers) is its structure; unlike it, a program

- is looked up by that structure and the inputs' shapes and dtypes, so a call that
  changes values only (gains, times, tolerances, initial states, game parameters)
  runs the program compiled before, without tracing anything;
- is traced with equinox's runtime checks turned into NaNs (`runtime_checks_as_nan`),
  so that it holds no host callback and JAX's persistent cache can store it (nejax
  checks every argument on the host before a program runs, and reports non-finite
  results as failures);
- with the cache on, is exported (`jax.export`) under a fingerprint of what defines
  it (`fingerprint`: the jaxprs of the user's costs, the structure of every argument,
  the shapes of its arrays, nejax's source and the versions of its dependencies), so
  that a new process loads the program and compiles it from JAX's cache without
  tracing it again;
- is let go of, least recently used first, when the process nears the system's limit
  on memory maps (`nejax._core.memory_maps`), and built again when next used.

Called on traced arguments (inside a user's `jax.jit`, `jax.vmap` or `jax.grad`), a
program is the plain function, traced with the caller's.
"""

from collections.abc import Callable
import contextlib
import dataclasses
import functools
import hashlib
import importlib.metadata
import inspect
import itertools
import os
from pathlib import Path
import pickle
import re
import tempfile
import threading
import time
import types
from typing import Any, Optional
import warnings

import equinox as eqx
import jax
import numpy as np

from . import memory_maps


# ----------------------------------------------------------------------------------
# Equinox's runtime checks without host callbacks.

_nan_depth = 0
_nan_lock = threading.RLock()


def _nan_impl(x, pred, index, msgs, *, on_error):
    import equinox._errors as errors

    return errors.branched_error_if_impl(
        x, pred, index, msgs, on_error="nan" if on_error == "default" else on_error
    )


_nan_impl_jit = eqx.filter_jit(_nan_impl)


@contextlib.contextmanager
def runtime_checks_as_nan():
    """While tracing: `equinox.error_if` (which diffrax, lineax and optimistix use for
    runtime checks) returns NaNs where its condition holds, instead of a host callback
    that raises. Programs traced inside hold no callback, so they can be exported and
    stored by JAX's persistent cache. Their own jitted cache is separate, so a user's
    programs traced outside keep equinox's default."""
    global _nan_depth
    try:
        import equinox._errors as errors

        errors.branched_error_if_impl_jit  # noqa: B018 - equinox's internal name
    except (ImportError, AttributeError):  # another equinox: checks stay callbacks
        yield
        return
    with _nan_lock:
        if _nan_depth == 0:
            runtime_checks_as_nan.original = errors.branched_error_if_impl_jit
            errors.branched_error_if_impl_jit = _nan_impl_jit
        _nan_depth += 1
    try:
        yield
    finally:
        with _nan_lock:
            _nan_depth -= 1
            if _nan_depth == 0:
                errors.branched_error_if_impl_jit = runtime_checks_as_nan.original


# ----------------------------------------------------------------------------------
# Fingerprints: what defines a program, stable across processes.


class Unfingerprintable(Exception):
    """Raised by `describe` for an object whose meaning it cannot pin down (a user's
    function with no jaxpr description, an object of an unknown class): the program
    is then compiled in this process only, never stored."""


_TRUSTED = (
    "nejax",
    "jax",
    "jaxlib",
    "diffrax",
    "equinox",
    "optimistix",
    "lineax",
    "optax",
    "numpy",
    "builtins",
    "functools",
    "operator",
    "math",
)


def _trusted(module: Optional[str]) -> bool:
    return module is not None and module.split(".")[0] in _TRUSTED


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def describe(tree: Any) -> str:
    """A text that determines what a program built from `tree` computes: its
    structure, the shapes and dtypes of its arrays (inputs, whose values do not
    matter), and the values of everything else. Objects may describe themselves with
    a `_program_description()` method (`nejax.Game` gives the jaxprs of its costs).
    Raises `Unfingerprintable` for what it cannot describe."""
    parts: list[str] = []
    _describe(tree, parts, static=False, seen=set())
    return "\n".join(parts)


def _describe(obj, out: list, *, static: bool, seen: set) -> None:
    """Append `obj`'s description to `out` (see `describe`); `static`: arrays are
    described by their values too, `seen`: the objects above it (for cycles)."""
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        out.append(f"{type(obj).__name__}:{obj!r}")
        return
    if isinstance(obj, (jax.Array, np.ndarray, np.generic)):
        _describe_array(obj, out, static=static, seen=seen)
        return
    key = id(obj)
    if key in seen:
        out.append("<cycle>")
        return
    seen = seen | {key}
    own = getattr(type(obj), "_program_description", None)
    if own is not None and not isinstance(obj, type):
        out.append(f"{type(obj).__module__}.{type(obj).__qualname__}:{obj._program_description()}")
        return
    if isinstance(obj, eqx.Module):
        _describe_class(type(obj), out)
        for field in dataclasses.fields(obj):
            if not hasattr(obj, field.name):
                continue
            out.append(f".{field.name}")
            _describe(
                getattr(obj, field.name),
                out,
                static=static or field.metadata.get("static", False),
                seen=seen,
            )
        return
    if isinstance(obj, (tuple, list, dict)):
        _describe_collection(obj, out, static=static, seen=seen)
        return
    _describe_other(obj, out, static=static, seen=seen)


def _describe_array(obj, out: list, *, static: bool, seen: set) -> None:
    """An array's shape and dtype, and its values' hash where they are structure
    (`static`, or a numpy scalar); a traced one cannot be described."""
    if isinstance(obj, jax.core.Tracer):
        raise Unfingerprintable("a traced value")
    if jax.dtypes.issubdtype(obj.dtype, jax.dtypes.prng_key):
        out.append(f"key{tuple(np.shape(obj))}{obj.dtype}")
        if static:
            _describe(jax.random.key_data(obj), out, static=True, seen=seen)
        return
    a = np.asarray(obj) if static else obj
    out.append(f"array{tuple(np.shape(a))}{np.dtype(a.dtype).str}")
    if static or isinstance(obj, np.generic):
        out.append(hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest())
    else:
        out.append(f"weak={bool(getattr(obj, 'weak_type', False))}")


def _describe_collection(obj, out: list, *, static: bool, seen: set) -> None:
    """A tuple or list (with its class when a subclass: a named tuple) item by item,
    or a dict by its keys in a fixed order."""
    if isinstance(obj, (tuple, list)):
        out.append(f"{type(obj).__qualname__}[{len(obj)}]")
        if type(obj) not in (tuple, list):
            _describe_class(type(obj), out)
        for item in obj:
            _describe(item, out, static=static, seen=seen)
        return
    out.append(f"dict[{len(obj)}]")
    for k in sorted(obj, key=repr):
        out.append(repr(k))
        _describe(obj[k], out, static=static, seen=seen)


def _describe_other(obj, out: list, *, static: bool, seen: set) -> None:
    """Functions (nejax's and its dependencies', with their closures), partials,
    methods, classes, other callables and plain objects of trusted modules."""
    if isinstance(obj, functools.partial):
        out.append("partial")
        _describe((obj.func, obj.args, obj.keywords), out, static=True, seen=seen)
        return
    if isinstance(obj, types.MethodType):
        out.append("method")
        _describe((obj.__func__, obj.__self__), out, static=static, seen=seen)
        return
    if isinstance(obj, types.FunctionType):
        if not _trusted(obj.__module__):
            raise Unfingerprintable(f"the function {obj.__qualname__}")
        out.append(f"function:{obj.__module__}.{obj.__qualname__}")
        cells = [c.cell_contents for c in (obj.__closure__ or ()) if _filled(c)]
        _describe((cells, obj.__defaults__, obj.__kwdefaults__), out, static=True, seen=seen)
        return
    if isinstance(obj, type):
        _describe_class(obj, out)
        return
    if isinstance(obj, (types.BuiltinFunctionType, np.ufunc)) or callable(obj):
        module = getattr(obj, "__module__", None) or type(obj).__module__
        name = getattr(obj, "__qualname__", None) or getattr(obj, "__name__", None)
        if name is None or not _trusted(module) or not _trusted(type(obj).__module__):
            raise Unfingerprintable(f"the callable {obj!r:.60}")
        out.append(f"callable:{module}.{name}")
        return
    if _trusted(type(obj).__module__) and hasattr(obj, "__dict__"):
        _describe_class(type(obj), out)
        _describe(dict(vars(obj)), out, static=True, seen=seen)
        return
    raise Unfingerprintable(f"an object of type {type(obj).__qualname__}")


def _filled(cell) -> bool:
    try:
        cell.cell_contents  # noqa: B018
    except ValueError:  # an empty cell
        return False
    return True


@functools.cache
def _class_text(cls: type) -> str:
    name = f"class:{cls.__module__}.{cls.__qualname__}"
    if _trusted(cls.__module__):
        return name
    # A user's class (a solver, a law): its source defines it.
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        raise Unfingerprintable(f"the class {cls.__qualname__} (no source)") from None
    return name + ":" + hashlib.sha256(source.encode()).hexdigest()


def _describe_class(cls: type, out: list) -> None:
    out.append(_class_text(cls))


def jaxpr_text(closed_jaxpr) -> str:
    """A closed jaxpr as text: its operations and the values of its constants."""
    parts = [_ADDRESS.sub("", str(closed_jaxpr.jaxpr))]
    for const in closed_jaxpr.consts:
        a = np.ascontiguousarray(np.asarray(const))
        parts.append(f"{a.shape}{a.dtype.str}{hashlib.sha256(a.tobytes()).hexdigest()}")
    return "\n".join(parts)


_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "optimistix", "lineax", "optax", "numpy")


def source_files() -> list[Path]:
    """Every module of nejax, in every layer (this file lives in `nejax/_core/`)."""
    return sorted(Path(__file__).parents[1].rglob("*.py"))


@functools.lru_cache(maxsize=1)
def _environment() -> str:
    """nejax's source (every module's text), the dependencies' versions."""
    digest = hashlib.sha256()
    package = Path(__file__).parents[1]
    for path in source_files():
        digest.update(str(path.relative_to(package)).encode())
        digest.update(path.read_bytes())
    versions = []
    for name in _PACKAGES:
        try:
            versions.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{name}=?")
    return digest.hexdigest() + " " + " ".join(versions)


def fingerprint(name: str, tree: Any) -> str:
    """The SHA-256 of everything that defines program `name` called on `tree` (see
    `describe`), the platform and the environment (`_environment`)."""
    devices = jax.local_devices()
    text = "\n".join(
        [
            f"program:{name}",
            _environment(),
            f"x64={jax.config.jax_enable_x64}",
            f"backend={jax.default_backend()}:{devices[0].device_kind}:{len(devices)}",
            describe(tree),
        ]
    )
    return hashlib.sha256(text.encode()).hexdigest()


# ----------------------------------------------------------------------------------
# The programs.


@dataclasses.dataclass
class ProgramStatistics:
    """What a `Program` did in this process: `traces` (programs built by tracing the
    function), `loaded` (programs loaded from the disk store instead), `stored`
    (programs written to it), `calls`, `trace_seconds` (tracing and lowering) and
    `compile_seconds` (XLA, or loading from its cache) spent building them, and
    `unstored`, why the last program that could not be stored was not (`None` if all
    could), and `released`, programs let go to keep the process under the system's
    limit on memory maps (`release_programs`)."""

    traces: int = 0
    loaded: int = 0
    stored: int = 0
    calls: int = 0
    trace_seconds: float = 0.0
    compile_seconds: float = 0.0
    unstored: Optional[str] = None
    released: int = 0


_REGISTRY: dict[str, "Program"] = {}


def statistics() -> dict[str, ProgramStatistics]:
    """`{program name: ProgramStatistics}` for every program of this process."""
    return {name: p.stats for name, p in _REGISTRY.items()}


def store_dir() -> Optional[Path]:
    """Where exported programs are kept: `programs/` in the compilation cache folder,
    or `None` when the cache is off."""
    folder = jax.config.jax_compilation_cache_dir
    if not folder or os.environ.get("NEJAX_NO_PROGRAM_STORE", "") not in ("", "0"):
        return None
    return Path(folder) / "nejax-programs"


class _Compiled:
    __slots__ = ("executable", "out_tree", "last_used", "maps")

    def __init__(self, executable, out_tree):
        self.executable, self.out_tree = executable, out_tree
        self.last_used = next(_CLOCK)
        self.maps = 0


_CLOCK = itertools.count()


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _aval(leaf):
    return (np.shape(leaf), leaf.dtype, bool(getattr(leaf, "weak_type", False)))


class Program:
    """A function of pytrees compiled once per structure (see the module docstring).

    `Program(fn, name)(*args, **kwargs)` is `fn(*args, **kwargs)`; `.compile(...)` only
    builds the program for those arguments (from another thread, while the caller
    does something else). `.stats` counts what it did."""

    def __init__(self, fn: Callable, name: str):
        self.fn = fn
        self.name = name
        self.stats = ProgramStatistics()
        self._compiled: dict = {}
        self._building: dict = {}
        self._lock = threading.Lock()
        functools.update_wrapper(self, fn)
        _REGISTRY[name] = self

    def __repr__(self) -> str:
        return f"Program({self.name})"

    @property
    def num_compiled(self) -> int:
        """How many programs (structures) this process holds compiled."""
        return len(self._compiled)

    def _split(self, args, kwargs):
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, in_tree = jax.tree_util.tree_flatten(dynamic)
        static_leaves, static_tree = jax.tree_util.tree_flatten(static)
        key = (in_tree, static_tree, tuple(static_leaves), tuple(map(_aval, leaves)))
        return leaves, in_tree, static, key

    def __call__(self, *args, **kwargs):
        leaves = jax.tree_util.tree_leaves((args, kwargs))
        if any(_is_tracer(x) for x in leaves):
            return self.fn(*args, **kwargs)
        leaves, in_tree, static, key = self._split(args, kwargs)
        compiled = self._compiled.get(key)
        if compiled is None:
            compiled = self._build(key, leaves, in_tree, static, (args, kwargs))
        self.stats.calls += 1
        compiled.last_used = next(_CLOCK)
        out = compiled.executable(*leaves)
        return jax.tree_util.tree_unflatten(compiled.out_tree, out)

    def compile(self, *args, **kwargs) -> None:
        """Build the program for these arguments without running it."""
        leaves, in_tree, static, key = self._split(args, kwargs)
        if key not in self._compiled:
            self._build(key, leaves, in_tree, static, (args, kwargs))

    def _build(self, key, leaves, in_tree, static, tree) -> _Compiled:
        with self._lock:
            event = self._building.get(key)
            owner = event is None
            if owner:
                event = self._building[key] = threading.Event()
        if not owner:  # another thread builds it: wait, then use it
            event.wait()
            compiled = self._compiled.get(key)
            if compiled is not None:
                return compiled
            return self._build(key, leaves, in_tree, static, tree)
        try:
            compiled = self._make(leaves, in_tree, static, tree)
            self._compiled[key] = compiled
            _count_maps(compiled)
            return compiled
        finally:
            with self._lock:
                del self._building[key]
            event.set()

    def _flat(self, in_tree, static, out_box):
        def flat(*leaves):
            args, kwargs = eqx.combine(jax.tree_util.tree_unflatten(in_tree, leaves), static)
            out = self.fn(*args, **kwargs)
            out_leaves, out_box[0] = jax.tree_util.tree_flatten(out)
            out_box[1] = out
            return out_leaves

        return flat

    def _make(self, leaves, in_tree, static, tree) -> _Compiled:
        structs = [jax.ShapeDtypeStruct(np.shape(x), x.dtype, weak_type=w) for x, (_, _, w) in zip(leaves, map(_aval, leaves))]
        folder = store_dir()
        path = None
        if folder is not None:
            try:
                path = folder / f"{fingerprint(self.name, tree)}.bin"
            except Unfingerprintable as why:
                self.stats.unstored = str(why)
        if path is not None and path.exists():
            start = time.perf_counter()
            loaded = _load(path, structs)
            if loaded is not None:
                self.stats.loaded += 1
                self.stats.compile_seconds += time.perf_counter() - start
                return loaded
        out_box = [None, None]
        flat = self._flat(in_tree, static, out_box)
        self.stats.traces += 1
        start = time.perf_counter()
        with runtime_checks_as_nan():
            if path is not None:
                try:
                    exported = jax.export.export(jax.jit(flat))(*structs)
                    blob = bytes(exported.serialize())
                    out_tree = out_box[0]
                    meta = pickle.dumps(output_spec(out_box[1]))
                    again = rebuild(pickle.loads(meta), jax.tree_util.tree_leaves(out_box[1]))
                    if jax.tree_util.tree_structure(again) != out_tree:
                        raise Unfingerprintable("an output whose structure does not pickle")
                except Exception as why:  # noqa: BLE001 - then it is only not stored
                    self.stats.unstored = f"{type(why).__name__}: {str(why)[:200]}"
                else:
                    _save(path, blob, meta)
                    self.stats.stored += 1
                    traced = time.perf_counter()
                    self.stats.trace_seconds += traced - start
                    compiled = _load(path, structs)
                    if compiled is not None:
                        self.stats.compile_seconds += time.perf_counter() - traced
                        return compiled
                    start = time.perf_counter()
            lowered = jax.jit(flat).lower(*structs)
            traced = time.perf_counter()
            executable = lowered.compile()
        self.stats.trace_seconds += traced - start
        self.stats.compile_seconds += time.perf_counter() - traced
        return _Compiled(executable, out_box[0])



# The structure of a program's outputs, in a form that pickles (a `PyTreeDef` of
# equinox modules does not): rebuilt in a later process without tracing.


def output_spec(tree) -> Any:
    """A picklable description of `tree`'s structure; `rebuild(spec, leaves)` makes
    the tree again from `jax.tree_util.tree_leaves(tree)`."""
    if tree is None:
        return ("none",)
    if isinstance(tree, (jax.Array, np.ndarray, np.generic, bool, int, float, complex)):
        return ("leaf",)
    if isinstance(tree, eqx.Module):
        fields = []
        for field in dataclasses.fields(tree):
            value = getattr(tree, field.name)
            if field.metadata.get("static", False):
                fields.append((field.name, True, value))
            else:
                fields.append((field.name, False, output_spec(value)))
        return ("module", type(tree), fields)
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):  # a NamedTuple
        return ("namedtuple", type(tree), [output_spec(v) for v in tree])
    if type(tree) in (tuple, list):
        return (type(tree).__name__, [output_spec(v) for v in tree])
    if type(tree) is dict:
        return ("dict", [(k, output_spec(tree[k])) for k in sorted(tree)])
    raise Unfingerprintable(f"an output of type {type(tree).__qualname__}")


def rebuild(spec, leaves) -> Any:
    """The tree of `output_spec` `spec` with the leaves (in `tree_leaves` order)."""
    it = iter(leaves)
    out = _rebuild(spec, it)
    return out


def _rebuild(spec, it):
    kind = spec[0]
    if kind == "none":
        return None
    if kind == "leaf":
        return next(it)
    if kind == "module":
        obj = object.__new__(spec[1])
        for name, static, value in spec[2]:
            object.__setattr__(obj, name, value if static else _rebuild(value, it))
        return obj
    if kind == "namedtuple":
        return spec[1](*[_rebuild(v, it) for v in spec[2]])
    if kind in ("tuple", "list"):
        items = [_rebuild(v, it) for v in spec[1]]
        return tuple(items) if kind == "tuple" else items
    return {k: _rebuild(v, it) for k, v in spec[1]}


_FORMAT = b"nejax-program-2\n"


def _save(path: Path, blob: bytes, meta: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(_FORMAT)
            f.write(len(meta).to_bytes(8, "little"))
            f.write(meta)
            f.write(blob)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _load(path: Path, structs) -> Optional[_Compiled]:
    """The stored program at `path` compiled (from JAX's cache when it is there), or
    `None` if the file is unreadable or does not fit (then it is rebuilt)."""
    try:
        data = path.read_bytes()
        if not data.startswith(_FORMAT):
            return None
        at = len(_FORMAT)
        size = int.from_bytes(data[at : at + 8], "little")
        spec = pickle.loads(data[at + 8 : at + 8 + size])
        exported = jax.export.deserialize(bytearray(data[at + 8 + size :]))
        dummies = [np.zeros((), a.dtype) for a in exported.out_avals]
        out_tree = jax.tree_util.tree_structure(rebuild(spec, dummies))
        if len(exported.in_avals) != len(structs) or any(
            a.shape != s.shape or a.dtype != s.dtype
            for a, s in zip(exported.in_avals, structs)
        ):
            return None
        executable = jax.jit(exported.call).lower(*structs).compile()
    except Exception:  # noqa: BLE001 - a damaged or foreign file is rebuilt
        return None
    return _Compiled(executable, out_tree)


# ----------------------------------------------------------------------------------
# Staying under the system's limit on memory maps (see `nejax._core.memory_maps`).

_maps_lock = threading.Lock()
_last_map_count: list = [None]
_warned_foreign = [False]


def _count_maps(compiled: _Compiled) -> None:
    """After a build: how many maps `compiled` took, and past `memory_maps.HIGH` of
    the limit, `release_programs` down to `memory_maps.LOW` of it."""
    count, limit = memory_maps.map_count(), memory_maps.map_limit()
    if count is None or limit is None:
        return
    with _maps_lock:
        before, _last_map_count[0] = _last_map_count[0], count
        compiled.maps = 0 if before is None else max(count - before, 0)
    if count > memory_maps.HIGH * limit:
        release_programs(int(memory_maps.LOW * limit), keep=compiled)


def _by_last_use() -> list:
    """`(program, key)` of every compiled program, least recently used first (the
    list holds no program, so that one popped from its `Program` is freed)."""
    live = [
        (compiled.last_used, id(prog), prog, key)
        for prog in list(_REGISTRY.values())
        for key, compiled in list(prog._compiled.items())
    ]
    live.sort(key=lambda entry: entry[:2])
    return [(prog, key) for _, _, prog, key in live]


def release_programs(target: int = 0, *, keep: Optional[_Compiled] = None) -> int:
    """Let go of nejax's compiled programs, least recently used first, until the
    process holds at most `target` memory maps (default 0: all of them), and return
    how many were let go. A released program is built again when next used (loaded
    from the compilation cache where it is on). Called by nejax itself when the maps
    near the system's limit, past which XLA cannot load code and the process dies."""
    released = 0
    with _maps_lock:
        before = count = memory_maps.map_count()
        pending = 0
        for prog, key in _by_last_use():
            if count is not None and count <= target:
                break
            if prog._compiled.get(key) is keep:
                continue
            compiled = prog._compiled.pop(key, None)
            if compiled is None:
                continue
            prog.stats.released += 1
            released += 1
            pending += compiled.maps
            del compiled  # its executable, and with it its maps, go now
            if count is not None and count - pending <= target:
                count, pending = memory_maps.map_count(), 0
        after = count if pending == 0 else memory_maps.map_count()
        _last_map_count[0] = after
    if before is not None and target > 0:
        _warn_released(released, before, after)
    return released


def _user_stacklevel() -> int:
    """The `stacklevel` of `warnings.warn`, called here, that names the first frame
    outside nejax (the user's line that needed the program)."""
    frame, level = inspect.currentframe().f_back, 1
    while frame is not None and frame.f_globals.get("__name__", "").startswith("nejax"):
        frame, level = frame.f_back, level + 1
    return level


def _warn_released(released: int, before: int, after: int) -> None:
    limit = memory_maps.map_limit()
    where = (
        f"this process held {before} memory maps, {before / limit:.0%} of the "
        f"system's limit ({limit}, vm.max_map_count), past which XLA cannot load "
        "compiled code and the process crashes"
    )
    if released:
        warnings.warn(
            f"nejax: {where}; released the {released} least recently used of nejax's "
            f"compiled programs ({before - after} maps). They are built again when "
            "next used, from the compilation cache where it is on.",
            RuntimeWarning,
            stacklevel=_user_stacklevel(),
        )
    if after > memory_maps.HIGH * limit and not _warned_foreign[0]:
        _warned_foreign[0] = True
        warnings.warn(
            f"nejax: {where}, and {after} remain after releasing nejax's programs. "
            "They belong to other compiled programs (your own `jax.jit` functions): "
            "`jax.clear_caches()` lets go of them, or raise the limit "
            "(`sysctl vm.max_map_count=262144`).",
            RuntimeWarning,
            stacklevel=_user_stacklevel(),
        )


def run_now(prog: "Program", *args):
    """`prog(*args)` on concrete arguments, evaluated now: also while a caller's
    `jax.jit` or `jax.vmap` is tracing (host-side checks on static data, whose answer
    decides the structure of what is traced)."""
    if isinstance(jax.numpy.zeros(()), jax.core.Tracer):  # inside a caller's trace
        with jax.ensure_compile_time_eval():
            as_arrays = jax.tree_util.tree_map(
                lambda x: jax.numpy.asarray(x) if isinstance(x, np.ndarray) else x, args
            )
            return prog.fn(*as_arrays)
    return prog(*args)


def program(name: str) -> Callable[[Callable], Program]:
    """Decorator: `@program("nejax.simulate")` makes a `Program` of a function."""

    def wrap(fn: Callable) -> Program:
        return Program(fn, name)

    return wrap
