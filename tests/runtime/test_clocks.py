"""The loop's clocks keep their contracts (lower bounds only: no wall-clock asserts).

``MonotonicClock.sleep_until_ns`` never returns before the deadline and ``stall_ns`` is
busy for at least the asked time (an injected stall that returned early would not
exercise the overrun budget); ``SimulatedClock`` moves only by sleeping, stalling and its
per-reading cost.
"""

from __future__ import annotations

import time

from ballbot_rt.runtime.clocks import MonotonicClock, SimulatedClock


def test_monotonic_sleep_until_never_returns_early() -> None:
    clock = MonotonicClock()
    for delta_ns in (0, 200_000, 1_000_000):
        deadline = time.monotonic_ns() + delta_ns
        clock.sleep_until_ns(deadline)
        assert time.monotonic_ns() >= deadline


def test_monotonic_stall_is_busy_for_at_least_its_duration() -> None:
    clock = MonotonicClock()
    for duration_ns in (500_000, 2_000_000):
        t0 = time.monotonic_ns()
        clock.stall_ns(duration_ns)
        assert time.monotonic_ns() - t0 >= duration_ns
    assert clock.now_ns() <= time.monotonic_ns()


def test_simulated_clock_moves_only_by_sleep_stall_and_cost() -> None:
    c = SimulatedClock(start_ns=1000, cost_ns=0)
    assert c.now_ns() == 1000 and c.now_ns() == 1000
    c.sleep_until_ns(5000)
    assert c.now_ns() == 5000
    c.sleep_until_ns(4000)  # a deadline in the past: no time travel
    assert c.now_ns() == 5000
    c.stall_ns(250)
    assert c.now_ns() == 5250
    c = SimulatedClock(start_ns=0, cost_ns=7)
    assert [c.now_ns() for _ in range(3)] == [7, 14, 21]


def test_timing_columns_measure_the_loops_own_work(hw, tmp_path) -> None:
    """On a clock where each reading costs 1 µs, collecting and computing take time: the
    collect and compute columns are positive and the loop is never late or overrunning."""
    from .conftest import session

    res = session(
        hw,
        tmp_path,
        lockstep=False,
        clock=SimulatedClock(start_ns=0, cost_ns=1_000),
        balance_duration_s=0.5,
    )
    assert res.exit_code == 0, res.summary["fault"]
    a = res.telemetry.arrays()
    assert (a["collect_ns"] > 0).all() and (a["compute_ns"] > 0).all()
    assert (a["collect_ns"] < 1e6).all() and (a["compute_ns"] < 1e6).all()
    assert res.summary["overruns"] == 0 and not a["skipped_periods"].any()


def test_replay_clock_reproduces_the_loops_skips_and_deadlines() -> None:
    # The loop's own arithmetic (runtime/loop.py, docs/DESIGN.md §5.2), driven by a
    # ReplayClock that is told each recorded cycle's skips: the same skips, the same t.
    from ballbot_rt.runtime.clocks import ReplayClock

    period_ns = 2_000_000
    skipped = [0, 0, 3, 0, 1, 1, 0, 7, 0]
    clock = ReplayClock(period_ns, skipped)
    t0 = clock.now_ns()
    deadline = t0
    seen, times = [], []
    for _k in range(len(skipped)):
        now = clock.now_ns()
        if now < deadline:
            clock.sleep_until_ns(deadline)
            now = clock.now_ns()
        assert now == deadline  # never late: the sensor deadline cannot cut a cycle short
        times.append(deadline - t0)
        clock.stall_ns(50 * period_ns)  # an injected stall: its effect is in the skips
        assert clock.now_ns() == deadline
        clock.end_cycle()  # the cycle's commands are out
        deadline += period_ns
        now = clock.now_ns()
        missed = (now - deadline) // period_ns + 1 if now >= deadline else 0
        deadline += missed * period_ns
        seen.append(missed)
    assert seen == skipped
    expected = [period_ns * (k + sum(skipped[:k])) for k in range(len(skipped))]
    assert times == expected
