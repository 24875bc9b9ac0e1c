"""Inputs that would exhaust memory are refused *before* any large allocation (issue 9).

All cases run in one subprocess whose address space is limited to 1 GiB
(``resource.setrlimit(RLIMIT_AS)``; ``OPENBLAS_NUM_THREADS=1`` so numpy imports under it):
an allocation of the size these inputs ask for would raise ``MemoryError`` there and end
as ``internal error`` (exit 1) instead of the one-line refusal (exit 2) asserted here. The
subprocess first proves the limit bites (a 2 GiB array fails).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.cli import rt as rt_cli

REPO = Path(__file__).resolve().parents[2]
PLAN = str(REPO / "plans" / "1m_diag.npz")
LIMIT_BYTES = 1 << 30

RUNNER = r"""
import contextlib, io, json, resource, sys
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
import numpy as np
try:
    np.ones(2 * limit // 8)
    bites = False
except MemoryError:
    bites = True
from ballbot_rt.cli import plan, rt
results = []
for program, argv in json.load(sys.stdin):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = (rt if program == "rt" else plan).main(argv)
        except SystemExit as exc:
            code = exc.code
    results.append([code, err.getvalue()])
print(json.dumps({"limit_bites": bites, "results": results}))
"""


def _billion_row_run(good: Path, dest: Path) -> Path:
    shutil.copytree(good, dest)
    header = __import__("io").BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": (10**9, 2)}
    )
    path = dest / "telemetry.npz"
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist() if n != "phi.npy"}
    with zipfile.ZipFile(path, "w") as zf:
        for n, data in members.items():
            zf.writestr(n, data)
        zf.writestr("phi.npy", header.getvalue() + bytes(16))
    return dest


def _bomb_run(good: Path, dest: Path) -> Path:
    """A compressed member (≈ 0.3 MB) that inflates to 320 MiB of zeros (a zip bomb)."""
    shutil.copytree(good, dest)
    path = dest / "telemetry.npz"
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist() if n != "t.npy"}
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for n, data in members.items():
            zf.writestr(n, data)
        with zf.open("t.npy", "w", force_zip64=True) as fh:
            b = __import__("io").BytesIO()
            np.lib.format.write_array_header_1_0(
                b, {"descr": "<f8", "fortran_order": False, "shape": (40 * 2**20,)}
            )
            fh.write(b.getvalue())
            chunk = bytes(1 << 24)
            for _ in range(20):
                fh.write(chunk)
    return dest


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory) -> dict[str, tuple[int, str, str]]:
    root = tmp_path_factory.mktemp("rlimit")
    logs = root / "logs"
    argv = ["balance", "--sim", "--lockstep", "--quiet", "--duration", "0.2",
            "--log-dir", str(logs), "--name", "good"]  # fmt: skip
    assert rt_cli.main(argv) == 0
    (good,) = logs.iterdir()
    billion = _billion_row_run(good, root / "billion")
    bomb = _bomb_run(good, root / "bomb")
    out_dir = root / "out"
    out_dir.mkdir()
    run = ["run", "--plan", PLAN, "--sim", "--lockstep", "--log-dir", str(out_dir)]
    bal = ["balance", "--sim", "--lockstep", "--log-dir", str(out_dir)]
    cases = {
        "--hold 1e12": (["rt", [*run, "--hold", "1e12"]], "--hold"),
        "--settle 1e15": (["rt", [*run, "--settle", "1e15"]], "--settle"),
        "balance --duration 1e12": (["rt", [*bal, "--duration", "1e12"]], "--duration"),
        "check --duration 1e12": (["rt", ["check", "--sim", "--duration", "1e12"]], "--duration"),
        "sim --duration 1e300": (["rt", ["sim", "--duration", "1e300"]], "--duration"),
        "latency ms=1e12": (["rt", [*bal, "--fault", "latency@1:ms=1e12"]], "latency ms"),
        "flood count=1e9": (["rt", [*bal, "--fault", "flood@1:count=1000000000"]], "flood count"),
        "--name of 1 MB": (["rt", [*bal, "--name", "x" * 2**20]], "--name"),
        "--to with 10**6 numbers": (
            ["plan", ["static", "--to", ",".join(["1"] * 10**6), "--out", str(out_dir / "p.npz")]],
            "--to",
        ),
        "--tf 1e9": (
            ["plan", ["static", "--to", "1,1", "--tf", "1e9", "--out", str(out_dir / "p.npz")]],
            "--tf",
        ),
        "report: header claims 10**9 rows": (["rt", ["report", str(billion)]], "header claims"),
        "report --plot: header claims 10**9 rows": (
            ["rt", ["report", str(billion), "--plot", str(out_dir / "f.png")]],
            "header claims",
        ),
        "report: 320 MiB zip bomb": (["rt", ["report", str(bomb)]], "more than"),
    }
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [sys.executable, "-c", RUNNER, str(LIMIT_BYTES)],
        input=json.dumps([c[0] for c in cases.values()]),
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["limit_bites"], "RLIMIT_AS did not stop a 2 GiB allocation"
    assert not any(out_dir.iterdir())  # nothing written by any case
    return {
        name: (code, err, needle)
        for (name, (_, needle)), (code, err) in zip(cases.items(), data["results"], strict=True)
    }


CASES = [
    "--hold 1e12", "--settle 1e15", "balance --duration 1e12", "check --duration 1e12",
    "sim --duration 1e300", "latency ms=1e12", "flood count=1e9", "--name of 1 MB",
    "--to with 10**6 numbers", "--tf 1e9", "report: header claims 10**9 rows",
    "report --plot: header claims 10**9 rows", "report: 320 MiB zip bomb",
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
def test_refused_under_a_1_gib_address_space(outcomes, case: str) -> None:
    code, err, needle = outcomes[case]
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and needle in lines[0] and len(lines[0]) < 400, err
