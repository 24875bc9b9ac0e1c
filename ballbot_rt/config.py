"""Robot configuration: ``hw_config/*.yaml`` → validated, frozen dataclasses.

Validated once, at the edge (like python-can's config handling): every later layer can
trust the values. Unknown keys, missing keys, wrong types and out-of-range values raise
:class:`~ballbot_rt.errors.ConfigError` naming the file, the dotted key and what was
expected.

A field's bounds live in its metadata: ``ge``/``gt``/``le``/``lt`` numeric bounds,
``choices`` for strings, ``items`` for the bounds of a list's numbers, ``window_ms`` for a
count of control cycles whose duration at ``control.rate_hz`` is bounded. Defaults exist
only where a missing key has an obvious meaning (optional features); the robot's physical
parameters and limits must be stated.

Refused before any value is looked at (README "What is refused and why"): anything but a
regular file, files over :data:`MAX_CONFIG_BYTES`, non-UTF-8 or binary text, duplicate
keys, keys that are not strings, merge keys, more than :data:`MAX_YAML_DEPTH` levels of
nesting, more than :data:`MAX_YAML_NODES` nodes once aliases are expanded (alias bombs).
After the schema: every number finite, cross-field limits, the worst-case bus load
(≤ 70 %) and the closed loop of the design model (stable, one-cycle delay).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import os
import stat
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError
from .model import ModelParams

DEFAULT_HW_CONFIG = Path(__file__).resolve().parent.parent / "hw_config" / "ballbot.yaml"
MAX_RATE_HZ = 5000.0  # control.rate_hz (and a plan's rate) at most
MAX_CONFIG_BYTES = 256 * 1024  # ballbot.yaml is ~5 KB; read no more than this
MAX_YAML_DEPTH = 16  # the schema nests 4 deep (sim.faults[i].args.x)
MAX_YAML_NODES = 20_000  # nodes after alias expansion (the schema has ~150)
# Longest a cycle-counted safety window (sensor timeout, stale counters, overruns in a row)
# may last: the upright robot diverges with a time constant of ~0.35 s (λ ≈ 2.9 1/s), so a
# blind or late controller must give up well within it.
MAX_SAFETY_WINDOW_MS = 100.0
MAX_HEARTBEAT_TIMEOUT_MS = 1000.0  # a node silent this long is gone
MAX_DRIVE_WATCHDOG_MS = 100.0  # the drives coast at most this long without commands
PLANT_BACKENDS = ("planar", "mujoco")  # sim.plant (docs/DESIGN.md §8.1)
# SYNC → command time of the real loop (tools/bench_loop.py --latency, in-process bus:
# p50 0.16 ms, p99 0.28 ms) rounded up to the simulator's 0.5 ms sub-step (hw_config/ballbot.yaml).
DEFAULT_COMMAND_DELAY_S = 0.0005
COMMAND_DELAY_CYCLE = "cycle"  # sim.command_delay_s: one full control period


def _f(*, default: Any = dataclasses.MISSING, **bounds: Any) -> Any:
    """A dataclass field with validation metadata."""
    if default is dataclasses.MISSING:
        return field(metadata=bounds)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=bounds)
    return field(default=default, metadata=bounds)


@dataclass(frozen=True, kw_only=True)
class Limits:
    """Physical limits of the robot (planner honours them; the controller enforces them)."""

    max_tilt_deg: float = _f(gt=0.0, le=30.0)  # planner's tilt limit
    max_current_a: float = _f(gt=0.0, le=200.0)  # drive current limit, per axis
    # ball–body torque per motor ampere (gearing incl.); ≤ 100 N·m/A: any real drive train
    torque_per_amp_nm: float = _f(gt=0.0, le=100.0)
    max_speed_mps: float = _f(gt=0.0, le=10.0)  # planner's floor-speed limit

    @property
    def max_torque_nm(self) -> float:
        """Largest torque per axis [N·m] (max_current_a · torque_per_amp_nm)."""
        return self.max_current_a * self.torque_per_amp_nm


@dataclass(frozen=True, kw_only=True)
class PidGains:
    """Gains of one PID loop of the cascade (``control.balance`` or ``control.tracking``)."""

    # Signs: the cascade's convention makes every gain ≥ 0 (a negative one is positive
    # feedback); the closed-loop check at load catches the unstable magnitudes.
    kp: float = _f(ge=0.0)
    ki: float = _f(default=0.0, ge=0.0)
    kd: float = _f(default=0.0, ge=0.0)
    # anti-windup clamp on the I-term output; omit the key for no clamp (YAML must be finite)
    integral_limit: float = _f(default=math.inf, ge=0.0)
    derivative_filter_hz: float = _f(
        default=0.0, ge=0.0
    )  # 0 = unfiltered (derivative on measurement)
    # D-term on −(measured rate) or on (reference rate − measured rate); see control/pid.py
    derivative_on: str = _f(default="measurement", choices=("measurement", "error"))


@dataclass(frozen=True, kw_only=True)
class QuietConfig:
    """``control.quiet:``: the event-based law of a stuck joint at rest (control/quiet.py)."""

    enabled: bool = _f(default=False)
    breakaway_nm: float = _f(default=4.2, gt=0.0, le=100.0)  # D̂_c for the brake's stop
    hold_nm: float = _f(default=4.2, ge=0.0, le=100.0)  # held while stuck, below break-away
    pulse_nm: float = _f(default=0.5, gt=0.0, le=100.0)  # push: this above the hold
    brake_nm: float = _f(default=1.0, ge=0.0, le=100.0)  # brake: this below the hold
    trigger_radps: float = _f(default=1e-3, gt=0.0, le=1.0)  # |u| that fires a push
    reset_radps: float = _f(default=2e-4, ge=0.0, le=1.0)  # |u| a push aims to leave
    reverse_radps: float = _f(default=1e-4, ge=0.0, le=1.0)  # … when it turns the walk back
    abort_radps: float = _f(default=0.02, gt=0.0, le=10.0)  # |u| beyond: continuous law
    band_m: float = _f(default=0.0015, gt=0.0, le=0.1)  # walk back beyond this from station
    exit_band_m: float = _f(default=0.004, gt=0.0, le=0.1)  # continuous law beyond this
    ramp_nm_per_s: float = _f(default=10.0, gt=0.0, le=1e4)  # hold reversal rate
    observer_hz: float = _f(default=1.0, gt=0.0, le=100.0)  # (ψ, ψ̇) observer bandwidth
    stuck_speed_radps: float = _f(default=1e-3, gt=0.0, le=1.0)  # |θ̇| below: stuck
    enter_s: float = _f(default=0.2, gt=0.0, le=10.0)  # stuck this long before taking over


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    """``control:``: loop rate [Hz], PID gains, saturations, slew, friction compensation."""

    rate_hz: float = _f(ge=10.0, le=MAX_RATE_HZ)
    balance: PidGains = _f()  # inner loop: e = ℓ sin φ_d − ℓ sin φ → torque [N·m per m]
    tracking: PidGains = _f()  # outer loop: θ_p − θ → φ_c [rad per rad]
    phi_c_limit_deg: float = _f(gt=0.0, le=20.0)  # saturation of φ_c (Eq. 15)
    current_slew_a_per_s: float = _f(gt=0.0, le=1e6)  # rate limit on the current command
    feedforward: bool = _f(default=False)  # add the plan's τ_ff (Eq. 14)
    current_headroom: float = _f(default=0.8, gt=0.0, le=1.0)  # fraction of max_current_a used
    # Coulomb friction compensation (control/laws.py): estimate D̂_c [N·m], 0 = off; uses
    # sgn(θ̇) above the speed, the feedback torque's sign (ramped over the torque) near rest.
    friction_comp_nm: float = _f(default=0.0, ge=0.0, le=100.0)
    friction_comp_speed_radps: float = _f(default=0.05, gt=0.0, le=10.0)
    friction_comp_torque_nm: float = _f(default=1.0, gt=0.0, le=100.0)
    # near rest the feedback torque's sign is taken low-passed at this cutoff [Hz], 0 = raw
    friction_comp_filter_hz: float = _f(default=0.0, ge=0.0, le=1000.0)
    # heading PID of a yaw drive (control/heading.py): wrap(ψ_ref − ψ) → torque [N·m per rad]
    heading: PidGains = _f(
        default=PidGains(kp=1800.0, ki=4000.0, kd=96.0, integral_limit=30.0, derivative_on="error")
    )
    # the event-based law of a stuck joint at rest (control/quiet.py, docs/DESIGN.md §3.5)
    quiet: QuietConfig = _f(default=QuietConfig())

    @property
    def period_s(self) -> float:
        """Control period [s] (1 / rate_hz)."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """``safety:``: fault thresholds, arming and stop timing (units in the names)."""

    # Every threshold is finite and physically bounded: a limit the sensors cannot report
    # or a window longer than the robot takes to fall switches the check off.
    tilt_limit_deg: float = _f(gt=0.0, le=45.0)  # and ≤ sensor_max_angle_deg
    tilt_rate_limit_dps: float = _f(gt=0.0)  # ≤ sensor_max_rate_dps
    sensor_deadline_fraction: float = _f(default=0.5, gt=0.0, lt=1.0)  # of the period
    # consecutive cycles without a valid frame; cycle windows last ≤ MAX_SAFETY_WINDOW_MS
    sensor_timeout_cycles: int = _f(ge=1, window_ms=MAX_SAFETY_WINDOW_MS)
    stale_limit_cycles: int = _f(ge=1, window_ms=MAX_SAFETY_WINDOW_MS)  # repeated/old counters
    crc_error_budget: int = _f(ge=0, le=1000)  # CRC errors tolerated per second
    heartbeat_timeout_s: float = _f(gt=0.0, le=MAX_HEARTBEAT_TIMEOUT_MS / 1000.0)
    overrun_in_a_row: int = _f(ge=1, window_ms=MAX_SAFETY_WINDOW_MS)
    overrun_per_second: int = _f(ge=1)  # ≤ 10 % of control.rate_hz
    max_tracking_error_m: float = _f(gt=0.0, le=1.0)  # plan/model mismatch
    arm_upright_deg: float = _f(gt=0.0)  # arming window around upright, < tilt_limit_deg
    arm_hold_s: float = _f(ge=0.0)  # how long upright before ARMED → BALANCE, < arm_timeout_s
    arm_timeout_s: float = _f(gt=0.0, le=600.0)  # give up arming after this
    stop_ramp_s: float = _f(default=0.2, gt=0.0, le=2.0)  # STOP ramps current to 0 over this
    # Plausible sensor ranges: beyond them a value is a broken sensor, not a state of the robot
    # (kept inside the wire ranges of ballbot.dbc, ±32.767°, ±327.67 °/s, ±32.767 rad/s).
    sensor_max_angle_deg: float = _f(default=32.0, gt=0.0, le=32.767)
    sensor_max_rate_dps: float = _f(default=300.0, gt=0.0, le=327.67)
    sensor_max_ball_speed_radps: float = _f(default=30.0, gt=0.0, le=32.767)
    # |yaw rate| beyond: implausible (wire ±327.67 °/s; a spinning ballbot stays far below)
    sensor_max_yaw_rate_dps: float = _f(default=300.0, gt=0.0, le=327.67)


@dataclass(frozen=True, kw_only=True)
class CanConfig:
    """``can:``: interface, channel, bit rate [bit/s], DBC, node and CAN ids, heartbeat [s]."""

    interface: str = _f(choices=("socketcan", "virtual"))
    channel: str = _f()
    bitrate: int = _f(default=1_000_000, ge=10_000, le=1_000_000)  # + the bus-load check
    receive_own_messages: bool = _f(default=False)
    use_can_rc: bool = _f(default=False)  # honour the user's can.rc (else ignore_config=True)
    dbc: str = _f(default="ballbot.dbc")  # relative to the YAML file
    nodes: dict[str, int] = _f()  # node name → node id (1..15)
    ids: dict[str, int] = _f()  # message name → 11-bit CAN ID
    heartbeat_period_s: float = _f(default=0.1, ge=0.001, le=1.0)  # < safety.heartbeat_timeout_s
    max_delta_counter: int = _f(
        default=2, ge=1, le=14
    )  # E2E: > this lost in between = wrong sequence

    def dbc_path(self, yaml_path: Path) -> Path:
        """DBC file path; a relative ``dbc`` is resolved against the YAML file's folder."""
        p = Path(self.dbc)
        return p if p.is_absolute() else (yaml_path.parent / p)


