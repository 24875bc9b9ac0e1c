"""Every public function, method and class of the package has a docstring (STYLE.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = sorted((ROOT / "ballbot_rt").rglob("*.py"))


def _undocumented(path: Path) -> list[str]:
    """``"<line> <qualified name>"`` of each public def/class without a docstring.

    Public: the name does not start with ``_``, at module level or (recursively) in the
    body of a public class; functions nested in functions are not API and are skipped.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"))
    missing: list[str] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if not isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                continue
            if child.name.startswith("_"):
                continue
            if ast.get_docstring(child) is None:
                missing.append(f"{child.lineno} {prefix}{child.name}")
            if isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")

    visit(tree, "")
    return missing


@pytest.mark.parametrize("path", PACKAGE, ids=lambda p: str(p.relative_to(ROOT)))
def test_public_definitions_have_docstrings(path: Path) -> None:
    assert _undocumented(path) == [], f"{path}: one-line docstring (with units) missing"


def test_detector_sees_missing_docstrings(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text(
        "def documented() -> None:\n"
        '    """Does it."""\n'
        "def bare() -> None:\n"
        "    pass\n"
        "class Public:\n"
        "    @property\n"
        "    def value_m(self) -> float:\n"
        "        return 1.0\n"
        "    def _private(self) -> None:\n"
        "        pass\n"
        "class _Hidden:\n"
        "    def method(self) -> None:\n"
        "        pass\n"
        "async def fetch() -> None:\n"
        "    def inner() -> None:\n"
        "        pass\n",
        encoding="utf-8",
    )
    assert _undocumented(f) == ["3 bare", "5 Public", "7 Public.value_m", "14 fetch"]
