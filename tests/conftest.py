"""Shared fixtures: the robot's config and unique virtual-bus channels."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest
from hypothesis import settings

from ballbot_rt.config import HwConfig, load_config

# Property tests are reproducible: the same examples on every run and machine (a CI run
# cannot fail on an input no developer ever saw). BALLBOT_HYPOTHESIS=explore draws anew.
settings.register_profile("repro", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile(os.environ.get("BALLBOT_HYPOTHESIS", "repro"))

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
