"""Receiver side of the E2E protection (AUTOSAR E2E profile 1 counter/CRC checks).

A frame's CRC is checked by the codec (``crc_ok``); this module classifies the frame
from ``(crc_ok, counter, sender)``:

* :class:`E2EReceiver` – the profile-1 state machine on the alive counter of one
  stream (one message from one sender): delta 0 → REPEATED, 1 → OK,
  2..max_delta_counter → OK_SOME_LOST, anything else → WRONG_SEQUENCE. The first frame
  after construction or :meth:`E2EReceiver.reset` is accepted (OK). As in profile 1,
  a WRONG_SEQUENCE, REPEATED, CRC_ERROR or WRONG_SENDER frame does not move the
  reference counter, so one stray frame cannot derail the stream.
* :func:`check_echo` – the stateless freshness check of the SYNC cycle
  (docs/ARCHITECTURE.md): a cyclic answer or command must carry the counter of *this*
  cycle's SYNC.

Checks run in order CRC → sender → counter: a frame with a bad CRC says nothing
trustworthy about its sender or counter.
"""

from __future__ import annotations

import enum

_COUNTER_MASK = 0xF


class E2EStatus(enum.IntEnum):
    """E2EReceiver.check's verdict on one frame."""

    OK = 0
    REPEATED = 1  # same counter as the last accepted frame (stale / duplicate)
    OK_SOME_LOST = 2  # accepted, 1..max_delta_counter−1 frames lost in between
    WRONG_SEQUENCE = 3  # counter jumped further than allowed (or backwards): rejected
    CRC_ERROR = 4
    # mutate: equivalent[5 → 6] — statuses are compared by identity, never by value
    WRONG_SENDER = 5  # valid CRC but an unexpected node id (spoofing, mis-wiring)


ACCEPTED = frozenset((E2EStatus.OK, E2EStatus.OK_SOME_LOST))
"""Statuses whose data may be used."""

# The members as module constants for the per-frame checks: an enum member lookup costs
# ≈ 0.1 µs on CPython 3.11 (docs/DESIGN.md §5.8), a module global ≈ 0.02 µs.
_OK = E2EStatus.OK
_REPEATED = E2EStatus.REPEATED
_OK_SOME_LOST = E2EStatus.OK_SOME_LOST
_WRONG_SEQUENCE = E2EStatus.WRONG_SEQUENCE
_CRC_ERROR = E2EStatus.CRC_ERROR
_WRONG_SENDER = E2EStatus.WRONG_SENDER


class E2EReceiver:
    """Counter/CRC/sender classification of one E2E-protected stream (profile 1)."""

    __slots__ = ("_last", "expected_sender", "lost", "max_delta_counter")

    # mutate: equivalent[2 → 3] — every caller passes can.max_delta_counter
    def __init__(self, expected_sender: int, max_delta_counter: int = 2) -> None:
        if not 1 <= max_delta_counter <= 14:
            raise ValueError(f"max_delta_counter must be 1..14, got {max_delta_counter}")
        self.expected_sender = expected_sender
        self.max_delta_counter = max_delta_counter
        self._last = -1  # −1: waiting for the first frame
        self.lost = 0  # frames lost before the last OK_SOME_LOST frame

    @property
    def last_counter(self) -> int | None:
        """Counter of the last accepted frame (None before the first one)."""
        return None if self._last < 0 else self._last

    def reset(self) -> None:
        """Forget the stream: the next valid frame is accepted whatever its counter."""
        self._last = -1
        self.lost = 0

    def check(self, crc_ok: bool, counter: int, sender: int) -> E2EStatus:
        """Classify a frame by CRC, sender, then counter; OK / OK_SOME_LOST accept it."""
        if not crc_ok:
            return _CRC_ERROR
        if sender != self.expected_sender:
            return _WRONG_SENDER
        counter &= _COUNTER_MASK
        last = self._last
        if last < 0:
            self._last = counter
            self.lost = 0  # mutate: equivalent — already 0 whenever _last < 0 (init, reset)
            return _OK
        delta = (counter - last) & _COUNTER_MASK
        if delta == 1:
            self._last = counter
            self.lost = 0
            return _OK
        if delta == 0:
            return _REPEATED
        if delta <= self.max_delta_counter:
            self._last = counter
            self.lost = delta - 1
            return _OK_SOME_LOST
        return _WRONG_SEQUENCE


def check_echo(
    crc_ok: bool, counter: int, sender: int, expected_sender: int, sync_counter: int
) -> E2EStatus:
    """Freshness of a frame that must echo this cycle's SYNC counter.

    OK if ``counter == sync_counter`` (mod 16); REPEATED if it answers the previous
    SYNC (a late frame of the last cycle: stale); WRONG_SEQUENCE for any other counter.
    """
    if not crc_ok:
        return _CRC_ERROR
    if sender != expected_sender:
        return _WRONG_SENDER
    delta = (sync_counter - counter) & _COUNTER_MASK
    if delta == 0:
        return _OK
    if delta == 1:
        return _REPEATED
    return _WRONG_SEQUENCE
