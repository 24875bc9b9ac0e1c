"""Shared CLI plumbing: one error line + exit code, never a traceback for bad input."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from ..errors import BallbotError

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_FAULT = 3


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def run_main(handler: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None) -> int:
    """Call ``handler(argv)`` and map errors to docs/DESIGN.md §6.6 exit codes."""
    try:
        return handler(argv)
    except BallbotError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK


def parse_xy(text: str, what: str = "X,Y") -> tuple[float, ...]:
    """Parse 'a,b[,c,…]' numbers for argparse ``type=``; finite values only."""
    import math

    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what} as numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers for {what}, got {text!r}")
    return values