@dataclass(frozen=True, kw_only=True)
class DriveConfig:
    """``drive:``: encoder counts per ball revolution, watchdog [s], current lag [s]."""

    encoder_counts_per_rev: int = _f(gt=0, le=1 << 30)  # of the ball, after gearing
    # drive disables itself after this without valid commands
    watchdog_s: float = _f(gt=0.0, le=MAX_DRIVE_WATCHDOG_MS / 1000.0)
    current_lag_s: float = _f(default=0.0, ge=0.0, le=0.1)  # first-order lag of the current loop
    # a yaw drive (docs/DESIGN.md §8.8): node can.nodes.drive_z, DRIVE_Z_* in the schedule
    yaw: bool = _f(default=False)


DRIVE_AXES: tuple[str, ...] = ("x", "y", "yaw")  # ``drives.axes`` names; x and y required
MAX_GEAR_RATIO = 1000.0


@dataclass(frozen=True, kw_only=True)
class DriveAxisConfig:
    """``drives.axes.<x|y|yaw>``: node id, motor torque constant, gear ratio, encoder scaling."""

    node_id: int = _f(ge=0, le=127)  # ODrive 0..63 (checked per profile), CANopen 1..127
    torque_constant_nm_per_a: float = _f(gt=0.0, le=100.0)  # motor N·m per motor A
    gear_ratio: float = _f(gt=0.0, le=MAX_GEAR_RATIO)  # motor revolutions per ball revolution
    direction: int = _f(default=1, ge=-1, le=1)  # +1 / −1: motor sense vs the project's θ
    encoder_counts_per_rev: int = _f(default=0, ge=0, le=1 << 30)  # per motor rev (0: turns)


