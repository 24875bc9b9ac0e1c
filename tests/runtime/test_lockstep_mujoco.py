"""The must-show runs on the MuJoCo plant (docs/DESIGN.md §8): controller + simulator in
lockstep, committed hw_config (friction, IMU noise, quantisation), ``sim.plant: mujoco``.

The longer scenarios (60 s station keeping, pushes on both axes, the arc) are in
``tools/mujoco_scenarios.py``; here the 1 m diagonal, its reproduction and the planar run
it must agree with, one push and ±20 % mass/inertia.
"""

from __future__ import annotations

import numpy as np
import pytest

from ballbot_rt.app.session import SessionResult
from ballbot_rt.config import HwConfig
from ballbot_rt.planner.planfile import Plan
from ballbot_rt.runtime.telemetry import load_telemetry

from .conftest import session, tweak
from .test_lockstep import assert_plan_executed, truth_xy

pytest.importorskip("mujoco")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def mj(hw: HwConfig) -> HwConfig:
    return tweak(hw, sim={"plant": "mujoco"})


@pytest.fixture(scope="module")
def runs(
    hw: HwConfig, mj: HwConfig, plan_1m: Plan, tmp_path_factory
) -> tuple[SessionResult, SessionResult, SessionResult]:
    """1m_diag on MuJoCo twice (same seed) and once on the planar plant."""
    first = session(mj, tmp_path_factory.mktemp("mj1"), plan=plan_1m)
    second = session(mj, tmp_path_factory.mktemp("mj2"), plan=plan_1m)
    planar = session(hw, tmp_path_factory.mktemp("planar"), plan=plan_1m)
    return first, second, planar


def test_1m_diag_on_mujoco(runs, plan_1m: Plan, mj: HwConfig) -> None:
    res = runs[0]
    assert res.summary["config"]["sim"]["plant"] == "mujoco"
    assert_plan_executed(res, plan_1m, mj)  # final ≤ 1 cm, tracking ≤ 3 cm, truth at goal


def test_two_mujoco_lockstep_runs_are_bit_identical(runs) -> None:
    (a, meta_a), (b, meta_b) = (load_telemetry(r.run_dir / "telemetry.npz") for r in runs[:2])
    assert meta_a == meta_b and a.keys() == b.keys()
    for name in a:
        assert a[name].tobytes() == b[name].tobytes(), name
    assert runs[0].summary["sim_truth"] == runs[1].summary["sim_truth"]


def test_planar_and_mujoco_agree_within_5_mm(runs, hw: HwConfig) -> None:
    """Per cycle (the encoder-measured position, both plants' r(θ + φ) without yaw) and at
    the end (the plants' own world position)."""
    (a, _), (p, _) = (load_telemetry(r.run_dir / "telemetry.npz") for r in (runs[0], runs[2]))
    assert len(a["t"]) == len(p["t"])
    assert np.abs(a["pos"] - p["pos"]).max() <= 0.005
    assert np.linalg.norm(truth_xy(runs[0], hw) - truth_xy(runs[2], hw)) <= 0.005
    # they are different plants, not the same numbers twice
    assert np.abs(a["pos"] - p["pos"]).max() > 1e-6


def test_a_30_nm_push_is_recovered_on_mujoco(mj: HwConfig, tmp_path) -> None:
    res = session(
        mj, tmp_path, balance_duration_s=6.0, faults=("push@2:torque=30,duration=0.1,axis=y",)
    )
    s = res.summary
    assert res.exit_code == 0, s["fault"]
    assert s["max_tilt_deg"] > 0.5  # the push really tilted it
    assert np.linalg.norm(truth_xy(res, mj)) <= 0.03


@pytest.mark.parametrize("scale", [1.2, 0.8], ids=["plus20%", "minus20%"])
def test_mass_inertia_mismatch_on_mujoco(
    mj: HwConfig, plan_1m: Plan, tmp_path, scale: float
) -> None:
    """The 3-D plant ±20 % heavier/more inert than the controller believes: within 3 cm."""
    cfg = tweak(mj, sim={"mass_scale": scale, "inertia_scale": scale})
    res = session(cfg, tmp_path, plan=plan_1m)
    s = res.summary
    assert res.exit_code == 0, s["fault"]
    assert s["max_tracking_error_m"] <= 0.03
    assert np.linalg.norm(truth_xy(res, cfg) - plan_1m.pos[-1]) <= 0.03
