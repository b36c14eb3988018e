"""The `nejax` command: `reproduce`, `montecarlo`, `tune`, `quickstart` and `info`.

Arguments are parsed and checked here before JAX is imported, so a mistake is
reported at once (`nejax <command>: error: ...`, exit status 2) instead of after a
compilation. Abbreviated options are refused (`--ou` is not `--out`).
"""

import argparse
from collections.abc import Callable, Sequence
import math
import os
import sys
from typing import Optional

from .._experiments.scenario_names import NAMES


EXAMPLES = {
    "nejax": """examples:
  nejax reproduce                      the paper's Section VI into results/
  nejax montecarlo osnr_full -n 500    500 disturbances w(0) around the scenario's w0
  nejax tune sensor_force_partial      tune observer and prediction gains
  nejax info                           versions, devices and the compilation cache""",
    "reproduce": """examples:
  nejax reproduce
  nejax reproduce --out /tmp/paper --only sensor_velocity_full osnr_full""",
    "montecarlo": """examples:
  nejax montecarlo sensor_velocity_partial -n 1000 --out mc/
  nejax montecarlo osnr_full -n 200 --spread 0.5 --checkpoint ckpt/ --quiet""",
    "tune": """examples:
  nejax tune sensor_force_partial --steps 50
  nejax tune osnr_full --steps 20 --lr 0.05 --batch-size 16""",
    "quickstart": """example:
  nejax quickstart --t1 60""",
    "info": """example:
  nejax info""",
}


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Examples kept as written; a default shown when there is one to show (not for
    flags, nor when the help text already says what happens without the option)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            default is None
            or default is False
            or default == argparse.SUPPRESS
            or "default" in text
            or action.option_strings == []
        ):
            return text
        return f"{text} (default: {default})"


# Argument types: each raises `argparse.ArgumentTypeError`, which argparse reports as
# `nejax <command>: error: argument --x: ...` with exit status 2.


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_float(text: str) -> float:
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


# `nejax.montecarlo(accuracy=...)`'s range (`nejax._ensembles.montecarlo._accuracy`; the suite
# checks that the two agree).
ACCURACY_RANGE = (1e-10, 1e-1)


def accuracy_target(text: str) -> float:
    value = _number(text)
    low, high = ACCURACY_RANGE
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(
            f"must lie in [{low:g}, {high:g}], got {text} (an error of the outputs; "
            "its reference solve runs 1000x tighter)"
        )
    return value


def integer(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not an integer"
            ) from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _folder_problem(path: str) -> Optional[str]:
    """Why `path` cannot be used as an output folder, or `None` (it is created)."""
    from pathlib import Path

    target = Path(path)
    for parent in [target, *target.parents]:
        if parent.exists() and not parent.is_dir():
            return f"{path!r} cannot be a folder: {str(parent)!r} is a file"
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return f"cannot create folder {path!r}: {error.strerror or error}"
    if not os.access(target, os.W_OK | os.X_OK):
        return f"folder {path!r} is not writable"
    return None


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (also: NEJAX_NO_CACHE=1)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the `nejax` command."""
    parser = argparse.ArgumentParser(
        prog="nejax",
        description="Nash-equilibrium seeking with disturbance rejection (Romano &\n"
        "Pavel): reproduce the paper, run Monte-Carlo batches, tune gains.",
        epilog=EXAMPLES["nejax"],
        formatter_class=_Formatter,
        allow_abbrev=False,
    )
    parser.add_argument(
        "--version", action="store_true", help="print the versions and the cache folder"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser.commands = {}

    def command(name: str, help: str) -> argparse.ArgumentParser:
        p = sub.add_parser(
            name,
            help=help,
            description=help[0].upper() + help[1:] + ".",
            epilog=EXAMPLES[name],
            formatter_class=_Formatter,
            allow_abbrev=False,
        )
        _common(p)
        parser.commands[name] = p
        return p

    _reproduce_arguments(command("reproduce", "reproduce the experiments of the paper's Section VI"))
    _montecarlo_arguments(
        command("montecarlo", "run a Monte-Carlo batch over disturbances w(0) (and graphs)")
    )
    _tune_arguments(command("tune", "tune observer and prediction gains by gradient descent"))
    p = command("quickstart", "run README's quickstart and print the final NE error")
    p.add_argument("--t1", type=positive_float, default=150.0, help="horizon")

    command("info", "print versions, devices and the compilation cache")
    return parser


def _reproduce_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `nejax reproduce`."""
    scenarios = ", ".join(NAMES)
    p.add_argument("--out", default="results", help="output folder (figures, summary.json, REPORT.md)")
    p.add_argument(
        "--only",
        nargs="+",
        choices=NAMES,
        default=None,
        metavar="NAME",
        help=f"run only these scenarios (default: all of {scenarios})",
    )


