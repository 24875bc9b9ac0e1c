"""The controller's CAN node (docs/DESIGN.md §4, docs/ARCHITECTURE.md "CAN protocol").

Per cycle k: :meth:`ControllerLink.send_sync` (counter k mod 16) → the IMU and drives
answer → :meth:`collect` / :meth:`drain` receive and classify the frames into the reused
:class:`CycleFrames` → the loop computes → :meth:`send_commands` (the group command
``DRIVE_CMD`` of the x and y drives, ``DRIVE_Z_CMD`` with the yaw drive; same counter).
Heartbeats (≈10 Hz) and the emergency stop are sent from here too.

Classification of a cyclic frame (``IMU_ANGLES``, ``IMU_RATES``, ``DRIVE_*_STATUS``):

1. CRC (codec) — a bad CRC counts a CRC error; nothing else in the frame is trusted.
   A drive status carries its sender implicitly (in the CRC, docs/DESIGN.md §4.5): a frame
   of another node fails the CRC, so it counts as a CRC error (the budget stops the robot),
   not as ``wrong_sender`` — a CRC that fits another node's id cannot be told from a
   corrupted frame (1 in 256 corrupted frames fits any given id);
2. sender — the configured node id, else ``wrong_sender`` (our own id: ``foreign``);
3. counter against the stream's last accepted one (:class:`E2EReceiver`, profile 1) — a
   REPEATED counter is a frozen/stale stream;
4. counter against this cycle's SYNC (:func:`check_echo`) — only a frame answering *this*
   SYNC is fresh; one answering an earlier SYNC arrived late (counted in ``frames_late``)
   and is stale data.

A frame is *fresh* (used for control) when 1–4 pass. A drive's Position is the encoder
count modulo 2^12 (the DBC field's width): each fresh one is unwrapped against the last
(the shortest way round; §4.5 bounds ball speed × gap so that this is unambiguous).
The echo proves freshness, so when
the profile-1 receiver reports WRONG_SEQUENCE (more frames lost in a row than
``max_delta_counter``, e.g. two dropped frames) but the echo matches, the stream is
re-synchronised on that frame instead of being rejected forever.

Any frame on an id only this controller sends (SYNC, DRIVE_CMD, DRIVE_Z_CMD, our
heartbeat) that is valid for some node id (for the commands: whose CRC fits any 4-bit id),
or any frame carrying our sender id, means another node is acting as the controller
(``foreign``). Only when the bus hands back our own frames (``receive_own_messages``
on) are frames with ``is_rx`` False skipped as ours: python-can's socketcan backend sets
``is_rx`` False for every frame *created on this host* (the kernel's MSG_DONTROUTE) — on
vcan that is every frame, e.g. all of a simulator process's answers — so without own
messages ``is_rx`` says nothing about who sent a frame.

Hot path: preallocated :class:`can.Message` objects whose ``data`` is overwritten in place,
the codec's precompiled struct-free encoders, a dict dispatch on the CAN id; the only
allocations are python-can's per-frame objects and the decoded tuples.
"""

from __future__ import annotations

import math
from typing import Any, cast

import can

from ..config import HwConfig
from ..errors import ConfigError, ProtocolError
from ..protocol.codec import Codec
from ..protocol.constants import FAULT_SIGNALS, IMU_STATUS_VALID, fold_fault_values
from ..protocol.e2e import E2EReceiver, E2EStatus, check_echo
from ..protocol.profiles import DriveAdapter, adapter_for
from ..protocol.schedule import CONTROLLER, COUNTER_MASK, position_wrap_counts

# The cyclic answers of one cycle (``Schedule.answers``: angles, rates, drive x, drive y
# and, when configured, the yaw drive — validated against the DBC) index
# ``CycleFrames.fresh`` and the telemetry's valid_mask.
_N_ANSWERS = 4  # without the yaw drive
_HEADER_VALUES = 3  # crc_ok, counter, sender precede the payload in a decoded tuple

# Dispatch codes (small ints: a dict lookup + an if-chain on the hot path); the cyclic
# answers' codes are their index in ``Schedule.answers``.
_K_IMU_ANGLES = 0
_K_IMU_RATES = 1
_K_DRIVE_X = 2
_K_DRIVE_Y = 3
_K_DRIVE_Z = 4  # the yaw drive (docs/DESIGN.md §8.8), when scheduled
_K_HEARTBEAT = 5
_K_ESTOP = 6
_K_OWN = 7  # an id only the controller sends
_K_PROFILE = 8  # a drive-profile frame (docs/DESIGN.md §9.1): handed to the adapter

