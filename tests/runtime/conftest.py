"""Helpers for the in-process runtime tests: one call = one complete run on a virtual bus."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from ballbot_rt.app import session as _session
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


class BusHook:
    """The controller's bus handle with test hooks on ``send``/``recv`` (else the bus).

    ``on_send(msg)`` / ``on_recv(link)`` run before each call; they may raise (a failing
    bus, an injected bug). The controller's loop and link are compiled (setup.py), so a
    test injects at the bus the link is given, not by patching their methods.
    """

    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self.link: Any = None
        self.on_send: Callable[[Any], None] | None = None
        self.on_recv: Callable[[Any], None] | None = None

    def send(self, msg: Any, timeout: float | None = None) -> None:
        if self.on_send is not None:
            self.on_send(msg)
        self._bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> Any:
        if self.on_recv is not None:
            self.on_recv(self.link)
        return self._bus.recv(timeout)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


def hook_controller_bus(monkeypatch: pytest.MonkeyPatch) -> BusHook:
    """The next session's controller link gets its bus through a :class:`BusHook`."""
    real = _session.ControllerLink
    hook = BusHook(None)

    def make_link(bus: Any, *args: Any, **kwargs: Any) -> Any:
        hook._bus = bus
        hook.link = real(hook, *args, **kwargs)
        return hook.link

    monkeypatch.setattr(_session, "ControllerLink", make_link)
    return hook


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
