"""Helpers for the in-process runtime tests: one call = one complete run on a virtual bus."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from ballbot_rt.app.session import SessionOptions, SessionResult, run_session
from ballbot_rt.config import HwConfig
from ballbot_rt.planner.planfile import Plan, load_plan
from ballbot_rt.runtime.loop import RunSpec

REPO = Path(__file__).resolve().parents[2]


def _cyclic_messages() -> tuple[str, ...]:
    from ballbot_rt.config import load_config
    from ballbot_rt.protocol.codec import Codec

    return Codec.from_config(load_config()).schedule.answers


#: The cyclic answers of a cycle as the DBC's schedule derives them (protocol/schedule.py).
CYCLIC_MESSAGES = _cyclic_messages()
PLANS = REPO / "plans"


def tweak(cfg: HwConfig, **sections: dict[str, Any]) -> HwConfig:
    """``tweak(cfg, safety={"tilt_limit_deg": 20})``: a copy with some fields replaced."""
    changes = {
        name: dataclasses.replace(getattr(cfg, name), **fields) for name, fields in sections.items()
    }
    return dataclasses.replace(cfg, **changes)


def session(
    cfg: HwConfig,
    log_dir: Path,
    *,
    plan: Plan | None = None,
    faults: tuple[str, ...] = (),
    lockstep: bool = True,
    **spec: Any,
) -> SessionResult:
    """Run the controller against the built-in simulator (lockstep unless told otherwise)."""
    clock = spec.pop("clock", None)
    run_spec = RunSpec(plan=plan, lockstep=lockstep, **spec)
    opts = SessionOptions(
        cfg=cfg,
        spec=run_spec,
        mode="run" if plan is not None else "balance",
        plan_path=None,
        sim=True,
        sim_faults=list(faults),
        log_dir=log_dir,
        install_signal_handlers=False,
        clock=clock,
    )
    return run_session(opts)


@pytest.fixture(scope="session")
def plan_1m(hw: HwConfig) -> Plan:
    return load_plan(PLANS / "1m_diag.npz", rate_hz=hw.control.rate_hz, limits=hw.limits)


@pytest.fixture(scope="session")
def plan_arc(hw: HwConfig) -> Plan:
    return load_plan(PLANS / "arc.npz", rate_hz=hw.control.rate_hz, limits=hw.limits)