_TWO_PI = 2.0 * math.pi
_ANY_NODE = range(16)  # every 4-bit node id: who an implicit-sender frame may be from
_DEG = math.pi / 180.0
# E2E verdicts as module constants (an enum member lookup per frame costs ≈ 0.1 µs)
_E2E_OK = E2EStatus.OK
_E2E_REPEATED = E2EStatus.REPEATED
_E2E_WRONG_SEQUENCE = E2EStatus.WRONG_SEQUENCE


class CycleFrames:
    """What arrived in one cycle (reset by :meth:`ControllerLink.begin_cycle`).

    Sensor values hold the *last fresh* value of each frame (the control law holds them
    through a missing frame; the safety monitor bounds how long). Angles in radians.
    """

    __slots__ = (
        "all_mask",
        "crc_errors",
        "describe_drive",
        "dphi_x",
        "dphi_y",
        "drive_state_x",
        "drive_state_y",
        "drive_state_z",
        "dtheta_x",
        "dtheta_y",
        "dtheta_z",
        "dyaw",
        "estop_sender",
        "fault_bits_x",
        "fault_bits_y",
        "fault_bits_z",
        "foreign_id",
        "foreign_sender",
        "frames_late",
        "fresh",
        "fresh_mask",
        "heard",
        "heartbeat_t",
        "imu_valid",
        "n_answers",
        "node_state",
        "phi_x",
        "phi_y",
        "stale",
        "theta_x",
        "theta_y",
        "theta_z",
        "tx_errors",
        "tx_errors_last",
        "unknown_frames",
        "wrong_sender",
        "wrong_sender_id",
        "yaw",
    )

    def __init__(self, n_nodes: int, n_answers: int = _N_ANSWERS) -> None:
        n = n_answers
        self.n_answers = n
        self.all_mask = (1 << n) - 1  # fresh_mask when every answer of the cycle is fresh
        self.fresh = [False] * n
        self.stale = [False] * n
        self.fresh_mask = 0
        self.phi_x = self.phi_y = 0.0
        self.dphi_x = self.dphi_y = 0.0
        self.yaw = 0.0  # body yaw ψ [rad], in [−π, π) (the wire's binary angle)
        self.dyaw = 0.0  # body gyro rate about the body z axis [rad/s]
        self.theta_x = self.theta_y = 0.0
        self.dtheta_x = self.dtheta_y = 0.0
        self.imu_valid = False
        self.drive_state_x = self.drive_state_y = 0
        self.fault_bits_x = self.fault_bits_y = 0
        # the yaw drive (if scheduled): body yaw relative to the ball [rad], its rate [rad/s]
        self.theta_z = self.dtheta_z = 0.0
        self.drive_state_z = self.fault_bits_z = 0
        self.heartbeat_t = [-math.inf] * n_nodes  # cycle time of the last heartbeat
        # mutate: equivalent[1 → 2] — any value but NodeState.FAULT means "no fault reported"
        self.node_state = [-1] * n_nodes
        self.heard = [False] * n_nodes
        self.crc_errors = 0
        self.frames_late = 0
        self.foreign_id = -1  # mutate: equivalent[1 → 2] — any negative id means none
        self.foreign_sender = -1
        self.wrong_sender_id = -1  # mutate: equivalent[1 → 2] — any negative id means none
        self.wrong_sender = -1
        self.estop_sender = -1  # mutate: equivalent[1 → 2] — any negative sender means none
        self.tx_errors = 0  # frames this cycle could not send (so far)
        self.tx_errors_last = 0  # … and in the whole previous cycle (SYNC, commands, …)
        self.unknown_frames = 0
        # A drive profile's text for an axis's drive error (None: the native fault bits)
        self.describe_drive: Any = None

    @property
    def all_fresh(self) -> bool:
        """True if every cyclic answer frame of this cycle has arrived."""
        return self.fresh_mask == self.all_mask

    @property
    def frames_missing(self) -> int:
        """Number of this cycle's cyclic answer frames not received."""
        return self.n_answers - self.fresh_mask.bit_count()


