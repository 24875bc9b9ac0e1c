"""Lockstep command latency (docs/DESIGN.md §4.7): a drive's current changes at t_k + d.

The command of cycle k is handled at the SYNC instant t_k (program order); the plant
must see it ``sim.command_delay_s`` later — not before — rounded to whole sub-steps.
"""

from __future__ import annotations

import math
from typing import Any

import can
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.sim.nodes import SimulatedRobot

from .harness import Controller, quiet


class _SpyPlant:
    """The robot's plant (the nodes reach it through ``PlantBackend``), recording each
    ``set_current`` as (plant sub-step, axis, current); everything else is the plant's."""

    def __init__(self, plant: Any, applied: list[tuple[int, int, float]]) -> None:
        self._plant = plant
        self._applied = applied

    def set_current(self, axis: int, current_a: float) -> None:
        self._applied.append((self._plant.steps, axis, current_a))
        self._plant.set_current(axis, current_a)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)


@pytest.fixture
def make(hw: HwConfig, virtual_channel: str, codec):
    buses = []

    def make_(delay):
        cfg = quiet(hw, command_delay_s=delay, friction=False)
        channel = f"{virtual_channel}-{len(buses)}"
        ctl = Controller(cfg, channel, codec)
        rbus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        buses.extend((ctl.bus, rbus))
        robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=codec)
        applied: list[tuple[int, int, float]] = []  # (plant sub-step, axis, current)
        robot.plant = _SpyPlant(robot.plant, applied)
        return ctl, robot, cfg, applied

    yield make_
    for b in buses:
        b.shutdown()


@pytest.mark.parametrize(
    ("delay", "steps"),
    [(0.0, 0), (0.0005, 1), (0.001, 2), (0.0015, 3), ("cycle", 4), (0.002, 4), (0.0007, 1)],
)
def test_step_command_acts_at_the_delay(make, delay, steps):
    ctl, robot, cfg, applied = make(delay)
    n = cfg.sim.substeps
    for _ in range(3):
        ctl.cycle(robot, currents_a=(0.0, 0.0))
    k = ctl.sync()  # the SYNC at t_k: the plant is at sub-step 3n
    robot.poll()
    ctl.collect()
    assert robot.plant.steps == 3 * n
    applied.clear()
    ctl.command(k, (5.0, -2.0))
    robot.poll()
    target = [pl.current_target_a for pl in robot.plant.planes]
    if steps == 0:  # no delay: on receipt, at t_k
        assert applied == [(3 * n, 0, 5.0), (3 * n, 1, -2.0)]
        return
    assert applied == [] and target == [0.0, 0.0]  # nothing yet at t_k
    ctl.sync()
    robot.poll()
    assert applied == [(3 * n + steps, 0, 5.0), (3 * n + steps, 1, -2.0)]
    # The drive's own current lag then starts at t_k + d: at t_{k+1} it has run T − d.
    lag = cfg.drive.current_lag_s
    run_s = (n - steps) * cfg.control.period_s / n
    want = 5.0 * (1.0 - math.exp(-run_s / lag))
    assert robot.plant.planes[0].current_a == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_a_disabled_drive_drops_the_command_it_took(make):
    """An e-stop between the command and t_k + d: the taken current never acts."""
    ctl, robot, _cfg, applied = make(0.001)
    ctl.cycle(robot, currents_a=(0.0, 0.0))
    ctl.cycle(robot, currents_a=(4.0, 4.0))  # taken, pending
    ctl.send("ESTOP", 0, 1)
    robot.poll()
    applied.clear()
    ctl.cycle(robot, currents_a=(4.0, 4.0))
    ctl.cycle(robot, currents_a=None)
    assert all(value == 0.0 for _, _, value in applied)
    assert [pl.current_a for pl in robot.plant.planes] == [0.0, 0.0]


def test_watchdog_counts_from_the_sync_instant(make):
    """The drive's bookkeeping stays at t_k: the watchdog trips as without a delay."""
    trips = []
    for delay in (0.0, "cycle"):
        ctl, robot, _cfg, _ = make(delay)
        for _ in range(5):
            ctl.cycle(robot, currents_a=(0.5, 0.5))
        for i in range(100):
            ctl.cycle(robot, currents_a=None)
            if not robot.drives[0].enabled:
                trips.append(i)
                break
    assert len(trips) == 2 and trips[0] == trips[1]
