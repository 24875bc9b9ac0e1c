"""CRC-8 SAE J1850 against published check values and an independent bitwise reference."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ballbot_rt.protocol import crc


def test_catalogue_check_value() -> None:
    # CRC RevEng catalogue, CRC-8/SAE-J1850: check = 0x4B
    assert crc.crc8_sae_j1850(b"123456789") == 0x4B


# AUTOSAR SWS CRC Library, 8-bit SAE J1850 CRC calculation, table of examples.
AUTOSAR_J1850 = [
    ("00 00 00 00", 0x59),
    ("F2 01 83", 0x37),
    ("0F AA 00 55", 0x79),
    ("00 FF 55 11", 0xB8),
    ("33 22 55 AA BB CC DD EE FF", 0xCB),
    ("92 6B 55", 0x8C),
    ("FF FF FF FF", 0x74),
]


@pytest.mark.parametrize(("hexdata", "expected"), AUTOSAR_J1850)
def test_autosar_examples(hexdata: str, expected: int, crc_ref) -> None:
    data = bytes.fromhex(hexdata)
    assert crc.crc8_sae_j1850(data) == expected
    assert crc_ref(data) == expected  # the bitwise reference is right too


def test_parameters() -> None:
    assert (crc.POLY, crc.INIT, crc.XOROUT) == (0x1D, 0xFF, 0xFF)
    assert len(crc.TABLE) == 256 and sorted(crc.TABLE) == list(range(256))  # a permutation


@given(st.binary(max_size=16))
def test_table_equals_bitwise(crc_ref, data: bytes) -> None:
    assert crc.crc8_sae_j1850(data) == crc_ref(data)


@given(st.integers(0, 0xFFFF), st.binary(min_size=1, max_size=7))
def test_e2e_crc_is_crc_over_data_id_then_payload(crc_ref, data_id: int, payload: bytes) -> None:
    # docs/ARCHITECTURE.md: data ID low byte, high byte, then payload bytes 1..DLC-1
    expected = crc_ref(bytes((data_id & 0xFF, data_id >> 8)) + payload)
    assert crc.e2e_crc(data_id, payload) == expected


def test_e2e_start_rejects_wide_data_id() -> None:
    with pytest.raises(ValueError):
        crc.e2e_start(0x10000)


@given(st.binary(min_size=1, max_size=9), st.data())
def test_single_bit_errors_always_detected(data: bytes, draw: st.DataObject) -> None:
    bit = draw.draw(st.integers(0, 8 * len(data) - 1))
    flipped = bytearray(data)
    flipped[bit // 8] ^= 1 << (bit % 8)
    assert crc.crc8_sae_j1850(flipped) != crc.crc8_sae_j1850(data)