@dataclass(frozen=True, kw_only=True)
class ODriveConfig:
    """``drives.odrive``: CANSimple settings the drives must have (docs/DESIGN.md §9.3)."""

    firmware: str = _f(default="0.6.11", choices=("0.6.11",))
    encoder_request: str = _f(default="rtr_after_sync", choices=("rtr_after_sync",))
    # axis.config.can.heartbeat_msg_rate_ms (ms → s); must be < safety.heartbeat_timeout_s
    heartbeat_period_s: float = _f(default=0.02, ge=0.001, le=1.0)
    # axis.config.watchdog_timeout the drives are set to (the simulator uses it)
    watchdog_timeout_s: float = _f(default=0.05, gt=0.0, le=MAX_DRIVE_WATCHDOG_MS / 1000.0)
    arm_grace_s: float = _f(default=0.1, gt=0.0, le=1.0)  # CLOSED_LOOP_CONTROL shown within
    # endpoint ids of axis.config.enable_watchdog / .watchdog_timeout (firmware-specific,
    # from its flat_endpoints.json); empty: the watchdog cannot be read back, `check` refuses
    watchdog_endpoints: dict[str, int] = _f(default={})


@dataclass(frozen=True, kw_only=True)
class Cia402Config:
    """``drives.cia402``: what the controller writes into each CiA 402 drive (§9.2)."""

    controller_node_id: int = _f(default=0x20, ge=1, le=127)  # its CiA 301 heartbeat 0x700+n
    rated_torque_mnm: int = _f(default=300, ge=1, le=0xFFFF_FFFF)  # 0x6076 motor rated torque
    max_torque_permille: int = _f(default=10000, ge=1, le=0x7FFF)  # 0x6072 (‰ of rated)
    heartbeat_producer_ms: int = _f(default=100, ge=1, le=0xFFFF)  # 0x1017
    heartbeat_consumer_ms: int = _f(default=250, ge=1, le=0xFFFF)  # 0x1016:01 (controller)
    arm_grace_s: float = _f(default=0.1, gt=0.0, le=1.0)  # Operation enabled shown within


