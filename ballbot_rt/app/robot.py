"""The robot's configuration as both CLIs load it: the file, then what needs the robot.

:func:`ballbot_rt.config.load_config` checks a hardware YAML on its own (syntax, types,
ranges, cross-field bounds). A config is only accepted for a run or a plan when it also
fits the robot it describes, which needs the layers above the config: its DBC (the
worst-case bus load of the cyclic schedule at the configured rate and bitrate, ≤ 70 %)
and its control laws (the discrete closed loop of the design model with the configured
SYNC → command delay ``sim.command_delay_s`` and the drive's current lag, stable). ``ballbot-plan`` and ``ballbot-rt`` both call
:func:`load_robot_config`, so they refuse the same files with the same line.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..config import HwConfig, load_config
from ..control.discrete import cascade_controller, closed_loop_matrix, discrete_plant
from ..control.laws import ControlParams
from ..errors import BallbotError, ConfigError
from ..protocol.busload import MAX_WORST_CASE_LOAD, worst_case_bus_load
from ..protocol.schedule import frame_lengths

__all__ = ["check_bus_load", "check_closed_loop", "check_drive_ids", "load_robot_config"]


def load_robot_config(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> HwConfig:
    """Load a hardware YAML (with dotted-key ``overrides``) and check it against its DBC
    and its control laws."""
    cfg = load_config(path, overrides)
    check_drive_ids(cfg)
    check_bus_load(cfg)
    check_closed_loop(cfg)
    return cfg


_DLC_CACHE: dict[tuple[Any, ...], tuple[tuple[int, ...], int]] = {}


def check_drive_ids(cfg: HwConfig) -> None:
    """A drive profile's CAN ids must miss every id of can.ids (docs/DESIGN.md §9.1): a
    collision is refused naming both frames."""
    if cfg.drives.profile == "cia402":
        _check_cia402_ids(cfg)
        return
    if cfg.drives.profile != "odrive":
        return
    from ..protocol.profiles import odrive

    src = cfg.source
    for name, ax in cfg.drives.axes.items():
        if ax.node_id > odrive.MAX_NODE_ID:
            raise ConfigError(
                src,
                f"drives.axes.{name}.node_id",
                f"ODrive node ids are 0..{odrive.MAX_NODE_ID}, got {ax.node_id}",
            )
    by_id = {v: k for k, v in cfg.can.ids.items()}
    nodes = {n: a.node_id for n, a in cfg.drives.axes.items()}
    for what, can_id in odrive.profile_frame_ids(nodes).items():
        if can_id in by_id:
            raise ConfigError(
                src,
                "drives.axes",
                f"{what} has CAN id 0x{can_id:03X}, the id of can.ids.{by_id[can_id]}",
            )


def _check_cia402_ids(cfg: HwConfig) -> None:
    """The CiA 402 id plan against can.ids (protocol.profiles.cia402.id_plan_problem)."""
    from ..protocol.profiles.cia402 import id_plan_problem

    axes = cfg.drives.axes
    problem = id_plan_problem(
        cfg.can.ids,
        {n: a.node_id for n, a in axes.items()},
        cfg.drives.cia402.controller_node_id,
    )
    if problem is not None:
        key, text = problem
        raise ConfigError(cfg.source, key, text)


def check_bus_load(cfg: HwConfig) -> None:
    """Worst-case load of the DBC's cyclic traffic at control.rate_hz ≤ 70 % of can.bitrate."""
    path = cfg.dbc_path
    try:
        st = path.stat()
        key: tuple[Any, ...] | None = (
            str(path.resolve()),
            st.st_mtime_ns,
            st.st_size,
            tuple(sorted(cfg.can.ids.items())),
            cfg.drive.yaw,
        )
    except OSError:
        key = None  # Codec.from_config names the problem
    cached = _DLC_CACHE.get(key) if key is not None else None
    if cached is None:
        # The DLCs from the DBC's BO_ lines (no cantools, no python-can: ballbot-plan
        # starts fast); anything unusual goes to the full codec, which names the problem.
        # A run loads the full codec anyway and checks the whole DBC there.
        # The fast path knows the fixed x/y schedule only; the yaw drive's frames (§8.8)
        # come from the codec's schedule.
        cached = None if cfg.drive.yaw else frame_lengths(path)
    if cached is None:
        from ..protocol.codec import Codec

        try:
            codec = Codec.from_config(cfg)
        except ConfigError:
            raise
        except BallbotError as exc:
            raise ConfigError(cfg.source, "can.dbc", str(exc)) from None
        sched = codec.schedule
        cached = (
            tuple(codec[name].dlc for name in sched.per_cycle),
            max(codec[name].dlc for name in sched.heartbeats.values()),
        )
        if key is not None:
            _DLC_CACHE.clear()  # one DBC at a time: the cache only saves re-parsing it
            _DLC_CACHE[key] = cached
    cycle, heartbeat_dlc = cached
    c = cfg.can
    load = worst_case_bus_load(
        cycle, cfg.control.rate_hz, c.bitrate, len(c.nodes), c.heartbeat_period_s, heartbeat_dlc
    )
    if cfg.drives.profile == "odrive":  # the drives' frames are CANSimple (docs/DESIGN.md §9.3)
        from ..protocol.codec import Codec
        from ..protocol.profiles import odrive

        load = odrive.bus_load(Codec.from_config(cfg), cfg)["load_percent_worst"] / 100.0
    elif cfg.drives.profile == "cia402":  # the drives' frames are CANopen (§9.2)
        from ..protocol.codec import Codec
        from ..protocol.profiles import cia402

        load = cia402.bus_load(Codec.from_config(cfg), cfg)["load_percent_worst"] / 100.0
    if not load <= MAX_WORST_CASE_LOAD:
        raise ConfigError(
            cfg.source,
            "can.bitrate",
            f"worst-case bus load {100.0 * load:.0f} % at control.rate_hz = "
            f"{cfg.control.rate_hz:g} Hz and {c.bitrate} bit/s exceeds "
            f"{100.0 * MAX_WORST_CASE_LOAD:.0f} %",
        )


def check_closed_loop(cfg: HwConfig) -> None:
    """The design model's discrete closed loop (command delay, drive lag) must be stable."""
    rate = cfg.control.rate_hz
    delay_s = cfg.command_delay_s
    with np.errstate(all="ignore"):
        plant = discrete_plant(
            cfg.model, rate, delay_s=delay_s, current_lag_s=cfg.drive.current_lag_s
        )
        ctrl = cascade_controller(ControlParams.from_config(cfg))
        m = closed_loop_matrix(plant, ctrl)
    if not np.all(np.isfinite(m)):
        raise ConfigError(cfg.source, "model", "the linearised model is not finite")
    radius = float(np.max(np.abs(np.linalg.eigvals(m))))
    if not radius < 1.0:
        raise ConfigError(
            cfg.source,
            "control.balance",
            f"these control.balance/control.tracking gains do not stabilise the design "
            f"model at {rate:g} Hz with a {delay_s * 1e3:g} ms command delay (largest |z| = "
            f"{radius:.4f} ≥ 1; "
            "tools/design_gains.py designs stable ones)",
        )
