"""The run's state machine (docs/DESIGN.md §5.4). Pure: time comes in as an argument.

    INIT ──all nodes heard, sensors valid──▶ ARMED ──upright for arm_hold_s──▶ BALANCE
    BALANCE ──settle_s (run) ──▶ TRACK ──plan finished──▶ HOLD ──hold_s──▶ STOP ──ramp──▶ done
    BALANCE ──duration_s (balance-only run)──▶ STOP
    any ──fault──▶ FAULT (terminal: leaving it needs a new start)
    any but FAULT ──stop request (SIGINT/SIGTERM)──▶ STOP

Drives are disabled in INIT; enabled with zero current in ARMED (so a drive that refuses to
enable shows up as a fault before the robot depends on it); in BALANCE/TRACK/HOLD the
control output is applied; STOP scales it linearly to zero over ``stop_ramp_s`` and then
disables the drives; FAULT zeroes the current and disables the drives at once.
"""

from __future__ import annotations

import enum

from .reasons import Fault, FaultReason


class State(enum.IntEnum):
    """Controller states: INIT → ARMED → BALANCE → TRACK → HOLD → STOP, or FAULT."""

    INIT = 0
    ARMED = 1
    BALANCE = 2
    TRACK = 3
    HOLD = 4
    STOP = 5
    FAULT = 6


#: States in which the balancing controller acts on the robot.
BALANCING_STATES = frozenset({State.BALANCE, State.TRACK, State.HOLD, State.STOP})
# The members as module constants for the per-cycle methods (an enum member lookup ≈ 0.1 µs)
_INIT, _ARMED, _BALANCE, _TRACK = State.INIT, State.ARMED, State.BALANCE, State.TRACK
_HOLD, _STOP, _FAULT = State.HOLD, State.STOP, State.FAULT


