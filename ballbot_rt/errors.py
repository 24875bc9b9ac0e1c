"""One exception tree for the whole package (like python-can's ``CanError``).

The CLIs turn any :class:`BallbotError` into one line on stderr and an exit code
(docs/DESIGN.md §6.6): input errors exit 2, faults exit 3. Anything else is a bug (exit 1).
"""

from __future__ import annotations

#: Exit code of a run that completed (it would have exited 0) but whose records
#: (telemetry.npz, summary.json, can.log) could not all be written, e.g. a full disk.
#: A FAULT (3) takes precedence: the safety outcome matters more than the files.
EXIT_RECORDS_INCOMPLETE = 4


class BallbotError(Exception):
    """Root of every error this package raises on purpose."""

    exit_code = 2


class ConfigError(BallbotError):
    """A hardware/YAML configuration is malformed: names the file, the key, the expectation."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {problem}")


class PlanError(BallbotError):
    """A plan file is malformed, inconsistent, or planning failed."""


class UsageError(BallbotError):
    """Bad command-line arguments."""


class BusError(BallbotError):
    """The CAN bus could not be opened or used (missing interface, channel down, …)."""


class ProtocolError(BallbotError):
    """A CAN frame or database violates the wire protocol (hw_config/ballbot.dbc)."""


class FaultError(BallbotError):
    """A run ended in the FAULT state (safe stop done). Exit code 3."""

    exit_code = 3

    def __init__(self, reason: str, cycle: int | None = None) -> None:
        self.reason = reason
        self.cycle = cycle
        at = f" at cycle {cycle}" if cycle is not None else ""
        super().__init__(f"FAULT{at}: {reason}")


class DriveSetupError(BallbotError):
    """A drive refused or did not answer its start-up configuration: nothing armed. Exit 3.

    Raised before the loop starts (e.g. an SDO write aborted by a CiA 402 drive); the
    message names the drive, the object (index:sub-index), the value and the abort code.
    """

    exit_code = 3

    def __init__(self, drive: str, problem: str, *, abort_code: int | None = None) -> None:
        self.drive = drive
        self.problem = problem
        self.abort_code = abort_code
        super().__init__(f"{drive}: {problem} — nothing armed")