@dataclass(frozen=True, kw_only=True)
class DrivesConfig:
    """``drives:``: which profile the drives speak and each axis's parameters (§9)."""

    profile: str = _f(default="native", choices=("native", "odrive", "cia402"))
    axes: dict[str, DriveAxisConfig] = _f(default={})
    odrive: ODriveConfig = _f(default=ODriveConfig())
    cia402: Cia402Config = _f(default=Cia402Config())


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    """One ``sim.faults`` entry: its kind, start time ``at_s`` [s] and arguments."""

    kind: str = _f()
    at_s: float = _f(default=0.0, ge=0.0, le=86400.0)
    args: dict[str, Any] = _f(default={})


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """``sim:``: integration, friction, IMU errors, plant mismatch, initial tilt [°], faults."""

    substeps: int = _f(default=4, ge=1, le=1000)  # integrator sub-steps per control period
    seed: int = _f(default=0, ge=0, le=2**63 - 1)
    friction: bool = _f(default=True)
    coulomb_smoothing_radps: float = _f(default=1e-3, gt=0.0, le=10.0)
    imu_noise_deg: float = _f(default=0.0, ge=0.0, le=10.0)
    imu_rate_noise_dps: float = _f(default=0.0, ge=0.0, le=100.0)
    imu_bias_deg: float = _f(default=0.0, ge=-10.0, le=10.0)
    imu_latency_cycles: int = _f(default=0, ge=0, le=1000)  # a buffer of this many samples
    mass_scale: float = _f(default=1.0, gt=0.0, le=10.0)
    inertia_scale: float = _f(default=1.0, gt=0.0, le=10.0)
    friction_scale: float = _f(default=1.0, ge=0.0, le=10.0)
    fall_tilt_deg: float = _f(default=30.0, gt=0.0, le=90.0)
    # (x, y) body angles at start
    initial_tilt_deg: list[float] = _f(default=[0.0, 0.0], items={"ge": -90.0, "le": 90.0})
    # body yaw at start (docs/DESIGN.md §8.4): the plan's world frame is the IMU's yaw 0
    initial_yaw_deg: float = _f(default=0.0, ge=-180.0, le=180.0)
    # IMU yaw errors (own noise stream: the pitch/roll noise sequence is unchanged)
    imu_yaw_noise_deg: float = _f(default=0.0, ge=0.0, le=10.0)
    imu_yaw_rate_noise_dps: float = _f(default=0.0, ge=0.0, le=100.0)
    faults: list[FaultSpec] = _f(default=[])
    # Plant backend (docs/DESIGN.md §8.1): the planar model of Eq. 1 or the 3-D MuJoCo one.
    plant: str = _f(default="planar", choices=PLANT_BACKENDS)
    # MuJoCo steps per control period (RK4; 1 = 2 ms at 500 Hz: within µm of the planar
    # RK4 at 4 sub-steps, docs/DESIGN.md §8.3). `substeps` is the planar plant's.
    mujoco_substeps: int = _f(default=1, ge=1, le=100)
    # MuJoCo plant only (docs/DESIGN.md §8.2): ball–floor friction [sliding (1),
    # torsional (m), rolling (m)], contact solref [time constant s, damping ratio] and
    # solimp [d_min, d_max, width m]. Rolling 0 = no rolling resistance (as Eq. 1).
    floor_friction: list[float] = _f(default=[1.0, 0.01, 0.0], items={"ge": 0.0, "le": 10.0})
    contact_solref: list[float] = _f(default=[0.001, 1.0], items={"gt": 0.0, "le": 10.0})
    contact_solimp: list[float] = _f(default=[0.99, 0.999, 0.0001], items={"ge": 0.0, "le": 1.0})
    # SYNC → command [s]: a number 0 ≤ d ≤ control period, or "cycle" (one full period).
    # A simulated drive applies a command this long after the SYNC it answers (lockstep;
    # real time: on arrival); the gain check uses the same delay (docs/DESIGN.md §4.7).
    # Checked in _cross_check and read through HwConfig.command_delay_s.
    command_delay_s: Any = _f(default=DEFAULT_COMMAND_DELAY_S)


@dataclass(frozen=True, kw_only=True)
class HwConfig:
    """The whole hardware YAML, one field per section, and the file it was loaded from."""

    model: ModelParams
    limits: Limits
    control: ControlConfig
    safety: SafetyConfig
    can: CanConfig
    drive: DriveConfig
    sim: SimConfig
    drives: DrivesConfig = field(default_factory=DrivesConfig)
    source: str = "<defaults>"  # file it was loaded from (not a YAML key)

    @property
    def command_delay_s(self) -> float:
        """``sim.command_delay_s`` in seconds ("cycle": control.period_s); 0 ≤ d ≤ period."""
        return resolve_command_delay_s(self.sim.command_delay_s, self.control.period_s, self.source)

    @property
    def dbc_path(self) -> Path:
        """DBC file path, resolved against the YAML file this config came from."""
        return self.can.dbc_path(Path(self.source))


# ModelParams is a plain frozen dataclass in model.py (kept free of YAML concerns); its
# fields are all required, physical and positive except the friction coefficients.
# Upper bounds: generous for any ballbot, but they keep the linear model finite.
MODEL_BOUNDS: dict[str, dict[str, float]] = {
    "m_body_kg": {"gt": 0.0, "le": 1000.0},
    "m_ball_kg": {"gt": 0.0, "le": 1000.0},
    "r_ball_m": {"gt": 0.0, "le": 2.0},
    "l_com_m": {"gt": 0.0, "le": 10.0},
    "i_body_kgm2": {"gt": 0.0, "le": 10_000.0},
    "i_ball_kgm2": {"gt": 0.0, "le": 10_000.0},
    "d_coulomb_nm": {"ge": 0.0, "le": 1000.0},
    "d_viscous_nms": {"ge": 0.0, "le": 1000.0},
    "g_mps2": {"ge": 1.0, "le": 30.0},
    "i_body_yaw_kgm2": {"gt": 0.0, "le": 10_000.0},
}


