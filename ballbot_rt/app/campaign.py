"""Validation campaigns: a scenario matrix of lockstep runs, in parallel (docs/DESIGN.md §11).

A spec (YAML, read as strictly as a hardware YAML) names plans, axes (any hardware-config
key by dotted path, each value validated through :func:`~ballbot_rt.app.robot.load_robot_config`),
fault cases, pushes and pass criteria. The matrix is their product, bounded before it
is built. Each scenario is one in-process lockstep :func:`~ballbot_rt.app.session.run_session`
in a worker process (local ``spawn`` pool, or a Dask ``distributed`` cluster); its id is a
hash of everything that determines the run, so results do not depend on the worker
count, the backend or the order. Every finished scenario is appended to
``results.jsonl`` (one fsynced line each): an interrupted campaign resumes where it
stopped. At the end: ``results.csv`` (one row per scenario, matrix order), a report
figure and the envelope (``envelope.json``).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import itertools
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from ..config import DEFAULT_HW_CONFIG, config_to_dict, read_yaml
from ..errors import BallbotError, ConfigError, UsageError
from ..fileio import atomic_path, write_bytes_atomic
from .robot import load_robot_config

__all__ = [
    "CampaignSpec",
    "Criteria",
    "FaultCase",
    "Scenario",
    "envelope",
    "judge",
    "load_spec",
    "run_campaign",
    "run_scenario",
    "scenarios",
]

log = logging.getLogger(__name__)

SPEC_KEYS = (
    "name",
    "hw",
    "plans",
    "settle_s",
    "hold_s",
    "axes",
    "faults",
    "pushes",
    "criteria",
    "report",
    "envelope",
    "max_scenarios",
)
MAX_SCENARIOS_DEFAULT = 10_000
MAX_SCENARIOS_LIMIT = 100_000  # a spec may raise its own bound up to this
MAX_AXES = 16
MAX_AXIS_VALUES = 1000
MAX_CASES = 256  # plans, fault cases, pushes: each list at most this long
MAX_PHASE_S = 600.0  # settle_s, hold_s (as the CLI's --settle/--hold)
KEEP_CHOICES = ("all", "failing", "none")
RESULTS_JSONL = "results.jsonl"
RESULT_SCHEMA = "ballbot-campaign-result/1"
OUTCOMES = ("reached", "fault", "error")  # completed run / FAULT (reason) / refused scenario


@dataclass(frozen=True)
class Criteria:
    """Pass criteria: final error ≤ [m], max tracking error ≤ [m], expected outcome."""

    final_error_m: float | None = None
    max_tracking_m: float | None = None
    expect: str = "reached"  # "reached", "fault" (any reason) or "fault:<reason key>"


@dataclass(frozen=True)
class FaultCase:
    """One fault (or push) entry: its ``--fault`` specs and the outcome it should cause."""

    label: str  # "none" or the specs joined by " + "
    specs: tuple[str, ...] = ()
    expect: str | None = None  # overrides the criteria's expect


@dataclass(frozen=True)
class PlanCase:
    """One plan of the matrix: a file, or a static move planned at the campaign's start."""

    label: str
    path: Path | None = None
    static_to: tuple[float, float] | None = None


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed, validated campaign spec (docs/DESIGN.md §11)."""

    source: str
    name: str
    hw: Path
    plans: tuple[PlanCase, ...]
    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    faults: tuple[FaultCase, ...]
    pushes: tuple[FaultCase, ...]
    criteria: Criteria
    settle_s: float
    hold_s: float
    report_axes: tuple[str, str] | None
    envelope_axes: tuple[str, ...]
    max_scenarios: int

    @property
    def size(self) -> int:
        """Number of scenarios of the matrix (computed, not built)."""
        sizes = [len(self.plans), len(self.faults), len(self.pushes)]
        sizes += [len(v) for _k, v in self.axes]
        return math.prod(sizes)

    @property
    def axis_keys(self) -> tuple[str, ...]:
        """The dotted config keys of the axes, in spec order."""
        return tuple(k for k, _v in self.axes)


@dataclass(frozen=True)
class Scenario:
    """One cell of the matrix: plan, config overrides, faults, push, expected outcome."""

    index: int
    id: str
    plan: str  # the plan's label
    overrides: tuple[tuple[str, Any], ...]
    fault: FaultCase
    push: FaultCase
    expect: str


# --- the spec -----------------------------------------------------------------------------


def _keys(data: Any, allowed: Sequence[str], src: str, where: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(src, where, f"expected a mapping, got {type(data).__name__}")
    for k in data:
        if k not in allowed:
            key = f"{where}.{k}" if where else str(k)
            raise ConfigError(src, key, f"unknown key (expected one of: {', '.join(allowed)})")
    return data


def _list(data: Any, src: str, key: str, limit: int = MAX_CASES) -> list[Any]:
    if not isinstance(data, list) or not data:
        raise ConfigError(src, key, "expected a non-empty list")
    if len(data) > limit:
        raise ConfigError(src, key, f"more than {limit} entries ({len(data)})")
    return data


def _number(data: Any, src: str, key: str, lo: float, hi: float) -> float:
    if isinstance(data, bool) or not isinstance(data, (int, float)) or not math.isfinite(data):
        raise ConfigError(src, key, f"expected a number, got {data!r:.40}")
    if not lo <= data <= hi:
        raise ConfigError(src, key, f"expected a value in [{lo:g}, {hi:g}], got {data!r}")
    return float(data)


def _expect(data: Any, src: str, key: str) -> str:
    from ..runtime.reasons import FaultReason

    keys = [r.key for r in FaultReason]
    ok = isinstance(data, str) and (
        data in ("reached", "fault")
        or (data.startswith("fault:") and data.removeprefix("fault:") in keys)
    )
    if not ok:
        raise ConfigError(
            src, key, f"expected reached, fault or fault:<reason> ({', '.join(keys)}), got {data!r}"
        )
    return str(data)


def _fault_case(entry: Any, src: str, key: str, base: Any, *, push: bool) -> FaultCase:
    """``none`` / a spec / a list of specs / ``{fault: …, expect: …}`` → FaultCase."""
    from .session import split_faults

    expect = None
    if isinstance(entry, dict):
        entry = _keys(entry, ("fault", "expect"), src, key)
        if "expect" in entry:
            expect = _expect(entry["expect"], src, f"{key}.expect")
        entry = entry.get("fault")
    if entry is None or entry == "none":
        specs: tuple[str, ...] = ()
    elif isinstance(entry, str):
        specs = (entry,)
    elif isinstance(entry, list) and all(isinstance(e, str) for e in entry) and len(entry) <= 16:
        specs = tuple(entry)
    else:
        raise ConfigError(src, key, "expected none, a fault spec KIND@T[:ARGS] or a list of them")
    for i, text in enumerate(specs):
        kind = text.strip().split("@", 1)[0].split(":", 1)[0].strip().lower()
        if push and kind != "push":
            raise ConfigError(src, f"{key}[{i}]", f"a push entry must be push@T:…, got {kind!r}")
        try:
            split_faults([text], base, sim=True)
        except BallbotError as exc:
            raise ConfigError(src, f"{key}[{i}]", str(exc).removeprefix("--fault ")) from None
    return FaultCase(" + ".join(specs) if specs else "none", specs, expect)


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign spec; ConfigError (one line, exit 2) on any problem."""
    from ..planner.planfile import load_plan
    from ..runtime.safety import check_plan_matches_model

    p = Path(path)
    src = str(p)
    data = _keys(read_yaml(p), SPEC_KEYS, src, "")
    here = p.resolve().parent
    name = data.get("name", p.stem)
    if not isinstance(name, str) or not name or len(name) > 64:
        raise ConfigError(src, "name", "expected a name of 1–64 characters")
    hw_text = data.get("hw")
    if hw_text is not None and not isinstance(hw_text, str):
        raise ConfigError(src, "hw", "expected a file name")
    hw = (here / hw_text) if hw_text else DEFAULT_HW_CONFIG
    base = load_robot_config(hw)
    max_scenarios = data.get("max_scenarios", MAX_SCENARIOS_DEFAULT)
    if isinstance(max_scenarios, bool) or not isinstance(max_scenarios, int):
        raise ConfigError(src, "max_scenarios", "expected an integer")
    if not 1 <= max_scenarios <= MAX_SCENARIOS_LIMIT:
        raise ConfigError(src, "max_scenarios", f"expected 1..{MAX_SCENARIOS_LIMIT}")

    # Sizes first: refuse a matrix beyond the bound before any value is looked at.
    axes_data = data.get("axes", {}) or {}
    axes_data = _keys(
        axes_data, list(axes_data) if isinstance(axes_data, dict) else [], src, "axes"
    )
    if len(axes_data) > MAX_AXES:
        raise ConfigError(src, "axes", f"more than {MAX_AXES} axes")
    plans_data = _list(data.get("plans"), src, "plans")
    faults_data = _list(data.get("faults", ["none"]), src, "faults")
    pushes_data = _list(data.get("pushes", ["none"]), src, "pushes")
    for k, v in axes_data.items():
        _list(v, src, f"axes.{k}", MAX_AXIS_VALUES)
    size = math.prod([len(plans_data), len(faults_data), len(pushes_data)])
    size *= math.prod(len(v) for v in axes_data.values())
    if size > max_scenarios:
        raise ConfigError(
            src, "", f"the matrix has {size} scenarios, more than max_scenarios = {max_scenarios}"
        )

    settle_s = _number(data.get("settle_s", 1.0), src, "settle_s", 0.0, MAX_PHASE_S)
    hold_s = _number(data.get("hold_s", 5.0), src, "hold_s", 0.0, MAX_PHASE_S)
    crit = _keys(data.get("criteria", {}), ("final_error_m", "max_tracking_m", "expect"), src,
                 "criteria")  # fmt: skip
    criteria = Criteria(
        final_error_m=(
            _number(crit["final_error_m"], src, "criteria.final_error_m", 0.0, 100.0)
            if "final_error_m" in crit
            else None
        ),
        max_tracking_m=(
            _number(crit["max_tracking_m"], src, "criteria.max_tracking_m", 0.0, 100.0)
            if "max_tracking_m" in crit
            else None
        ),
        expect=_expect(crit.get("expect", "reached"), src, "criteria.expect"),
    )

    axes: list[tuple[str, tuple[Any, ...]]] = []
    for key, values in axes_data.items():
        seen: set[str] = set()
        for i, v in enumerate(values):
            canon = json.dumps(v, sort_keys=True)
            if canon in seen:
                raise ConfigError(src, f"axes.{key}[{i}]", f"duplicate value {v!r}")
            seen.add(canon)
            try:  # the real loader judges each value (unknown keys, types, bounds, stability)
                load_robot_config(hw, {key: v})
            except ConfigError as exc:
                raise ConfigError(src, f"axes.{key}[{i}]", f"{exc.key}: {exc.problem}") from None
        axes.append((key, tuple(values)))

    plans: list[PlanCase] = []
    for i, entry in enumerate(plans_data):
        key = f"plans[{i}]"
        if isinstance(entry, str):
            case = PlanCase(label=Path(entry).stem, path=here / entry)
            try:
                plan = load_plan(case.path, rate_hz=base.control.rate_hz, limits=base.limits)
                check_plan_matches_model(plan.meta, base, str(case.path))
            except BallbotError as exc:
                raise ConfigError(src, key, str(exc)) from None
        elif isinstance(entry, dict):
            entry = _keys(entry, ("static",), src, key)
            to = entry.get("static")
            if not (isinstance(to, list) and len(to) == 2):
                raise ConfigError(src, f"{key}.static", "expected [X, Y] in metres")
            xy = (_number(to[0], src, key, -100, 100), _number(to[1], src, key, -100, 100))
            case = PlanCase(label=f"static_{xy[0]:g}_{xy[1]:g}", static_to=xy)
        else:
            raise ConfigError(src, key, "expected a plan file or {static: [X, Y]}")
        if any(c.label == case.label for c in plans):
            raise ConfigError(src, key, f"two plans named {case.label!r}")
        plans.append(case)

    faults = tuple(
        _fault_case(e, src, f"faults[{i}]", base, push=False) for i, e in enumerate(faults_data)
    )
    pushes = tuple(
        _fault_case(e, src, f"pushes[{i}]", base, push=True) for i, e in enumerate(pushes_data)
    )
    keys = [k for k, _ in axes]
    rep = _keys(data.get("report", {}), ("x", "y"), src, "report")
    report_axes = None
    if rep:
        if set(rep) != {"x", "y"} or not all(rep[a] in keys for a in ("x", "y")):
            raise ConfigError(src, "report", f"expected x and y, two of the axes {keys}")
        report_axes = (rep["x"], rep["y"])
    env = data.get("envelope", [])
    if not isinstance(env, list) or not all(e in keys for e in env):
        raise ConfigError(src, "envelope", f"expected a list of axes among {keys}")
    return CampaignSpec(
        source=str(p.resolve()),
        name=name,
        hw=Path(hw).resolve(),
        plans=tuple(plans),
        axes=tuple(axes),
        faults=faults,
        pushes=pushes,
        criteria=criteria,
        settle_s=settle_s,
        hold_s=hold_s,
        report_axes=report_axes,
        envelope_axes=tuple(env),
        max_scenarios=max_scenarios,
    )


