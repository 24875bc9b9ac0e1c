"""The plan's time column must increase strictly: a repeated timestamp is refused, by row.

A repeated ``t`` means two rows for one control cycle (a botched concatenation of
segments); the controller indexes the plan by cycle, so it would run every later row one
cycle early. The refusal names the row and says why, whatever other check would also fail.
"""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.errors import PlanError
from ballbot_rt.planner.planfile import Plan, load_plan, save_plan, validate_plan

from ..conftest import PLANS

GOOD = PLANS / "1m_diag.npz"


def _arrays() -> dict[str, np.ndarray]:
    with np.load(GOOD, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(v), allow_pickle=False)
            zf.writestr(f"{k}.npy", buf.getvalue())
    return path


def _refusal(row: int) -> re.Pattern[str]:
    return re.compile(rf"'t': not strictly increasing at row {row}\b")


@pytest.mark.parametrize("row", [1, 50, -1], ids=["second", "middle", "last"])
def test_a_repeated_timestamp_is_refused_naming_its_row(tmp_path: Path, row: int) -> None:
    a = _arrays()
    t = a["t"].copy()
    n = len(t)
    row = row % n
    t[row] = t[row - 1]  # row `row` repeats the time of the row before it
    path = _write_npz(tmp_path / "repeat.npz", {**a, "t": t})
    with pytest.raises(PlanError) as exc:
        load_plan(path)
    msg = str(exc.value)
    assert _refusal(row).search(msg), msg
    assert msg.startswith(str(path))


def test_a_repeated_timestamp_is_refused_before_writing(tmp_path: Path) -> None:
    plan = load_plan(GOOD)
    arrays = plan.arrays()
    t = arrays["t"].copy()
    t[7] = t[6]
    bad = Plan(meta=plan.meta, **{**arrays, "t": t})
    with pytest.raises(PlanError, match=_refusal(7)):
        validate_plan(bad, "bad")
    out = tmp_path / "bad.npz"
    with pytest.raises(PlanError, match=_refusal(7)):
        save_plan(bad, out)
    assert not out.exists()


def test_strictly_increasing_times_at_the_plan_rate_load(tmp_path: Path) -> None:
    """The control: the same file with its times untouched loads (the check is not blanket)."""
    path = _write_npz(tmp_path / "ok.npz", _arrays())
    plan = load_plan(path)
    assert np.all(np.diff(plan.t) > 0.0)
