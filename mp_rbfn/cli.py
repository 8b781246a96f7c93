"""The ``mp-rbfn`` command. Each subcommand lives with its package and imports heavy libraries
(casadi, torch, onnxruntime) only when it runs, so ``mp-rbfn --help`` and the service's
subcommands work on an install without the training extra."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from mp_rbfn import __version__
from mp_rbfn.kernel.errors import MpRbfnError


def build_parser() -> argparse.ArgumentParser:
    from mp_rbfn.planner import cli as planner_cli
    from mp_rbfn.service import cli as service_cli
    from mp_rbfn.training import cli as training_cli
    from mp_rbfn.training.learning import feasibility_cli

    parser = argparse.ArgumentParser(
        prog="mp-rbfn",
        description="Learned vehicle motion primitives: solve the paper's jerk-optimal OCP, generate "
        "datasets, train MP-RBFN, and serve it.",
    )
    parser.add_argument("--version", action="version", version=f"mp-rbfn {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    training_cli.register(sub)
    feasibility_cli.register(sub)
    service_cli.register(sub)
    planner_cli.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.handler(args) or 0)
    except (MpRbfnError, OSError) as exc:
        # OSError: a path the user gave is a directory, unwritable, missing, ...
        print(f"mp-rbfn {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mp-rbfn {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
