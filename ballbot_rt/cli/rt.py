"""``ballbot-rt``: the on-board program (run, balance, check, report) and the simulator (sim).

Each sub-command lives in its own module exposing ``add_parser(subparsers)``; the
parser's ``func`` default is called with the parsed namespace and returns the exit code.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from .common import ArgumentParser, run_main

SUBCOMMAND_MODULES = ("run_cmd", "sim_cmd")


def build_parser() -> ArgumentParser:
    import importlib

    parser = ArgumentParser(
        prog="ballbot-rt",
        description="Ballbot real-time controller and CAN plant simulator.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        module = importlib.import_module(f"{__package__}.{name}")
        module.add_parser(sub)
    return parser


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
