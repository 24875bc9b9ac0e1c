"""``ballbot-rt replay`` through the real entry point (in-process): exit 0 identical with a
one-line summary, 1 a difference (first cycle and signal, ``--hw`` statistics, ``--plot``),
2 bad input — one stderr line, nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from ballbot_rt.cli.rt import main

REPO = Path(__file__).resolve().parents[2]
HW_YAML = REPO / "hw_config" / "ballbot.yaml"


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> Path:
    logs = tmp_path_factory.mktemp("replay_cli")
    code = main(["balance", "--sim", "--lockstep", "--duration", "1", "--log-dir", str(logs), "-q"])
    assert code == 0
    (run_dir,) = logs.iterdir()
    return run_dir


def test_identical_replay_prints_one_line(capsys, good_run) -> None:
    code, out, err = run_cli(capsys, "replay", str(good_run))
    assert code == 0, err
    (line,) = out.splitlines()
    cycles = json.loads((good_run / "summary.json").read_text())["cycles"]
    assert f"identical — {cycles} cycles" in line and "frames compared" in line


def test_other_gain_reports_and_plots(capsys, good_run, tmp_path) -> None:
    text = HW_YAML.read_text(encoding="utf-8").replace("kd: 543.44", "kd: 650.0")
    other = tmp_path / "other.yaml"
    other.write_text(text, encoding="utf-8")
    shutil.copy(HW_YAML.parent / "ballbot.dbc", tmp_path / "ballbot.dbc")
    png = tmp_path / "diff.png"
    code, out, err = run_cli(
        capsys, "replay", str(good_run), "--hw", str(other), "--plot", str(png)
    )
    assert code == 1, err
    first, stats, fig = out.splitlines()
    assert "differs at cycle" in first and "BALANCE" in first and "recorded" in first
    assert "max |ΔI| x" in stats and "cycles differ" in stats
    assert png.stat().st_size > 10_000 and str(png) in fig


def _copy(good_run: Path, tmp_path: Path) -> Path:
    d = tmp_path / "run"
    shutil.copytree(good_run, d)
    return d


def _truncate_mid_line(d: Path) -> None:
    data = (d / "can.log").read_bytes()
    (d / "can.log").write_bytes(data[: len(data) // 2 + 7])


def _truncate_lines(d: Path) -> None:
    lines = (d / "can.log").read_text().splitlines(keepends=True)
    (d / "can.log").write_text("".join(lines[: len(lines) // 2]))


def _garble(d: Path) -> None:
    lines = (d / "can.log").read_text().splitlines(keepends=True)
    lines[100] = "this is not a frame\n"
    (d / "can.log").write_text("".join(lines))


def _binary(d: Path) -> None:
    (d / "can.log").write_bytes(b"\xff\x00" * 100 + b"\n")


def _no_can_log(d: Path) -> None:
    (d / "can.log").unlink()


def _no_config(d: Path) -> None:
    (d / "config.yaml").unlink()


def _no_replay_section(d: Path) -> None:
    s = json.loads((d / "summary.json").read_text())
    del s["replay"]
    (d / "summary.json").write_text(json.dumps(s))


def _other_dbc(d: Path) -> None:
    s = json.loads((d / "summary.json").read_text())
    s["replay"]["dbc_sha256"] = "0" * 64
    (d / "summary.json").write_text(json.dumps(s))


def _other_log(d: Path) -> None:
    # another DBC's frames: every payload shifted by one (CRCs no longer match)
    out = []
    for line in (d / "can.log").read_text().splitlines(keepends=True):
        head, frame, rest = line.split(" ", 2)[0], *line.split(" ", 2)[1:]
        fid, _, tail = rest.partition("#")
        data, _, flag = tail.partition(" ")
        data = (data[2:] + data[:2]) if len(data) >= 4 else data
        out.append(f"{head} {frame} {fid}#{data} {flag}")
    (d / "can.log").write_text("".join(out))


def _rate_mismatch(d: Path) -> None:
    text = (d / "config.yaml").read_text().replace("rate_hz: 500.0", "rate_hz: 400.0")
    (d / "config.yaml").write_text(text)


def _huge_line(d: Path) -> None:
    with (d / "can.log").open("a") as fh:
        fh.write("(1.0) x 080#" + "00" * 1000 + " R\n")


DAMAGE = {
    "truncated mid-line": (_truncate_mid_line, "can.log"),
    "truncated at a line": (_truncate_lines, "truncated"),
    "garbled line": (_garble, "not a candump frame"),
    "binary": (_binary, "not a candump frame"),
    "huge line": (_huge_line, "too long"),
    "no can.log": (_no_can_log, "can.log"),
    "no config.yaml": (_no_config, "config.yaml"),
    "no replay section": (_no_replay_section, "replay"),
    "another DBC": (_other_dbc, "another DBC"),
    "another DBC's log": (_other_log, "not this run's log"),
    "another rate": (_rate_mismatch, "rate_hz"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_damaged_run_dir_is_one_line_exit_2(case, capsys, good_run, tmp_path) -> None:
    damage, needle = DAMAGE[case]
    d = _copy(good_run, tmp_path)
    damage(d)
    png = tmp_path / "fig.png"
    before = sorted(p.name for p in d.iterdir())
    code, out, err = run_cli(capsys, "replay", str(d), "--plot", str(png))
    assert code == 2, (out, err)
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    assert needle in err, err
    assert not png.exists() and sorted(p.name for p in d.iterdir()) == before


def test_missing_run_dir(capsys, tmp_path) -> None:
    code, _, err = run_cli(capsys, "replay", str(tmp_path / "nope"))
    assert code == 2 and len(err.splitlines()) == 1 and "not a run directory" in err


def test_hw_with_other_ids_is_refused(capsys, good_run, tmp_path) -> None:
    text = HW_YAML.read_text(encoding="utf-8")
    old = "    SYNC: 0x080"
    assert old in text
    other = tmp_path / "other.yaml"
    other.write_text(text.replace(old, "    SYNC: 0x090"), encoding="utf-8")
    shutil.copy(HW_YAML.parent / "ballbot.dbc", tmp_path / "ballbot.dbc")
    code, _, err = run_cli(capsys, "replay", str(good_run), "--hw", str(other))
    assert code == 2 and len(err.splitlines()) == 1 and "can.ids" in err, err


@pytest.mark.slow
def test_run_stopped_by_sigint_replays_identically(tmp_path) -> None:
    # The stop request is not on the wire: the replay requests it again before the first
    # STOP cycle the telemetry shows (docs/DESIGN.md §10.2).
    import signal
    import subprocess
    import sys
    import time

    exe = [sys.executable, "-m", "ballbot_rt.cli.rt"]
    proc = subprocess.Popen(
        [*exe, "balance", "--sim", "--lockstep", "--duration", "600", "--log-dir",
         str(tmp_path), "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    while not list(tmp_path.glob("*/can.log.tmp-*")) and proc.poll() is None:
        time.sleep(0.05)  # wait for the run, not for a time: the run dir's log exists
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 0
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["end"] == "SIGINT"
    done = subprocess.run([*exe, "replay", str(run_dir)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "identical" in done.stdout


def test_help(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["replay", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "RUN_DIR" in out and "--hw" in out and "--plot" in out and "Exit: 0" in out
