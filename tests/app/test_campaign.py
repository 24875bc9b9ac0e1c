"""``ballbot-rt campaign``: the matrix, its bounds, local vs Dask results, resume after a kill."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ballbot_rt.app import campaign
from ballbot_rt.app.campaign import (
    Criteria,
    joint_boxes,
    judge,
    load_spec,
    run_campaign,
    scenarios,
)
from ballbot_rt.app.robot import load_robot_config
from ballbot_rt.cli.rt import main

REPO = Path(__file__).resolve().parents[2]
SMOKE = REPO / "campaigns" / "smoke.yaml"
ROBUSTNESS = REPO / "campaigns" / "robustness.yaml"
#: Columns that may differ between backends and runs: the wall time and where run dirs went.
VOLATILE = ("wall_s", "run_dir")


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="", encoding="utf-8") as fh:
        return [{k: v for k, v in r.items() if k not in VOLATILE} for r in csv.DictReader(fh)]


def _spec(tmp_path: Path, body: str, name: str = "spec.yaml") -> Path:
    p = tmp_path / name
    p.write_text(body, encoding="utf-8")
    return p


_HW = (REPO / "hw_config" / "ballbot.yaml").as_posix()
_PLAN = (REPO / "plans" / "1m_diag.npz").as_posix()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The smoke campaign on two local worker processes."""
    out = tmp_path_factory.mktemp("local")
    res = run_campaign(load_spec(SMOKE), out, workers=2, keep="failing")
    assert res.ran == len(res.rows)
    return out


@pytest.mark.slow
def test_smoke_campaign_local_has_every_outcome(local_run: Path) -> None:
    rows = _rows(local_run)
    assert len(rows) >= 20
    assert len({r["id"] for r in rows}) == len(rows)  # ids distinct
    assert {r["outcome"] for r in rows} == {"reached", "fault"}
    faults = [r for r in rows if r["fault"] != "none"]
    assert faults and all(r["fault_reason"] == "sensor_timeout" for r in faults)
    assert all(r["passed"] == "1" for r in rows), [r for r in rows if r["passed"] != "1"]
    reached = [r for r in rows if r["outcome"] == "reached"]
    assert all(float(r["final_m"]) <= 0.02 for r in reached)
    # every finished scenario is one line of results.jsonl; files of the end are there
    lines = (local_run / "results.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["id"] for x in lines) == sorted(r["id"] for r in rows)
    assert (local_run / "report.png").read_bytes()[:4] == b"\x89PNG"
    env = json.loads((local_run / "envelope.json").read_text())
    assert env["sim.mass_scale"]["range_alone"] == [0.9, 1.1]
    assert env["boxes_jointly"] == [{"sim.mass_scale": [0.9, 1.1]}]
    # --keep failing: nothing failed, so no run dir is left
    assert not any((local_run / "runs").iterdir())


@pytest.mark.slow
def test_dask_local_cluster_gives_identical_results(local_run: Path, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None
    ) as cluster:
        res = run_campaign(load_spec(SMOKE), tmp_path, dask=cluster.scheduler_address, keep="all")
    assert res.ran == len(res.rows)
    assert _rows(tmp_path) == _rows(local_run)
    kept = list((tmp_path / "runs").iterdir())
    assert len(kept) == len(res.rows)  # --keep all


@pytest.mark.slow
def test_resume_after_kill_runs_only_the_rest(tmp_path: Path) -> None:
    spec = _spec(
        tmp_path,
        f"plans: [{{static: [0.05, 0.0]}}]\nhw: {_HW}\nsettle_s: 0.2\nhold_s: 0.5\n"
        "axes: {sim.seed: [1, 2, 3, 4]}\ncriteria: {final_error_m: 0.05}\n",
    )
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ballbot_rt.cli.rt", "campaign", str(spec), "--workers", "1",
         "--out", str(out), "--quiet"],
        start_new_session=True,
    )  # fmt: skip
    jsonl = out / "results.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if jsonl.exists() and jsonl.read_bytes().count(b"\n") >= 1:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # parent and workers: no chance to clean up
    proc.wait()
    before = jsonl.read_bytes().count(b"\n")
    assert 1 <= before < 4
    with open(jsonl, "ab") as fh:  # and a line torn by the kill
        fh.write(b'{"schema": "ballbot-campaign-result/1", "id": "tor')
    with pytest.raises(campaign.UsageError, match="--resume"):
        run_campaign(load_spec(spec), out)
    res = run_campaign(load_spec(spec), out, workers=2, resume=True)
    assert res.ran == 4 - before
    assert len(res.rows) == 4
    lines = jsonl.read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(x) for x in lines)
    fresh = tmp_path / "fresh"
    run_campaign(load_spec(spec), fresh, workers=1)
    assert _rows(out) == _rows(fresh)


