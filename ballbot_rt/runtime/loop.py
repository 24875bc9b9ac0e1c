"""The fixed-rate control loop (docs/DESIGN.md §5).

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

In-process real-time ``--sim`` runs on a :class:`SimTimeClock` shared with the simulator
thread: wall-clock paced, paused while the host has frozen the process or one of the two
threads (the simulated world freezes with it; the stall is reported, not a fault). A :class:`SimulatedClock` (time
advances only by sleeping and by injected stalls) runs the real-time logic
deterministically: the overrun tests use it.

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
from typing import Any

import can

from ..config import HwConfig
from ..control.heading import HeadingController
from ..control.laws import BallbotController, ControlParams
from ..planner.planfile import Plan
from ..protocol.constants import NodeState
from .clocks import MonotonicClock, ReplayClock, SimTimeView, SimulatedClock
from .link import ControllerLink, CycleFrames
from .reasons import Fault, FaultReason
from .safety import SafetyMonitor
from .states import State, StateMachine
from .telemetry import Telemetry

LINGER_CYCLES = 2
_PI = math.pi
_TWO_PI = 2.0 * math.pi
ARM_MARGIN_S = 1.0  # telemetry capacity margin beyond the planned duration  # mutate: equivalent[1.0 → 2.0] — a larger buffer only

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
        """Telemetry rows to preallocate: duration_s · rate_hz plus linger and slack."""
        return math.ceil(self.duration_s(cfg) * cfg.control.rate_hz) + 4 * LINGER_CYCLES + 16


@dataclass
class RunResult:
    """How a loop run ended: cycles, final state, fault, overruns, wall time [s]."""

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


# --- the loop ------------------------------------------------------------------------------


class _Reference:
    """The per-plane references of this cycle (φ_p, φ̇_p, θ_p, θ̇_p, τ_ff), held between
    cycles; θ_p includes the ball-angle offset taken when TRACK began."""

    __slots__ = (
        "dphi_x",
        "dphi_y",
        "dth_x",
        "dth_y",
        "phi_x",
        "phi_y",
        "tau_x",
        "tau_y",
        "th0_x",
        "th0_y",
        "th_x",
        "th_y",
    )

    def __init__(self) -> None:
        self.phi_x = self.phi_y = self.dphi_x = self.dphi_y = 0.0
        self.th_x = self.th_y = self.dth_x = self.dth_y = 0.0
        self.tau_x = self.tau_y = 0.0
        self.th0_x = self.th0_y = 0.0  # θ at TRACK start (the plan is relative to it)


class ControlLoop:
    """One run of the controller on ``link`` (see the module docstring).

    :meth:`run` is the cycle: wake → read (SYNC, frames) → reference → safety → state →
    control → write (commands) → record. Everything that happens only at a transition
    (entering BALANCE, TRACK, HOLD or FAULT, the end of the run) is in its own method.
    """

    def __init__(
        self,
        cfg: HwConfig,
        link: ControllerLink,
        spec: RunSpec,
        telemetry: Telemetry,
        *,
        poll: Callable[[], object] | None = None,
        clock: MonotonicClock | SimTimeView | SimulatedClock | ReplayClock | None = None,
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
        self.safety = SafetyMonitor(cfg, link.schedule.answers, link.node_names)
        self.params = ControlParams.from_config(cfg, feedforward=spec.feedforward)
        self.ctrl = BallbotController(self.params)
        self._ctrl_x, self._ctrl_y = self.ctrl.x, self.ctrl.y
        self._update_x, self._update_y = self.ctrl.x.update, self.ctrl.y.update
        # The yaw drive's heading PID (docs/DESIGN.md §8.8) holds the plan's heading, the
        # world frame's yaw 0 (plans carry no heading of their own yet).
        self.heading = HeadingController(cfg) if link.has_yaw_drive else None
        self.heading_ref_rad = 0.0
        self.stop_request: str | None = None  # set from a signal handler: "SIGINT", …
        self.cycle = 0
        self.wall_s = math.nan
        self._rate_hz = cfg.control.rate_hz
        self._r_ball_m = cfg.model.r_ball_m
        self._hb_every = max(1, round(cfg.can.heartbeat_period_s * cfg.control.rate_hz))
        self.ref = _Reference()
        self._origin_x = self._origin_y = 0.0  # floor position of the first valid frames
        self._have_origin = False
        # World-frame odometry (docs/DESIGN.md §8.5): Θ_w = θ + cw, cw += (R(ψ) − I) Δθ —
        # exactly 0.0 while ψ ≡ 0, so the planar run's numbers are unchanged bit for bit.
        self._cw_x = self._cw_y = 0.0
        self._th_prev_x = self._th_prev_y = 0.0  # θ of the last cycle (after the origin)
        self._yaw_prev = 0.0
        self._t_track = 0.0
        self._final_err = math.nan
        self._estop_repeat = False
        self._linger = -1  # cycles left after the state machine is done (−1: not done yet)
        # Plan rows as tuples of plain floats (one index + one unpack per TRACK cycle):
        # (φ_x, φ_y, φ̇_x, φ̇_y, θ_x, θ_y, θ̇_x, θ̇_y, τ_x, τ_y), θ relative to the plan start.
        if plan is not None:
            cols = [plan.phi, plan.dphi, plan.theta, plan.dtheta, plan.tau_ff]
            table = [c[:, j].tolist() for c in cols for j in (0, 1)]
            self._rows: list[tuple[float, ...]] = list(zip(*table, strict=True))
        else:
            self._rows = []
        self._plan_rows = len(self._rows)
        self._bind_columns(telemetry)

    def request_stop(self, why: str) -> None:
        """Ask for a controlled STOP (safe from a signal handler: one attribute store)."""
        self.stop_request = why

    # --- the cycle ------------------------------------------------------------------------

    def run(self) -> RunResult:
        """Run to the end (done, FAULT); the drives are commanded safe on any exception."""
        spec = self.spec
        link = self.link
        sm = self.sm
        lockstep = spec.lockstep
        clock = self.clock
        now_ns = clock.now_ns
        period_s = 1.0 / self._rate_hz
        period_ns = round(1e9 / self._rate_hz)
        sensor_ns = int(self.cfg.safety.sensor_deadline_fraction * period_ns)
        capacity = self.telemetry.capacity
        col_skipped = self._col_skipped
        f = link.frames
        ref = self.ref
        r_ball = self._r_ball_m
        rate_hz = self._rate_hz
        safety_check = self.safety.check
        record, step_state = self._record, self._step_state
        update_x, update_y = self._update_x, self._update_y
        poll = self.poll
        lockstep_wait_ns = int(spec.lockstep_timeout_s * 1e9)
        hb_every = self._hb_every
        rows = self._rows
        last_row = self._plan_rows - 1
        cos, sin = math.cos, math.sin
        all_mask = f.all_mask
        heading = self.heading
        col_cz = self._col_cz
        BALANCE, TRACK, HOLD, STOP, FAULT = (
            State.BALANCE, State.TRACK, State.HOLD, State.STOP, State.FAULT,
        )  # fmt: skip
        col_late, col_collect, col_compute = self._col_late, self._col_collect, self._col_compute
        col_rx = self._col_rx
        rx_seen = link.rx_total  # frames received before this cycle (replay: docs/DESIGN.md §10)
        overrun = False
        overruns = 0
        skipped_total = 0

        wall0 = time.perf_counter()
        t0_ns = now_ns() if not lockstep else 0
        deadline_ns = t0_ns
        k = 0
        try:
            while True:
                # --- wake up at the deadline (lockstep: simulated time) -------------------
                if lockstep:
                    t = k * period_s
                    now = lateness = 0
                else:
                    now = now_ns()
                    if now < deadline_ns:
                        clock.sleep_until_ns(deadline_ns)
                        now = now_ns()
                    lateness = now - deadline_ns
                    t = (deadline_ns - t0_ns) * 1e-9
                if self.stop_request is not None:
                    sm.request_stop(t, self.stop_request)

                # --- read: SYNC and the cycle's frames -------------------------------------
                link.begin_cycle(k, t)
                link.send_sync()
                try:
                    if poll is not None:  # the in-process simulator answers now
                        poll()
                        link.drain()
                    elif lockstep:
                        link.collect(now_ns() + lockstep_wait_ns, now_ns)
                    else:
                        link.collect(deadline_ns + sensor_ns, now_ns)
                except can.CanError as exc:
                    self._fault(k, Fault(FaultReason.BUS_ERROR, f"receiving failed ({exc})"))
                t_in = 0 if lockstep else now_ns()

                # --- measurements and the reference -----------------------------------------
                if not self._have_origin and f.fresh_mask == all_mask:
                    self._set_origin(f)
                # World frame (docs/DESIGN.md §8.5): R(ψ) = [[c, −s], [s, c]] turns body axes
                # into the world; Θ_w = θ + cw is the odometry's world-frame ball angle.
                yaw = f.yaw
                c_psi = cos(yaw)
                s_psi = sin(yaw)
                th_x, th_y = f.theta_x, f.theta_y
                if self._have_origin:
                    yaw_prev = self._yaw_prev
                    if yaw != 0.0 or yaw_prev != 0.0:  # Θ_w += R(ψ_mid) Δθ
                        dpsi = yaw - yaw_prev  # unwrapped across ±π
                        if dpsi >= _PI:
                            dpsi -= _TWO_PI
                        elif dpsi < -_PI:
                            dpsi += _TWO_PI
                        psi_mid = yaw_prev + 0.5 * dpsi
                        cm1 = cos(psi_mid) - 1.0
                        s_mid = sin(psi_mid)
                        dx = th_x - self._th_prev_x
                        dy = th_y - self._th_prev_y
                        self._cw_x += cm1 * dx - s_mid * dy
                        self._cw_y += s_mid * dx + cm1 * dy
                    self._th_prev_x, self._th_prev_y, self._yaw_prev = th_x, th_y, yaw
                thw_x = th_x + self._cw_x
                thw_y = th_y + self._cw_y
                origin_x, origin_y = self._origin_x, self._origin_y
                pos_x = r_ball * (thw_x + (c_psi * f.phi_x - s_psi * f.phi_y)) - origin_x
                pos_y = r_ball * (thw_y + (s_psi * f.phi_x + c_psi * f.phi_y)) - origin_y
                if sm.state is TRACK:  # the plan row of this cycle (θ relative to its start)
                    i = int((t - self._t_track) * rate_hz + 0.5)
                    (
                        ref.phi_x, ref.phi_y, ref.dphi_x, ref.dphi_y, p_th_x, p_th_y,
                        ref.dth_x, ref.dth_y, ref.tau_x, ref.tau_y,
                    ) = rows[i if i < last_row else last_row]  # fmt: skip
                    ref.th_x = ref.th0_x + p_th_x
                    ref.th_y = ref.th0_y + p_th_y
                pos_ref_x = r_ball * (ref.th_x + ref.phi_x) - origin_x
                pos_ref_y = r_ball * (ref.th_y + ref.phi_y) - origin_y
                track_err = math.hypot(pos_x - pos_ref_x, pos_y - pos_ref_y)

                # --- safety, then the state machine ----------------------------------------
                if sm.state is not FAULT and self._linger < 0:
                    fault = safety_check(
                        t, sm.state, f, overrun=overrun, tracking_error_m=track_err
                    )
                    # Sends of the previous cycle (its commands) and this SYNC: the safety
                    # check runs before this cycle's commands are sent.
                    tx_errors = f.tx_errors_last + f.tx_errors
                    if fault is None and tx_errors >= 2:
                        fault = Fault(
                            FaultReason.BUS_ERROR,
                            f"{tx_errors} frames could not be sent (last cycle and this SYNC)",
                        )
                    if fault is not None:
                        self._fault(k, fault)
                if sm.state is not FAULT and self._linger < 0:
                    step_state(t, k, f, track_err)

                # --- control and write -----------------------------------------------------
                state = sm.state  # the control laws while balancing, scaled by the STOP ramp
                if (
                    state is BALANCE
                    or state is TRACK
                    or state is HOLD
                    or (state is STOP and not sm.done)
                ):
                    # The world-frame references into body axes, R(−ψ) v = (c vx + s vy,
                    # −s vx + c vy) (§8.5); the ball-angle reference so that θ_p − θ is the
                    # world error R(−ψ)(θ_ref − Θ_w) in body axes. With ψ = 0 every term is
                    # the reference itself, exactly.
                    cx = update_x(
                        f.phi_x,
                        f.dphi_x,
                        th_x,
                        f.dtheta_x,
                        c_psi * ref.phi_x + s_psi * ref.phi_y,
                        c_psi * ref.dphi_x + s_psi * ref.dphi_y,
                        (c_psi * ref.th_x + s_psi * ref.th_y)
                        + (th_x - (c_psi * thw_x + s_psi * thw_y)),
                        c_psi * ref.dth_x + s_psi * ref.dth_y,
                        c_psi * ref.tau_x + s_psi * ref.tau_y,
                    )
                    cy = update_y(
                        f.phi_y, f.dphi_y, th_y, f.dtheta_y,
                        c_psi * ref.phi_y - s_psi * ref.phi_x,
                        c_psi * ref.dphi_y - s_psi * ref.dphi_x,
                        (c_psi * ref.th_y - s_psi * ref.th_x)
                        + (th_y - (c_psi * thw_y - s_psi * thw_x)),
                        c_psi * ref.dth_y - s_psi * ref.dth_x,
                        c_psi * ref.tau_y - s_psi * ref.tau_x,
                    )  # fmt: skip
                    cz = (
                        0.0
                        if heading is None
                        else heading.update(self.heading_ref_rad, yaw, 0.0, f.dyaw)
                    )
                    scale = sm.current_scale(t)
                    if scale != 1.0:
                        cx *= scale
                        cy *= scale
                        cz *= scale
                    enable = True
                else:
                    cx = cy = cz = 0.0
                    enable = state is State.ARMED
                for st in spec.stalls:  # injected controller-side faults (tests, demos)
                    if st.at_s <= t < st.until_s and k % st.every == 0:
                        # mutate: equivalent[1000000.0 → 1000001.0] — a ppm longer stall
                        clock.stall_ns(int(st.ms * 1e6))
                link.send_commands(cx, cy, enable, cz)
                t_cmd = 0 if lockstep else now_ns()
                if self._estop_repeat and sm.state is FAULT and k > sm.fault_cycle:
                    self._repeat_estop()
                if poll is not None:  # the simulated drives take the commands
                    poll()
                if k % hb_every == 0:
                    link.send_heartbeat(_node_state(sm))

                # --- record ---------------------------------------------------------------
                record(k, t, f, cx, cy, enable, pos_x, pos_y, pos_ref_x, pos_ref_y)
                col_cz[k] = cz
                rx_now = link.rx_total  # which can.log frames this cycle saw (replay)
                col_rx[k] = rx_now - rx_seen
                rx_seen = rx_now
                if lockstep:  # simulated time: no wall-clock measurements
                    col_late[k] = col_collect[k] = col_compute[k] = 0
                else:
                    col_late[k] = lateness
                    col_collect[k] = t_in - now if t_in > now else 0
                    col_compute[k] = t_cmd - t_in
                k += 1
                self.telemetry.n = k
                self.cycle = k

                # --- end of run --------------------------------------------------------------
                if sm.done and self._linger_done():
                    break
                if k >= capacity:  # cannot happen by sizing; never write past the buffer
                    self._fault(k - 1, Fault(FaultReason.INTERNAL_ERROR, "telemetry buffer full"))
                    break

                # --- next deadline: skip whole missed periods ------------------------------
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
            self._safe_after_exception(k, exc)
            raise
        finally:
            self.wall_s = time.perf_counter() - wall0
        return RunResult(
            cycles=k,
            state=sm.state,
            end_reason="fault" if sm.state is State.FAULT else sm.end_reason,
            fault_reason=sm.fault_reason,
            fault_cycle=sm.fault_cycle,
            final_position_error_m=self._final_err,
            overruns=overruns,
            skipped_periods=skipped_total,
            wall_s=self.wall_s,
        )

    # --- phases of the cycle ----------------------------------------------------------------

    def _plan_row(self, i: int) -> None:
        """TRACK: the references of plan row ``i`` (θ relative to the TRACK start)."""
        ref = self.ref
        (
            ref.phi_x, ref.phi_y, ref.dphi_x, ref.dphi_y, th_x, th_y,
            ref.dth_x, ref.dth_y, ref.tau_x, ref.tau_y,
        ) = self._rows[i]  # fmt: skip
        ref.th_x = ref.th0_x + th_x
        ref.th_y = ref.th0_y + th_y

    def _step_state(self, t: float, k: int, f: CycleFrames, track_err: float) -> None:
        """Advance the state machine by one cycle; transitions go to :meth:`_entered`."""
        sm = self.sm
        prev = sm.state
        ready = f.fresh_mask == f.all_mask and f.imu_valid and all(f.heard)
        tilt = abs(f.phi_x) if abs(f.phi_x) > abs(f.phi_y) else abs(f.phi_y)
        sm.update(t, k, nodes_ready=ready, tilt_abs_max_rad=tilt, plan_time_s=t - self._t_track)
        new = sm.state
        if new is State.FAULT:  # arming timed out
            self._announce_fault()
        elif new is not prev:
            self._entered(new, prev, t, f, track_err)
        if new is State.HOLD:
            self._final_err = track_err  # the last HOLD cycle's error is the final one

    def _record(
        self,
        k: int,
        t: float,
        f: CycleFrames,
        cx: float,
        cy: float,
        enable: bool,
        pos_x: float,
        pos_y: float,
        pos_ref_x: float,
        pos_ref_y: float,
    ) -> None:
        """Row ``k`` of the preallocated telemetry (no allocation, no I/O)."""
        sm = self.sm
        (
            c_t, c_state, c_enable, c_valid, c_flate, c_fmiss, c_crc,
            phi_x, phi_y, dphi_x, dphi_y, th_x, th_y, dth_x, dth_y, p_x, p_y,
            phir_x, phir_y, phic_x, phic_y, thr_x, thr_y, posr_x, posr_y,
            cur_x, cur_y, ds_x, ds_y, c_yaw, c_dyaw, ds_z,
        ) = self._cols  # fmt: skip
        c_t[k] = t
        c_state[k] = int(sm.state)
        c_enable[k] = 1 if enable else 0
        c_valid[k] = f.fresh_mask
        c_flate[k] = f.frames_late
        c_fmiss[k] = f.n_answers - f.fresh_mask.bit_count()
        c_crc[k] = f.crc_errors
        phi_x[k] = f.phi_x
        phi_y[k] = f.phi_y
        dphi_x[k] = f.dphi_x
        dphi_y[k] = f.dphi_y
        th_x[k] = f.theta_x
        th_y[k] = f.theta_y
        dth_x[k] = f.dtheta_x
        dth_y[k] = f.dtheta_y
        p_x[k] = pos_x
        p_y[k] = pos_y
        if sm.balancing:
            ctrl_x, ctrl_y = self._ctrl_x, self._ctrl_y
            phir_x[k] = ctrl_x.phi_d
            phir_y[k] = ctrl_y.phi_d
            phic_x[k] = ctrl_x.phi_c
            phic_y[k] = ctrl_y.phi_c
        else:
            phir_x[k] = phir_y[k] = phic_x[k] = phic_y[k] = 0.0
        ref = self.ref
        thr_x[k] = ref.th_x
        thr_y[k] = ref.th_y
        posr_x[k] = pos_ref_x
        posr_y[k] = pos_ref_y
        cur_x[k] = cx
        cur_y[k] = cy
        ds_x[k] = f.drive_state_x
        ds_y[k] = f.drive_state_y
        c_yaw[k] = f.yaw
        c_dyaw[k] = f.dyaw
        ds_z[k] = f.drive_state_z

    # --- transitions (rare: not on the per-cycle path) ---------------------------------------

    def _set_origin(self, f: CycleFrames) -> None:
        """The floor origin: where the robot stands when all four frames first arrive
        (world frame: the IMU's yaw 0, docs/DESIGN.md §8.5); odometry starts here."""
        r_ball = self._r_ball_m
        c, s = math.cos(f.yaw), math.sin(f.yaw)
        self._origin_x = r_ball * (f.theta_x + (c * f.phi_x - s * f.phi_y))
        self._origin_y = r_ball * (f.theta_y + (s * f.phi_x + c * f.phi_y))
        self._th_prev_x, self._th_prev_y, self._yaw_prev = f.theta_x, f.theta_y, f.yaw
        self._cw_x = self._cw_y = 0.0
        self._have_origin = True

    def _entered(self, new: State, prev: State, t: float, f: CycleFrames, track_err: float) -> None:
        """The state machine entered ``new``: set the references it starts from."""
        ref = self.ref
        if new is State.BALANCE:
            # Station keeping where the robot stands; controller from rest.
            self.ctrl.reset(0.0, 0.0)
            if self.heading is not None:
                self.heading.reset(0.0)
            ref.th_x, ref.th_y = f.theta_x + self._cw_x, f.theta_y + self._cw_y  # Θ_w
            ref.phi_x = ref.phi_y = ref.dphi_x = ref.dphi_y = 0.0
            ref.dth_x = ref.dth_y = ref.tau_x = ref.tau_y = 0.0
        elif new is State.TRACK:
            # The plan starts here, relative to the current position (world frame).
            ref.th0_x, ref.th0_y = f.theta_x + self._cw_x, f.theta_y + self._cw_y
            self._t_track = t
            self._plan_row(0)
        elif new is State.HOLD:
            self._plan_row(self._plan_rows - 1)
            ref.dphi_x = ref.dphi_y = ref.dth_x = ref.dth_y = 0.0
        elif new is State.STOP:
            # The ramp scales the command: the quiet-rest law's events would not act in
            # full, and it would learn a wrong friction from them (docs/DESIGN.md §3.5).
            self.ctrl.release_quiet()
            if prev is State.HOLD:
                self._final_err = track_err

    def _fault(self, k: int, fault: Fault) -> None:
        """Enter FAULT in cycle ``k``: this cycle already commands zero current, Enable = 0
        and sends the ESTOP with the reason's code; the next cycle repeats the ESTOP."""
        if self.sm.state is State.FAULT:
            return
        self.sm.fault(k, fault)
        self._announce_fault()

    def _repeat_estop(self) -> None:
        """The cycle after the FAULT: the ESTOP once more (a lost frame must not matter)."""
        self.link.send_estop(self._estop_code())
        self._estop_repeat = False

    def _estop_code(self) -> int:
        """The ESTOP code of the FAULT's reason (only called in FAULT)."""
        fault = self.sm.fault_reason
        assert isinstance(fault, Fault)
        return int(fault.reason.estop)

    def _announce_fault(self) -> None:
        self.link.send_estop(self._estop_code())
        self._estop_repeat = True

    def _linger_done(self) -> bool:
        """After the state machine is done, ``LINGER_CYCLES`` more cycles with the drives
        off, so the telemetry shows the safe state the drives report."""
        if self._linger < 0:
            self._linger = LINGER_CYCLES
        elif self._linger == 0:
            return True
        else:
            self._linger -= 1
        return False

    def _safe_after_exception(self, k: int, exc: BaseException) -> None:
        """A bug or an interrupt inside the loop: make the robot safe before anything else."""
        try:
            self.link.send_commands(0.0, 0.0, False)
            self.link.send_estop(int(FaultReason.INTERNAL_ERROR.estop))
        finally:
            if self.sm.state is not State.FAULT:
                self.sm.fault(k, Fault(FaultReason.INTERNAL_ERROR, f"{type(exc).__name__}: {exc}"))
            self.telemetry.n = k

    def _bind_columns(self, tel: Telemetry) -> None:
        """The telemetry columns :meth:`_record` fills, in its order (one tuple unpack)."""
        v = tel.views
        self._col_skipped, self._col_late = v["skipped_periods"], v["lateness_ns"]
        self._col_collect, self._col_compute = v["collect_ns"], v["compute_ns"]
        self._col_rx = v["rx_frames"]
        names = (
            "t", "state", "enable", "valid_mask", "frames_late", "frames_missing", "crc_errors",
            "phi_x", "phi_y", "dphi_x", "dphi_y", "theta_x", "theta_y", "dtheta_x", "dtheta_y",
            "pos_x", "pos_y", "phi_ref_x", "phi_ref_y", "phi_c_x", "phi_c_y",
            "theta_ref_x", "theta_ref_y", "pos_ref_x", "pos_ref_y",
            "current_cmd_x", "current_cmd_y", "drive_state_x", "drive_state_y", "yaw", "dyaw",
            "drive_state_yaw",
        )  # fmt: skip
        self._col_cz: Any = v["current_cmd_yaw"]  # a memoryview of floats
        self._cols: tuple[Any, ...] = tuple(v[n] for n in names)  # memoryviews of floats/ints


def _node_state(sm: StateMachine) -> int:
    """The controller's heartbeat NodeState for the state machine's state."""
    st = sm.state
    if st is State.FAULT:
        return int(NodeState.FAULT)
    if st is State.INIT:
        return int(NodeState.PRE_OPERATIONAL)
    if st is State.STOP and sm.done:
        return int(NodeState.STOPPED)
    return int(NodeState.OPERATIONAL)
