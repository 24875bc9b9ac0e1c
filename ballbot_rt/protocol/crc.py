"""CRC-8 SAE J1850, table-driven, as used by AUTOSAR E2E profile 1.

Parameters (AUTOSAR SWS CRC Library, "CRC8"; CRC RevEng catalogue "CRC-8/SAE-J1850"):
width 8, poly 0x1D, init 0xFF, not reflected, xorout 0xFF, check("123456789") = 0x4B.

The E2E CRC of a frame is computed over the message's 16-bit data ID (low byte, then
high byte) followed by payload bytes 1..DLC−1 (byte 0 carries the CRC itself). The
register after the two data-ID bytes is a per-message constant, so the codec starts
from :func:`e2e_start` and only feeds the payload bytes per frame.
"""

from __future__ import annotations

from collections.abc import Iterable

POLY = 0x1D
INIT = 0xFF
XOROUT = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):  # MSB first: the polynomial is not reflected
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


TABLE: tuple[int, ...] = _make_table(POLY)
"""``TABLE[r ^ b]`` is the register after feeding byte ``b`` into register ``r``."""

TABLE_XOROUT: tuple[int, ...] = tuple(v ^ XOROUT for v in TABLE)
"""``TABLE`` with the final xor folded in: use it for the last byte of a message."""


def crc8_update(register: int, data: Iterable[int]) -> int:
    """Feed ``data`` into a CRC register (no init, no final xor)."""
    t = TABLE
    for b in data:
        register = t[register ^ b]
    return register


def crc8_sae_j1850(data: Iterable[int], *, init: int = INIT) -> int:
    """CRC-8 SAE J1850 of ``data`` (bytes or an iterable of ints 0..255)."""
    return crc8_update(init, data) ^ XOROUT


def e2e_start(data_id: int) -> int:
    """CRC register after the data ID's low and high bytes (AUTOSAR E2E P1, both bytes)."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data id must be 0..0xFFFF, got {data_id}")
    return TABLE[TABLE[INIT ^ (data_id & 0xFF)] ^ (data_id >> 8)]


def e2e_crc(data_id: int, payload: Iterable[int]) -> int:
    """E2E CRC over the data ID (lo, hi) and ``payload`` (frame bytes 1..DLC−1)."""
    return crc8_update(e2e_start(data_id), payload) ^ XOROUT
