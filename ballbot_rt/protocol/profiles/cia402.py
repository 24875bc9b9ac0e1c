"""CiA 402 over CANopen (cyclic synchronous torque) as a drive profile (docs/DESIGN.md §9.2).

Wire facts live in :mod:`..cia402` (objects, PDO layout, id plan, SYNC); the per-axis
cyclic state in :class:`..cia402_link.Cia402DriveLink`; the start-up SDO configuration in
:mod:`..cia402_setup` (the ``canopen`` library). This adapter puts them behind the
:class:`.base.DriveAdapter` contract:

* **SYNC**: the profile's cycle clock is a CiA 301 SYNC on 0x080 with a counter
  (0x1019 = 16, DLC 1): counter = project SYNC counter + 1 (1..16). It *replaces* the
  project's 2-byte SYNC (a CiA drive answers a 2-byte SYNC with EMCY 0x8240); the IMU
  answers it and echoes counter − 1 (§9.2).
* **Per cycle**: TPDO1 (statusword, position actual) and TPDO2 (velocity actual, torque
  actual) of every drive on each SYNC → θ, θ̇, drive state; then RPDO1 (controlword,
  target torque). RPDO transmission type 255 (applied on reception): the command acts
  within the cycle it was computed for, which ``sim.command_delay_s`` (0.5 ms, §4.7)
  models — type 1 would add one whole period and invalidate the gains' delay model.
* **Freshness**: PDOs carry no counter; a TPDO is fresh when handled after this cycle's
  SYNC (frames still queued from earlier cycles are drained as late, like ODrive).
* **Faults**: an EMCY (its error code in the reason), a statusword in FAULT / fault
  reaction / quick stop, or — armed — leaving Operation enabled (or not reaching it
  within ``arm_grace_s``) → the axis's DriveState FAULT; the loop's ``drive_fault``
  check names it with :meth:`Cia402Adapter.describe_error`. In the detecting cycle
  :meth:`safe_stop` sends quick stop (zero torque) to every drive.
* **Heartbeats**: the drives' CiA 301 heartbeats (0x700 + node) fill the link's heartbeat
  slots (``heartbeat_timeout``); the controller's own (0x700 + 0x20, state 05) goes out
  with its project heartbeat — the drives' heartbeat consumers (0x1016) watch it.
"""

from __future__ import annotations

import contextlib
import queue
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import can

from ...errors import ProtocolError
from ..cia402 import (
    COB_ID_SYNC,
    CONTROLLER_NODE_ID,
    HEARTBEAT_OPERATIONAL,
    TRANSMISSION_EVERY_SYNC,
    Cia402Ids,
    Cia402Settings,
    DriveScaling,
    NmtState,
    cia402_can_ids,
)
from ..cia402_link import Cia402DriveLink
from .base import AxisSpec, DriveAdapter, DriveStatus, SendFn

__all__ = [
    "RPDO_ON_RECEPTION",
    "SYNC_OVERFLOW",
    "Cia402Adapter",
    "adapter_from_config",
    "bus_load",
    "id_plan_problem",
    "profile_frame_ids",
]

#: 0x1019 of the profile: a SYNC counter 1..16 (the project's counter + 1).
SYNC_OVERFLOW = 16
#: RPDO transmission type 255: the drive applies the command on reception (see above).
RPDO_ON_RECEPTION = 255

K_TPDO1 = 0
K_TPDO2 = 1
K_EMCY = 2
K_HEARTBEAT = 3
K_OTHER = 4  # SDO answers, NMT boot-up: read by canopen at start-up, ignored in the loop
K_OWN = 5  # an id only the controller sends

NOTE_NONE = 0
NOTE_NOT_ENABLED = 1  # armed, but Operation enabled not reached within arm_grace_s

_NMT_TO_NODE_STATE = {  # CiA 301 heartbeat byte → the link's NodeState slot value
    NmtState.BOOT_UP: 0,
    NmtState.PRE_OPERATIONAL: 1,
    NmtState.OPERATIONAL: 2,
    NmtState.STOPPED: 3,
}


