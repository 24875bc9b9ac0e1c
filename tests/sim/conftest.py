"""Fixtures of the simulator tests: the DBC read once (codec and cantools' reference)."""

from __future__ import annotations

import cantools
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.codec import Codec


@pytest.fixture(scope="session")
def codec(hw: HwConfig) -> Codec:
    return Codec.from_config(hw)


@pytest.fixture(scope="session")
def db(hw: HwConfig) -> cantools.database.can.Database:
    """cantools' reading of the DBC: an independent decoder of what the simulator sends."""
    return cantools.database.load_file(str(hw.dbc_path))