# --- the matrix -----------------------------------------------------------------------------


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def scenario_id(plan_sha: str, hw_sha: str, spec: CampaignSpec, overrides: Any, faults: Any) -> str:
    """12 hex digits naming a scenario by everything that determines its run."""
    material = {
        "plan": plan_sha,
        "hw": hw_sha,
        "overrides": sorted([k, v] for k, v in overrides),
        "faults": list(faults),
        "settle_s": spec.settle_s,
        "hold_s": spec.hold_s,
    }
    return _sha(json.dumps(material, sort_keys=True).encode())[:12]


def scenarios(spec: CampaignSpec, plan_files: Mapping[str, Path]) -> list[Scenario]:
    """The matrix in spec order: plans × axes × faults × pushes (ids from the parameters)."""
    hw_sha = _sha(spec.hw.read_bytes())
    plan_sha = {label: _sha(Path(f).read_bytes()) for label, f in plan_files.items()}
    out: list[Scenario] = []
    axis_values = [[(k, v) for v in values] for k, values in spec.axes]
    cells = itertools.product(spec.plans, itertools.product(*axis_values), spec.faults, spec.pushes)
    for index, (plan, overrides, fault, push) in enumerate(cells):
        specs = (*fault.specs, *push.specs)
        sid = scenario_id(plan_sha[plan.label], hw_sha, spec, overrides, specs)
        expect = push.expect or fault.expect or spec.criteria.expect
        out.append(Scenario(index, sid, plan.label, tuple(overrides), fault, push, expect))
    seen: dict[str, Scenario] = {}
    for sc in out:
        if sc.id in seen:  # two cells that are the same run (e.g. a fault listed twice)
            first = seen[sc.id]
            raise ConfigError(
                spec.source, "", f"scenarios {first.index} and {sc.index} are the same run"
            )
        seen[sc.id] = sc
    return out


