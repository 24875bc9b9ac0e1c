"""Every protocol fact lives in ``ballbot_rt/protocol/``: nothing else re-codes one.

Scans the AST of every module outside ``protocol/`` (package and ``tools/``) for what would
be a second home of a wire fact: a DBC message or signal name as a string literal, the
4-bit counter arithmetic (``& 0xF``, ``% 16``), a node-state or drive-state value table,
or the fault-bit names. The facts themselves come from the DBC, so the test follows it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from ballbot_rt.config import load_config
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.constants import DriveFault, DriveState, NodeState

ROOT = Path(__file__).resolve().parents[2]
SOURCES = sorted(
    p
    for p in [*(ROOT / "ballbot_rt").rglob("*.py"), *(ROOT / "tools").glob("*.py")]
    if "protocol" not in p.relative_to(ROOT).parts
)


def _facts() -> tuple[set[str], set[str]]:
    codec = Codec.from_config(load_config())
    messages = {m.name for m in codec}
    signals = {s.name for m in codec for s in m.signals if s.name not in ("CRC", "Counter")}
    fault_bits = {f.name.lower() for f in DriveFault}  # type: ignore[union-attr]
    return messages | signals, fault_bits


WIRE_NAMES, FAULT_BIT_NAMES = _facts()
PRAGMA = "# protocol-fact-ok"  # a deliberate re-coding (e.g. a benchmark's alternative)
STATE_NAMES = {s.name for s in NodeState} | {s.name for s in DriveState}


def _violations(path: Path, wire_names: set[str]) -> list[str]:
    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text, filename=str(path))
    lines = text.splitlines()
    out: list[str] = []
    where = path.relative_to(ROOT)
    exempt: set[int] = set()  # a function marked "# protocol-fact-ok" on its def line
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef) and PRAGMA in lines[fn.lineno - 1]:
            exempt |= set(range(fn.lineno, (fn.end_lineno or fn.lineno) + 1))
    for node in ast.walk(tree):
        if getattr(node, "lineno", 0) in exempt:
            continue
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            if node.value in wire_names:
                out.append(f"{where}:{node.lineno}: wire name {node.value!r}")
        elif isinstance(node, ast.BinOp) and isinstance(node.right, ast.Constant):
            op, value = type(node.op), node.right.value
            if (op is ast.BitAnd and value == 0xF) or (op is ast.Mod and value == 16):
                out.append(f"{where}:{node.lineno}: counter arithmetic ({ast.unparse(node)})")
        elif isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            names = {e.value for e in node.elts if isinstance(e, ast.Constant)}
            if len(names & FAULT_BIT_NAMES) >= 3:
                out.append(f"{where}:{node.lineno}: a list of fault-bit names")
        elif isinstance(node, ast.ClassDef):
            members = {
                t.id
                for stmt in node.body
                if isinstance(stmt, ast.Assign)
                for t in stmt.targets
                if isinstance(t, ast.Name)
            }
            if len(members & STATE_NAMES) >= 3:
                out.append(f"{where}:{node.lineno}: a node/drive state table ({node.name})")
    return out


def test_sources_found() -> None:
    assert len(SOURCES) > 20
    assert not any("protocol" in p.parts[-2] for p in SOURCES)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_protocol_fact_outside_protocol(path: Path) -> None:
    assert _violations(path, WIRE_NAMES) == []


def test_detector_catches_each_kind(tmp_path: Path) -> None:
    """The scan is not vacuous: each kind of re-coded fact is reported."""
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import enum\n"
        "CYCLIC = ('IMU_ANGLES', 'IMU_RATES')\n"
        "c = k & 0xF\n"
        "d = k % 16\n"
        "BITS = ('overcurrent', 'overtemp', 'encoder')\n"
        "class S(enum.IntEnum):\n    BOOT = 0\n    OPERATIONAL = 2\n    STOPPED = 3\n",
        encoding="utf-8",
    )
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        found = _violations(bad, WIRE_NAMES)
    finally:
        ROOT = saved
    kinds = " ".join(found)
    assert "wire name 'IMU_ANGLES'" in kinds
    assert kinds.count("counter arithmetic") == 2
    assert "fault-bit names" in kinds
    assert "state table" in kinds
