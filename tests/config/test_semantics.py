"""The load-time semantic checks agree with their sources: the bus-load formula the run
summary reports, the design model's closed loop, the committed configs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ballbot_rt.app.robot import check_bus_load, load_robot_config
from ballbot_rt.app.session import bus_load
from ballbot_rt.config import HwConfig
from ballbot_rt.control.discrete import cascade_controller, discrete_plant, spectral_radius
from ballbot_rt.control.laws import ControlParams
from ballbot_rt.errors import ConfigError
from ballbot_rt.protocol.busload import (
    MAX_WORST_CASE_LOAD,
    bus_load_fraction,
    frame_bits,
    worst_case_bus_load,
)
from ballbot_rt.protocol.codec import Codec

from ..conftest import HW_YAML
from .helpers import write_yaml

GOOD = HW_YAML.read_text(encoding="utf-8")


def test_committed_configs_load() -> None:
    for name in ("ballbot.yaml", "vcan.yaml"):
        assert isinstance(load_robot_config(HW_YAML.parent / name), HwConfig)


def test_busload_formula_by_hand() -> None:
    # 7 frames per cycle at 500 Hz + 4 heartbeats at 10 Hz, docs/DESIGN.md §4.5 frame lengths
    dlcs = (2, 7, 6, 8, 8, 5, 5)
    expected = (sum(frame_bits(n) for n in dlcs) * 500 + 40 * frame_bits(3)) / 1_000_000
    assert worst_case_bus_load(dlcs, 500.0, 1_000_000, 4, 0.1, 3) == pytest.approx(expected)
    nominal = bus_load_fraction(dlcs, 500.0, 1_000_000, 4, 0.1, 3, stuffed=False)
    assert nominal == pytest.approx((sum(47 + 8 * n for n in dlcs) * 500 + 40 * 71) / 1e6)


def test_config_check_and_run_summary_use_the_same_number(hw: HwConfig) -> None:
    summary = bus_load(Codec.from_config(hw), hw)
    assert summary["load_percent_worst"] == pytest.approx(
        34.84, abs=0.01
    )  # IMU frames 8 + 8, drive status 6 + 6, group command 6 bytes (§4.5)
    # the bitrate at which the loader starts refusing is where the summary crosses 70 %
    limit_bitrate = summary["load_percent_worst"] / 100.0 * hw.can.bitrate / MAX_WORST_CASE_LOAD
    for bitrate, ok in ((int(limit_bitrate) + 1, True), (int(limit_bitrate) - 1, False)):
        cfg = dataclasses.replace(hw, can=dataclasses.replace(hw.can, bitrate=bitrate))
        worst = bus_load(Codec.from_config(cfg), cfg)["load_percent_worst"]
        assert (worst <= 70.0) == ok
        if ok:
            check_bus_load(cfg)
        else:
            with pytest.raises(ConfigError, match=r"can\.bitrate: worst-case bus load 70 %"):
                check_bus_load(cfg)


@pytest.mark.parametrize("scale", [0.05, 0.5, 1.0, 3.0, 30.0, 100.0])
def test_stability_check_agrees_with_the_design_model(hw: HwConfig, scale, tmp_path) -> None:
    """Scale the inner loop's gains: accepted exactly when design.py's loop is stable (with
    the configured command delay)."""
    balance = dataclasses.replace(
        hw.control.balance, kp=hw.control.balance.kp * scale, kd=hw.control.balance.kd * scale
    )
    cfg = dataclasses.replace(hw, control=dataclasses.replace(hw.control, balance=balance))
    plant = discrete_plant(
        cfg.model,
        cfg.control.rate_hz,
        delay_s=cfg.command_delay_s,
        current_lag_s=cfg.drive.current_lag_s,
    )
    stable = spectral_radius(plant, cascade_controller(ControlParams.from_config(cfg))) < 1.0
    text = GOOD.replace("kp: 1158.8", f"kp: {balance.kp!r}", 1).replace(
        "kd: 543.44", f"kd: {balance.kd!r}", 1
    )
    hw_path = write_yaml(tmp_path, text)
    if stable:
        assert load_robot_config(hw_path).control.balance.kp == balance.kp
    else:
        with pytest.raises(ConfigError, match="do not stabilise"):
            load_robot_config(hw_path)


def test_the_stability_scan_covers_both_outcomes(hw: HwConfig) -> None:
    radii = []
    for scale in (0.05, 1.0, 100.0):
        b = dataclasses.replace(
            hw.control.balance, kp=hw.control.balance.kp * scale, kd=hw.control.balance.kd * scale
        )
        cfg = dataclasses.replace(hw, control=dataclasses.replace(hw.control, balance=b))
        plant = discrete_plant(cfg.model, 500.0, delay_s=0.0005, current_lag_s=0.0005)
        radii.append(spectral_radius(plant, cascade_controller(ControlParams.from_config(cfg))))
    assert radii[1] < 1.0 and radii[0] > 1.0 and radii[2] > 1.0
    assert np.all(np.isfinite(radii))


def test_loading_a_config_does_not_import_scipy() -> None:
    """The stability check runs on numpy only: ``ballbot-rt run`` starts without scipy."""
    import subprocess
    import sys

    code = (
        "import sys; from ballbot_rt.app.robot import load_robot_config; load_robot_config(); "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'matplotlib')); "
        "print(bad)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    assert out.strip() == "[]", out


@pytest.mark.parametrize(
    ("text", "want_s"),
    [
        ("cycle", 0.002),
        ("0.0", 0.0),
        ("0.0005", 0.0005),
        ("0.002", 0.002),
        ("0.0020000000001", 0.002),
    ],
)
def test_command_delay_values(text: str, want_s: float, tmp_path) -> None:
    """A number in [0, period] (a whole period to the ppb is the period) or ``cycle``."""
    cfg = load_robot_config(
        write_yaml(tmp_path, GOOD.replace("command_delay_s: 0.0005", f"command_delay_s: {text}"))
    )
    assert cfg.command_delay_s == want_s
    fast = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, rate_hz=1000.0))
    if text == "cycle":  # one period of whatever rate the config runs at
        assert fast.command_delay_s == 0.001