def profile_frame_ids(
    nodes: Mapping[str, int], controller_node_id: int = CONTROLLER_NODE_ID
) -> dict[str, int]:
    """Readable name → CAN id of every frame the profile puts on the bus (NMT, SYNC incl.)."""
    names = tuple(nodes)
    plan = cia402_can_ids(tuple(nodes.values()), controller_node_id, names)
    return {role: can_id for can_id, role in plan.items()}


def id_plan_problem(
    can_ids: Mapping[str, int], nodes: Mapping[str, int], controller_node_id: int
) -> tuple[str, str] | None:
    """(config key, text) of the first clash of the CiA 402 id plan with ``can.ids``, else
    None. The CiA SYNC on the project's SYNC id is the plan (it replaces that SYNC, §9.2)."""
    for name, node in nodes.items():
        if not 1 <= node <= 127:
            return f"drives.axes.{name}.node_id", f"CANopen node ids are 1..127, got {node}"
    try:
        plan = cia402_can_ids(tuple(nodes.values()), controller_node_id, tuple(nodes))
    except ProtocolError as exc:
        return "drives.axes", str(exc)
    if can_ids.get("SYNC", COB_ID_SYNC) != COB_ID_SYNC:
        return "can.ids.SYNC", f"the CiA 402 profile's SYNC is 0x{COB_ID_SYNC:03X} (CiA 301)"
    by_id = {v: k for k, v in can_ids.items()}
    for can_id, what in plan.items():
        other = by_id.get(can_id)
        if other is None or (can_id == COB_ID_SYNC and other == "SYNC"):
            continue
        return "drives.axes", f"{what} has CAN id 0x{can_id:03X}, the id of can.ids.{other}"
    return None


