"""The mypyc-compiled hot path (setup.py, docs/DESIGN.md §5.8): same results as the pure
sources, ``BALLBOT_RT_PURE=1`` and a stale build fall back to the ``.py`` files."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ballbot_rt

REPO = Path(__file__).resolve().parent.parent
PKG = Path(ballbot_rt.__file__).resolve().parent

needs_build = pytest.mark.skipif(
    not ballbot_rt.native_modules(),
    reason="no current compiled modules (a BALLBOT_RT_PURE=1 install, or a stale build)",
)


def _env(pure: bool) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != ballbot_rt.PURE_ENV}
    if pure:
        env[ballbot_rt.PURE_ENV] = "1"
    return env


def _where(module: str, *, pure: bool, pythonpath: Path | None = None) -> tuple[str, str]:
    """(the file ``module`` is loaded from, stderr) in a fresh interpreter."""
    env = _env(pure)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    out = subprocess.run(
        [sys.executable, "-c", f"import {module} as m; print(m.__file__)"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd="/",
    )
    return out.stdout.strip(), out.stderr


def _lockstep_run(tmp: Path, *, pure: bool) -> Path:
    """The run dir of ``ballbot-rt run --plan plans/1m_diag.npz --sim --lockstep``."""
    log_dir = tmp / ("pure" if pure else "native")
    cmd = [sys.executable, "-m", "ballbot_rt.cli.rt", "run", "--plan", "plans/1m_diag.npz"]
    cmd += ["--sim", "--lockstep", "--log-dir", str(log_dir)]
    subprocess.run(cmd, env=_env(pure), cwd=REPO, check=True, capture_output=True)
    (run,) = log_dir.iterdir()
    return run


@needs_build
def test_compiled_modules_load_and_pure_env_skips_them() -> None:
    native, _ = _where("ballbot_rt.sim.plant", pure=False)
    pure, _ = _where("ballbot_rt.sim.plant", pure=True)
    assert native.endswith(".so") and pure.endswith("plant.py")
    assert {"ballbot_rt.sim.plant", "ballbot_rt.runtime.loop"} <= ballbot_rt.native_modules()


@pytest.mark.slow
@needs_build
def test_compiled_and_pure_lockstep_runs_are_byte_identical(tmp_path: Path) -> None:
    a, b = _lockstep_run(tmp_path, pure=False), _lockstep_run(tmp_path, pure=True)
    ta, tb = np.load(a / "telemetry.npz"), np.load(b / "telemetry.npz")
    assert sorted(ta.files) == sorted(tb.files)
    for k in ta.files:
        assert ta[k].dtype == tb[k].dtype and ta[k].shape == tb[k].shape, k
        assert ta[k].tobytes() == tb[k].tobytes(), k
    # can.log: the same frames (id#data, direction) in the same order; times are wall clock
    frames_a = [ln.split()[2:] for ln in (a / "can.log").read_text().splitlines()]
    frames_b = [ln.split()[2:] for ln in (b / "can.log").read_text().splitlines()]
    assert len(frames_a) > 50_000 and frames_a == frames_b


@needs_build
def test_a_stale_build_falls_back_to_the_sources_with_one_warning(tmp_path: Path) -> None:
    copy = tmp_path / "ballbot_rt"
    shutil.copytree(PKG, copy, ignore=shutil.ignore_patterns("__pycache__"))
    where, err = _where("ballbot_rt.runtime.loop", pure=False, pythonpath=tmp_path)
    assert where.startswith(str(copy)) and where.endswith(".so")
    assert err == ""
    plant = copy / "sim" / "plant.py"
    plant.write_text(plant.read_text() + "\n# edited after the build\n")
    where, err = _where("ballbot_rt.runtime.loop", pure=False, pythonpath=tmp_path)
    assert where == str(copy / "runtime" / "loop.py")
    lines = err.splitlines()
    assert len(lines) == 1 and "plant.py changed" in lines[0] and "pip install -e ." in lines[0]


def test_stale_sources_compares_length_and_crc(tmp_path: Path) -> None:
    import zlib

    src = tmp_path / "pkg" / "mod.py"
    src.parent.mkdir()
    src.write_bytes(b"x = 1\n")
    built = {"pkg.mod": f"6:{zlib.crc32(b'x = 1' + bytes([10])):08x}", "pkg.gone": "1:00000000"}
    assert ballbot_rt.stale_sources(built, str(tmp_path)) == [str(tmp_path / "pkg" / "gone.py")]
    src.write_bytes(b"x = 2\n")  # same length, other CRC
    assert str(src) in ballbot_rt.stale_sources(built, str(tmp_path))
