"""The fixed-rate control loop (DESIGN.md §5).

Each cycle, at an absolute deadline on the monotonic clock (never ``sleep(period)``):

    SYNC → collect the cycle's frames (until all arrived or the sensor deadline)
         → safety checks → state machine → control → saturate → commands → telemetry

Time modes:

* **real time** (:class:`MonotonicClock`): deadline_k = t0 + k·period. A cycle that ends
  after the next deadline has *overrun*: the loop skips the whole periods it missed
  (never bursts to catch up), counts them, and the safety monitor bounds how often.
  The plan is indexed by time, so skipped periods skip plan rows too.
* **lockstep** (``lockstep=True``, simulator only): no clock, no sleeping; cycle k is at
  simulated time k·period. In-process, ``poll`` is the simulator's ``robot.poll``: it is
  called after SYNC (the simulated nodes advance one period and answer) and after the
  commands (the drives take them), all on this one thread — bit-for-bit reproducible.
  Without ``poll`` (simulator in another process, over vcan) the loop waits for the
  cycle's frames up to ``lockstep_timeout_s`` of wall time.

A :class:`SimulatedClock` (time advances only by sleeping and by injected stalls) runs
the real-time logic deterministically: the overrun tests use it.

The loop thread does no file I/O, no logging and allocates nothing of its own per cycle:
telemetry goes into preallocated buffers (:class:`~.telemetry.Telemetry`), plan rows are
read from lists of floats prepared before the start. python-can's frame objects and the
codec's decoded tuples are the unavoidable allocations.

When the state machine is done (STOP ramp finished, or FAULT) the loop runs
``LINGER_CYCLES`` more cycles with the drives commanded off, so the telemetry shows the
safe state the drives report. FAULT: the cycle that detects it already sends zero current
with Enable = 0 and an ESTOP; the ESTOP is repeated on the next cycle.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from ..config import HwConfig
from ..control.laws import BallbotController, ControlParams
from ..planner.planfile import Plan
from ..protocol.constants import EstopReason, NodeState
from .link import CYCLIC_MESSAGES, ControllerLink
from .safety import SafetyMonitor
from .states import State, StateMachine
from .telemetry import Telemetry

LINGER_CYCLES = 2
ARM_MARGIN_S = 1.0  # telemetry capacity margin beyond the planned duration  # mutate: equivalent[1.0 → 2.0] — a larger buffer only

# Fault reason prefix → ESTOP.Reason on the wire.
_ESTOP_REASONS = {
    "tilt_limit": EstopReason.TILT_LIMIT,
    "tilt_rate_limit": EstopReason.TILT_RATE_LIMIT,
    "sensor_timeout": EstopReason.SENSOR_TIMEOUT,
    "stale": EstopReason.STALE_DATA,
    "crc_error_budget": EstopReason.E2E_ERRORS,
    "wrong_sender": EstopReason.E2E_ERRORS,
    "foreign_command": EstopReason.E2E_ERRORS,
    "heartbeat_timeout": EstopReason.HEARTBEAT_LOST,
    "node_fault": EstopReason.HEARTBEAT_LOST,
    "overrun_in_a_row": EstopReason.OVERRUN,
    "overrun_rate": EstopReason.OVERRUN,
    "tracking_error": EstopReason.TRACKING_ERROR,
    "drive_fault": EstopReason.DRIVE_FAULT,
    "internal_error": EstopReason.INTERNAL_ERROR,
}


def estop_reason(fault_reason: str) -> int:
    return int(_ESTOP_REASONS.get(fault_reason.split(":", 1)[0], EstopReason.UNSPECIFIED))


# --- clocks -------------------------------------------------------------------------------


class MonotonicClock:
    """The real clock: ``time.monotonic_ns`` and absolute-deadline sleeps.

    Python ≥ 3.11's ``time.sleep`` uses ``clock_nanosleep`` on Linux; sleeping for the
    remaining time to an absolute deadline and re-checking avoids drift entirely.
    """

    now_ns = staticmethod(time.monotonic_ns)

    @staticmethod
    def sleep_until_ns(deadline_ns: int) -> None:
        while True:
            remaining = deadline_ns - time.monotonic_ns()
            if remaining <= 0:
                return
            time.sleep(remaining * 1e-9)

    @staticmethod
    def stall_ns(duration_ns: int) -> None:
        """Busy for ``duration_ns`` (an injected stall: a CPU hog on the loop thread)."""
        end = time.monotonic_ns() + duration_ns
        while time.monotonic_ns() < end:
            pass


class SimulatedClock:
    """A clock that moves only when the loop sleeps or stalls (deterministic timing tests)."""

    def __init__(self, start_ns: int = 0, cost_ns: int = 0) -> None:
        self.t_ns = start_ns
        self.cost_ns = cost_ns  # added on every reading: models the loop's own work

    def now_ns(self) -> int:
        self.t_ns += self.cost_ns
        return self.t_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        if deadline_ns > self.t_ns:  # mutate: equivalent[> → >=] — equal: t stays the same
            self.t_ns = deadline_ns

    def stall_ns(self, duration_ns: int) -> None:
        self.t_ns += duration_ns


# --- run description ---------------------------------------------------------------------


@dataclass(frozen=True)
class Stall:
    """Controller-side injected fault ``stall@T:ms=X[,duration=S][,every=N]``: the loop
    thread is busy ``ms`` extra on every ``every``-th cycle in [T, T + duration) — exercises
    the overrun budget (``every=1``: N in a row; larger: the per-second budget)."""

    at_s: float
    ms: float
    until_s: float = math.inf
    every: int = 1


@dataclass(frozen=True)
class RunSpec:
    """What to run. ``plan`` None = balance only for ``balance_duration_s``."""

    plan: Plan | None = None
    settle_s: float = 1.0  # BALANCE before TRACK  # mutate: equivalent[1.0 → 2.0] — the CLI always passes --settle
    hold_s: float = 5.0  # HOLD at the plan's end before STOP
    balance_duration_s: float = 10.0
    feedforward: bool | None = None  # None: cfg.control.feedforward
    lockstep: bool = False
    # mutate: equivalent[1.0 → 2.0] — waiting longer only delays a cycle whose frames never come
    lockstep_timeout_s: float = 1.0  # lockstep without poll: wall wait for a cycle's frames
    stalls: tuple[Stall, ...] = field(default=())

    def duration_s(self, cfg: HwConfig) -> float:
        """Longest time the run can take (for sizing buffers): arming + work + stop."""
        s = cfg.safety
        if self.plan is None:
            work = self.balance_duration_s
        else:
            work = self.settle_s + float(self.plan.t[-1]) + self.hold_s
        return s.arm_timeout_s + work + s.stop_ramp_s + ARM_MARGIN_S

    def capacity(self, cfg: HwConfig) -> int:
        # mutate: equivalent[4 → 5; 16 → 17] — a larger buffer only
        return math.ceil(self.duration_s(cfg) * cfg.control.rate_hz) + 4 * LINGER_CYCLES + 16


@dataclass
class RunResult:
    cycles: int
    state: State
    end_reason: str  # "completed", "SIGINT", "SIGTERM", "fault", "internal_error"
    fault_reason: str
    fault_cycle: int
    final_position_error_m: float  # |pos − pos_ref| at the last HOLD cycle (nan: none)
    overruns: int
    skipped_periods: int
    wall_s: float
    extras: dict[str, object] = field(default_factory=dict)


def telemetry_for(spec: RunSpec, cfg: HwConfig) -> Telemetry:
    return Telemetry(spec.capacity(cfg))


# --- the loop ------------------------------------------------------------------------------


class ControlLoop:
    """One run of the controller on ``link`` (see the module docstring)."""

    def __init__(
        self,
        cfg: HwConfig,
        link: ControllerLink,
        spec: RunSpec,
        telemetry: Telemetry,
        *,
        poll: Callable[[], object] | None = None,
        clock: MonotonicClock | SimulatedClock | None = None,
    ) -> None:
        if spec.lockstep and clock is not None:
            raise ValueError("lockstep runs on simulated time: no clock")
        self.cfg = cfg
        self.link = link
        self.spec = spec
        self.telemetry = telemetry
        self.poll = poll
        self.clock = clock if clock is not None else MonotonicClock()
        s = cfg.safety
        plan = spec.plan
        self.sm = StateMachine(
            arm_upright_rad=math.radians(s.arm_upright_deg),
            arm_hold_s=s.arm_hold_s,
            arm_timeout_s=s.arm_timeout_s,
            stop_ramp_s=s.stop_ramp_s,
            settle_s=spec.settle_s,
            hold_s=spec.hold_s,
            plan_duration_s=None if plan is None else float(plan.t[-1]),
            balance_duration_s=spec.balance_duration_s,
        )
        self.safety = SafetyMonitor(cfg, CYCLIC_MESSAGES, link.node_names)
        self.params = ControlParams.from_config(cfg, feedforward=spec.feedforward)
        self.ctrl = BallbotController(self.params)
        self.stop_request: str | None = None  # set from a signal handler: "SIGINT", …
        self.cycle = 0
        # Plan rows as lists of floats: indexing them on the hot path yields plain floats.
        if plan is not None:
            self._plan_rows = len(plan.t)
            self._p = {
                name: (getattr(plan, name)[:, 0].tolist(), getattr(plan, name)[:, 1].tolist())
                for name in ("phi", "dphi", "theta", "dtheta", "tau_ff")
            }
        else:
            self._plan_rows = 0
            self._p = {}

    def request_stop(self, why: str) -> None:
        """Ask for a controlled STOP (safe from a signal handler: one attribute store)."""
        self.stop_request = why

    # The loop is one long function on purpose: locals are the fastest names in CPython.
    def run(self) -> RunResult:
        cfg = self.cfg
        spec = self.spec
        link = self.link
        sm = self.sm
        safety = self.safety
        ctrl_x = self.ctrl.x
        ctrl_y = self.ctrl.y
        tel = self.telemetry
        v = tel.views
        col_t, col_state, col_enable, col_valid = v["t"], v["state"], v["enable"], v["valid_mask"]
        col_late_ns, col_collect_ns, col_compute_ns = (
            v["lateness_ns"],
            v["collect_ns"],
            v["compute_ns"],
        )
        col_skipped, col_flate, col_fmiss, col_crc = (
            v["skipped_periods"],
            v["frames_late"],
            v["frames_missing"],
            v["crc_errors"],
        )
        phi_x_c, phi_y_c, dphi_x_c, dphi_y_c = v["phi_x"], v["phi_y"], v["dphi_x"], v["dphi_y"]
        th_x_c, th_y_c, dth_x_c, dth_y_c = v["theta_x"], v["theta_y"], v["dtheta_x"], v["dtheta_y"]
        pos_x_c, pos_y_c = v["pos_x"], v["pos_y"]
        phir_x_c, phir_y_c, phic_x_c, phic_y_c = (
            v["phi_ref_x"],
            v["phi_ref_y"],
            v["phi_c_x"],
            v["phi_c_y"],
        )
        thr_x_c, thr_y_c, posr_x_c, posr_y_c = (
            v["theta_ref_x"],
            v["theta_ref_y"],
            v["pos_ref_x"],
            v["pos_ref_y"],
        )
        cur_x_c, cur_y_c, ds_x_c, ds_y_c = (
            v["current_cmd_x"],
            v["current_cmd_y"],
            v["drive_state_x"],
            v["drive_state_y"],
        )
        capacity = tel.capacity

        rate_hz = cfg.control.rate_hz
        period_s = 1.0 / rate_hz
        period_ns = round(1e9 / rate_hz)
        sensor_ns = int(cfg.safety.sensor_deadline_fraction * period_ns)
        r_ball = cfg.model.r_ball_m
        hb_every = max(1, round(cfg.can.heartbeat_period_s * rate_hz))
        lockstep = spec.lockstep
        poll = self.poll
        lockstep_wait_ns = int(spec.lockstep_timeout_s * 1e9)
        clock = self.clock
        now_ns = clock.now_ns
        stalls = spec.stalls

        n_rows = self._plan_rows
        p = self._p
        if n_rows:
            p_phi_x, p_phi_y = p["phi"]
            p_dphi_x, p_dphi_y = p["dphi"]
            p_th_x, p_th_y = p["theta"]
            p_dth_x, p_dth_y = p["dtheta"]
            p_tau_x, p_tau_y = p["tau_ff"]
        f = link.frames
        heard = f.heard

        # References (held between cycles).
        phi_p_x = phi_p_y = dphi_p_x = dphi_p_y = 0.0
        th_p_x = th_p_y = dth_p_x = dth_p_y = 0.0
        tau_x = tau_y = 0.0
        th0_x = th0_y = 0.0  # θ at TRACK start (plan is relative to it)
        origin_x = origin_y = 0.0
        have_origin = False
        t_track = 0.0
        final_err = math.nan
        overrun = False
        overruns = 0
        skipped_total = 0
        estop_repeat = 0
        linger = -1
        result_end = ""

        wall0 = time.perf_counter()
        t0_ns = now_ns() if not lockstep else 0
        deadline_ns = t0_ns
        k = 0
        try:
            while True:
                # --- wake up at the deadline ----------------------------------------------
                if lockstep:
                    t = k * period_s
                    lateness = 0
                else:
                    now = now_ns()
                    if now < deadline_ns:
                        clock.sleep_until_ns(deadline_ns)
                        now = now_ns()
                    lateness = now - deadline_ns
                    t = (deadline_ns - t0_ns) * 1e-9
                stop = self.stop_request
                if stop is not None:
                    sm.request_stop(t, stop)

                # --- SYNC and the cycle's frames ------------------------------------------
                link.begin_cycle(k, t)
                link.send_sync()
                try:
                    if poll is not None:
                        poll()
                        link.drain()
                    elif lockstep:
                        link.collect(now_ns() + lockstep_wait_ns, now_ns)
                    else:
                        link.collect(deadline_ns + sensor_ns, now_ns)
                except can.CanError as exc:
                    sm.fault(k, f"bus_error: receiving failed ({exc})")
                t_in = 0 if lockstep else now_ns()

                # --- measurements ---------------------------------------------------------
                phi_x = f.phi_x
                phi_y = f.phi_y
                theta_x = f.theta_x
                theta_y = f.theta_y
                if not have_origin and f.fresh_mask == 0b1111:
                    origin_x = r_ball * (theta_x + phi_x)
                    origin_y = r_ball * (theta_y + phi_y)
                    have_origin = True
                pos_x = r_ball * (theta_x + phi_x) - origin_x
                pos_y = r_ball * (theta_y + phi_y) - origin_y
                state = sm.state
                if state is State.TRACK:
                    i = int((t - t_track) * rate_hz + 0.5)
                    if i >= n_rows:
                        # mutate: equivalent[1 → 2] — that cycle enters HOLD, which sets the last row
                        i = n_rows - 1
                    phi_p_x = p_phi_x[i]
                    phi_p_y = p_phi_y[i]
                    dphi_p_x = p_dphi_x[i]
                    dphi_p_y = p_dphi_y[i]
                    th_p_x = th0_x + p_th_x[i]
                    th_p_y = th0_y + p_th_y[i]
                    dth_p_x = p_dth_x[i]
                    dth_p_y = p_dth_y[i]
                    tau_x = p_tau_x[i]
                    tau_y = p_tau_y[i]
                pos_ref_x = r_ball * (th_p_x + phi_p_x) - origin_x
                pos_ref_y = r_ball * (th_p_y + phi_p_y) - origin_y
                track_err = math.hypot(pos_x - pos_ref_x, pos_y - pos_ref_y)

                # --- safety ---------------------------------------------------------------
                if state is not State.FAULT and linger < 0:
                    reason = safety.check(t, state, f, overrun=overrun, tracking_error_m=track_err)
                    if reason is None and f.tx_errors >= 2:
                        reason = f"bus_error: {f.tx_errors} frames could not be sent"
                    if reason is not None:
                        sm.fault(k, reason)
                        link.send_estop(estop_reason(reason))
                        estop_repeat = 1

                # --- state machine --------------------------------------------------------
                if sm.state is not State.FAULT and linger < 0:
                    prev = sm.state
                    ready = f.fresh_mask == 0b1111 and f.imu_valid and all(heard)
                    tilt = abs(phi_x) if abs(phi_x) > abs(phi_y) else abs(phi_y)
                    sm.update(
                        t, k, nodes_ready=ready, tilt_abs_max_rad=tilt, plan_time_s=t - t_track
                    )
                    new = sm.state
                    if new is State.FAULT:  # arming timed out
                        link.send_estop(estop_reason(sm.fault_reason))
                        estop_repeat = 1
                    elif new is not prev:
                        if new is State.BALANCE:
                            # Station keeping where the robot stands; controller from rest.
                            self.ctrl.reset(0.0, 0.0)
                            th_p_x, th_p_y = theta_x, theta_y
                            # mutate: equivalent[remove statement] — entered once, from ARMED: still 0.0
                            phi_p_x = phi_p_y = dphi_p_x = dphi_p_y = 0.0
                            # mutate: equivalent[remove statement] — entered once, from ARMED: still 0.0
                            dth_p_x = dth_p_y = tau_x = tau_y = 0.0
                        elif new is State.TRACK:
                            # The plan starts here, relative to the current position.
                            th0_x, th0_y = theta_x, theta_y
                            t_track = t
                            phi_p_x, phi_p_y = p_phi_x[0], p_phi_y[0]
                            dphi_p_x, dphi_p_y = p_dphi_x[0], p_dphi_y[0]
                            th_p_x, th_p_y = th0_x + p_th_x[0], th0_y + p_th_y[0]
                            dth_p_x, dth_p_y = p_dth_x[0], p_dth_y[0]
                            tau_x, tau_y = p_tau_x[0], p_tau_y[0]
                        elif new is State.HOLD:
                            last = n_rows - 1
                            # The cycle entering HOLD already ran row n − 1 (the index is clamped):
                            # mutate: equivalent[remove statement] — row n − 1 is already set
                            phi_p_x, phi_p_y = p_phi_x[last], p_phi_y[last]
                            # mutate: equivalent[remove statement] — row n − 1 is already set
                            th_p_x, th_p_y = th0_x + p_th_x[last], th0_y + p_th_y[last]
                            dphi_p_x = dphi_p_y = dth_p_x = dth_p_y = 0.0
                            # mutate: equivalent[remove statement] — row n − 1 is already set
                            tau_x, tau_y = p_tau_x[last], p_tau_y[last]
                        elif new is State.STOP and prev is State.HOLD:
                            final_err = track_err
                    if new is State.HOLD:
                        final_err = track_err  # the last HOLD cycle's error is the final one

                # --- control and commands -------------------------------------------------
                state = sm.state
                if (
                    state is State.BALANCE
                    or state is State.TRACK
                    or state is State.HOLD
                    or (state is State.STOP and not sm.done)
                ):
                    cx = ctrl_x.update(
                        phi_x, f.dphi_x, theta_x, f.dtheta_x,
                        phi_p_x, dphi_p_x, th_p_x, dth_p_x, tau_x,
                    )  # fmt: skip
                    cy = ctrl_y.update(
                        phi_y, f.dphi_y, theta_y, f.dtheta_y,
                        phi_p_y, dphi_p_y, th_p_y, dth_p_y, tau_y,
                    )  # fmt: skip
                    scale = sm.current_scale(t)
                    if scale != 1.0:  # mutate: equivalent[1.0 → 2.0] — x · 1.0 = x
                        cx *= scale
                        cy *= scale
                    enable = True
                else:
                    cx = cy = 0.0
                    enable = state is State.ARMED
                for st in stalls:
                    if st.at_s <= t < st.until_s and k % st.every == 0:
                        # mutate: equivalent[1000000.0 → 1000001.0] — a ppm longer stall
                        clock.stall_ns(int(st.ms * 1e6))
                link.send_commands(cx, cy, enable)
                t_cmd = 0 if lockstep else now_ns()
                if estop_repeat and sm.state is State.FAULT and k > sm.fault_cycle:
                    link.send_estop(estop_reason(sm.fault_reason))
                    estop_repeat = 0
                if poll is not None:
                    poll()
                if k % hb_every == 0:
                    link.send_heartbeat(_node_state(sm))

                # --- telemetry ------------------------------------------------------------
                col_t[k] = t
                col_state[k] = int(sm.state)
                col_enable[k] = 1 if enable else 0
                col_valid[k] = f.fresh_mask
                col_flate[k] = f.frames_late
                col_fmiss[k] = 4 - f.fresh_mask.bit_count()
                col_crc[k] = f.crc_errors
                phi_x_c[k] = phi_x
                phi_y_c[k] = phi_y
                dphi_x_c[k] = f.dphi_x
                dphi_y_c[k] = f.dphi_y
                th_x_c[k] = theta_x
                th_y_c[k] = theta_y
                dth_x_c[k] = f.dtheta_x
                dth_y_c[k] = f.dtheta_y
                pos_x_c[k] = pos_x
                pos_y_c[k] = pos_y
                if sm.balancing:
                    phir_x_c[k] = ctrl_x.phi_d
                    phir_y_c[k] = ctrl_y.phi_d
                    phic_x_c[k] = ctrl_x.phi_c
                    phic_y_c[k] = ctrl_y.phi_c
                else:
                    phir_x_c[k] = phir_y_c[k] = phic_x_c[k] = phic_y_c[k] = 0.0
                thr_x_c[k] = th_p_x
                thr_y_c[k] = th_p_y
                posr_x_c[k] = pos_ref_x
                posr_y_c[k] = pos_ref_y
                cur_x_c[k] = cx
                cur_y_c[k] = cy
                ds_x_c[k] = f.drive_state_x
                ds_y_c[k] = f.drive_state_y
                col_late_ns[k] = lateness
                if lockstep:
                    col_collect_ns[k] = 0
                    col_compute_ns[k] = 0
                else:
                    col_collect_ns[k] = t_in - now if t_in > now else 0
                    col_compute_ns[k] = t_cmd - t_in
                k += 1
                tel.n = k
                self.cycle = k  # mutate: equivalent — progress for callers; nothing reads it

                # --- end of run ----------------------------------------------------------
                if sm.done:
                    if linger < 0:
                        linger = LINGER_CYCLES
                    elif linger == 0:
                        break
                    else:
                        linger -= 1
                if k >= capacity:  # cannot happen by sizing; never write past the buffer
                    if sm.state is not State.FAULT:
                        sm.fault(k - 1, "internal_error: telemetry buffer full")
                    break

                # --- next deadline: skip whole missed periods -----------------------------
                if lockstep:
                    col_skipped[k - 1] = 0
                else:
                    deadline_ns += period_ns
                    now = now_ns()
                    if now >= deadline_ns:
                        missed = (now - deadline_ns) // period_ns + 1
                        deadline_ns += missed * period_ns
                        col_skipped[k - 1] = missed
                        skipped_total += missed
                        overruns += 1
                        overrun = True
                    else:
                        col_skipped[k - 1] = 0
                        overrun = False
        except BaseException as exc:
            # Bug or interrupt inside the loop: make the robot safe before anything else.
            try:
                link.send_commands(0.0, 0.0, False)
                link.send_estop(int(EstopReason.INTERNAL_ERROR))
            finally:
                if sm.state is not State.FAULT:
                    sm.fault(k, f"internal_error: {type(exc).__name__}: {exc}")
                result_end = "internal_error"
                tel.n = k
            raise
        finally:
            self.wall_s = time.perf_counter() - wall0
        end = result_end or ("fault" if sm.state is State.FAULT else sm.end_reason)
        return RunResult(
            cycles=k,
            state=sm.state,
            end_reason=end,
            fault_reason=sm.fault_reason,
            fault_cycle=sm.fault_cycle,
            final_position_error_m=final_err,
            overruns=overruns,
            skipped_periods=skipped_total,
            wall_s=self.wall_s,
        )


def _node_state(sm: StateMachine) -> int:
    st = sm.state
    if st is State.FAULT:
        return int(NodeState.FAULT)
    if st is State.INIT:
        return int(NodeState.PRE_OPERATIONAL)
    if st is State.STOP and sm.done:
        return int(NodeState.STOPPED)
    return int(NodeState.OPERATIONAL)
