"""Plan files: round trip, atomic writes, and a loader that refuses malformed files."""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt import fileio
from ballbot_rt.errors import PlanError
from ballbot_rt.planner.planfile import Plan, load_plan, save_plan

from ..conftest import PLANS

GOOD = PLANS / "1m_diag.npz"


def _arrays(path: Path = GOOD) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _write_npz(path: Path, arrays: dict, allow_pickle: bool = False) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(v), allow_pickle=allow_pickle)
            zf.writestr(f"{k}.npy", buf.getvalue())
    return path


def _meta(arrays: dict) -> dict:
    return json.loads(str(arrays["meta"][()]))


def _with_meta(arrays: dict, **changes) -> dict:
    m = _meta(arrays)
    for k, v in changes.items():
        if v is None:
            m.pop(k)
        else:
            m[k] = v
    return {**arrays, "meta": np.array(json.dumps(m))}


def test_round_trip_and_atomic_bytes(tmp_path, hw) -> None:
    plan = load_plan(GOOD, rate_hz=hw.control.rate_hz, limits=hw.limits)
    out = tmp_path / "copy.npz"
    save_plan(plan, out)
    again = load_plan(out)
    for k, v in plan.arrays().items():
        assert np.array_equal(v, getattr(again, k))
    assert again.meta == plan.meta
    assert out.read_bytes() == GOOD.read_bytes()  # same plan → same bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.npz"]
    assert not plan.phi.flags.writeable


def _nan(a: dict) -> dict:
    phi = a["phi"].copy()
    phi[100, 1] = np.nan
    return {**a, "phi": phi}


def _non_monotonic(a: dict) -> dict:
    t = a["t"].copy()
    t[50], t[51] = t[51], t[50]
    return {**a, "t": t}


def _shift(a: dict, name: str, factor: float) -> dict:
    return {**a, name: a[name] * factor}


class _Evil:
    def __reduce__(self):  # would run on unpickling
        return (os.system, ("touch UNPICKLED",))


MALFORMED = {
    "wrong schema": (lambda a: _with_meta(a, schema="ballbot-plan/0"), "meta.schema"),
    "missing array": (lambda a: {k: v for k, v in a.items() if k != "dtheta"}, "dtheta"),
    "missing meta key": (lambda a: _with_meta(a, t_f=None), "meta.t_f"),
    "unknown array": (lambda a: {**a, "extra": np.zeros(3)}, "extra"),
    "wrong shape": (lambda a: {**a, "pos": a["pos"][:, :1]}, "'pos'"),
    "wrong length": (lambda a: {**a, "vel": a["vel"][:-1]}, "'vel'"),
    "wrong dtype": (lambda a: {**a, "tau_ff": a["tau_ff"].astype(np.float32)}, "float64"),
    "NaN": (_nan, "non-finite"),
    "non-monotonic t": (_non_monotonic, "increasing"),
    "wrong rate": (lambda a: _with_meta(a, rate_hz=250.0), "rate_hz"),
    "t_f mismatch": (lambda a: _with_meta(a, t_f=3.0), "meta.t_f"),
    "meta not JSON": (lambda a: {**a, "meta": np.array("{not json")}, "JSON"),
    "meta not a string": (lambda a: {**a, "meta": np.zeros(())}, "meta"),
    "pos inconsistent with theta": (lambda a: _shift(a, "pos", 1.01), "'pos'"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_plan_is_refused(case, tmp_path) -> None:
    make, needle = MALFORMED[case]
    path = _write_npz(tmp_path / "bad.npz", make(_arrays()))
    with pytest.raises(PlanError) as exc:
        load_plan(path)
    msg = str(exc.value)
    assert str(path) in msg and needle in msg and "\n" not in msg


def test_pickled_object_array_is_never_unpickled(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    a = _arrays()
    a["meta"] = np.array([_Evil()], dtype=object)
    path = _write_npz(tmp_path / "evil.npz", a, allow_pickle=True)
    with pytest.raises(PlanError, match="meta"):
        load_plan(path)
    assert not (tmp_path / "UNPICKLED").exists()
    raw = tmp_path / "raw.npz"
    raw.write_bytes(pickle.dumps(_Evil()))  # a bare pickle with a plan's name
    with pytest.raises(PlanError, match="not a readable"):
        load_plan(raw)
    assert not (tmp_path / "UNPICKLED").exists()


@pytest.mark.parametrize(
    "content", [b"", b"hello, not a zip", GOOD.read_bytes()[: len(GOOD.read_bytes()) // 2]]
)
def test_not_a_zip_or_truncated(content, tmp_path) -> None:
    path = tmp_path / "broken.npz"
    path.write_bytes(content)
    with pytest.raises(PlanError, match=r"broken\.npz"):
        load_plan(path)


def test_missing_file(tmp_path) -> None:
    with pytest.raises(PlanError, match="file not found"):
        load_plan(tmp_path / "nope.npz")


def test_rate_and_limits_of_the_controller(hw) -> None:
    import dataclasses

    with pytest.raises(PlanError, match="250 Hz"):
        load_plan(GOOD, rate_hz=250.0)
    tight = dataclasses.replace(hw.limits, max_tilt_deg=1.0)
    with pytest.raises(PlanError, match="max_tilt_deg"):
        load_plan(GOOD, limits=tight)
    weak = dataclasses.replace(hw.limits, max_current_a=1.0)
    with pytest.raises(PlanError, match="max_current_a"):
        load_plan(GOOD, limits=weak)
    slow = dataclasses.replace(hw.limits, max_speed_mps=0.1)
    with pytest.raises(PlanError, match="max_speed_mps"):
        load_plan(GOOD, limits=slow)


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch) -> None:
    plan = load_plan(GOOD)
    out = tmp_path / "plan.npz"
    out.write_bytes(b"previous contents")

    def boom(*_a, **_k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fileio.os, "replace", boom)  # the rename of the atomic write fails
    with pytest.raises(OSError):
        save_plan(plan, out)
    assert out.read_bytes() == b"previous contents"
    assert [p.name for p in tmp_path.iterdir()] == ["plan.npz"]


def test_invalid_plan_is_not_written(tmp_path) -> None:
    plan = load_plan(GOOD)
    bad = Plan(**{**plan.arrays(), "meta": {**plan.meta, "schema": "x"}})
    with pytest.raises(PlanError):
        save_plan(bad, tmp_path / "x.npz")
    assert list(tmp_path.iterdir()) == []
