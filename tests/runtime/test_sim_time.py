"""SimTimeClock: simulated time of in-process real-time ``--sim`` (issue 14).

The clock is driven by a fake raw clock and a fake sleep here (no wall-clock asserts):
time runs while every joined thread keeps reading, stops once one has been silent for the
threshold, and the stall is recorded with who was frozen.
"""

from __future__ import annotations

import io
import itertools
import sys
import threading
from pathlib import Path

import can
import pytest

from ballbot_rt.app.session import _StatusLine, host_stall_lines, host_stalls_summary
from ballbot_rt.config import HwConfig, config_to_dict
from ballbot_rt.runtime.clocks import SimTimeClock
from ballbot_rt.runtime.telemetry import Telemetry
from ballbot_rt.sim.nodes import SimulatedRobot

from .conftest import session

MS = 1_000_000


class FakeRaw:
    """A raw monotonic clock the test moves by hand."""

    def __init__(self, t_ns: int = 10**12) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns


def make_clock(raw: FakeRaw, **kw) -> SimTimeClock:
    return SimTimeClock(raw_ns=raw, stall_threshold_s=0.010, max_wait_s=0.002, **kw)


def test_paced_by_the_raw_clock_while_every_thread_reads() -> None:
    raw = FakeRaw()
    clock = make_clock(raw)
    loop, sim = clock.view("loop"), clock.view("sim")
    t0 = loop.now_ns()
    sim.now_ns()
    for _ in range(1000):  # 1 s of both threads reading every 1 ms
        raw.t_ns += MS
        loop.now_ns()
        sim.now_ns()
    assert loop.now_ns() - t0 == 1000 * MS
    assert clock.stall_count == 0 and clock.stalls() == []
    assert sim.now_s() == pytest.approx(loop.now_ns() * 1e-9)


def test_whole_process_freeze_pauses_time_and_is_one_event() -> None:
    raw = FakeRaw()
    clock = make_clock(raw)
    loop, sim = clock.view("loop"), clock.view("sim")
    loop.now_ns()
    sim.now_ns()
    clock.begin()
    for _ in range(500):  # both threads run (and read) for 0.5 s
        raw.t_ns += MS
        before = loop.now_ns()
        sim.now_ns()
    raw.t_ns += 200 * MS  # then neither runs for 200 ms
    after_loop = loop.now_ns()
    after_sim = sim.now_ns()
    # time ran only until the first thread had been silent for the threshold (10 ms)
    assert after_loop - before == 10 * MS
    assert after_sim == after_loop  # monotonic across threads, no jump for the other either
    assert clock.stall_count == 1
    ((at_s, length_s, who),) = clock.stalls()
    assert who == "whole process" and clock.longest_who() == "whole process"
    assert length_s == pytest.approx(0.200) and at_s == pytest.approx(0.500)
    assert clock.longest_stall_ns == 200 * MS and clock.stall_total_ns == 200 * MS
    raw.t_ns += MS  # and it runs on afterwards
    assert loop.now_ns() - after_loop == MS


def test_one_frozen_thread_stops_time_for_the_other() -> None:
    """The host freezes only the loop thread (a descheduled vCPU): the simulator thread
    keeps reading, but the simulated world must not run on without the controller."""
    raw = FakeRaw()
    clock = make_clock(raw)
    loop, sim = clock.view("loop"), clock.view("sim")
    t0 = loop.now_ns()
    sim.now_ns()
    seen = []
    for _ in range(25):  # the simulator polls every 2 ms for 50 ms; the loop is frozen
        raw.t_ns += 2 * MS
        seen.append(sim.now_ns() - t0)
    assert seen[:5] == [2 * MS, 4 * MS, 6 * MS, 8 * MS, 10 * MS]
    assert set(seen[5:]) == {10 * MS}  # stopped: the drives' watchdog cannot run out
    assert clock.stall_count == 0  # recorded when the frozen thread comes back
    raw.t_ns += MS
    assert loop.now_ns() - t0 == 10 * MS
    ((_, length_s, who),) = clock.stalls()
    assert who == "loop" and length_s == pytest.approx(0.051)
    raw.t_ns += 2 * MS
    assert sim.now_ns() - t0 == 12 * MS