def judge(result: Mapping[str, Any], expect: str, criteria: Criteria) -> bool:
    """Whether one scenario's result meets the expected outcome and the error bounds."""
    outcome = result["outcome"]
    if expect == "reached":
        if outcome != "reached":
            return False
        for bound, value in (
            (criteria.final_error_m, result.get("final_m")),
            (criteria.max_tracking_m, result.get("max_tracking_m")),
        ):
            if bound is not None and not (value is not None and value <= bound):
                return False
        return True
    if outcome != "fault":
        return False
    return expect == "fault" or expect.removeprefix("fault:") == result.get("fault_reason")


# --- one scenario (runs in a worker) -------------------------------------------------------


def _worker_init() -> None:
    """A local pool worker: Ctrl-C is the parent's to handle (it stops the campaign)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_scenario(task: Mapping[str, Any]) -> dict[str, Any]:
    """Run one scenario (a lockstep session) and return its result record."""
    from ..planner.planfile import load_plan
    from ..runtime.loop import RunSpec
    from .session import SessionOptions, run_session, split_faults

    t0 = time.perf_counter()
    record: dict[str, Any] = {
        "schema": RESULT_SCHEMA,
        "id": task["id"],
        "outcome": "error",
        "final_m": None,
        "max_tracking_m": None,
        "fault_reason": None,
        "detail": None,
        "run_dir": None,
    }
    try:
        cfg = load_robot_config(task["hw"], dict(task["overrides"]))
        plan = load_plan(task["plan_file"], rate_hz=cfg.control.rate_hz, limits=cfg.limits)
        stalls, sim_faults = split_faults(task["faults"], cfg, sim=True)
        run = RunSpec(
            plan=plan,
            settle_s=task["settle_s"],
            hold_s=task["hold_s"],
            lockstep=True,
            stalls=stalls,
        )
        res = run_session(
            SessionOptions(
                cfg=cfg,
                spec=run,
                sim=True,
                sim_faults=sim_faults,
                log_dir=Path(task["runs_dir"]),
                run_name=task["id"],
                install_signal_handlers=False,
            )
        )
    except BallbotError as exc:  # e.g. a combination of overrides the loader refuses
        record["detail"] = str(exc)
    except Exception as exc:  # a bug: recorded (and failed), the campaign goes on
        record["detail"] = f"internal error: {type(exc).__name__}: {exc}"
    else:
        s = res.summary
        if s["end"] not in ("completed", "fault"):  # a stop request is not a result
            raise KeyboardInterrupt(f"scenario {task['id']} ended by {s['end']}")
        record["outcome"] = "reached" if s["end"] == "completed" else "fault"
        record["final_m"] = _finite(s["final_position_error_m"])
        record["max_tracking_m"] = _finite(s["max_tracking_error_m"])
        if s["fault"]:
            text = str(s["fault"]["reason"])
            record["fault_reason"] = text.split(":", 1)[0]
            record["detail"] = text
        record["run_dir"] = str(res.run_dir)
    criteria = Criteria(**task["criteria"])
    record["passed"] = judge(record, task["expect"], criteria)
    keep = task["keep"]
    if record["run_dir"] and (keep == "none" or (keep == "failing" and record["passed"])):
        shutil.rmtree(record["run_dir"], ignore_errors=True)
        record["run_dir"] = None
    record["wall_s"] = time.perf_counter() - t0
    return record


def _finite(v: Any) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


# --- backends ------------------------------------------------------------------------------


def _local(tasks: Sequence[Mapping[str, Any]], workers: int) -> Iterator[dict[str, Any]]:
    """Results as they complete, from a local pool of ``spawn``ed worker processes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_worker_init,
    )
    finished = False
    try:
        futures = [ex.submit(run_scenario, t) for t in tasks]
        for f in as_completed(futures):
            yield f.result()
        finished = True
    finally:
        if finished:
            ex.shutdown(wait=True)
        # On an interrupt: drop the queued scenarios and end the running ones now (their
        # results were not recorded, so --resume runs them again).
        processes = [] if finished else list(getattr(ex, "_processes", {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            with contextlib.suppress(Exception):
                proc.terminate()


def _dask(tasks: Sequence[Mapping[str, Any]], address: str) -> Iterator[dict[str, Any]]:
    """Results as they complete, from a Dask ``distributed`` scheduler at ``address``."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise UsageError("--dask needs the distributed package: pip install distributed") from None
    try:
        client = Client(address, timeout=30)  # the default client: as_completed uses it
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(f"--dask {address}: cannot connect ({exc})") from None
    futures = []
    try:
        futures = [
            client.submit(run_scenario, t, key=f"ballbot-scenario-{t['id']}", pure=False)
            for t in tasks
        ]
        for f in as_completed(futures):
            yield f.result()
    finally:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        client.close()


# --- results --------------------------------------------------------------------------------


def read_results(path: Path) -> dict[str, dict[str, Any]]:
    """Finished scenarios by id from ``results.jsonl`` (a torn last line is dropped)."""
    out: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return out
    with open(path, "rb") as fh:
        data = fh.read()
    good = 0
    for line in data.splitlines(keepends=True):
        if not line.endswith(b"\n"):
            break  # the process died while writing it: the scenario runs again
        try:
            rec = json.loads(line)
        except ValueError:
            break
        if not isinstance(rec, dict) or rec.get("schema") != RESULT_SCHEMA:
            raise UsageError(f"{path}: not a campaign results file")
        out[rec["id"]] = rec
        good += len(line)
    if good != len(data):
        with open(path, "rb+") as fh:  # cut the torn line so appends start on a fresh one
            fh.truncate(good)
    return out


class _ResultLog:
    """Appends one JSON line per finished scenario, fsynced: survives a kill."""

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed by close()

    def append(self, record: Mapping[str, Any]) -> None:
        self._fh.write(json.dumps(record, sort_keys=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def _value_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def csv_rows(
    spec: CampaignSpec, cells: Sequence[Scenario], results: Mapping[str, Mapping[str, Any]]
) -> list[dict[str, str]]:
    """One row per scenario in matrix order: id, axes, outcome, errors, reason, wall, dir."""
    rows = []
    for sc in cells:
        r = results[sc.id]
        row = {"id": sc.id, "plan": sc.plan}
        row.update({k: _value_text(v) for k, v in sc.overrides})
        row.update(
            {
                "fault": sc.fault.label,
                "push": sc.push.label,
                "expect": sc.expect,
                "outcome": r["outcome"],
                "passed": "1" if judge(r, sc.expect, spec.criteria) else "0",
                "final_m": _value_text(r["final_m"]),
                "max_tracking_m": _value_text(r["max_tracking_m"]),
                "fault_reason": r["fault_reason"] or "",
                "detail": r["detail"] or "",
                "wall_s": f"{r['wall_s']:.3f}",
                "run_dir": r["run_dir"] or "",
            }
        )
        rows.append(row)
    return rows


def write_csv(path: Path, rows: Sequence[Mapping[str, str]]) -> None:
    """``results.csv``, atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(path, buf.getvalue().encode())


def _nominal(base_cfg: Any, key: str) -> Any:
    node: Any = config_to_dict(base_cfg)
    for part in key.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def envelope(
    spec: CampaignSpec, rows: Sequence[Mapping[str, str]], base_cfg: Any
) -> dict[str, Any]:
    """Per envelope axis: passing values with the other envelope axes nominal, and with any."""
    out: dict[str, Any] = {}
    for key in spec.envelope_axes:
        values = dict(spec.axes)[key]
        others = [k for k in spec.envelope_axes if k != key]
        nominal = {
            k: _value_text(_nearest(dict(spec.axes)[k], _nominal(base_cfg, k))) for k in others
        }
        nom = _nominal(base_cfg, key)

        def passing(
            select: Callable[[Mapping[str, str]], bool], key: str = key, values: Any = values
        ) -> list[Any]:
            ok = []
            for v in values:
                sel = [r for r in rows if r[key] == _value_text(v) and select(r)]
                if sel and all(r["passed"] == "1" for r in sel):
                    ok.append(v)
            return ok

        alone = passing(lambda r, nominal=nominal: all(r[k] == t for k, t in nominal.items()))
        jointly = passing(lambda r: True)
        out[key] = {
            "nominal": nom,
            "values": list(values),
            "passing_alone": alone,
            "passing_jointly": jointly,
            "range_alone": _contiguous(values, alone, nom),
            "range_jointly": _contiguous(values, jointly, nom),
        }
    return out


def _nearest(values: Sequence[Any], nominal: Any) -> Any:
    if nominal in values or not all(isinstance(v, (int, float)) for v in values):
        return nominal if nominal in values else values[0]
    return min(values, key=lambda v: abs(v - nominal))


MAX_BOX_CANDIDATES = 200_000  # joint boxes tried at most (a spec's grid bounds them)


def joint_boxes(
    spec: CampaignSpec, rows: Sequence[Mapping[str, str]], base_cfg: Any
) -> list[dict[str, list[Any]]] | None:
    """The largest boxes around the nominal in which every scenario passes.

    A box is one contiguous range of listed values per envelope axis, each containing the
    axis's nominal (the nearest listed); it passes when every scenario whose envelope
    values lie in it passed. Returned: the maximal passing boxes (none contains another),
    largest first (by the product of the ranges' value counts), as axis → [lo, hi]. None
    when an axis is not numeric, no scenario ran at the nominal, or the grid would need
    more than ``MAX_BOX_CANDIDATES`` boxes.
    """
    axes = list(spec.envelope_axes)
    if not axes:
        return None
    orders: list[list[Any]] = []
    starts: list[int] = []
    for key in axes:
        values = dict(spec.axes)[key]
        if not all(isinstance(v, (int, float)) for v in values):
            return None
        order = sorted(values)
        orders.append(order)
        starts.append(order.index(_nearest(order, _nominal(base_cfg, key))))
    ranges = [
        [(lo, hi) for lo in range(i + 1) for hi in range(i, len(order))]
        for order, i in zip(orders, starts, strict=True)
    ]
    if math.prod(len(r) for r in ranges) > MAX_BOX_CANDIDATES:
        return None
    # Per grid point (index per axis): did every scenario there pass (False if any failed)?
    index = [{_value_text(v): j for j, v in enumerate(order)} for order in orders]
    ok: dict[tuple[int, ...], bool] = {}
    for r in rows:
        pt = tuple(ix[r[key]] for ix, key in zip(index, axes, strict=True))
        ok[pt] = ok.get(pt, True) and r["passed"] == "1"
    if not ok.get(tuple(starts), False):
        return None
    passing = []
    for box in itertools.product(*ranges):
        points = itertools.product(*(range(lo, hi + 1) for lo, hi in box))
        if all(ok.get(pt, True) for pt in points):  # an unrun point does not fail a box
            passing.append(box)

    def inside(a: tuple[tuple[int, int], ...], b: tuple[tuple[int, int], ...]) -> bool:
        return all(bl <= al and ah <= bh for (al, ah), (bl, bh) in zip(a, b, strict=True))

    maximal = [b for b in passing if not any(c != b and inside(b, c) for c in passing)]
    maximal.sort(key=lambda b: -math.prod(hi - lo + 1 for lo, hi in b))
    return [
        {key: [order[lo], order[hi]] for key, order, (lo, hi) in zip(axes, orders, b, strict=True)}
        for b in maximal
    ]


def _contiguous(values: Sequence[Any], ok: Sequence[Any], nominal: Any) -> list[Any] | None:
    """[lo, hi]: the passing values around the nominal without a failing one in between."""
    if not all(isinstance(v, (int, float)) for v in values) or not ok:
        return None
    order = sorted(values)
    start = _nearest(order, nominal)
    if start not in ok:
        return None
    i = j = order.index(start)
    while i > 0 and order[i - 1] in ok:
        i -= 1
    while j < len(order) - 1 and order[j + 1] in ok:
        j += 1
    return [order[i], order[j]]


def report_png(spec: CampaignSpec, rows: Sequence[Mapping[str, str]]) -> bytes | None:
    """Pass/fail map over the spec's two report axes and the error distributions (PNG)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        log.warning(
            "no report figure: matplotlib is not installed (pip install 'ballbot_rt[plot]')"
        )
        return None
    import numpy as np

    fig = Figure(figsize=(13, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_map, ax_final, ax_track = fig.subplots(1, 3)
    if spec.report_axes is not None:
        kx, ky = spec.report_axes
        xs = [_value_text(v) for v in dict(spec.axes)[kx]]
        ys = [_value_text(v) for v in dict(spec.axes)[ky]]
        frac = np.full((len(ys), len(xs)), np.nan)
        for iy, y in enumerate(ys):
            for ix, x in enumerate(xs):
                sel = [r for r in rows if r[kx] == x and r[ky] == y]
                if sel:
                    n_ok = sum(r["passed"] == "1" for r in sel)
                    frac[iy, ix] = n_ok / len(sel)
                    ax_map.text(ix, iy, f"{n_ok}/{len(sel)}", ha="center", va="center", fontsize=7)
        im = ax_map.imshow(frac, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
        ax_map.set_xticks(range(len(xs)), xs, rotation=45, fontsize=7)
        ax_map.set_yticks(range(len(ys)), ys, fontsize=7)
        ax_map.set(xlabel=kx, ylabel=ky, title="passed / scenarios (over the other axes)")
        fig.colorbar(im, ax=ax_map, label="fraction passed")
    else:
        ax_map.set_axis_off()
    for ax, col, bound, what in (
        (ax_final, "final_m", spec.criteria.final_error_m, "final position error"),
        (ax_track, "max_tracking_m", spec.criteria.max_tracking_m, "max tracking error"),
    ):
        every = [float(r[col]) * 1e3 for r in rows if r[col]]
        bins = np.linspace(0.0, max(every, default=1.0) or 1.0, 31)  # shared by both
        for outcome, colour in (("1", "tab:green"), ("0", "tab:red")):
            vals = [float(r[col]) * 1e3 for r in rows if r[col] and r["passed"] == outcome]
            if vals:
                ax.hist(vals, bins=bins, alpha=0.6, color=colour,
                        label=("passed" if outcome == "1" else "failed") + f" ({len(vals)})")  # fmt: skip
        if bound is not None:
            ax.axvline(bound * 1e3, color="k", ls="--", lw=0.8, label="criterion")
        ax.set(xlabel=f"{what} [mm]", ylabel="scenarios", title=what)
        ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def check_keep(keep: str) -> str:
    """``--keep``'s value, or UsageError."""
    if keep not in KEEP_CHOICES:
        raise UsageError(f"--keep: expected one of {', '.join(KEEP_CHOICES)}, got {keep!r}")
    return keep


# --- the campaign ---------------------------------------------------------------------------


class _Progress:
    """One self-overwriting bar on stderr when it is a terminal; silent otherwise."""

    def __init__(self, total: int, done: int, stream: TextIO | None = None) -> None:
        self.stream = stream
        self.enabled = stream is not None and bool(getattr(stream, "isatty", lambda: False)())
        self.total = total
        self.done = done
        self.failed = 0
        self.t0 = time.monotonic()
        self.start = done

    def update(self, passed: bool) -> None:
        self.done += 1
        self.failed += 0 if passed else 1
        if not self.enabled:
            return
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        ran = self.done - self.start
        eta = (time.monotonic() - self.t0) / ran * (self.total - self.done) if ran else 0.0
        assert self.stream is not None
        self.stream.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
            f"{self.failed} failed · eta {eta:4.0f} s "
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.stream is not None:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class CampaignResult:
    """A finished campaign: its rows (matrix order), envelope and output files."""

    rows: list[dict[str, str]]
    envelope: dict[str, Any]
    out_dir: Path
    ran: int  # scenarios run by this call (the rest were resumed from results.jsonl)
    wall_s: float
    boxes: list[dict[str, list[Any]]] | None = None  # joint_boxes: largest all-pass boxes

    @property
    def failed(self) -> int:
        """Scenarios that did not meet their criteria."""
        return sum(r["passed"] != "1" for r in self.rows)


def _prepare_plans(spec: CampaignSpec, out_dir: Path, base_cfg: Any) -> dict[str, Path]:
    """Plan files by label; ``{static: [x, y]}`` entries are planned into OUT/plans/."""
    files: dict[str, Path] = {}
    for case in spec.plans:
        if case.path is not None:
            files[case.label] = case.path.resolve()
            continue
        from ..planner.optimize import plan_static
        from ..planner.planfile import save_plan

        assert case.static_to is not None
        target = out_dir / "plans" / f"{case.label}.npz"
        target.parent.mkdir(parents=True, exist_ok=True)
        save_plan(plan_static(base_cfg, (0.0, 0.0), case.static_to), target)
        files[case.label] = target.resolve()
    return files


def run_campaign(
    spec: CampaignSpec,
    out_dir: str | Path,
    *,
    workers: int = 1,
    dask: str | None = None,
    keep: str = "failing",
    resume: bool = False,
    progress: TextIO | None = None,
) -> CampaignResult:
    """Run (or resume) a campaign; returns its rows, envelope and where the files are."""
    check_keep(keep)
    t0 = time.perf_counter()
    out = Path(out_dir)
    jsonl = out / RESULTS_JSONL
    if jsonl.exists() and jsonl.stat().st_size and not resume:
        raise UsageError(
            f"{out} already holds a campaign's results: --resume continues it, or choose "
            "another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    base_cfg = load_robot_config(spec.hw)
    plan_files = _prepare_plans(spec, out, base_cfg)
    cells = scenarios(spec, plan_files)
    done = read_results(jsonl) if resume else {}
    wanted = {sc.id for sc in cells}
    done = {k: v for k, v in done.items() if k in wanted}
    criteria = {
        "final_error_m": spec.criteria.final_error_m,
        "max_tracking_m": spec.criteria.max_tracking_m,
        "expect": spec.criteria.expect,
    }
    runs_dir = (out / "runs").resolve()
    tasks = [
        {
            "id": sc.id,
            "hw": str(spec.hw),
            "overrides": [list(o) for o in sc.overrides],
            "plan_file": str(plan_files[sc.plan]),
            "faults": [*sc.fault.specs, *sc.push.specs],
            "settle_s": spec.settle_s,
            "hold_s": spec.hold_s,
            "runs_dir": str(runs_dir),
            "keep": keep,
            "expect": sc.expect,
            "criteria": criteria,
        }
        for sc in cells
        if sc.id not in done
    ]
    meta = {
        "schema": "ballbot-campaign/1",
        "spec": spec.source,
        "name": spec.name,
        "scenarios": len(cells),
        "axes": list(spec.axis_keys),
    }
    with atomic_path(out / "campaign.json") as tmp:
        tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    bar = _Progress(len(cells), len(done), progress)
    results = dict(done)
    ran = 0
    if tasks:
        runs_dir.mkdir(parents=True, exist_ok=True)
        stream: Iterable[dict[str, Any]] = (
            _dask(tasks, dask) if dask else _local(tasks, max(1, min(workers, len(tasks))))
        )
        rlog = _ResultLog(jsonl)
        try:
            for rec in stream:
                rlog.append(rec)
                results[rec["id"]] = rec
                ran += 1
                bar.update(bool(rec["passed"]))
        finally:
            rlog.close()
            bar.close()
            with contextlib.suppress(Exception):
                stream.close()  # type: ignore[attr-defined]
    rows = csv_rows(spec, cells, results)
    write_csv(out / "results.csv", rows)
    env = envelope(spec, rows, base_cfg)
    boxes = joint_boxes(spec, rows, base_cfg)
    with atomic_path(out / "envelope.json") as tmp:
        doc = {**env, "boxes_jointly": boxes} if env else env
        tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    png = report_png(spec, rows)
    if png is not None:
        write_bytes_atomic(out / "report.png", png)
    return CampaignResult(rows, env, out, ran, time.perf_counter() - t0, boxes)


def format_result(res: CampaignResult) -> str:
    """The campaign as text: counts, outcomes, envelope, files."""
    n = len(res.rows)
    by_outcome: dict[str, int] = {}
    for r in res.rows:
        k = r["outcome"] + (f" ({r['fault_reason']})" if r["fault_reason"] else "")
        by_outcome[k] = by_outcome.get(k, 0) + 1
    lines = [
        f"campaign: {n} scenarios ({res.ran} run now, {n - res.ran} resumed), "
        f"{n - res.failed} passed, {res.failed} failed, {res.wall_s:.1f} s",
        "  outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(by_outcome.items())),
    ]
    for key, e in res.envelope.items():
        lines.append(
            f"  envelope {key} (nominal {e['nominal']}): alone {e['range_alone']}, "
            f"jointly {e['range_jointly']}"
        )
    if res.boxes:
        b = res.boxes[0]
        lines.append(
            f"  largest all-pass box ({len(res.boxes)} maximal): "
            + " × ".join(f"{k} {lo}…{hi}" for k, (lo, hi) in b.items())
        )
    lines.append(f"  results {res.out_dir / 'results.csv'}")
    return "\n".join(lines)
