"""``ballbot-rt``: the on-board program (run, balance, check, report, replay) and the simulator (sim).

Each sub-command lives in its own module exposing ``add_parser(subparsers)``; the
parser's ``func`` default is called with the parsed namespace and returns the exit code.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from .common import DEBUG_FLAG, ArgumentParser, join_negative_values, run_main

SUBCOMMAND_MODULES = ("run_cmd", "sim_cmd", "replay_cmd", "campaign_cmd")
#: Value-taking options whose value may start with '-' (the type then refuses it with
#: its bound instead of argparse saying "expected one argument").
NUMBER_OPTIONS = frozenset(
    {"--hold", "--settle", "--duration", "--seed", "--lockstep-timeout", "--rt-priority", "--cpu"}
)


def build_parser() -> ArgumentParser:
    """The ``ballbot-rt`` parser, one subcommand per module of SUBCOMMAND_MODULES."""
    import importlib

    parser = ArgumentParser(
        prog="ballbot-rt",
        description="Ballbot real-time controller and CAN plant simulator.",
        epilog="Exit: 0 done (also a SIGINT/SIGTERM stop), 1 internal error, 2 bad input "
        "(one line, nothing written), 3 FAULT, 4 run completed but its records are "
        "incomplete (e.g. disk full).",
    )
    parser.add_argument(
        DEBUG_FLAG, action="store_true", help="full traceback on an internal error (any position)"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        module = importlib.import_module(f"{__package__}.{name}")
        module.add_parser(sub)
    return parser


def _main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(join_negative_values(argv, NUMBER_OPTIONS))
    return int(args.func(args))


def main(argv: Sequence[str] | None = None) -> int:
    """``ballbot-rt`` entry point; returns the exit code."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
