"""Run telemetry (docs/DESIGN.md §6.3): preallocated per-cycle buffers, the CAN log, the run dir.

* :class:`Telemetry` — one row per cycle, preallocated numpy columns sized before the
  loop starts; the loop writes plain floats/ints by index through memoryviews (no
  allocation, no I/O). After the run :meth:`Telemetry.arrays` gives the docs/DESIGN.md §6.4
  arrays ((N, 2) columns (x, y) for per-plane quantities), N = cycles run.
* :class:`CanLogger` — ``can.log`` in candump format (python-can's
  :class:`can.CanutilsLogWriter` lines, :class:`CandumpWriter` formats them a batch at a
  time), fed by a thread reading a *second* bus handle on the same channel: the logging
  never runs on the loop thread. :class:`FramePreroll` reads that handle from before the
  drives' bring-up until the logger starts, so no start-up frame is lost to a full
  socket buffer.
* :func:`write_run_dir` — ``telemetry.npz`` and ``summary.json``, each written atomically
  (temp file in the same directory, fsync, ``os.replace``).

Timing columns (``lateness_ns``, ``collect_ns``, ``compute_ns``) are wall-clock
measurements. In lockstep mode they are recorded as 0 — lockstep runs on simulated time
and its telemetry is bit-for-bit reproducible in *every* column; the wall-clock speed of a
lockstep run is in ``summary.json`` (``wall_s``, ``real_time_factor``), not the telemetry.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import struct
import threading
from pathlib import Path
from typing import Any

import numpy as np
from mypy_extensions import mypyc_attr

from ..fileio import StagedFile, write_bytes_atomic
from .states import State

TELEMETRY_SCHEMA = "ballbot-telemetry/1"
SUMMARY_SCHEMA = "ballbot-run/1"

# name → (dtype, unit/meaning). Per-plane quantities are stored as two 1-D columns
# NAME_x / NAME_y while running and joined into (N, 2) on save.
PLANE_COLUMNS: dict[str, tuple[str, str]] = {
    "phi": ("f8", "rad, measured body angle (IMU pitch/roll)"),
    "dphi": ("f8", "rad/s, measured body rate"),
    "theta": ("f8", "rad, measured ball angle relative to the body (encoder)"),
    "dtheta": ("f8", "rad/s, measured ball rate"),
    "pos": ("f8", "m, floor position, world frame (odometry r(Θ_w + R(ψ)φ)) relative to the start"),
    "phi_ref": ("f8", "rad, commanded body angle φ_d = φ_p + φ_c (Eq. 15), body axes"),
    "phi_c": ("f8", "rad, tracking compensation φ_c (Eq. 15), body axes"),
    "theta_ref": ("f8", "rad, ball-angle reference θ_p (plan + offset), world frame"),
    "pos_ref": ("f8", "m, floor-position reference, world frame"),
    "current_cmd": ("f8", "A, current command sent to the drive"),
    "drive_state": ("i1", "DriveState reported by the drive (0 off, 1 on, 2 fault)"),
}
SCALAR_COLUMNS: dict[str, tuple[str, str]] = {
    "t": ("f8", "s, cycle time (nominal deadline since the first cycle; simulated in lockstep)"),
    "state": ("i1", "State (0 INIT 1 ARMED 2 BALANCE 3 TRACK 4 HOLD 5 STOP 6 FAULT)"),
    "enable": ("i1", "1 if the drives were commanded enabled"),
    "valid_mask": ("u1", "bit i: cyclic frame i valid this cycle (see meta.cyclic_messages)"),
    "lateness_ns": ("i8", "ns, wake-up lateness after the deadline (0 in lockstep)"),
    "collect_ns": ("i8", "ns, SYNC sent → all frames in or sensor deadline (0 in lockstep)"),
    "compute_ns": ("i8", "ns, frames in → commands sent: safety, control, encode (0 in lockstep)"),
    "skipped_periods": ("i4", "periods skipped after this cycle (overrun)"),
    "frames_late": ("i2", "cyclic frames of an earlier cycle received this cycle"),
    "frames_missing": ("i2", "cyclic frames not received valid by the sensor deadline"),
    "crc_errors": ("i2", "frames with a bad CRC this cycle"),
    "yaw": ("f8", "rad, measured body yaw ψ in [−π, π) (IMU; the world frame is ψ = 0)"),
    "dyaw": ("f8", "rad/s, measured body yaw rate (gyro, body z)"),
    "current_cmd_yaw": ("f8", "A, current command of the yaw drive (0 without one)"),
    "drive_state_yaw": ("i1", "DriveState of the yaw drive (0 without one)"),
    "rx_frames": ("i4", "frames the controller received this cycle (replay: which can.log frames)"),
}


#: The most telemetry one run may preallocate (the CLIs refuse longer runs before anything
#: starts; ``report`` refuses bigger files). Writing the run dir copies the buffers about
#: three times, so a run at this bound peaks near 1 GiB.
MAX_TELEMETRY_BYTES = 256 * 2**20

# The CAN logger's tap (run.mcap's recorder, docs/DESIGN.md §6.7): one fixed 16-byte record
# per frame appended to a bytearray — arbitration id, data length, 3 pad bytes, the data
# zero-padded to 8. Bytes, not the python-can Message objects: a list of messages kept
# alive until the recorder takes them made every garbage collection traverse them (≈ 40 ms
# of a 1.2 s lockstep run, docs/DESIGN.md §6.7).
TAP_RECORD = struct.Struct("<IB3x8s")
TAP_DTYPE = np.dtype([("id", "<u4"), ("dlc", "u1"), ("pad", "V3"), ("data", "u1", (8,))])
assert TAP_DTYPE.itemsize == TAP_RECORD.size


def row_bytes() -> int:
    """Bytes of one telemetry row (every column)."""
    scalar = sum(np.dtype(d).itemsize for d, _ in SCALAR_COLUMNS.values())
    return scalar + sum(2 * np.dtype(d).itemsize for d, _ in PLANE_COLUMNS.values())


def telemetry_bytes(capacity: int) -> int:
    """Bytes :class:`Telemetry` preallocates for ``capacity`` rows."""
    return capacity * row_bytes()


class Telemetry:
    """Preallocated per-cycle telemetry (one row per cycle, ``capacity`` rows)."""

    def __init__(self, capacity: int) -> None:
        if capacity <= 0:
            raise ValueError("telemetry capacity must be positive")
        if telemetry_bytes(capacity) > MAX_TELEMETRY_BYTES:  # the CLIs say it in one line first
            raise ValueError(
                f"telemetry of {capacity} rows exceeds MAX_TELEMETRY_BYTES "
                f"({MAX_TELEMETRY_BYTES // 2**20} MiB)"
            )
        self.capacity = capacity
        self.n = 0  # rows recorded
        self._arrays: dict[str, np.ndarray] = {}
        for name, (dtype, _) in SCALAR_COLUMNS.items():
            self._arrays[name] = np.zeros(capacity, dtype=dtype)
        for name, (dtype, _) in PLANE_COLUMNS.items():
            for axis in ("x", "y"):
                self._arrays[f"{name}_{axis}"] = np.zeros(capacity, dtype=dtype)
        # Touch every page now (np.zeros may map lazily): no page faults inside the loop.
        for a in self._arrays.values():
            a.fill(0)
        self.views: dict[str, memoryview] = {k: memoryview(v) for k, v in self._arrays.items()}  # type: ignore[arg-type]  # numpy arrays are buffers

    def column(self, name: str) -> np.ndarray:
        """The recorded part of one raw column (``phi_x``, ``t``, …)."""
        return self._arrays[name][: self.n]

    def arrays(self) -> dict[str, np.ndarray]:
        """docs/DESIGN.md §6.4 arrays of the recorded rows (copies; (N, 2) for per-plane columns)."""
        n = self.n
        out: dict[str, np.ndarray] = {}
        for name in SCALAR_COLUMNS:
            out[name] = self._arrays[name][:n].copy()
        for name in PLANE_COLUMNS:
            out[name] = np.column_stack(
                (self._arrays[f"{name}_x"][:n], self._arrays[f"{name}_y"][:n])
            )
        return out


def column_docs() -> dict[str, str]:
    """Telemetry column name → its description (units included)."""
    return {k: v[1] for k, v in {**SCALAR_COLUMNS, **PLANE_COLUMNS}.items()}


# --- files (atomic: ballbot_rt.fileio) -----------------------------------------------------


def write_telemetry(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Write ``arrays`` and the JSON ``meta`` to one .npz, atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays, meta=np.array(json.dumps(meta, sort_keys=True)))  # type: ignore[arg-type]
    write_bytes_atomic(path, buf.getvalue())


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    """Write ``summary`` as sorted, indented JSON (no NaN), atomically."""
    text = json.dumps(_jsonable(summary), indent=2, sort_keys=True, allow_nan=False) + "\n"
    write_bytes_atomic(path, text.encode("utf-8"))


def _jsonable(v: Any) -> Any:
    """JSON-safe copy: numpy scalars → Python, non-finite floats → None."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def load_telemetry(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a run's ``telemetry.npz`` (no pickles) → (arrays, meta)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "meta"}
        meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    return arrays, meta


