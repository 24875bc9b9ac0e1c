"""E2E profile-1 edges (mutation-run findings, tools/mutate.py): counter 0 is a counter,
the max-delta bounds are inclusive, and ``lost`` counts exactly the frames skipped."""

from __future__ import annotations

import pytest

from ballbot_rt.protocol.e2e import E2EReceiver, E2EStatus, check_echo

SENDER = 3


def test_counter_zero_is_a_real_last_counter() -> None:
    rx = E2EReceiver(SENDER, 2)
    assert rx.last_counter is None
    assert rx.check(True, 0, SENDER) is E2EStatus.OK
    assert rx.last_counter == 0
    assert rx.check(True, 0, SENDER) is E2EStatus.REPEATED
    assert rx.check(True, 5, SENDER) is E2EStatus.WRONG_SEQUENCE  # not a fresh start
    assert rx.check(True, 1, SENDER) is E2EStatus.OK and rx.last_counter == 1


@pytest.mark.parametrize("max_delta", [1, 14])
def test_max_delta_bounds_are_inclusive(max_delta: int) -> None:
    rx = E2EReceiver(SENDER, max_delta)
    assert rx.max_delta_counter == max_delta
    rx.check(True, 0, SENDER)
    st = rx.check(True, max_delta, SENDER)
    assert st is (E2EStatus.OK if max_delta == 1 else E2EStatus.OK_SOME_LOST)
    assert rx.lost == max_delta - 1 and rx.last_counter == max_delta


@pytest.mark.parametrize("delta", [2, 3, 4])
def test_lost_counts_the_frames_skipped_and_resets_on_the_next_ok(delta: int) -> None:
    rx = E2EReceiver(SENDER, 4)
    rx.check(True, 15, SENDER)
    assert rx.check(True, (15 + delta) & 0xF, SENDER) is E2EStatus.OK_SOME_LOST
    assert rx.lost == delta - 1
    assert rx.check(True, (16 + delta) & 0xF, SENDER) is E2EStatus.OK and rx.lost == 0
    rx.check(True, (18 + delta) & 0xF, SENDER)
    rx.reset()
    assert rx.lost == 0 and rx.last_counter is None


def test_echo_of_every_sync_counter() -> None:
    for sync in range(16):
        assert check_echo(True, sync, SENDER, SENDER, sync) is E2EStatus.OK
        late = (sync - 1) & 0xF
        assert check_echo(True, late, SENDER, SENDER, sync) is E2EStatus.REPEATED
        for c in range(16):
            if c not in (sync, late):
                assert check_echo(True, c, SENDER, SENDER, sync) is E2EStatus.WRONG_SEQUENCE
        assert check_echo(False, sync, SENDER, SENDER, sync) is E2EStatus.CRC_ERROR
        assert check_echo(True, sync, SENDER + 1, SENDER, sync) is E2EStatus.WRONG_SENDER


def test_statuses_are_distinct_and_only_ok_ones_are_accepted() -> None:
    from ballbot_rt.protocol.e2e import ACCEPTED

    names = ("OK", "REPEATED", "OK_SOME_LOST", "WRONG_SEQUENCE", "CRC_ERROR", "WRONG_SENDER")
    members = [E2EStatus[n] for n in names]
    assert len(set(members)) == len(names) == len(E2EStatus)  # no aliases
    assert [m.name for m in members] == list(names)
    assert {E2EStatus.OK, E2EStatus.OK_SOME_LOST} == ACCEPTED


def test_a_new_receiver_has_lost_nothing() -> None:
    rx = E2EReceiver(SENDER, 3)
    assert rx.lost == 0 and rx.last_counter is None
    assert rx.check(True, 9, SENDER) is E2EStatus.OK and rx.lost == 0


def test_counters_are_taken_modulo_16() -> None:
    rx = E2EReceiver(SENDER, 2)
    assert rx.check(True, 16 + 4, SENDER) is E2EStatus.OK and rx.last_counter == 4
    assert rx.check(True, 5, SENDER) is E2EStatus.OK
    assert rx.check(True, 32 + 5, SENDER) is E2EStatus.REPEATED
