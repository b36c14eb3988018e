"""No silent waits: a compilation is announced when it starts (from inside the traced
function, so the message appears exactly when tracing begins, i.e. on a first call),
and compile time and run time are reported separately when the call returns."""

from collections.abc import Callable
import sys
import threading
import time
from typing import Optional, TextIO


_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_ACTIVE: list["Stopwatch"] = []
_LISTENING = False


def _listen(event: str, duration: float, **kwargs) -> None:
    if event in _COMPILE_EVENTS:
        for watch in _ACTIVE:
            watch.compile_s += duration


class Stopwatch:
    """Times a call and the compilations inside it.

    **Arguments:**

    - `label`: who speaks (`"nejax.simulate"`, `"montecarlo"`, ...).
    - `what`: what compiles (`"the closed loop"`).
    - `enabled`: print the messages (the times are measured either way).
    - `stream`: where to print (default `sys.stderr`, like progress bars).

    - `write`: instead of printing, call this (e.g. `tqdm.write`, above a bar).

    Inside `with Stopwatch(...) as watch:`, a traced function calls
    `announce_compilation()` at trace time; the first such call prints
    "compiling <what> (first call only)...". On exit, if anything compiled,
    "compiled in X s, ran in Y s" is printed; `watch.compile_s` and `watch.run_s`
    hold the times.
    """

    def __init__(
        self,
        label: str,
        what: str,
        *,
        enabled: bool = True,
        stream: Optional[TextIO] = None,
        write: Optional[Callable[[str], None]] = None,
    ):
        self.label, self.what, self.enabled = label, what, enabled
        self.stream, self.write = stream, write
        self.compile_s = 0.0
        self.total_s = 0.0
        self.announced: list[str] = []

    @property
    def run_s(self) -> float:
        return max(0.0, self.total_s - self.compile_s)

    def say(self, text: str) -> None:
        if not self.enabled:
            return
        if self.write is not None:
            self.write(f"{self.label}: {text}")
        else:
            print(f"{self.label}: {text}", file=self.stream or sys.stderr, flush=True)

    def announce(self, what: Optional[str] = None) -> None:
        what = what or self.what
        if what not in self.announced:
            self.announced.append(what)
            self.say(f"compiling {what} (first call only)...")

    def __enter__(self) -> "Stopwatch":
        global _LISTENING
        if not _LISTENING:
            import jax

            jax.monitoring.register_event_duration_secs_listener(_listen)
            _LISTENING = True
        _ACTIVE.append(self)
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> bool:
        self.total_s = time.perf_counter() - self._start
        _ACTIVE.remove(self)
        if exc[0] is None and self.announced:
            self.say(f"compiled in {self.compile_s:.1f} s, ran in {self.run_s:.1f} s")
        return False


def announce_compilation(what: Optional[str] = None) -> None:
    """Called at trace time by the compiled entry points: the innermost active and
    enabled `Stopwatch` says that compiling `what` (default: its own `what`) starts."""
    for watch in reversed(_ACTIVE):
        if watch.enabled:
            watch.announce(what)
            return


def compile_in_background(function, *args, **kwargs) -> threading.Thread:
    """Start building the `nejax._core.program.Program` `function` for these arguments in
    a thread (`function.compile(*args, **kwargs)`), so that a later call with
    arguments of the same structure finds it compiled. XLA releases the GIL while it
    compiles, so other work (another compilation, a solve) overlaps with it. Any
    error is left for the later call to raise. Returns the thread (`join()` it before
    the call, or let the call wait for it)."""
    active = list(_ACTIVE)

    def work():
        _ACTIVE.extend(w for w in active if w not in _ACTIVE)
        try:
            function.compile(*args, **kwargs)
        except Exception:  # noqa: BLE001 - the call in the caller's thread reports it
            pass

    thread = threading.Thread(target=work, name="nejax-compile", daemon=True)
    thread.start()
    return thread


class _NoBar:
    """What `progress_bar` returns when it is off: every method does nothing."""

    def update(self, n: int = 1) -> None:
        pass

    def set_description(self, *args, **kwargs) -> None:
        pass

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass

    def write(self, text: str) -> None:
        print(text, file=sys.stderr, flush=True)


def in_notebook() -> bool:
    """Whether this process runs a Jupyter kernel (IPython's `ZMQInteractiveShell`)."""
    shell = sys.modules.get("IPython")
    if shell is None:
        return False
    try:
        ip = shell.get_ipython()
    except AttributeError:
        return False
    return ip is not None and type(ip).__name__ == "ZMQInteractiveShell"


def _widgets_available() -> bool:
    try:
        import ipywidgets  # noqa: F401
    except ImportError:
        return False
    return True


def progress_bar(*, total: int, desc: str, enabled: bool, **kwargs):
    """A tqdm bar, or a silent stand-in when `enabled` is false. In a notebook: tqdm's
    widget when ipywidgets is installed, else a plain text bar (not `tqdm.auto`,
    which warns without ipywidgets); in a terminal, the text bar on stderr. Its
    `write` prints a line above the bar, in the bar's own stream, so that a notebook
    shows one block: the messages, then the bar (no bar fragments between them)."""
    if not enabled:
        return _NoBar()
    if in_notebook() and _widgets_available():
        from tqdm.notebook import tqdm

        return tqdm(total=total, desc=desc, **kwargs)
    from tqdm.std import tqdm

    return _TextBar(tqdm(total=total, desc=desc, file=sys.stderr, **kwargs))


class _TextBar:
    """A text tqdm bar whose `write` goes to the bar's stream (stderr)."""

    def __init__(self, bar):
        self._bar = bar

    def __getattr__(self, name):
        return getattr(self._bar, name)

    def write(self, text: str) -> None:
        self._bar.write(text, file=sys.stderr)
