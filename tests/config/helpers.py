"""Bad-input helpers shared by the config and plan refusal tests: run both CLIs in-process."""

from __future__ import annotations

import shutil
from pathlib import Path

from ballbot_rt.cli import plan as plan_cli
from ballbot_rt.cli import rt as rt_cli

from ..conftest import HW_YAML, PLANS

DBC = HW_YAML.parent / "ballbot.dbc"


def run(main, argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse usage errors
        return int(exc.code)


def write_yaml(tmp_path: Path, text: str | bytes, name: str = "hw.yaml") -> Path:
    """``text`` as a hardware YAML next to a copy of the DBC it names."""
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    shutil.copy(DBC, tmp_path / "ballbot.dbc")
    return path


def refused_by_both(hw: Path, tmp_path: Path, capsys) -> str:
    """``ballbot-plan static`` and ``ballbot-rt run`` on ``hw``: exit 2, one identical line,
    nothing written. Returns the line."""
    out = tmp_path / "out" / "p.npz"
    out.parent.mkdir()
    logs = tmp_path / "logs"
    logs.mkdir()
    capsys.readouterr()
    code = run(plan_cli.main, ["static", "--to", "1,1", "--hw", str(hw), "--out", str(out)])
    err_plan = capsys.readouterr().err
    assert code == 2, err_plan
    code = run(
        rt_cli.main,
        ["run", "--plan", str(PLANS / "1m_diag.npz"), "--sim", "--lockstep", "--hw", str(hw),
         "--log-dir", str(logs), "--quiet"],
    )  # fmt: skip
    err_rt = capsys.readouterr().err
    assert code == 2, err_rt
    assert err_plan == err_rt, (err_plan, err_rt)
    assert err_plan.startswith("error: ") and err_plan.count("\n") == 1, err_plan
    assert "Traceback" not in err_plan
    assert list(out.parent.iterdir()) == [] and list(logs.iterdir()) == []
    return err_plan


def plan_refused_everywhere(plan: Path, tmp_path: Path, capsys) -> str:
    """``ballbot-plan show``/``plot`` and ``ballbot-rt run`` on ``plan``: exit 2, the same one
    line, nothing written. Returns the line."""
    out = tmp_path / "out"
    out.mkdir()
    logs = tmp_path / "logs"
    logs.mkdir()
    lines = []
    for main, argv in (
        (plan_cli.main, ["show", str(plan)]),
        (plan_cli.main, ["plot", str(plan), "--out", str(out / "p.png")]),
        (rt_cli.main, ["run", "--plan", str(plan), "--sim", "--lockstep", "--log-dir", str(logs),
                       "--quiet"]),
    ):  # fmt: skip
        capsys.readouterr()
        code = run(main, argv)
        cap = capsys.readouterr()
        assert code == 2, (argv, cap.err)
        assert cap.out == ""
        lines.append(cap.err)
    assert lines[0] == lines[1] == lines[2], lines
    assert lines[0].startswith("error: ") and lines[0].count("\n") == 1, lines[0]
    assert "Traceback" not in lines[0]
    assert list(out.iterdir()) == [] and list(logs.iterdir()) == []
    return lines[0]


LIMITED_RUNNER = r"""
import contextlib, io, json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))  # 1 GiB address space
from ballbot_rt.cli import plan, rt
results = []
for prog, argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            code = {"plan": plan.main, "rt": rt.main}[prog](argv)
        except SystemExit as exc:
            code = exc.code
        except MemoryError:
            code = "MemoryError"
    results.append([code, err.getvalue()])
print(json.dumps(results))
"""


def run_under_memory_limit(calls: list[tuple[str, list[str]]]) -> list[tuple[int, str]]:
    """Run CLI calls in one subprocess limited to 1 GiB of address space (RLIMIT_AS)."""
    import json
    import os
    import subprocess
    import sys

    env = {
        **os.environ,
        "OPENBLAS_NUM_THREADS": "1",  # one BLAS thread: its buffers fit under the limit
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    proc = subprocess.run(
        [sys.executable, "-c", LIMITED_RUNNER, json.dumps(calls)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return [tuple(r) for r in json.loads(proc.stdout)]