class Cia402Adapter(DriveAdapter):
    """CiA 402 (CST) for every configured axis (see the module docstring)."""

    name = "cia402"
    firmware = "CiA 402 / CiA 301"

    def __init__(
        self,
        axes: Sequence[AxisSpec],
        max_current_a: float,
        *,
        settings: Cia402Settings,
        controller_node_id: int = CONTROLLER_NODE_ID,
        arm_grace_s: float = 0.1,
    ) -> None:
        super().__init__(axes, max_current_a)
        self.settings = settings
        self.controller_node_id = controller_node_id
        self.arm_grace_s = arm_grace_s
        n = len(self.axes)
        self.links = tuple(
            Cia402DriveLink(
                a.node_id,
                DriveScaling(a.encoder_counts_per_rev, a.gear_ratio, settings.rated_torque_mnm),
                settings.max_torque_permille,
                a.name,
            )
            for a in self.axes
        )
        self._ids = tuple(Cia402Ids.for_node(a.node_id) for a in self.axes)
        # current [A] → ball torque [N·m] (gear · Kt, signed into the motor's sense)
        self._nm_per_a = [
            a.direction * a.gear_ratio * a.torque_constant_nm_per_a for a in self.axes
        ]
        self._dir = [a.direction for a in self.axes]
        self._limit_a = max_current_a
        # Preallocated frames (python-can copies on send; data overwritten in place).
        self._m_rpdo = [
            can.Message(arbitration_id=d.rpdo1, is_extended_id=False, data=bytes(4))
            for d in self._ids
        ]
        self._m_sync = tuple(
            can.Message(arbitration_id=COB_ID_SYNC, is_extended_id=False, data=bytes((c,)))
            for c in range(1, SYNC_OVERFLOW + 1)
        )
        self._m_hb = can.Message(
            arbitration_id=0x700 + controller_node_id,
            is_extended_id=False,
            data=HEARTBEAT_OPERATIONAL,
        )
        self._rx: dict[int, tuple[int, int]] = {}
        own: list[int] = [0x000, 0x700 + controller_node_id]
        for i, d in enumerate(self._ids):
            self._rx[d.tpdo1] = (K_TPDO1, i)
            self._rx[d.tpdo2] = (K_TPDO2, i)
            self._rx[d.emcy] = (K_EMCY, i)
            self._rx[d.heartbeat] = (K_HEARTBEAT, i)
            self._rx[d.sdo_tx] = (K_OTHER, i)
            self._rx[d.rpdo1] = (K_OWN, i)
            self._rx[d.sdo_rx] = (K_OWN, i)
            own += [d.rpdo1, d.sdo_rx]
        self._rx[0x000] = (K_OWN, 0)
        self._rx[0x700 + controller_node_id] = (K_OWN, 0)
        self._own = tuple(own)
        self.note = [NOTE_NONE] * n
        self._seen_enabled = [False] * n
        self._enabled = False
        self._enable_t = 0.0
        self._t = 0.0
        self._accepting = False
        self._frames: Any = None
        self._answer = list(range(n))
        self._hb_slot = list(range(n))
        self._theta_attr = tuple(f"theta_{a.name}" for a in self.axes)
        self._dtheta_attr = tuple(f"dtheta_{a.name}" for a in self.axes)
        self._state_attr = tuple(f"drive_state_{a.name}" for a in self.axes)
        self._bits_attr = tuple(f"fault_bits_{a.name}" for a in self.axes)

    # --- contract ----------------------------------------------------------------------

    def frame_ids(self) -> Mapping[str, int]:
        """Every id on the wire for the configured axes."""
        return profile_frame_ids({a.name: a.node_id for a in self.axes}, self.controller_node_id)

    @property
    def rx_ids(self) -> Mapping[int, tuple[int, int]]:
        """Id → (kind, axis) for the link's dispatch (the controller-only ids included)."""
        return self._rx

    @property
    def controller_ids(self) -> tuple[int, ...]:
        """Frames only this controller sends (RPDOs, SDO requests, NMT, its heartbeat)."""
        return self._own

    def bind(self, frames: Any, answer_index: Sequence[int], hb_index: Sequence[int]) -> None:
        """Attach the link's CycleFrames and each axis's answer / heartbeat slot."""
        self._frames = frames
        self._answer = list(answer_index)
        self._hb_slot = list(hb_index)

    def sync_frame(self, counter: int) -> can.Message | None:
        """The CiA 301 SYNC of the cycle: counter = project counter + 1 (DLC 1)."""
        return self._m_sync[counter % SYNC_OVERFLOW]

    def heartbeat_frame(self) -> can.Message | None:
        """The controller's CiA 301 heartbeat (0x700 + its node id, operational)."""
        return self._m_hb

    def begin(self, t_s: float) -> None:
        """Start of a cycle: TPDOs handled before this cycle's SYNC are late."""
        self._t = t_s
        self._accepting = False

    def on_sync(self, send: SendFn, t_s: float) -> None:
        """After the SYNC: this cycle's TPDOs are the fresh ones."""
        self._t = t_s
        links = self.links
        for i in range(len(links)):
            links[i].begin_cycle()
        self._accepting = True

    def handle(self, kind: int, axis: int, msg: can.Message) -> None:
        """Decode a TPDO / EMCY / heartbeat into the link's frames."""
        f = self._frames
        lk = self.links[axis]
        if kind <= K_TPDO2:  # K_TPDO1 or K_TPDO2
            if not self._accepting:
                f.stale[self._answer[axis]] = True
                f.frames_late += 1
                return
            was = lk.fresh_status if kind == K_TPDO1 else lk.fresh_velocity
            bad = lk.bad_frames
            lk.on_frame(msg.arbitration_id, msg.data, 0)
            if lk.bad_frames != bad:
                f.crc_errors += 1  # a PDO of the wrong length: all a receiver can judge
                return
            idx = self._answer[axis]
            if was:  # a second copy in one cycle: not ours to trust
                f.stale[idx] = True
                f.frames_late += 1
                return
            if kind == K_TPDO1:
                setattr(f, self._theta_attr[axis], self._dir[axis] * lk.theta_rad)
                self._judge(axis)
            else:
                setattr(f, self._dtheta_attr[axis], self._dir[axis] * lk.dtheta_radps)
            if lk.fresh_status and lk.fresh_velocity:
                f.fresh[idx] = True
                f.fresh_mask |= 1 << idx
        elif kind == K_EMCY:
            bad = lk.bad_frames
            lk.on_frame(msg.arbitration_id, msg.data, 0)
            if lk.bad_frames != bad:
                f.crc_errors += 1
                return
            self._judge(axis)
        elif kind == K_HEARTBEAT:
            lk.on_frame(msg.arbitration_id, msg.data, 0)
            j = self._hb_slot[axis]
            f.heartbeat_t[j] = self._t
            f.heard[j] = True
            f.node_state[j] = _NMT_TO_NODE_STATE.get(lk.nmt_state, 4)
        elif kind == K_OWN and f.foreign_id < 0:
            f.foreign_id = msg.arbitration_id
            f.foreign_sender = -1  # CANopen frames carry no sender

    def _judge(self, axis: int) -> None:
        """The axis's DriveState slot from its last statusword and EMCY."""
        lk = self.links[axis]
        f = self._frames
        enabled = lk.enabled
        if enabled:
            self._seen_enabled[axis] = True
        armed = self._enabled and self._seen_enabled[axis]
        if (
            self._enabled
            and not self._seen_enabled[axis]
            and self._t - self._enable_t > self.arm_grace_s
            and self.note[axis] == NOTE_NONE
        ):
            self.note[axis] = NOTE_NOT_ENABLED
        fault = lk.emcy_code is not None or self.note[axis] != NOTE_NONE
        if not fault:
            fault = lk.fault_reason(armed) is not None
        if fault:
            status = DriveStatus.FAULT
        else:
            status = DriveStatus.ENABLED if enabled else DriveStatus.DISABLED
        setattr(f, self._state_attr[axis], int(status))
        setattr(f, self._bits_attr[axis], 0)

    def send_commands(self, send: SendFn, currents_a: Sequence[float], enable: bool) -> None:
        """RPDO1 (controlword towards Operation enabled, target torque) to every drive."""
        if enable != self._enabled:
            self._enabled = enable
            self._enable_t = self._t
            if enable:
                for i in range(len(self._seen_enabled)):
                    self._seen_enabled[i] = False
        lim = self._limit_a
        links = self.links
        for i in range(len(links)):
            cur = currents_a[i]
            # Validated before it reaches a motor: NaN → 0, clamped to the drive limit.
            if cur != cur or not enable:
                cur = 0.0
            elif cur > lim:
                cur = lim
            elif cur < -lim:
                cur = -lim
            m = self._m_rpdo[i]
            m.data[:] = links[i].command(enable, cur * self._nm_per_a[i])
            send(m)

    def safe_stop(self, send: SendFn) -> None:
        """Quick stop, zero torque, to every drive (the FAULT cycle)."""
        links = self.links
        for i in range(len(links)):
            m = self._m_rpdo[i]
            m.data[:] = links[i].safe_command(quick_stop=True)
            send(m)
        self._enabled = False

    def describe_error(self, axis: int) -> str:
        """``drive_x (CiA 402 node 0x21): EMCY 0x2310 (continuous over-current), …``."""
        a = self.axes[axis]
        lk = self.links[axis]
        head = f"drive_{a.name} (CiA 402 node 0x{a.node_id:02X})"
        if self.note[axis] == NOTE_NOT_ENABLED and lk.emcy_code is None:
            return (
                f"{head}: did not reach OPERATION ENABLED within {self.arm_grace_s:g} s "
                f"(statusword 0x{lk.statusword:04X})"
            )
        why = lk.fault_reason(self._enabled and self._seen_enabled[axis])
        if why is None:
            why = lk.fault_reason(True) or f"statusword 0x{lk.statusword:04X}"
        return f"{head}: {why.removeprefix(f'drive {a.name}: ')}"

    # --- non-cyclic ----------------------------------------------------------------------

    def bring_up(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        *,
        poll: Callable[[], object] | None = None,
        timeout_s: float = 0.5,
        start: bool = True,
    ) -> dict[str, Any]:
        """SDO configuration of every drive (canopen, real transfers), then NMT start
        (``start=False``: configured and read back only — ``check``).

        A rejected write raises :class:`~ballbot_rt.errors.DriveSetupError` (exit 3)
        before anything is armed. Returns per axis the supervision read back.
        """
        from .. import cia402_setup as setup

        report: dict[str, Any] = {}
        bus = _FnBus(send, recv, poll)
        with contextlib.closing(bus), setup.sdo_network(bus) as net:
            for a in self.axes:
                setup.configure_drive(
                    net,
                    a.node_id,
                    self.settings,
                    axis_name=a.name,
                    controller_node_id=self.controller_node_id,
                )
            report = self.read_supervision(net)
            if start:
                setup.start_drives(net, tuple(a.node_id for a in self.axes))
            if poll is not None:
                poll()
        return report

    def configure_each(
        self, send: SendFn, recv: Callable[[float], can.Message | None]
    ) -> tuple[dict[str, Any], dict[str, str]]:
        """``check``: configure every drive (not started), each on its own, and read the
        supervision back; returns (report, refused write per ``drive_<axis>``)."""
        from ...errors import DriveSetupError
        from .. import cia402_setup as setup

        errors: dict[str, str] = {}
        bus = _FnBus(send, recv, None)
        with contextlib.closing(bus), setup.sdo_network(bus) as net:
            for a in self.axes:
                try:
                    setup.configure_drive(
                        net,
                        a.node_id,
                        self.settings,
                        axis_name=a.name,
                        controller_node_id=self.controller_node_id,
                    )
                except DriveSetupError as exc:
                    errors[f"drive_{a.name}"] = str(exc)
            try:
                report = self.read_supervision(net)
            except DriveSetupError as exc:
                report = {}
                errors.setdefault("all", str(exc))
        return report, errors

    def read_supervision(self, net: Any) -> dict[str, Any]:
        """Each drive's heartbeat-consumer / producer / 0x6007 settings, state and error."""
        from .. import cia402_setup as setup

        report: dict[str, Any] = {}
        for a in self.axes:
            s = setup.read_supervision(net, a.node_id, axis_name=a.name)
            report[f"drive_{a.name}"] = {
                "node_id": a.node_id,
                "consumer_node_id": s.consumer_node_id,
                "consumer_ms": s.consumer_ms,
                "producer_ms": s.producer_ms,
                "abort_connection": s.abort_connection,
                "statusword": s.statusword,
                "error_code": s.error_code,
                "problems": s.problems(self.controller_node_id),
            }
        return report

    def read_only_report(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        *,
        poll: Callable[[], object] | None = None,
    ) -> dict[str, Any]:
        """The supervision of every drive, read over SDO (changes nothing: ``check``)."""
        from .. import cia402_setup as setup

        bus = _FnBus(send, recv, poll)
        with contextlib.closing(bus), setup.sdo_network(bus) as net:
            return self.read_supervision(net)


