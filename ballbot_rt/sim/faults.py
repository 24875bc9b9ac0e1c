"""Fault injection for the simulator: the fault kinds, their arguments and their parsing.

A fault is ``KIND@T[:ARG=VALUE,…]`` on the command line (``--fault drop@2:rate=0.01``)
or ``{kind, at_s, args}`` in ``cfg.sim.faults``. ``T`` is simulated seconds since the
first SYNC (real time: wall seconds since the first SYNC). Every fault may take
``duration=S`` (active in [T, T + S); default: until the end) except ``drive_fault``,
which latches like a real drive fault.

The simulator (:mod:`.nodes`) applies them on the wire: this module only parses and
validates, and holds the byte-level helpers. Random faults draw from their own seeded
numpy ``Generator`` (one stream per fault, from ``cfg.sim.seed`` or the robot's
``seed``), so a run is reproducible and adding a fault does not change the IMU noise.

=============  =========================================================================
kind           effect (args, defaults)
=============  =========================================================================
drop           frames of ``node`` (all) — optionally only message ``msg`` — are not sent,
               each with probability ``rate`` (1.0)
latency        cyclic answers of ``node`` (all) are sent ``cycles`` SYNCs late (1), or
               ``ms`` milliseconds late (real time; lockstep rounds up to whole cycles)
corrupt        CRC byte of frames of ``node`` (all) [``msg``] flipped with prob. ``rate``
stale          ``node`` (imu) repeats its last frame before T byte for byte (repeated
               counter); with ``lag=N`` fresh data but the counter of N SYNCs ago
freeze         sensor values of ``node`` (imu) stay at their value at T (E2E still valid)
silent         ``node`` (imu, or all) sends nothing from T (no cyclic frames, no heartbeat)
drive_fault    drive ``node`` (drive_x) faults at T with ``bit`` (overcurrent|overtemp|
               encoder|undervoltage; overcurrent): disabled, DriveState FAULT, latched
nan            ``signal`` (all measurements of ``node``, imu) carries ``value``: ``max`` /
               ``min`` = the raw limit of the field (0x7FFF / 0x8000 for int16 — what an
               invalid / "NaN" reading looks like on an integer wire), or a physical
               number; written at byte level, CRC valid
spoof          every cycle a ``msg`` (both = drive_cmd: DRIVE_CMD, the x and y drives'
               group command) from ``sender`` (first id not in can.nodes) with the
               SYNC's counter, a CRC valid for that sender, ``current`` (every drive's
               field; limits.max_current_a) and ``enable`` (1)
flood          every cycle ``count`` (8) junk frames of ``dlc`` (8) bytes on ``id`` (0x000,
               above every protocol id)
push           external torque ``torque`` N·m (30) on the body about ``axis`` (x) for
               ``duration`` s (0.1)
axis_error     ODrive ``node`` (drive_x) raises ``error`` (an ``ODriveError`` name;
               DC_BUS_UNDER_VOLTAGE) and disarms (IDLE), latched — ``drives.profile: odrive``
disarm         ODrive ``node`` (drive_x) drops to IDLE without an error, latched
heartbeat_loss ODrive ``node`` (drive_x) sends no heartbeat (its answers continue)
deaf           ODrive ``node`` (drive_x) receives nothing: no answers, its watchdog expires
watchdog_off   ODrive ``node`` (drive_x) has its watchdog disabled (read back by endpoint)
emcy           CiA 402 ``node`` (drive_x) faults with EMCY ``code`` (0x2310: continuous
               over-current), latched — ``drives.profile: cia402``; ``heartbeat_loss`` too
drop_out       CiA 402 ``node`` (drive_x) leaves Operation enabled (no fault, no EMCY), latched
sdo_abort      CiA 402 ``node`` (drive_x) aborts the start-up SDO write of object ``index``
               (0x6060) with ``code`` (0x06090030: value range exceeded)
consumer_off   CiA 402 ``node`` (drive_x) keeps its heartbeat consumer 0x1016:01 off
spin           a yaw disturbance that spins the body at about ``rate`` rad/s (1) for
               ``duration``: a torque servo on the plant's yaw rate, I_yaw (rate − ψ̇) /
               SPIN_SERVO_S, at most SPIN_MAX_TORQUE_NM; released at the end (the body
               then keeps whatever yaw rate its joint friction leaves it)
=============  =========================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..config import FaultSpec, HwConfig
from ..errors import BallbotError, ConfigError, UsageError
from ..protocol import schedule as _schedule
from ..protocol.constants import DriveFault
from ..protocol.profiles.odrive import ODriveError

if TYPE_CHECKING:
    from ..protocol.codec import Codec

__all__ = [
    "FAULT_KINDS",
    "MEASUREMENTS",
    "NODE_MESSAGES",
    "SIM_NODES",
    "Fault",
    "as_faults",
    "check_fault_targets",
    "faults_from_config",
    "format_fault",
    "parse_fault",
    "resolve_faults",
]

SIM_NODES: tuple[str, ...] = tuple(_schedule.NODE_MESSAGES)
"""The nodes the simulator plays (names as in ``can.nodes``)."""

DRIVE_NODES: tuple[str, ...] = ("drive_x", "drive_y")
NODE_MESSAGES = _schedule.NODE_MESSAGES  # what each node transmits (``msg=`` of drop / corrupt)
MEASUREMENTS = _schedule.MEASUREMENT_SIGNALS  # measurement signals per node (``signal=`` of nan)
#: Bits a ``drive_fault`` may set (watchdog and e-stop are the drive's own reactions).
DRIVE_FAULT_BITS: tuple[str, ...] = tuple(
    f.name.lower()  # type: ignore[union-attr]
    for f in DriveFault
    if f not in (DriveFault.WATCHDOG, DriveFault.ESTOP)
)
COMMAND_MESSAGES = _schedule.COMMAND_MESSAGES
#: Fault kinds of the ODrive boards (sim/odrive.py); the latched ones act from T on.
ODRIVE_KINDS: tuple[str, ...] = ("axis_error", "disarm", "heartbeat_loss", "deaf", "watchdog_off")
ODRIVE_LATCHED: tuple[str, ...] = ("axis_error", "disarm", "watchdog_off")
#: Fault kinds of the simulated CiA 402 drives (sim/cia402.py); latched from T on.
CIA402_KINDS: tuple[str, ...] = ("emcy", "drop_out", "sdo_abort", "consumer_off", "heartbeat_loss")
CIA402_LATCHED: tuple[str, ...] = ("emcy", "drop_out", "sdo_abort", "consumer_off")


class _ArgError(Exception):
    """A fault argument is wrong: (key, problem); turned into Usage/ConfigError."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(problem)
        self.key = key
        self.problem = problem


