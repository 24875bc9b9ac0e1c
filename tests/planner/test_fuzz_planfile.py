"""Fuzzing the plan loader: mutated .npz files (zip bytes, .npy headers, arrays, meta).

Invariant: ``load_plan`` returns a plan or raises one one-line ``PlanError`` naming the
file; never any other exception (hypothesis, derandomized, 2000 examples). The base is a
short real plan (exact planner, 1 cm in 2 s) stored uncompressed, so each example is cheap.
"""

from __future__ import annotations

import io
import json
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.errors import PlanError
from ballbot_rt.planner.optimize import plan_static
from ballbot_rt.planner.planfile import COLUMNS, Plan, load_plan, save_plan

KEYS = ("t", *COLUMNS)


@pytest.fixture(scope="module")
def base(hw, tmp_path_factory) -> dict:
    plan = plan_static(hw, (0.0, 0.0), (0.01, 0.005), t_f_s=2.0)
    path = tmp_path_factory.mktemp("fuzz-plan") / "base.npz"
    save_plan(plan, path)
    members = {f"{k}.npy": _npy(v) for k, v in plan.arrays().items()}
    members["meta.npy"] = _npy(np.array(json.dumps(plan.meta)))
    return {
        "arrays": plan.arrays(),
        "meta": plan.meta,
        "raw": path.read_bytes(),
        "members": members,
    }


def _npz(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    return buf.getvalue()


JSON_LEAF = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**30), 10**30), st.text(max_size=8),
    st.floats(allow_nan=False, allow_infinity=False), st.sampled_from([0, -1, 1e308, 1e-308]),
)  # fmt: skip
JSON = st.recursive(
    JSON_LEAF,
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
    max_leaves=8,
)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated_meta(draw, meta: dict) -> str:
    m = json.loads(json.dumps(meta))
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(m) if p]
        path = draw(st.sampled_from(paths))
        parent = m
        for k in path[:-1]:
            parent = parent[k]
        op = draw(st.sampled_from(["set", "delete", "scale"]))
        if op == "delete" and isinstance(parent, dict):
            del parent[path[-1]]
        elif op == "scale" and isinstance(parent[path[-1]], (int, float)):
            parent[path[-1]] = parent[path[-1]] * draw(st.sampled_from([-1, 0, 0.5, 2, 1e9]))
        else:
            parent[path[-1]] = draw(JSON)
    text = json.dumps(m)
    if draw(st.booleans()):  # text-level damage too
        i = draw(st.integers(0, len(text)))
        text = (
            text[:i]
            + draw(st.sampled_from(["{", "[", "]", "NaN", "Infinity", '"', ",", ""]))
            + text[i + 1 :]
        )
    return text


@st.composite
def mutated_array(draw, arr: np.ndarray) -> np.ndarray:
    op = draw(st.sampled_from(["scale", "poke", "shape", "dtype", "shift"]))
    a = arr.copy()
    if op == "scale":
        return a * draw(st.sampled_from([0.0, -1.0, 1.0001, 2.0, 1e12]))
    if op == "poke":
        idx = tuple(draw(st.integers(0, s - 1)) for s in a.shape)
        a[idx] = draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e300, 0.0, 1e-3]))
        return a
    if op == "shape":
        n = draw(st.sampled_from([0, 1, 2, a.shape[0] - 1, a.shape[0] + 1]))
        cols = draw(st.sampled_from([(), (1,), (2,), (3,)]))
        return np.zeros((n, *cols))
    if op == "dtype":
        return a.astype(draw(st.sampled_from(["f4", ">f8", "i8", "c16", "U3", "?"])))
    return np.roll(a, draw(st.integers(1, 5)), axis=0)


@st.composite
def mutated_npz(draw, base: dict) -> bytes:
    kind = draw(st.sampled_from(["arrays", "meta", "header", "members", "bytes"]))
    if kind == "bytes":  # damage the saved (deflated) file itself
        raw = bytearray(base["raw"])
        for _ in range(draw(st.integers(1, 8))):
            raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
        if draw(st.booleans()):
            raw = raw[: draw(st.integers(0, len(raw)))]
        return bytes(raw)
    members = dict(base["members"])  # encoded once; only the mutated ones are re-encoded
    if kind == "arrays":
        for name in draw(st.lists(st.sampled_from(KEYS), min_size=1, max_size=3, unique=True)):
            members[f"{name}.npy"] = _npy(draw(mutated_array(base["arrays"][name])))
    elif kind == "meta":
        members["meta.npy"] = _npy(np.array(draw(mutated_meta(base["meta"]))))
    elif kind == "header":  # damage a .npy header's text (shape, dtype, order)
        name = draw(st.sampled_from([*KEYS, "meta"])) + ".npy"
        data = bytearray(members[name])
        i = draw(st.integers(8, 100))
        data[i] = draw(st.integers(32, 126))
        members[name] = bytes(data)
    else:
        name = draw(st.sampled_from(sorted(members)))
        op = draw(st.sampled_from(["drop", "rename", "extra", "empty"]))
        if op == "drop":
            del members[name]
        elif op == "rename":
            members[name.replace(".npy", draw(st.sampled_from([".npz", "", "2.npy"])))] = (
                members.pop(name)
            )
        elif op == "extra":
            members["extra.npy"] = _npy(np.zeros(3))
        else:
            members[name] = b""
    return _npz(members)


@pytest.fixture(scope="module")
def workdir():
    d = Path(tempfile.mkdtemp(prefix="fuzz-plan-"))
    yield d
    shutil.rmtree(d)


@pytest.mark.slow  # ~10 s of CPU (2000 examples); still run by plain `pytest -q`
@settings(
    max_examples=2000,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_loader_returns_a_plan_or_one_line(base, workdir, data) -> None:
    raw = data.draw(st.one_of(mutated_npz(base), st.binary(max_size=256)))
    path = workdir / "p.npz"
    path.write_bytes(raw)
    try:
        plan = load_plan(path)
    except PlanError as exc:
        msg = str(exc)
        assert msg.startswith(str(path)) and "\n" not in msg and len(msg) < 1000, msg
    else:
        assert isinstance(plan, Plan) and plan.n_rows >= 2