def load_config(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> HwConfig:
    """Load and validate a hardware YAML file (default: ``hw_config/ballbot.yaml``).

    ``overrides`` maps dotted keys (``sim.mass_scale``) to values that replace the file's
    before validation (a campaign's axes, docs/DESIGN.md §11): the result is checked
    exactly like a file that said so.
    """
    p = Path(path) if path is not None else DEFAULT_HW_CONFIG
    src = str(p)
    text = _read_text(p, src)
    data = _parse_yaml(text, src)
    if not isinstance(data, dict):
        raise ConfigError(src, "", "expected a mapping of sections at the top level")
    if overrides:
        data = _apply_overrides(data, overrides, src)
    cfg = _build(HwConfig, data, src, "", skip={"source"})
    cfg = dataclasses.replace(cfg, source=str(p.resolve()))
    _cross_check(cfg)
    return cfg


def read_yaml(path: str | Path) -> Any:
    """A YAML file as plain data, refused like a hardware YAML (size, keys, depth, bombs)."""
    p = Path(path)
    return _parse_yaml(_read_text(p, str(p)), str(p))


def _apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any], src: str) -> Any:
    """A copy of ``data`` with each dotted key set; the schema then judges the result."""
    out = copy.deepcopy(data)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if len(parts) < 2 or not all(parts):
            raise ConfigError(src, dotted, "an override needs a dotted key like sim.mass_scale")
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:  # a section the file leaves to its defaults: the schema decides
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(src, ".".join(parts[: i + 1]), "is not a section")
            node = child
        node[parts[-1]] = copy.deepcopy(value)
    return out