# --- argument parsers (accept the CLI's strings and YAML's typed values alike) -----------


#: Bounds of the fault arguments (one line naming the argument and its bound otherwise).
MAX_FAULT_TIME_S = 86400.0  # T and duration=: a day of (simulated) time
MAX_PUSH_TORQUE_NM = 10000.0  # far beyond a fall; keeps the plant's arithmetic finite
MAX_PUSH_DURATION_S = 10.0
MAX_LATENCY_MS = 1000.0
MAX_SPOOF_CURRENT_A = 1000.0  # the wire saturates at ±32.767 A anyway
MAX_SPIN_RATE_RADPS = 10.0  # far beyond the IMU's yaw-rate range (±327.67 °/s ≈ 5.7 rad/s)
SPIN_SERVO_S = 0.1  # the spin fault's yaw-rate servo time constant [s]
SPIN_MAX_TORQUE_NM = 100.0  # … and its torque bound [N·m]


def _number(v: Any) -> float:
    if isinstance(v, bool):
        raise ValueError
    if isinstance(v, str) and len(v) > 100:  # float() of a huge digit string is slow
        raise ValueError
    x = float(v)
    if not math.isfinite(x):
        raise ValueError
    return x


def _bounded(lo: float, hi: float, unit: str, *, lo_open: bool = False) -> Callable[[Any], float]:
    def parse(v: Any) -> float:
        x = _number(v)
        if not ((lo < x) if lo_open else (lo <= x)) or x > hi:
            raise ValueError
        return x

    if lo_open and lo == 0.0:
        parse.__doc__ = f"a finite number > 0 and ≤ {hi:g}{unit}"
    elif lo == -hi:
        parse.__doc__ = f"a finite number with |x| ≤ {hi:g}{unit}"
    else:
        parse.__doc__ = f"a finite number {lo:g}..{hi:g}{unit}"
    return parse


