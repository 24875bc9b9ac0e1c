"""``drives:`` (docs/DESIGN.md §9.1): the profile, its axes and the CAN-id plan are checked
at load; a profile frame on an id of the project's protocol is refused, naming both."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ballbot_rt.app.robot import load_robot_config
from ballbot_rt.config import load_config
from ballbot_rt.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
ODRIVE = (REPO / "hw_config" / "odrive.yaml").read_text()


def _yaml(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robot.yaml"
    p.write_text(text)
    (tmp_path / "ballbot.dbc").write_bytes((REPO / "hw_config" / "ballbot.dbc").read_bytes())
    return p


def test_the_committed_configs() -> None:
    assert load_robot_config(REPO / "hw_config" / "ballbot.yaml").drives.profile == "native"
    cfg = load_robot_config(REPO / "hw_config" / "odrive.yaml")
    assert cfg.drives.profile == "odrive"
    assert list(cfg.drives.axes) == ["x", "y"]
    assert {a.node_id for a in cfg.drives.axes.values()} == {16, 17}


@pytest.mark.parametrize(
    ("old", "new", "key", "text"),
    [
        # node 12: ids 0x180..0x19F — its heartbeat 0x181 is IMU_ANGLES
        ("node_id: 16", "node_id: 12", "drives.axes", "drive x Heartbeat (ODrive node 12) has CAN id 0x181, the id of can.ids.IMU_ANGLES"),
        # node 4: 0x080 is SYNC (cmd 0 is unused by CANSimple, but 0x081 … are node 4's)
        ("node_id: 17", "node_id: 56", "drives.axes", "(ODrive node 56) has CAN id 0x701, the id of can.ids.HEARTBEAT_CONTROLLER"),
        ("node_id: 16", "node_id: 0", "drives.axes", "drive x Heartbeat (ODrive node 0) has CAN id 0x001, the id of can.ids.ESTOP"),
        ("node_id: 16", "node_id: 64", "drives.axes.x.node_id", "ODrive node ids are 0..63"),
        ("node_id: 16", "node_id: 17", "drives.axes", "node ids must be unique"),
        ("gear_ratio: 20.0      #", "gear_ratio: 10.0      #", "drives.axes.x.gear_ratio", "limits.torque_per_amp_nm"),
        ("direction: 1          #", "direction: 0          #", "drives.axes.x.direction", "expected 1 or -1"),
        ("profile: odrive", "profile: nodrive", "drives.profile", "expected one of native, odrive, cia402"),
        ("heartbeat_period_s: 0.02 ", "heartbeat_period_s: 0.6 ", "drives.odrive.heartbeat_period_s", "below safety.heartbeat_timeout_s"),
        ("enable_watchdog: 420", "enable_watchdogs: 420", "drives.odrive.watchdog_endpoints.enable_watchdogs", "expected enable_watchdog"),
    ],
)  # fmt: skip
def test_refused(tmp_path: Path, old: str, new: str, key: str, text: str) -> None:
    assert old in ODRIVE, old
    p = _yaml(tmp_path, ODRIVE.replace(old, new, 1))
    with pytest.raises(ConfigError) as exc:
        load_robot_config(p)
    assert exc.value.key == key, str(exc.value)
    assert text in str(exc.value)


def test_native_takes_no_axes(tmp_path: Path) -> None:
    text = ODRIVE.replace("profile: odrive", "profile: native")
    with pytest.raises(ConfigError, match="the native profile takes no axes"):
        load_config(_yaml(tmp_path, text))


def test_a_collision_is_one_line_and_exit_2(tmp_path: Path) -> None:
    p = _yaml(tmp_path, ODRIVE.replace("node_id: 16", "node_id: 12", 1))
    r = subprocess.run(
        [sys.executable, "-m", "ballbot_rt.cli.rt", "run", "--hw", str(p), "--plan",
         str(REPO / "plans" / "1m_diag.npz"), "--sim", "--lockstep", "--log-dir", str(tmp_path / "runs")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "0x181" in lines[0] and "IMU_ANGLES" in lines[0] and "drive x Heartbeat" in lines[0]
    assert not (tmp_path / "runs").exists()


def test_odrive_yaml_is_the_same_robot_as_ballbot_yaml() -> None:
    """odrive.yaml differs from ballbot.yaml only in its drives section (kept in sync)."""
    from ballbot_rt.config import config_to_dict

    a = config_to_dict(load_config(REPO / "hw_config" / "ballbot.yaml"))
    b = config_to_dict(load_config(REPO / "hw_config" / "odrive.yaml"))
    for d in (a, b):
        d.pop("drives")
        d.pop("source")
    assert a == b
