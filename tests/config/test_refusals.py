"""Bad hardware YAML: each class refused by both CLIs with the same one line, exit 2.

Every case is a copy of hw_config/ballbot.yaml with one defect (or a file that is not a
YAML text at all); ``refused_by_both`` checks exit 2, one identical stderr line from
``ballbot-plan`` and ``ballbot-rt``, nothing written. The line must name the key (or say
what is wrong with the file).
"""

from __future__ import annotations

import os
from collections.abc import Callable

import pytest

from ballbot_rt.app.robot import load_robot_config
from ballbot_rt.config import (
    MAX_CONFIG_BYTES,
    MAX_YAML_DEPTH,
    MAX_YAML_NODES,
)
from ballbot_rt.errors import ConfigError

from ..conftest import HW_YAML
from .helpers import refused_by_both, run_under_memory_limit, write_yaml

GOOD = HW_YAML.read_text(encoding="utf-8")


def sub(old: str, new: str) -> Callable[[str], str]:
    def f(text: str) -> str:
        assert old in text, old
        return text.replace(old, new, 1)

    return f


def append(extra: str) -> Callable[[str], str]:
    return lambda text: text + extra


BILLION_LAUGHS = (
    "sim:\n  faults:\n  - kind: push\n    args:\n"
    + "      a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n"
    + "".join(f"      a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]\n" for i in range(1, 9))
)