def _probability(v: Any) -> float:
    x = _number(v)
    if not 0.0 <= x <= 1.0:
        raise ValueError
    return x


def _int(v: Any) -> int:
    if isinstance(v, bool):
        raise ValueError
    if isinstance(v, int):
        return v
    if isinstance(v, float):
        if not math.isfinite(v) or v != int(v):
            raise ValueError
        return int(v)
    text = str(v).strip()
    if len(text) > 20:  # int() of a huge digit string is slow (and never in range)
        raise ValueError
    return int(text, 0)  # 0x… hex accepted (CAN ids)


def _int_range(lo: int, hi: int) -> Callable[[Any], int]:
    def parse(v: Any) -> int:
        i = _int(v)
        if not lo <= i <= hi:
            raise ValueError
        return i

    parse.__doc__ = f"an integer {lo}..{hi}"
    return parse


def _choice(*choices: str) -> Callable[[Any], str]:
    def parse(v: Any) -> str:
        s = str(v).strip().lower() if not isinstance(v, bool) else ""
        if s not in choices:
            raise ValueError
        return s

    parse.__doc__ = "one of " + "|".join(choices)
    return parse


def _text(v: Any) -> str:
    s = str(v).strip()
    if not s or isinstance(v, bool):
        raise ValueError
    return s


def _nan_value(v: Any) -> str | float:
    if isinstance(v, str) and v.strip().lower() in ("max", "min"):
        return v.strip().lower()
    return _number(v)


_number.__doc__ = "a finite number"
_probability.__doc__ = "a probability 0..1"
_text.__doc__ = "a name"
_nan_value.__doc__ = "max, min or a finite number"

_ALL = object()  # "no default: the argument is optional and absent"


@dataclass(frozen=True)
class _Kind:
    doc: str
    args: Mapping[str, tuple[Callable[[Any], Any], Any]]  # name → (parser, default)
    latched: bool = False  # no duration: stays once triggered


_NODE_ANY = _choice("all", *SIM_NODES)
_NODE_ONE = _choice(*SIM_NODES)
_DURATION = (_bounded(0.0, MAX_FAULT_TIME_S, " s", lo_open=True), math.inf)

