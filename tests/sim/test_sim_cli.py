"""``ballbot-rt sim``: banner, clean exit on SIGINT/SIGTERM, one-line errors (exit 2)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ballbot_rt.cli.rt import main

REPO = Path(__file__).resolve().parents[2]


def _start(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "ballbot_rt.cli.rt", "sim", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_runs_as_a_process_and_exits_cleanly_on_signals(sig):
    proc = _start("--interface", "virtual", "--channel", "cli-test", "--fault", "drop@1:rate=0.5")
    try:
        banner = []
        for line in proc.stdout:  # blocks until the simulator says it is running
            banner.append(line)
            if "running" in line:
                break
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = "".join(banner)
    assert "IMU (node 2), drive_x (node 3), drive_y (node 4) on virtual cli-test" in text
    assert "mode real time" in text and "faults: drop@1s:rate=0.5,node=all" in text
    assert proc.returncode == 0, err
    assert "stopped: 0 SYNCs" in out
    assert "Traceback" not in err


def test_duration_and_lockstep_banner(capsys):
    args = ["--interface", "virtual", "--channel", "cli-2", "--lockstep", "--duration", "0.2"]
    assert main(["sim", *args, "--seed", "9"]) == 0
    out = capsys.readouterr().out
    assert "mode lockstep (one control period per SYNC)" in out
    assert "seed 9" in out and "faults: none" in out and "stopped:" in out
    assert "plant: planar, both planes of Eq. 1" in out


def test_plant_option_chooses_mujoco_and_the_banner_says_so(capsys):
    pytest.importorskip("mujoco")
    args = ["--interface", "virtual", "--channel", "cli-3", "--lockstep", "--duration", "0.2"]
    assert main(["sim", *args, "--plant", "mujoco"]) == 0
    out = capsys.readouterr().out
    assert "plant: mujoco 3-D (ball on a free joint, body on a ball joint; RK4 0.5 ms" in out
    assert "constraint (MuJoCo frictionloss) Coulomb D_c 4.39 N·m" in out


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--fault", "drop@soon"], "error: --fault 'drop@soon': expected a time ≥ 0 s"),
        (["--fault", "nan@1:signal=Speed"], "error: --fault 'nan@1:signal=Speed': signal 'Speed'"),
        (["--interface", "socketcan", "--channel", "nosuchcan9"], "error: "),
        (["--hw", "/nonexistent/robot.yaml"], "error: /nonexistent/robot.yaml: file not found"),
        (["--seed", "-3"], "expected a seed ≥ 0"),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys, args, fragment):
    with pytest.raises(SystemExit) if args[0] == "--seed" else _no_raise():
        rc = main(["sim", *args])
        assert rc == 2
    err = capsys.readouterr().err
    assert fragment in err
    assert err.count("\n") == 1 and "Traceback" not in err


class _no_raise:  # noqa: N801 - used like pytest.raises
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