def test_idle_waits_never_look_like_a_stall() -> None:
    raw = FakeRaw()
    slept: list[float] = []

    def fake_sleep(s: float) -> None:  # the wait takes what was asked + 0.5 ms latency
        slept.append(s)
        raw.t_ns += round(s * 1e9) + MS // 2

    clock = make_clock(raw, sleep=fake_sleep)
    loop = clock.view("loop")
    start = loop.now_ns()
    loop.sleep_until_ns(start + 100 * MS)  # far longer than the stall threshold
    assert loop.now_ns() >= start + 100 * MS
    assert clock.stall_count == 0
    assert len(slept) > 1 and max(slept) <= clock.max_wait_s


def test_simulator_receive_waits_are_bounded(hw: HwConfig) -> None:
    """The simulator thread's idle waits (no SYNC for a while: before the loop starts,
    after it ends) are bounded by the view's max_wait_s, far below the threshold."""
    clock = SimTimeClock()
    view = clock.view("sim")
    stop = threading.Event()
    timeouts: list[float | None] = []

    class RecordingBus(can.BusABC):
        def __init__(self) -> None:
            self.channel_info = "recording"

        def send(self, msg, timeout=None) -> None:
            pass

        def _recv_internal(self, timeout):
            timeouts.append(timeout)
            if len(timeouts) >= 50:
                stop.set()
            return None, False

    robot = SimulatedRobot(RecordingBus(), hw, lockstep=False, clock=view.now_s)
    robot.run(stop, max_wait_s=view.max_wait_s)
    waits = [t for t in timeouts if t]
    assert waits and max(waits) <= view.max_wait_s < clock.stall_threshold_ns * 1e-9 / 4


def test_a_view_that_left_or_never_read_holds_nothing_back() -> None:
    raw = FakeRaw()
    clock = make_clock(raw)
    loop, sim, _unused = clock.view("loop"), clock.view("sim"), clock.view("status")
    t0 = loop.now_ns()
    sim.now_ns()
    loop.leave()  # the run ended: the simulator's heartbeats keep their time
    for _ in range(50):
        raw.t_ns += 2 * MS
        sim.now_ns()
    assert sim.now_ns() - t0 == 100 * MS
    assert clock.stall_count == 0


def test_begin_forgets_the_set_up() -> None:
    """A silence that started during the set-up (the RT set-up's garbage collection holds
    the GIL) is not a stall of the run."""
    raw = FakeRaw()
    clock = make_clock(raw)
    sim = clock.view("sim")
    sim.now_ns()  # the robot reads its clock when it is made, on the main thread
    raw.t_ns += 30 * MS
    clock.begin()
    raw.t_ns += MS
    sim.now_ns()
    assert clock.stall_count == 0
    raw.t_ns += 30 * MS
    sim.now_ns()  # but one during the run is
    ((at_s, length_s, who),) = clock.stalls()
    assert who == "sim" and at_s == pytest.approx(0.001) and length_s == pytest.approx(0.030)


def test_injected_cpu_hog_is_not_a_freeze() -> None:
    """``stall@T:ms=X`` keeps the loop thread busy reading the clock: time runs on (the
    loop overruns, as intended), nothing is recorded as a host stall."""
    raw = FakeRaw()

    def ticking() -> int:
        raw.t_ns += 1000  # each reading costs 1 µs
        return raw.t_ns

    clock = SimTimeClock(raw_ns=ticking)
    loop = clock.view("loop")
    t0 = loop.now_ns()
    loop.stall_ns(20 * MS)
    assert loop.now_ns() - t0 >= 20 * MS
    assert clock.stall_count == 0


