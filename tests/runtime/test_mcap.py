"""run.mcap (docs/DESIGN.md §6.7): a lockstep 1m_diag run read back with the ``mcap`` reader.

Every value is checked against telemetry.npz / can.log with an independent protobuf
wire reader (tests/runtime/protowire.py) and the schema the file itself declares.
"""

from __future__ import annotations

import collections
import errno
import math
import os
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from ballbot_rt.config import HwConfig
from ballbot_rt.planner.planfile import Plan
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.runtime.recorder import MCAP_NAME, McapRecorder, tilt_quaternion
from ballbot_rt.runtime.states import State
from ballbot_rt.runtime.telemetry import Telemetry, load_telemetry

from .conftest import session
from .protowire import decode_flat, descriptor, fields


def _read(path: Path) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """(topic → (schema, channel), topic → [messages in file order])."""
    chans: dict[str, Any] = {}
    msgs: dict[str, list[Any]] = collections.defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            chans[channel.topic] = (schema, channel)
            msgs[channel.topic].append(message)
    for topic in msgs:  # the writer's per-channel sequence is the recording order
        msgs[topic].sort(key=lambda m: m.sequence)
    return chans, msgs


def _can_log(path: Path) -> list[tuple[int, bytes]]:
    out = []
    for line in path.read_text().splitlines():
        frame = line.split()[2]
        ident, _, data = frame.partition("#")
        out.append((int(ident, 16), bytes.fromhex(data)))
    return out


@pytest.fixture(scope="module")
def run(hw: HwConfig, plan_1m: Plan, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    res = session(hw, tmp_path_factory.mktemp("mcap"), plan=plan_1m)
    assert res.exit_code == 0
    arrays, _ = load_telemetry(res.run_dir / "telemetry.npz")
    chans, msgs = _read(res.run_dir / MCAP_NAME)
    return {
        "res": res,
        "tel": arrays,
        "chans": chans,
        "msgs": msgs,
        "frames": _can_log(res.run_dir / "can.log"),
    }


def _schema(run: dict[str, Any], topic: str) -> dict[str, tuple[int, int, bool]]:
    schema, _ = run["chans"][topic]
    assert schema.encoding == "protobuf"
    return descriptor(schema.data)[schema.name]


@pytest.mark.slow
def test_counts_equal_the_telemetry_rows_and_the_can_log(run: dict[str, Any], hw: HwConfig) -> None:
    n = len(run["tel"]["t"])
    msgs, frames = run["msgs"], run["frames"]
    for topic in ("/robot/state", "/loop/timing", "/tf"):
        assert len(msgs[topic]) == n, topic
    assert len(msgs["/can/raw"]) == len(frames)
    by_id = collections.Counter(i for i, _ in frames)
    for mc in Codec.from_config(hw):
        assert len(msgs.get(f"/can/{mc.name}", [])) == by_id[mc.frame_id], mc.name
    assert len(msgs["/plan"]) == 1
    assert len(msgs["/plan/path"]) == 1
    assert run["res"].summary["mcap"] == MCAP_NAME


@pytest.mark.slow
def test_timestamps_are_the_loops_clock_and_monotonic(run: dict[str, Any]) -> None:
    t_ns = np.rint(run["tel"]["t"] * 1e9).astype(np.int64)
    for topic, ms in run["msgs"].items():
        times = [m.log_time for m in ms]
        assert times == sorted(times), topic
        assert all(m.publish_time == m.log_time for m in ms), topic
        assert set(times) <= set(t_ns.tolist()), topic
    assert [m.log_time for m in run["msgs"]["/robot/state"]] == t_ns.tolist()


@pytest.mark.slow
def test_state_and_timing_values_equal_telemetry(run: dict[str, Any]) -> None:
    tel = run["tel"]
    for topic in ("/robot/state", "/loop/timing"):
        schema = _schema(run, topic)
        rows = [decode_flat(m.data, schema) for m in run["msgs"][topic]]
        for name in schema:
            base, _, ax = name.rpartition("_")
            # a per-plane column is name_x / name_y
            expected = tel[name] if name in tel else tel[base][:, "xy".index(ax)]
            got = np.array([r[name] for r in rows])
            assert np.array_equal(got.astype(expected.dtype), expected), name
            assert np.array_equal(got, expected.astype(got.dtype)), name
    state = _schema(run, "/robot/state")
    assert {"t", "state", "phi_x", "pos_y", "current_cmd_x", "pos_ref_x"} <= set(state)


@pytest.mark.slow
def test_frame_transform_is_the_pose_on_the_floor(run: dict[str, Any], hw: HwConfig) -> None:
    schema, _ = run["chans"]["/tf"]
    assert schema.name == "foxglove.FrameTransform"
    tel = run["tel"]
    qx, qy, qz, qw = tilt_quaternion(tel["phi"][:, 0], tel["phi"][:, 1])
    for k in (0, 3000, len(tel["t"]) - 1):
        f = fields(run["msgs"]["/tf"][k].data)
        ts = fields(f[1][0])
        assert ts[1][0] * 10**9 + ts.get(2, [0])[0] == run["msgs"]["/tf"][k].log_time
        assert f[2][0] == b"world"
        assert f[3][0] == b"base_link"
        tr = decode_flat(f[4][0], {"x": (1, 1, False), "y": (2, 1, False), "z": (3, 1, False)})
        assert (tr["x"], tr["y"], tr["z"]) == (
            tel["pos"][k, 0],
            tel["pos"][k, 1],
            hw.model.r_ball_m,
        )
        q = decode_flat(
            f[5][0], {n: (i, 1, False) for i, n in enumerate(("x", "y", "z", "w"), start=1)}
        )
        assert (q["x"], q["y"], q["z"], q["w"]) == (qx[k], qy[k], qz[k], qw[k])
        assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0)


