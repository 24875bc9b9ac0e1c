"""The README's safety table is the FaultReason enum, row for row."""

from __future__ import annotations

import re
from pathlib import Path

from ballbot_rt.runtime.reasons import FaultReason, markdown_table

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_safety_table_is_generated_from_the_enum() -> None:
    text = README.read_text(encoding="utf-8")
    m = re.search(r"<!-- safety-table:[^>]*-->\n(.*?)\n<!-- /safety-table -->", text, re.S)
    assert m, "README has no safety-table block"
    assert m.group(1) == markdown_table(), (
        "README safety table out of date: paste ballbot_rt.runtime.reasons.markdown_table()"
    )
    for r in FaultReason:
        assert f"`{r.key}`" in m.group(1)