def test_ids_come_from_the_parameters_not_the_order(tmp_path: Path) -> None:
    a = _spec(tmp_path, f"hw: {_HW}\nplans: [{_PLAN}]\naxes: {{sim.seed: [1, 2, 3]}}\n", "a.yaml")
    b = _spec(tmp_path, f"hw: {_HW}\nplans: [{_PLAN}]\naxes: {{sim.seed: [3, 1, 2]}}\n", "b.yaml")
    files = {"1m_diag": Path(_PLAN)}
    ids_a = {dict(s.overrides)["sim.seed"]: s.id for s in scenarios(load_spec(a), files)}
    ids_b = {dict(s.overrides)["sim.seed"]: s.id for s in scenarios(load_spec(b), files)}
    assert ids_a == ids_b and len(set(ids_a.values())) == 3
    c = _spec(tmp_path, f"hw: {_HW}\nplans: [{_PLAN}]\nhold_s: 4\naxes: {{sim.seed: [1]}}\n")
    assert scenarios(load_spec(c), files)[0].id != ids_a[1]  # the run differs: so does its id


def test_judge() -> None:
    crit = Criteria(final_error_m=0.01, max_tracking_m=0.05)
    ok = {"outcome": "reached", "final_m": 0.004, "max_tracking_m": 0.02, "fault_reason": None}
    assert judge(ok, "reached", crit)
    assert not judge({**ok, "final_m": 0.011}, "reached", crit)
    assert not judge({**ok, "max_tracking_m": None}, "reached", crit)
    fault = {**ok, "outcome": "fault", "fault_reason": "tilt_limit"}
    assert not judge(fault, "reached", crit)
    assert judge(fault, "fault", crit) and judge(fault, "fault:tilt_limit", crit)
    assert not judge(fault, "fault:sensor_timeout", crit)
    assert not judge({**ok, "outcome": "error"}, "fault", crit)


def test_committed_specs_load() -> None:
    for path in (SMOKE, ROBUSTNESS):
        spec = load_spec(path)
        assert spec.size <= spec.max_scenarios
    assert load_spec(ROBUSTNESS).size >= 500


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        (f"plans: [{_PLAN}]\nwhat: 1\n", "what: unknown key"),
        (f"plans: [{_PLAN}]\naxes: {{sim.mass_scale: [100.0]}}\n", "axes.sim.mass_scale[0]"),
        (f"plans: [{_PLAN}]\naxes: {{sim.mass_scal: [1.0]}}\n", "sim.mass_scal: unknown key"),
        (f"plans: [{_PLAN}]\naxes: {{sim.seed: [1, 1]}}\n", "duplicate value"),
        (f"plans: [{_PLAN}]\npushes: [drop@1:rate=0.5]\n", "pushes[0]"),
        (f"plans: [{_PLAN}]\nfaults: [drop@1:rate=2]\n", "faults[0]"),
        (f"plans: [{_PLAN}]\ncriteria: {{expect: fault:nope}}\n", "criteria.expect"),
        (f"plans: [{_PLAN}]\nreport: {{x: sim.seed, y: sim.seed}}\n", "report"),
        ("plans: [nope.npz]\n", "plans[0]"),
        ("plans: []\n", "plans: expected a non-empty list"),
        # the size is refused from the lengths, before any of the 10⁶ values is looked at
        (
            f"plans: [{_PLAN}]\naxes:\n  sim.seed: [{', '.join(['x'] * 1000)}]\n"
            f"  sim.mass_scale: [{', '.join(['y'] * 1000)}]\n",
            "more than max_scenarios",
        ),
        ("plans: [a]\nplans: [b]\n", "duplicate key"),
    ],
)
def test_bad_specs_are_one_line_exit_2(tmp_path: Path, capsys, body: str, needle: str) -> None:
    spec = _spec(tmp_path, f"hw: {_HW}\n" + body)
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert not out.exists()  # nothing written


def test_workers_and_dask_exclusive(tmp_path: Path, capsys) -> None:
    assert main(["campaign", str(SMOKE), "--workers", "2", "--dask", "tcp://x:1"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_joint_boxes_are_the_maximal_all_pass_boxes_around_the_nominal() -> None:
    """Two axes, nominal 1.0 each; (1.2, 1.2) and (0.8, 0.8) fail: the maximal boxes are
    the L-shaped grid's two strips and nothing containing a failing point."""
    spec = dataclasses.replace(
        load_spec(SMOKE),
        axes=(("sim.mass_scale", (0.8, 1.0, 1.2)), ("sim.friction_scale", (0.8, 1.0, 1.2))),
        envelope_axes=("sim.mass_scale", "sim.friction_scale"),
    )
    fail = {("1.2", "1.2"), ("0.8", "0.8")}
    rows = [
        {"sim.mass_scale": m, "sim.friction_scale": f, "passed": "0" if (m, f) in fail else "1"}
        for m in ("0.8", "1.0", "1.2")
        for f in ("0.8", "1.0", "1.2")
    ]
    boxes = joint_boxes(spec, rows, load_robot_config(None))
    assert boxes is not None
    as_set = {tuple(tuple(v) for v in b.values()) for b in boxes}
    assert as_set == {
        ((0.8, 1.2), (1.0, 1.0)),
        ((1.0, 1.0), (0.8, 1.2)),
        ((0.8, 1.0), (1.0, 1.2)),
        ((1.0, 1.2), (0.8, 1.0)),
    }
    # the nominal failing: no box at all
    rows_nom = [
        dict(r, passed="0") if r["sim.mass_scale"] == r["sim.friction_scale"] == "1.0" else r
        for r in rows
    ]
    assert joint_boxes(spec, rows_nom, load_robot_config(None)) is None
