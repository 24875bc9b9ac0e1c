"""Shared CLI plumbing: one error line + exit code, never a traceback; bounded arguments.

Exit codes (README "Exit codes", docs/ARCHITECTURE.md): 0 done (also a stop by
SIGINT/SIGTERM), 1 internal error (a bug: ``internal error: <Type>: <msg>``, the
traceback only with ``--debug``), 2 bad input (``error: …``, nothing written), 3 FAULT,
4 the run completed but its records are incomplete (e.g. a full disk).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import re
import signal
import sys
import tempfile
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import EXIT_RECORDS_INCOMPLETE, BallbotError, UsageError

if TYPE_CHECKING:
    from ..config import HwConfig

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_FAULT = 3
__all__ = [
    "EXIT_FAULT",
    "EXIT_INTERNAL",
    "EXIT_OK",
    "EXIT_RECORDS_INCOMPLETE",
    "EXIT_USAGE",
    "ArgumentParser",
    "StartupInterrupted",
    "add_plant_option",
    "bounded_float",
    "bounded_int",
    "check_log_dir",
    "check_out_path",
    "defer_signals",
    "join_negative_values",
    "load_robot_config",
    "parse_seed",
    "parse_xy",
    "phase",
    "run_main",
    "run_name",
    "safe_run_name",
    "with_plant",
]

DEBUG_FLAG = "--debug"
#: Seeds go to numpy's SeedSequence; the same bound as ``sim.seed``'s 32-bit range.
SEED_MAX = 2**32 - 1
RUN_NAME_MAX_CHARS = 64
_RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        """Exit 2 with one ``prog: error: …`` line on stderr (argparse override)."""
        self.exit(EXIT_USAGE, f"{self.prog}: error: {_one_line(message)}\n")


# --- signals during start-up ----------------------------------------------------------------


class StartupInterrupted(BaseException):
    """SIGINT/SIGTERM before a command's own handlers took over (a clean stop, exit 0).

    A ``BaseException`` (like ``KeyboardInterrupt``) so ``except Exception`` on the way
    does not swallow it.
    """

    def __init__(self, signame: str, phase: str) -> None:
        super().__init__(signame)
        self.signame = signame
        self.phase = phase  # what it interrupted, e.g. "during start-up: nothing was started"


STARTUP_PHASE = "during start-up: nothing was started"
_phase = [STARTUP_PHASE]  # what a start-up signal interrupted (see phase)


@contextmanager
def phase(text: str) -> Iterator[None]:
    """Say what a SIGINT/SIGTERM interrupts inside the block (``while planning: …``)."""
    _phase.append(text)
    try:
        yield
    finally:
        _phase.pop()


def _raise_startup(signum: int, _frame: Any) -> None:
    raise StartupInterrupted(signal.Signals(signum).name, _phase[-1])


def _unraisable_hook(previous: Callable[[Any], None]) -> Callable[[Any], None]:
    """A start-up signal that landed in a callback Python cannot raise from (a weakref or
    import-lock callback, a ``__del__``): Python would print "Exception ignored" and go on
    starting. Deliver the signal again instead, from a timer thread (raised here it would land in
    the same callback), so it stops the process at the next point that can raise (or
    reaches the command's own handler, a controlled stop)."""

    def hook(args: Any) -> None:
        if isinstance(args.exc_value, StartupInterrupted):
            signum = signal.Signals[args.exc_value.signame]
            # a moment later, once this hook has returned; landing in another such
            # callback comes back here and is delivered again
            again = threading.Timer(0.005, os.kill, args=(os.getpid(), signum))
            again.daemon = True
            again.start()
            return
        previous(args)

    return hook


def _ignore(_signum: int, _frame: Any) -> None:
    """The run is over and being reported: a late signal changes nothing."""


def _install(handler: Any) -> dict[int, Any]:
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def _restore(previous: dict[int, Any]) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


@contextmanager
def defer_signals() -> Iterator[None]:
    """SIGINT/SIGTERM ignored inside the block: the run is over, its summary is being
    printed and its exit code (3, 4) must not be lost to a late signal."""
    previous = _install(_ignore)
    try:
        yield
    finally:
        _restore(previous)


# --- the entry point -----------------------------------------------------------------------


MAX_LINE_CHARS = 1000  # an error line quoting a 1 MB argument stays readable


def _one_line(text: object) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= MAX_LINE_CHARS else line[: MAX_LINE_CHARS - 1] + "…"


class _StderrHandler(logging.Handler):
    """Writes to whatever ``sys.stderr`` is at the time (tests swap it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:
            self.handleError(record)


class _CliFormatter(logging.Formatter):
    """``warning: …`` / ``error: …`` lines; information as it is."""

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if record.levelno >= logging.WARNING:
            text = f"{record.levelname.lower()}: {text}"
        return text


def configure_logging(level: int = logging.INFO) -> None:
    """Diagnostics of the package (``logging.getLogger(__name__)``) to stderr, one line each.

    Results go to stdout; only the package's own loggers are shown (not python-can's).
    """
    pkg = logging.getLogger("ballbot_rt")
    if any(getattr(h, "_ballbot_cli", False) for h in pkg.handlers):
        return
    handler = _StderrHandler()
    handler.setFormatter(_CliFormatter())
    handler._ballbot_cli = True  # type: ignore[attr-defined]
    pkg.addHandler(handler)
    pkg.setLevel(level)
    pkg.propagate = False


def run_main(handler: Callable[[Sequence[str]], int], argv: Sequence[str] | None) -> int:
    """Call ``handler(argv)`` and map every outcome to an exit code and at most one line.

    SIGINT/SIGTERM handlers are installed first (a signal while imports, configuration,
    plans or the bus are being loaded is a clean stop, exit 0); commands that run
    (``run``, ``balance``, ``sim``) replace them with their own controlled stop.
    """
    previous = _install(_raise_startup)
    previous_hook = threading.excepthook
    previous_unraisable = sys.unraisablehook
    sys.unraisablehook = _unraisable_hook(previous_unraisable)
    configure_logging()
    try:
        args = list(sys.argv[1:] if argv is None else argv)
        cut = args.index("--") if "--" in args else len(args)
        debug = DEBUG_FLAG in args[:cut]
        args = [a for a in args[:cut] if a != DEBUG_FLAG] + args[cut:]
        threading.excepthook = _thread_hook(debug)
        try:
            return handler(args)
        except StartupInterrupted as exc:
            print(f"stopped by {exc.signame} {exc.phase}", file=sys.stderr)
            return EXIT_OK
        except BallbotError as exc:
            print(f"error: {_one_line(exc)}", file=sys.stderr)
            return exc.exit_code
        except KeyboardInterrupt:  # SIGINT in a thread other than the main one
            print("interrupted", file=sys.stderr)
            return 130
        except BrokenPipeError:
            return EXIT_OK
        except Exception as exc:  # a bug: one line (the drives are already safe, see loop.py)
            if debug:
                traceback.print_exc()
            print(f"internal error: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
            return EXIT_INTERNAL
    except StartupInterrupted as exc:  # the signal came while an error was being reported
        print(f"stopped by {exc.signame}", file=sys.stderr)
        return EXIT_OK
    finally:
        threading.excepthook = previous_hook
        sys.unraisablehook = previous_unraisable
        _restore(previous)


def _thread_hook(debug: bool) -> Callable[[Any], None]:
    """A helper thread (simulator, logger) dying: one line too, the traceback with --debug."""

    def hook(args: Any) -> None:
        if debug:
            traceback.print_exception(args.exc_type, args.exc_value, args.exc_traceback)
        name = args.thread.name if args.thread is not None else "?"
        print(
            f"internal error in thread {name}: {args.exc_type.__name__}: "
            f"{_one_line(args.exc_value)}",
            file=sys.stderr,
        )

    return hook


#: A value that argparse would take for an option because it starts with '-':
#: ``-1,0``, ``-0.5``, ``-1e3``, ``-inf`` (the type then says what is wrong with it).
_NEGATIVE_VALUE = re.compile(r"-(?:\d|\.\d|inf|nan)[0-9a-z.,+\- ]*", re.IGNORECASE)


def join_negative_values(argv: Sequence[str], options: frozenset[str]) -> list[str]:
    """``--to -1,0`` → ``--to=-1,0`` for the value-taking ``options``.

    argparse takes a token starting with '-' after an option for another option unless it
    is a plain negative number (``-1``, not ``-1,0`` or ``-1e3``), so coordinates like
    ``--to -1,0`` would need ``--to=-1,0``. Stops at ``--``.
    """
    out: list[str] = []
    i = 0
    args = list(argv)
    while i < len(args):
        a = args[i]
        if a == "--":
            out.extend(args[i:])
            break
        if a in options and i + 1 < len(args) and _NEGATIVE_VALUE.fullmatch(args[i + 1]):
            out.append(f"{a}={args[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


# --- argument types (argparse ``type=``; the bounds are stated in --help) -------------------


def bounded_float(
    lo: float, hi: float, *, unit: str = "s", lo_open: bool = False
) -> Callable[[str], float]:
    """argparse type: a finite float in [lo, hi] (``lo_open``: (lo, hi])."""
    u = f" {unit}" if unit else ""
    if lo_open and lo == 0.0:
        desc = f"a positive number ≤ {hi:g}{u}"
    else:
        desc = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]{u}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {desc}, got {text[:80]!r}") from None
        if not (math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi):
            raise argparse.ArgumentTypeError(f"expected {desc}, got {text[:80]!r}")
        return v

    parse.__name__ = "number"
    return parse


def bounded_int(lo: int, hi: int, *, what: str = "an integer") -> Callable[[str], int]:
    """argparse type: an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            v = int(text.strip(), 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} {lo}..{hi}, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected {what} {lo}..{hi}, got {text!r}")
        return v

    parse.__name__ = "integer"
    return parse


