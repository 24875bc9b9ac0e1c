"""Safe failure of both CLIs (issue 9, items 3, 6, 7): negative coordinates, ``--log-dir``
problems before anything starts, a full disk during a run (exit 4, no temp files, the loop
undisturbed), the last-resort ``internal error`` line with the drives already safe, and
SIGINT/SIGTERM during start-up (exit 0, one line).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from ballbot_rt.cli import plan as plan_cli
from ballbot_rt.cli import rt as rt_cli
from ballbot_rt.cli.common import join_negative_values
from ballbot_rt.config import HwConfig
from ballbot_rt.control import laws
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.constants import EstopReason

REPO = Path(__file__).resolve().parents[2]
PLAN = str(REPO / "plans" / "1m_diag.npz")
BAL = ["balance", "--sim", "--lockstep", "--quiet"]


def call(main, argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def no_temp_files(d: Path) -> bool:
    return not [p for p in d.rglob("*") if ".tmp-" in p.name or ".ballbot-probe-" in p.name]


# --- negative coordinates -----------------------------------------------------------------


def test_negative_coordinates_as_separate_arguments(capsys, tmp_path: Path) -> None:
    from ballbot_rt.planner.planfile import load_plan

    out = tmp_path / "p.npz"
    argv = ["static", "--to", "-1,0", "--from", "-1,-1", "--out", str(out)]
    assert call(plan_cli.main, argv) == 0, capsys.readouterr().err
    plan = load_plan(out)
    assert plan.meta["start"]["pos_m"] == [-1.0, -1.0]
    assert plan.meta["goal"]["pos_m"] == [-1.0, 0.0]
    assert plan.pos[-1] == pytest.approx([0.0, 1.0], abs=1e-9)  # relative to the start


def test_join_negative_values_only_touches_number_options() -> None:
    opts = frozenset({"--to", "--hold"})
    assert join_negative_values(["--to", "-1,0", "--hold", "-1e3"], opts) == [
        "--to=-1,0",
        "--hold=-1e3",
    ]
    # not a number, another option, or after "--": unchanged
    for argv in (["--to", "-x"], ["--to", "--out"], ["--", "--to", "-1,0"], ["--name", "-1,0"]):
        assert join_negative_values(argv, opts) == argv


# --- --log-dir ------------------------------------------------------------------------------


@contextlib.contextmanager
def mounted_tmpfs(path: Path, options: str) -> Iterator[Path]:
    """A small tmpfs at ``path`` (root only; skips the test elsewhere)."""
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                       capture_output=True, text=True)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _refused(capsys, argv: list[str], needle: str) -> None:
    assert call(rt_cli.main, argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and needle in err, err


def test_read_only_log_dir_is_refused_before_anything_starts(capsys, tmp_path: Path) -> None:
    with mounted_tmpfs(tmp_path / "ro", "ro,size=64k") as ro:
        _refused(capsys, [*BAL, "--log-dir", str(ro)], "Read-only file system")
        _refused(capsys, [*BAL, "--log-dir", str(ro / "new" / "runs")], "Read-only file system")


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a mode-0500 directory")
def test_unwritable_log_dir_is_refused(capsys, tmp_path: Path) -> None:
    d = tmp_path / "locked"
    d.mkdir(mode=0o500)
    _refused(capsys, [*BAL, "--log-dir", str(d / "runs")], "Permission denied")


def test_missing_log_dir_is_created_only_by_a_run(capsys, tmp_path: Path) -> None:
    logs = tmp_path / "a" / "b"
    _refused(capsys, [*BAL, "--log-dir", str(logs), "--fault", "drop@-1"], "expected a time")
    assert not (tmp_path / "a").exists() and no_temp_files(tmp_path)
    assert call(rt_cli.main, [*BAL, "--duration", "0.1", "--log-dir", str(logs)]) == 0
    assert len(list(logs.iterdir())) == 1


def test_unsafe_default_name_from_the_plan_file_is_sanitised(capsys, tmp_path: Path) -> None:
    plan = tmp_path / "my plan;rm -rf.npz"
    shutil.copy(PLAN, plan)
    argv = ["run", "--plan", str(plan), "--sim", "--lockstep", "--quiet", "--settle", "0",
            "--hold", "0", "--log-dir", str(tmp_path / "runs"), "--fault", "silent@0.5"]  # fmt: skip
    assert call(rt_cli.main, argv) == 3  # a quick FAULT: only the name matters here
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert run_dir.name.endswith("-my_plan_rm_-rf")


# --- a full disk during a run ---------------------------------------------------------------


def test_full_disk_during_a_run_exit_4_one_line_no_temp_files(capsys, tmp_path: Path) -> None:
    argv = [*BAL, "--duration", "1"]
    assert call(rt_cli.main, [*argv, "--log-dir", str(tmp_path / "ok")]) == 0
    (ok_dir,) = (tmp_path / "ok").iterdir()
    ok = json.loads((ok_dir / "summary.json").read_text())
    capsys.readouterr()
    with mounted_tmpfs(tmp_path / "full", "size=64k") as full:
        code = call(rt_cli.main, [*argv, "--log-dir", str(full)])
        err = capsys.readouterr().err
        (run_dir,) = full.iterdir()
        names = sorted(p.name for p in run_dir.iterdir())
        summary = json.loads((run_dir / "summary.json").read_text())
    assert code == 4, err
    (line,) = err.splitlines()
    assert line.startswith("warning: records incomplete (exit 4): can.log not written (No space")
    assert "telemetry.npz not written (No space left on device)" in line
    # no can.log/telemetry temp files left behind; the small config.yaml is written last
    assert names == ["config.yaml", "summary.json"]
    assert summary["records_incomplete"] and summary["end"] == "completed"
    # the loop did not notice: the same run, cycle for cycle
    for key in ("cycles", "end", "final_state", "final_position_m", "max_current_a"):
        assert summary[key] == ok[key], key


# --- last resort: internal error, drives already safe ---------------------------------------


def _read_can_log(path: Path, codec: Codec) -> list[tuple[str, tuple]]:
    frames = []
    for line in path.read_text().splitlines():
        _ts, _chan, frame = line.split()[:3]
        ident, _, data = frame.partition("#")
        mc = codec.by_id.get(int(ident, 16))
        if mc is not None:
            frames.append((mc.name, mc.decode(bytes.fromhex(data))))
    return frames


@pytest.mark.parametrize("debug", [False, True], ids=["plain", "debug"])
def test_exception_in_the_loop_safe_drives_then_one_line_exit_1(
    capsys, tmp_path: Path, monkeypatch, hw: HwConfig, debug: bool
) -> None:
    calls = {"n": 0}
    update = laws.PlaneController.update
    fail_at = 600  # x-plane updates: well inside BALANCE, drives enabled

    def failing_update(self, *args):
        calls["n"] += 1
        if calls["n"] == fail_at:
            raise RuntimeError(f"injected at update {fail_at}")
        return update(self, *args)

    monkeypatch.setattr(laws.PlaneController, "update", failing_update)
    argv = [*BAL, "--duration", "5", "--log-dir", str(tmp_path), *(["--debug"] if debug else [])]
    assert call(rt_cli.main, argv) == 1
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == f"internal error: RuntimeError: injected at update {fail_at}"
    assert ("Traceback" in err) is debug and (len(err.splitlines()) == 1) is not debug
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["end"] == "internal_error" and "RuntimeError" in summary["fault"]["reason"]
    frames = _read_can_log(run_dir / "can.log", Codec.from_config(hw))
    cmds = [v for n, v in frames if n == "DRIVE_CMD"]  # the group command of both drives
    assert any(v[5] == 1 for v in cmds)  # the drives were enabled before
    crc_ok, _counter, _sender, current_x_a, current_y_a, enable = cmds[-1]
    assert crc_ok and current_x_a == current_y_a == 0.0 and enable == 0
    estops = [v for n, v in frames if n == "ESTOP"]
    assert estops and estops[-1][3] == EstopReason.INTERNAL_ERROR
    i_estop = max(i for i, (n, _) in enumerate(frames) if n == "ESTOP")
    assert all(v[3] == v[4] == 0.0 for n, v in frames[i_estop:] if n == "DRIVE_CMD")


def test_unexpected_exception_outside_a_run_is_one_line(capsys, monkeypatch) -> None:
    def broken(*_args, **_kwargs):
        raise KeyError("boom")

    monkeypatch.setattr("ballbot_rt.planner.planfile.load_plan", broken)
    assert call(plan_cli.main, ["show", PLAN]) == 1
    assert capsys.readouterr().err == "internal error: KeyError: 'boom'\n"
    assert call(plan_cli.main, ["--debug", "show", PLAN]) == 1
    err = capsys.readouterr().err
    assert err.startswith("Traceback") and err.endswith("internal error: KeyError: 'boom'\n")


# --- SIGINT / SIGTERM during start-up -------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("program", ["run", "sim", "plan"])
def test_signal_while_loading_is_a_clean_exit_0(
    capsys, tmp_path: Path, monkeypatch, sig, program
) -> None:
    from ballbot_rt.app.robot import load_robot_config

    def load_and_get_signalled(path=None):
        os.kill(os.getpid(), sig)  # delivered at the next bytecode: inside start-up
        return load_robot_config(path)

    module = {"run": "run_cmd", "sim": "sim_cmd", "plan": "plan"}[program]
    monkeypatch.setattr(f"ballbot_rt.cli.{module}.load_robot_config", load_and_get_signalled)
    argv = {
        "run": ["run", "--plan", PLAN, "--sim", "--lockstep", "--log-dir", str(tmp_path)],
        "sim": ["sim", "--interface", "virtual", "--channel", "sig-test", "--lockstep"],
        "plan": ["static", "--to", "1,1", "--out", str(tmp_path / "p.npz")],
    }[program]
    main = plan_cli.main if program == "plan" else rt_cli.main
    assert call(main, argv) == 0
    out, err = capsys.readouterr()
    if program == "sim":  # its own handlers are in place before it loads: a clean stop
        assert err == "" and "stopped: 0 SYNCs" in out
    else:
        assert err == f"stopped by {sig.name} during start-up: nothing was started\n"
    assert not any(tmp_path.iterdir())


def _caught(pid: int, sig: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next(
        int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigCgt")
    )
    return bool(mask >> (sig - 1) & 1)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
@pytest.mark.parametrize(
    ("sig", "delay_s"),
    [
        (signal.SIGTERM, 0.0),
        (signal.SIGTERM, 0.05),
        (signal.SIGTERM, 0.15),
        (signal.SIGTERM, 0.3),
        (signal.SIGINT, 0.05),
    ],
)
def test_signal_in_the_first_moments_of_a_process(tmp_path: Path, sig, delay_s: float) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1")
    argv = [sys.executable, "-m", "ballbot_rt.cli.rt", "run", "--plan", PLAN, "--sim",
            "--lockstep", "--quiet", "--log-dir", str(tmp_path)]  # fmt: skip
    proc = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 20
        # main() has installed its handlers once SIGTERM is caught (Python itself only
        # catches SIGINT at start-up); from then on every moment must be a clean stop.
        while not _caught(proc.pid, signal.SIGTERM) and time.monotonic() < deadline:
            time.sleep(0.002)
        time.sleep(delay_s)
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and len(err.splitlines()) <= 1, err
    if err:  # still starting up: one line, nothing written
        assert err == f"stopped by {sig.name} during start-up: nothing was started\n"
        assert not any(tmp_path.iterdir())
    else:  # the loop had taken over (start-up can be that fast): a controlled stop
        (run_dir,) = tmp_path.iterdir()
        summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        assert summary["end"] in (sig.name, "completed"), summary["end"]
    assert no_temp_files(tmp_path)


def test_a_start_up_signal_inside_a_callback_still_stops_cleanly(capsys) -> None:
    """A SIGTERM whose handler ran inside a ``__del__`` (or an import-lock callback) cannot
    raise there: it is delivered again and stops start-up with the one line, no
    "Exception ignored" traceback, and start-up does not go on."""
    from ballbot_rt.cli.common import STARTUP_PHASE, StartupInterrupted, run_main

    went_on: list[bool] = []

    class Finalised:
        def __del__(self) -> None:
            raise StartupInterrupted("SIGTERM", STARTUP_PHASE)

    def handler(_argv) -> int:
        Finalised()  # collected at once: the exception is "unraisable"
        for _ in range(1000):  # the re-delivered signal lands in here
            time.sleep(0.001)
        went_on.append(True)
        return 5

    assert run_main(handler, []) == 0
    err = capsys.readouterr().err
    assert err == f"stopped by SIGTERM {STARTUP_PHASE}\n"
    assert not went_on


def test_signal_while_checking_the_bus_says_so(capsys, monkeypatch) -> None:
    def listening(*_args, **_kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # interrupted long before
        raise AssertionError("not interrupted")

    monkeypatch.setattr("ballbot_rt.app.check.check_bus", listening)
    assert call(rt_cli.main, ["check", "--sim"]) == 0
    assert capsys.readouterr().err == "stopped by SIGINT while listening to the bus: no report\n"


def test_help_states_the_telemetry_bound_the_code_enforces() -> None:
    from ballbot_rt.cli.run_cmd import RUN_EPILOG
    from ballbot_rt.runtime.telemetry import MAX_TELEMETRY_BYTES, row_bytes

    text = " ".join(RUN_EPILOG.split())
    assert f"at most {MAX_TELEMETRY_BYTES >> 20} MiB of telemetry (≈ {row_bytes()} bytes" in text


def test_fault_arguments_at_their_bounds_end_in_a_clean_fault(capsys, tmp_path: Path) -> None:
    # The largest push the parser accepts, for as long as it accepts: a FAULT, no crash
    # (beyond the bound the plant's arithmetic overflowed: "cannot encode NaN").
    argv = [*BAL, "--duration", "2", "--log-dir", str(tmp_path),
            "--fault", "push@1:torque=-10000,duration=10", "--fault", "latency@1.5:ms=1000"]  # fmt: skip
    assert call(rt_cli.main, argv) == 3
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("FAULT at cycle") and "tilt_rate_limit" in line


def test_a_dying_helper_thread_is_one_line_too(capsys, monkeypatch) -> None:
    import threading

    from ballbot_rt.planner import planfile

    real = planfile.load_plan

    def load_with_a_dying_thread(*args, **kwargs):
        def die():
            raise ValueError("boom")

        t = threading.Thread(target=die, name="worker")
        t.start()
        t.join()
        return real(*args, **kwargs)

    monkeypatch.setattr(planfile, "load_plan", load_with_a_dying_thread)
    before = threading.excepthook
    assert call(plan_cli.main, ["show", PLAN]) == 0
    assert capsys.readouterr().err == "internal error in thread worker: ValueError: boom\n"
    assert threading.excepthook is before  # restored by main()
