"""The cycle schedule of the wire protocol, read from the DBC (docs/DESIGN.md §4.1).

One home for every fact about *which* frames make up a control cycle and *who* sends
them: the SYNC, the cyclic answers to it and their sender nodes, the controller's
per-cycle drive commands, the heartbeats, the e-stop, the alive-counter arithmetic and
the bus-load formula. Everything else (link, check, simulator nodes, safety, session,
tools) imports it from here.

What the DBC says is derived from the DBC: a message is *per cycle* when its
``GenMsgCycleTime`` equals the SYNC's, it is an *answer* when a node other than the
controller sends it, a *heartbeat* when its cycle time is longer. The controller's logic
needs to know which answer carries the angles, the rates and each drive's status; those
roles are named once below (:data:`ROLE_NAMES`) and :meth:`Schedule.from_codec` checks
them against the derived sets, so editing the DBC without the code (or the other way
round) is a start-up error, not a silently different robot.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError
from .busload import bus_load_fraction, frame_bits
from .constants import COUNTER_MODULO, heartbeat_message

if TYPE_CHECKING:
    from .codec import Codec

__all__ = [
    "CONTROLLER",
    "COUNTER_MASK",
    "OPTIONAL_NODE_MESSAGES",
    "ROLE_NAMES",
    "YAW_DRIVE",
    "Schedule",
    "counter_delta",
    "cycle_counter",
    "frame_bits",
    "heartbeat_message",
    "next_counter",
    "position_wrap_counts",
]

CONTROLLER = "controller"  # node name of the controller in ``can.nodes`` and the DBC (BU_)

COUNTER_MASK = COUNTER_MODULO - 1  # the 4-bit alive counter wraps by design

#: The messages the controller's logic depends on, by role (checked against the DBC).
ROLE_NAMES: Mapping[str, str] = {
    "sync": "SYNC",
    "estop": "ESTOP",
    "imu_angles": "IMU_ANGLES",
    "imu_rates": "IMU_RATES",
    "drive_x_status": "DRIVE_X_STATUS",
    "drive_y_status": "DRIVE_Y_STATUS",
    "drive_cmd": "DRIVE_CMD",  # the x and y drives' group command (docs/DESIGN.md §4.5)
}


#: What each non-controller node transmits (cyclic answers + heartbeat), by node name;
#: :meth:`Schedule.from_codec` checks it against the DBC's senders.
NODE_MESSAGES: Mapping[str, tuple[str, ...]] = {
    "imu": ("IMU_ANGLES", "IMU_RATES", "HEARTBEAT_IMU"),
    "drive_x": ("DRIVE_X_STATUS", "HEARTBEAT_DRIVE_X"),
    "drive_y": ("DRIVE_Y_STATUS", "HEARTBEAT_DRIVE_Y"),
}
#: The measurement signals in each node's cyclic answers (checked against the DBC).
MEASUREMENT_SIGNALS: Mapping[str, tuple[str, ...]] = {
    "imu": ("Pitch", "Roll", "Yaw", "PitchRate", "RollRate", "YawRate"),
    "drive_x": ("Position", "Velocity"),
    "drive_y": ("Position", "Velocity"),
}
COMMAND_MESSAGES: tuple[str, ...] = (ROLE_NAMES["drive_cmd"],)
#: The signal of a command that all its drives receive; every other signal of it is the
#: current of the one drive that receives it (DBC signal receivers: a drive's field).
COMMAND_ENABLE_SIGNAL = "Enable"
#: The drives in axis order (x, y; the yaw drive last when scheduled).
DRIVE_NODES: tuple[str, ...] = ("drive_x", "drive_y")
#: The cyclic answers to each SYNC, in frame-id order (checked against the DBC).
ANSWER_MESSAGES: tuple[str, ...] = tuple(
    ROLE_NAMES[r] for r in ("imu_angles", "imu_rates", "drive_x_status", "drive_y_status")
)
#: :attr:`Schedule.per_cycle` of every DBC that :meth:`Schedule.from_codec` accepts.
PER_CYCLE_MESSAGES: tuple[str, ...] = (ROLE_NAMES["sync"], *ANSWER_MESSAGES, *COMMAND_MESSAGES)
MAX_DBC_BYTES = 1 << 20  # frame_lengths reads no more (ballbot.dbc is ~15 KB)
_BO_LINE = re.compile(r"^BO_\s+(\d+)\s+(\w+)\s*:\s*(\d+)\s+(\w+)", re.MULTILINE)


def frame_lengths(path: Path) -> tuple[tuple[int, ...], int] | None:
    """(DLCs of :data:`PER_CYCLE_MESSAGES`, the longest heartbeat DLC) from the DBC's
    ``BO_`` lines alone, or None when the file is not plainly such a DBC.

    The bus-load check of the config loader needs only these; reading them without
    cantools keeps ``ballbot-plan`` from importing cantools and python-can (README
    "Start-up"). None sends the caller to the full codec, which names the problem.
    """
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_DBC_BYTES + 1)
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    if len(raw) > MAX_DBC_BYTES:
        return None
    dlcs: dict[str, int] = {}
    heartbeats: list[int] = []
    for _frame_id, name, dlc_text, sender in _BO_LINE.findall(text):
        dlc = int(dlc_text)
        if name in dlcs or not 0 <= dlc <= 8:
            return None
        dlcs[name] = dlc
        if name == heartbeat_message(_node(sender)):
            heartbeats.append(dlc)
    if not heartbeats or any(n not in dlcs for n in PER_CYCLE_MESSAGES):
        return None
    return tuple(dlcs[n] for n in PER_CYCLE_MESSAGES), max(heartbeats)


#: The optional yaw drive (docs/DESIGN.md §8.8): a third drive node in the DBC, part of the
#: schedule (answers, commands, heartbeats, bus load, kernel filters) only when configured
#: (``drive.yaw``; ``Codec.from_config`` passes it). Its entries follow the x/y drives'.
YAW_DRIVE = "drive_z"
OPTIONAL_NODE_MESSAGES: Mapping[str, tuple[str, ...]] = {
    YAW_DRIVE: ("DRIVE_Z_STATUS", "HEARTBEAT_DRIVE_Z"),
}
OPTIONAL_MEASUREMENT_SIGNALS: Mapping[str, tuple[str, ...]] = {
    YAW_DRIVE: ("Position", "Velocity"),
}
OPTIONAL_COMMANDS: Mapping[str, str] = {YAW_DRIVE: "DRIVE_Z_CMD"}


def position_wrap_counts(codec: Codec) -> int:
    """Encoder counts after which the drives' Position field wraps (2^bits, from the DBC;
    docs/DESIGN.md §4.5): the x drive's status, its first measurement signal."""
    status = codec[ROLE_NAMES["drive_x_status"]]
    name = MEASUREMENT_SIGNALS["drive_x"][0]
    return 1 << next(s.length_bits for s in status.signals if s.name == name)