MAX_PORT = 65535


def parse_live(text: str) -> tuple[str | None, int]:
    """argparse type of ``--live [ADDR:]PORT``: (address or None, port 0..65535; 0: any free)."""
    host, sep, port_text = text.strip().rpartition(":")
    if len(text) > 300:
        raise argparse.ArgumentTypeError(f"expected [ADDR:]PORT, got {text[:80]!r}…")
    host = host.strip("[]") if sep else ""
    try:
        port = int(port_text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected [ADDR:]PORT, got {text!r}") from None
    if not 0 <= port <= MAX_PORT:
        raise argparse.ArgumentTypeError(f"expected a port 0..{MAX_PORT}, got {text!r}")
    if sep and not host:
        raise argparse.ArgumentTypeError(f"expected ADDR:PORT, got {text!r}")
    return (host or None), port


def parse_host(text: str) -> str:
    """argparse type of ``--live-host``: an address or host name (1–253 characters, no spaces)."""
    t = text.strip().strip("[]")
    if not 0 < len(t) <= 253 or any(ch.isspace() or ord(ch) < 32 for ch in t) or "/" in t:
        raise argparse.ArgumentTypeError(f"expected an address or host name, got {text[:80]!r}")
    return t


def parse_seed(text: str) -> int:
    """argparse type: a simulator seed, 0 ≤ N < 2**32."""
    try:
        v = int(text.strip(), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"expected a seed ≥ 0 and < 2**32, got {text!r}")
    return v


def parse_xy(text: str, what: str = "X,Y", max_abs: float = math.inf) -> tuple[float, ...]:
    """Parse 'a,b[,c,…]' numbers for argparse ``type=``; finite values (|v| ≤ max_abs) only."""
    parts = text.split(",")
    if len(parts) > 16:
        raise argparse.ArgumentTypeError(f"expected {what}, got {len(parts)} numbers")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what} as numbers, got {text[:80]!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers for {what}, got {text!r}")
    if any(abs(v) > max_abs for v in values):
        raise argparse.ArgumentTypeError(
            f"expected {what} with every |value| ≤ {max_abs:g}, got {text!r}"
        )
    return values


def load_robot_config(path: str | None) -> Any:
    """app.robot.load_robot_config, imported when a command runs (``--help`` stays light)."""
    from ..app.robot import load_robot_config as load

    return load(path)


# --- run names and the log directory ----------------------------------------------------


def run_name(text: str) -> str:
    """argparse type for ``--name``: refused (not rewritten) unless a safe file name."""
    if len(text) > RUN_NAME_MAX_CHARS or not _RUN_NAME.fullmatch(text):
        raise argparse.ArgumentTypeError(
            f"expected 1–{RUN_NAME_MAX_CHARS} letters, digits, '.', '_' or '-' not starting "
            f"with '.', '_' or '-', got {text[:80]!r}" + ("…" if len(text) > 80 else "")
        )
    return text


def safe_run_name(text: str) -> str:
    """A default run name from e.g. a plan file's stem: unsafe characters → '_', ≤ 64."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", text)[:RUN_NAME_MAX_CHARS]
    if not name or not name[0].isalnum():
        name = ("run-" + name)[:RUN_NAME_MAX_CHARS]
    return name


def check_log_dir(text: str, option: str = "--log-dir") -> Path:
    """Refuse a log directory that cannot hold run dirs — before anything starts.

    The directory (or, if it does not exist yet, its nearest existing ancestor, where it
    will be created) must be a directory in which a probe file can be created and removed;
    nothing is created otherwise (the run creates the directory itself).
    """
    if "\x00" in text:  # Path.exists() says False for it; mkdir would raise ValueError
        raise UsageError(f"{option} {text!r}: contains a NUL byte")
    path = Path(text)
    try:
        if path.exists() and not path.is_dir():
            raise UsageError(f"{option} {text}: not a directory")
        probe_dir = path.absolute()
        while not probe_dir.exists() and probe_dir != probe_dir.parent:
            probe_dir = probe_dir.parent
        if not probe_dir.is_dir():
            raise UsageError(f"{option} {text}: {probe_dir} is a file, not a directory")
        fd, probe = tempfile.mkstemp(prefix=".ballbot-probe-", dir=probe_dir)
        os.close(fd)
        os.unlink(probe)
    except UsageError:
        raise
    except (OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise UsageError(f"{option} {text}: cannot write there ({reason})") from None
    return path


def check_out_path(path: str, option: str) -> Path:
    """An output file's path: not a directory, in an existing writable directory."""
    if "\x00" in path:
        raise UsageError(f"{option} {path!r}: contains a NUL byte")
    p = Path(path)
    try:
        if p.is_dir():
            raise UsageError(f"{option} {path}: is a directory")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise UsageError(f"{option} {path}: directory {parent} does not exist")
        if not os.access(parent, os.W_OK):
            raise UsageError(f"{option} {path}: directory {parent} is not writable")
    except ValueError as exc:  # e.g. an embedded NUL
        raise UsageError(f"{option} {path!r}: {exc}") from None
    return p


def _plant_name(text: str) -> str:
    """argparse type of ``--plant``: one of config.PLANT_BACKENDS (imported only then)."""
    from ..config import PLANT_BACKENDS

    if text not in PLANT_BACKENDS:
        raise argparse.ArgumentTypeError(
            f"invalid choice: {text[:80]!r} (choose from {', '.join(PLANT_BACKENDS)})"
        )
    return text


def add_plant_option(p: argparse.ArgumentParser) -> None:
    """``--plant planar|mujoco``: the simulator's plant backend, overriding ``sim.plant``."""
    p.add_argument(
        "--plant",
        type=_plant_name,
        metavar="planar|mujoco",
        help="simulator plant: planar (Eq. 1 per plane) or mujoco (3-D rigid bodies, "
        "docs/DESIGN.md §8) (default sim.plant)",
    )


def with_plant(cfg: HwConfig, plant: str | None) -> HwConfig:
    """``cfg`` with ``sim.plant`` = ``plant`` (unchanged when ``plant`` is None)."""
    if plant is None or plant == cfg.sim.plant:
        return cfg
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, plant=plant))
