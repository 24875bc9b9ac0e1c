"""``ballbot-rt replay``: a recorded run fed back through the real controller, open loop
(docs/DESIGN.md §10).

The run dir's ``can.log`` holds every frame of the run. The replay splits it into the
controller's own frames (SYNC, drive commands, its heartbeat, its ESTOPs — by CAN id and
E2E sender) and the frames it received, in the order it received them. The telemetry
column ``rx_frames`` says how many of those each cycle handled, ``skipped_periods`` which
periods it skipped, ``t`` when each cycle ran. A :class:`ReplayBus` stands in for the
CAN bus: each SYNC the loop sends opens the next recorded cycle, whose received frames
it hands to ``recv``; everything the loop sends is kept. The loop itself is the real
:class:`~ballbot_rt.runtime.loop.ControlLoop` (link, safety monitor, state machine,
control laws) with the run's config and plan — lockstep runs in lockstep, real-time runs
on a :class:`~ballbot_rt.runtime.clocks.ReplayClock` that reproduces their deadlines.
There is no simulator: the sensor frames are the recorded ones whatever the controller
now commands.

The replayed frames are compared bit for bit with the recorded ones, cycle by cycle; the
first difference is decoded (message, signal, recorded vs replayed value). With another
config (``--hw``) the difference is the point: per-axis current differences, the first
divergent cycle, a figure.

What the run used is in the run dir (written at run time: :func:`write_run_config`,
:func:`replay_section`):
``config.yaml`` (the hardware YAML's values as loaded, the DBC by absolute path) and
``summary.json`` ``replay`` (DBC and plan sha256, the plan's path, the run spec).
"""

from __future__ import annotations

import hashlib
import logging
import math
import re
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np
import yaml

from ..config import HwConfig, config_to_dict
from ..errors import BallbotError, UsageError
from ..fileio import atomic_path, write_bytes_atomic
from ..protocol.codec import Codec, MessageCodec
from ..protocol.schedule import CONTROLLER
from ..runtime.clocks import ReplayClock
from ..runtime.link import ControllerLink
from ..runtime.loop import ControlLoop, RunSpec
from ..runtime.states import State
from ..runtime.telemetry import Telemetry
from .report import load_run_telemetry, load_summary
from .robot import load_robot_config

if TYPE_CHECKING:
    from .session import SessionOptions

log = logging.getLogger(__name__)

REPLAY_SCHEMA = "ballbot-replay/1"
CONFIG_FILE = "config.yaml"
#: can.log is read whole: ≈ 50 bytes a frame, ≈ 3500 frames a second at 500 Hz — a
#: 30-minute run is ≈ 330 MB. Lines longer than a classic CAN frame's are not candump.
MAX_CAN_LOG_BYTES = 512 * 2**20
MAX_LINE_CHARS = 160
# A python-can candump line: "(timestamp) channel ID#DATA [R|T]" (canutils writer).
_LINE = re.compile(
    r"\((\d+\.\d+)\) (\S+) ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R\d?|(?:[0-9A-Fa-f]{2}){0,8})(?: [RT])?"
)
_CAN_ERR_FLAG = 0x20000000  # python-can's error-frame id in candump logs (SocketCAN)
_F_EXT, _F_RTR, _F_ERR = 1, 2, 4


# --- at run time --------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_run_config(run_dir: Path, cfg: HwConfig) -> None:
    """``run_dir/config.yaml``: the YAML's values as loaded (the DBC by absolute path)."""
    data = config_to_dict(cfg)
    data.pop("source", None)
    data["can"]["dbc"] = str(cfg.dbc_path.resolve())  # the same DBC wherever it is read from
    text = (
        f"# The hardware configuration of this run, as loaded from {cfg.source}\n"
        "# (ballbot-rt replay reads it; the DBC by absolute path, checked by sha256).\n"
        + yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
    )
    write_bytes_atomic(run_dir / CONFIG_FILE, text.encode("utf-8"))


def _sha256_or_none(path: Path) -> str | None:
    try:
        return _sha256(path)
    except OSError:  # gone since the start: the run's records still get written
        return None


