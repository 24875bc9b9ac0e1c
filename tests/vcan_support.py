"""What every ``-m vcan`` test shares: the interface, why it is unusable, child processes.

The vcan tests need kernel SocketCAN with an up vcan interface: ``$BALLBOT_VCAN`` or
``vcan0`` (``sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link
set vcan0 up``; ``tools/vcan-vm`` boots a VM that has one). Elsewhere they are skipped
with the reason — unless ``BALLBOT_REQUIRE_VCAN=1`` (CI inside the VM): then they run,
and fail where vcan is missing, instead of silently skipping.

Import as ``from ..vcan_support import VCAN_MARKS`` and set ``pytestmark = VCAN_MARKS``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
VCAN = os.environ.get("BALLBOT_VCAN", "vcan0")
REQUIRE_VCAN = os.environ.get("BALLBOT_REQUIRE_VCAN", "") == "1"


def vcan_unavailable(iface: str = VCAN) -> str | None:
    """Why ``iface`` cannot carry SocketCAN frames here (None: it can)."""
    if not hasattr(socket, "AF_CAN"):
        return "no SocketCAN on this platform"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"kernel has no SocketCAN (AF_CAN: {exc.strerror})"
    ifdir = Path("/sys/class/net") / iface
    if not ifdir.exists():
        return f"no {iface} interface (set $BALLBOT_VCAN or create vcan0)"
    try:
        if not int((ifdir / "flags").read_text(), 16) & 0x1:
            return f"{iface} is down (ip link set {iface} up)"
    except (OSError, ValueError):
        pass
    return None


VCAN_REASON = vcan_unavailable()
VCAN_MARKS = [
    pytest.mark.vcan,
    pytest.mark.skipif(
        VCAN_REASON is not None and not REQUIRE_VCAN, reason=f"needs vcan: {VCAN_REASON}"
    ),
]


#: A gated ``ballbot-rt``: import first, then wait for the gate file, then run the command
#: (argv: gate, comma-separated modules, the command's arguments). Bounded: exits 124 if
#: the gate never opens.
_GATED = """
import importlib, pathlib, sys, time
from ballbot_rt.cli import rt
rt.build_parser()  # imports every subcommand module
for name in filter(None, sys.argv[2].split(",")):
    importlib.import_module(name)
gate, end = pathlib.Path(sys.argv[1]), time.monotonic() + 1800.0
while not gate.exists():
    if time.monotonic() > end:
        sys.exit(124)
    time.sleep(0.05)
sys.exit(rt.main(sys.argv[3:]))
"""


class CliProcess:
    """``ballbot-rt ARGS…`` as a child process, its stdout/stderr in files (no pipe fills).

    Under tools/vcan-vm a new Python process spends 10–60 s importing numpy/scipy/can:
    every wait here takes a generous timeout and never asserts on wall-clock time.
    ``preload`` (module names) starts it *gated*: it imports them (and every subcommand)
    at once, then waits for :meth:`open_gate` before running the command — so its
    start-up overlaps with another process's (the CiA 402 controller must not start its
    SDO bring-up before the simulated drives are on the bus).
    """

    def __init__(
        self,
        name: str,
        args: Sequence[str],
        log_dir: Path,
        *,
        preload: Sequence[str] | None = None,
    ) -> None:
        self.name = name
        self.args = list(args)
        log_dir.mkdir(parents=True, exist_ok=True)
        self.stdout_path = log_dir / f"{name}.stdout"
        self.stderr_path = log_dir / f"{name}.stderr"
        self.gate = log_dir / f"{name}.gate"
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        if preload is None:
            cmd = [sys.executable, "-m", "ballbot_rt.cli.rt", *self.args]
        else:
            self.gate.unlink(missing_ok=True)
            cmd = [sys.executable, "-c", _GATED, str(self.gate), ",".join(preload), *self.args]
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(
                cmd,
                cwd=REPO,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=err,
            )

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait_for_output(self, text: str, timeout_s: float) -> None:
        """Until ``text`` is on stdout; AssertionError if the process exits or time runs out."""
        end = time.monotonic() + timeout_s
        while text not in self.stdout():
            rc = self.proc.poll()
            if rc is not None:
                raise AssertionError(f"{self.name} exited ({rc}) before printing {text!r}")
            if time.monotonic() > end:
                raise AssertionError(f"{self.name}: no {text!r} on stdout within {timeout_s:g} s")
            time.sleep(0.2)

    def open_gate(self) -> None:
        """Let a gated process (``preload``) run its command."""
        self.gate.touch()

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still running after {timeout_s:g} s") from None

    def send_signal(self, sig: signal.Signals) -> None:
        self.proc.send_signal(sig)

    def stop(self) -> None:
        """Kill it if it is still running (test teardown)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)

    def report(self) -> str:
        return (
            f"----- {self.name}: ballbot-rt {' '.join(self.args)} (exit {self.proc.poll()})\n"
            f"--- stdout:\n{self.stdout()}\n--- stderr:\n{self.stderr()}"
        )


@contextlib.contextmanager
def cli_processes(log_dir: Path) -> Iterator[list[CliProcess]]:
    """A list to append :class:`CliProcess` es to; all are killed at the end, and on any
    failure their stdout/stderr are printed (pytest shows them with the failure)."""
    procs: list[CliProcess] = []
    try:
        yield procs
    except BaseException:
        for p in procs:
            p.stop()
            print(p.report())
        raise
    finally:
        for p in procs:
            p.stop()
