"""Robot configuration: ``hw_config/*.yaml`` → validated, frozen dataclasses.

Validated once, at the edge (like python-can's config handling): every later layer can
trust the values. Unknown keys, missing keys, wrong types and out-of-range values raise
:class:`~ballbot_rt.errors.ConfigError` naming the file, the dotted key and what was
expected.

A field's bounds live in its metadata: ``ge``/``gt``/``le``/``lt`` numeric bounds,
``choices`` for strings. Defaults exist only where a missing key has an obvious meaning
(optional features); the robot's physical parameters and limits must be stated.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError
from .model import ModelParams

DEFAULT_HW_CONFIG = Path(__file__).resolve().parent.parent / "hw_config" / "ballbot.yaml"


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
    torque_per_amp_nm: float = _f(gt=0.0)  # ball–body torque per motor ampere (gearing incl.)
    max_speed_mps: float = _f(gt=0.0, le=10.0)  # planner's floor-speed limit

    @property
    def max_torque_nm(self) -> float:
        return self.max_current_a * self.torque_per_amp_nm


@dataclass(frozen=True, kw_only=True)
class PidGains:
    kp: float = _f()
    ki: float = _f(default=0.0)
    kd: float = _f(default=0.0)
    integral_limit: float = _f(default=math.inf, ge=0.0)  # anti-windup clamp on the I-term output
    derivative_filter_hz: float = _f(
        default=0.0, ge=0.0
    )  # 0 = unfiltered (derivative on measurement)
    # D-term on −(measured rate) or on (reference rate − measured rate); see control/pid.py
    derivative_on: str = _f(default="measurement", choices=("measurement", "error"))


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    rate_hz: float = _f(gt=0.0, le=5000.0)
    balance: PidGains = _f()  # inner loop: e = ℓ sin φ_d − ℓ sin φ → torque [N·m per m]
    tracking: PidGains = _f()  # outer loop: θ_p − θ → φ_c [rad per rad]
    phi_c_limit_deg: float = _f(gt=0.0, le=20.0)  # saturation of φ_c (Eq. 15)
    current_slew_a_per_s: float = _f(gt=0.0)  # rate limit on the current command
    feedforward: bool = _f(default=False)  # add the plan's τ_ff (Eq. 14)
    current_headroom: float = _f(default=0.8, gt=0.0, le=1.0)  # fraction of max_current_a used
    # Coulomb friction compensation (control/laws.py): estimate D̂_c [N·m], 0 = off; uses
    # sgn(θ̇) above the speed, the feedback torque's sign (ramped over the torque) near rest.
    friction_comp_nm: float = _f(default=0.0, ge=0.0)
    friction_comp_speed_radps: float = _f(default=0.05, gt=0.0)
    friction_comp_torque_nm: float = _f(default=1.0, gt=0.0)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    tilt_limit_deg: float = _f(gt=0.0, le=45.0)
    tilt_rate_limit_dps: float = _f(gt=0.0)
    sensor_deadline_fraction: float = _f(default=0.5, gt=0.0, lt=1.0)  # of the period
    sensor_timeout_cycles: int = _f(ge=1)  # consecutive cycles without a valid frame
    stale_limit_cycles: int = _f(ge=1)  # consecutive repeated/old counters
    crc_error_budget: int = _f(ge=0)  # CRC errors tolerated per second
    heartbeat_timeout_s: float = _f(gt=0.0)
    overrun_in_a_row: int = _f(ge=1)
    overrun_per_second: int = _f(ge=1)
    max_tracking_error_m: float = _f(gt=0.0)  # plan/model mismatch
    arm_upright_deg: float = _f(gt=0.0)  # arming window around upright
    arm_hold_s: float = _f(ge=0.0)  # how long upright before ARMED → BALANCE
    arm_timeout_s: float = _f(gt=0.0)  # give up arming after this
    stop_ramp_s: float = _f(default=0.2, gt=0.0)  # STOP ramps current to 0 over this
    # Plausible sensor ranges: beyond them a value is a broken sensor, not a state of the robot
    # (kept inside the wire ranges of ballbot.dbc, ±32.767°, ±327.67 °/s, ±32.767 rad/s).
    sensor_max_angle_deg: float = _f(default=32.0, gt=0.0)
    sensor_max_rate_dps: float = _f(default=300.0, gt=0.0)
    sensor_max_ball_speed_radps: float = _f(default=30.0, gt=0.0)


@dataclass(frozen=True, kw_only=True)
class CanConfig:
    interface: str = _f(choices=("socketcan", "virtual"))
    channel: str = _f()
    bitrate: int = _f(default=1_000_000, gt=0, le=1_000_000)
    receive_own_messages: bool = _f(default=False)
    use_can_rc: bool = _f(default=False)  # honour the user's can.rc (else ignore_config=True)
    dbc: str = _f(default="ballbot.dbc")  # relative to the YAML file
    nodes: dict[str, int] = _f()  # node name → node id (1..15)
    ids: dict[str, int] = _f()  # message name → 11-bit CAN ID
    heartbeat_period_s: float = _f(default=0.1, gt=0.0)
    max_delta_counter: int = _f(
        default=2, ge=1, le=14
    )  # E2E: > this lost in between = wrong sequence

    def dbc_path(self, yaml_path: Path) -> Path:
        p = Path(self.dbc)
        return p if p.is_absolute() else (yaml_path.parent / p)


@dataclass(frozen=True, kw_only=True)
class DriveConfig:
    encoder_counts_per_rev: int = _f(gt=0)  # of the ball, after gearing
    watchdog_s: float = _f(gt=0.0)  # drive disables itself after this without valid commands
    current_lag_s: float = _f(default=0.0, ge=0.0)  # first-order lag of the current loop


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    kind: str = _f()
    at_s: float = _f(default=0.0, ge=0.0)
    args: dict[str, Any] = _f(default={})


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    substeps: int = _f(default=4, ge=1)  # integrator sub-steps per control period
    seed: int = _f(default=0, ge=0)
    friction: bool = _f(default=True)
    coulomb_smoothing_radps: float = _f(default=1e-3, gt=0.0)
    imu_noise_deg: float = _f(default=0.0, ge=0.0)
    imu_rate_noise_dps: float = _f(default=0.0, ge=0.0)
    imu_bias_deg: float = _f(default=0.0)
    imu_latency_cycles: int = _f(default=0, ge=0)
    mass_scale: float = _f(default=1.0, gt=0.0)
    inertia_scale: float = _f(default=1.0, gt=0.0)
    friction_scale: float = _f(default=1.0, ge=0.0)
    fall_tilt_deg: float = _f(default=30.0, gt=0.0, le=90.0)
    initial_tilt_deg: list[float] = _f(default=[0.0, 0.0])  # (x, y) body angles at start
    faults: list[FaultSpec] = _f(default=[])


@dataclass(frozen=True, kw_only=True)
class HwConfig:
    model: ModelParams
    limits: Limits
    control: ControlConfig
    safety: SafetyConfig
    can: CanConfig
    drive: DriveConfig
    sim: SimConfig
    source: str = "<defaults>"  # file it was loaded from (not a YAML key)

    @property
    def dbc_path(self) -> Path:
        return self.can.dbc_path(Path(self.source))


# ModelParams is a plain frozen dataclass in model.py (kept free of YAML concerns); its
# fields are all required, physical and positive except the friction coefficients.
_MODEL_BOUNDS: dict[str, dict[str, float]] = {
    "m_body_kg": {"gt": 0.0},
    "m_ball_kg": {"gt": 0.0},
    "r_ball_m": {"gt": 0.0},
    "l_com_m": {"gt": 0.0},
    "i_body_kgm2": {"gt": 0.0},
    "i_ball_kgm2": {"gt": 0.0},
    "d_coulomb_nm": {"ge": 0.0},
    "d_viscous_nms": {"ge": 0.0},
    "g_mps2": {"gt": 0.0},
}


def load_config(path: str | Path | None = None) -> HwConfig:
    """Load and validate a hardware YAML file (default: ``hw_config/ballbot.yaml``)."""
    p = Path(path) if path is not None else DEFAULT_HW_CONFIG
    src = str(p)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(src, "", "file not found") from None
    except OSError as exc:
        raise ConfigError(src, "", f"cannot read ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f"line {mark.line + 1}" if mark is not None else "?"
        raise ConfigError(src, "", f"not valid YAML ({at})") from None
    if not isinstance(data, dict):
        raise ConfigError(src, "", "expected a mapping of sections at the top level")
    cfg = _build(HwConfig, data, src, "", skip={"source"})
    cfg = dataclasses.replace(cfg, source=str(p.resolve()))
    _cross_check(cfg)
    return cfg


def _cross_check(cfg: HwConfig) -> None:
    src = cfg.source
    for name, node_id in cfg.can.nodes.items():
        if not 1 <= node_id <= 15:
            raise ConfigError(src, f"can.nodes.{name}", f"expected 1..15, got {node_id}")
    if len(set(cfg.can.nodes.values())) != len(cfg.can.nodes):
        raise ConfigError(src, "can.nodes", "node ids must be unique")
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
        return [_check_value(item_tp, v, src, f"{key}[{i}]", {}) for i, v in enumerate(value)]
    if origin is dict:
        _k_tp, v_tp = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(src, key, f"expected a mapping, got {type(value).__name__}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ConfigError(src, key, f"keys must be strings, got {k!r}")
            out[k] = v if v_tp is Any else _check_value(v_tp, v, src, f"{key}.{k}", {})
        return out
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(src, key, f"expected a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise ConfigError(src, key, "expected a number, got NaN")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(src, key, f"expected an integer, got {value!r}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(src, key, f"expected true or false, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(src, key, f"expected a string, got {value!r}")
    elif tp is Any:
        return value
    else:  # pragma: no cover - schema bug
        raise TypeError(f"unsupported config type {tp} at {key}")
    _check_bounds(value, src, key, meta)
    return value


def _check_bounds(value: Any, src: str, key: str, meta: dict[str, Any]) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(src, key, f"expected one of {', '.join(meta['choices'])}, got {value!r}")
    for op, test, word in (
        ("gt", lambda v, b: v > b, ">"),
        ("ge", lambda v, b: v >= b, "≥"),
        ("lt", lambda v, b: v < b, "<"),
        ("le", lambda v, b: v <= b, "≤"),
    ):
        if op in meta and not test(value, meta[op]):
            raise ConfigError(src, key, f"expected a value {word} {meta[op]}, got {value!r}")


def _build(
    cls: type, data: dict[str, Any], src: str, prefix: str, skip: set[str] = frozenset()
) -> Any:
    hints = typing.get_type_hints(cls)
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
            meta = _MODEL_BOUNDS.get(name, {})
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