def check_unwrap_bound(cfg: HwConfig, codec: Codec) -> None:
    """Refuse a config whose fastest plausible ball could move half the wrapping
    Position's range between two fresh samples (docs/DESIGN.md §4.5)."""
    half_counts = position_wrap_counts(codec) // 2
    s = cfg.safety
    half_rad = half_counts * _TWO_PI / cfg.drive.encoder_counts_per_rev
    gap_s = (s.sensor_timeout_cycles + 1) * cfg.control.period_s
    travel_rad = s.sensor_max_ball_speed_radps * gap_s
    if travel_rad >= half_rad:
        raise ConfigError(
            cfg.source,
            "safety.sensor_timeout_cycles",
            f"the drives' Position wraps every {2 * half_counts} counts: at "
            f"safety.sensor_max_ball_speed_radps = {s.sensor_max_ball_speed_radps:g} the ball "
            f"turns {travel_rad:.3g} rad in {s.sensor_timeout_cycles + 1} cycles at "
            f"{cfg.control.rate_hz:g} Hz, not below half the wrap ({half_rad:.3g} rad)",
        )


class ControllerLink:
    """The controller node on one python-can bus handle."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        cfg: HwConfig,
        *,
        own_messages: bool | None = None,
        profile: DriveAdapter | bool | None = True,
    ) -> None:
        self.bus = bus
        self.codec = codec
        # Does ``bus`` deliver our own frames back (default: as configured)? Only then is
        # is_rx False "ours" (see the module docstring).
        self._skip_own = cfg.can.receive_own_messages if own_messages is None else own_messages
        nodes = cfg.can.nodes
        sched = codec.schedule
        self.schedule = sched
        self.node_id = nodes[CONTROLLER]
        # the nodes this schedule has (a configured but unscheduled node is not expected)
        self.node_names = tuple(n for n in nodes if n != CONTROLLER and n in sched.heartbeats)
        self._counts_to_rad = _TWO_PI / cfg.drive.encoder_counts_per_rev
        self.frames = CycleFrames(len(self.node_names), len(sched.answers))
        self.has_yaw_drive = sched.has_yaw_drive
        # mutate: equivalent[0 → 1] — begin_cycle sets it before any frame is sent or read
        self.sync_counter = 0
        self.rx_total = 0
        self.tx_errors_total = 0
        self.crc_errors_total = 0
        self.unknown_total = 0
        self._recv = bus.recv
        self._send = bus.send

        self._dispatch: dict[int, tuple[int, Any, int, int]] = {}
        # cyclic: (kind, codec, expected sender, index)
        self._rx: list[E2EReceiver] = []
        for i, name in enumerate(sched.answers):
            mc = codec[name]
            sender = nodes[sched.answer_nodes[i]]
            self._rx.append(E2EReceiver(sender, cfg.can.max_delta_counter))
            self._dispatch[mc.frame_id] = (i, mc, sender, i)
        for j, node in enumerate(self.node_names):
            mc = codec[sched.heartbeats[node]]
            self._dispatch[mc.frame_id] = (_K_HEARTBEAT, mc, nodes[node], j)
        estop = codec[sched.estop]
        self._dispatch[estop.frame_id] = (_K_ESTOP, estop, -1, 0)
        for name in sched.controller_sends:
            mc = codec[name]
            self._dispatch[mc.frame_id] = (_K_OWN, mc, self.node_id, 0)
        # The drive profile (docs/DESIGN.md §9.1): below this class's interface. ``True``:
        # the one cfg.drives.profile names (None for native, the E2E path above).
        self.profile: DriveAdapter | None = (
            adapter_for(cfg) if profile is True else (profile or None)
        )
        if self.profile is not None:
            self._bind_profile(sched, nodes)
        status_signals = codec[sched.answers[_K_DRIVE_X]].signal_names
        self._fault_first = _HEADER_VALUES + status_signals.index(FAULT_SIGNALS[0])

        self._sync = codec[sched.sync]
        # The group command: encode(counter, sender, current_x, current_y, enable); the yaw
        # drive's: encode(counter, sender, current_z, enable) — check the DBC agrees.
        self._cmd = codec[sched.commands[0]]
        self._cmd_z = codec[sched.commands[1]] if self.has_yaw_drive else None
        layout = [(self._cmd.name, 0, 2), (self._cmd.name, 1, 2)]
        if self._cmd_z is not None:
            layout.append((self._cmd_z.name, 0, 1))
        if list(sched.command_fields) != layout or len(self._cmd.signals) != 3:
            raise ProtocolError(
                f"{codec.dbc_path}: the drive commands' fields are {list(sched.command_fields)},"
                f" the link sends {layout}"
            )
        # Position unwrapping (docs/DESIGN.md §4.5): the field's modulus, per drive the last
        # raw count and the unwrapped count (starting at 0: the first sample is its own value)
        wrap = position_wrap_counts(codec)
        self._pos_half = wrap // 2
        self._pos_mask = wrap - 1
        self._pos_raw = [0, 0, 0]
        self._pos_counts = [0, 0, 0]
        self._hb = codec[sched.heartbeats[CONTROLLER]]
        self._estop = estop
        self._msg_sync = self._sync.message(bytes(self._sync.dlc))
        self._msg_cmd = self._cmd.message(bytes(self._cmd.dlc))
        cz = self._cmd_z
        self._msg_cmd_z = cz.message(bytes(cz.dlc)) if cz is not None else None
        self._msg_hb = self._hb.message(bytes(self._hb.dlc))
        self._msg_estop = estop.message(bytes(estop.dlc))
        self._hb_counter = 0
        self._estop_counter = 0
        self._t = 0.0  # mutate: equivalent — begin_cycle sets it before any frame is read
        self._currents = [0.0, 0.0, 0.0]  # x, y, yaw currents handed to a profile (reused)

    def _bind_profile(self, sched: Any, nodes: Any) -> None:
        """Route the drives' frames to the profile adapter instead of the native E2E path."""
        prof = self.profile
        assert prof is not None
        axes = [f"drive_{a.name}" for a in prof.axes]
        answer_index = [sched.answer_nodes.index(n) for n in axes]
        hb_index = [self.node_names.index(n) for n in axes]
        for node in axes:  # the native drive status and heartbeat ids are not on this bus
            for name in sched.node_messages(node):
                self._dispatch.pop(self.codec[name].frame_id, None)
        for fid, (sub, axis) in prof.rx_ids.items():
            self._dispatch[fid] = (_K_PROFILE, None, sub, axis)
        prof.bind(self.frames, answer_index, hb_index)
        self.frames.describe_drive = prof.describe_error
        self._profile_handle = prof.handle
        self._profile_begin = prof.begin
        self._profile_sync = prof.sync_frame

    def rx_ids(self) -> list[int]:
        """Every CAN id this controller must receive (kernel filters on socketcan)."""
        return sorted(self._dispatch)

    def _put_msg(self, msg: can.Message) -> None:
        """Send a profile's preallocated frame, counting a failure like :meth:`_put`."""
        try:
            self._send(msg)
        except can.CanError:
            self.frames.tx_errors += 1
            self.tx_errors_total += 1

    def bring_up(self, poll: Any = None, timeout_s: float = 0.5) -> dict[str, Any]:
        """The profile's non-cyclic configuration before the loop ({} for native)."""
        if self.profile is None:
            return {}
        return self.profile.bring_up(self._put_msg, self._recv, poll=poll, timeout_s=timeout_s)

    # --- per cycle ------------------------------------------------------------------------

    def begin_cycle(self, cycle: int, t: float) -> None:
        """Reset the per-cycle fields; ``t`` stamps heartbeats received in this cycle."""
        f = self.frames
        fresh = f.fresh
        stale = f.stale
        for i in range(len(fresh)):
            fresh[i] = False
            stale[i] = False
        f.fresh_mask = 0
        f.crc_errors = 0
        f.frames_late = 0
        f.foreign_id = -1
        f.foreign_sender = -1
        f.wrong_sender_id = -1  # mutate: equivalent[1 → 2] — any negative id means none
        # mutate: equivalent — read only together with wrong_sender_id, reset above
        f.wrong_sender = -1
        f.estop_sender = -1  # mutate: equivalent[1 → 2] — any negative sender means none
        f.tx_errors_last = f.tx_errors
        f.tx_errors = 0
        f.unknown_frames = 0
        self.sync_counter = cycle & COUNTER_MASK  # schedule.cycle_counter, inlined
        self._t = t
        if self.profile is not None:
            self._profile_begin(t)

    def send_sync(self) -> None:
        """Send SYNC with the current sync counter (a profile: then its requests)."""
        prof = self.profile
        if prof is not None:
            # Frames still queued from earlier cycles are handled first, as late
            # (CANSimple frames carry no counter: freshness is the reception time).
            self.drain()
            own = self._profile_sync(self.sync_counter)
            if own is None:
                self._put(self._msg_sync, self._sync.encode(self.sync_counter, self.node_id))
            else:  # the profile's SYNC replaces the project's (CiA 301, docs/DESIGN.md §9.2)
                self._put_msg(own)
            prof.on_sync(self._put_msg, self._t)
            return
        self._put(self._msg_sync, self._sync.encode(self.sync_counter, self.node_id))

    def send_commands(
        self, current_x_a: float, current_y_a: float, enable: bool, current_z_a: float = 0.0
    ) -> None:
        """Send the drive current commands [A] (x, y; the yaw drive's when scheduled) and
        the enable bit, with the SYNC counter (a profile: in its own frames)."""
        prof = self.profile
        if prof is not None:
            self._currents[0] = current_x_a
            self._currents[1] = current_y_a
            self._currents[2] = current_z_a
            prof.send_commands(self._put_msg, self._currents, enable)
            return
        en = 1 if enable else 0
        c = self.sync_counter
        self._put(self._msg_cmd, self._cmd.encode(c, self.node_id, current_x_a, current_y_a, en))
        if self._cmd_z is not None:
            self._put(self._msg_cmd_z, self._cmd_z.encode(c, self.node_id, current_z_a, en))  # type: ignore[arg-type]  # set with _cmd_z

    def send_heartbeat(self, node_state: int) -> None:
        """Send the controller's heartbeat with ``node_state`` (a NodeState value)."""
        self._hb_counter = (self._hb_counter + 1) & COUNTER_MASK
        self._put(self._msg_hb, self._hb.encode(self._hb_counter, self.node_id, node_state))
        if self.profile is not None:
            hb = self.profile.heartbeat_frame()
            if hb is not None:  # the drives' heartbeat consumers watch this one (§9.2)
                self._put_msg(hb)

    def send_estop(self, reason: int) -> None:
        """Send an E-stop frame with the ``reason`` code."""
        self._estop_counter = (self._estop_counter + 1) & COUNTER_MASK
        self._put(self._msg_estop, self._estop.encode(self._estop_counter, self.node_id, reason))
        if self.profile is not None:  # the drives do not read the project's ESTOP
            self.profile.safe_stop(self._put_msg)

    def _put(self, msg: can.Message, data: bytes) -> None:
        msg.data[:] = data
        try:
            self._send(msg)
        except can.CanError:
            self.frames.tx_errors += 1
            self.tx_errors_total += 1

    # --- receiving ------------------------------------------------------------------------

    def _unwrap(self, axis: int, raw: int) -> int:
        """The drive's encoder count from its wrapped Position: the step since the last
        fresh one, taken the shortest way round the field's 2^n counts (§4.5)."""
        half = self._pos_half
        step = ((raw - self._pos_raw[axis] + half) & self._pos_mask) - half
        self._pos_raw[axis] = raw
        counts = self._pos_counts[axis] + step
        self._pos_counts[axis] = counts
        return counts

    def drain(self) -> None:
        """Handle every frame already queued (lockstep: after ``robot.poll()``)."""
        recv = self._recv
        handle = self.handle
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            handle(msg)

    def collect(self, deadline_ns: int, now_ns: Any) -> None:
        """Receive until all cyclic frames of this cycle are fresh or ``deadline_ns``."""
        recv = self._recv
        handle = self.handle
        f = self.frames
        all_mask = f.all_mask
        while f.fresh_mask != all_mask:
            remaining_ns = deadline_ns - now_ns()
            if remaining_ns <= 0:
                break
            msg = recv(remaining_ns * 1e-9)
            if msg is None:
                break
            handle(msg)
        # Whatever else is already queued (heartbeats, a second copy …) without waiting.
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            handle(msg)

    def handle(self, msg: can.Message) -> None:
        """Classify one received frame into ``self.frames``."""
        f = self.frames
        if self._skip_own and not msg.is_rx:  # our own frame reflected
            return
        self.rx_total += 1
        entry = self._dispatch.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            f.unknown_frames += 1
            self.unknown_total += 1
            return
        kind, mc, expected, index = entry
        if kind == _K_PROFILE:
            self._profile_handle(expected, index, msg)
            return
        # python-can types ``data`` as bytearray; a lockstep Frame's is bytes (not checked)
        data: bytes | bytearray = cast(Any, msg).data
        try:
            values = mc.decode(data)
        except Exception:  # wrong DLC: a frame we cannot read is a corrupt frame
            f.crc_errors += 1
            self.crc_errors_total += 1
            return
        if values[0]:
            sender = values[2]
        else:
            # Implicit sender (§4.5): another node's frame fails our CRC. On an id only we
            # send, any node's valid frame is foreign — tried on the error path; elsewhere
            # a CRC that fits another node cannot be told from corruption: a CRC error.
            who = mc.sender_of(data, _ANY_NODE) if kind == _K_OWN else None
            if who is None:
                f.crc_errors += 1
                self.crc_errors_total += 1
                return
            sender = who
        if kind == _K_OWN or sender == self.node_id:
            # mutate: equivalent[0 → 1; < → <=] — no dispatched id is 0x000: same frame named
            if f.foreign_id < 0:
                f.foreign_id = msg.arbitration_id
                f.foreign_sender = sender
            return
        if kind <= _K_DRIVE_Z:
            if sender != expected:
                # mutate: equivalent[< → <=] — no dispatched id is 0x000: same frame named
                if f.wrong_sender_id < 0:
                    f.wrong_sender_id = msg.arbitration_id
                    f.wrong_sender = sender
                return
            counter = values[1]
            rx = self._rx[index]
            st = rx.check(True, counter, sender)
            echo = check_echo(True, counter, sender, expected, self.sync_counter)
            if st is _E2E_REPEATED or echo is not _E2E_OK:
                # A frozen counter, or the answer to an earlier SYNC (late): stale data.
                f.stale[index] = True
                if echo is _E2E_REPEATED:
                    f.frames_late += 1
                return
            if st is _E2E_WRONG_SEQUENCE:  # echo matches: re-synchronise the stream
                rx.reset()
                # mutate: equivalent[True → False] — the SYNC echo still proves each frame fresh
                rx.check(True, counter, sender)
            f.fresh[index] = True
            f.fresh_mask |= 1 << index
            if kind == _K_IMU_ANGLES:
                f.phi_x = values[3] * _DEG
                f.phi_y = values[4] * _DEG
                f.yaw = values[5] * _DEG
                f.imu_valid = bool(values[6] & IMU_STATUS_VALID)
            elif kind == _K_IMU_RATES:  # body gyro rates (DBC comments, docs/DESIGN.md §8)
                f.dphi_x = values[3] * _DEG
                f.dphi_y = values[4] * _DEG
                f.dyaw = values[5] * _DEG
            elif kind == _K_DRIVE_X:
                f.theta_x = self._unwrap(0, values[3]) * self._counts_to_rad
                f.dtheta_x = values[4]
                f.drive_state_x = values[5]
                f.fault_bits_x = fold_fault_values(values, self._fault_first)
            elif kind == _K_DRIVE_Y:
                f.theta_y = self._unwrap(1, values[3]) * self._counts_to_rad
                f.dtheta_y = values[4]
                f.drive_state_y = values[5]
                f.fault_bits_y = fold_fault_values(values, self._fault_first)
            else:
                f.theta_z = self._unwrap(2, values[3]) * self._counts_to_rad
                f.dtheta_z = values[4]
                f.drive_state_z = values[5]
                f.fault_bits_z = fold_fault_values(values, self._fault_first)
        elif kind == _K_HEARTBEAT:
            if sender != expected:
                # mutate: equivalent[< → <=] — no dispatched id is 0x000: same frame named
                if f.wrong_sender_id < 0:
                    f.wrong_sender_id = msg.arbitration_id
                    f.wrong_sender = sender
                return
            f.heartbeat_t[index] = self._t
            f.node_state[index] = values[3]
            f.heard[index] = True
        # mutate: equivalent[< → <=] — it still trips; only which ESTOP sender is named
        elif kind == _K_ESTOP and f.estop_sender < 0:
            f.estop_sender = sender
