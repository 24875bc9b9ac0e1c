"""tools/design_gains.py: the YAML writer keeps the file valid, atomic, and comments intact."""

from __future__ import annotations

import dataclasses
import importlib.util
import shutil
from pathlib import Path

import pytest

from ballbot_rt.config import load_config
from ballbot_rt.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location(
        "design_gains", REPO / "tools" / "design_gains.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def hw_copy(tmp_path: Path) -> Path:
    for name in ("ballbot.yaml", "ballbot.dbc"):
        shutil.copy(REPO / "hw_config" / name, tmp_path / name)
    return tmp_path / "ballbot.yaml"


def test_write_gains_round_trip(tool, hw_copy: Path) -> None:
    cfg = load_config(hw_copy)
    bal = dataclasses.replace(cfg.control.balance, kp=1234.5, kd=456.75)
    trk = dataclasses.replace(cfg.control.tracking, kp=0.0215, ki=0.0077, kd=0.0201)
    before = hw_copy.read_text()
    tool.write_gains(hw_copy, bal, trk)
    after = load_config(hw_copy)
    assert (after.control.balance.kp, after.control.balance.ki, after.control.balance.kd) == (
        1234.5,
        cfg.control.balance.ki,
        456.75,
    )
    assert (after.control.tracking.kp, after.control.tracking.ki, after.control.tracking.kd) == (
        0.0215,
        0.0077,
        0.0201,
    )
    text = hw_copy.read_text()
    comments = [line for line in before.splitlines() if "#" in line]
    assert all(c.split("#", 1)[1] in text for c in comments)  # every comment survives
    assert after.safety == cfg.safety and after.model == cfg.model  # nothing else touched
    assert sorted(p.name for p in hw_copy.parent.iterdir()) == ["ballbot.dbc", "ballbot.yaml"]


def test_write_gains_refuses_a_file_without_the_keys(tool, hw_copy: Path) -> None:
    text = hw_copy.read_text().replace("    kd: ", "    # kd: ", 1)
    hw_copy.write_text(text)
    cfg_gains = load_config(REPO / "hw_config" / "ballbot.yaml").control
    with pytest.raises(ConfigError, match=r"control\.balance\.kd"):
        tool.write_gains(hw_copy, cfg_gains.balance, cfg_gains.tracking)
    assert hw_copy.read_text() == text  # untouched, no temp file left behind
    assert sorted(p.name for p in hw_copy.parent.iterdir()) == ["ballbot.dbc", "ballbot.yaml"]


def test_main_prints_margins_and_exits_cleanly_on_bad_input(tool, capsys, tmp_path: Path) -> None:
    assert tool.main([]) == 0
    out = capsys.readouterr().out
    assert "gain margin" in out and "1000 Hz" in out and "phase margin" in out
    assert tool.main(["--hw", str(tmp_path / "missing.yaml")]) == 2
    assert "file not found" in capsys.readouterr().err