def replay_section(opts: SessionOptions, interface: str) -> dict[str, Any]:
    """summary.json's ``replay`` section: DBC and plan sha256, plan path, the run spec."""
    spec = opts.spec
    plan_path = opts.plan_path
    plan_abs = str(Path(plan_path).resolve()) if plan_path else None
    return {
        "schema": REPLAY_SCHEMA,
        "config": CONFIG_FILE,
        "dbc_sha256": _sha256_or_none(opts.cfg.dbc_path),
        "plan": plan_abs,
        "plan_sha256": _sha256_or_none(Path(plan_abs)) if plan_abs else None,
        "balance_duration_s": spec.balance_duration_s,
        "feedforward_arg": spec.feedforward,
        "interface": interface,
    }


# --- reading a run dir --------------------------------------------------------------------


class FrameList:
    """Frames stored compactly: ids, flags, payloads in one blob (a long run is millions)."""

    def __init__(self) -> None:
        self.ids = array("I")
        self.flags = bytearray()
        self.blob = bytearray()
        self.offsets = array("Q", [0])

    def __len__(self) -> int:
        return len(self.ids)

    def append(self, frame_id: int, flags: int, data: bytes) -> None:
        """Add one frame."""
        self.ids.append(frame_id)
        self.flags.append(flags)
        self.blob += data
        self.offsets.append(len(self.blob))

    def get(self, i: int) -> tuple[int, int, bytes]:
        """Frame ``i``: (CAN id, flags, payload)."""
        return self.ids[i], self.flags[i], bytes(self.blob[self.offsets[i] : self.offsets[i + 1]])


@dataclass
class Recording:
    """A run dir read back: what the replay needs, checked."""

    run_dir: Path
    summary: dict[str, Any]
    cfg: HwConfig  # the run's effective config (safety profile applied)
    spec: RunSpec
    t: np.ndarray
    state: np.ndarray
    skipped: np.ndarray
    rx_counts: np.ndarray
    rx: FrameList  # the frames the controller received, in order
    tx: FrameList  # the controller's frames
    tx_cycle_start: list[int]  # index into tx of each cycle's SYNC (+ len at the end)
    stop: tuple[int, str] | None  # (cycle, "SIGINT"/"SIGTERM"): a requested stop
    filtered_ids: frozenset[int] | None  # socketcan: the ids the controller's handle passed


def _bad(run_dir: Path, what: str) -> UsageError:
    return UsageError(f"{str(run_dir)[:200]}: {what}")


