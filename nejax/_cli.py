"""The `nejax` command: `nejax reproduce`, `nejax montecarlo`, `nejax tune`, `nejax quickstart`."""

import argparse
from collections.abc import Sequence
import sys
from typing import Optional


def _enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


def quickstart(args: argparse.Namespace) -> int:
    """Run README's quickstart and print the final NE error."""
    import jax.numpy as jnp

    import nejax as nx

    r = jnp.array([[2.0, -2.0], [-2.0, -2.0], [-4.0, 2.0], [2.0, -4.0], [3.0, 3.0]])

    def cost(i, x):
        return x[i] @ x[i] + x[i] @ r[i] + jnp.sum((x[i] - x) ** 2)

    game = nx.Game(cost, num_agents=5, dim=2)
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
    print("x* =", game.nash_equilibrium().tolist())
    print("x(t1) =", sol.actions[-1].tolist())
    print(f"||x(t1) - x*|| = {float(sol.ne_error[-1]):.3e}  ({sol.status})")
    return 0 if bool(sol.succeeded) else 1


def _reproduce(args: argparse.Namespace) -> int:
    from ._reproduce import run_reproduce

    return run_reproduce(args)


def _montecarlo(args: argparse.Namespace) -> int:
    from ._montecarlo_cli import run_montecarlo

    return run_montecarlo(args)


def _tune(args: argparse.Namespace) -> int:
    from ._tune_cli import run_tune

    return run_tune(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nejax",
        description="Nash-equilibrium seeking with disturbance rejection (Romano & Pavel).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("quickstart", help="run README's quickstart")
    p.add_argument("--t1", type=float, default=60.0)
    p.set_defaults(func=quickstart)

    p = sub.add_parser("reproduce", help="reproduce the paper's Section VI experiments")
    p.add_argument("--out", default="results", help="output folder (default results/)")
    p.add_argument(
        "--only", nargs="+", default=None, metavar="NAME", help="run only these scenarios"
    )
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("montecarlo", help="Monte-Carlo batch over w(0) (and graphs)")
    p.add_argument("scenario")
    p.add_argument("-n", type=int, default=1000, help="number of trajectories")
    p.add_argument("--out", default="results/montecarlo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--spread",
        type=float,
        default=0.2,
        help="W is the box w0 +- spread (|w0| + 0.1 max|w0|) around the scenario's w0",
    )
    p.add_argument("--t1", type=float, default=None, help="horizon (default: scenario's)")
    p.add_argument("--num-saves", type=int, default=None)
    p.add_argument("--tol", type=float, default=1e-3, help="NE-error settling tolerance")
    p.add_argument(
        "--method", default="auto", choices=("auto", "linear", "vmap", "batched")
    )
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--checkpoint", default=None, help="folder to resume from")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_montecarlo)

    p = sub.add_parser("tune", help="tune observer and prediction gains by gradient descent")
    p.add_argument("scenario")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--out", default="results/tune")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=0.1, help="Adam learning rate")
    p.add_argument("--batch-size", type=int, default=8, help="w(0) per step")
    p.add_argument("--validation-size", type=int, default=32, help="held-out w(0)")
    p.add_argument("--t1", type=float, default=None, help="tuning horizon")
    p.set_defaults(func=_tune)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    _enable_x64()
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
