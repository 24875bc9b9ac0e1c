"""The drive-profile contract: what a profile adapter does for the link (docs/DESIGN.md §9.1).

A profile sits *below* the :class:`~ballbot_rt.runtime.link.ControllerLink` interface: the
loop still calls ``send_sync`` → ``collect``/``drain`` → ``send_commands(i_x, i_y, enable)``
→ ``send_estop(reason)``, and reads the link's :class:`CycleFrames`. The link hands every
frame on one of the adapter's ids to the adapter, which writes the axis's slots
(θ, θ̇, drive state, fault bits, profile error) and marks the axis's answer fresh; the
safety monitor then runs its unchanged checks (``stale``, ``sensor_timeout``,
``drive_fault``, ``heartbeat_timeout`` …) on those slots.

Axes are a configured list (``drives.axes``: ``x``, ``y``, optionally ``yaw``), in the
order of the link's per-axis answers; the adapter never names an axis itself.
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can

__all__ = ["PROFILES", "AxisSpec", "DriveAdapter", "DriveStatus", "SendFn"]

#: ``drives.profile`` values (config.py validates against this).
PROFILES: tuple[str, ...] = ("native", "odrive", "cia402")

SendFn = Callable[[can.Message], None]
"""How an adapter puts a frame on the bus (the link's counting sender)."""


class DriveStatus(enum.IntEnum):
    """A profile's drive state mapped onto the link's ``DriveState`` slot values."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2


@dataclass(frozen=True)
class AxisSpec:
    """One drive axis as the profile needs it (from ``drives.axes.<name>``).

    ``gear_ratio``: motor revolutions per ball revolution (relative to the body);
    ``direction``: +1 or −1, the sign between the motor's positive sense and the
    project's θ (docs/DESIGN.md §7.3); ``torque_constant_nm_per_a``: motor torque per
    motor ampere; the project's current unit is the motor ampere, so
    ``gear_ratio · torque_constant_nm_per_a`` = ``limits.torque_per_amp_nm`` (checked
    by the config loader). ``encoder_counts_per_rev``: counts per motor revolution for a
    profile that reports counts (0: the drive reports turns, as ODrive does).
    """

    name: str  # "x", "y", "yaw"
    node_id: int
    torque_constant_nm_per_a: float
    gear_ratio: float
    direction: int = 1
    encoder_counts_per_rev: int = 0


class DriveAdapter(abc.ABC):
    """Controller side of one drive profile for all configured axes.

    Per cycle (loop thread, no allocation of its own, no logging):

    * :meth:`on_sync` right after the project's SYNC (e.g. remote requests);
    * :meth:`handle` for every received frame on an id of :attr:`rx_ids`;
    * :meth:`send_commands` once with one current [A] per axis and the enable bit —
      it validates and clamps each value before encoding it;
    * :meth:`safe_stop` in the cycle a FAULT is detected (with the project's ESTOP).

    Not cyclic: :meth:`bring_up` before the loop (configuration, may wait for answers),
    :meth:`describe_error` when a fault text is built.
    """

    name: str = ""
    firmware: str = ""  # the firmware / standard version the profile was written against

    def __init__(self, axes: Sequence[AxisSpec], max_current_a: float) -> None:
        self.axes = tuple(axes)
        self.max_current_a = max_current_a

    @abc.abstractmethod
    def frame_ids(self) -> Mapping[str, int]:
        """Every CAN id this profile uses, by a readable name (for the collision check)."""

    @property
    @abc.abstractmethod
    def rx_ids(self) -> Mapping[int, tuple[int, int]]:
        """CAN id → (frame kind, axis index) of every frame the controller decodes."""

    @property
    @abc.abstractmethod
    def controller_ids(self) -> tuple[int, ...]:
        """Ids only the controller sends: a frame received on one is a foreign command."""

    @abc.abstractmethod
    def bind(self, frames: Any, answer_index: Sequence[int], hb_index: Sequence[int]) -> None:
        """Attach the link's CycleFrames; per axis its answer (fresh) and heartbeat slot."""

    @abc.abstractmethod
    def on_sync(self, send: SendFn, t_s: float) -> None:
        """Right after the SYNC of the cycle at ``t_s`` [s]."""

    @abc.abstractmethod
    def handle(self, kind: int, axis: int, msg: can.Message) -> None:
        """Decode one received frame into the bound CycleFrames."""

    @abc.abstractmethod
    def send_commands(self, send: SendFn, currents_a: Sequence[float], enable: bool) -> None:
        """This cycle's commands for every axis (currents [A] validated and clamped)."""

    @abc.abstractmethod
    def safe_stop(self, send: SendFn) -> None:
        """Command every drive safe now (the FAULT cycle, and after an exception)."""

    @abc.abstractmethod
    def describe_error(self, axis: int) -> str:
        """A one-line text of the axis's drive error for the FAULT reason."""

    def begin(self, t_s: float) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Start of the cycle at ``t_s`` [s], before its SYNC (default: nothing)."""

    def bring_up(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        *,
        poll: Callable[[], object] | None = None,
        timeout_s: float = 0.5,
    ) -> dict[str, Any]:
        """Non-cyclic configuration before the loop (``poll``: the in-process simulator's,
        called while waiting for answers); returns what was set and read back."""
        return {}
