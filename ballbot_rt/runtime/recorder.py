"""``run.mcap``: the run for Foxglove and other MCAP tools, written off the loop thread (docs/DESIGN.md §6.7).

:class:`McapRecorder` is a non-RT thread like :class:`~.telemetry.CanLogger`: every
``BATCH_S`` it reads the telemetry rows the loop has recorded since (the loop only
publishes ``Telemetry.n``; rows below it are complete) and the CAN frames the CAN
logger's thread handed over (``CanLogger(tap=…)``: 16 bytes appended per frame), encodes
them for many rows at once (:mod:`.pbfixed`), writes chunks of ``CHUNK_CYCLES`` cycles
(:mod:`.mcapfile`) and hands the same messages to optional sinks (the live view,
:mod:`ballbot_rt.app.live`). The loop never waits for it and allocates nothing for it.
With ``process=True`` (lockstep, no sinks) the encoding and writing happen in a forked
child process instead and the thread only forwards the new rows and frames to it, so the
work runs on the other core without this process's GIL (docs/DESIGN.md §6.7).

Times: every message's log and publish time is the loop's time of the cycle it belongs
to (``telemetry.t`` in ns: simulated time in lockstep, so two lockstep runs give the same
file byte for byte). A CAN frame belongs to the cycle of the last SYNC before it on the
bus (frames before the first SYNC: cycle 0).

Channels (schemas in docs/DESIGN.md §6.7): ``/robot/state`` (one per cycle, the
telemetry columns but the timing ones — generated from
:data:`~.telemetry.SCALAR_COLUMNS` / :data:`~.telemetry.PLANE_COLUMNS`, so a new column
appears here by name), ``/loop/timing`` (one per cycle), ``/tf`` (``foxglove.FrameTransform``
world → base_link per cycle), ``/plan`` (once), ``/plan/path`` (``foxglove.PosesInFrame``,
at TRACK start), ``/log`` (``foxglove.Log``: state changes, the FAULT, overruns, ESTOP
frames), ``/can/raw`` (every frame) and ``/can/<MESSAGE>`` (every frame of that DBC
message, decoded with :meth:`~ballbot_rt.protocol.codec.MessageCodec.decode_array`).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import signal
import struct
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..fileio import StagedFile
from ..protocol.codec import Codec
from .mcapfile import Block, McapBlockWriter
from .pbfixed import FieldDef, FixedLayout, file_descriptor_set, packed_doubles
from .states import State
from .telemetry import PLANE_COLUMNS, SCALAR_COLUMNS, TAP_DTYPE, Telemetry

log = logging.getLogger(__name__)
MCAP_NAME = "run.mcap"
PROFILE = ""  # no ROS profile: protobuf channels with self-describing schemas
LIBRARY = "ballbot_rt run.mcap/1"
TIMING_COLUMNS = ("lateness_ns", "collect_ns", "compute_ns", "skipped_periods")
FRAME_WORLD, FRAME_BASE = "world", "base_link"
PLAN_PATH_POSES_MAX = 1000  # /plan/path: at most this many poses (the plan decimated)
# to the writer process: first row, end row, frame bytes, fault-text bytes, last batch; then
# each telemetry column's rows (Telemetry.views order), the tapped frames, the fault text
_BATCH_HEAD = struct.Struct("<QQQQ?")
# from it: failed, errno, text, messages
_STATUS = struct.Struct("<?i200sQ")


@dataclass(frozen=True)
class ChannelInfo:
    """One channel as MCAP and the Foxglove WebSocket protocol describe it."""

    id: int
    topic: str
    schema_name: str
    schema_encoding: str  # "protobuf"
    schema_data: bytes  # FileDescriptorSet
    message_encoding: str = "protobuf"


def _proto_type(dtype: str) -> tuple[str, str]:
    """(FixedLayout kind, proto type) of a telemetry column dtype."""
    d = np.dtype(dtype)
    if d.kind == "f" or d.itemsize > 4:  # f8, and i8 ns columns (exact below 2**53)
        return "double", "double"
    return "sfixed32", "sfixed32"


def _flat_message(full_name: str, columns: Sequence[tuple[str, str]]) -> tuple[FixedLayout, bytes]:
    """Layout and schema of a flat message with one field per (key, dtype), numbered 1, 2, …"""
    layout = FixedLayout()
    fields = []
    for i, (key, dtype) in enumerate(columns, start=1):
        kind, ptype = _proto_type(dtype)
        getattr(layout, kind)(i, key)
        fields.append(FieldDef(key, i, ptype))
    return layout, file_descriptor_set(full_name, fields)


def state_columns() -> list[tuple[str, str]]:
    """``/robot/state`` fields: (telemetry column, dtype) — every column but the timing ones."""
    cols = [(k, d) for k, (d, _) in SCALAR_COLUMNS.items() if k not in TIMING_COLUMNS]
    cols += [(f"{k}_{ax}", d) for k, (d, _) in PLANE_COLUMNS.items() for ax in ("x", "y")]
    return cols


def timing_columns() -> list[tuple[str, str]]:
    """``/loop/timing`` fields: ``t`` and the timing columns."""
    return [("t", "f8")] + [(k, SCALAR_COLUMNS[k][0]) for k in TIMING_COLUMNS]


def _frame_transform_layout() -> FixedLayout:
    ts = FixedLayout().varint_padded(1, "sec").varint_padded(2, "nsec")
    vec = FixedLayout().double(1, "tx").double(2, "ty").double(3, "tz")
    quat = FixedLayout().double(1, "qx").double(2, "qy").double(3, "qz").double(4, "qw")
    return (
        FixedLayout()
        .message(1, ts)
        .constant(2, FRAME_WORLD.encode())
        .constant(3, FRAME_BASE.encode())
        .message(4, vec)
        .message(5, quat)
    )


def tilt_quaternion(phi_x: np.ndarray, phi_y: np.ndarray) -> tuple[np.ndarray, ...]:
    """(x, y, z, w) of the body's orientation from the tilts, yaw 0 (docs/DESIGN.md §6.7).

    φ_x leans the body towards +x (a rotation +φ_x about y), φ_y towards +y (−φ_y about
    x); q = q_y(φ_x) ⊗ q_x(−φ_y).
    """
    sy, cy = np.sin(0.5 * phi_x), np.cos(0.5 * phi_x)
    sx, cx = np.sin(-0.5 * phi_y), np.cos(-0.5 * phi_y)
    return cy * sx, cx * sy, -sy * sx, cy * cx


CAN_RAW_SCHEMA = "ballbot.CanFrame"
CAN_RAW_FIELDS = (
    FieldDef("id", 1, "fixed32"),
    FieldDef("data", 2, "bytes"),
    FieldDef("cycle", 3, "fixed32"),
)


def _can_raw_layout(dlc: int) -> FixedLayout:
    return FixedLayout().fixed32(1, "id").raw_bytes(2, "data", dlc).fixed32(3, "cycle")


class McapRecorder:
    """``run.mcap`` from the telemetry rows and the CAN frames, on a thread or in a child process."""

    BATCH_S = 0.5  # without a live view: fewer, larger batches cost the GIL less
    PROCESS_BATCH_S = 0.1  # to the writer process: a send costs the loop's process ~0.1 ms
    PROCESS_STEP_CYCLES = 1000  # the writer process encodes once this many rows are new
    PROCESS_TIMEOUT_S = 60.0  # stop(): the writer process's last batch and the summary
    USE_PROCESS = True  # process=True writes in a child process (False: tests compare)
    LIVE_BATCH_S = 0.1  # with one: 10 updates a second for the viewer
    CHUNK_CYCLES = 500  # one chunk per 500 cycles (1 s at 500 Hz)
    COMPRESSION = "lz4"

    def __init__(
        self,
        path: Path | None,
        tel: Telemetry,
        codec: Codec,
        *,
        rate_hz: float,
        r_ball_m: float,
        plan: Any = None,
        fault_text: Callable[[], str] = lambda: "",
        sinks: Sequence[Callable[[list[Block]], None]] = (),
        process: bool = False,
    ) -> None:
        from foxglove.messages import FrameTransform, Log, PosesInFrame

        self.path = path
        self._tel = tel
        self._codec = codec
        self._period_ns = round(1e9 / rate_hz)
        self._r_ball_m = r_ball_m
        self._plan = plan
        self._fault_text = fault_text
        self._sinks = list(sinks)
        # the CAN logger thread appends a TAP_RECORD per frame (CanLogger tap)
        self.frames = bytearray()
        self.channels: list[ChannelInfo] = []
        self.messages = 0
        self.write_error: OSError | None = None
        self._error: BaseException | None = None
        self._staged: StagedFile | None = None
        self._fh: Any = None
        self._writer: McapBlockWriter | None = None
        if path is not None:
            self._staged = StagedFile(path)
            try:
                self._fh = open(self._staged.tmp, "wb")  # noqa: SIM115 — closed by stop()
                self._writer = McapBlockWriter(
                    self._fh, library=LIBRARY, profile=PROFILE, compression=self.COMPRESSION
                )
            except OSError as exc:  # a full disk: the run goes on, stop() reports it
                self.write_error = exc
                self._discard()
            except BaseException:
                self._discard()
                raise

        def schema_of(cls: Any) -> tuple[str, str, bytes]:
            s = cls.get_schema()
            return s.name, s.encoding, bytes(s.data)

        self._state_layout, state_schema = _flat_message("ballbot.RobotState", state_columns())
        self._timing_layout, timing_schema = _flat_message("ballbot.LoopTiming", timing_columns())
        self._tf_layout = _frame_transform_layout()
        self.ch_state = self._channel(
            "/robot/state", ("ballbot.RobotState", "protobuf", state_schema)
        )
        self.ch_timing = self._channel(
            "/loop/timing", ("ballbot.LoopTiming", "protobuf", timing_schema)
        )
        self.ch_tf = self._channel("/tf", schema_of(FrameTransform))
        self.ch_log = self._channel("/log", schema_of(Log))
        self.ch_plan = self._channel("/plan", ("ballbot.Plan", "protobuf", _plan_schema()))
        self.ch_path = self._channel("/plan/path", schema_of(PosesInFrame))
        self.ch_raw = self._channel(
            "/can/raw",
            (CAN_RAW_SCHEMA, "protobuf", file_descriptor_set(CAN_RAW_SCHEMA, CAN_RAW_FIELDS)),
        )
        self._raw_layouts = {d: _can_raw_layout(d) for d in range(9)}
        self._decoders: dict[int, tuple[Any, int, FixedLayout, tuple[str, ...]]] = {}
        for mc in codec:
            keys = ("crc_ok", "counter", "sender", *mc.signal_names)
            layout = FixedLayout()
            fields = []
            for i, key in enumerate(keys, start=1):
                spec = mc.signals[i - 4] if i > 3 else None
                if spec is None or (spec.is_integer and spec.length_bits <= 31):
                    layout.sfixed32(i, key)
                    fields.append(FieldDef(key, i, "sfixed32"))
                else:
                    layout.double(i, key)
                    fields.append(FieldDef(key, i, "double"))
            name = f"ballbot.can.{mc.name}"
            ch = self._channel(
                f"/can/{mc.name}", (name, "protobuf", file_descriptor_set(name, fields))
            )
            self._decoders[mc.frame_id] = (mc, ch, layout, keys)
        self._sync_id = codec[codec.schedule.sync].frame_id
        self._estop = codec[codec.schedule.estop]
        self._seq: dict[int, int] = {c.id: 0 for c in self.channels}
        self._syncs = 0  # SYNC frames seen
        self._done = 0  # cycles processed
        self._last_state: int | None = None
        self._pending: list[Block] = []
        self._next_chunk = self.CHUNK_CYCLES
        # CAN frames taken from the tap but not processed yet (their cycle is not complete)
        self._f_id = np.zeros(0, np.int64)
        self._f_dlc = np.zeros(0, np.int64)
        self._f_data = np.zeros((0, 8), np.uint8)
        self._f_cycle = np.zeros(0, np.int64)
        self._emit(self._plan_blocks())
        self._stop = threading.Event()
        self._child: tuple[int, Any] | None = None  # (pid, connection) of the writer process
        self._sent = 0  # rows handed to the writer process
        self._final_sent = False
        self._stopped = False
        if (
            process
            and self.USE_PROCESS
            and hasattr(os, "fork")
            and not self._sinks
            and self._writer is not None
        ):
            self._fork()
        self._thread = threading.Thread(
            target=self._forward if self._child is not None else self._run,
            name="ballbot-mcap",
            daemon=True,
        )
        self._thread.start()

    # --- set-up -------------------------------------------------------------------------

    def _channel(self, topic: str, schema: tuple[str, str, bytes]) -> int:
        name, encoding, data = schema
        cid = len(self.channels) + 1
        if self._writer is not None:
            try:
                sid = self._writer.add_schema(name, encoding, data)
                self._writer.add_channel(topic, "protobuf", sid, {})
            except OSError as exc:  # a full disk: as in _write_chunk
                self.write_error = exc
                self._discard()
        self.channels.append(ChannelInfo(cid, topic, name, encoding, data))
        return cid

    @property
    def native_id(self) -> int | None:
        """OS thread id of the recorder thread."""
        return self._thread.native_id

    @property
    def writer_pid(self) -> int | None:
        """Process id of the writer process (None: the file is written on the thread)."""
        return self._child[0] if self._child is not None else None

    def add_sink(self, sink: Callable[[list[Block]], None]) -> None:
        """Also hand every new block to ``sink`` (the live view); never blocks the recorder."""
        if self._child is not None:
            raise RuntimeError("a recorder writing in a child process has no sinks")
        self._sinks.append(sink)

    # --- the thread -----------------------------------------------------------------------

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.LIVE_BATCH_S if self._sinks else self.BATCH_S):
                self._step(final=False)
                self._sync()
        except BaseException as exc:  # reported by stop(); the loop never depends on it
            self._error = exc
            self._drain()

    def _drain(self) -> None:
        """After an error: keep emptying the tap until stop() (it must not grow all run)."""
        while not self._stop.wait(self.BATCH_S):
            del self.frames[:]

    def begin_stop(self) -> None:
        """Take no more rows or frames; a writer process finishes the file meanwhile.

        The session calls it once the loop and the CAN logger are done, writes telemetry.npz
        while the writer process encodes the last batch, then waits in :meth:`stop`. Never
        raises (:meth:`stop` reports).
        """
        self._stop.set()
        if self._child is None or self._final_sent:
            return
        self._final_sent = True
        try:
            self._thread.join(timeout=self.PROCESS_TIMEOUT_S)
            if self._thread.is_alive():
                raise OSError(f"{MCAP_NAME} writer process does not read")
            if self._error is None:
                self._send(final=True)
        except Exception as exc:
            self._error = self._error or exc

    def stop(self) -> None:
        """Stop the thread, record what is left, finish and move ``run.mcap`` into place.

        Raises (after removing the temp file) if the file could not be written completely.
        """
        self._stop.set()
        if self._child is not None:
            self._stop_child()
            return
        if self._stopped:
            return
        self._stopped = True
        self._thread.join(timeout=10.0)
        try:
            if self._error is not None:
                raise self._error
            self._finish()
        except BaseException:
            self._discard()
            raise

    def _finish(self) -> None:
        """The last batch, the chunks still pending, the summary section; commit the file."""
        self._step(final=True)
        if self.write_error is not None:
            raise self.write_error
        if self._writer is not None:
            self._write_chunk(self._pending)
            self._pending = []
            if self.write_error is not None:
                raise self.write_error
            self._writer.finish()
            self._fh.close()
            assert self._staged is not None
            self._staged.commit()
            self._writer = None

    # --- the writer process (lockstep: docs/DESIGN.md §6.7) -----------------------------------

    def _fork(self) -> None:
        """Hand the file to a child process; this thread then only forwards rows and frames.

        Forked once everything is set up (schemas, channels, layouts, the plan's message:
        the child has them already, nothing is pickled); the file's first records are
        flushed first so that only the child writes to it from here on.
        """
        import multiprocessing.connection

        try:
            self._fh.flush()
            ours, theirs = multiprocessing.connection.Pipe(duplex=True)
        except OSError as exc:  # a full disk (the flush): stop() reports it
            self.write_error = exc
            self._discard()
            return
        # Ctrl-C reaches the whole process group: the child ignores SIGINT and SIGTERM (the
        # parent stops the run and then sends the last batch); blocked across the fork so
        # that none arrives before the child has said so
        stop_signals = {signal.SIGINT, signal.SIGTERM}
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)
        try:
            pid = os.fork()
        except OSError as exc:  # no process to be had: the thread writes the file
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            log.warning("%s: no writer process (%s), writing on a thread", MCAP_NAME, exc)
            ours.close()
            theirs.close()
            return
        if pid == 0:  # the child: never returns into the parent's code
            code = 1
            try:
                for sig in stop_signals:
                    signal.signal(sig, signal.SIG_IGN)
                signal.pthread_sigmask(signal.SIG_SETMASK, mask - stop_signals)
                ours.close()
                self._serve(theirs)
                code = 0
            finally:
                os._exit(code)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        theirs.close()
        self._fh.close()  # the child's copy of the descriptor writes on
        self._fh = None
        self._writer = None
        self._pending = []
        self._child = (pid, ours)

    def _send(self, *, final: bool) -> None:
        """The rows recorded and the frames tapped since the last call, as one message."""
        _, conn = self._child  # type: ignore[misc]
        a, b = self._sent, self._tel.n
        tap = self.frames
        take = len(tap) // TAP_DTYPE.itemsize * TAP_DTYPE.itemsize
        frames = tap[:take]
        del tap[:take]
        fault = self._fault_text().encode()
        views = self._tel.views.values()
        head = _BATCH_HEAD.pack(a, b, len(frames), len(fault), final)
        conn.send_bytes(b"".join([head, *(v[a:b] for v in views), frames, fault]))
        self._sent = b

    def _forward(self) -> None:
        try:
            while not self._stop.wait(self.PROCESS_BATCH_S):
                self._send(final=False)
        except BaseException as exc:  # reported by stop(); the loop never depends on it
            self._error = exc
            self._drain()

    def _stop_child(self) -> None:
        pid, conn = self._child  # type: ignore[misc]
        self._stopped = True
        try:
            self.begin_stop()
            if self._error is not None:
                raise self._error
            try:
                if not conn.poll(self.PROCESS_TIMEOUT_S):
                    raise OSError(f"{MCAP_NAME} writer process did not finish")
                status, err, text, messages = _STATUS.unpack(conn.recv_bytes())
            except EOFError:
                raise OSError(f"{MCAP_NAME} writer process ended without finishing") from None
            if status:
                raise OSError(err or None, text.rstrip(b"\0").decode(errors="replace"))
            self.messages = messages
        except BaseException:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            self._discard()
            raise
        finally:
            conn.close()
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
            self._child = None

    def _serve(self, conn: Any) -> None:
        """The child: take the batches, write the file, report (never raises)."""
        gc.disable()  # the forked heap is the parent's: no collection walks (copies) it
        fault = [""]
        self._fault_text = lambda: fault[0]
        tel = self._tel
        cols = [np.asarray(v) for v in tel.views.values()]
        status = (0, 0, b"", 0)
        try:
            while True:
                try:
                    buf = conn.recv_bytes()
                except EOFError:  # the parent is gone: no half-written file is left
                    self._discard()
                    return
                a, b, nf, nt, final = _BATCH_HEAD.unpack_from(buf)
                off = _BATCH_HEAD.size
                for col in cols if b > a else ():
                    col[a:b] = np.frombuffer(buf, col.dtype, b - a, off)
                    off += (b - a) * col.itemsize
                tel.n = b
                self.frames += buf[off : off + nf]
                fault[0] = buf[off + nf : off + nf + nt].decode()
                if final:
                    break
                if b - self._done >= self.PROCESS_STEP_CYCLES:  # few, large batches: less
                    self._step(final=False)  # CPU; the last one (stop() waits) stays small
                    self._sync()
            self._finish()
            status = (0, 0, b"", self.messages)
        except OSError as exc:
            self._discard()
            status = (1, exc.errno or 0, str(exc.strerror or exc).encode()[:200], 0)
        except BaseException as exc:
            self._discard()
            status = (1, 0, f"{type(exc).__name__}: {exc}".encode()[:200], 0)
        conn.send_bytes(_STATUS.pack(*status))

    def _discard(self) -> None:
        self._writer = None
        if self._fh is not None:
            with contextlib.suppress(Exception):
                self._fh.close()
        if self._staged is not None:
            self._staged.discard()

    # --- one batch --------------------------------------------------------------------------

    def _take_frames(self) -> None:
        """Move the frames the CAN logger handed over into arrays, each with its cycle."""
        tap = self.frames
        size = TAP_DTYPE.itemsize
        take = len(tap) // size * size  # whole records (each is appended in one step)
        if take == 0:
            return
        rec = np.frombuffer(tap[:take], dtype=TAP_DTYPE)  # a copy: the logger appends on
        del tap[:take]  # … and only the first records go
        ids = rec["id"].astype(np.int64)
        dlc = np.minimum(rec["dlc"], 8).astype(np.int64)
        data = rec["data"]  # zero-padded past the DLC by the logger
        is_sync = ids == self._sync_id
        cycle = np.maximum(self._syncs + np.cumsum(is_sync) - 1, 0)
        self._syncs += int(is_sync.sum())
        self._f_id = np.concatenate((self._f_id, ids))
        self._f_dlc = np.concatenate((self._f_dlc, dlc))
        self._f_data = np.concatenate((self._f_data, data))
        self._f_cycle = np.concatenate((self._f_cycle, cycle))

    def _step(self, *, final: bool) -> None:
        n = self._tel.n  # rows below n are complete
        self._take_frames()
        # a cycle is complete when its row is recorded and the next SYNC is on the bus
        ready = max(n, self._syncs) if final else min(n, self._syncs - 1)
        if ready <= self._done and not (final and len(self._f_id)):
            return
        blocks = self._rows(self._done, min(ready, n)) if ready > self._done else []
        blocks += self._can(ready if not final else None)
        self._done = max(self._done, ready)
        self._emit(blocks)

    def _emit(self, blocks: list[Block]) -> None:
        blocks = [b for b in blocks if len(b)]
        if not blocks:
            return
        self.messages += sum(len(b) for b in blocks)
        for sink in self._sinks:
            sink(blocks)
        if self._writer is None:
            return
        self._pending += blocks
        while self._done >= self._next_chunk:
            head, tail = [], []
            for b in self._pending:
                h, t = b.split(self._next_chunk)
                head.append(h)
                tail.append(t)
            self._write_chunk(head)
            self._pending = [b for b in tail if len(b)]
            self._next_chunk += self.CHUNK_CYCLES

    def _sync(self) -> None:
        """Flush what is written to the disk now, on this thread (no GIL while it waits).

        ``stop()`` — on the session's critical path — then fsyncs only the last batch and
        the summary section (docs/DESIGN.md §6.7).
        """
        if self._writer is None or self.write_error is not None:
            return
        try:
            self._fh.flush()
            getattr(os, "fdatasync", os.fsync)(self._fh.fileno())  # (macOS has only fsync)
        except OSError as exc:  # a full disk: as in _write_chunk
            self.write_error = exc
            self._discard()

    def _write_chunk(self, blocks: list[Block]) -> None:
        if self._writer is None or self.write_error is not None:
            return
        try:
            self._writer.write_chunk(blocks)
        except OSError as exc:  # a full disk: drop the file, the run goes on
            self.write_error = exc
            self._discard()

    def _block(self, channel: int, data: np.ndarray, t_ns: np.ndarray, cycle: np.ndarray) -> Block:
        n = len(data)
        s = self._seq[channel]
        self._seq[channel] = s + n
        seq = (np.arange(s, s + n, dtype=np.int64) & 0xFFFFFFFF).astype(np.uint32)
        return Block(channel, data, t_ns.astype(np.int64), seq, cycle.astype(np.int64))

    def _cycle_time_ns(self, cycle: np.ndarray) -> np.ndarray:
        """Log time of each cycle: telemetry ``t`` (cycles after the last row: + periods)."""
        n = self._tel.n
        t = self._tel.column("t")
        if n == 0:
            return cycle * self._period_ns
        t_ns = np.rint(t[np.minimum(cycle, n - 1)] * 1e9).astype(np.int64)
        return t_ns + np.maximum(cycle - (n - 1), 0) * self._period_ns

    def _rows(self, a: int, b: int) -> list[Block]:
        """Blocks of rows [a, b): state, timing, transform, and the log events among them."""
        if b <= a:
            return []
        tel = self._tel
        n = b - a
        cols = {k: tel.column(k)[a:b] for k in tel.views}
        cycle = np.arange(a, b, dtype=np.int64)
        t_ns = np.rint(cols["t"] * 1e9).astype(np.int64)
        out = [
            self._block(self.ch_state, self._state_layout.encode(n, cols), t_ns, cycle),
            self._block(self.ch_timing, self._timing_layout.encode(n, cols), t_ns, cycle),
        ]
        qx, qy, qz, qw = tilt_quaternion(cols["phi_x"], cols["phi_y"])
        tf = {
            "sec": t_ns // 1_000_000_000,
            "nsec": t_ns % 1_000_000_000,
            "tx": cols["pos_x"],
            "ty": cols["pos_y"],
            "tz": np.full(n, self._r_ball_m),
            "qx": qx,
            "qy": qy,
            "qz": qz,
            "qw": qw,
        }
        out.append(self._block(self.ch_tf, self._tf_layout.encode(n, tf), t_ns, cycle))
        out += self._events(a, cols, t_ns)
        return out

    def _log(self, t_ns: int, cycle: int, level: str, text: str) -> Block:
        from foxglove.messages import Log, LogLevel, Timestamp

        msg = Log(
            timestamp=Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000),
            level=getattr(LogLevel, level),
            message=text,
            name="ballbot_rt",
        )
        data = np.frombuffer(msg.encode(), dtype=np.uint8).reshape(1, -1)
        return self._block(self.ch_log, data, np.array([t_ns]), np.array([cycle]))

    def _events(self, a: int, cols: dict[str, np.ndarray], t_ns: np.ndarray) -> list[Block]:
        """``/log``: state changes (the FAULT with its reason), overruns; ``/plan/path`` at TRACK."""
        state = cols["state"].astype(np.int64)
        prev = np.empty_like(state)
        prev[0] = -1 if self._last_state is None else self._last_state
        prev[1:] = state[:-1]
        self._last_state = int(state[-1])
        out = []
        for i in np.flatnonzero(state != prev):
            new = State(int(state[i]))
            k = a + int(i)
            t = int(t_ns[i])
            if new is State.FAULT:
                out.append(self._log(t, k, "Error", f"FAULT at cycle {k}: {self._fault_text()}"))
            else:
                old = f"{State(int(prev[i])).name} → " if prev[i] >= 0 else ""
                out.append(self._log(t, k, "Info", f"state {old}{new.name}"))
            if new is State.TRACK:
                out += self._path_block(t, k, cols["pos_ref_x"][i], cols["pos_ref_y"][i])
        for i in np.flatnonzero(cols["skipped_periods"] > 0):
            k = a + int(i)
            skipped = int(cols["skipped_periods"][i])
            out.append(
                self._log(
                    int(t_ns[i]), k, "Warning", f"overrun at cycle {k}: {skipped} period(s) skipped"
                )
            )
        return out

    def _can(self, ready: int | None) -> list[Block]:
        """Blocks of the frames of cycles < ``ready`` (None: all): raw, decoded, ESTOP log."""
        if ready is None:
            take = len(self._f_id)
        else:
            take = int(np.searchsorted(self._f_cycle, ready, side="left"))
        if take == 0:
            return []
        ids, dlc = self._f_id[:take], self._f_dlc[:take]
        data, cycle = self._f_data[:take], self._f_cycle[:take]
        self._f_id, self._f_dlc = self._f_id[take:], self._f_dlc[take:]
        self._f_data, self._f_cycle = self._f_data[take:], self._f_cycle[take:]
        t_ns = self._cycle_time_ns(cycle)
        out = []
        # /can/raw: one block per DLC; sequence = the frame's index on the bus
        base = self._seq[self.ch_raw]
        self._seq[self.ch_raw] = base + take
        seq_all = np.arange(base, base + take, dtype=np.int64)
        for d in np.flatnonzero(np.bincount(dlc, minlength=9)):  # (np.unique imports numpy.ma)
            idx = np.flatnonzero(dlc == d)
            enc = self._raw_layouts[int(d)].encode(
                len(idx), {"id": ids[idx], "data": data[idx, : int(d)], "cycle": cycle[idx]}
            )
            out.append(
                Block(
                    self.ch_raw,
                    enc,
                    t_ns[idx],
                    (seq_all[idx] & 0xFFFFFFFF).astype(np.uint32),
                    cycle[idx],
                )
            )
        for fid in _distinct(ids):
            dec = self._decoders.get(int(fid))
            if dec is None:
                continue
            mc, ch, layout, keys = dec
            idx = np.flatnonzero((ids == fid) & (dlc == mc.dlc))
            if not len(idx):
                continue
            values = mc.decode_array(data[idx, : mc.dlc])
            enc = layout.encode(len(idx), dict(zip(keys, values, strict=True)))
            out.append(self._block(ch, enc, t_ns[idx], cycle[idx]))
            if mc is self._estop:  # its (first) enumerated signal is the reason
                r = next((3 + i for i, sg in enumerate(mc.signals) if sg.choices), None)
                reasons = mc.signals[r - 3].choices or {} if r is not None else {}
                for j, i in enumerate(idx):
                    code = int(values[r][j]) if r is not None else -1
                    why = reasons.get(code, str(code))
                    out.append(
                        self._log(int(t_ns[i]), int(cycle[i]), "Warning",
                                  f"ESTOP from node {int(values[2][j])}: {why}")
                    )  # fmt: skip
        return out

    # --- the plan ---------------------------------------------------------------------------

    def _plan_blocks(self) -> list[Block]:
        """``/plan`` once at t = 0: the plan table (docs/DESIGN.md §6.1 columns)."""
        plan = self._plan
        if plan is None:
            return []
        body = b"".join(packed_doubles(i, arr) for i, arr in enumerate(_plan_arrays(plan), start=1))
        data = np.frombuffer(body, dtype=np.uint8).reshape(1, -1)
        return [self._block(self.ch_plan, data, np.zeros(1), np.zeros(1))]

    def _path_block(self, t_ns: int, cycle: int, x0: float, y0: float) -> list[Block]:
        """``/plan/path`` when TRACK begins: the plan's floor path from where it starts."""
        from foxglove.messages import Pose, PosesInFrame, Quaternion, Timestamp, Vector3

        plan = self._plan
        if plan is None:
            return []
        step = max(1, math.ceil(len(plan.t) / PLAN_PATH_POSES_MAX))
        pos = np.asarray(plan.pos)[::step]
        if (len(plan.t) - 1) % step:
            pos = np.vstack((pos, np.asarray(plan.pos)[-1:]))
        poses = [
            Pose(
                position=Vector3(x=float(x0 + p[0]), y=float(y0 + p[1]), z=self._r_ball_m),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            )
            for p in pos
        ]
        msg = PosesInFrame(
            timestamp=Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000),
            frame_id=FRAME_WORLD,
            poses=poses,
        )
        data = np.frombuffer(msg.encode(), dtype=np.uint8).reshape(1, -1)
        return [self._block(self.ch_path, data, np.array([t_ns]), np.array([cycle]))]


def _distinct(ids: np.ndarray) -> np.ndarray:
    """The distinct values of ``ids`` (CAN ids ≥ 0), ascending."""
    if len(ids) and int(ids.max()) < 1 << 12:
        return np.flatnonzero(np.bincount(ids))
    s = np.sort(ids)
    return s[np.concatenate(([True], s[1:] != s[:-1]))] if len(s) else s


PLAN_FIELDS = (
    "t", "phi_x", "phi_y", "dphi_x", "dphi_y", "theta_x", "theta_y", "dtheta_x", "dtheta_y",
    "pos_x", "pos_y", "vel_x", "vel_y", "tau_ff_x", "tau_ff_y",
)  # fmt: skip


def _plan_arrays(plan: Any) -> list[np.ndarray]:
    out = []
    for name in PLAN_FIELDS:
        if name == "t":
            out.append(np.asarray(plan.t))
        else:
            col, _, ax = name.rpartition("_")
            out.append(np.asarray(getattr(plan, col))[:, "xy".index(ax)])
    return out


def _plan_schema() -> bytes:
    return file_descriptor_set(
        "ballbot.Plan",
        [FieldDef(n, i, "double", repeated=True) for i, n in enumerate(PLAN_FIELDS, start=1)],
    )