# --- CAN log ----------------------------------------------------------------------------


@mypyc_attr(native_class=False)  # a Python class: tests patch its methods
class FramePreroll:
    """Reads a bus handle into memory, on its own thread, until the CAN log's file exists.

    The run dir is made only after the drives' non-cyclic bring-up (nothing is written
    for a refused start), but that bring-up is a few hundred frames (CiA 402: ~140 SDO
    frames per drive): left queued on a SocketCAN handle they overflow its receive buffer
    (212992 bytes ≈ 277 frames by default) and the kernel drops the rest — the NMT start
    and the first SYNCs were missing from ``can.log``. :class:`CanLogger` takes this
    reader's frames first (``preroll=``). At most :attr:`MAX_FRAMES` are kept (the rest
    are counted in ``frames_lost``).
    """

    MAX_FRAMES = 100_000
    RECV_TIMEOUT_S = 0.02  # bounds stop()

    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self.frames: list[Any] = []
        self.frames_lost = 0
        self.error: BaseException | None = None  # reading the bus failed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ballbot-canlog-pre", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        recv = self._bus.recv
        try:
            while not self._stop.is_set():
                msg = recv(self.RECV_TIMEOUT_S)
                if msg is None:
                    continue
                if len(self.frames) < self.MAX_FRAMES:
                    self.frames.append(msg)
                else:
                    self.frames_lost += 1
        except BaseException as exc:  # reported through CanLogger.stop()
            self.error = exc

    def stop(self) -> list[Any]:
        """Stop reading (the handle keeps queueing for the logger); the frames read."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        return self.frames

    def shutdown(self) -> None:
        """Stop reading (a closer, for the paths that never start the logger)."""
        self.stop()


@mypyc_attr(native_class=False)  # a Python class: tests patch its methods
class CandumpWriter:
    """``candump -L`` lines exactly as python-can's :class:`can.CanutilsLogWriter` writes
    them, a batch of frames at a time: one f-string per classic frame and one file write per
    batch (python-can's writer: string concatenation and a file write per frame — the CAN
    logger's whole cost, on the GIL the loop needs; docs/DESIGN.md §5.8). Error, extended,
    remote and FD frames go through python-can's own writer, in order.
    """

    def __init__(self, path: Path, channel: str) -> None:
        import can

        self._pc = can.CanutilsLogWriter(path, channel=channel)  # opens the file
        self._write = self._pc.file.write
        self._chan_key: Any = None  # the last frame's channel object and its text
        self._chan_text = ""
        self._heads: dict[int, str] = {}  # CAN id → ") CHANNEL ID#" for that channel text

    def _channel_text(self, channel: Any) -> str:
        """The channel word python-can writes for ``channel`` (None: the writer's)."""
        ch = channel if channel is not None else self._pc.channel
        if isinstance(ch, int) or (isinstance(ch, str) and ch.isdigit()):
            ch = f"can{ch}"
        return f"{ch}"

    def write_frames(self, msgs: list[Any]) -> None:
        """Append the lines of ``msgs`` (raises :class:`OSError` if the file cannot take them)."""
        pc = self._pc
        lines: list[str] = []
        last = pc.last_timestamp
        chan_key = self._chan_key
        heads = self._heads
        rx_eol, tx_eol = " R\n", " T\n"
        for msg in msgs:
            if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
                if lines:
                    self._write("".join(lines))
                    lines.clear()
                pc.on_message_received(msg)
                last = pc.last_timestamp
                continue
            ts = msg.timestamp
            if last is None:  # python-can: the first frame's time is the floor for all
                last = pc.last_timestamp = ts or 0.0
            if ts is None or ts < last:
                ts = last
            ch = msg.channel
            if ch is not chan_key or chan_key is None:
                text = self._channel_text(ch)
                if text != self._chan_text:
                    self._chan_text = text
                    heads.clear()
                chan_key = ch
            fid = msg.arbitration_id
            head = heads.get(fid)
            if head is None:  # formatting the id and channel once per id: half the cost
                head = heads[fid] = f") {self._chan_text} {fid:03X}#"
            lines.append(f"({ts:f}{head}{msg.data.hex().upper()}{rx_eol if msg.is_rx else tx_eol}")
        self._chan_key = chan_key
        if lines:
            self._write("".join(lines))

    def stop(self) -> None:
        """Flush and close the file."""
        self._pc.stop()


@mypyc_attr(native_class=False)  # a Python class: tests patch its methods
class CanLogger:
    """``can.log`` (candump format) from a second bus handle, on its own (non-RT) thread.

    :class:`CandumpWriter` writes python-can's candump lines; a plain reader thread feeds
    it a batch at a time (not :class:`can.Notifier`, whose ``stop`` closes the writer
    before the frames still queued on the handle could be written). The file is written to
    ``can.log.tmp-XXXX`` while running and moved into place by :meth:`stop`, so a reader
    never sees a half-written log under the final name; every frame the handle received
    is in it.

    A write error (a full disk) never reaches the loop: the temp file is removed at once
    (its space is needed for telemetry.npz and summary.json), the thread keeps draining the
    handle so its queue cannot grow, counting ``frames_lost``, and :meth:`stop` raises
    :class:`OSError` — no temp file is left either way.
    """

    BATCH_S = 0.05

    def __init__(
        self,
        bus: Any,
        path: Path,
        channel_name: str,
        *,
        tap: bytearray | None = None,
        preroll: FramePreroll | None = None,
    ) -> None:
        self.path = path
        self._bus = bus
        # The same atomic path (and permissions) as telemetry.npz and summary.json.
        self._staged = StagedFile(path)
        self._tmp = self._staged.tmp
        try:
            # candump lines are "(ts) CHANNEL ID#DATA": the channel must be one word.
            self._writer = CandumpWriter(self._tmp, channel=channel_name.replace(" ", "_"))
        except BaseException:
            self._staged.discard()
            raise
        self.frames = 0
        self.frames_lost = 0
        # run.mcap's recorder (docs/DESIGN.md §6.7) takes the frames from here: one
        # TAP_RECORD per frame, appended a batch at a time (a bytearray += is atomic under
        # the GIL, so the recorder always sees whole records)
        self._tap = tap
        self._stop = threading.Event()
        self._error: BaseException | None = None  # reading the bus failed
        self.write_error: OSError | None = None  # writing the file failed (e.g. ENOSPC)
        if preroll is not None:  # what the handle received before the file existed, first
            early = preroll.stop()
            self.frames_lost += preroll.frames_lost
            self._error = preroll.error
            self._write_batch(early)
        self._thread = threading.Thread(target=self._run, name="ballbot-canlog", daemon=True)
        self._thread.start()

    @property
    def native_id(self) -> int | None:
        """OS thread id of the logger thread (None if it has not started)."""
        return self._thread.native_id

    def _pump(self) -> None:
        """Write (or, after a write error, count as lost) every frame queued on the handle."""
        recv = self._bus.recv
        batch: list[Any] = []
        append = batch.append
        while (msg := recv(0.0)) is not None:
            append(msg)
        self._write_batch(batch)

    def _write_batch(self, batch: list[Any]) -> None:
        """Frames to the tap and the file (or, after a write error, counted as lost)."""
        if not batch:
            return
        if self._tap is not None:  # one += per batch: the recorder sees whole records
            pack = TAP_RECORD.pack
            self._tap += b"".join([pack(m.arbitration_id, len(m.data), m.data) for m in batch])
        if self.write_error is not None:
            self.frames_lost += len(batch)
            return
        try:
            self._writer.write_frames(batch)
            self.frames += len(batch)
        except OSError as exc:  # the batch is lost with the file
            self.write_error = exc
            self.frames_lost += len(batch)
            self._discard()

    def _discard(self) -> None:
        """Close the writer whatever state its file is in and remove the temp file."""
        with contextlib.suppress(Exception):
            self._writer.stop()
        self._staged.discard()

    def _run(self) -> None:
        # Batches: wake every BATCH_S and write everything queued since. Waking per frame
        # (≈ 3500 frames/s at 500 Hz) would take the GIL from the loop thread each time.
        try:
            while not self._stop.wait(self.BATCH_S):
                self._pump()
        except BaseException as exc:  # reported by stop(); the loop never depends on it
            self._error = exc

    def stop(self) -> None:
        """Stop the thread, write what is still queued, close and move the log into place.

        Raises (after removing the temp file) if the log could not be written completely.
        """
        self._stop.set()
        self._thread.join(timeout=5.0)
        try:
            if self._error is not None:
                raise self._error
            self._pump()
            if self.write_error is not None:
                raise self.write_error
            self._writer.stop()
            self._staged.commit()
        except BaseException:
            self._discard()
            raise


# --- summary statistics ------------------------------------------------------------------


def percentiles_us(values_ns: np.ndarray) -> dict[str, float | None]:
    """p50, p99 and max of ``values_ns`` in µs (all None if empty)."""
    if values_ns.size == 0:
        return {"p50": None, "p99": None, "max": None}
    v = values_ns.astype(np.float64) / 1e3
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


def state_durations(state: np.ndarray, period_s: float) -> dict[str, float]:
    """Time in each State [s]: its number of cycles × ``period_s``."""
    return {s.name: float(np.count_nonzero(state == s.value) * period_s) for s in State}
