"""Safety monitor: every check the run does each cycle, each with a configured threshold
(``cfg.safety``) and a named FAULT reason (docs/DESIGN.md §5.5).

The monitor is pure bookkeeping: the link fills a :class:`~ballbot_rt.runtime.link.CycleFrames`
with what arrived this cycle, the loop passes it here with the cycle's timing, and
:meth:`SafetyMonitor.check` returns ``None`` or the reason string of the first check that
failed. Counters live in preallocated lists / ring buffers; nothing is allocated per cycle
unless a check fails (the reason text is built once, on the fault).

Reasons: :class:`~ballbot_rt.runtime.reasons.FaultReason` (one per check, with its ESTOP
code); the FAULT text starts with the reason's lower-case name.

Plan/model mismatch is refused before the start (:func:`check_plan_matches_model`, a
:class:`~ballbot_rt.errors.PlanError`, exit 2): a plan is only valid for the model it was
planned with.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from ..errors import PlanError
from ..protocol.constants import DriveState, NodeState, fault_names
from .reasons import Fault, FaultReason
from .states import State

if TYPE_CHECKING:
    from ..config import HwConfig
    from .link import CycleFrames

DRIVE_STATE_FAULT = int(DriveState.FAULT)  # plain ints: compared on the per-cycle path
NODE_STATE_FAULT = int(NodeState.FAULT)
# States as module constants for the per-cycle checks (an enum member lookup ≈ 0.1 µs)
_INIT, _BALANCE, _TRACK, _HOLD, _STOP = (
    State.INIT,
    State.BALANCE,
    State.TRACK,
    State.HOLD,
    State.STOP,
)
_YAW_MAX_RAD = math.pi  # a yaw is an angle in [−π, π): beyond it (or NaN) is no reading

#: Relative tolerance for "the plan was made for this model" (the planner stores the exact
#: floats it used; anything beyond rounding is another robot).
MODEL_REL_TOL = 1e-6


def check_plan_matches_model(plan_meta: dict[str, Any], cfg: HwConfig, plan_path: str) -> None:
    """Refuse a plan planned for another model (or another rate) than this robot's."""
    model = plan_meta.get("model")
    if not isinstance(model, dict):
        raise PlanError(f"{plan_path}: meta.model missing — cannot check the plan fits this robot")
    ours = cfg.model.planar_dict()  # a plan depends on Table I only (not the yaw inertia)
    for name, value in ours.items():
        theirs = model.get(name)
        if not isinstance(theirs, (int, float)) or isinstance(theirs, bool):
            raise PlanError(f"{plan_path}: meta.model.{name} missing or not a number")
        if not math.isclose(float(theirs), value, rel_tol=MODEL_REL_TOL, abs_tol=1e-12):
            raise PlanError(
                f"{plan_path}: planned for {name}={theirs:g}, this robot has {value:g} "
                f"({cfg.source}); re-plan with this hw config"
            )
    rate = plan_meta.get("rate_hz")
    if not isinstance(rate, (int, float)) or not math.isclose(
        float(rate), cfg.control.rate_hz, rel_tol=1e-9
    ):
        raise PlanError(
            f"{plan_path}: planned at rate_hz={rate}, the controller runs at "
            f"{cfg.control.rate_hz:g} Hz; re-plan with this hw config"
        )


class _Window:
    """Sum of per-cycle counts over the last ``n`` cycles (ring buffer, O(1) per cycle)."""

    __slots__ = ("_i", "_n", "_ring", "total")

    def __init__(self, n: int) -> None:
        self._n = max(1, n)
        self._ring = [0] * self._n
        self._i = 0
        self.total = 0

    def push(self, count: int) -> int:
        i = self._i
        self.total += count - self._ring[i]
        self._ring[i] = count
        self._i = i + 1 if i + 1 < self._n else 0
        return self.total


