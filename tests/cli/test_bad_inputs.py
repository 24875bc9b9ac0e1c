"""Bad input to both programs and damaged run dirs: exit 2, exactly one stderr line naming
the problem, nothing written (issue 9, "≥ 60 bad inputs"; the config and plan cases live
with the loaders' tests). Everything here runs in-process through the real ``main``.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.cli import plan as plan_cli
from ballbot_rt.cli import rt as rt_cli

REPO = Path(__file__).resolve().parents[2]
PLAN = str(REPO / "plans" / "1m_diag.npz")


def call(main: Callable[[list[str]], int], argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's usage errors (exit 2, one line)
        return int(exc.code or 0)


def snapshot(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


def assert_refused(capsys, main, argv: list[str], needle: str, watched: Path) -> str:
    before = snapshot(watched)
    code = call(main, argv)
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert code == 2, (argv, err)
    assert len(lines) == 1 and len(lines[0]) <= 1010, err  # "error: " + at most 1000
    assert needle in lines[0], (needle, lines[0])
    assert "Traceback" not in err and "internal error" not in err
    assert snapshot(watched) == before  # nothing written (no run dir, no temp file)
    return out


# --- ballbot-rt run / balance / check / sim arguments ------------------------------------------

RUN = ["run", "--plan", PLAN, "--sim", "--lockstep", "--quiet"]
BAL = ["balance", "--sim", "--lockstep", "--quiet"]
LONG = "x" * 300

RT_CASES: dict[str, tuple[list[str], str]] = {
    "seed negative": ([*RUN, "--seed", "-1"], "--seed: expected a seed ≥ 0 and < 2**32"),
    "seed 2**32": ([*RUN, "--seed", str(2**32)], "< 2**32"),
    "seed not an integer": ([*BAL, "--seed", "1.5"], "--seed: expected an integer seed"),
    "hold huge": ([*RUN, "--hold", "1e12"], "--hold: expected a number in [0, 600] s"),
    "hold nan": ([*RUN, "--hold", "nan"], "--hold"),
    "hold negative exponent": ([*RUN, "--hold", "-1e3"], "--hold: expected a number in [0, 600]"),
    "settle beyond bound": ([*RUN, "--settle", "601"], "--settle: expected a number in [0, 600]"),
    "settle inf": ([*RUN, "--settle", "inf"], "--settle"),
    "balance duration huge": ([*BAL, "--duration", "1e9"], "--duration: expected a positive"),
    "balance duration negative": ([*BAL, "--duration", "-5"], "≤ 1800 s"),
    "lockstep timeout zero": ([*BAL, "--lockstep-timeout", "0"], "--lockstep-timeout"),
    "lockstep timeout huge": ([*BAL, "--lockstep-timeout", "1e6"], "≤ 60 s"),
    "rt priority 0": ([*BAL, "--rt-priority", "0"], "--rt-priority: expected a SCHED_FIFO"),
    "rt priority 100": ([*BAL, "--rt-priority", "100"], "1..99"),
    "cpu negative": ([*BAL, "--cpu", "-1"], "--cpu: expected CPU numbers 0..1023"),
    "cpu too big": ([*BAL, "--cpu", "5000"], "--cpu"),
    "cpu junk": ([*BAL, "--cpu", "1,x"], "--cpu"),
    "name with slash": ([*BAL, "--name", "a/b"], "--name: expected 1–64 letters"),
    "name dot-dot": ([*BAL, "--name", ".."], "--name"),
    "name hidden": ([*BAL, "--name", ".x"], "--name"),
    "name control char": ([*BAL, "--name", "a\x1b[2Jb"], "--name"),
    "name newline": ([*BAL, "--name", "a\nb"], "--name"),
    "name 300 chars": ([*BAL, "--name", LONG], "--name"),
    "name empty": ([*BAL, "--name", ""], "--name"),
    "push torque huge": ([*BAL, "--fault", "push@1:torque=1e9"], "push torque: expected a finite"),
    "push torque negative huge": ([*BAL, "--fault", "push@1:torque=-2e4"], "|x| ≤ 10000 N·m"),
    "push duration long": ([*BAL, "--fault", "push@1:duration=100"], "push duration"),
    "latency ms huge": ([*BAL, "--fault", "latency@1:ms=1e6"], "latency ms: expected"),
    "fault time huge": ([*BAL, "--fault", "drop@1e9"], "≤ 86400 s"),
    "fault duration huge": ([*BAL, "--fault", "drop@1:duration=1e9"], "drop duration"),
    "spoof current huge": ([*BAL, "--fault", "spoof@1:current=1e6"], "spoof current"),
    "flood count huge": ([*BAL, "--fault", "flood@1:count=1e9"], "flood count"),
    "flood count digits": ([*BAL, "--fault", "flood@1:count=" + "9" * 5000], "flood count"),
    "stall ms huge": ([*BAL, "--fault", "stall@1:ms=1e9"], "0 < X ≤ 1000"),
    "stall every zero": ([*BAL, "--fault", "stall@1:ms=1,every=0"], "1 ≤ N ≤ 1000000"),
    "fault spec 10k chars": ([*BAL, "--fault", "drop@1:" + "a" * 10000], "expected ARG=VALUE"),
    "stall spec 10k chars": ([*BAL, "--fault", "stall@1:" + "a" * 10000], "stall@"),
    "unknown option": ([*BAL, "--speed", "3"], "unrecognized arguments"),
    "check duration huge": (["check", "--sim", "--duration", "1e9"], "--duration"),
    "check duration negative": (["check", "--sim", "--duration", "-1"], "≤ 600 s"),
    "sim duration huge": (["sim", "--lockstep", "--duration", "1e300"], "≤ 604800 s"),
    "sim seed 2**32": (["sim", "--seed", str(2**32)], "< 2**32"),
    "sim push huge": (["sim", "--fault", "push@1:torque=-1e5"], "push torque"),
    "live port huge": ([*BAL, "--live", "70000"], "--live: expected a port 0..65535"),
    "live port negative": ([*RUN, "--live", "-1"], "--live"),
    "live port text": ([*BAL, "--live", "abc"], "--live: expected [ADDR:]PORT"),
    "live address without port": ([*BAL, "--live", "localhost:"], "--live: expected [ADDR:]PORT"),
    "live port without address": ([*BAL, "--live", ":8765"], "--live: expected ADDR:PORT"),
    "live 10k chars": ([*BAL, "--live", "1" * 10000], "--live: expected [ADDR:]PORT"),
    "live-host without live": ([*BAL, "--live-host", "0.0.0.0"], "--live-host needs --live"),
    "live-host with a space": ([*BAL, "--live", "--live-host", "a b"], "--live-host: expected"),
    "live and live-host disagree": (
        [*BAL, "--live", "127.0.0.1:9", "--live-host", "0.0.0.0"],
        "disagree",
    ),
}


@pytest.mark.parametrize("case", sorted(RT_CASES))
def test_ballbot_rt_bad_arguments(case: str, capsys, tmp_path: Path) -> None:
    argv, needle = RT_CASES[case]
    if argv[0] in ("run", "balance"):
        argv = [*argv, "--log-dir", str(tmp_path / "runs")]
    assert_refused(capsys, rt_cli.main, argv, needle, tmp_path)
    assert not (tmp_path / "runs").exists()


def test_long_fault_spec_is_shortened_in_the_message(capsys, tmp_path: Path) -> None:
    argv = [*BAL, "--log-dir", str(tmp_path), "--fault", "drop@1:" + "a" * 10000]
    assert_refused(capsys, rt_cli.main, argv, "…", tmp_path)


# --- --log-dir --------------------------------------------------------------------------------


def test_log_dir_that_is_a_file(capsys, tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    argv = [*BAL, "--log-dir", str(f)]
    assert_refused(capsys, rt_cli.main, argv, f"--log-dir {f}: not a directory", tmp_path)


def test_log_dir_under_a_file(capsys, tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    argv = [*RUN, "--log-dir", str(f / "runs" / "deeper")]
    assert_refused(capsys, rt_cli.main, argv, f"{f} is a file, not a directory", tmp_path)


def test_log_dir_with_a_nul_byte(capsys, tmp_path: Path) -> None:
    argv = [*BAL, "--log-dir", str(tmp_path / "a\x00b")]
    assert_refused(capsys, rt_cli.main, argv, "--log-dir", tmp_path)


def test_balance_longer_than_the_telemetry_bound_at_a_high_rate(
    capsys, tmp_path: Path, hw, monkeypatch
) -> None:
    # The per-argument bounds hold at 500 Hz; the whole run is checked at the configured rate.
    from ..runtime.conftest import tweak

    fast = tweak(hw, control={"rate_hz": 5000.0})
    monkeypatch.setattr("ballbot_rt.cli.run_cmd.load_robot_config", lambda _path: fast)
    argv = [*BAL, "--duration", "1800", "--log-dir", str(tmp_path / "runs")]
    assert_refused(capsys, rt_cli.main, argv, "MiB of telemetry, more than the 256 MiB", tmp_path)


def test_timeout_too_long_for_the_wrapping_drive_position(
    capsys, tmp_path: Path, hw, monkeypatch
) -> None:
    """The drives' 12-bit Position wraps every 4096 counts (docs/DESIGN.md §4.5): a YAML that
    lets the fastest plausible ball turn half of it between two fresh samples is refused
    before the bus opens — one line, exit 2, no run dir."""
    from ..runtime.conftest import tweak

    slow = tweak(hw, safety={"sensor_timeout_cycles": 13})  # 30 rad/s · 14 / 500 Hz > π/4
    monkeypatch.setattr("ballbot_rt.cli.run_cmd.load_robot_config", lambda _path: slow)
    argv = [*BAL, "--duration", "1", "--log-dir", str(tmp_path / "runs")]
    assert_refused(
        capsys, rt_cli.main, argv, "safety.sensor_timeout_cycles: the drives' Position", tmp_path
    )


# --- ballbot-plan ------------------------------------------------------------------------------

PLAN_CASES: dict[str, tuple[list[str], str]] = {
    "goal negative and far": (
        ["static", "--to", "-1e3,0"],
        "--to: expected X,Y with every |value|",
    ),
    "goal far": (["static", "--to", "1e9,0"], "≤ 100"),
    "goal inf": (["static", "--to", "-inf,0"], "finite"),
    "goal 1000 numbers": (["static", "--to", ",".join(["1"] * 1000)], "--to"),
    "start 3 numbers": (["static", "--to", "1,1", "--from", "-1,2,3"], "--from: expected X,Y"),
    "tf huge": (["static", "--to", "1,1", "--tf", "1e9"], "--tf: expected a positive number ≤ 300"),
    "tf zero": (["static", "--to", "1,1", "--tf", "0"], "positive"),
    "tf negative exponent": (["static", "--to", "1,1", "--tf", "-1e-3"], "positive"),
    "via too fast": (["waypoints", "--via", "0.5,0.5,-1e3,0", "--to", "1,1"], "|VX|, |VY| ≤ 10"),
    "via far": (["waypoints", "--via", "-500,0,0,0", "--to", "1,1"], "|X|, |Y| ≤ 100 m"),
}


@pytest.mark.parametrize("case", sorted(PLAN_CASES))
def test_ballbot_plan_bad_arguments(case: str, capsys, tmp_path: Path) -> None:
    argv, needle = PLAN_CASES[case]
    assert_refused(
        capsys, plan_cli.main, [*argv, "--out", str(tmp_path / "p.npz")], needle, tmp_path
    )


def test_plan_out_under_a_file(capsys, tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    argv = ["static", "--to", "-1,0", "--out", str(f / "p.npz")]
    assert_refused(capsys, plan_cli.main, argv, "does not exist", tmp_path)


# --- report on damaged run dirs ------------------------------------------------------------


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> Path:
    """One real (short) run dir; each test damages a copy."""
    logs = tmp_path_factory.mktemp("good")
    argv = [*BAL, "--duration", "0.3", "--log-dir", str(logs), "--name", "good"]
    assert rt_cli.main(argv) == 0
    (run_dir,) = logs.iterdir()
    return run_dir


def _summary(d: Path, change: Callable[[dict], object], *, replace: bool = False) -> None:
    """summary.json changed in place by ``change`` (or replaced by its result)."""
    s = json.loads((d / "summary.json").read_text())
    new = change(s)
    (d / "summary.json").write_text(json.dumps(new if replace else s))


def _telemetry(d: Path, change: Callable[[dict], None]) -> None:
    with np.load(d / "telemetry.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    np.savez(d / "telemetry.npz", **arrays)


def _truncate(p: Path, keep: float) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * keep)])


def _billion_rows(d: Path) -> None:
    """A valid zip whose t.npy header claims 10**9 rows (8 GB) but holds 8 bytes."""
    header = io.BytesIO()  # written by hand: numpy would never write such a header
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": (10**9,)}
    )
    path = d / "telemetry.npz"
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist() if n != "t.npy"}
    with zipfile.ZipFile(path, "w") as zf:
        for n, data in members.items():
            zf.writestr(n, data)
        zf.writestr("t.npy", header.getvalue() + bytes(8))


def _untokenizable_header(d: Path) -> None:
    """t.npy's header text holds an unterminated string: numpy's parser raises TokenError."""
    text = b"{'descr': '<f8', 'fortran_order': False, 'shape': (3,), " + b"'" * 3 + b"}"
    text += b" " * (117 - len(text) - 10) + b"\n"
    npy = b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text + bytes(24)
    path = d / "telemetry.npz"
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist() if n != "t.npy"}
    with zipfile.ZipFile(path, "w") as zf:
        for n, data in members.items():
            zf.writestr(n, data)
        zf.writestr("t.npy", npy)


def _nested(d: Path) -> None:
    (d / "summary.json").write_text("[" * 100_000 + "]" * 100_000)


def _remove(name: str) -> Callable[[Path], None]:
    return lambda d: (d / name).unlink()


REPORT_CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    "no summary": (_remove("summary.json"), "no summary.json"),
    "no telemetry": (_remove("telemetry.npz"), "no telemetry.npz"),
    "empty dir": (lambda d: [p.unlink() for p in d.iterdir()], "no summary.json"),
    "summary not JSON": (lambda d: (d / "summary.json").write_text("{oops"), "unreadable summary"),
    "summary not UTF-8": (lambda d: (d / "summary.json").write_bytes(b"\xff\xfe{}"), "unreadable"),
    "summary empty": (lambda d: (d / "summary.json").write_text(""), "unreadable summary"),
    "summary a list": (
        lambda d: _summary(d, lambda s: [s], replace=True),
        "expected a JSON object, got list",
    ),
    "summary wrong schema": (lambda d: _summary(d, lambda s: s.update(schema="v9")), "schema 'v9'"),
    "summary missing key": (lambda d: _summary(d, lambda s: s.pop("cycles")), "missing 'cycles'"),
    "summary wrong type": (lambda d: _summary(d, lambda s: s.update(cycles="many")), "cycles"),
    "summary bool as number": (
        lambda d: _summary(d, lambda s: s.update(duration_s=True)),
        "duration_s",
    ),
    "summary fault reason": (
        lambda d: _summary(d, lambda s: s.update(fault={"reason": 5, "cycle": 1})),
        "fault.reason",
    ),
    "summary timing": (lambda d: _summary(d, lambda s: s.update(timing_us={})), "timing_us"),
    "summary deeply nested": (_nested, "unreadable summary"),
    "telemetry truncated": (lambda d: _truncate(d / "telemetry.npz", 0.5), "unreadable telemetry"),
    "telemetry empty": (lambda d: _truncate(d / "telemetry.npz", 0.0), "unreadable telemetry"),
    "telemetry not a zip": (lambda d: (d / "telemetry.npz").write_text("hello"), "unreadable"),
    "telemetry missing column": (
        lambda d: _telemetry(d, lambda a: a.pop("phi")),
        "missing column 'phi'",
    ),
    "telemetry wrong shape": (
        lambda d: _telemetry(d, lambda a: a.update(phi=a["phi"][:, 0])),
        "column 'phi': shape",
    ),
    "telemetry bad state": (
        lambda d: _telemetry(d, lambda a: a["state"].__setitem__(0, 99)),
        "values are not a State",
    ),
    "telemetry text column": (
        lambda d: _telemetry(d, lambda a: a.update(t=np.array(["a"] * len(a["t"])))),
        "column 't': not numbers",
    ),
    "telemetry billion-row header": (_billion_rows, "header claims (1000000000,)"),
    "telemetry header not parseable": (_untokenizable_header, "not a valid .npy header"),
    "telemetry meta not JSON": (
        lambda d: _telemetry(d, lambda a: a.update(meta=np.array("{nope"))),
        "unreadable telemetry",
    ),
    "telemetry meta rate": (
        lambda d: _telemetry(d, lambda a: a.update(meta=np.array('{"rate_hz": -5}'))),
        "meta.rate_hz",
    ),
}


@pytest.mark.parametrize("case", sorted(REPORT_CASES))
@pytest.mark.parametrize("plot", [False, True], ids=["text", "plot"])
def test_report_on_a_damaged_run_dir(case, plot, good_run, capsys, tmp_path: Path) -> None:
    damage, needle = REPORT_CASES[case]
    d = tmp_path / "run"
    shutil.copytree(good_run, d)
    damage(d)
    png = tmp_path / "fig.png"
    argv = ["report", str(d), *(["--plot", str(png)] if plot else [])]
    assert_refused(capsys, rt_cli.main, argv, needle, tmp_path)
    assert not png.exists()


def test_report_on_an_intact_run_dir_still_works(good_run, capsys) -> None:
    # (--plot of an intact run dir: tests/cli/test_rt_cli.py)
    assert rt_cli.main(["report", str(good_run)]) == 0
    assert "completed" in capsys.readouterr().out
    assert rt_cli.main(["report", str(good_run), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["end"] == "completed"


REPORT_ARG_CASES: dict[str, tuple[Callable[[Path, Path], list[str]], str]] = {
    "run dir is a file": (lambda run, tmp: [str(run / "summary.json")], "not a run directory"),
    "plot dir missing": (
        lambda run, tmp: [str(run), "--plot", str(tmp / "no" / "f.png")],
        "does not exist",
    ),
    "plot is a directory": (lambda run, tmp: [str(run), "--plot", str(tmp)], "is a directory"),
}


@pytest.mark.parametrize("case", sorted(REPORT_ARG_CASES))
def test_report_bad_arguments(case, good_run, capsys, tmp_path: Path) -> None:
    make, needle = REPORT_ARG_CASES[case]
    assert_refused(capsys, rt_cli.main, ["report", *make(good_run, tmp_path)], needle, tmp_path)


def test_damaged_telemetry_still_shows_the_summary(good_run, capsys, tmp_path: Path) -> None:
    d = tmp_path / "run"
    shutil.copytree(good_run, d)
    (d / "telemetry.npz").unlink()  # e.g. a run that exited 4 (disk full)
    out = assert_refused(capsys, rt_cli.main, ["report", str(d)], "no telemetry.npz", tmp_path)
    assert "completed" in out  # the partial report: what summary.json says


def test_a_live_port_in_use_is_refused_before_anything_starts(capsys, tmp_path: Path) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        argv = [*BAL, "--duration", "0.5", "--live", str(port), "--log-dir", str(tmp_path / "r")]
        assert_refused(
            capsys, rt_cli.main, argv, f"--live: cannot listen on 127.0.0.1:{port}", tmp_path
        )