# name → (make the bad text from the good one, what the line must contain)
CASES: dict[str, tuple[Callable[[str], str | bytes], str]] = {
    # numbers: finite, in range, of the right type
    "infinite threshold": (
        sub("tilt_limit_deg: 12.0", "tilt_limit_deg: .inf"),
        "safety.tilt_limit_deg",
    ),
    "NaN threshold": (
        sub("tilt_rate_limit_dps: 60.0", "tilt_rate_limit_dps: .nan"),
        "safety.tilt_rate_limit_dps",
    ),
    "infinite torque_per_amp": (
        sub("torque_per_amp_nm: 2.5", "torque_per_amp_nm: .inf"),
        "limits.torque_per_amp_nm",
    ),
    "huge torque_per_amp": (
        sub("torque_per_amp_nm: 2.5", "torque_per_amp_nm: 1.0e+300"),
        "limits.torque_per_amp_nm",
    ),
    "overflowing float": (
        sub("max_speed_mps: 1.0", "max_speed_mps: 1.0e+999"),
        "limits.max_speed_mps",
    ),
    "infinite integral limit": (
        sub("integral_limit: 10.0", "integral_limit: .inf"),
        "control.balance.integral_limit",
    ),
    "5000-digit integer": (
        sub("sensor_timeout_cycles: 5", "sensor_timeout_cycles: " + "9" * 5000),
        "safety.sensor_timeout_cycles",
    ),
    "string for a number": (sub("rate_hz: 500.0", "rate_hz: fast"), "control.rate_hz"),
    "binary for a string": (sub("channel: can0", "channel: !!binary aGVsbG8="), "can.channel"),
    "rate too low": (sub("rate_hz: 500.0", "rate_hz: 1.0"), "control.rate_hz"),
    "body mass absurd": (sub("m_body_kg: 51.663", "m_body_kg: 1.0e+30"), "model.m_body_kg"),
    "no gravity": (sub("g_mps2: 9.81", "g_mps2: 0.0"), "model.g_mps2"),
    "huge simulator substeps": (sub("substeps: 4", "substeps: 1000000000"), "sim.substeps"),
    "huge IMU latency buffer": (
        sub("imu_latency_cycles: 0", "imu_latency_cycles: 1000000000"),
        "sim.imu_latency_cycles",
    ),
    "initial tilt out of range": (
        sub("initial_tilt_deg: [0.0, 0.0]", "initial_tilt_deg: [1000.0, 0.0]"),
        "sim.initial_tilt_deg[0]",
    ),
    "unknown plant backend": (sub("plant: planar", "plant: bullet"), "sim.plant"),
    "floor friction of 2 numbers": (
        sub("floor_friction: [1.0, 0.01, 0.0]", "floor_friction: [1.0, 0.01]"),
        "sim.floor_friction",
    ),
    "no sliding friction": (
        sub("floor_friction: [1.0, 0.01, 0.0]", "floor_friction: [0.0, 0.01, 0.0]"),
        "sim.floor_friction",
    ),
    "negative contact time constant": (
        sub("contact_solref: [0.001, 1.0]", "contact_solref: [-0.001, 1.0]"),
        "sim.contact_solref[0]",
    ),
    "contact impedance d_min above d_max": (
        sub("contact_solimp: [0.99, 0.999, 0.0001]", "contact_solimp: [0.999, 0.99, 0.0001]"),
        "sim.contact_solimp",
    ),
    "zero MuJoCo steps per period": (
        sub("mujoco_substeps: 4 ", "mujoco_substeps: 0 "),
        "sim.mujoco_substeps",
    ),
    "infinite fault argument": (
        sub("faults: []", "faults: [{kind: push, args: {torque: .inf}}]"),
        "sim.faults[0].args.torque",
    ),
    "date as fault argument": (
        sub("faults: []", "faults: [{kind: push, args: {at: 2001-01-01}}]"),
        "sim.faults[0].args.at",
    ),
    # gains: signs and the closed loop of the design model
    "negative inner gain": (sub("    kp: 1158.8", "    kp: -1158.8"), "control.balance.kp"),
    "negative outer derivative gain": (sub("kd: 0.02012", "kd: -0.02012"), "control.tracking.kd"),
    "unstable: inner gain too low": (sub("    kp: 1158.8", "    kp: 10.0"), "do not stabilise"),
    "unstable: outer gain too high": (sub("kp: 0.021418", "kp: 5.0"), "do not stabilise"),
    "unstable: no tilt damping": (sub("kd: 543.44", "kd: 0.0"), "do not stabilise"),
    # safety thresholds bounded by physics
    "sensor timeout of millions of cycles": (
        sub("sensor_timeout_cycles: 5", "sensor_timeout_cycles: 5000000"),
        "safety.sensor_timeout_cycles",
    ),
    "stale window 200 ms": (
        sub("stale_limit_cycles: 5", "stale_limit_cycles: 100"),
        "safety.stale_limit_cycles",
    ),
    "overruns in a row 1 s": (
        sub("overrun_in_a_row: 5", "overrun_in_a_row: 500"),
        "safety.overrun_in_a_row",
    ),
    "overrun rate every cycle": (
        sub("overrun_per_second: 50", "overrun_per_second: 500"),
        "safety.overrun_per_second",
    ),
    "heartbeat timeout of an hour": (
        sub("heartbeat_timeout_s: 0.5", "heartbeat_timeout_s: 3600"),
        "safety.heartbeat_timeout_s",
    ),
    "drive watchdog 10 s": (sub("watchdog_s: 0.05", "watchdog_s: 10.0"), "drive.watchdog_s"),
    "tilt limit beyond the IMU range": (
        sub("tilt_limit_deg: 12.0", "tilt_limit_deg: 40.0"),
        "safety.tilt_limit_deg",
    ),
    "IMU rate range beyond the wire": (
        sub("sensor_max_rate_dps: 300.0", "sensor_max_rate_dps: 400.0"),
        "safety.sensor_max_rate_dps",
    ),
    "arming window beyond the tilt limit": (
        sub("arm_upright_deg: 2.0", "arm_upright_deg: 20.0"),
        "safety.arm_upright_deg",
    ),
    "quiet hold that breaks the joint away": (
        sub("hold_nm: 4.2 ", "hold_nm: 5.0 "),
        "control.quiet.hold_nm",
    ),
    "quiet walk-back band beyond its exit band": (
        sub("exit_band_m: 0.0045", "exit_band_m: 0.001"),
        "control.quiet.band_m",
    ),
    "quiet brake larger than the hold": (
        sub("brake_nm: 0.3 ", "brake_nm: 4.3 "),
        "control.quiet.brake_nm",
    ),
    "quiet push reset above its trigger": (
        sub("reset_radps: 2.5e-4", "reset_radps: 7.0e-4"),
        "control.quiet.reset_radps",
    ),
    "arm hold beyond arm timeout": (
        sub("arm_hold_s: 0.2", "arm_hold_s: 10.0"),
        "safety.arm_hold_s",
    ),
    "CRC budget a million": (
        sub("crc_error_budget: 10", "crc_error_budget: 1000000"),
        "safety.crc_error_budget",
    ),
    "tracking error a kilometre": (
        sub("max_tracking_error_m: 0.25", "max_tracking_error_m: 1000.0"),
        "safety.max_tracking_error_m",
    ),
    "heartbeat period beyond its timeout": (
        sub("heartbeat_period_s: 0.1", "heartbeat_period_s: 0.9"),
        "can.heartbeat_period_s",
    ),
    "current lag of a second": (
        sub("current_lag_s: 0.0005", "current_lag_s: 1.0"),
        "drive.current_lag_s",
    ),
    # bus load
    "10 kbit/s bus": (sub("bitrate: 1000000", "bitrate: 10000"), "bus load"),
    "5 kHz loop on 1 Mbit/s": (  # (a 0.2 ms period: the command delay is one cycle)
        lambda t: sub("command_delay_s: 0.0005", "command_delay_s: cycle")(
            sub("rate_hz: 500.0", "rate_hz: 5000.0")(t)
        ),
        "bus load",
    ),
    "command delay beyond one period": (
        sub("command_delay_s: 0.0005", "command_delay_s: 0.0025"),
        "sim.command_delay_s: expected 0 ≤ d ≤ the control period 0.002 s",
    ),
    "negative command delay": (
        sub("command_delay_s: 0.0005", "command_delay_s: -0.0001"),
        "sim.command_delay_s: expected 0 ≤ d",
    ),
    "command delay neither a number nor cycle": (
        sub("command_delay_s: 0.0005", "command_delay_s: period"),
        "sim.command_delay_s: expected a number of seconds or 'cycle', got 'period'",
    ),
    "command delay true": (
        sub("command_delay_s: 0.0005", "command_delay_s: true"),
        "sim.command_delay_s: expected a number of seconds",
    ),
    "command delay infinite": (
        sub("command_delay_s: 0.0005", "command_delay_s: .inf"),
        "sim.command_delay_s: expected a finite number",
    ),
    "heartbeats at 1 kHz on 800 kbit/s": (
        lambda t: sub("bitrate: 1000000", "bitrate: 800000")(
            sub("heartbeat_period_s: 0.1", "heartbeat_period_s: 0.001")(t)
        ),
        "bus load",
    ),
    # keys
    "duplicate section": (
        append(
            "limits:\n  max_tilt_deg: 5.0\n  max_current_a: 200.0\n  torque_per_amp_nm: 2.5\n  max_speed_mps: 1.0\n"
        ),
        "limits: duplicate key",
    ),
    "duplicate key": (
        sub("  max_current_a: 20.0", "  max_current_a: 20.0\n  max_current_a: 200.0"),
        "limits.max_current_a: duplicate key",
    ),
    "null key": (
        sub("  max_speed_mps: 1.0", "  max_speed_mps: 1.0\n  ~: 1.0"),
        "keys must be strings",
    ),
    "integer key": (
        sub("  max_speed_mps: 1.0", "  max_speed_mps: 1.0\n  1: 1.0"),
        "keys must be strings",
    ),
    "boolean key": (
        sub("  max_speed_mps: 1.0", "  max_speed_mps: 1.0\n  yes: 1.0"),
        "keys must be strings",
    ),
    "list as key": (
        sub("  max_speed_mps: 1.0", "  max_speed_mps: 1.0\n  ? [a, b]\n  : 1.0"),
        "keys must be strings",
    ),
    "merge key": (sub("drive:\n", "drive:\n  <<: {watchdog_s: 0.05}\n"), "merge keys"),
    "unknown key": (
        sub("  max_speed_mps: 1.0", "  max_speed_mps: 1.0\n  max_sped: 2.0"),
        "limits.max_sped",
    ),
    # structure and resources
    "deep flow nesting": (
        sub("faults: []", "faults: " + "[" * 100 + "]" * 100),
        f"nested deeper than {MAX_YAML_DEPTH}",
    ),
    "deep block nesting": (
        sub(
            "faults: []",
            "faults:\n"
            + "".join("  " * (i + 2) + f"k{i}:\n" for i in range(40))
            + "  " * 42
            + "v: 1",
        ),
        f"nested deeper than {MAX_YAML_DEPTH}",
    ),
    "alias bomb": (
        lambda text: text.replace("sim:\n", "sim_old:\n", 1).split("sim_old:")[0] + BILLION_LAUGHS,
        f"more than {MAX_YAML_NODES} nodes",
    ),
    "recursive alias": (
        sub("initial_tilt_deg: [0.0, 0.0]", "initial_tilt_deg: &a [0.0, *a]"),
        "recursive alias",
    ),
    "not YAML": (sub("model:", "model: [unclosed"), "not valid YAML"),
    "a list, not a mapping": (lambda text: "- a\n- b\n", "expected a mapping"),
    "empty file": (lambda text: "", "expected a mapping"),
    "not UTF-8": (
        lambda text: text.encode("utf-8").replace(b"Table I", b"Tabl\xe9 I", 1),
        "not UTF-8",
    ),
    "binary file": (lambda text: b"\x7fELF\x02\x01\x01\x00" + bytes(range(256)) * 4, "binary data"),
    "UTF-16 file": (lambda text: text.encode("utf-16"), "hw.yaml"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_yaml_refused_by_both_clis(case, tmp_path, capsys) -> None:
    make, needle = CASES[case]
    hw = write_yaml(tmp_path, make(GOOD))
    line = refused_by_both(hw, tmp_path, capsys)
    assert needle in line and "hw.yaml" in line, line


def test_the_cases_are_distinct_and_the_good_file_loads(tmp_path) -> None:
    assert load_robot_config(write_yaml(tmp_path, GOOD)).control.rate_hz == 500.0
    texts = {str(make(GOOD)) for make, _ in CASES.values()}
    assert len(texts) == len(CASES) and GOOD not in texts


def test_not_a_regular_file(tmp_path, capsys) -> None:
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)  # opening it for reading must not hang
    assert "not a regular file" in refused_by_both(fifo, tmp_path, capsys)


def test_a_directory(tmp_path, capsys) -> None:
    d = tmp_path / "dir.yaml"
    d.mkdir()
    assert "not a regular file" in refused_by_both(d, tmp_path, capsys)


def test_missing_dbc(tmp_path, capsys) -> None:
    hw = write_yaml(tmp_path, GOOD.replace("dbc: ballbot.dbc", "dbc: nope.dbc", 1))
    assert "can.dbc" in refused_by_both(hw, tmp_path, capsys)


def test_large_file_refused_by_its_size(tmp_path) -> None:
    hw = write_yaml(tmp_path, GOOD)
    with open(hw, "a", encoding="utf-8") as f:
        f.write("#" * MAX_CONFIG_BYTES)
    with pytest.raises(ConfigError, match="larger than"):
        load_robot_config(hw)


def test_error_values_are_shortened(tmp_path) -> None:
    hw = write_yaml(tmp_path, GOOD.replace("rate_hz: 500.0", "rate_hz: " + "x" * 10_000, 1))
    with pytest.raises(ConfigError) as exc:
        load_robot_config(hw)
    assert len(str(exc.value)) < len(str(hw)) + 120


def test_resource_cases_are_refused_before_allocating(tmp_path) -> None:
    """Under a 1 GiB address-space limit: device files, a 10 GiB file, bombs, huge numbers."""
    bomb = write_yaml(tmp_path, CASES["alias bomb"][0](GOOD), "bomb.yaml")
    deep = write_yaml(tmp_path, GOOD.replace("faults: []", "faults: " + "[" * 100_000), "deep.yaml")
    digits = write_yaml(tmp_path, GOOD.replace("seed: 1", "seed: " + "9" * 200_000), "digits.yaml")
    huge = write_yaml(tmp_path, GOOD, "huge.yaml")
    os.truncate(huge, 10 * 1024**3)  # sparse: 10 GiB claimed, nothing on disk
    cases = {
        "/dev/zero": "not a regular file",
        "/dev/urandom": "not a regular file",
        str(bomb): "nodes once aliases are expanded",
        str(deep): "nest",  # libyaml stops at 1000 levels itself; the loader at 16
        str(digits): "an integer of 200000 characters",
        str(huge): "larger than",
    }
    out = tmp_path / "out.npz"
    calls = []
    for hw in cases:
        calls.append(("plan", ["static", "--to", "1,1", "--hw", hw, "--out", str(out)]))
        calls.append(("rt", ["balance", "--sim", "--lockstep", "--duration", "1", "--hw", hw,
                             "--log-dir", str(tmp_path / "logs"), "--quiet"]))  # fmt: skip
    results = run_under_memory_limit(calls)
    for i, (hw, needle) in enumerate(cases.items()):
        (code_p, err_p), (code_r, err_r) = results[2 * i], results[2 * i + 1]
        assert code_p == code_r == 2, (hw, err_p, err_r)
        assert err_p == err_r and err_p.count("\n") == 1 and needle in err_p and hw in err_p
    assert not out.exists() and not (tmp_path / "logs").exists()
