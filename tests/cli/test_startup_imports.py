"""Start-up imports only what a command uses (README "Start-up"): a structural check of
``sys.modules`` in a fresh interpreter, not a timing (tools/bench_startup.py times it)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ballbot_rt.app.robot import check_bus_load
from ballbot_rt.config import load_config
from ballbot_rt.errors import BallbotError
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.schedule import frame_lengths

_PROBE = """
import json, sys
from ballbot_rt.cli.{module} import main
try:
    rc = main({argv!r})
except SystemExit as exc:  # --help
    rc = exc.code
roots = sorted({{m.split(".")[0] for m in sys.modules}})
dotted = sorted(m for m in sys.modules if m.startswith("scipy."))
print(json.dumps({{"rc": rc, "roots": roots, "scipy": dotted}}))
"""


def _modules(module: str, argv: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(module=module, argv=argv)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_plan_static_imports_no_scipy_matplotlib_or_can(tmp_path: Path) -> None:
    got = _modules("plan", ["static", "--to", "0.1,0.1", "--out", str(tmp_path / "p.npz")])
    assert got["rc"] == 0 and (tmp_path / "p.npz").is_file()
    assert not {"scipy", "matplotlib", "cantools", "can"} & set(got["roots"]), got["roots"]
    assert "numpy" in got["roots"]  # the probe sees imports at all


def test_nelder_mead_still_gets_scipy_when_it_needs_it(tmp_path: Path) -> None:
    # the lazy import is real: the paper's method loads scipy.integrate/optimize itself
    got = _modules("plan", ["static", "--to", "0.05,0", "--tf", "3", "--method", "nelder-mead",
                            "--out", str(tmp_path / "nm.npz")])  # fmt: skip
    assert got["rc"] == 0
    assert {"scipy.integrate", "scipy.optimize"} <= set(got["scipy"])


def test_rt_help_imports_no_numpy() -> None:
    got = _modules("rt", ["--help"])
    assert got["rc"] == 0
    assert not {"numpy", "scipy", "matplotlib", "cantools", "can", "distributed"} & set(
        got["roots"]
    ), got["roots"]


def test_frame_lengths_equal_the_codec(hw) -> None:
    codec = Codec.from_config(hw)
    sched = codec.schedule
    assert frame_lengths(hw.dbc_path) == (
        tuple(codec[n].dlc for n in sched.per_cycle),
        max(codec[n].dlc for n in sched.heartbeats.values()),
    )


def test_frame_lengths_defer_an_unusual_dbc_to_the_codec(tmp_path: Path, hw) -> None:
    text = hw.dbc_path.read_text(encoding="utf-8")
    broken = tmp_path / "b.dbc"
    assert "BO_ 385 IMU_ANGLES: 8 IMU" in text
    broken.write_text(text.replace("BO_ 385 IMU_ANGLES: 8 IMU", "BO_ 385 IMU_ANGLEZ: 8 IMU"))
    assert frame_lengths(broken) is None
    assert frame_lengths(tmp_path / "missing.dbc") is None
    # … and the config loader still refuses it with the codec's own line
    yaml_text = (
        Path(hw.source).read_text(encoding="utf-8").replace("dbc: ballbot.dbc", "dbc: b.dbc")
    )
    (tmp_path / "hw.yaml").write_text(yaml_text, encoding="utf-8")
    cfg = load_config(tmp_path / "hw.yaml")
    with pytest.raises(BallbotError, match="IMU_ANGLES"):
        check_bus_load(cfg)