@pytest.mark.slow
def test_can_frames_raw_and_decoded_equal_the_can_log(run: dict[str, Any], hw: HwConfig) -> None:
    codec = Codec.from_config(hw)
    frames = run["frames"]
    raw_schema = _schema(run, "/can/raw")
    raw = [fields(m.data) for m in run["msgs"]["/can/raw"]]
    assert [(int.from_bytes(r[1][0], "little"), r[2][0]) for r in raw] == frames
    # the cycle of a frame: the number of SYNCs before it (the first SYNC opens cycle 0)
    sync_id = codec[codec.schedule.sync].frame_id
    cycle = np.maximum(np.cumsum([i == sync_id for i, _ in frames]) - 1, 0)
    assert [int.from_bytes(r[3][0], "little") for r in raw] == cycle.tolist()
    assert set(raw_schema) == {"id", "data", "cycle"}
    for mc in codec:
        topic = f"/can/{mc.name}"
        if topic not in run["msgs"]:
            continue
        schema = _schema(run, topic)
        mine = [d for i, d in frames if i == mc.frame_id]
        got = [decode_flat(m.data, schema) for m in run["msgs"][topic]]
        for data, g in zip(mine, got, strict=True):
            expected = mc.decode(data)
            keys = ("crc_ok", "counter", "sender", *mc.signal_names)
            assert tuple(g[k] for k in keys) == tuple(
                int(v) if isinstance(v, bool) else v for v in expected
            ), mc.name


@pytest.mark.slow
def test_log_plan_and_path(run: dict[str, Any], plan_1m: Plan) -> None:
    logs = [fields(m.data) for m in run["msgs"]["/log"]]
    texts = [f[3][0].decode() for f in logs]
    state = run["tel"]["state"]
    change = np.flatnonzero(np.diff(state)) + 1
    expected = [f"state {State(int(state[0])).name}"] + [
        f"state {State(int(state[i - 1])).name} → {State(int(state[i])).name}" for i in change
    ]
    assert texts == expected
    assert expected[-3:] == ["state BALANCE → TRACK", "state TRACK → HOLD", "state HOLD → STOP"]
    times = [m.log_time for m in run["msgs"]["/log"]]
    assert times[1:] == np.rint(run["tel"]["t"][change] * 1e9).astype(np.int64).tolist()
    assert run["chans"]["/log"][0].name == "foxglove.Log"
    plan = decode_flat(run["msgs"]["/plan"][0].data, _schema(run, "/plan"))
    assert plan["t"] == plan_1m.t.tolist()
    assert plan["pos_y"] == plan_1m.pos[:, 1].tolist()
    assert plan["tau_ff_x"] == plan_1m.tau_ff[:, 0].tolist()
    path = fields(run["msgs"]["/plan/path"][0].data)
    assert path[2][0] == b"world"
    assert 100 <= len(path[3]) <= 1001


def test_two_lockstep_runs_write_the_same_file(hw: HwConfig, tmp_path: Path) -> None:
    a = session(hw, tmp_path / "a", balance_duration_s=1.5)
    b = session(hw, tmp_path / "b", balance_duration_s=1.5)
    assert (a.run_dir / MCAP_NAME).read_bytes() == (b.run_dir / MCAP_NAME).read_bytes()


def test_no_mcap_writes_none(hw: HwConfig, tmp_path: Path) -> None:
    from ballbot_rt.app.session import SessionOptions, run_session
    from ballbot_rt.runtime.loop import RunSpec

    res = run_session(
        SessionOptions(
            cfg=hw,
            spec=RunSpec(plan=None, balance_duration_s=0.5, lockstep=True),
            mode="balance",
            sim=True,
            log_dir=tmp_path,
            install_signal_handlers=False,
            mcap=False,
        )
    )
    assert res.exit_code == 0
    assert sorted(p.name for p in res.run_dir.iterdir()) == [
        "can.log",
        "config.yaml",
        "summary.json",
        "telemetry.npz",
    ]
    assert res.summary["mcap"] is None


