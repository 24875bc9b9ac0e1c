"""Independent references for the protocol tests: cantools' view of the DBC, a bitwise CRC."""

from __future__ import annotations

from collections.abc import Callable

import cantools
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.codec import Codec


def crc8_bitwise(data: bytes, init: int = 0xFF, poly: int = 0x1D, xorout: int = 0xFF) -> int:
    """Textbook MSB-first CRC-8 shift register, one bit at a time (no table)."""
    reg = init
    for byte in data:
        for i in range(7, -1, -1):
            feedback = ((reg >> 7) & 1) ^ ((byte >> i) & 1)
            reg = (reg << 1) & 0xFF
            if feedback:
                reg ^= poly
    return reg ^ xorout


@pytest.fixture(scope="session")
def crc_ref() -> Callable[..., int]:
    return crc8_bitwise


@pytest.fixture(scope="session")
def db(hw: HwConfig) -> cantools.database.can.Database:
    """cantools' own reading of the DBC (the reference the codec must equal)."""
    return cantools.database.load_file(str(hw.dbc_path), strict=True)


@pytest.fixture(scope="session")
def codec(hw: HwConfig) -> Codec:
    return Codec.from_config(hw)


@pytest.fixture(scope="session")
def e2e_ref(db, crc_ref) -> Callable[[str, bytes], int]:
    """The E2E CRC a frame of message ``name`` must carry, from cantools' attribute."""

    def ref(name: str, data: bytes, sender: int | None = None) -> int:
        m = db.get_message_by_name(name)
        data_id = m.dbc.attributes["E2EDataID"].value
        # no Sender signal: the sender's node id is one CRC byte after the data ID (§4.5)
        implicit = all(s.name != "Sender" for s in m.signals)
        if implicit and sender is None:
            raise AssertionError(f"{name}: implicit sender: the reference needs the sender")
        extra = bytes((sender,)) if implicit else b""
        return crc_ref(bytes((data_id & 0xFF, data_id >> 8)) + extra + bytes(data[1:]))

    return ref