def _section(summary: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    r = summary.get("replay")
    if not isinstance(r, dict) or r.get("schema") != REPLAY_SCHEMA:
        raise _bad(run_dir, "summary.json has no replay section (recorded before replay support?)")
    types: dict[str, tuple[type, ...]] = {
        "config": (str,),
        "dbc_sha256": (str,),
        "plan": (str, type(None)),
        "plan_sha256": (str, type(None)),
        "balance_duration_s": (int, float),
        "feedforward_arg": (bool, type(None)),
        "interface": (str,),
    }
    for key, tp in types.items():
        if not isinstance(r.get(key), tp):
            raise _bad(run_dir, f"summary.json replay.{key}: unexpected value")
    if r["config"] != CONFIG_FILE:
        raise _bad(run_dir, f"summary.json replay.config: expected {CONFIG_FILE!r}")
    for key in ("settle_s", "hold_s"):
        v = summary.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise _bad(run_dir, f"summary.json {key}: unexpected value")
    return r


def _dbc_sha(cfg: HwConfig) -> str:
    try:
        return _sha256(cfg.dbc_path)
    except OSError as exc:
        raise UsageError(f"{cfg.dbc_path}: {exc.strerror or exc}") from None


def load_recording(run_dir: str | Path, hw: str | Path | None = None) -> Recording:
    """Read and check a run dir for replay; ``hw``: replay with that YAML instead."""
    from ..planner.planfile import load_plan
    from ..runtime.safety import check_plan_matches_model
    from .session import SIM_INPROCESS

    d = Path(run_dir)
    summary = load_summary(d)  # a missing or damaged dir: one line
    arrays, meta = load_run_telemetry(d)
    r = _section(summary, d)
    n = len(arrays["t"])
    for key in ("rx_frames", "skipped_periods"):
        a = arrays.get(key)
        if a is None or a.shape != (n,) or a.dtype.kind not in "iu" or (n and a.min() < 0):
            raise _bad(d, f"telemetry.npz: column {key!r} missing or damaged")
    run_cfg = load_robot_config(d / CONFIG_FILE)
    if _dbc_sha(run_cfg) != r["dbc_sha256"]:
        raise _bad(d, f"recorded with another DBC than {run_cfg.dbc_path} (sha256 differs)")
    if run_cfg.drives.profile != "native":  # the drive frames are the profile's (§9)
        raise _bad(
            d,
            f"recorded with drives.profile: {run_cfg.drives.profile}; replay compares the "
            "native protocol's frames only",
        )
    cfg = run_cfg if hw is None else load_robot_config(hw)
    if hw is not None:
        _check_same_protocol(run_cfg, cfg, r["dbc_sha256"], d)
    if meta.get("rate_hz") != run_cfg.control.rate_hz:
        raise _bad(d, "telemetry.npz rate_hz differs from config.yaml: not this run's config")
    profile = summary.get("safety_profile")
    if profile is not None:
        if not isinstance(profile, dict) or profile.get("name") != SIM_INPROCESS.name:
            raise _bad(d, "summary.json safety_profile: unknown profile")
        cfg = SIM_INPROCESS.apply(cfg)
    plan = None
    if summary["mode"] == "run":
        if r["plan"] is None or r["plan_sha256"] is None:
            raise _bad(d, "summary.json replay: a plan run without its plan")
        path = Path(r["plan"])
        try:
            same = _sha256(path) == r["plan_sha256"]
        except OSError as exc:
            raise _bad(d, f"plan {path}: {exc.strerror or exc}") from None
        if not same:
            raise _bad(d, f"plan {path} changed since the run (sha256 differs)")
        plan = load_plan(path, rate_hz=cfg.control.rate_hz, limits=cfg.limits)
        check_plan_matches_model(plan.meta, cfg, str(path))
    elif summary["mode"] != "balance":
        raise _bad(d, f"summary.json mode {summary['mode']!r}: expected run or balance")
    spec = RunSpec(
        plan=plan,
        settle_s=float(summary["settle_s"]),
        hold_s=float(summary["hold_s"]),
        balance_duration_s=float(r["balance_duration_s"]),
        feedforward=r["feedforward_arg"],
        lockstep=bool(summary["lockstep"]),
    )
    codec = Codec.from_config(cfg)
    filtered = None
    if r["interface"] == "socketcan":  # the controller's handle had kernel id filters
        filtered = frozenset(codec.schedule.controller_rx_ids(codec, cfg.can.nodes))
    rx, tx, starts = read_can_log(d / "can.log", codec, cfg, filtered)
    # An internal error ends the run inside a cycle: its SYNC is logged, its row is not.
    extra = 1 if summary["end"] == "internal_error" else 0
    if not n <= len(starts) - 1 <= n + extra:
        raise _bad(
            d,
            f"can.log holds {len(starts) - 1} cycles, telemetry.npz {n}: truncated, or not "
            "this run's log (another run, another DBC)",
        )
    if n:
        sync = codec[codec.schedule.sync]
        if not sync.decode(tx.get(starts[0])[2])[0]:
            raise _bad(d, "can.log: the first SYNC fails its CRC under this DBC: another DBC?")
    counts = arrays["rx_frames"].astype(np.int64)
    if int(counts.sum()) > len(rx):
        raise _bad(
            d,
            f"can.log holds {len(rx)} frames the controller received, the telemetry counts "
            f"{int(counts.sum())}: frames missing from the log",
        )
    stop = None
    state = arrays["state"]
    if summary["end"] in ("SIGINT", "SIGTERM"):
        stops = np.flatnonzero(state == State.STOP)
        if stops.size:
            stop = (int(stops[0]), str(summary["end"]))
    return Recording(
        run_dir=d,
        summary=summary,
        cfg=cfg,
        spec=spec,
        t=arrays["t"],
        state=state,
        skipped=arrays["skipped_periods"],
        rx_counts=counts,
        rx=rx,
        tx=tx,
        tx_cycle_start=starts,
        stop=stop,
        filtered_ids=filtered,
    )


def _check_same_protocol(run: HwConfig, other: HwConfig, dbc_sha: str, d: Path) -> None:
    """``--hw``: other gains are the point; another wire protocol or rate is another run."""
    if _dbc_sha(other) != dbc_sha:
        raise UsageError(f"{other.source}: another DBC than the run's: cannot replay {d}")
    for what, a, b in (
        ("can.ids", run.can.ids, other.can.ids),
        ("can.nodes", run.can.nodes, other.can.nodes),
        ("control.rate_hz", run.control.rate_hz, other.control.rate_hz),
        ("drive.encoder_counts_per_rev", run.drive.encoder_counts_per_rev,
         other.drive.encoder_counts_per_rev),
    ):  # fmt: skip
        if a != b:
            raise UsageError(f"{other.source}: {what} differs from the run's: cannot replay {d}")


def read_can_log(
    path: Path, codec: Codec, cfg: HwConfig, filtered: frozenset[int] | None
) -> tuple[FrameList, FrameList, list[int]]:
    """can.log → (frames the controller received, its own frames, cycle starts in those)."""
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise UsageError(f"{path}: not a regular file")
    except OSError:
        raise UsageError(f"{path}: missing (records incomplete?)") from None
    if size > MAX_CAN_LOG_BYTES:
        raise UsageError(f"{path}: larger than {MAX_CAN_LOG_BYTES >> 20} MiB")
    sched = codec.schedule
    own_ids = {codec[n].frame_id for n in sched.controller_sends}
    estop_id = codec[sched.estop].frame_id
    sync_id = codec[sched.sync].frame_id
    by_id = codec.by_id
    me = cfg.can.nodes[CONTROLLER]
    rx, tx = FrameList(), FrameList()
    starts: list[int] = []
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise UsageError(f"{path}: {exc.strerror or exc}") from None
    with fh:
        for lineno, raw in enumerate(fh, 1):
            if len(raw) > MAX_LINE_CHARS:
                raise UsageError(f"{path}:{lineno}: not a candump frame line (too long)")
            try:
                line = raw.decode("ascii").rstrip("\r\n")
            except UnicodeDecodeError:
                raise UsageError(f"{path}:{lineno}: not a candump frame line (not ASCII)") from None
            if not line.strip():
                continue
            m = _LINE.fullmatch(line)
            if m is None:
                raise UsageError(f"{path}:{lineno}: not a candump frame line: {line[:60]!r}")
            id_text, data_text = m.group(3), m.group(4)
            frame_id = int(id_text, 16)
            flags = 0
            if len(id_text) == 8:
                flags |= _F_EXT
                if frame_id & _CAN_ERR_FLAG:
                    flags |= _F_ERR
                frame_id &= 0x1FFFFFFF
            if data_text[:1] in ("R", "r"):
                flags |= _F_RTR
                data = bytes(int(data_text[1:] or 0))
            else:
                data = bytes.fromhex(data_text)
            mc = by_id.get(frame_id) if not flags else None
            ours = mc is not None and (frame_id in own_ids or frame_id == estop_id)
            if ours and _sender(mc, data, me) == me:  # ours (a spoofer has another sender id)
                if frame_id == sync_id:
                    starts.append(len(tx))
                tx.append(frame_id, flags, data)
                continue
            if filtered is None or (not flags and frame_id in filtered):
                rx.append(frame_id, flags, data)
    if len(tx) and not starts:
        starts = [0]
    elif starts:
        starts[0] = 0  # frames of ours before the first SYNC belong to (and break) cycle 0
    starts.append(len(tx))
    return rx, tx, starts


def _sender(mc: MessageCodec, data: bytes, me: int) -> int:
    if mc.implicit_sender:
        # The sender is in the CRC only (docs/DESIGN.md §4.5): a frame on our id whose CRC
        # fits another node is a spoofer's; one that fits no node is ours, corrupted (a
        # tampered log) — like a corrupted frame of ours with an explicit Sender nibble.
        who = mc.sender_of(data, (me, *range(16)))
        return me if who is None else who
    try:
        return int(mc.decode(data)[2])
    except (BallbotError, ValueError, TypeError):  # wrong DLC: not a frame we sent
        return -1


# --- the replay ----------------------------------------------------------------------------


class ReplayBus:
    """The CAN bus of a replay: recorded frames in, the loop's frames kept (python-can's
    ``send``/``recv``). A SYNC sent opens the next recorded cycle; the last drive command
    ends it (``on_cycle_end``)."""

    def __init__(self, rec: Recording, codec: Codec, on_cycle_end: Any) -> None:
        self._rx = rec.rx
        self._first = np.concatenate(([0], np.cumsum(rec.rx_counts))).tolist()
        self._n = len(rec.rx_counts)
        sched = codec.schedule
        self._sync_id = codec[sched.sync].frame_id
        self._end_id = codec[sched.commands[-1]].frame_id
        self._on_cycle_end = on_cycle_end
        self.cycle = -1
        self._next = self._stop = 0
        self.sent = FrameList()
        self.cycle_start: list[int] = []

    def send(self, msg: Any, timeout: float | None = None) -> None:
        """Keep the loop's frame; a SYNC opens the next recorded cycle's frames."""
        frame_id = msg.arbitration_id
        if frame_id == self._sync_id:
            self.cycle += 1
            self.cycle_start.append(len(self.sent))
            k = self.cycle
            self._next, self._stop = (self._first[k], self._first[k + 1]) if k < self._n else (0, 0)
        self.sent.append(frame_id, 0, bytes(msg.data))
        if frame_id == self._end_id:
            self._on_cycle_end(self.cycle)

    def recv(self, timeout: float | None = None) -> Any:
        """The next frame this cycle received in the recording, else None."""
        i = self._next
        if i >= self._stop:
            return None
        self._next = i + 1
        frame_id, flags, data = self._rx.get(i)
        return can.Message(
            arbitration_id=frame_id,
            is_extended_id=bool(flags & _F_EXT),
            is_remote_frame=bool(flags & _F_RTR),
            is_error_frame=bool(flags & _F_ERR),
            dlc=len(data),
            data=data,
            is_rx=True,
            check=False,
        )

    def shutdown(self) -> None:
        """Nothing to release (python-can interface)."""


@dataclass
class Difference:
    """The first place the replayed frames differ from the recorded ones."""

    cycle: int
    t_s: float | None
    state: str
    message: str  # message name (the recorded one when both exist)
    signal: str
    recorded: str
    replayed: str


@dataclass
class ReplayResult:
    """A replay's outcome: cycles, frames compared, the first difference, the currents."""

    cycles_recorded: int
    cycles_replayed: int
    frames_compared: int
    difference: Difference | None
    lockstep: bool
    t: np.ndarray  # s, per recorded cycle
    current_recorded: np.ndarray  # (N, 2) A from the recorded commands (nan: none)
    current_replayed: np.ndarray  # (N, 2) A from the replayed commands
    differing_cycles: int = 0
    extras: dict[str, Any] = field(default_factory=dict)


def replay(rec: Recording) -> ReplayResult:
    """Feed the recording through the controller and compare every frame it sends."""
    cfg = rec.cfg
    codec = Codec.from_config(cfg)
    spec = rec.spec
    period_ns = round(1e9 / cfg.control.rate_hz)
    clock = None if spec.lockstep else ReplayClock(period_ns, rec.skipped.tolist())
    loop_ref: list[ControlLoop] = []
    stop = rec.stop

    def on_cycle_end(k: int) -> None:
        if clock is not None:
            clock.end_cycle()
        if stop is not None and k + 1 == stop[0]:
            loop_ref[0].request_stop(stop[1])

    bus = ReplayBus(rec, codec, on_cycle_end)
    link = ControllerLink(bus, codec, cfg, own_messages=False)  # type: ignore[arg-type]
    tel = Telemetry(spec.capacity(cfg))
    poll = (lambda: None) if spec.lockstep else None  # lockstep: drain the recorded cycle
    loop = ControlLoop(cfg, link, spec, tel, poll=poll, clock=clock)
    loop_ref.append(loop)
    if stop is not None and stop[0] == 0:
        loop.request_stop(stop[1])
    loop.run()
    bus.cycle_start.append(len(bus.sent))
    return compare(rec, codec, bus.sent, bus.cycle_start)


def _cycle_frames(frames: FrameList, starts: list[int], k: int) -> list[tuple[int, bytes]]:
    if k + 1 >= len(starts):
        return []
    return [frames.get(i)[::2] for i in range(starts[k], starts[k + 1])]  # type: ignore[misc]


def compare(rec: Recording, codec: Codec, sent: FrameList, sent_starts: list[int]) -> ReplayResult:
    """Recorded vs replayed frames, cycle by cycle: the first difference and the currents."""
    n_rec = len(rec.tx_cycle_start) - 1
    n_rep = len(sent_starts) - 1
    sched = codec.schedule
    # (frame id, index of the current in the decoded tuple) of the x and y drives' fields
    fields = [(codec[name].frame_id, 3 + i) for name, i, _en in sched.command_fields[:2]]
    cur_rec = np.full((n_rec, 2), np.nan)
    cur_rep = np.full((n_rec, 2), np.nan)
    first: Difference | None = None
    compared = 0
    differing = 0
    for k in range(max(n_rec, n_rep)):
        a = _cycle_frames(rec.tx, rec.tx_cycle_start, k)
        b = _cycle_frames(sent, sent_starts, k)
        compared += min(len(a), len(b))
        if k < n_rec:
            for frames, out in ((a, cur_rec), (b, cur_rep)):
                for frame_id, data in frames:
                    for axis, (fid, index) in enumerate(fields):
                        if frame_id == fid:
                            out[k, axis] = _current(codec.by_id[frame_id], data, index)
        if a != b:
            differing += 1
            if first is None:
                first = _describe(rec, codec, k, a, b)
    return ReplayResult(
        cycles_recorded=n_rec,
        cycles_replayed=n_rep,
        frames_compared=compared,
        difference=first,
        lockstep=rec.spec.lockstep,
        t=rec.t[:n_rec],
        current_recorded=cur_rec,
        current_replayed=cur_rep,
        differing_cycles=differing,
    )


def _current(mc: MessageCodec, data: bytes, index: int) -> float:
    """A drive's current [A] from a command frame (``index`` in the decoded tuple)."""
    try:
        return float(mc.decode(data)[index])
    except (BallbotError, ValueError, TypeError):
        return math.nan


def _describe(
    rec: Recording,
    codec: Codec,
    k: int,
    a: list[tuple[int, bytes]],
    b: list[tuple[int, bytes]],
) -> Difference:
    t = float(rec.t[k]) if k < len(rec.t) else None
    state = State(int(rec.state[k])).name if k < len(rec.state) else "—"
    i = next((j for j, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), min(len(a), len(b)))
    fa = a[i] if i < len(a) else None
    fb = b[i] if i < len(b) else None
    if fa is None or fb is None or fa[0] != fb[0]:
        return Difference(
            k, t, state,
            _name(codec, (fa or fb)[0]),  # type: ignore[index]
            "frame", _frame_text(codec, fa), _frame_text(codec, fb),
        )  # fmt: skip
    mc = codec.by_id.get(fa[0])
    if mc is None:
        return Difference(k, t, state, f"0x{fa[0]:03X}", "data", fa[1].hex(), fb[1].hex())
    va, vb = _decode(mc, fa[1]), _decode(mc, fb[1])
    if va is None or vb is None:
        return Difference(k, t, state, mc.name, "data", fa[1].hex(), fb[1].hex())
    names = [*mc.signal_names, "counter", "sender", "crc_ok"]
    order = [*range(3, len(va)), 1, 2, 0]  # payload first, then the E2E header
    for j, name in zip(order, names, strict=True):
        if va[j] != vb[j]:
            sig = mc.signals[j - 3] if j >= 3 else None
            return Difference(k, t, state, mc.name, name, _value(sig, va[j]), _value(sig, vb[j]))
    return Difference(k, t, state, mc.name, "CRC byte", f"0x{fa[1][0]:02X}", f"0x{fb[1][0]:02X}")


def _decode(mc: MessageCodec, data: bytes) -> tuple[Any, ...] | None:
    try:
        return tuple(mc.decode(data))
    except (BallbotError, ValueError, TypeError):
        return None


def _name(codec: Codec, frame_id: int) -> str:
    mc = codec.by_id.get(frame_id)
    return mc.name if mc is not None else f"0x{frame_id:03X}"


def _frame_text(codec: Codec, frame: tuple[int, bytes] | None) -> str:
    if frame is None:
        return "no frame"
    mc = codec.by_id.get(frame[0])
    v = _decode(mc, frame[1]) if mc is not None else None
    if mc is None or v is None:
        return f"0x{frame[0]:03X}#{frame[1].hex().upper()}"
    sigs = ", ".join(f"{s.name}={_value(s, x)}" for s, x in zip(mc.signals, v[3:], strict=True))
    return f"{mc.name}({sigs})" if sigs else mc.name


def _value(sig: Any, v: Any) -> str:
    if sig is None:
        return str(v)
    if sig.choices and int(v) in sig.choices:
        return f"{sig.choices[int(v)]} ({int(v)})"
    unit = f" {sig.unit}" if sig.unit else ""
    return f"{v:.6g}{unit}" if isinstance(v, float) else f"{v}{unit}"


# --- output ----------------------------------------------------------------------------------


def format_difference(d: Difference) -> str:
    """The first difference in one line."""
    t = f"t = {d.t_s:.3f} s, " if d.t_s is not None else ""
    sig = f"{d.message}.{d.signal}" if d.signal not in ("frame",) else d.message
    return f"cycle {d.cycle} ({t}{d.state}): {sig} recorded {d.recorded}, replayed {d.replayed}"


def format_result(res: ReplayResult, run_dir: Path, hw: str | None) -> list[str]:
    """The replay's report: one line when identical, the first difference otherwise."""
    mode = "lockstep" if res.lockstep else "real time"
    head = f"replay {run_dir}{' with ' + hw if hw else ''} ({mode})"
    if res.difference is None:
        return [
            f"{head}: identical — {res.cycles_recorded} cycles, {res.frames_compared} frames "
            "compared bit for bit"
        ]
    lines = [f"{head}: differs at {format_difference(res.difference)}"]
    delta = np.abs(res.current_replayed - res.current_recorded)
    parts = []
    for j, axis in enumerate(("x", "y")):
        col = delta[:, j]
        if np.isfinite(col).any():
            i = int(np.nanargmax(col))
            parts.append(f"{axis} {col[i]:.4f} A (cycle {i})")
    lines.append(
        f"  {res.differing_cycles} of {max(res.cycles_recorded, res.cycles_replayed)} cycles "
        f"differ; max |ΔI| {', '.join(parts) or '—'}; cycles recorded {res.cycles_recorded}, "
        f"replayed {res.cycles_replayed}"
    )
    return lines


def plot_currents(res: ReplayResult, png: Path, title: str) -> None:
    """Recorded vs replayed current commands per axis, and their difference, to ``png``."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UsageError("--plot needs matplotlib (pip install 'ballbot_rt[plot]')") from None
    t = res.t
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True, constrained_layout=True)
    fig.suptitle(title)
    for j, axis in enumerate(("x", "y")):
        ax = axes[j]
        ax.plot(t, res.current_recorded[:, j], "k", lw=1.0, label="recorded")
        ax.plot(t, res.current_replayed[:, j], "C3", lw=0.8, ls="--", label="replayed")
        ax.set(title=f"drive {axis} current command", ylabel="[A]")
        ax.legend(fontsize=8)
    ax = axes[2]
    for j, axis in enumerate(("x", "y")):
        ax.plot(t, res.current_replayed[:, j] - res.current_recorded[:, j], f"C{j}", lw=0.8,
                label=f"Δ{axis}")  # fmt: skip
    ax.set(title="replayed − recorded", xlabel="t [s]", ylabel="[A]")
    ax.legend(fontsize=8)
    try:
        with atomic_path(png, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=100)
    except OSError as exc:
        raise UsageError(f"--plot {png}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