def test_events_are_bounded_but_all_counted() -> None:
    raw = FakeRaw()
    clock = make_clock(raw, max_events=4)
    loop = clock.view("loop")
    loop.now_ns()
    for i in range(10):
        raw.t_ns += (20 + i) * MS
        loop.now_ns()
        raw.t_ns += MS
        loop.now_ns()
    assert clock.stall_count == 10 and len(clock.stalls()) == 4
    assert clock.longest_stall_ns == 29 * MS
    assert clock.stall_total_ns == sum(range(20, 30)) * MS


def test_readings_are_serialised_across_threads() -> None:
    """Two threads hammering the clock: each sees strictly increasing time, no reading is
    lost or duplicated, even with a raw clock whose read-and-advance is not atomic."""
    state = [10**12]

    def racy_raw() -> int:  # not thread-safe on its own: only the clock's lock makes it so
        v = state[0]
        state[0] = v + 1000
        return v

    # The fake raw clock advances 1 µs per reading: with the default 10 ms threshold, a
    # thread the OS leaves waiting for the GIL through 10 000 readings of the other would
    # be a (correctly detected) stall that pauses time. This test is about the lock, so
    # the threshold is out of reach (n readings of both threads together).
    n = 20_000
    clock = SimTimeClock(raw_ns=racy_raw, stall_threshold_s=1.0)
    out: dict[str, list[int]] = {}

    def hammer(name: str) -> None:
        view = clock.view(name)
        out[name] = [view.now_ns() for _ in range(n)]

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=hammer, args=(name,)) for name in ("a", "b")]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    for seq in out.values():
        assert all(b > a for a, b in itertools.pairwise(seq))
    together = out["a"] + out["b"]
    assert len(set(together)) == 2 * n
    assert state[0] == 10**12 + 1000 * (2 * n + 1)  # +1: the reading at construction
    assert clock.stall_count == 0


def test_bad_parameters() -> None:
    with pytest.raises(ValueError):
        SimTimeClock(stall_threshold_s=0.002, max_wait_s=0.002)


def test_lockstep_has_no_profile_and_no_host_stalls(hw: HwConfig, tmp_path: Path) -> None:
    """Only in-process real time gets the clock and the profile; lockstep is unchanged."""
    s = session(hw, tmp_path, balance_duration_s=0.5).summary
    assert s["safety_profile"] is None and s["host_stalls"] is None
    assert s["config"]["safety"] == config_to_dict(hw.safety)


def test_status_line_and_summary_report_the_stall(hw: HwConfig) -> None:
    raw = FakeRaw()
    clock = make_clock(raw)
    loop, sim = clock.view("loop"), clock.view("sim")
    loop.now_ns()
    sim.now_ns()
    clock.begin()
    raw.t_ns += 107 * MS  # the whole process frozen for 107 ms, right at the start
    loop.now_ns()
    sim.now_ns()
    tel = Telemetry(4)
    tel.n = 1
    out = io.StringIO()
    _StatusLine(out, tel, clock)._print()
    assert "host stalled 107 ms at t = 0.0 s — simulated time paused (1×)" in out.getvalue()
    hs = host_stalls_summary(clock, hw)
    assert hs["count"] == 1 and hs["longest_ms"] == pytest.approx(107.0)
    assert hs["longest_frozen"] == "whole process"
    assert hs["events"] == [{"at_s": 0.0, "ms": pytest.approx(107.0), "frozen": "whole process"}]
    assert "would have faulted on hardware" in hs["warning"]  # > drive.watchdog_s (50 ms)
    lines = host_stall_lines({"host_stalls": hs, "safety_profile": None})
    assert lines[0] == "  host stalled 107 ms at t = 0.0 s (whole process) — simulated time paused"
    assert lines[1].startswith("  warning: would have faulted on hardware")
    # a stall shorter than the drives' watchdog is reported without the warning
    raw.t_ns += 30 * MS
    loop.now_ns()
    sim.now_ns()
    clock.longest_stall_ns = 30 * MS  # as if the 107 ms one had not happened
    assert host_stalls_summary(clock, hw)["warning"] is None