def _montecarlo_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `nejax montecarlo`."""
    scenarios = ", ".join(NAMES)
    p.add_argument("scenario", choices=NAMES, metavar="SCENARIO", help=f"one of {scenarios}")
    p.add_argument("-n", type=integer(1), default=1000, help="number of trajectories")
    p.add_argument("--out", default="results/montecarlo", help="output folder")
    p.add_argument("--seed", type=integer(0), default=0, help="PRNG seed of the w(0) samples")
    p.add_argument(
        "--spread",
        type=nonnegative_float,
        default=0.2,
        help="W is the box w0 +- (spread |w0| + 0.1 spread max|w0|) around the "
        "scenario's w0",
    )
    p.add_argument(
        "--start",
        choices=("equilibrium", "scenario"),
        default="equilibrium",
        help="initial state: at rest at the NE with a zero disturbance estimate (the NE "
        "error is then due to w(0) alone), or the scenario's initial condition",
    )
    p.add_argument(
        "--t1", type=positive_float, default=None, help="horizon (default: the scenario's)"
    )
    p.add_argument(
        "--num-saves",
        type=integer(2),
        default=None,
        help="save times in [0, t1] (default: the scenario's, at most 401)",
    )
    p.add_argument("--tol", type=positive_float, default=1e-3, help="NE-error settling tolerance")
    p.add_argument(
        "--method",
        default="auto",
        choices=("auto", "linear", "vmap", "batched"),
        help="integration strategy (see nejax.montecarlo)",
    )
    p.add_argument(
        "--dt",
        type=positive_float,
        default=None,
        help="fixed step of the ODE path, no error control (default: adaptive)",
    )
    p.add_argument(
        "--accuracy",
        type=accuracy_target,
        default=None,
        help="choose the tolerance for this error of the outputs, in [1e-10, 0.1] (a pilot "
        "on the first chunk; default: the scenario's rtol and atol)",
    )
    p.add_argument(
        "--chunk-size",
        type=integer(1),
        default=None,
        help="trajectories per compiled call (default: automatic)",
    )
    p.add_argument("--checkpoint", default=None, help="folder to save chunks in and resume from")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _tune_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `nejax tune`."""
    scenarios = ", ".join(NAMES)
    p.add_argument("scenario", choices=NAMES, metavar="SCENARIO", help=f"one of {scenarios}")
    # No zero: a run with no step would compile and validate for nothing.
    p.add_argument("--steps", type=integer(1), default=100, help="optimiser steps")
    p.add_argument("--out", default="results/tune", help="output folder (tune.json, tune.png)")
    p.add_argument("--seed", type=integer(0), default=0, help="PRNG seed")
    p.add_argument("--lr", type=positive_float, default=0.1, help="Adam learning rate")
    p.add_argument("--batch-size", type=integer(1), default=8, help="w(0) per step")
    p.add_argument("--validation-size", type=integer(1), default=32, help="held-out w(0)")
    p.add_argument(
        "--t1",
        type=positive_float,
        default=None,
        help="tuning horizon (default: 6 or 10 for the sensor network in full "
        "information, order 1 or 2; 20 in partial; 2 and 10 for OSNR full and partial)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the `nejax` command; returns the exit status."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        # Reported by the command's own parser: `nejax montecarlo: error: ...`.
        where = parser.commands.get(args.command, parser)
        where.error(f"unrecognized arguments: {' '.join(extra)}")
    if args.version:
        return _version()
    if args.command is None:
        parser.print_help()
        return 2
    sub = parser.commands[args.command]
    for name in ("out", "checkpoint"):
        path = getattr(args, name, None)
        if path is not None:
            problem = _folder_problem(path)
            if problem:
                sub.error(f"argument --{name}: {problem}")
    _setup_jax(args)
    try:
        return int(_COMMANDS[args.command](args) or 0)
    except (ValueError, TypeError) as error:
        if os.environ.get("NEJAX_DEBUG"):
            raise
        # A mistake in the input that only the library could see.
        sub.exit(2, f"nejax {args.command}: error: {error}\n")


def _setup_jax(args: argparse.Namespace) -> None:
    from .._core.cache import cache_disabled_by_environment

    cache = not (getattr(args, "no_cache", False) or cache_disabled_by_environment())
    import jax

    from .._core.cache import enable_compilation_cache

    jax.config.update("jax_enable_x64", True)
    if cache:
        enable_compilation_cache()


def _quickstart(args: argparse.Namespace) -> int:
    import jax.numpy as jnp

    import nejax as nx

    from .._core.progress import Stopwatch

    r = jnp.array([[2.0, -2.0], [-2.0, -2.0], [-4.0, 2.0], [2.0, -4.0], [3.0, 3.0]])

    def cost(i, x):
        return x[i] @ x[i] + x[i] @ r[i] + jnp.sum((x[i] - x) ** 2)

    print(
        f"quickstart: README's example, five force-actuated robots on a ring, "
        f"disturbed by d_i = (0.5, 0), simulated to t1 = {args.t1:g}",
        flush=True,
    )
    # Says "compiling ... (first call only)..." as each compilation starts (Newton for
    # x*, then the closed loop: a few seconds on a first run, less from the cache).
    with Stopwatch("quickstart", "the closed loop", stream=sys.stdout):
        game = nx.Game(cost, num_agents=5, dim=2)
        x_star = game.nash_equilibrium()
        agents = nx.Agents(
            order=2, b=1.0, disturbance=nx.disturbance.constant(2), observer_poles=[-2.0, -2.0]
        )
        sol = nx.simulate(
            game,
            agents,
            t1=args.t1,
            graph=nx.Graph.ring(5),
            w0=jnp.tile(jnp.array([0.5, 0.0]), (5, 1)),
        )
        sol.ne_error.block_until_ready()
    print("x* =", x_star.tolist())
    print("x(t1) =", sol.actions[-1].tolist())
    print(
        f"||x(0) - x*|| = {float(sol.ne_error[0]):.3e}, ||x(t1) - x*|| = "
        f"{float(sol.ne_error[-1]):.3e}  ({sol.status})"
    )
    return 0 if bool(sol.succeeded) else 1


def _reproduce(args: argparse.Namespace) -> int:
    from .._experiments.reproduce import run_reproduce

    return run_reproduce(args)


def _montecarlo(args: argparse.Namespace) -> int:
    from .montecarlo_cli import run_montecarlo

    return run_montecarlo(args)


def _tune(args: argparse.Namespace) -> int:
    from .tune_cli import run_tune

    return run_tune(args)


def _version() -> int:
    import importlib.metadata

    from .._core.cache import cache_disabled_by_environment, default_cache_dir

    def version(package):
        try:
            return importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    cache = "off (NEJAX_NO_CACHE)" if cache_disabled_by_environment() else default_cache_dir()
    print(f"nejax {version('nejax')} (jax {version('jax')}); compilation cache: {cache}")
    return 0


def _info(args: argparse.Namespace) -> int:
    import importlib.metadata

    import jax

    from .._core.cache import cache_size, compilation_cache_dir

    for package in ("nejax", "jax", "jaxlib", "equinox", "diffrax", "optax", "optimistix"):
        try:
            version = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            version = "not installed"
        print(f"{package:<11} {version}")
    print(f"python      {sys.version.split()[0]}")
    print(f"devices     {', '.join(str(d) for d in jax.devices())}")
    print(f"x64         {jax.config.jax_enable_x64}")
    folder = compilation_cache_dir()
    if folder is None:
        print("cache       off (--no-cache or NEJAX_NO_CACHE)")
    else:
        files, size = cache_size(folder)
        print(f"cache       {folder} ({files} files, {size / 2**20:.1f} MiB)")
    return 0


_COMMANDS = {
    "reproduce": _reproduce,
    "montecarlo": _montecarlo,
    "tune": _tune,
    "quickstart": _quickstart,
    "info": _info,
}


if __name__ == "__main__":
    sys.exit(main())
