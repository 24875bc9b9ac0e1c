"""ControlParams refuses zero where the law divides by it (mutation-run finding)."""

from __future__ import annotations

import dataclasses

import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.control.laws import ControlParams

POSITIVE = (
    "rate_hz",
    "l_com_m",
    "torque_per_amp_nm",
    "current_limit_a",
    "current_slew_a_per_s",
    "phi_c_limit_rad",
    "friction_comp_speed_radps",
    "friction_comp_torque_nm",
)


@pytest.mark.parametrize("name", POSITIVE)
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf")])
def test_strictly_positive_parameters(hw: HwConfig, name: str, value: float) -> None:
    params = ControlParams.from_config(hw)
    with pytest.raises(ValueError, match=name):
        dataclasses.replace(params, **{name: value})


@pytest.mark.parametrize("name", ["friction_comp_nm", "friction_comp_filter_hz"])
def test_friction_compensation_may_be_off_but_not_negative(hw: HwConfig, name: str) -> None:
    params = ControlParams.from_config(hw)
    assert getattr(dataclasses.replace(params, **{name: 0.0}), name) == 0.0
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=name):
            dataclasses.replace(params, **{name: bad})


def test_safe_defaults_feedforward_and_friction_compensation_off(hw: HwConfig) -> None:
    """Built by hand (not from a config), the law adds nothing the operator did not ask for."""
    p = ControlParams.from_config(hw)
    bare = ControlParams(
        rate_hz=p.rate_hz,
        l_com_m=p.l_com_m,
        torque_per_amp_nm=p.torque_per_amp_nm,
        current_limit_a=p.current_limit_a,
        current_slew_a_per_s=p.current_slew_a_per_s,
        phi_c_limit_rad=p.phi_c_limit_rad,
        balance=p.balance,
        tracking=p.tracking,
    )
    assert bare.feedforward is False
    assert bare.friction_comp_nm == 0.0
    assert bare.friction_comp_filter_hz == 0.0