def supervision_problems(report: Mapping[str, Any]) -> list[str]:
    """Why arming is refused: a drive whose heartbeat consumer (or 0x6007) is off."""
    return [f"{name}: {p}" for name, e in report.items() for p in e.get("problems", ())]


class _FnBus(can.BusABC):
    """A python-can bus over the link's send / recv (and the in-process simulator's poll).

    canopen's notifier reads it on its own thread during the start-up only; ``poll`` (the
    in-process simulator) runs after every send so the drives answer on this thread.
    """

    def __init__(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        poll: Callable[[], object] | None,
    ) -> None:
        self._send_fn = send
        self._recv_fn = recv
        self._poll = poll
        self._q: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        super().__init__(channel="cia402-setup")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send, then let an in-process simulator answer."""
        self._send_fn(msg)
        if self._poll is not None:
            self._poll()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._recv_fn(0.02 if timeout is None else min(timeout, 0.02))
        return msg, False

    def close(self) -> None:
        """The handles are the caller's: only this wrapper is shut down."""
        self.shutdown()


def adapter_from_config(cfg: Any) -> Cia402Adapter:
    """The CiA 402 adapter for ``cfg.drives`` (axes in the configured order)."""
    from .odrive import axes_from_config

    c = cfg.drives.cia402
    axes = axes_from_config(cfg)
    for a in axes:
        if a.encoder_counts_per_rev <= 0:
            raise ProtocolError(f"drives.axes.{a.name}.encoder_counts_per_rev: CiA 402 needs > 0")
    settings = Cia402Settings(
        rated_torque_mnm=c.rated_torque_mnm,
        max_torque_permille=c.max_torque_permille,
        cycle_period_us=round(cfg.control.period_s * 1e6),
        sync_overflow=SYNC_OVERFLOW,
        heartbeat_producer_ms=c.heartbeat_producer_ms,
        heartbeat_consumer_ms=c.heartbeat_consumer_ms,
        rpdo_transmission_type=RPDO_ON_RECEPTION,
        tpdo_transmission_type=TRANSMISSION_EVERY_SYNC,
    )
    return Cia402Adapter(
        axes,
        cfg.limits.max_current_a,
        settings=settings,
        controller_node_id=c.controller_node_id,
        arm_grace_s=c.arm_grace_s,
    )


