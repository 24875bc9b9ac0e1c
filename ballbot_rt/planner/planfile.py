"""Plan files (docs/DESIGN.md §6.1): ``.npz`` tables, one row per control cycle.

Arrays: ``t`` (N,) [s]; (N, 2) with columns (x, y): ``phi``, ``dphi``, ``ddphi`` [rad,
rad/s, rad/s²], ``theta``, ``dtheta`` [rad, rad/s], ``pos``, ``vel`` [m, m/s], ``tau_ff``
[N·m]; ``meta``: a JSON string in a 0-d array, checked against :data:`META_SCHEMA`
(``schema`` "ballbot-plan/1", ``rate_hz``, ``model``, ``planner`` (method, parameters,
objective, iterations, residuals), ``start``, ``goal``, ``t_f``; optional ``limits``,
``peaks``, ``vias``, ``source_config``). Positions are relative to where the robot stands
when the plan starts.

Writing is atomic (temp file in the same directory, fsync, ``os.replace``) and
byte-reproducible (fixed zip timestamps). Reading never unpickles and bounds every size
before allocating: the file, the zip directory, ``meta`` (read first), then each ``.npy``
header (shape and dtype must be those ``meta`` implies: N = t_f·rate_hz + 1 ≤
:data:`MAX_PLAN_DURATION_S` · rate_hz + 1 rows) before its data is read.

What a loaded plan satisfies (README "What is refused and why"):

* meta: every field typed and range-checked, nesting ≤ :data:`MAX_META_DEPTH`;
* t = i / rate_hz; pos = r (θ + φ) and vel = r (θ̇ + φ̇) to :data:`CONSISTENCY_TOL_M`;
* static ends: tilt ≤ :data:`STATIC_TILT_DEG`, tilt rate ≤ :data:`STATIC_TILT_RATE_DPS`,
  floor speed ≤ :data:`STATIC_SPEED_MPS` in the first and the last row; pos starts at 0;
* derivatives consistent, no jumps: for each pair (x, ẋ) in (φ, φ̇), (θ, θ̇), (pos, vel)
  the trapezoid residual r_k = x_{k+1} − x_k − T (ẋ_k + ẋ_{k+1})/2 (T = 1/rate_hz) of a
  smooth plan is its truncation error T³ x‴/12 ≈ Δ³x/12, with Δ³x the third difference of
  x itself around step k. Refused where |r_k| > FD_SAFETY · max|Δ³x|/12 + round-off: a
  derivative column that is not the derivative (wrong scale, a spike, a step) or an x that
  jumps (a step δ in x gives r = δ against a tolerance of δ/3). The committed and
  generated plans sit at ratio 1.00 of the truncation term. (φ̇, φ̈) is checked the same
  way plus T/2 · |Δφ̈_k|: φ̈ may step where two planned segments join (waypoints) and is not
  read by the controller. ``tau_ff`` steps by design (Coulomb friction changes sign with
  θ̇) and is bounded by the current limit instead.
"""

from __future__ import annotations

import io
import json
import lzma
import math
import os
import stat
import struct
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..config import MAX_RATE_HZ, MODEL_BOUNDS, Limits
from ..errors import PlanError
from ..fileio import atomic_path, read_npy_header
from ..model import PLANAR_FIELDS

