"""Diagnostics go through ``logging``; only the CLI prints (results on stdout, one line)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LIBRARY = sorted(
    p for p in (ROOT / "ballbot_rt").rglob("*.py") if "cli" not in p.relative_to(ROOT).parts
)


def _prints(path: Path) -> list[int]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [
        node.lineno
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id == "print"
    ]


@pytest.mark.parametrize("path", LIBRARY, ids=lambda p: str(p.relative_to(ROOT)))
def test_library_code_does_not_print(path: Path) -> None:
    assert _prints(path) == [], f"{path}: use logging.getLogger(__name__), the CLI prints"


def test_detector_sees_a_print(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("import sys\nprint('x', file=sys.stderr)\n", encoding="utf-8")
    assert _prints(f) == [2]
