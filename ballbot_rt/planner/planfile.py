"""Plan files (DESIGN.md §6): ``.npz`` tables, one row per control cycle.

Arrays: ``t`` (N,) [s]; (N, 2) with columns (x, y): ``phi``, ``dphi``, ``ddphi`` [rad,
rad/s, rad/s²], ``theta``, ``dtheta`` [rad, rad/s], ``pos``, ``vel`` [m, m/s], ``tau_ff``
[N·m]; ``meta``: a JSON string in a 0-d array with at least ``schema`` ("ballbot-plan/1"),
``rate_hz``, ``model``, ``planner`` (method, parameters, objective, iterations,
residuals), ``start``, ``goal``, ``t_f``. Positions are relative to where the robot stands
when the plan starts.

Writing is atomic (temp file in the same directory, fsync, ``os.replace``) and
byte-reproducible (fixed zip timestamps). Reading never unpickles (``allow_pickle=False``)
and validates everything a controller relies on before anything else sees the data.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Limits
from ..errors import PlanError
from ..fileio import atomic_path

SCHEMA = "ballbot-plan/1"
COLUMNS = ("phi", "dphi", "ddphi", "theta", "dtheta", "pos", "vel", "tau_ff")
KEYS = ("t", *COLUMNS, "meta")
META_KEYS = ("schema", "rate_hz", "model", "planner", "start", "goal", "t_f")
PLANNER_KEYS = ("method", "parameters", "objective", "iterations", "residuals")
TIME_TOL_S = 1e-9  # allowed deviation of t from i / rate_hz
CONSISTENCY_TOL_M = 1e-9  # pos vs r (θ + φ), vel vs r (θ̇ + φ̇)
LIMIT_TOL = 1e-9  # relative slack on the limit checks (round-off only)
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed timestamp: same plan → same bytes


@dataclass(frozen=True, eq=False)
class Plan:
    """A validated plan table. Arrays are read-only; ``meta`` is the decoded JSON."""

    t: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    ddphi: np.ndarray
    theta: np.ndarray
    dtheta: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    tau_ff: np.ndarray
    meta: dict[str, Any]

    def __post_init__(self) -> None:
        for name in ("t", *COLUMNS):
            arr = np.array(getattr(self, name), dtype=np.float64, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def rate_hz(self) -> float:
        return float(self.meta["rate_hz"])

    @property
    def t_f_s(self) -> float:
        return float(self.meta["t_f"])

    @property
    def n_rows(self) -> int:
        return int(self.t.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ("t", *COLUMNS)}


# --- writing --------------------------------------------------------------------------


def save_plan(plan: Plan, path: str | Path) -> None:
    """Write ``plan`` to ``path`` atomically. The plan is validated first."""
    path = Path(path)
    validate_plan(plan, str(path))
    meta_json = json.dumps(plan.meta, sort_keys=True, allow_nan=False)
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, arr in (*plan.arrays().items(), ("meta", np.array(meta_json))):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr, order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)  # fixed: reproducible
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


# --- reading --------------------------------------------------------------------------


def load_plan(
    path: str | Path, *, rate_hz: float | None = None, limits: Limits | None = None
) -> Plan:
    """Load and validate a plan file.

    ``rate_hz``: the controller's rate; the plan must have been made for it.
    ``limits``: when given, the plan must stay within them (tilt, current, speed).
    Raises :class:`PlanError` naming the file and the field.
    """
    src = str(path)
    p = Path(path)
    if not p.is_file():
        raise PlanError(f"{src}: file not found")
    try:
        npz = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise PlanError(f"{src}: not a readable .npz plan file ({_short(exc)})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise PlanError(f"{src}: not a .npz plan file (a single .npy array)")
    with npz:
        names = set(npz.files)
        missing = [k for k in KEYS if k not in names]
        if missing:
            raise PlanError(f"{src}: missing field '{missing[0]}'")
        unknown = sorted(names - set(KEYS))
        if unknown:
            raise PlanError(f"{src}: unknown field '{unknown[0]}' (expected {', '.join(KEYS)})")
        arrays: dict[str, np.ndarray] = {}
        for name in KEYS:
            try:
                arrays[name] = npz[name]
            except ValueError as exc:  # object arrays need pickle: refused
                raise PlanError(f"{src}: field '{name}': {_short(exc)}") from None
            except (OSError, EOFError, zipfile.BadZipFile) as exc:
                raise PlanError(f"{src}: field '{name}': unreadable ({_short(exc)})") from None
    meta = _decode_meta(arrays.pop("meta"), src)
    for name, arr in arrays.items():
        if arr.dtype != np.float64:
            raise PlanError(f"{src}: field '{name}': expected float64, got {arr.dtype}")
    plan = Plan(meta=meta, **arrays)
    validate_plan(plan, src, rate_hz=rate_hz, limits=limits)
    return plan


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _decode_meta(arr: np.ndarray, src: str) -> dict[str, Any]:
    if arr.shape != () or arr.dtype.kind != "U":
        raise PlanError(f"{src}: field 'meta': expected a 0-d string array holding JSON")
    try:
        meta = json.loads(str(arr[()]))
    except json.JSONDecodeError as exc:
        raise PlanError(f"{src}: field 'meta': not valid JSON ({exc.msg})") from None
    if not isinstance(meta, dict):
        raise PlanError(f"{src}: field 'meta': expected a JSON object")
    return meta


def _number(meta: dict[str, Any], key: str, src: str, *, positive: bool = True) -> float:
    v = meta.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise PlanError(f"{src}: meta.{key}: expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise PlanError(f"{src}: meta.{key}: expected a positive number, got {v!r}")
    return float(v)


def validate_plan(
    plan: Plan, src: str, *, rate_hz: float | None = None, limits: Limits | None = None
) -> None:
    """Every check of the §6 contract (also run before writing)."""
    meta = plan.meta
    for key in META_KEYS:
        if key not in meta:
            raise PlanError(f"{src}: meta.{key}: missing")
    if meta["schema"] != SCHEMA:
        raise PlanError(f"{src}: meta.schema: expected {SCHEMA!r}, got {meta['schema']!r}")
    plan_rate = _number(meta, "rate_hz", src)
    t_f = _number(meta, "t_f", src)
    planner = meta["planner"]
    if not isinstance(planner, dict):
        raise PlanError(f"{src}: meta.planner: expected an object")
    for key in PLANNER_KEYS:
        if key not in planner:
            raise PlanError(f"{src}: meta.planner.{key}: missing")
    model = meta["model"]
    if not isinstance(model, dict):
        raise PlanError(f"{src}: meta.model: expected an object")
    r_m = _number(model, "r_ball_m", src)

    t = plan.t
    if t.ndim != 1 or t.shape[0] < 2:
        raise PlanError(f"{src}: field 't': expected shape (N,) with N ≥ 2, got {t.shape}")
    n = t.shape[0]
    for name in COLUMNS:
        arr = getattr(plan, name)
        if arr.shape != (n, 2):
            raise PlanError(f"{src}: field '{name}': expected shape ({n}, 2), got {arr.shape}")
    for name in ("t", *COLUMNS):
        arr = getattr(plan, name)
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero((~np.isfinite(arr.reshape(n, -1))).any(axis=1))[0])
            raise PlanError(f"{src}: field '{name}': non-finite value at row {bad}")
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        bad = int(np.flatnonzero(dt <= 0.0)[0]) + 1
        raise PlanError(
            f"{src}: field 't': not strictly increasing at row {bad} "
            f"(t = {t[bad]:.9g} s, row {bad - 1}: t = {t[bad - 1]:.9g} s)"
        )
    ideal = np.arange(n) / plan_rate
    dev = np.abs(t - ideal)
    if dev.max() > TIME_TOL_S:
        bad = int(np.argmax(dev))
        raise PlanError(
            f"{src}: field 't': not one row per cycle at meta.rate_hz = {plan_rate:g} Hz "
            f"(row {bad}: t = {t[bad]:.9g} s, expected {ideal[bad]:.9g} s)"
        )
    if abs(t[-1] - t_f) > TIME_TOL_S:
        raise PlanError(f"{src}: meta.t_f: {t_f:g} s does not match the last row t = {t[-1]:g} s")
    if rate_hz is not None and abs(plan_rate - rate_hz) > 1e-9 * rate_hz:
        raise PlanError(
            f"{src}: meta.rate_hz: plan made for {plan_rate:g} Hz, the controller runs at "
            f"{rate_hz:g} Hz (re-plan with this hardware config)"
        )
    # Model consistency: floor position x = r (θ + φ) (DESIGN.md §1), relative to the start.
    for name, lhs, a, b in (
        ("pos", plan.pos, plan.theta, plan.phi),
        ("vel", plan.vel, plan.dtheta, plan.dphi),
    ):
        err = np.abs(lhs - r_m * (a + b)).max()
        if err > CONSISTENCY_TOL_M * max(1.0, np.abs(lhs).max()):
            raise PlanError(
                f"{src}: field '{name}': inconsistent with r·(θ + φ) by {err:.3g} "
                f"(meta.model.r_ball_m = {r_m:g})"
            )
    if np.abs(plan.pos[0]).max() > CONSISTENCY_TOL_M:
        raise PlanError(f"{src}: field 'pos': must start at 0 (relative to the start)")
    if limits is not None:
        check_limits(plan, limits, src)


def check_limits(plan: Plan, limits: Limits, src: str) -> None:
    """Tilt (norm of both planes), current per axis (Eq. 14 / torque_per_amp), floor speed."""
    slack = 1.0 + LIMIT_TOL
    tilt_deg = np.degrees(np.hypot(plan.phi[:, 0], plan.phi[:, 1]))
    if tilt_deg.max() > limits.max_tilt_deg * slack:
        row = int(np.argmax(tilt_deg))
        raise PlanError(
            f"{src}: field 'phi': tilt {tilt_deg[row]:.3f}° at t = {plan.t[row]:.3f} s exceeds "
            f"limits.max_tilt_deg = {limits.max_tilt_deg:g}"
        )
    current_a = np.abs(plan.tau_ff) / limits.torque_per_amp_nm
    if current_a.max() > limits.max_current_a * slack:
        row, axis = np.unravel_index(int(np.argmax(current_a)), current_a.shape)
        raise PlanError(
            f"{src}: field 'tau_ff': current {current_a[row, axis]:.2f} A ({'xy'[axis]}) at "
            f"t = {plan.t[row]:.3f} s exceeds limits.max_current_a = {limits.max_current_a:g}"
        )
    speed = np.hypot(plan.vel[:, 0], plan.vel[:, 1])
    if speed.max() > limits.max_speed_mps * slack:
        row = int(np.argmax(speed))
        raise PlanError(
            f"{src}: field 'vel': speed {speed[row]:.3f} m/s at t = {plan.t[row]:.3f} s exceeds "
            f"limits.max_speed_mps = {limits.max_speed_mps:g}"
        )