def _read_text(p: Path, src: str) -> str:
    """The file's text: a regular file, at most MAX_CONFIG_BYTES, UTF-8, no NUL bytes."""
    try:
        # O_NONBLOCK: opening a FIFO must not hang; the fstat below then refuses it.
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise ConfigError(src, "", "file not found") from None
    except OSError as exc:
        raise ConfigError(src, "", f"cannot read ({exc.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise ConfigError(src, "", "not a regular file")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > MAX_CONFIG_BYTES:
            raise ConfigError(src, "", f"larger than {MAX_CONFIG_BYTES} bytes")
        try:
            raw = f.read(MAX_CONFIG_BYTES + 1)
        except OSError as exc:
            raise ConfigError(src, "", f"cannot read ({exc.strerror})") from None
    if len(raw) > MAX_CONFIG_BYTES:  # grew since the fstat
        raise ConfigError(src, "", f"larger than {MAX_CONFIG_BYTES} bytes")
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise ConfigError(src, "", f"binary data, not YAML text (NUL byte at offset {nul})")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(src, "", f"not UTF-8 text (byte offset {exc.start})") from None


class _RefusedError(Exception):
    """A structural problem found while composing the YAML (turned into a ConfigError)."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(problem)
        self.key = key
        self.problem = problem


_STR_TAG = "tag:yaml.org,2002:str"
_MERGE_TAG = "tag:yaml.org,2002:merge"
_INT_TAG = "tag:yaml.org,2002:int"
MAX_INT_DIGITS = 40  # 2**63 has 19 digits; Python refuses to convert > 4300
# libyaml when present (≈ 10× faster); both parsers produce events with an explicit state
# stack, so the depth check of pass 1 runs before anything recurses.
_YamlLoader: type = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _parse_yaml(text: str, src: str) -> Any:
    """YAML → plain data, refusing duplicate/non-string/merge keys, deep nesting, bombs.

    Pass 1 reads only the event stream and bounds the nesting depth; pass 2 composes the
    node graph (aliases shared, not expanded), whose expanded size and keys are checked
    before any Python object is constructed.
    """
    try:
        depth = 0
        for event in yaml.parse(text, Loader=_YamlLoader):
            if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > MAX_YAML_DEPTH:
                    line = event.start_mark.line + 1
                    raise _RefusedError(
                        "", f"nested deeper than {MAX_YAML_DEPTH} levels (line {line})"
                    )
            elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
        loader = _YamlLoader(text)
        try:
            node = loader.get_single_node()
            if node is None:
                return None
            _check_tree(node)
            return loader.construct_document(node)
        finally:
            loader.dispose()
    except _RefusedError as exc:
        raise ConfigError(src, exc.key, exc.problem) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f"line {mark.line + 1}" if mark is not None else "?"
        problem = getattr(exc, "problem", None) or getattr(exc, "reason", None)
        why = f": {problem}" if isinstance(problem, str) else ""
        raise ConfigError(src, "", f"not valid YAML ({at}{why})") from None
    except (ValueError, OverflowError, RecursionError) as exc:  # e.g. a 5000-digit integer
        raise ConfigError(src, "", f"unreadable value ({type(exc).__name__})") from None


def _check_tree(root: yaml.Node) -> None:
    """Keys are unique strings; the tree, aliases expanded, has ≤ MAX_YAML_NODES nodes."""
    sizes: dict[int, int] = {}  # id(node) → expanded node count (aliases share nodes)
    active: set[int] = set()

    def size(node: yaml.Node, path: str) -> int:
        nid = id(node)
        if nid in sizes:
            return sizes[nid]
        if nid in active:
            raise _RefusedError(path, "recursive alias (a node that contains itself)")
        active.add(nid)
        total = 1
        if isinstance(node, yaml.MappingNode):
            seen: dict[str, int] = {}
            for k, v in node.value:
                line = k.start_mark.line + 1
                if isinstance(k, yaml.ScalarNode) and k.tag == _MERGE_TAG:
                    raise _RefusedError(path, f"merge keys (<<) are not accepted (line {line})")
                if not isinstance(k, yaml.ScalarNode) or k.tag != _STR_TAG:
                    raise _RefusedError(
                        path, f"keys must be strings, got {_node_text(k)} (line {line})"
                    )
                if k.value in seen:
                    raise _RefusedError(
                        _join(path, k.value),
                        f"duplicate key (line {line}, first at line {seen[k.value]})",
                    )
                seen[k.value] = line
                total += 1 + size(v, _join(path, k.value))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                total += size(v, f"{path}[{i}]")
        elif node.tag == _INT_TAG and len(node.value) > MAX_INT_DIGITS:
            raise _RefusedError(path, f"an integer of {len(node.value)} characters")
        if total > MAX_YAML_NODES:
            raise _RefusedError(path, f"more than {MAX_YAML_NODES} nodes once aliases are expanded")
        active.discard(nid)
        sizes[nid] = total
        return total

    size(root, "")


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _node_text(node: yaml.Node) -> str:
    if isinstance(node, yaml.ScalarNode):
        kind = node.tag.rsplit(":", 1)[-1]
        return f"{kind} {node.value!r}" if node.value else kind
    return type(node).__name__.removesuffix("Node").lower()


def _cross_check(cfg: HwConfig) -> None:
    src = cfg.source
    for name, node_id in cfg.can.nodes.items():
        if not 1 <= node_id <= 15:
            raise ConfigError(src, f"can.nodes.{name}", f"expected 1..15, got {node_id}")
    if len(set(cfg.can.nodes.values())) != len(cfg.can.nodes):
        raise ConfigError(src, "can.nodes", "node ids must be unique")
    if cfg.drive.yaw and "drive_z" not in cfg.can.nodes:
        raise ConfigError(src, "can.nodes", "drive.yaw needs the yaw drive's node id drive_z")
    for name, can_id in cfg.can.ids.items():
        if not 0 <= can_id <= 0x7FF:
            raise ConfigError(
                src, f"can.ids.{name}", f"expected an 11-bit id 0..0x7FF, got {can_id}"
            )
    if len(set(cfg.can.ids.values())) != len(cfg.can.ids):
        raise ConfigError(src, "can.ids", "CAN ids must be unique")
    if cfg.safety.tilt_limit_deg <= cfg.limits.max_tilt_deg:
        raise ConfigError(
            src, "safety.tilt_limit_deg", "must exceed limits.max_tilt_deg (the plan's tilt limit)"
        )
    if len(cfg.sim.initial_tilt_deg) != 2:
        raise ConfigError(src, "sim.initial_tilt_deg", "expected a list of 2 numbers [x, y]")
    sim = cfg.sim
    if len(sim.floor_friction) != 3 or sim.floor_friction[0] <= 0.0:
        raise ConfigError(
            src, "sim.floor_friction", "expected [sliding > 0, torsional m, rolling m]"
        )
    if len(sim.contact_solref) != 2:
        raise ConfigError(src, "sim.contact_solref", "expected [time constant s, damping ratio]")
    dmin_dmax_width = sim.contact_solimp
    if len(dmin_dmax_width) != 3 or not (
        0.0 < dmin_dmax_width[0] <= dmin_dmax_width[1] < 1.0 and dmin_dmax_width[2] > 0.0
    ):
        raise ConfigError(
            src, "sim.contact_solimp", "expected [d_min, d_max, width m], 0 < d_min ≤ d_max < 1"
        )
    s = cfg.safety
    # A threshold beyond what the sensors can report never trips.
    for key, value, bound_key, bound in (
        ("tilt_limit_deg", s.tilt_limit_deg, "sensor_max_angle_deg", s.sensor_max_angle_deg),
        (
            "tilt_rate_limit_dps",
            s.tilt_rate_limit_dps,
            "sensor_max_rate_dps",
            s.sensor_max_rate_dps,
        ),
    ):
        if value > bound:
            raise ConfigError(
                src, f"safety.{key}", f"{value:g} exceeds safety.{bound_key} = {bound:g}"
            )
    if s.arm_upright_deg >= s.tilt_limit_deg:
        raise ConfigError(src, "safety.arm_upright_deg", "must be below safety.tilt_limit_deg")
    if s.arm_hold_s >= s.arm_timeout_s:
        raise ConfigError(src, "safety.arm_hold_s", "must be below safety.arm_timeout_s")
    rate = cfg.control.rate_hz
    if s.overrun_per_second > 0.1 * rate:
        raise ConfigError(
            src,
            "safety.overrun_per_second",
            f"expected ≤ 10 % of control.rate_hz ({0.1 * rate:g}), got {s.overrun_per_second}",
        )
    for f in dataclasses.fields(SafetyConfig):
        window_ms = f.metadata.get("window_ms")
        if window_ms is None:
            continue
        cycles = getattr(s, f.name)
        if cycles * 1000.0 / rate > window_ms:
            raise ConfigError(
                src,
                f"safety.{f.name}",
                f"{cycles} cycles last {cycles * 1000.0 / rate:g} ms at control.rate_hz = "
                f"{rate:g} Hz, more than {window_ms:g} ms",
            )
    if cfg.can.heartbeat_period_s >= s.heartbeat_timeout_s:
        raise ConfigError(src, "can.heartbeat_period_s", "must be below safety.heartbeat_timeout_s")
    if cfg.drive.watchdog_s <= cfg.control.period_s:
        raise ConfigError(src, "drive.watchdog_s", "must exceed one control period")
    _ = cfg.command_delay_s  # a number in [0, period] or "cycle"
    _check_quiet(cfg)
    _check_drives(cfg)


def _check_quiet(cfg: HwConfig) -> None:
    """``control.quiet``'s settings in the order the law needs them (docs/DESIGN.md §3.5)."""
    q = cfg.control.quiet
    if not q.enabled:
        return
    key = "control.quiet"
    for low, high in (
        ("hold_nm", "breakaway_nm"),  # the hold must not break the joint away
        ("reset_radps", "trigger_radps"),  # a push leaves |u| below the trigger
        ("reverse_radps", "trigger_radps"),
        ("trigger_radps", "abort_radps"),
        ("band_m", "exit_band_m"),  # the walk back starts inside the take-over band
    ):
        if getattr(q, low) >= getattr(q, high):
            raise ConfigError(cfg.source, f"{key}.{low}", f"must be below {key}.{high}")
    if q.brake_nm > q.hold_nm:  # the brake is hold − brake_nm, not a reversal
        raise ConfigError(cfg.source, f"{key}.brake_nm", f"must not exceed {key}.hold_nm")


def _check_drives(cfg: HwConfig) -> None:
    """The drive profile's axes, scaling and CAN ids (docs/DESIGN.md §9.1)."""
    src = cfg.source
    d = cfg.drives
    if d.profile == "native":
        if d.axes:
            raise ConfigError(src, "drives.axes", "the native profile takes no axes (drive: …)")
        return
    for name in d.axes:
        if name not in DRIVE_AXES:
            raise ConfigError(
                src, f"drives.axes.{name}", f"expected one of {', '.join(DRIVE_AXES)}"
            )
    for name in ("x", "y"):
        if name not in d.axes:
            raise ConfigError(src, f"drives.axes.{name}", f"missing axis (profile {d.profile})")
    for name, ax in d.axes.items():
        key = f"drives.axes.{name}"
        if ax.direction not in (-1, 1):
            raise ConfigError(src, f"{key}.direction", f"expected 1 or -1, got {ax.direction}")
        # The controller's current is the motor current: gear · Kt must be the
        # ball-torque-per-ampere the gains and the planner assume.
        kt_ball = ax.gear_ratio * ax.torque_constant_nm_per_a
        if not math.isclose(kt_ball, cfg.limits.torque_per_amp_nm, rel_tol=0.01):
            raise ConfigError(
                src,
                f"{key}.gear_ratio",
                f"gear_ratio · torque_constant_nm_per_a = {kt_ball:g} N·m/A, but "
                f"limits.torque_per_amp_nm = {cfg.limits.torque_per_amp_nm:g} (within 1 %)",
            )
    nodes = [ax.node_id for ax in d.axes.values()]
    if len(set(nodes)) != len(nodes):
        raise ConfigError(src, "drives.axes", "node ids must be unique")
    if d.profile == "cia402":
        _check_cia402(cfg)
        return
    if d.profile != "odrive":
        return
    o = d.odrive
    if o.heartbeat_period_s >= cfg.safety.heartbeat_timeout_s:
        raise ConfigError(
            src, "drives.odrive.heartbeat_period_s", "must be below safety.heartbeat_timeout_s"
        )
    if o.watchdog_timeout_s <= cfg.control.period_s:
        raise ConfigError(src, "drives.odrive.watchdog_timeout_s", "must exceed one control period")
    for k in o.watchdog_endpoints:
        if k not in ("enable_watchdog", "watchdog_timeout"):
            raise ConfigError(
                src,
                f"drives.odrive.watchdog_endpoints.{k}",
                "expected enable_watchdog and watchdog_timeout",
            )
    if o.watchdog_endpoints and len(o.watchdog_endpoints) != 2:
        raise ConfigError(
            src,
            "drives.odrive.watchdog_endpoints",
            "expected both enable_watchdog and watchdog_timeout",
        )
    for k, v in o.watchdog_endpoints.items():
        if not 0 <= v <= 0xFFFF:
            raise ConfigError(
                src, f"drives.odrive.watchdog_endpoints.{k}", f"expected 0..65535, got {v}"
            )
    # node-id range and CAN-id collisions: app.robot.check_drive_ids (protocol facts)


def _check_cia402(cfg: HwConfig) -> None:
    """CiA 402 settings that depend on other sections (docs/DESIGN.md §9.2)."""
    src = cfg.source
    c = cfg.drives.cia402
    for name, ax in cfg.drives.axes.items():
        if ax.encoder_counts_per_rev <= 0:
            raise ConfigError(
                src, f"drives.axes.{name}.encoder_counts_per_rev", "CiA 402 needs counts > 0"
            )
    if c.heartbeat_producer_ms / 1000.0 >= cfg.safety.heartbeat_timeout_s:
        raise ConfigError(
            src, "drives.cia402.heartbeat_producer_ms", "must be below safety.heartbeat_timeout_s"
        )
    if c.heartbeat_consumer_ms / 1000.0 <= cfg.can.heartbeat_period_s:
        raise ConfigError(
            src,
            "drives.cia402.heartbeat_consumer_ms",
            "must exceed can.heartbeat_period_s (the controller's heartbeat period)",
        )
    limit_nm = cfg.limits.max_current_a * cfg.limits.torque_per_amp_nm
    for name, ax in cfg.drives.axes.items():
        max_nm = c.max_torque_permille * c.rated_torque_mnm * 1e-6 * ax.gear_ratio
        if max_nm < limit_nm * 0.999:
            raise ConfigError(
                src,
                "drives.cia402.max_torque_permille",
                f"the drive's limit {max_nm:g} N·m at the ball (axis {name}) is below "
                f"limits.max_current_a · torque_per_amp_nm = {limit_nm:g} N·m",
            )
    # node-id range and CAN-id collisions: app.robot.check_drive_ids (protocol facts)


def resolve_command_delay_s(value: Any, period_s: float, source: str = "<defaults>") -> float:
    """``sim.command_delay_s`` → seconds: "cycle" is ``period_s``; a number must be in [0, period_s]."""
    key = "sim.command_delay_s"
    if value == COMMAND_DELAY_CYCLE:
        return period_s
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(
            source,
            key,
            f"expected a number of seconds or {COMMAND_DELAY_CYCLE!r}, got {_show(value)}",
        )
    d = float(value)
    # A whole period written as a number (0.002 at 500 Hz) is that period, to the ppb.
    if period_s < d <= period_s * (1.0 + 1e-9):
        d = period_s
    if not (math.isfinite(d) and 0.0 <= d <= period_s):
        raise ConfigError(
            source,
            key,
            f"expected 0 ≤ d ≤ the control period {period_s:g} s (or {COMMAND_DELAY_CYCLE!r}), "
            f"got {_show(value)}",
        )
    return d


def _looks_numeric(text: str) -> bool:
    """A string Python reads as a number (``1e3``) that YAML 1.1 left as text."""
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(tp: Any, value: Any, src: str, key: str, meta: dict[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(src, key, f"expected a mapping, got {type(value).__name__}")
        return _build(tp, value, src, key + ".")
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(src, key, f"expected a list, got {type(value).__name__}")
        item_meta = meta.get("items", {})
        return [
            _check_value(item_tp, v, src, f"{key}[{i}]", item_meta) for i, v in enumerate(value)
        ]
    if origin is dict:
        _k_tp, v_tp = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(src, key, f"expected a mapping, got {type(value).__name__}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ConfigError(src, key, f"keys must be strings, got {_show(k)}")
            out[k] = _check_value(v_tp, v, src, f"{key}.{k}", {})
        return out
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            hint = ""
            if isinstance(value, str) and _looks_numeric(value):  # YAML 1.1: 1e3 is a string
                hint = " (YAML reads a number with an exponent only with a dot and a sign: 1.0e+3)"
            raise ConfigError(src, key, f"expected a number, got {_show(value)}{hint}")
        try:
            value = float(value)
        except OverflowError:
            value = math.inf
        if not math.isfinite(value):  # .inf would switch a limit off; NaN compares false
            raise ConfigError(src, key, f"expected a finite number, got {_show(value)}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(src, key, f"expected an integer, got {_show(value)}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(src, key, f"expected true or false, got {_show(value)}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(src, key, f"expected a string, got {_show(value)}")
    elif tp is Any:
        _check_plain(value, src, key)
        return value
    else:  # pragma: no cover - schema bug
        raise TypeError(f"unsupported config type {tp} at {key}")
    _check_bounds(value, src, key, meta)
    return value


def _show(value: Any, limit: int = 40) -> str:
    """A value for an error message: its repr, one line, at most ``limit`` characters."""
    if isinstance(value, int) and abs(value) >= 10**30:
        return "a huge integer"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _check_plain(value: Any, src: str, key: str) -> None:
    """Free-form values (fault args): plain YAML data, every number finite."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(src, key, f"expected a finite number, got {_show(value)}")
    if isinstance(value, dict):
        for k, v in value.items():
            _check_plain(v, src, f"{key}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_plain(v, src, f"{key}[{i}]")
    elif value is not None and not isinstance(value, (bool, int, float, str)):
        raise ConfigError(src, key, f"expected plain data, got {type(value).__name__}")


def _check_bounds(value: Any, src: str, key: str, meta: dict[str, Any]) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(
            src, key, f"expected one of {', '.join(meta['choices'])}, got {_show(value)}"
        )
    for op, test, word in (
        ("gt", lambda v, b: v > b, ">"),
        ("ge", lambda v, b: v >= b, "≥"),
        ("lt", lambda v, b: v < b, "<"),
        ("le", lambda v, b: v <= b, "≤"),
    ):
        if op in meta and not test(value, meta[op]):
            raise ConfigError(src, key, f"expected a value {word} {meta[op]:g}, got {_show(value)}")


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """The schema class's resolved annotations (once per class: every load re-used them)."""
    return typing.get_type_hints(cls)


def _build(
    cls: type, data: dict[str, Any], src: str, prefix: str, skip: set[str] = frozenset()
) -> Any:
    hints = _type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            src, prefix + str(unknown[0]), f"unknown key (expected one of: {', '.join(fields)})"
        )
    kwargs = {}
    for name, f in fields.items():
        key = prefix + name
        if name not in data:
            has_default = (
                f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            )
            if not has_default or cls is ModelParams:  # physical parameters must be stated
                raise ConfigError(src, key, "missing key")
            continue
        meta = dict(f.metadata)
        if cls is ModelParams:
            meta = MODEL_BOUNDS.get(name, {})
        tp = hints[name]
        if isinstance(tp, types.UnionType):  # pragma: no cover - not used in the schema
            raise TypeError(f"union types unsupported at {key}")
        kwargs[name] = _check_value(tp, data[name], src, key, meta)
    return cls(**kwargs)


def config_to_dict(cfg: Any) -> Any:
    """Plain-data view of a config (for plan metadata and run summaries)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [config_to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: config_to_dict(v) for k, v in cfg.items()}
    return cfg
