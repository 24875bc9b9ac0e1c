"""``ballbot-rt run | balance | check | report`` through the real entry point (in-process).

Exit codes as docs/DESIGN.md §6.6: 0 done, 2 bad input (one line, nothing written), 3 FAULT
with the reason printed, 1 internal error.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.cli.rt import main
from ballbot_rt.config import HwConfig
from ballbot_rt.planner.planfile import Plan, load_plan, save_plan

REPO = Path(__file__).resolve().parents[2]
PLAN = REPO / "plans" / "1m_diag.npz"


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as e:  # argparse's own usage errors (exit 2 via common.ArgumentParser)
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("cmd", ["run", "balance", "check", "report"])
def test_help_everywhere(capsys, cmd: str) -> None:
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    assert cmd in capsys.readouterr().out


def test_balance_lockstep_writes_a_run_dir_and_report_reads_it(capsys, tmp_path: Path) -> None:
    code, out, err = run_cli(
        capsys, "balance", "--sim", "--lockstep", "--duration", "1", "--log-dir", str(tmp_path)
    )
    assert code == 0, err
    (run_dir,) = tmp_path.iterdir()
    assert {p.name for p in run_dir.iterdir()} == {
        "telemetry.npz",
        "can.log",
        "summary.json",
        "run.mcap",
    }
    assert "completed" in out and str(run_dir) in out
    summary = json.loads((run_dir / "summary.json").read_text())
    with np.load(run_dir / "telemetry.npz", allow_pickle=False) as z:
        assert len(z["t"]) == summary["cycles"]
        for key in ("t", "state", "phi", "dphi", "theta", "dtheta", "pos", "phi_ref",
                    "pos_ref", "current_cmd", "lateness_ns", "compute_ns"):  # fmt: skip
            assert key in z.files
        assert z["phi"].shape == (summary["cycles"], 2)
    code, out, err = run_cli(capsys, "report", str(run_dir), "--json")
    assert code == 0 and json.loads(out)["cycles"] == summary["cycles"]
    png = tmp_path / "fig.png"
    code, out, err = run_cli(capsys, "report", str(run_dir), "--plot", str(png))
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.tmp-*"))


def test_fault_exits_3_with_the_reason(capsys, tmp_path: Path) -> None:
    code, _out, err = run_cli(
        capsys, "balance", "--sim", "--lockstep", "--duration", "2", "--log-dir", str(tmp_path),
        "--fault", "silent@0.8:node=imu", "--quiet",
    )  # fmt: skip
    assert code == 3
    line = err.strip().splitlines()[-1]
    assert line.startswith("FAULT at cycle") and "sensor_timeout" in line
    (run_dir,) = tmp_path.iterdir()
    assert json.loads((run_dir / "summary.json").read_text())["fault"]["reason"].startswith(
        "sensor_timeout"
    )


def test_controller_side_stall_fault_is_accepted(capsys, tmp_path: Path) -> None:
    # lockstep has no clock to overrun: the stall costs wall time only and the run completes
    code, _, err = run_cli(
        capsys, "balance", "--sim", "--lockstep", "--duration", "0.5", "--quiet",
        "--log-dir", str(tmp_path), "--fault", "stall@0.3:ms=0.01,duration=0.01",
    )  # fmt: skip
    assert code == 0, err


def _write_plan(plan: Plan, path: Path, **meta_changes) -> Path:
    meta = json.loads(json.dumps(plan.meta))
    for k, v in meta_changes.items():
        meta["model"][k] = v
    save_plan(Plan(meta=meta, **plan.arrays()), path)
    return path


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["run", "--plan", "nope.npz", "--sim"], "nope.npz: file not found"),
        (["run", "--sim"], "--plan"),
        (["run", "--plan", str(PLAN), "--sim", "--hold", "-1"], "--hold"),
        (["run", "--plan", str(PLAN), "--sim", "--fault", "bogus@1"], "unknown fault kind"),
        (["run", "--plan", str(PLAN), "--sim", "--fault", "stall@1:us=3"], "stall"),
        (["run", "--plan", str(PLAN), "--fault", "drop@1"], "add --sim"),
        (["run", "--plan", str(PLAN), "--sim", "--channel", "can0"], "--sim uses"),
        (["run", "--plan", str(PLAN), "--plant", "mujoco"], "use it with --sim"),
        (["run", "--plan", str(PLAN), "--sim", "--plant", "ode"], "--plant"),
        (["run", "--plan", str(PLAN), "--hw", "missing.yaml", "--sim"], "missing.yaml"),
        (["balance", "--duration", "0", "--sim"], "--duration"),
        (["report", "/nonexistent/run"], "not a run directory"),
        (["run", "--plan", str(PLAN), "--channel", "nocan7"], "nocan7"),  # no such bus
        (["check", "--interface", "socketcan", "--channel", "nocan7"], "nocan7"),
        (["check", "--duration", "x"], "--duration"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path: Path, args, needle) -> None:
    code, _out, err = run_cli(
        capsys,
        *args,
        *(
            ["--log-dir", str(tmp_path)]
            if args[0] in ("run", "balance") and "--log-dir" not in args
            else []
        ),
    )
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], err
    assert "Traceback" not in err
    assert not any(tmp_path.iterdir())  # nothing written


def test_plan_for_another_model_is_refused(capsys, tmp_path: Path, hw: HwConfig) -> None:
    plan = load_plan(PLAN)
    bad = _write_plan(plan, tmp_path / "heavy.npz", m_body_kg=hw.model.m_body_kg * 1.5)
    logs = tmp_path / "runs"
    code, _, err = run_cli(capsys, "run", "--plan", str(bad), "--sim", "--log-dir", str(logs))
    assert code == 2 and "m_body_kg" in err and len(err.strip().splitlines()) == 1
    assert not logs.exists()


def test_corrupt_plan_file_is_refused(capsys, tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    with zipfile.ZipFile(bad, "w") as zf:
        zf.writestr("t.npy", b"not an array")
    code, _, err = run_cli(
        capsys, "run", "--plan", str(bad), "--sim", "--log-dir", str(tmp_path / "r")
    )
    assert code == 2 and str(bad) in err


def test_check_with_the_simulator_sees_every_node(capsys) -> None:
    code, out, err = run_cli(capsys, "check", "--sim", "--sync", "--duration", "0.6", "--json")
    assert code == 0, out + err
    report = json.loads(out)
    for node in ("imu", "drive_x", "drive_y"):
        assert report["nodes"][node]["present"], node
        assert report["nodes"][node]["heartbeat_hz"] > 0
    assert not report["nodes"]["controller"]["present"]  # we are not running one
    assert report["e2e_errors"] == 0
    assert report["messages"]["IMU_ANGLES"]["frames"] > 0  # answered our SYNCs
    code, out, _ = run_cli(capsys, "check", "--sim", "--duration", "0.3")
    assert code == 0 and "imu" in out and "OK" in out
