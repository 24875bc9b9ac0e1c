"""Bad plan files: each class refused by ``show``, ``plot`` and ``run`` with one line, exit 2.

The semantic cases keep every other invariant intact (pos = r(θ + φ), the time grid), so
the refusal is the one the case is about. The resource cases run in a subprocess under a
1 GiB address-space limit: a header claiming a billion rows, a decompression bomb, a huge
meta, a zip directory of 65535 entries, device files.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.errors import PlanError
from ballbot_rt.planner.planfile import MAX_META_DEPTH, load_plan

from ..config.helpers import plan_refused_everywhere, run_under_memory_limit
from ..conftest import PLANS

GOOD = PLANS / "1m_diag.npz"
R_M = 0.1058


def arrays() -> dict:
    with np.load(GOOD, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def meta_of(a: dict) -> dict:
    return json.loads(str(a["meta"][()]))


def write_npz(path: Path, a: dict) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for k, v in a.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(v), allow_pickle=False)
            zf.writestr(f"{k}.npy", buf.getvalue())
    return path


def with_meta(a: dict, edit: Callable[[dict], None]) -> dict:
    m = meta_of(a)
    edit(m)
    return {**a, "meta": np.array(json.dumps(m))}


def meta_text(a: dict, text: str) -> dict:
    return {**a, "meta": np.array(text)}


def consistent(a: dict, **cols: np.ndarray) -> dict:
    """Replace theta/dtheta/phi/dphi columns and recompute pos/vel = r(θ + φ)."""
    b = {**a, **cols}
    b["pos"] = R_M * (b["theta"] + b["phi"])
    b["vel"] = R_M * (b["dtheta"] + b["dphi"])
    return b


def scaled_dphi(a: dict) -> dict:
    return consistent(a, dphi=a["dphi"] * 1.01)


def theta_jump(a: dict) -> dict:
    th = a["theta"].copy()
    th[3000:] += 0.001 / R_M  # a 1 mm step of the floor position
    return consistent(a, theta=th)


def dtheta_spike(a: dict) -> dict:
    d = a["dtheta"].copy()
    d[3000, 0] += 0.05
    return consistent(a, dtheta=d)


def phi_step(a: dict) -> dict:
    p = a["phi"].copy()
    p[1000:, 1] += 1e-4
    return consistent(a, phi=p)


def keep_rows(a: dict, rows: slice) -> dict:
    """A window of the plan, re-based to start at t = 0 and pos = 0."""
    b = {k: v[rows] for k, v in a.items() if k != "meta"}
    n = b["t"].shape[0]
    b["t"] = np.arange(n) / 500.0
    b["theta"] = b["theta"] - (b["pos"][0] / R_M)
    b = consistent({**b, "meta": a["meta"]})
    return with_meta(b, lambda m: m.update(t_f=(n - 1) / 500.0))


def deep_json(depth: int) -> str:
    return '{"x": ' * depth + "1" + "}" * depth


def setter(path: str, value) -> Callable[[dict], None]:
    def edit(m: dict) -> None:
        *parents, last = path.split(".")
        node = m
        for p in parents:
            node = node[p]
        if value is _DELETE:
            del node[last]
        else:
            node[last] = value

    return edit


_DELETE = object()

# name → (make the bad arrays from the good ones, what the line must contain)
CASES: dict[str, tuple[Callable[[dict], dict], str]] = {
    # derivatives, jumps, static ends
    "dphi 1 % off its phi": (scaled_dphi, "field 'dphi': not the derivative of 'phi'"),
    "dphi doubled": (lambda a: consistent(a, dphi=2 * a["dphi"]), "'dphi'"),
    "ddphi doubled": (lambda a: {**a, "ddphi": 2 * a["ddphi"]}, "field 'ddphi'"),
    "ddphi of another plan": (lambda a: {**a, "ddphi": a["ddphi"][::-1].copy()}, "field 'ddphi'"),
    "position jumps 1 mm": (theta_jump, "'theta' jumps"),
    "ball rate spike": (dtheta_spike, "field 'dtheta'"),
    "tilt steps": (phi_step, "field 'dphi'"),
    "dtheta zero": (lambda a: consistent(a, dtheta=np.zeros_like(a["dtheta"])), "field 'dtheta'"),
    "start not static": (lambda a: keep_rows(a, slice(1000, None)), "the start is not static"),
    "end not static": (lambda a: keep_rows(a, slice(0, 4000)), "the end is not static"),
    "pos inconsistent": (lambda a: {**a, "pos": a["pos"] * 1.001}, "field 'pos'"),
    "tau_ff infinite": (
        lambda a: {**a, "tau_ff": np.where(a["t"][:, None] > 3, np.inf, a["tau_ff"])},
        "non-finite",
    ),
    "big-endian floats": (lambda a: {**a, "phi": a["phi"].astype(">f8")}, "float64"),
    # meta: one schema, every field typed and range-checked
    "rate as a string": (lambda a: with_meta(a, setter("rate_hz", "500")), "meta.rate_hz"),
    "rate 1 MHz": (lambda a: with_meta(a, setter("rate_hz", 1e6)), "meta.rate_hz"),
    "t_f of a year": (lambda a: with_meta(a, setter("t_f", 3.15e7)), "meta.t_f"),
    "t_f not whole cycles": (lambda a: with_meta(a, setter("t_f", 11.8941)), "meta.t_f"),
    "schema wrong": (lambda a: with_meta(a, setter("schema", "ballbot-plan/2")), "meta.schema"),
    "residual a string": (
        lambda a: with_meta(a, setter("planner.residuals.max_pos_m", "small")),
        "meta.planner.residuals.max_pos_m",
    ),
    "residual missing": (
        lambda a: with_meta(a, setter("planner.residuals.max_vel_mps", _DELETE)),
        "meta.planner.residuals.max_vel_mps",
    ),
    "objective a list": (
        lambda a: with_meta(a, setter("planner.objective", [1])),
        "meta.planner.objective",
    ),
    "iterations fractional": (
        lambda a: with_meta(a, setter("planner.iterations", 1.5)),
        "meta.planner.iterations",
    ),
    "method a number": (lambda a: with_meta(a, setter("planner.method", 3)), "meta.planner.method"),
    "start one coordinate": (
        lambda a: with_meta(a, setter("start.pos_m", [0.0])),
        "meta.start.pos_m",
    ),
    "goal not an object": (lambda a: with_meta(a, setter("goal", "there")), "meta.goal"),
    "torque per amp zero": (
        lambda a: with_meta(a, setter("limits.torque_per_amp_nm", 0)),
        "meta.limits.torque_per_amp_nm",
    ),
    "current limit a string": (
        lambda a: with_meta(a, setter("limits.max_current_a", "20")),
        "meta.limits.max_current_a",
    ),
    "vias not a list": (lambda a: with_meta(a, setter("vias", "none")), "meta.vias"),
    "via after t_f": (
        lambda a: with_meta(
            a, setter("vias", [{"pos_m": [0, 0], "vel_mps": [0, 0], "t_s": 100.0}])
        ),
        "meta.vias[0].t_s",
    ),
    "peak tilt null": (
        lambda a: with_meta(a, setter("peaks.tilt_deg", None)),
        "meta.peaks.tilt_deg",
    ),
    "ball radius negative": (
        lambda a: with_meta(a, setter("model.r_ball_m", -0.1)),
        "meta.model.r_ball_m",
    ),
    "model field missing": (
        lambda a: with_meta(a, setter("model.g_mps2", _DELETE)),
        "meta.model.g_mps2",
    ),
    "unknown meta field": (lambda a: with_meta(a, setter("hack", 1)), "meta.hack: unknown field"),
    "source_config a dict": (
        lambda a: with_meta(a, setter("source_config", {})),
        "meta.source_config",
    ),
    "meta NaN": (
        lambda a: meta_text(a, json.dumps(meta_of(a)).replace('"t_f": 11.894', '"t_f": NaN')),
        "NaN",
    ),
    "meta nested 20 deep": (
        lambda a: with_meta(a, setter("planner.parameters", json.loads(deep_json(20)))),
        f"nested deeper than {MAX_META_DEPTH}",
    ),
    "meta nested 20000 deep": (
        lambda a: meta_text(a, deep_json(20_000)),
        f"nested deeper than {MAX_META_DEPTH}",
    ),
    "meta not an object": (lambda a: meta_text(a, "[1, 2]"), "JSON object"),
    "meta 5000-digit integer": (
        lambda a: meta_text(
            a, json.dumps(meta_of(a)).replace('"iterations": 11', '"iterations": ' + "9" * 5000)
        ),
        "field 'meta'",
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_plan_refused_by_show_plot_and_run(case, tmp_path, capsys) -> None:
    make, needle = CASES[case]
    path = write_npz(tmp_path / "bad.npz", make(arrays()))
    line = plan_refused_everywhere(path, tmp_path, capsys)
    assert needle in line and str(path) in line, line


def test_each_case_breaks_only_its_own_invariant(tmp_path) -> None:
    # The unchanged arrays load; the cases differ from them.
    good = write_npz(tmp_path / "good.npz", arrays())
    assert load_plan(good).n_rows == 5948
    a = arrays()
    for name, (make, _) in CASES.items():
        b = make(arrays())
        assert any(
            b[k].shape != a[k].shape or b[k].dtype != a[k].dtype or not np.array_equal(b[k], a[k])
            for k in a
        ), name


def test_zip_structure_refused(tmp_path, capsys) -> None:
    a = arrays()
    dup = tmp_path / "dup.npz"
    write_npz(dup, a)
    with zipfile.ZipFile(dup, "a") as zf, pytest.warns(UserWarning, match="Duplicate"):
        zf.writestr("t.npy", b"x")
    single = tmp_path / "single.npz"
    with open(single, "wb") as f:
        np.save(f, a["t"])
    d = tmp_path / "dir.npz"
    d.mkdir()
    fifo = tmp_path / "fifo.npz"
    os.mkfifo(fifo)  # opening it must not hang
    for i, (path, needle) in enumerate(
        [(dup, "duplicate entries"), (single, "single .npy"), (d, "not a regular file"),
         (fifo, "not a regular file")]
    ):  # fmt: skip
        work = tmp_path / f"w{i}"
        work.mkdir()
        assert needle in plan_refused_everywhere(path, work, capsys)


# --- resource cases ----------------------------------------------------------------------


def _npy_header(dtype: str, shape: tuple[int, ...]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": dtype, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()


def _billion_rows(path: Path) -> None:
    """'t' claims 10⁹ rows (8 GB); the data is 8 bytes."""
    a = arrays()
    write_npz(path, {k: v for k, v in a.items() if k != "t"})
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("t.npy", _npy_header("<f8", (10**9,)) + bytes(8))


def _bomb(path: Path) -> None:
    """'t' deflates to 1.5 GiB of zeros from ~7 MB (a valid deflate stream)."""
    a = arrays()
    write_npz(path, {k: v for k, v in a.items() if k != "t"})
    header = _npy_header("<f8", (a["t"].shape[0],))
    c = zlib.compressobj(1, zlib.DEFLATED, -15)
    chunk = bytes(1 << 20)
    first = c.compress(header + chunk) + c.flush(zlib.Z_SYNC_FLUSH)
    steady = c.compress(chunk) + c.flush(zlib.Z_SYNC_FLUSH)  # refers only to zeros: repeatable
    n_chunks = 1536
    body = first + steady * (n_chunks - 1) + c.flush()
    size = len(header) + n_chunks * len(chunk)
    _append_raw_member(path, "t.npy", body, size)


def _append_raw_member(path: Path, name: str, deflated: bytes, size: int) -> None:
    """Add a deflated member whose bytes we made ourselves (CRC left 0: never checked)."""
    with zipfile.ZipFile(path, "a") as zf:
        info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
        info.compress_type = zipfile.ZIP_DEFLATED
        zf.writestr(info, b"")  # placeholder, replaced below
    raw = path.read_bytes()
    # rebuild: everything before the placeholder's local header, then our member, then the
    # central directory with the sizes patched
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
    ph = infos[-1]
    head = raw[: ph.header_offset]
    fname = name.encode()
    local = (
        struct.pack(
            "<4s5H3L2H", b"PK\x03\x04", 20, 0, 8, 0, 0x21, 0, len(deflated), size, len(fname), 0
        )
        + fname
    )
    entries = []
    for info in infos:
        if info is ph:
            offset, csize, usize = len(head), len(deflated), size
        else:
            offset, csize, usize = info.header_offset, info.compress_size, info.file_size
        fn = info.filename.encode()
        entries.append(struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, info.compress_type, 0, 0x21,
                                   info.CRC if info is not ph else 0, csize, usize, len(fn), 0, 0, 0, 0,
                                   0, offset) + fn)  # fmt: skip
    cd = b"".join(entries)
    body = head + local + deflated
    eocd = struct.pack(
        "<4s4H2LH", b"PK\x05\x06", 0, 0, len(infos), len(infos), len(cd), len(body), 0
    )
    path.write_bytes(body + cd + eocd)


def _huge_meta(path: Path) -> None:
    a = arrays()
    m = meta_of(a)
    m["planner"]["parameters"]["padding"] = "x" * (3 * 1024**2)
    write_npz(path, {**a, "meta": np.array(json.dumps(m))})


def _many_entries(path: Path) -> None:
    """A zip whose directory claims 65535 entries (zipfile would build them all)."""
    write_npz(path, arrays())
    raw = bytearray(path.read_bytes())
    at = raw.rfind(b"PK\x05\x06")
    raw[at + 8 : at + 12] = struct.pack("<2H", 0xFFFF, 0xFFFF)
    path.write_bytes(bytes(raw))


def test_resource_cases_are_refused_before_allocating(tmp_path) -> None:
    makers = {
        "billion.npz": (_billion_rows, "expected shape (5948,)"),
        "bomb.npz": (_bomb, "field 't'"),
        "meta.npz": (_huge_meta, "larger than"),
        "entries.npz": (_many_entries, "zip directory"),
    }
    cases = {}
    for name, (make, needle) in makers.items():
        make(tmp_path / name)
        cases[str(tmp_path / name)] = needle
    sparse = tmp_path / "sparse.npz"
    write_npz(sparse, arrays())
    os.truncate(sparse, 1024**3)
    cases[str(sparse)] = "larger than"
    cases["/dev/zero"] = "not a regular file"
    logs = tmp_path / "logs"
    calls = []
    for plan in cases:
        calls.append(("plan", ["show", plan]))
        calls.append(("rt", ["run", "--plan", plan, "--sim", "--lockstep", "--log-dir", str(logs),
                             "--quiet"]))  # fmt: skip
    results = run_under_memory_limit(calls)
    for i, (plan, needle) in enumerate(cases.items()):
        (code_s, err_s), (code_r, err_r) = results[2 * i], results[2 * i + 1]
        assert code_s == code_r == 2, (plan, err_s, err_r)
        assert err_s == err_r and err_s.count("\n") == 1 and needle in err_s and plan in err_s, (
            err_s
        )
    assert not logs.exists()


def test_the_bomb_is_a_real_bomb(tmp_path) -> None:
    # the member really inflates to 1.5 GiB (read the first 64 MiB of it)
    _bomb(tmp_path / "b.npz")
    with zipfile.ZipFile(tmp_path / "b.npz") as zf:
        info = zf.getinfo("t.npy")
        assert info.file_size > 1.5 * 1024**3 and info.compress_size < 8 * 1024**2
        with zf.open(info) as f:
            f.read(1024)
            assert f.read(64 * 1024**2) == bytes(64 * 1024**2)
    with pytest.raises(PlanError, match="field 't'"):
        load_plan(tmp_path / "b.npz")