FAULT_KINDS: dict[str, _Kind] = {
    "drop": _Kind(
        "frames of the node not sent with probability rate",
        {"rate": (_probability, 1.0), "node": (_NODE_ANY, "all"), "msg": (_text, _ALL)},
    ),
    "latency": _Kind(
        "cyclic answers sent N cycles / ms late",
        {
            "cycles": (_int_range(1, 1000), _ALL),
            "ms": (_bounded(0.0, MAX_LATENCY_MS, " ms", lo_open=True), _ALL),
            "node": (_NODE_ANY, "all"),
        },
    ),
    "corrupt": _Kind(
        "CRC byte flipped with probability rate",
        {"rate": (_probability, 1.0), "node": (_NODE_ANY, "all"), "msg": (_text, _ALL)},
    ),
    "stale": _Kind(
        "last frame repeated (lag=0) or counter N cycles old (lag=N)",
        {"node": (_NODE_ANY, "imu"), "lag": (_int_range(0, 15), 0)},
    ),
    "freeze": _Kind("sensor values held at T", {"node": (_NODE_ANY, "imu")}),
    "silent": _Kind("node sends nothing", {"node": (_NODE_ANY, "imu")}),
    "drive_fault": _Kind(
        "drive faults with a fault bit (latched)",
        {
            "node": (_choice(*DRIVE_NODES), "drive_x"),
            "bit": (_choice(*DRIVE_FAULT_BITS), "overcurrent"),
        },
        latched=True,
    ),
    "nan": _Kind(
        "measurement at the raw limit / a given value",
        {"node": (_NODE_ONE, "imu"), "signal": (_text, _ALL), "value": (_nan_value, "max")},
    ),
    "spoof": _Kind(
        "drive commands from a foreign sender",
        {
            "sender": (_int_range(0, 15), _ALL),
            "msg": (_choice("both", *(m.lower() for m in COMMAND_MESSAGES)), "both"),
            "current": (_bounded(-MAX_SPOOF_CURRENT_A, MAX_SPOOF_CURRENT_A, " A"), _ALL),
            "enable": (_int_range(0, 1), 1),
        },
    ),
    "flood": _Kind(
        "high-priority junk frames every cycle",
        {
            "id": (_int_range(0, 0x7FF), 0x000),
            "count": (_int_range(1, 1000), 8),
            "dlc": (_int_range(0, 8), 8),
        },
    ),
    "axis_error": _Kind(
        "ODrive axis error, disarmed (latched)",
        {
            "node": (_choice(*DRIVE_NODES), "drive_x"),
            "error": (
                _choice(*(e.name.lower() for e in ODriveError if e.name)),  # type: ignore[union-attr]
                "dc_bus_under_voltage",
            ),
        },
        latched=True,
    ),
    "disarm": _Kind(
        "ODrive axis to IDLE without an error (latched)",
        {"node": (_choice(*DRIVE_NODES), "drive_x")},
        latched=True,
    ),
    "heartbeat_loss": _Kind(
        "ODrive sends no heartbeat", {"node": (_choice(*DRIVE_NODES), "drive_x")}
    ),
    "deaf": _Kind(
        "ODrive receives nothing (its watchdog expires)",
        {"node": (_choice(*DRIVE_NODES), "drive_x")},
    ),
    "watchdog_off": _Kind(
        "ODrive watchdog disabled in its configuration (latched)",
        {"node": (_choice(*DRIVE_NODES), "drive_x")},
        latched=True,
    ),
    "emcy": _Kind(
        "CiA 402 drive fault with an EMCY error code (latched)",
        {"node": (_choice(*DRIVE_NODES), "drive_x"), "code": (_int_range(0x1000, 0xFFFF), 0x2310)},
        latched=True,
    ),
    "drop_out": _Kind(
        "CiA 402 drive leaves Operation enabled, no fault (latched)",
        {"node": (_choice(*DRIVE_NODES), "drive_x")},
        latched=True,
    ),
    "sdo_abort": _Kind(
        "CiA 402 drive aborts a start-up SDO write (latched)",
        {
            "node": (_choice(*DRIVE_NODES), "drive_x"),
            "index": (_int_range(0x1000, 0x6FFF), 0x6060),
            "code": (_int_range(1, 0xFFFF_FFFF), 0x0609_0030),
        },
        latched=True,
    ),
    "consumer_off": _Kind(
        "CiA 402 drive's heartbeat consumer stays off (latched)",
        {"node": (_choice(*DRIVE_NODES), "drive_x")},
        latched=True,
    ),
    "push": _Kind(
        "external torque impulse on the body",
        {
            "torque": (_bounded(-MAX_PUSH_TORQUE_NM, MAX_PUSH_TORQUE_NM, " N·m"), 30.0),
            "axis": (_choice("x", "y"), "x"),
            "duration": (_bounded(0.0, MAX_PUSH_DURATION_S, " s", lo_open=True), 0.1),
        },
    ),
    "spin": _Kind(
        "yaw disturbance spinning the body at about rate rad/s",
        {"rate": (_bounded(-MAX_SPIN_RATE_RADPS, MAX_SPIN_RATE_RADPS, " rad/s"), 1.0)},
    ),
}


@dataclass(frozen=True)
class Fault:
    """A validated fault: when, for how long, on which simulated nodes, with what."""

    kind: str
    at_s: float
    until_s: float
    nodes: frozenset[str]  # simulated nodes it acts on (empty: bus-level / physical)
    args: Mapping[str, Any] = field(default_factory=dict)
    origin: str = ""  # "--fault drop@2:rate=0.1" or "<file>: sim.faults[0]", for messages
    source: str | None = None  # the YAML file (ConfigError) or None (UsageError)
    key: str = ""

    def active(self, t_s: float) -> bool:
        """True while ``at_s ≤ t_s < until_s`` (times [s])."""
        return self.at_s <= t_s < self.until_s

    def error(self, problem: str, arg: str | None = None) -> BallbotError:
        """The right one-line error for a problem found later (e.g. an unknown signal)."""
        if self.source is not None:
            key = f"{self.key}.args.{arg}" if arg else self.key
            return ConfigError(self.source, key, problem)
        return UsageError(f"--fault {_short(self.origin)}: {problem}")


