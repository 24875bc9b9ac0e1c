"""The loop's clocks: the robot's monotonic clock, the simulated time of in-process
real-time ``--sim`` (paused while the host freezes the process), a clock that moves
only when told (deterministic timing tests), and the recorded deadlines of a run being
replayed (``ballbot-rt replay``). One interface: ``now_ns``, ``sleep_until_ns``,
``stall_ns``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

__all__ = ["MonotonicClock", "ReplayClock", "SimTimeClock", "SimTimeView", "SimulatedClock"]


class MonotonicClock:
    """The real clock: ``time.monotonic_ns`` and absolute-deadline sleeps.

    Python ≥ 3.11's ``time.sleep`` uses ``clock_nanosleep`` on Linux; sleeping for the
    remaining time to an absolute deadline and re-checking avoids drift entirely.
    """

    now_ns = staticmethod(time.monotonic_ns)

    @staticmethod
    def sleep_until_ns(deadline_ns: int) -> None:
        """Sleep until the monotonic clock reaches ``deadline_ns`` [ns]."""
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


#: SimTimeClock defaults. Every wait on the clock is at most ``SIM_TIME_MAX_WAIT_S`` long
#: and each thread reads it several times per period while it runs, so a thread that has
#: not read it for more than ``SIM_TIME_STALL_THRESHOLD_S`` was not running: the host froze
#: it (a descheduled vCPU, the whole process stopped, a long GIL-holding call).
SIM_TIME_MAX_WAIT_S = 0.002
SIM_TIME_STALL_THRESHOLD_S = 0.010
SIM_TIME_MAX_EVENTS = 32  # stall events kept (count, total and longest cover them all)


class SimTimeClock:
    """Simulated time for in-process real-time ``--sim`` (ROS ``use_sim_time``, Gazebo).

    Paced by ``time.monotonic_ns``, shared by the threads that make up the simulated
    system (the loop, the simulator), each through its own :meth:`view`. Simulated time
    runs only while every participating thread is running: once one has not read the
    clock for ``stall_threshold_s`` it counts as frozen by the host and simulated time
    stops until it reads again (a host stall — recorded, with who was frozen). So a
    whole-process freeze, or one thread's, freezes the simulated world with it instead
    of the drives' watchdog and the plant jumping ahead by the wall-clock gap; what the
    loop sees of it is at most ``stall_threshold_s`` of lateness.

    Readings are serialised by a lock: the value is monotonic across threads. A view
    joins at its first reading and must :meth:`SimTimeView.leave` when its thread stops
    (else simulated time would stop for the others). Waits on a view are sliced to at
    most ``max_wait_s`` (the simulator's receive waits must be bounded to it too), so an
    idle thread never looks frozen.
    """

    def __init__(
        self,
        *,
        stall_threshold_s: float = SIM_TIME_STALL_THRESHOLD_S,
        max_wait_s: float = SIM_TIME_MAX_WAIT_S,
        max_events: int = SIM_TIME_MAX_EVENTS,
        raw_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not 0.0 < max_wait_s < stall_threshold_s:
            raise ValueError("SimTimeClock: need 0 < max_wait_s < stall_threshold_s")
        self.stall_threshold_ns = round(stall_threshold_s * 1e9)
        self.max_wait_s = max_wait_s
        self.max_wait_ns = round(max_wait_s * 1e9)
        self._raw_ns = raw_ns
        self.sleep = sleep
        self._lock = threading.Lock()
        self.names: list[str] = []
        self._last_raw: list[int] = []  # per view: raw time of its last reading
        self._last_sim: list[int] = []  # per view: simulated time it was given then
        self._live: list[bool] = []  # per view: joined (has read) and not left
        raw = raw_ns()
        self._raw_acc = raw  # raw time up to which simulated time is accounted for
        self._sim_acc = raw  # simulated time at _raw_acc (starts equal to the raw clock)
        self.start_ns = raw  # simulated time of :meth:`begin`; stall times are relative
        # Stall statistics; the events themselves in preallocated lists (the thread that
        # notices a stall may be the loop's).
        self.stall_count = 0
        self.stall_total_ns = 0
        self.longest_stall_ns = 0
        self.longest_stall_at_ns = 0  # simulated time since begin() when it started
        self._ev_at = [0] * max_events
        self._ev_ns = [0] * max_events
        self._ev_who = [0] * max_events
        self._cur_start = self._cur_end = self._cur_at = self._cur_who = 0  # latest event
        self._cur_index = -1

    def view(self, name: str) -> SimTimeView:
        """This clock for one thread (``"loop"``, ``"sim"``); it joins at its first reading."""
        with self._lock:
            self.names.append(name)
            self._last_raw.append(0)
            self._last_sim.append(0)
            self._live.append(False)
            return SimTimeView(self, len(self.names) - 1)

    def _read(self, p: int) -> int:
        """Simulated time [ns] as read by view ``p``."""
        with self._lock:
            raw = self._raw_ns()
            sim = self._advance(raw)
            last = self._last_raw
            live = self._live
            if live[p]:
                if raw - last[p] > self.stall_threshold_ns:  # frozen since its last reading
                    self._record(p, last[p], raw, self._last_sim[p])
            else:
                live[p] = True  # joins now
            last[p] = raw
            self._last_sim[p] = sim
            return sim

    def _advance(self, raw: int) -> int:
        """Account simulated time up to ``raw`` (lock held); the simulated time then."""
        if raw > self._raw_acc:
            # Between the previous reading (by anyone) and this one nobody read, so
            # simulated time runs until the first live view has been silent for thr.
            thr = self.stall_threshold_ns
            last = self._last_raw
            live = self._live
            horizon = raw
            for q in range(len(last)):
                if live[q] and last[q] + thr < horizon:
                    horizon = last[q] + thr
            if horizon > self._raw_acc:
                self._sim_acc += horizon - self._raw_acc
            self._raw_acc = raw
        return self._sim_acc

    def _leave(self, p: int) -> None:
        self._read(p)  # its time up to now counts; then it no longer holds time back
        with self._lock:
            self._live[p] = False

    def _record(self, p: int, start_raw: int, end_raw: int, at_sim: int) -> None:
        bit = 1 << p
        at = at_sim - self.start_ns
        if self._cur_index >= 0 and start_raw < self._cur_end:
            # overlaps the latest stall (the other thread was frozen too): one event
            old = self._cur_end - self._cur_start
            if start_raw < self._cur_start:
                self._cur_start = start_raw
                self._cur_at = at
            if end_raw > self._cur_end:
                self._cur_end = end_raw
            self._cur_who |= bit
            self.stall_total_ns += self._cur_end - self._cur_start - old
        else:
            self._cur_index = self.stall_count
            self.stall_count += 1
            self._cur_start, self._cur_end, self._cur_at, self._cur_who = (
                start_raw,
                end_raw,
                at,
                bit,
            )
            self.stall_total_ns += end_raw - start_raw
        length = self._cur_end - self._cur_start
        i = self._cur_index
        if i < len(self._ev_ns):
            self._ev_at[i] = self._cur_at
            self._ev_ns[i] = length
            self._ev_who[i] = self._cur_who
        if length > self.longest_stall_ns:
            self.longest_stall_ns = length
            self.longest_stall_at_ns = self._cur_at

    def begin(self) -> None:
        """Start of the run: forget the set-up (its stalls, e.g. the RT set-up's garbage
        collection holding the GIL, and the threads' silence so far); time stalls from here."""
        with self._lock:
            raw = self._raw_ns()
            sim = self._advance(raw)
            for q in range(len(self._live)):
                self._last_raw[q] = raw
                self._last_sim[q] = sim
            self.start_ns = sim
            self.stall_count = self.stall_total_ns = 0
            self.longest_stall_ns = self.longest_stall_at_ns = 0
            self._cur_index = -1

    def stalls(self) -> list[tuple[float, float, str]]:
        """Recorded stalls: (simulated time since :meth:`begin` [s], length [s], who)."""
        with self._lock:
            n = min(self.stall_count, len(self._ev_ns))
            return [
                (self._ev_at[i] * 1e-9, self._ev_ns[i] * 1e-9, self._who(self._ev_who[i]))
                for i in range(n)
            ]

    def longest_who(self) -> str:
        """Who was frozen in the longest stall (``""``: none recorded)."""
        with self._lock:
            for i in range(min(self.stall_count, len(self._ev_ns))):
                if self._ev_ns[i] == self.longest_stall_ns:
                    return self._who(self._ev_who[i])
            return ""

    def _who(self, mask: int) -> str:
        names = [n for i, n in enumerate(self.names) if mask >> i & 1]
        return "whole process" if len(names) == len(self.names) > 1 else "+".join(names)


class SimTimeView:
    """One thread's handle on a :class:`SimTimeClock` (the loop's ``clock``, the
    simulator's ``clock=view.now_s``)."""

    __slots__ = ("_clock", "_index", "max_wait_s")

    def __init__(self, clock: SimTimeClock, index: int) -> None:
        self._clock = clock
        self._index = index
        self.max_wait_s = clock.max_wait_s

    def now_ns(self) -> int:
        """Simulated time [ns]."""
        return self._clock._read(self._index)

    def now_s(self) -> float:
        """Simulated time [s] (the simulator's clock: plant, drive watchdog, heartbeats)."""
        return self._clock._read(self._index) * 1e-9

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Sleep to a simulated-time deadline, in slices of at most ``max_wait_s``."""
        c = self._clock
        read = c._read
        p = self._index
        sleep = c.sleep
        max_wait_ns = c.max_wait_ns
        while True:
            remaining = deadline_ns - read(p)
            if remaining <= 0:
                return
            sleep((remaining if remaining < max_wait_ns else max_wait_ns) * 1e-9)

    def stall_ns(self, duration_ns: int) -> None:
        """Busy for ``duration_ns`` (injected ``stall@``: a CPU hog on the loop thread, not
        a freeze — it keeps reading the clock, so simulated time runs on and the loop
        overruns)."""
        read = self._clock._read
        p = self._index
        end = read(p) + duration_ns
        while read(p) < end:
            pass

    def leave(self) -> None:
        """This thread stops: simulated time no longer waits for it."""
        self._clock._leave(self._index)


class SimulatedClock:
    """A clock that moves only when the loop sleeps or stalls (deterministic timing tests)."""

    def __init__(self, start_ns: int = 0, cost_ns: int = 0) -> None:
        self.t_ns = start_ns
        self.cost_ns = cost_ns  # added on every reading: models the loop's own work

    def now_ns(self) -> int:
        """Simulated time [ns]; each reading first adds ``cost_ns``."""
        self.t_ns += self.cost_ns
        return self.t_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Jump to ``deadline_ns`` [ns] if it is later (no real wait)."""
        if deadline_ns > self.t_ns:
            self.t_ns = deadline_ns

    def stall_ns(self, duration_ns: int) -> None:
        """Advance simulated time by ``duration_ns`` [ns]."""
        self.t_ns += duration_ns


class ReplayClock:
    """The deadlines of a recorded real-time run, for its replay (docs/DESIGN.md §10).

    While a cycle runs, time stands at its deadline: the sensor deadline never expires,
    so what the controller sees in the cycle is exactly the recorded frames the replay
    hands it. :meth:`end_cycle` (called once the cycle's commands are sent) moves time to
    ``skipped[k]`` periods past cycle k's deadline, so the loop's own deadline arithmetic
    skips the periods the run skipped (its telemetry ``skipped_periods``) and sees the
    same overruns; ``t`` of every cycle comes out as recorded. Stalls cost nothing here:
    their effect is in the recorded skips.
    """

    def __init__(self, period_ns: int, skipped: Sequence[int]) -> None:
        self.period_ns = period_ns
        self._skipped = skipped
        self.t_ns = 0
        self._deadline_ns = 0  # the deadline of cycle ``cycle``
        self.cycle = 0

    def now_ns(self) -> int:
        """Replayed time [ns] (0 at the first cycle's deadline)."""
        return self.t_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Jump to ``deadline_ns`` [ns] if it is later (no real wait)."""
        if deadline_ns > self.t_ns:
            self.t_ns = deadline_ns

    def stall_ns(self, duration_ns: int) -> None:
        """No time passes: the recorded skips already hold what a stall did."""

    def end_cycle(self) -> None:
        """This cycle's commands are out: time to where the recorded run was when it ended."""
        k = self.cycle
        missed = self._skipped[k] if k < len(self._skipped) else 0
        self.t_ns = self._deadline_ns + missed * self.period_ns
        self._deadline_ns += (1 + missed) * self.period_ns
        self.cycle = k + 1