def cycle_counter(cycle: int) -> int:
    """The SYNC counter of control cycle ``cycle`` (cycle index mod 16)."""
    return cycle & COUNTER_MASK


def next_counter(counter: int) -> int:
    """The alive counter after ``counter`` (wraps at 16)."""
    return (counter + 1) & COUNTER_MASK


def counter_delta(newer: int, older: int) -> int:
    """How many counts ``newer`` is ahead of ``older``, modulo 16 (0..15)."""
    return (newer - older) & COUNTER_MASK


def _node(dbc_node: str) -> str:
    return dbc_node.lower()


@dataclass(frozen=True)
class Schedule:
    """Which frames one control cycle consists of, and who sends them (from the DBC)."""

    period_ms: int  # GenMsgCycleTime of SYNC: the DBC's nominal control period
    sync: str
    estop: str
    answers: tuple[str, ...]  # cyclic answers to each SYNC, in the DBC's frame-id order
    answer_nodes: tuple[str, ...]  # the node sending each answer (DBC senders)
    commands: tuple[str, ...]  # the controller's per-cycle drive commands
    command_nodes: tuple[str, ...]  # the drives, in axis order (x, y[, yaw])
    # per drive (axis order): (command message, index of its current among the payload
    # signals, index of the Enable signal) — a drive's field (DBC signal receivers)
    command_fields: tuple[tuple[str, int, int], ...]
    heartbeats: Mapping[str, str]  # node → its heartbeat message
    senders: Mapping[str, str]  # message → its (single) sender node; ESTOP: any
    roles: Mapping[str, str]  # ROLE_NAMES, validated
    optional_nodes: tuple[str, ...] = ()  # the optional nodes scheduled (yaw drive)

    @property
    def has_yaw_drive(self) -> bool:
        """True when the yaw drive (:data:`YAW_DRIVE`) is part of the schedule."""
        return YAW_DRIVE in self.optional_nodes

    @classmethod
    def from_codec(cls, codec: Codec, optional_nodes: frozenset[str] = frozenset()) -> Schedule:
        """Derive the schedule from the codec's DBC; ConfigError if it breaks the roles.

        ``optional_nodes`` (:data:`OPTIONAL_NODE_MESSAGES`) are scheduled; the DBC's other
        optional nodes and their messages are left out as if absent."""
        path = str(codec.dbc_path)
        unknown = set(optional_nodes) - set(OPTIONAL_NODE_MESSAGES)
        if unknown:
            raise ConfigError(path, "schedule", f"unknown optional nodes {sorted(unknown)}")
        left_out = {
            *(m for n, ms in OPTIONAL_NODE_MESSAGES.items() if n not in optional_nodes for m in ms),
            *(m for n, m in OPTIONAL_COMMANDS.items() if n not in optional_nodes),
        }
        enabled = [n for n in OPTIONAL_NODE_MESSAGES if n in optional_nodes]

        def bad(detail: str) -> ConfigError:
            return ConfigError(path, "schedule", detail)

        for role, name in ROLE_NAMES.items():
            if name not in codec:
                raise bad(f"no message {name!r} (the {role} of every cycle)")
        sync = codec[ROLE_NAMES["sync"]]
        period_ms = sync.cycle_time_ms
        if not period_ms:
            raise bad(f"{sync.name} has no GenMsgCycleTime")
        estop = codec[ROLE_NAMES["estop"]]
        if estop.send_type != "Event":
            raise bad(f"{estop.name} must be an event message (GenMsgSendType Event)")
        senders: dict[str, str] = {}
        answers: list[Any] = []
        commands: list[Any] = []
        heartbeats: dict[str, str] = {}
        for mc in sorted(codec, key=lambda m: m.frame_id):
            if mc is estop or mc.name in left_out:
                continue
            if len(mc.senders) != 1:
                raise bad(f"{mc.name} must have exactly one sender, has {list(mc.senders)}")
            node = _node(mc.senders[0])
            senders[mc.name] = node
            if mc.name == heartbeat_message(node):
                heartbeats[node] = mc.name
            elif mc is sync:
                if node != CONTROLLER:
                    raise bad(f"{mc.name} must be sent by the controller, not {node}")
            elif mc.cycle_time_ms == period_ms:
                (commands if node == CONTROLLER else answers).append(mc)
            else:
                raise bad(
                    f"{mc.name}: cycle time {mc.cycle_time_ms} ms is neither the SYNC's "
                    f"{period_ms} ms nor a heartbeat"
                )
        answer_names = tuple(m.name for m in answers)
        expected = ANSWER_MESSAGES + tuple(OPTIONAL_NODE_MESSAGES[n][0] for n in enabled)
        if answer_names != expected:
            raise bad(f"cyclic answers are {list(answer_names)}, the controller reads {expected}")
        command_names = tuple(m.name for m in commands)
        expected_cmd = COMMAND_MESSAGES + tuple(OPTIONAL_COMMANDS[n] for n in enabled)
        if command_names != expected_cmd:
            raise bad(f"per-cycle commands are {list(command_names)}, expected {expected_cmd}")
        node_messages = {**NODE_MESSAGES, **{n: OPTIONAL_NODE_MESSAGES[n] for n in enabled}}
        measurements = {
            **MEASUREMENT_SIGNALS,
            **{n: OPTIONAL_MEASUREMENT_SIGNALS[n] for n in enabled},
        }
        for node, msgs in node_messages.items():
            derived = tuple(
                n for n in sorted(senders, key=lambda n: codec[n].frame_id) if senders[n] == node
            )
            if derived != msgs:
                raise bad(f"node {node} sends {list(derived)} in the DBC, expected {list(msgs)}")
            answer_signals = {s for n in msgs if n in answer_names for s in codec[n].signal_names}
            missing = set(measurements[node]) - answer_signals
            if missing:
                raise bad(f"node {node}'s answers lack the signals {sorted(missing)}")
        command_nodes: list[str] = []
        command_fields: list[tuple[str, int, int]] = []
        for m in commands:
            drives = {_node(r) for r in m.receivers}
            dbc_signals = {s.name: s for s in codec.database.get_message_by_name(m.name).signals}
            if COMMAND_ENABLE_SIGNAL not in m.signal_names:
                raise bad(f"{m.name} has no signal {COMMAND_ENABLE_SIGNAL}")
            enable = m.signal_names.index(COMMAND_ENABLE_SIGNAL)
            if {_node(r) for r in dbc_signals[COMMAND_ENABLE_SIGNAL].receivers} != drives:
                raise bad(f"{m.name}.{COMMAND_ENABLE_SIGNAL} must reach all its drives")
            for i, name in enumerate(m.signal_names):
                if i == enable:
                    continue
                receivers = [_node(r) for r in dbc_signals[name].receivers]
                if len(receivers) != 1:
                    raise bad(f"{m.name}.{name} must have exactly one receiver (its drive)")
                command_nodes.append(receivers[0])
                command_fields.append((m.name, i, enable))
        expected_nodes = DRIVE_NODES + tuple(enabled)
        if tuple(command_nodes) != expected_nodes:
            raise bad(f"the commands drive {command_nodes}, expected {list(expected_nodes)}")
        return cls(
            period_ms=period_ms,
            sync=sync.name,
            estop=estop.name,
            answers=answer_names,
            answer_nodes=tuple(senders[n] for n in answer_names),
            commands=command_names,
            command_nodes=tuple(command_nodes),
            command_fields=tuple(command_fields),
            heartbeats=heartbeats,
            senders=senders,
            roles=dict(ROLE_NAMES),
            optional_nodes=tuple(enabled),
        )

    @property
    def per_cycle(self) -> tuple[str, ...]:
        """Every frame of one cycle in bus order: SYNC, the answers, the commands."""
        return (self.sync, *self.answers, *self.commands)

    @property
    def controller_sends(self) -> tuple[str, ...]:
        """Ids only the controller may send (another sender on them drives the motors)."""
        return (self.sync, *self.commands, self.heartbeats[CONTROLLER])

    def node_messages(self, node: str) -> tuple[str, ...]:
        """The cyclic messages and the heartbeat that ``node`` sends (DBC senders)."""
        return tuple(n for n, s in self.senders.items() if s == node and n != self.sync)

    def node_answers(self, node: str) -> tuple[str, ...]:
        """The cyclic answers ``node`` sends to each SYNC."""
        return tuple(a for a, s in zip(self.answers, self.answer_nodes, strict=True) if s == node)

    def controller_rx_ids(self, codec: Codec, nodes: Mapping[str, int]) -> list[int]:
        """Every CAN id the controller must receive (kernel filters on socketcan)."""
        names = [*self.answers, *(self.heartbeats[n] for n in nodes), self.estop]
        names += [self.sync, *self.commands]  # ours: someone else sending them is a fault
        return [codec[n].frame_id for n in names]

    def simulator_rx_ids(self, codec: Codec) -> list[int]:
        """Every CAN id the simulated nodes must receive: e-stop, SYNC, the commands."""
        return [codec[n].frame_id for n in (self.estop, self.sync, *self.commands)]

    def bus_load(
        self, codec: Codec, rate_hz: float, bitrate: int, n_nodes: int, heartbeat_period_s: float
    ) -> dict[str, Any]:
        """Bus load of the cyclic schedule (the one formula; docs/DESIGN.md §4.5)."""
        nom = worst = 0
        frames = []
        for name in self.per_cycle:
            mc = codec[name]
            b_nom, b_worst = frame_bits(mc.dlc, stuffed=False), frame_bits(mc.dlc)
            nom += b_nom
            worst += b_worst
            frames.append({"name": name, "dlc": mc.dlc, "bits": b_nom, "bits_worst": b_worst})
        hb_per_s = n_nodes / heartbeat_period_s
        hb = (n_nodes, heartbeat_period_s, codec[self.heartbeats[CONTROLLER]].dlc)
        dlcs = [f["dlc"] for f in frames]
        load_nom = bus_load_fraction(dlcs, rate_hz, bitrate, *hb, stuffed=False)
        load_worst = bus_load_fraction(dlcs, rate_hz, bitrate, *hb, stuffed=True)
        return {
            "rate_hz": rate_hz,
            "bitrate": bitrate,
            "frames_per_cycle": len(self.per_cycle),
            "bits_per_cycle": nom,
            "bits_per_cycle_worst": worst,
            "cycle_time_us": nom / bitrate * 1e6,
            "cycle_time_us_worst": worst / bitrate * 1e6,
            "heartbeats_per_s": hb_per_s,
            "load_percent": 100.0 * load_nom,
            "load_percent_worst": 100.0 * load_worst,
            "frames": frames,
        }