def _resolve(
    kind: str, at_s: Any, raw: Mapping[str, Any], cfg: HwConfig
) -> tuple[float, float, frozenset[str], dict[str, Any]]:
    if kind not in FAULT_KINDS:
        raise _ArgError(
            "kind",
            f"unknown fault kind {_short(kind)} (expected one of: {', '.join(FAULT_KINDS)})",
        )
    spec = FAULT_KINDS[kind]
    try:
        at = _number(at_s)
        if not 0.0 <= at <= MAX_FAULT_TIME_S:
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise _ArgError(
            "at_s", f"expected a time ≥ 0 s and ≤ {MAX_FAULT_TIME_S:g} s, got {_short(at_s)}"
        ) from None
    allowed = dict(spec.args)
    if not spec.latched and "duration" not in allowed:
        allowed["duration"] = _DURATION
    unknown = sorted(set(raw) - set(allowed))
    if unknown:
        raise _ArgError(
            unknown[0],
            f"unknown argument {_short(unknown[0])} for {kind} (expected: {', '.join(allowed)})",
        )
    args: dict[str, Any] = {}
    for name, (parse, default) in allowed.items():
        if name in raw:
            try:
                args[name] = parse(raw[name])
            except (TypeError, ValueError, OverflowError):
                raise _ArgError(
                    name, f"{kind} {name}: expected {parse.__doc__}, got {_short(raw[name])}"
                ) from None
        elif default is not _ALL:
            args[name] = default
    # kind-specific checks and config-dependent defaults
    if kind == "latency":
        if "cycles" in args and "ms" in args:
            raise _ArgError("ms", "latency takes cycles=N or ms=X, not both")
        if "ms" not in args:
            args.setdefault("cycles", 1)
    if kind == "spoof":
        if "sender" not in args:
            used = set(cfg.can.nodes.values())
            args["sender"] = next(i for i in range(15, 0, -1) if i not in used)
        args.setdefault("current", cfg.limits.max_current_a)
    if kind == "push":
        duration = args["duration"]
        nodes: frozenset[str] = frozenset()
    else:
        duration = args.pop("duration", math.inf)
        node = args.get("node")
        if node is None:
            nodes = frozenset()
        elif node == "all":
            nodes = frozenset(SIM_NODES)
        else:
            nodes = frozenset((node,))
    return at, at + duration, nodes, args


def _short(v: Any) -> str:
    """``repr`` for a one-line message: at most 80 characters."""
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + "…"


def parse_fault(text: str, cfg: HwConfig) -> Fault:
    """Parse the CLI syntax ``KIND[@T][:ARG=VALUE,…]``; :class:`UsageError` on a bad part."""
    src = text.strip()
    head, _, argtext = src.partition(":")
    kind, at_sep, at_text = head.partition("@")
    kind = kind.strip().lower()
    raw: dict[str, str] = {}
    if argtext.strip():
        for part in argtext.split(","):
            name, eq, value = part.partition("=")
            name = name.strip().lower()
            if not eq or not name or not value.strip():
                raise UsageError(
                    f"--fault {_short(src)}: expected ARG=VALUE, got {_short(part.strip())}"
                    " (syntax KIND@T[:ARG=VALUE,…])"
                )
            if name in raw:
                raise UsageError(f"--fault {_short(src)}: argument {_short(name)} given twice")
            raw[name] = value.strip()
    if not kind:
        raise UsageError(f"--fault {_short(src)}: missing fault kind (syntax KIND@T[:ARG=VALUE,…])")
    try:
        at, until, nodes, args = _resolve(kind, at_text.strip() if at_sep else 0.0, raw, cfg)
    except _ArgError as exc:
        raise UsageError(f"--fault {_short(src)}: {exc.problem}") from None
    return Fault(kind, at, until, nodes, args, origin=src)