def bus_load(codec: Any, cfg: Any, rate_hz: float | None = None) -> dict[str, Any]:
    """Bus load of the CiA 402 profile's cycle (docs/DESIGN.md §4.5 formula, §9.2 frames).

    Per cycle: the CiA SYNC (DLC 1), the IMU's answers, per drive TPDO1, TPDO2, RPDO1;
    per second: the project's heartbeats (controller, IMU), the controller's CiA 301
    heartbeat and every drive's (DLC 1).
    """
    from ..busload import frame_entry, profile_bus_load
    from ..cia402 import cycle_frame_dlcs

    sched = codec.schedule
    rate = cfg.control.rate_hz if rate_hz is None else rate_hz
    axes = [a for a in cfg.drives.axes]
    dlcs = cycle_frame_dlcs(len(axes), SYNC_OVERFLOW)
    frames = [frame_entry("SYNC (CiA 301, counter)", dlcs[0])]
    for name, node in zip(sched.answers, sched.answer_nodes, strict=True):
        if not node.startswith("drive_"):
            frames.append(frame_entry(name, codec[name].dlc))
    for k, a in enumerate(axes):
        t1, t2, r1 = dlcs[1 + 3 * k : 4 + 3 * k]
        frames += [
            frame_entry(f"TPDO1 {a}", t1),
            frame_entry(f"TPDO2 {a}", t2),
            frame_entry(f"RPDO1 {a}", r1),
        ]
    own_nodes = [n for n in cfg.can.nodes if not n.startswith("drive_")]
    hb_dlc = codec[sched.heartbeats["controller"]].dlc
    c = cfg.drives.cia402
    co_hb_s = 1.0 / cfg.can.heartbeat_period_s + len(axes) / (c.heartbeat_producer_ms / 1000.0)
    heartbeats = [(len(own_nodes) / cfg.can.heartbeat_period_s, hb_dlc), (co_hb_s, 1)]
    return profile_bus_load("cia402", rate, cfg.can.bitrate, frames, heartbeats)


def board_rx_ids(cfg: Any) -> list[int]:
    """Every id the simulated drives receive (kernel filters of a simulated drive)."""
    c = cfg.drives.cia402
    ids = {0x000, COB_ID_SYNC, 0x700 + c.controller_node_id}
    for a in cfg.drives.axes.values():
        d = Cia402Ids.for_node(a.node_id)
        ids |= {d.rpdo1, d.sdo_rx}
    return sorted(ids)
