"""Shared fixtures: the robot's config and unique virtual-bus channels."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

from ballbot_rt.config import HwConfig, load_config

REPO = Path(__file__).resolve().parent.parent
HW_YAML = REPO / "hw_config" / "ballbot.yaml"
PLANS = REPO / "plans"

_channel_numbers = itertools.count()


@pytest.fixture(scope="session")
def hw() -> HwConfig:
    """The robot's configuration as committed (hw_config/ballbot.yaml)."""
    return load_config(HW_YAML)


@pytest.fixture
def virtual_channel() -> str:
    """A python-can ``virtual`` channel name no other test uses."""
    return f"ballbot-test-{os.getpid()}-{next(_channel_numbers)}"