def resolve_faults(
    specs: Sequence[FaultSpec], cfg: HwConfig, *, key: str = "sim.faults"
) -> tuple[Fault, ...]:
    """Validate YAML fault specs; :class:`ConfigError` names ``sim.faults[i]…``."""
    out = []
    for i, spec in enumerate(specs):
        k = f"{key}[{i}]"
        try:
            at, until, nodes, args = _resolve(str(spec.kind).lower(), spec.at_s, spec.args, cfg)
        except _ArgError as exc:
            where = k + (f".{exc.key}" if exc.key in ("kind", "at_s") else f".args.{exc.key}")
            raise ConfigError(cfg.source, where, exc.problem) from None
        out.append(
            Fault(
                str(spec.kind).lower(),
                at,
                until,
                nodes,
                args,
                origin=f"{k}: {spec.kind}@{spec.at_s}",
                source=cfg.source,
                key=k,
            )
        )
    return tuple(out)


def faults_from_config(cfg: HwConfig) -> tuple[Fault, ...]:
    """The faults configured in ``cfg.sim.faults``."""
    return resolve_faults(cfg.sim.faults, cfg)


def format_fault(f: Fault) -> str:
    """One line for the simulator's banner: ``drop@2s:rate=0.01,node=all (until 3s)``."""
    args = ",".join(f"{k}={_fmt(v, k)}" for k, v in f.args.items())
    until = "" if f.until_s == math.inf or f.kind == "push" else f" until {f.until_s:g} s"
    return f"{f.kind}@{f.at_s:g}s" + (f":{args}" if args else "") + until


def _fmt(v: Any, key: str) -> str:
    if key == "id" and isinstance(v, int):
        return f"0x{v:03X}"
    return f"{v:g}" if isinstance(v, float) else str(v)


def as_faults(items: Iterable[Fault | str], cfg: HwConfig) -> tuple[Fault, ...]:
    """Faults given programmatically: :class:`Fault` objects or CLI strings."""
    return tuple(f if isinstance(f, Fault) else parse_fault(f, cfg) for f in items)


def check_fault_targets(faults: Iterable[Fault], codec: Codec) -> None:
    """Check the arguments that need the DBC (message / signal names, value ranges)."""
    for f in faults:
        if "msg" in f.args and f.kind in ("drop", "corrupt"):
            names = {m for n in f.nodes for m in NODE_MESSAGES[n]}
            if f.args["msg"].upper() not in names:
                raise f.error(
                    f"msg {_short(f.args['msg'])} is not sent by node(s) {', '.join(sorted(f.nodes))}"
                    f" (expected one of: {', '.join(sorted(names))})",
                    "msg",
                )
        if f.kind != "nan":
            continue
        (node,) = f.nodes
        allowed = MEASUREMENTS[node]
        sig = f.args.get("signal")
        targets = allowed
        if sig is not None:
            targets = tuple(s for s in allowed if s.lower() == sig.lower())
            if not targets:
                raise f.error(
                    f"signal {_short(sig)} is not a measurement of {node}"
                    f" (expected one of: {', '.join(allowed)})",
                    "signal",
                )
        value = f.args["value"]
        if isinstance(value, float):
            for name in NODE_MESSAGES[node]:
                for s in codec[name].signals:
                    if s.name in targets and not s.minimum <= value <= s.maximum:
                        raise f.error(
                            f"value {value:g} is outside {s.name}'s range"
                            f" [{s.minimum:g}, {s.maximum:g}]; use value=max or min",
                            "value",
                        )


# --- byte-level helpers (not on the hot path: only while a fault is active) ---------------


def set_raw_field(data: bytes | bytearray, start_bit: int, length_bits: int, raw: int) -> bytes:
    """``data`` with the little-endian bit field [start, start+length) set to ``raw``."""
    n = len(data)
    mask = (1 << length_bits) - 1
    v = int.from_bytes(data, "little")
    v = (v & ~(mask << start_bit)) | ((raw & mask) << start_bit)
    return v.to_bytes(n, "little")


def corrupt_crc(data: bytes | bytearray, flip: int) -> bytes:
    """``data`` with the CRC byte XOR ``flip`` (1..255): always fails the CRC check."""
    if not 1 <= flip <= 255:
        raise ValueError("flip must be 1..255")
    return bytes((data[0] ^ flip,)) + bytes(data[1:])