SCHEMA = "ballbot-plan/1"
COLUMNS = ("phi", "dphi", "ddphi", "theta", "dtheta", "pos", "vel", "tau_ff")
KEYS = ("t", *COLUMNS, "meta")
TIME_TOL_S = 1e-9  # allowed deviation of t from i / rate_hz
CONSISTENCY_TOL_M = 1e-9  # pos vs r (θ + φ), vel vs r (θ̇ + φ̇)
LIMIT_TOL = 1e-9  # relative slack on the limit checks (round-off only)
MAX_PLAN_DURATION_S = 300.0  # longest plan: N ≤ 300 s · rate_hz + 1 rows
MAX_PLAN_FILE_BYTES = 512 * 1024**2  # on disk (a 300 s plan at 500 Hz is ~10 MB)
MAX_META_BYTES = 1024**2  # the JSON (a waypoint plan's is ~5 KB)
MAX_META_DEPTH = 16  # nesting of the JSON (plans have 6)
MAX_ZIP_ENTRIES = 64  # the zip directory is read only if it is this small
STATIC_TILT_DEG = 0.05  # first/last row: |φ|
STATIC_TILT_RATE_DPS = 0.5  # first/last row: |φ̇|
STATIC_SPEED_MPS = 0.005  # first/last row: |vel| (a nelder-mead plan ends at ~0.5 mm/s)
FD_SAFETY = 2.0  # tolerance on the trapezoid residual, in units of its truncation error
FD_ROUNDOFF = 1e-12  # relative to max(1, max|x|)
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed timestamp: same plan → same bytes
_NPY_MAGIC = b"\x93NUMPY"
_READ_ERRORS = (
    OSError,
    EOFError,
    zipfile.BadZipFile,
    zlib.error,
    lzma.LZMAError,
    struct.error,
    ValueError,
    RuntimeError,  # zipfile: "File is encrypted" and friends
    NotImplementedError,  # zipfile: unsupported compression method
)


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
    source: str = ""  # the file it was loaded from ("" for a plan made in memory)

    def __post_init__(self) -> None:
        for name in ("t", *COLUMNS):
            arr = np.array(getattr(self, name), dtype=np.float64, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def rate_hz(self) -> float:
        """Sample rate of the table [Hz] (meta ``rate_hz``)."""
        return float(self.meta["rate_hz"])

    @property
    def t_f_s(self) -> float:
        """Planned duration t_f [s] (meta ``t_f``)."""
        return float(self.meta["t_f"])

    @property
    def n_rows(self) -> int:
        """Number of rows (samples) of the table."""
        return int(self.t.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """``t`` and every column by name (the read-only arrays themselves)."""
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


# --- meta schema -----------------------------------------------------------------------
# One schema for every meta field: a checker per node, applied before the arrays are read.
# show/plot/run read only what it admits, so a wrong-typed field can never crash them.

_Check = Callable[[Any, str, str], Any]


def _fail(src: str, path: str, problem: str) -> PlanError:
    return PlanError(f"{src}: meta.{path}: {problem}")


def _show(value: Any) -> str:
    text = json.dumps(value)[:40] if _jsonable(value) else type(value).__name__
    return text


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True


def _num(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False) -> _Check:
    def check(v: Any, src: str, path: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _fail(src, path, f"expected a number, got {_show(v)}")
        try:
            x = float(v)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
            low = f"{'(' if lo_open else '['}{lo:g}"
            raise _fail(src, path, f"expected a finite number in {low}, {hi:g}], got {_show(v)}")
        return x

    return check


def _int(lo: int = 0, hi: int = 10**12) -> _Check:
    def check(v: Any, src: str, path: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise _fail(src, path, f"expected an integer in [{lo}, {hi}], got {_show(v)}")
        return v

    return check


def _str(max_len: int = 256, *, equals: str | None = None) -> _Check:
    def check(v: Any, src: str, path: str) -> str:
        if not isinstance(v, str) or len(v) > max_len or not v.isprintable():
            raise _fail(src, path, f"expected a printable string ≤ {max_len} chars")
        if equals is not None and v != equals:
            raise _fail(src, path, f"expected {equals!r}, got {_show(v)}")
        return v

    return check


def _vec2(item: _Check) -> _Check:
    def check(v: Any, src: str, path: str) -> list[float]:
        if not isinstance(v, list) or len(v) != 2:
            raise _fail(src, path, "expected a list of 2 numbers")
        return [item(x, src, f"{path}[{i}]") for i, x in enumerate(v)]

    return check


def _list(item: _Check, max_len: int = 1000) -> _Check:
    def check(v: Any, src: str, path: str) -> list[Any]:
        if not isinstance(v, list) or len(v) > max_len:
            raise _fail(src, path, f"expected a list of ≤ {max_len} items")
        return [item(x, src, f"{path}[{i}]") for i, x in enumerate(v)]

    return check


def _obj(required: dict[str, _Check], optional: dict[str, _Check] | None = None) -> _Check:
    optional = optional or {}

    def check(v: Any, src: str, path: str) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise _fail(src, path, "expected an object")
        for key in required:
            if key not in v:
                raise _fail(src, f"{path}.{key}".lstrip("."), "missing")
        for key in v:
            if key not in required and key not in optional:
                raise _fail(src, f"{path}.{key}".lstrip("."), "unknown field")
        return {
            k: {**required, **optional}[k](x, src, f"{path}.{k}".lstrip(".")) for k, x in v.items()
        }

    return check


def _free(v: Any, src: str, path: str) -> Any:
    """Method-specific data (planner.parameters): any JSON, never read by the tools."""
    return v


_POS_M = _num(-1e4, 1e4)
_VEL_MPS = _num(-100.0, 100.0)
_STATE = _obj({"pos_m": _vec2(_POS_M), "vel_mps": _vec2(_VEL_MPS)})
_VIA = _obj(
    {"pos_m": _vec2(_POS_M), "vel_mps": _vec2(_VEL_MPS), "t_s": _num(0.0, MAX_PLAN_DURATION_S)}
)
_NONNEG = _num(0.0)


def _bounded(bounds: dict[str, float]) -> _Check:
    lo_open = "gt" in bounds
    return _num(
        bounds.get("gt", bounds.get("ge", -math.inf)), bounds.get("le", math.inf), lo_open=lo_open
    )


META_SCHEMA: _Check = _obj(
    {
        "schema": _str(equals=SCHEMA),
        "rate_hz": _num(0.0, MAX_RATE_HZ, lo_open=True),
        "t_f": _num(0.0, MAX_PLAN_DURATION_S, lo_open=True),
        # Table I is required (a plan depends on it); the yaw inertia may be present
        "model": _obj(
            {name: _bounded(MODEL_BOUNDS[name]) for name in PLANAR_FIELDS},
            {name: _bounded(b) for name, b in MODEL_BOUNDS.items() if name not in PLANAR_FIELDS},
        ),
        "planner": _obj(
            {
                "method": _str(64),
                "parameters": _free,
                "objective": _num(),
                "iterations": _int(),
                "residuals": _obj(
                    {"max_pos_m": _NONNEG, "max_vel_mps": _NONNEG},
                    {
                        "pos_m": _vec2(_num()),
                        "vel_mps": _vec2(_num()),
                        "vias": _list(
                            _obj(
                                {
                                    "pos_m": _vec2(_num()),
                                    "vel_mps": _vec2(_num()),
                                    "t_s": _num(0.0, MAX_PLAN_DURATION_S),
                                }
                            )
                        ),
                    },
                ),
            },
            {"evaluations": _int(), "newton_iterations": _int()},
        ),
        "start": _STATE,
        "goal": _STATE,
    },
    {
        "limits": _obj(
            {},
            {
                f.name: _bounded({k: v for k, v in f.metadata.items() if k in ("gt", "ge", "le")})
                for f in fields(Limits)
            },
        ),
        "peaks": _obj({"tilt_deg": _NONNEG, "current_a": _vec2(_NONNEG), "speed_mps": _NONNEG}),
        "vias": _list(_VIA),
        "source_config": _str(),
    },
)


def _depth(v: Any, limit: int) -> int:
    """Nesting depth of a JSON value, giving up beyond ``limit``."""
    if limit < 0 or not isinstance(v, (dict, list)):
        return 0
    children = v.values() if isinstance(v, dict) else v
    return 1 + max((_depth(c, limit - 1) for c in children), default=0)


def _decode_meta(text: str, src: str) -> dict[str, Any]:
    def no_constants(name: str) -> None:
        raise ValueError(f"{name} is not a finite number")

    try:
        meta = json.loads(text, parse_constant=no_constants)
    except json.JSONDecodeError as exc:
        raise PlanError(f"{src}: field 'meta': not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise PlanError(
            f"{src}: field 'meta': nested deeper than {MAX_META_DEPTH} levels"
        ) from None
    except ValueError as exc:  # NaN/Infinity, or an integer of thousands of digits
        raise PlanError(f"{src}: field 'meta': {_short(exc)}") from None
    if not isinstance(meta, dict):
        raise PlanError(f"{src}: field 'meta': expected a JSON object")
    if _depth(meta, MAX_META_DEPTH) > MAX_META_DEPTH:
        raise PlanError(f"{src}: field 'meta': nested deeper than {MAX_META_DEPTH} levels")
    return meta


def check_meta(meta: Any, src: str) -> dict[str, Any]:
    """``meta`` against :data:`META_SCHEMA`; returns it with every number as float/int."""
    if not isinstance(meta, dict):
        raise PlanError(f"{src}: field 'meta': expected a JSON object")
    if _depth(meta, MAX_META_DEPTH) > MAX_META_DEPTH:
        raise PlanError(f"{src}: field 'meta': nested deeper than {MAX_META_DEPTH} levels")
    checked = META_SCHEMA(meta, src, "")
    t_f, rate = checked["t_f"], checked["rate_hz"]
    for i, via in enumerate(checked.get("vias", [])):
        if via["t_s"] > t_f:
            raise _fail(src, f"vias[{i}].t_s", f"{via['t_s']:g} s is after t_f = {t_f:g} s")
    rows = t_f * rate + 1.0
    if abs(rows - round(rows)) > TIME_TOL_S * rate:
        raise _fail(
            src, "t_f", f"{t_f:g} s is not a whole number of cycles at meta.rate_hz = {rate:g} Hz"
        )
    return checked


def expected_rows(meta: dict[str, Any]) -> int:
    """N = t_f · rate_hz + 1 of a plan whose meta passed :func:`check_meta`."""
    return round(meta["t_f"] * meta["rate_hz"]) + 1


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
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO must not block the open
    except FileNotFoundError:
        raise PlanError(f"{src}: file not found") from None
    except OSError as exc:
        raise PlanError(f"{src}: cannot read ({exc.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise PlanError(f"{src}: not a regular file")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > MAX_PLAN_FILE_BYTES:
            raise PlanError(f"{src}: larger than {MAX_PLAN_FILE_BYTES} bytes")
        try:
            _check_zip_directory(f, st.st_size, src)
            with zipfile.ZipFile(f) as zf:
                meta, arrays = _read_members(zf, src)
        except PlanError:
            raise
        except _READ_ERRORS as exc:  # damaged zip structure or compressed data
            raise PlanError(f"{src}: not a readable .npz plan file ({_short(exc)})") from None
    plan = Plan(meta=meta, source=str(path), **arrays)
    validate_plan(plan, src, rate_hz=rate_hz, limits=limits)
    return plan


def _check_zip_directory(f: Any, size: int, src: str) -> None:
    """The end-of-central-directory record: a small classic zip, or refused before parsing."""
    tail_len = min(size, 22 + 65535)
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        if tail_len == size and tail.startswith(_NPY_MAGIC):
            raise PlanError(f"{src}: not a .npz plan file (a single .npy array)")
        raise PlanError(f"{src}: not a readable .npz plan file (no zip directory)")
    _sig, _disk, _cd_disk, _n_here, n_total, cd_size, _cd_off, _clen = struct.unpack(
        "<4s4H2LH", tail[at : at + 22]
    )
    if (
        n_total > MAX_ZIP_ENTRIES
        or cd_size > 1024 * MAX_ZIP_ENTRIES
        or b"PK\x06\x07" in tail[:at][-20:]
    ):
        raise PlanError(f"{src}: not a plan file (zip directory of {n_total} entries)")
    f.seek(0)


def _read_members(zf: zipfile.ZipFile, src: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    infos = zf.infolist()
    names = [i.filename for i in infos]
    if len(set(names)) != len(names):
        raise PlanError(f"{src}: duplicate entries in the zip")
    fields_in = {n.removesuffix(".npy") for n in names}
    missing = [k for k in KEYS if k not in fields_in]
    if missing:
        raise PlanError(f"{src}: missing field '{missing[0]}'")
    unknown = sorted(
        n for n in names if n.removesuffix(".npy") not in KEYS or not n.endswith(".npy")
    )
    if unknown:
        raise PlanError(f"{src}: unknown field '{unknown[0]}' (expected {', '.join(KEYS)})")
    by_name = {i.filename.removesuffix(".npy"): i for i in infos}
    for info in infos:
        if info.flag_bits & 0x1:
            raise PlanError(f"{src}: field '{info.filename}': encrypted")
    meta_info = by_name["meta"]
    if meta_info.file_size > MAX_META_BYTES + 4096:
        raise PlanError(f"{src}: field 'meta': larger than {MAX_META_BYTES} bytes")
    meta_arr = _read_npy(zf, meta_info, src, "meta", None)
    meta = check_meta(_decode_meta(str(meta_arr[()]), src), src)
    n = expected_rows(meta)
    arrays = {}
    for name in ("t", *COLUMNS):
        shape = (n,) if name == "t" else (n, 2)
        arrays[name] = _read_npy(zf, by_name[name], src, name, shape)
    return meta, arrays


def _read_npy(
    zf: zipfile.ZipFile, info: zipfile.ZipInfo, src: str, name: str, shape: tuple[int, ...] | None
) -> np.ndarray:
    """One member: header checked (shape, dtype, exact size) before the data is read."""
    where = f"{src}: field '{name}'"
    with zf.open(info) as fp:
        try:
            got_shape, fortran, dtype = read_npy_header(fp)
        except ValueError as exc:
            raise PlanError(f"{where}: {exc}") from None
        header_end = fp.tell()
        if shape is None:  # meta: a 0-d unicode string
            if got_shape != () or dtype.kind != "U" or dtype.hasobject:
                raise PlanError(f"{where}: expected a 0-d string array holding JSON")
        else:
            if dtype != np.dtype(np.float64):
                raise PlanError(f"{where}: expected float64, got {dtype}")
            if got_shape != shape:
                raise PlanError(
                    f"{where}: expected shape {shape} (meta.t_f · meta.rate_hz + 1 rows), got {got_shape}"
                )
        nbytes = dtype.itemsize * math.prod(got_shape)
        if info.file_size != header_end + nbytes:
            raise PlanError(f"{where}: {info.file_size - header_end} data bytes, expected {nbytes}")
        data = fp.read(nbytes)
    if len(data) != nbytes:
        raise PlanError(f"{where}: truncated")
    arr = np.frombuffer(data, dtype=dtype)
    arr = arr.reshape(got_shape, order="F" if fortran else "C")
    return np.array(arr)  # own, writable memory (Plan copies and freezes it)


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:120] if text else type(exc).__name__


def validate_plan(
    plan: Plan, src: str, *, rate_hz: float | None = None, limits: Limits | None = None
) -> None:
    """Every check of the docs/DESIGN.md §6.1 contract (also run before writing)."""
    meta = check_meta(plan.meta, src)
    plan_rate = meta["rate_hz"]
    t_f = meta["t_f"]
    r_m = meta["model"]["r_ball_m"]
    n = expected_rows(meta)
    t = plan.t
    if t.ndim != 1 or t.shape[0] < 2:
        raise PlanError(f"{src}: field 't': expected shape (N,) with N ≥ 2, got {t.shape}")
    if t.shape[0] != n:
        raise PlanError(
            f"{src}: field 't': {t.shape[0]} rows, expected meta.t_f · meta.rate_hz + 1 = {n}"
        )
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
    # Model consistency: floor position x = r (θ + φ) (docs/DESIGN.md §1.1), relative to the start.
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
    _check_static_ends(plan, src)
    _check_derivatives(plan, 1.0 / plan_rate, src)
    if limits is not None:
        check_limits(plan, limits, src)


def _check_static_ends(plan: Plan, src: str) -> None:
    """The robot stands still where the plan starts and where it ends."""
    for row, word in ((0, "start"), (plan.n_rows - 1, "end")):
        for name, arr, tol, unit, scale in (
            ("phi", plan.phi, STATIC_TILT_DEG, "°", math.degrees(1.0)),
            ("dphi", plan.dphi, STATIC_TILT_RATE_DPS, "°/s", math.degrees(1.0)),
            ("vel", plan.vel, STATIC_SPEED_MPS, "m/s", 1.0),
        ):
            value = float(np.hypot(arr[row, 0], arr[row, 1])) * scale
            if value > tol:
                raise PlanError(
                    f"{src}: field '{name}': the {word} is not static "
                    f"(row {row}: {value:.3g} {unit} > {tol:g} {unit})"
                )


def _check_derivatives(plan: Plan, period_s: float, src: str) -> None:
    """Each derivative column is the derivative of its signal (module docstring)."""
    T = period_s
    for x_name, d_name in (("phi", "dphi"), ("theta", "dtheta"), ("pos", "vel"), ("dphi", "ddphi")):
        x, dx = getattr(plan, x_name), getattr(plan, d_name)
        resid = np.abs(np.diff(x, axis=0) - 0.5 * T * (dx[1:] + dx[:-1]))
        tol = FD_SAFETY / 12.0 * _local_third_difference(x) + FD_ROUNDOFF * max(
            1.0, float(np.abs(x).max())
        )
        if d_name == "ddphi":
            tol = tol + 0.5 * T * np.abs(np.diff(dx, axis=0))
        bad = resid > tol
        if np.any(bad):
            k, axis = np.unravel_index(int(np.argmax(bad)), bad.shape)
            raise PlanError(
                f"{src}: field '{d_name}': not the derivative of '{x_name}' at row {k + 1} "
                f"({'xy'[axis]}: trapezoid residual {resid[k, axis]:.3g} > {tol[k, axis]:.3g} "
                f"at {1.0 / T:g} Hz), or '{x_name}' jumps there"
            )


def _local_third_difference(x: np.ndarray) -> np.ndarray:
    """max |Δ³x| over the third differences that involve step k (k, k+1), per step."""
    n = x.shape[0]
    d3 = np.abs(np.diff(x, 3, axis=0)) if n >= 4 else np.zeros((0, x.shape[1]))
    padded = np.zeros((n + 1, x.shape[1]))  # index k + 2 ↔ third difference i = k
    padded[2 : 2 + d3.shape[0]] = d3
    # step k touches x_k, x_{k+1}: the third differences i = k-2, k-1, k
    out = np.maximum(np.maximum(padded[0 : n - 1], padded[1:n]), padded[2 : n + 1])
    return out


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
