"""E2E profile-1 classification: every status, wrap-around, and what moves the reference."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ballbot_rt.protocol.e2e import ACCEPTED, E2EReceiver, E2EStatus, check_echo

SENDER = 2


def fresh(counter: int = 5, max_delta: int = 2) -> E2EReceiver:
    rx = E2EReceiver(SENDER, max_delta)
    assert rx.check(True, counter, SENDER) is E2EStatus.OK
    return rx


def test_first_frame_accepted_whatever_its_counter() -> None:
    for c in range(16):
        rx = E2EReceiver(SENDER, 2)
        assert rx.last_counter is None
        assert rx.check(True, c, SENDER) is E2EStatus.OK
        assert rx.last_counter == c


def test_ok_on_increment_including_wrap() -> None:
    rx = fresh(14)
    assert rx.check(True, 15, SENDER) is E2EStatus.OK
    assert rx.check(True, 0, SENDER) is E2EStatus.OK  # 15 → 0 is delta 1
    assert rx.check(True, 1, SENDER) is E2EStatus.OK


def test_repeated_counter() -> None:
    rx = fresh(7)
    assert rx.check(True, 7, SENDER) is E2EStatus.REPEATED
    assert rx.last_counter == 7
    assert rx.check(True, 8, SENDER) is E2EStatus.OK


@pytest.mark.parametrize("max_delta", [2, 3, 5, 14])
def test_some_lost_up_to_max_delta_then_wrong_sequence(max_delta: int) -> None:
    for delta in range(2, 16):
        rx = fresh(3, max_delta)
        status = rx.check(True, (3 + delta) % 16, SENDER)
        if delta <= max_delta:
            assert status is E2EStatus.OK_SOME_LOST, delta
            assert rx.lost == delta - 1
            assert rx.last_counter == (3 + delta) % 16
        else:
            assert status is E2EStatus.WRONG_SEQUENCE, delta
            assert rx.last_counter == 3  # profile 1: a wrong sequence does not resync


def test_max_delta_one_means_no_loss_tolerated() -> None:
    rx = fresh(0, 1)
    assert rx.check(True, 2, SENDER) is E2EStatus.WRONG_SEQUENCE


def test_backwards_counter_is_wrong_sequence() -> None:
    rx = fresh(9)
    assert rx.check(True, 8, SENDER) is E2EStatus.WRONG_SEQUENCE  # delta 15


def test_one_stray_frame_does_not_derail_the_stream() -> None:
    rx = fresh(4)
    assert rx.check(True, 12, SENDER) is E2EStatus.WRONG_SEQUENCE
    assert rx.check(True, 5, SENDER) is E2EStatus.OK


def test_crc_error_wins_and_changes_nothing() -> None:
    rx = fresh(4)
    assert rx.check(False, 5, SENDER) is E2EStatus.CRC_ERROR
    assert rx.check(False, 5, SENDER + 1) is E2EStatus.CRC_ERROR  # before the sender check
    assert rx.last_counter == 4
    assert rx.check(True, 5, SENDER) is E2EStatus.OK


def test_wrong_sender_changes_nothing() -> None:
    rx = fresh(4)
    assert rx.check(True, 5, 9) is E2EStatus.WRONG_SENDER
    assert rx.last_counter == 4
    assert rx.check(True, 5, SENDER) is E2EStatus.OK


def test_wrong_sender_on_first_frame_does_not_initialise() -> None:
    rx = E2EReceiver(SENDER, 2)
    assert rx.check(True, 3, 7) is E2EStatus.WRONG_SENDER
    assert rx.check(False, 3, SENDER) is E2EStatus.CRC_ERROR
    assert rx.last_counter is None


def test_reset_accepts_any_next_counter() -> None:
    rx = fresh(4)
    rx.reset()
    assert rx.check(True, 13, SENDER) is E2EStatus.OK
    assert rx.check(True, 14, SENDER) is E2EStatus.OK


def test_rejects_bad_max_delta() -> None:
    for bad in (0, 15):
        with pytest.raises(ValueError):
            E2EReceiver(SENDER, bad)


def test_accepted_set() -> None:
    assert {E2EStatus.OK, E2EStatus.OK_SOME_LOST} == ACCEPTED


@given(
    st.integers(0, 15),
    st.lists(st.integers(0, 2), min_size=1, max_size=60),  # frames dropped before each one
)
def test_stream_with_bounded_drops_is_always_accepted(start: int, drops: list[int]) -> None:
    max_delta = 3
    rx = E2EReceiver(SENDER, max_delta)
    assert rx.check(True, start, SENDER) is E2EStatus.OK
    counter, lost_total, reported = start, 0, 0
    for d in drops:
        counter = (counter + 1 + d) % 16
        lost_total += d
        status = rx.check(True, counter, SENDER)
        assert status is (E2EStatus.OK if d == 0 else E2EStatus.OK_SOME_LOST)
        reported += rx.lost
    assert reported == lost_total


def test_check_echo() -> None:
    assert check_echo(True, 6, SENDER, SENDER, 6) is E2EStatus.OK
    assert check_echo(True, 6, SENDER, SENDER, 22) is E2EStatus.OK  # sync counter mod 16
    assert check_echo(True, 5, SENDER, SENDER, 6) is E2EStatus.REPEATED  # previous cycle's
    assert check_echo(True, 15, SENDER, SENDER, 0) is E2EStatus.REPEATED  # across the wrap
    assert check_echo(True, 7, SENDER, SENDER, 6) is E2EStatus.WRONG_SEQUENCE
    assert check_echo(True, 2, SENDER, SENDER, 6) is E2EStatus.WRONG_SEQUENCE
    assert check_echo(True, 6, 9, SENDER, 6) is E2EStatus.WRONG_SENDER
    assert check_echo(False, 6, 9, SENDER, 6) is E2EStatus.CRC_ERROR