def test_a_failed_mcap_write_leaves_nothing_and_is_reported(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ballbot_rt.runtime import mcapfile

    def full(self: Any, blocks: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(mcapfile.McapBlockWriter, "write_chunk", full)
    res = session(hw, tmp_path, balance_duration_s=1.5)
    assert res.exit_code == 4
    assert sorted(p.name for p in res.run_dir.iterdir()) == [
        "can.log",
        "config.yaml",
        "summary.json",
        "telemetry.npz",
    ]
    assert res.summary["records_incomplete"] == ["run.mcap not written (No space left on device)"]
    assert res.summary["mcap"] == "run.mcap not written (No space left on device)"


def test_a_fault_run_logs_the_fault_and_the_estop(
    hw: HwConfig, plan_1m: Plan, tmp_path: Path
) -> None:
    res = session(hw, tmp_path, plan=plan_1m, faults=("push@3:torque=3000,duration=0.05",))
    assert res.exit_code == 3
    _chans, msgs = _read(res.run_dir / MCAP_NAME)
    texts = [fields(m.data)[3][0].decode() for m in msgs["/log"]]
    levels = [fields(m.data)[2][0] for m in msgs["/log"]]
    fault = res.summary["fault"]
    line = f"FAULT at cycle {fault['cycle']}: {fault['reason']}"
    assert line in texts
    assert levels[texts.index(line)] == 4  # foxglove.LogLevel ERROR
    estops = [t for t in texts if t.startswith("ESTOP from node 1: ")]
    assert len(estops) == 2  # the detecting cycle's and its repetition
    assert fault["reason"].split(":")[0].upper() in estops[0].replace(" ", "_")
    n = res.summary["cycles"]
    assert len(msgs["/robot/state"]) == n
    assert len(msgs["/can/ESTOP"]) == 2


# --- the writer process (lockstep) -----------------------------------------------------------


def _spy_writer_pids(monkeypatch: pytest.MonkeyPatch) -> list[int | None]:
    """The writer process ids of the recorders made from now on (None: written on a thread)."""
    pids: list[int | None] = []
    init = McapRecorder.__init__

    def spy(self: McapRecorder, *a: Any, **k: Any) -> None:
        init(self, *a, **k)
        pids.append(self.writer_pid)

    monkeypatch.setattr(McapRecorder, "__init__", spy)
    return pids


def _gone(pid: int) -> bool:
    """The process has exited and has been reaped (no zombie, no orphan)."""
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def test_the_writer_process_and_the_thread_write_the_same_file(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pids = _spy_writer_pids(monkeypatch)
    a = session(hw, tmp_path / "a", balance_duration_s=1.5)
    monkeypatch.setattr(McapRecorder, "USE_PROCESS", False)
    b = session(hw, tmp_path / "b", balance_duration_s=1.5)
    assert pids[0] is not None and pids[1] is None
    assert _gone(pids[0])
    assert (a.run_dir / MCAP_NAME).read_bytes() == (b.run_dir / MCAP_NAME).read_bytes()
    assert not list((tmp_path / "a").rglob("*.tmp-*"))


def test_a_real_time_run_writes_on_a_thread(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pids = _spy_writer_pids(monkeypatch)
    res = session(hw, tmp_path, balance_duration_s=0.3, lockstep=False)
    assert pids == [None]
    _chans, msgs = _read(res.run_dir / MCAP_NAME)
    assert len(msgs["/robot/state"]) == res.summary["cycles"]


def _recorder(hw: HwConfig, path: Path, rows: int) -> McapRecorder:
    """A recorder in a writer process over ``rows`` recorded rows (no loop, no bus)."""
    tel = Telemetry(rows + 10)
    np.asarray(tel.views["t"])[:rows] = np.arange(rows) / hw.control.rate_hz
    tel.n = rows
    rec = McapRecorder(
        path, tel, Codec.from_config(hw), rate_hz=hw.control.rate_hz, r_ball_m=0.1, process=True
    )
    assert rec.writer_pid is not None
    return rec


def test_ctrl_c_does_not_stop_the_writer_process(hw: HwConfig, tmp_path: Path) -> None:
    rec = _recorder(hw, tmp_path / MCAP_NAME, 700)
    pid = rec.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole process group
    os.kill(pid, signal.SIGTERM)
    rec.stop()  # the parent stops the run and sends the last batch
    assert _gone(pid)
    _chans, msgs = _read(tmp_path / MCAP_NAME)
    assert len(msgs["/robot/state"]) == 700
    assert [m.log_time for m in msgs["/robot/state"]][:2] == [0, 2_000_000]


def test_a_vanished_parent_leaves_no_file_and_no_process(hw: HwConfig, tmp_path: Path) -> None:
    rec = _recorder(hw, tmp_path / MCAP_NAME, 100)
    pid = rec.writer_pid
    assert pid is not None
    rec._stop.set()  # the parent dies: its end of the connection closes without a last batch
    rec._thread.join()
    rec._child[1].close()  # type: ignore[index]
    assert os.waitpid(pid, 0)[0] == pid
    assert list(tmp_path.iterdir()) == []


def test_a_dead_writer_process_is_reported_and_leaves_no_file(hw: HwConfig, tmp_path: Path) -> None:
    rec = _recorder(hw, tmp_path / MCAP_NAME, 100)
    pid = rec.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)  # (a zombie until stop() reaps it)
    rec.frames += bytes(16 * 1000)  # the CAN logger taps on
    with pytest.raises(OSError):
        rec.stop()
    assert _gone(pid)
    assert list(tmp_path.iterdir()) == []
