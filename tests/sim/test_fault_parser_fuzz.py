"""Fuzzer: the ``--fault`` parser and ``sim.faults`` specs (issue 9, item 8).

Random text and structured near-valid specs (every kind, real and made-up argument names,
numbers at and beyond their bounds, hex, NaN, huge digit strings). Invariant: a valid
:class:`Fault` whose every argument is within its stated bound, or a one-line
``UsageError`` / ``ConfigError`` — never another exception.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.config import FaultSpec, HwConfig
from ballbot_rt.errors import BallbotError, ConfigError, UsageError
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.sim import faults as fl

EXAMPLES = 2000
SETTINGS = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

NUMBERS = ["0", "1", "-1", "0.5", "2", "1e3", "1e9", "-1e9", "1e400", "nan", "inf", "-inf",
           "0x10", "0x800", "9" * 30, "1_000", " 3 ", "", "1e-320", "10000", "10000.1",
           "86400", "86401", "1000", "1001", "0.0", "-0"]  # fmt: skip
WORDS = ["all", "imu", "drive_x", "drive_y", "x", "y", "max", "min", "both", "drive_x_cmd",
         "Pitch", "Velocity", "overcurrent", "encoder", "gps", "=", ",", ":", "@", "é", "\x00"]  # fmt: skip
ARG_NAMES = sorted({a for k in fl.FAULT_KINDS.values() for a in k.args} | {"duration", "bogus"})


@pytest.fixture(scope="module")
def codec(hw: HwConfig) -> Codec:
    return Codec.from_config(hw)


def _check_valid(f: fl.Fault) -> None:
    assert f.kind in fl.FAULT_KINDS
    assert 0.0 <= f.at_s <= fl.MAX_FAULT_TIME_S and f.until_s > f.at_s
    assert f.until_s == math.inf or f.until_s - f.at_s <= fl.MAX_FAULT_TIME_S
    for v in f.args.values():
        assert not isinstance(v, float) or math.isfinite(v)
    a = f.args
    if f.kind == "push":
        assert abs(a["torque"]) <= fl.MAX_PUSH_TORQUE_NM
        assert 0 < a["duration"] <= fl.MAX_PUSH_DURATION_S
    if "ms" in a:
        assert 0 < a["ms"] <= fl.MAX_LATENCY_MS
    if f.kind == "spoof" and "current" in a:
        assert abs(a["current"]) <= fl.MAX_SPOOF_CURRENT_A
    if f.kind == "spin":  # a yaw rate [rad/s], signed
        assert abs(a["rate"]) <= fl.MAX_SPIN_RATE_RADPS
    elif "rate" in a:  # a probability
        assert 0.0 <= a["rate"] <= 1.0
    for key, hi in (("cycles", 1000), ("count", 1000), ("dlc", 8), ("lag", 15), ("id", 0x7FF)):
        if key in a:
            assert 0 <= a[key] <= hi


def _outcome(parse: Any, codec: Codec, *args: Any) -> None:
    try:
        f = parse(*args)
        _check_valid(f)
        fl.check_fault_targets((f,), codec)
    except BallbotError as exc:
        assert isinstance(exc, (UsageError, ConfigError))
        assert "\n" not in str(exc) and len(str(exc)) < 600


@SETTINGS
@given(text=st.text(max_size=120))
def test_random_text(hw: HwConfig, codec: Codec, text: str) -> None:
    _outcome(fl.parse_fault, codec, text, hw)


@st.composite
def near_valid(draw: st.DrawFn) -> str:
    kind = draw(st.sampled_from([*fl.FAULT_KINDS, "stall", "Push", "", "jam"]))
    at = draw(st.one_of(st.none(), st.sampled_from(NUMBERS)))
    names = draw(st.lists(st.sampled_from(ARG_NAMES), max_size=4))
    values = st.one_of(st.sampled_from(NUMBERS), st.sampled_from(WORDS), st.text(max_size=8))
    parts = [f"{n}={draw(values)}" for n in names]
    spec = kind + (f"@{at}" if at is not None else "")
    return spec + (":" + ",".join(parts) if parts else "")


@SETTINGS
@given(text=near_valid())
def test_near_valid_specs(hw: HwConfig, codec: Codec, text: str) -> None:
    _outcome(fl.parse_fault, codec, text, hw)


yaml_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(NUMBERS + WORDS),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


@SETTINGS
@given(
    kind=st.one_of(st.sampled_from(list(fl.FAULT_KINDS)), st.text(max_size=6), st.integers()),
    at_s=yaml_values,
    args=st.dictionaries(st.sampled_from(ARG_NAMES), yaml_values, max_size=4),
)
def test_yaml_specs(hw: HwConfig, codec: Codec, kind: Any, at_s: Any, args: dict) -> None:
    # The YAML loader hands over typed values (not strings): the same bounds apply.
    spec = FaultSpec(kind=kind, at_s=at_s, args=args)
    _outcome(lambda: fl.resolve_faults((spec,), hw)[0], codec)


def test_bounds_are_reported_with_the_argument_name(hw: HwConfig) -> None:
    for text, needle in (
        ("push@1:torque=10001", "push torque: expected a finite number with |x| ≤ 10000 N·m"),
        ("push@1:duration=11", "push duration: expected a finite number > 0 and ≤ 10 s"),
        ("latency@1:ms=1001", "latency ms: expected a finite number > 0 and ≤ 1000 ms"),
        ("drop@1:duration=86401", "drop duration: expected a finite number > 0 and ≤ 86400 s"),
        ("spoof@1:current=-1001", "spoof current: expected a finite number with |x| ≤ 1000 A"),
        ("drop@86401", "expected a time ≥ 0 s and ≤ 86400 s"),
    ):
        with pytest.raises(UsageError, match=None) as err:
            fl.parse_fault(text, hw)
        assert needle in str(err.value)
    # at the bounds: accepted
    assert fl.parse_fault("push@86400:torque=-10000,duration=10", hw).args["torque"] == -10000.0
    assert fl.parse_fault("latency@0:ms=1000", hw).args["ms"] == 1000.0