class StateMachine:
    """Transitions of one run. ``update`` is called once per cycle with the cycle's time.

    ``plan_duration_s`` is the plan's length (``None``: a balance-only run that stops after
    ``balance_duration_s``). ``tracking_started`` is set on the cycle TRACK begins so the
    loop captures the θ offset there (TRACK starts the plan relative to where the robot is).
    """

    __slots__ = (
        "_arm_hold_s",
        "_arm_timeout_s",
        "_arm_upright_rad",
        "_balance_duration_s",
        "_hold_s",
        "_plan_duration_s",
        "_settle_s",
        "_stop_ramp_s",
        "_t_start",
        "_upright_since",
        "done",
        "end_reason",
        "fault_cycle",
        "fault_reason",
        "state",
        "stop_ramp_from",
        "t_entered",
        "tracking_started",
    )

    def __init__(
        self,
        *,
        arm_upright_rad: float,
        arm_hold_s: float,
        arm_timeout_s: float,
        stop_ramp_s: float,
        settle_s: float,
        hold_s: float,
        plan_duration_s: float | None,
        balance_duration_s: float = 0.0,
    ) -> None:
        self._arm_upright_rad = arm_upright_rad
        self._arm_hold_s = arm_hold_s
        self._arm_timeout_s = arm_timeout_s
        self._stop_ramp_s = stop_ramp_s
        self._settle_s = settle_s
        self._hold_s = hold_s
        self._plan_duration_s = plan_duration_s
        self._balance_duration_s = balance_duration_s
        self.state = State.INIT
        self._t_start: float | None = None
        self.t_entered = 0.0
        # mutate: equivalent[remove statement] — _enter(ARMED) sets it before it is read
        self._upright_since: float | None = None
        self.tracking_started = False
        self.done = False  # STOP ramp finished (or FAULT): the run may end
        self.fault_reason: Fault | str = ""  # "" until a FAULT
        self.fault_cycle = -1
        self.end_reason = ""  # why STOP was entered: "completed", "SIGINT", …
        self.stop_ramp_from = 1.0  # current scale when STOP began (1.0 from a balancing state)

    # --- inputs -------------------------------------------------------------------------

    def update(
        self,
        t: float,
        cycle: int,
        *,
        nodes_ready: bool,
        tilt_abs_max_rad: float,
        plan_time_s: float,
    ) -> State:
        """Advance by one cycle at time ``t`` [s] (cycle number ``cycle``).

        ``nodes_ready``: every node heard and all cyclic sensor frames valid this cycle.
        ``tilt_abs_max_rad``: max |φ| over both planes. ``plan_time_s``: time since TRACK
        began (ignored outside TRACK).
        """
        self.tracking_started = False
        if self._t_start is None:
            self._t_start = t
            self.t_entered = t
        st = self.state
        if st is _INIT:
            if nodes_ready:
                self._enter(_ARMED, t)
            elif t - self._t_start > self._arm_timeout_s:
                self._arm_fault(cycle, "not all nodes heard / sensors not valid")
        elif st is _ARMED:
            if tilt_abs_max_rad <= self._arm_upright_rad and nodes_ready:
                if self._upright_since is None:
                    self._upright_since = t
                if t - self._upright_since >= self._arm_hold_s:
                    self._enter(_BALANCE, t)
            else:
                self._upright_since = None
            if self.state is _ARMED and t - self._t_start > self._arm_timeout_s:
                self._arm_fault(cycle, "robot not upright within the arming window")
        elif st is _BALANCE:
            if self._plan_duration_s is None:
                if t - self.t_entered >= self._balance_duration_s:
                    self.request_stop(t, "completed")
            elif t - self.t_entered >= self._settle_s:
                self._enter(_TRACK, t)
                self.tracking_started = True
        elif st is _TRACK:
            if self._plan_duration_s is not None and plan_time_s >= self._plan_duration_s:
                self._enter(_HOLD, t)
        elif st is _HOLD:
            if t - self.t_entered >= self._hold_s:
                self.request_stop(t, "completed")
        elif st is _STOP and t - self.t_entered >= self._stop_ramp_s:
            self.done = True
        return self.state

    def request_stop(self, t: float, reason: str) -> None:
        """Controlled stop (plan done, duration over, SIGINT/SIGTERM). No-op in STOP/FAULT."""
        if self.state in (State.STOP, State.FAULT):
            return
        balancing = self.state in BALANCING_STATES
        self.end_reason = reason
        self._enter(State.STOP, t)
        if not balancing:  # nothing is being driven: there is nothing to ramp down
            self.stop_ramp_from = 0.0  # mutate: equivalent — done: current_scale is 0 anyway
            self.done = True

    def fault(self, cycle: int, fault: Fault) -> None:
        """Enter FAULT (first fault wins; FAULT is terminal)."""
        if self.state is State.FAULT:
            return
        self.state = State.FAULT
        self.fault_reason = fault
        self.fault_cycle = cycle
        self.end_reason = "fault"
        self.done = True

    # --- outputs ------------------------------------------------------------------------

    def current_scale(self, t: float) -> float:
        """Factor applied to the control output's current this cycle (1 when balancing, the STOP ramp, else 0)."""
        st = self.state
        if st is _BALANCE or st is _TRACK or st is _HOLD:
            return 1.0
        if st is _STOP:
            if self.done:
                return 0.0
            remaining = 1.0 - (t - self.t_entered) / self._stop_ramp_s
            # mutate: equivalent[> → >=] — at 0 both give 0
            return self.stop_ramp_from * (remaining if remaining > 0.0 else 0.0)
        return 0.0

    @property
    def drives_enabled(self) -> bool:
        """True if the drives are enabled: not INIT or FAULT, nor STOP once done."""
        st = self.state
        if st is State.FAULT or st is State.INIT:
            return False
        if st is State.STOP:
            return not self.done
        return True

    @property
    def balancing(self) -> bool:
        """True in BALANCE, TRACK, HOLD or STOP (BALANCING_STATES)."""
        st = self.state  # identity, not the frozenset: hashing an IntEnum is a Python call
        return st is _BALANCE or st is _TRACK or st is _HOLD or st is _STOP

    def _enter(self, state: State, t: float) -> None:
        self.state = state
        self.t_entered = t
        self._upright_since = None

    def _arm_fault(self, cycle: int, why: str) -> None:
        self.fault(cycle, Fault(FaultReason.ARM_TIMEOUT, f"{why} after {self._arm_timeout_s:g} s"))