class SafetyMonitor:
    """Per-cycle safety checks. One instance per run (counters start at zero)."""

    __slots__ = (
        "_crc_window",
        "_heartbeat_timeout_s",
        "_invalid_run",
        "_max_angle_rad",
        "_max_ball_radps",
        "_max_rate_radps",
        "_max_track_m",
        "_max_yaw_rate_radps",
        "_names",
        "_node_names",
        "_overrun_in_a_row",
        "_overrun_per_second",
        "_overrun_run",
        "_overrun_window",
        "_stale_limit",
        "_stale_run",
        "_tilt_limit_rad",
        "_tilt_rate_limit_radps",
        "_timeout_cycles",
        "_was_armed",
        "_yaw_drive",
        "crc_budget",
        "crc_errors_total",
        "overruns_total",
    )

    def __init__(self, cfg: HwConfig, message_names: tuple[str, ...], node_names: tuple[str, ...]):
        s = cfg.safety
        rate_hz = cfg.control.rate_hz
        one_second = max(1, round(rate_hz))
        self._names = message_names
        self._node_names = node_names
        self._tilt_limit_rad = math.radians(s.tilt_limit_deg)
        self._tilt_rate_limit_radps = math.radians(s.tilt_rate_limit_dps)
        self._timeout_cycles = s.sensor_timeout_cycles
        self._stale_limit = s.stale_limit_cycles
        self.crc_budget = s.crc_error_budget
        self._crc_window = _Window(one_second)
        self._heartbeat_timeout_s = s.heartbeat_timeout_s
        self._overrun_in_a_row = s.overrun_in_a_row
        self._overrun_per_second = s.overrun_per_second
        self._overrun_window = _Window(one_second)
        self._max_track_m = s.max_tracking_error_m
        self._max_angle_rad = math.radians(s.sensor_max_angle_deg)
        self._max_rate_radps = math.radians(s.sensor_max_rate_dps)
        self._max_ball_radps = s.sensor_max_ball_speed_radps
        self._max_yaw_rate_radps = math.radians(s.sensor_max_yaw_rate_dps)
        self._yaw_drive = len(message_names) > 4  # the yaw drive's status is answer 4
        self._invalid_run = [0] * len(message_names)
        self._stale_run = [0] * len(message_names)
        self._overrun_run = 0
        self._was_armed = False
        self.crc_errors_total = 0
        self.overruns_total = 0

    def check(
        self,
        t: float,
        state: State,
        f: CycleFrames,
        *,
        overrun: bool,
        tracking_error_m: float,
    ) -> Fault | None:
        """Run every check for this cycle; the first failure's :class:`Fault`, else ``None``.

        Counters are updated before any reason is returned, so the bookkeeping is the same
        whichever check fires first.
        """
        # --- bookkeeping ---------------------------------------------------------------
        crc_in_window = self._crc_window.push(f.crc_errors)
        self.crc_errors_total += f.crc_errors
        over = 1 if overrun else 0
        overruns_in_window = self._overrun_window.push(over)
        self.overruns_total += over
        self._overrun_run = self._overrun_run + 1 if overrun else 0
        invalid_run = self._invalid_run
        stale_run = self._stale_run
        fresh = f.fresh
        stale = f.stale
        for i in range(len(invalid_run)):
            invalid_run[i] = 0 if fresh[i] else invalid_run[i] + 1
            stale_run[i] = stale_run[i] + 1 if (stale[i] and not fresh[i]) else 0
        # Before arming, nodes may still be booting: no timeouts yet. A STOP requested
        # before the robot was ever armed (Ctrl-C while waiting for nodes) stays unarmed,
        # so it ends as the controlled stop it is, not as a sensor timeout.
        if state is not _INIT and state is not _STOP:
            self._was_armed = True
        armed = self._was_armed and state is not _INIT

        # --- someone else on the bus ----------------------------------------------------
        if f.foreign_id >= 0:
            return Fault(
                FaultReason.FOREIGN_COMMAND,
                f"frame id 0x{f.foreign_id:03X} from sender {f.foreign_sender} "
                "on an id only this controller sends — another node is driving the motors",
            )
        if f.wrong_sender_id >= 0:
            return Fault(
                FaultReason.WRONG_SENDER,
                f"frame id 0x{f.wrong_sender_id:03X} carries sender "
                f"{f.wrong_sender} (expected the configured node)",
            )
        if f.estop_sender >= 0:
            return Fault(FaultReason.ESTOP_RECEIVED, f"emergency stop from node {f.estop_sender}")

        # --- frame integrity -----------------------------------------------------------
        if crc_in_window > self.crc_budget:
            return Fault(
                FaultReason.CRC_ERROR_BUDGET,
                f"{crc_in_window} CRC errors within 1 s (budget {self.crc_budget})",
            )
        if armed:
            for i in range(len(invalid_run)):
                if stale_run[i] >= self._stale_limit:
                    return Fault(
                        FaultReason.STALE,
                        f"{self._names[i]} repeated/old counter for "
                        f"{stale_run[i]} cycles (limit {self._stale_limit})",
                    )
                if invalid_run[i] >= self._timeout_cycles:
                    return Fault(
                        FaultReason.SENSOR_TIMEOUT,
                        f"no valid {self._names[i]} for {invalid_run[i]} "
                        f"cycles (limit {self._timeout_cycles})",
                    )

        # --- values (of frames that arrived valid this cycle) ----------------------------
        bad = self._bad_value(f)
        if bad is not None:
            return bad
        if armed and fresh[0] and not f.imu_valid:
            return Fault(FaultReason.IMU_INVALID, "IMU status reports its data not valid")

        # --- drives and nodes ----------------------------------------------------------
        if fresh[2] and (f.fault_bits_x or f.drive_state_x == DRIVE_STATE_FAULT):
            return _drive_reason("drive_x", f.fault_bits_x, f.describe_drive, 0)
        if fresh[3] and (f.fault_bits_y or f.drive_state_y == DRIVE_STATE_FAULT):
            return _drive_reason("drive_y", f.fault_bits_y, f.describe_drive, 1)
        if (
            self._yaw_drive
            and fresh[4]
            and (f.fault_bits_z or f.drive_state_z == DRIVE_STATE_FAULT)
        ):
            return _drive_reason("drive_z", f.fault_bits_z, f.describe_drive, 2)
        hb = f.heartbeat_t
        node_state = f.node_state
        for j in range(len(hb)):
            if armed and t - hb[j] > self._heartbeat_timeout_s:
                return Fault(
                    FaultReason.HEARTBEAT_TIMEOUT,
                    f"no heartbeat from {self._node_names[j]} for "
                    f"{t - hb[j]:.3f} s (limit {self._heartbeat_timeout_s:g} s)",
                )
            if node_state[j] == NODE_STATE_FAULT:
                return Fault(
                    FaultReason.NODE_FAULT, f"{self._node_names[j]} heartbeat reports state=fault"
                )

        # --- timing ----------------------------------------------------------------------
        if self._overrun_run >= self._overrun_in_a_row:
            return Fault(
                FaultReason.OVERRUN_IN_A_ROW, f"{self._overrun_run} consecutive cycles overran"
            )
        if overruns_in_window > self._overrun_per_second:
            return Fault(
                FaultReason.OVERRUN_RATE,
                f"{overruns_in_window} overruns within 1 s (limit {self._overrun_per_second})",
            )

        # --- the robot -------------------------------------------------------------------
        if state is _BALANCE or state is _TRACK or state is _HOLD or (state is _STOP):
            lim = self._tilt_limit_rad
            if abs(f.phi_x) > lim or abs(f.phi_y) > lim:
                return Fault(
                    FaultReason.TILT_LIMIT,
                    f"tilt ({math.degrees(f.phi_x):.2f}°, "
                    f"{math.degrees(f.phi_y):.2f}°) beyond ±{math.degrees(lim):g}°",
                )
            rlim = self._tilt_rate_limit_radps
            if abs(f.dphi_x) > rlim or abs(f.dphi_y) > rlim:
                return Fault(
                    FaultReason.TILT_RATE_LIMIT,
                    f"tilt rate ({math.degrees(f.dphi_x):.1f}, "
                    f"{math.degrees(f.dphi_y):.1f}) °/s beyond ±{math.degrees(rlim):g} °/s",
                )
        if (state is _TRACK or state is _HOLD) and tracking_error_m > self._max_track_m:
            return Fault(
                FaultReason.TRACKING_ERROR,
                f"{tracking_error_m:.3f} m from the plan "
                f"(limit {self._max_track_m:g} m) — plan/model mismatch or obstruction",
            )
        return None

    def _bad_value(self, f: CycleFrames) -> Fault | None:
        """NaN/inf or implausible values in this cycle's fresh frames.

        Written as ``not (|v| <= limit)``, which is also true for NaN.
        """
        fresh = f.fresh
        amax = self._max_angle_rad
        if fresh[0] and not (abs(f.phi_x) <= amax and abs(f.phi_y) <= amax):
            return _value_reason(self._names[0], f.phi_x, f.phi_y, math.degrees(amax), "°")
        if fresh[0] and not abs(f.yaw) <= _YAW_MAX_RAD:  # the wire cannot say more; NaN
            return _value_reason(self._names[0], f.yaw, f.yaw, 180.0, "° (yaw)")
        rmax = self._max_rate_radps
        if fresh[1] and not (abs(f.dphi_x) <= rmax and abs(f.dphi_y) <= rmax):
            return _value_reason(self._names[1], f.dphi_x, f.dphi_y, math.degrees(rmax), "°/s")
        ymax = self._max_yaw_rate_radps
        if fresh[1] and not abs(f.dyaw) <= ymax:
            return _value_reason(self._names[1], f.dyaw, f.dyaw, math.degrees(ymax), "°/s (yaw)")
        bmax = self._max_ball_radps
        if fresh[2] and not (abs(f.dtheta_x) <= bmax and math.isfinite(f.theta_x)):
            return _value_reason(self._names[2], f.theta_x, f.dtheta_x, bmax, "rad/s")
        if fresh[3] and not (abs(f.dtheta_y) <= bmax and math.isfinite(f.theta_y)):
            return _value_reason(self._names[3], f.theta_y, f.dtheta_y, bmax, "rad/s")
        if self._yaw_drive and fresh[4] and not abs(f.dtheta_z) <= ymax:  # body vs ball yaw
            return _value_reason(self._names[4], f.theta_z, f.dtheta_z, ymax, "rad/s")
        return None


def _value_reason(name: str, a: float, b: float, limit: float, unit: str) -> Fault:
    return Fault(
        FaultReason.SENSOR_INVALID_VALUE,
        f"{name} = ({a!r}, {b!r}) not finite or beyond ±{limit:g} {unit}",
    )


def _drive_reason(axis: str, bits: int, describe: Any = None, index: int = 0) -> Fault:
    if describe is not None:  # a drive profile names its own error (docs/DESIGN.md §9.1)
        return Fault(FaultReason.DRIVE_FAULT, describe(index))
    names = fault_names(bits)
    return Fault(FaultReason.DRIVE_FAULT, f"{axis} reports {','.join(names) or 'DriveState=fault'}")
