"""``ballbot-plan``: happy paths, and bad input → exit 2, one line, nothing written."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.cli.plan import _Progress, main
from ballbot_rt.planner.planfile import load_plan

from ..conftest import HW_YAML, PLANS


def run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse usage errors
        return int(exc.code)


def test_static_show_plot(tmp_path, capsys) -> None:
    out, png = tmp_path / "p.npz", tmp_path / "p.png"
    assert run(["static", "--to", "0.5,-0.2", "--from", "0.1,0.1", "--out", str(out),
                "--plot", str(png)]) == 0  # fmt: skip
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""  # quiet when not on a terminal
    plan = load_plan(out)
    assert np.allclose(plan.pos[-1], [0.4, -0.3], atol=1e-9)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert run(["show", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["method"] == "exact" and s["goal_m"] == [0.5, -0.2]
    assert s["residual_pos_m"] <= 1e-9
    assert s["peak_tilt_deg"] == pytest.approx(
        np.degrees(np.hypot(plan.phi[:, 0], plan.phi[:, 1])).max()
    )
    assert run(["show", str(PLANS / "arc.npz")]) == 0
    text = capsys.readouterr().out
    assert "peak tilt" in text and "peak current" in text and "residuals" in text
    png2 = tmp_path / "arc.png"
    assert run(["plot", str(PLANS / "arc.npz"), "--out", str(png2)]) == 0
    assert png2.stat().st_size > 10_000


def test_progress_only_on_a_terminal() -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        pr = _Progress(stream)
        pr(3, 12.5, 1e-12)
        pr.done("wrote x")
    assert "iteration    3" in tty.getvalue() and "objective" in tty.getvalue()
    assert "residual" in tty.getvalue() and "wrote x" in tty.getvalue()
    assert pipe.getvalue() == ""


def _yaml(tmp_path: Path, old: str, new: str) -> str:
    text = HW_YAML.read_text()
    assert old in text
    p = tmp_path / "hw.yaml"
    p.write_text(text.replace(old, new, 1))
    return str(p)


BAD_YAML = {
    "unknown key": ("  max_speed_mps: 1.0", "  max_speed_mps: 1.0\n  max_sped: 2.0", "max_sped"),
    "missing key": ("  r_ball_m: 0.1058\n", "", "model.r_ball_m"),
    "wrong type": ("m_body_kg: 51.663", "m_body_kg: heavy", "model.m_body_kg"),
    "out of range": ("max_tilt_deg: 5.0", "max_tilt_deg: -5.0", "limits.max_tilt_deg"),
    "zero rate": ("rate_hz: 500.0", "rate_hz: 0", "control.rate_hz"),
    "not YAML": ("model:", "model: [unclosed", "YAML"),
}


@pytest.mark.parametrize("case", sorted(BAD_YAML))
def test_malformed_yaml(case, tmp_path, capsys) -> None:
    old, new, needle = BAD_YAML[case]
    hw = _yaml(tmp_path, old, new)
    out = tmp_path / "p.npz"
    assert run(["static", "--to", "1,1", "--hw", hw, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and "hw.yaml" in err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hw.yaml"]


BAD_ARGS = {
    "no sub-command": ([], "COMMAND"),
    "missing --to": (["static", "--out", "{out}"], "--to"),
    "missing --out": (["static", "--to", "1,1"], "--out"),
    "one coordinate": (["static", "--to", "1", "--out", "{out}"], "X,Y"),
    "not numbers": (["static", "--to", "a,b", "--out", "{out}"], "X,Y"),
    "nan goal": (["static", "--to", "nan,1", "--out", "{out}"], "finite"),
    "negative tf": (["static", "--to", "1,1", "--tf", "-1", "--out", "{out}"], "positive"),
    "bad method": (["static", "--to", "1,1", "--method", "newton", "--out", "{out}"], "method"),
    "tf too short": (["static", "--to", "1,1", "--tf", "1.5", "--out", "{out}"], "limits"),
    "goal is start": (["static", "--to", "0,0", "--out", "{out}"], "nothing to plan"),
    "via needs 4": (["waypoints", "--via", "1,2,3", "--to", "1,1", "--out", "{out}"], "VX,VY"),
    "no via": (["waypoints", "--to", "1,1", "--out", "{out}"], "--via"),
    "missing hw": (["static", "--to", "1,1", "--hw", "{dir}/no.yaml", "--out", "{out}"], "no.yaml"),
    "out dir missing": (["static", "--to", "1,1", "--out", "{dir}/sub/p.npz"], "does not exist"),
    "out is a dir": (["static", "--to", "1,1", "--out", "{dir}"], "is a directory"),
    "show missing": (["show", "{dir}/none.npz"], "file not found"),
    "show not a plan": (["show", "{dir}/junk.npz"], "junk.npz"),
    "plot not a plan": (["plot", "{dir}/junk.npz", "--out", "{dir}/x.png"], "junk.npz"),
}


@pytest.mark.parametrize("case", sorted(BAD_ARGS))
def test_bad_arguments(case, tmp_path, capsys) -> None:
    argv, needle = BAD_ARGS[case]
    (tmp_path / "junk.npz").write_bytes(b"junk")
    argv = [a.format(out=tmp_path / "p.npz", dir=tmp_path) for a in argv]
    assert run(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert needle in lines[-1] and "Traceback" not in err
    # argparse prints its usage line first; our own errors are exactly one line
    assert len(lines) == 1 or lines[0].startswith("usage:")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.npz"]


def test_failure_does_not_overwrite_existing_out(tmp_path) -> None:
    out = tmp_path / "p.npz"
    out.write_bytes(b"old plan")
    assert run(["static", "--to", "1,1", "--tf", "1.0", "--out", str(out)]) == 2
    assert out.read_bytes() == b"old plan"
    assert [p.name for p in tmp_path.iterdir()] == ["p.npz"]
