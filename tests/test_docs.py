"""The documentation is self-contained: every ``docs/DESIGN.md §N`` citation names a section
that exists, no file points outside the repository, and relative markdown links resolve.

The checks are plain functions over ``{path: text}`` so that their own tests below can show
them failing on a broken citation, a foreign path and a dead link.
"""

from __future__ import annotations

import os
import re
import subprocess
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DESIGN = "docs/DESIGN.md"
THIS_FILE = Path(__file__).resolve().relative_to(REPO).as_posix()

#: The one citation form: ``docs/DESIGN.md §N`` or ``§N.M`` (a heading number of DESIGN.md).
CITATION = re.compile(r"(?P<path>[\w./-]*)DESIGN\.md\s*§\s*(?P<section>\d+(?:\.\d+)*)")
#: Other spellings that would not resolve to a file (``DESIGN §3``).
LOOSE_CITATION = re.compile(r"\bDESIGN\s+§")
#: Inside DESIGN.md itself, bare ``§N.M`` refers to its own sections (the paper's are roman).
SELF_REFERENCE = re.compile(r"§(\d+(?:\.\d+)*)")
#: References to things outside the repository (the development machine's shared files).
FOREIGN = ("../shared", "shared/DESIGN", "seed/", "/work/")
NUMBERED_HEADING = re.compile(r"^(#{2,6})\s+(\d+(?:\.\d+)*)\.?\s")
HEADING = re.compile(r"^(#{1,6})\s+(.+?)\s*#*\s*$")
FENCE = re.compile(r"^\s*(```|~~~)")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
_SKIP_DIRS = {".git", ".venv", "__pycache__", "runs", "build", "dist", ".hypothesis"}


# --- reading the repository ------------------------------------------------------------------


def repo_files() -> list[str]:
    """Tracked and untracked-but-not-ignored files (repo-relative, POSIX), else a tree walk."""
    if (REPO / ".git").exists():
        try:
            out = subprocess.run(
                ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                cwd=REPO,
                capture_output=True,
                check=True,
            ).stdout
            return sorted({p for p in out.decode().split("\0") if p and (REPO / p).is_file()})
        except (OSError, subprocess.CalledProcessError):
            pass
    found = []
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if d not in _SKIP_DIRS and not d.endswith(".egg-info")]
        for name in files:
            found.append((Path(root) / name).relative_to(REPO).as_posix())
    return sorted(found)


def text_files() -> dict[str, str]:
    """Every repository file that is UTF-8 text (plans and other binaries left out)."""
    texts = {}
    for rel in repo_files():
        data = (REPO / rel).read_bytes()
        if b"\0" in data[:8192]:
            continue
        try:
            texts[rel] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return texts


def outside_code(lines: Iterable[str]) -> Iterable[tuple[int, str]]:
    """(line number, line) of markdown lines outside fenced code blocks."""
    fenced = False
    for no, line in enumerate(lines, 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield no, line


# --- the checks -------------------------------------------------------------------------------


def design_sections(design_text: str) -> set[str]:
    """Section numbers of DESIGN.md's numbered headings (``## 4. CAN`` → "4", ``### 4.5`` → "4.5")."""
    return {
        m.group(2)
        for _, line in outside_code(design_text.splitlines())
        if (m := NUMBERED_HEADING.match(line))
    }


def citation_problems(texts: Mapping[str, str], sections: set[str]) -> list[str]:
    """Citations that do not resolve: wrong path, missing section, or a loose spelling."""
    problems = []
    for rel, text in texts.items():
        if rel == THIS_FILE:
            continue
        for no, line in enumerate(text.splitlines(), 1):
            for m in CITATION.finditer(line):
                where = f"{rel}:{no}: {m.group(0)!r}"
                if m.group("path") != "docs/":
                    problems.append(f"{where}: cite it as 'docs/DESIGN.md §N'")
                elif m.group("section") not in sections:
                    problems.append(f"{where}: {DESIGN} has no section {m.group('section')}")
            if LOOSE_CITATION.search(line):
                problems.append(f"{rel}:{no}: cite the design as 'docs/DESIGN.md §N'")
    return problems


def self_reference_problems(design_text: str, sections: set[str]) -> list[str]:
    """Bare ``§N.M`` inside DESIGN.md that names none of its sections."""
    return [
        f"{DESIGN}:{no}: §{m.group(1)} is not a section of this file"
        for no, line in outside_code(design_text.splitlines())
        for m in SELF_REFERENCE.finditer(line)
        if m.group(1) not in sections
    ]


def foreign_references(texts: Mapping[str, str]) -> list[str]:
    """Lines that point at files outside the repository."""
    return [
        f"{rel}:{no}: refers to {bad!r} (outside the repository)"
        for rel, text in texts.items()
        if rel != THIS_FILE
        for no, line in enumerate(text.splitlines(), 1)
        for bad in FOREIGN
        if bad in line
    ]


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: markup dropped, lower case, punctuation removed."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = text.replace("`", "").replace("*", "").strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """Every heading anchor of a markdown text (repeats get -1, -2, … like GitHub)."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in outside_code(markdown.splitlines()):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def link_problems(texts: Mapping[str, str], root: Path = REPO) -> list[str]:
    """Relative links in the markdown files that name a missing file or anchor."""
    problems = []
    for rel, text in texts.items():
        if not rel.endswith(".md"):
            continue
        for no, line in outside_code(text.splitlines()):
            for m in LINK.finditer(re.sub(r"`[^`]*`", "", line)):
                target = m.group(1).strip("<>")
                if SCHEME.match(target):
                    continue
                path_part, _, anchor = target.partition("#")
                dest = (root / rel).parent / path_part if path_part else root / rel
                dest_rel = os.path.relpath(dest, root).replace(os.sep, "/")
                where = f"{rel}:{no}: link {target!r}"
                if dest_rel.startswith("../") or not (dest_rel in texts or dest.exists()):
                    problems.append(f"{where}: no such file in the repository")
                elif anchor and dest.suffix == ".md":
                    dest_text = texts.get(dest_rel)
                    if dest_text is None:
                        dest_text = dest.read_text(encoding="utf-8")
                    if anchor not in anchors(dest_text):
                        problems.append(f"{where}: {dest_rel} has no heading #{anchor}")
    return problems


# --- the repository ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def texts() -> dict[str, str]:
    found = text_files()
    assert DESIGN in found and "ballbot_rt/model.py" in found, "repository scan found nothing"
    return found


@pytest.fixture(scope="module")
def sections(texts: dict[str, str]) -> set[str]:
    return design_sections(texts[DESIGN])


def test_design_sections_are_numbered_consistently(texts: dict[str, str]) -> None:
    numbers = [
        m.group(2)
        for _, line in outside_code(texts[DESIGN].splitlines())
        if (m := NUMBERED_HEADING.match(line))
    ]
    assert len(numbers) == len(set(numbers)), "a section number is used twice"
    top = [int(n) for n in numbers if "." not in n]
    assert top == list(range(1, len(top) + 1)), f"top-level sections not 1..N in order: {top}"
    for n in numbers:
        assert n.rpartition(".")[0] in {"", *numbers}, f"§{n} has no parent section"


def test_safety_section_lists_exactly_the_fault_reasons(texts: dict[str, str]) -> None:
    """§5.5's table is the design's view of ``FaultReason``: same names, none missing."""
    from ballbot_rt.runtime.reasons import FaultReason

    text = texts[DESIGN]
    section = text[text.index("### 5.5 ") :]
    section = section[: section.index("\n### ")]
    listed = re.findall(r"^\| `(\w+)` \|", section, flags=re.MULTILINE)
    assert sorted(listed) == sorted(r.key for r in FaultReason)


def test_every_design_citation_resolves(texts: dict[str, str], sections: set[str]) -> None:
    assert citation_problems(texts, sections) == []


def test_design_doc_refers_only_to_its_own_sections(
    texts: dict[str, str], sections: set[str]
) -> None:
    assert self_reference_problems(texts[DESIGN], sections) == []


def test_nothing_refers_outside_the_repository(texts: dict[str, str]) -> None:
    assert foreign_references(texts) == []


def test_markdown_links_resolve(texts: dict[str, str]) -> None:
    assert link_problems(texts) == []


# --- the checks themselves ------------------------------------------------------------------


def test_citation_check_catches_a_missing_section() -> None:
    sections = design_sections("# t\n## 1. Model\n### 1.2 Equations\n```\n## 9. in code\n```\n")
    assert sections == {"1", "1.2"}
    good = {"a.py": '"""Model (docs/DESIGN.md §1.2)."""'}
    assert citation_problems(good, sections) == []
    for text in ("see docs/DESIGN.md §1.3", "docs/DESIGN.md §9", "(docs/DESIGN.md §2)."):
        problems = citation_problems({"a.py": text}, sections)
        assert len(problems) == 1 and "no section" in problems[0], text


def test_citation_check_catches_other_paths_and_spellings() -> None:
    sections = {"1", "4"}
    for text in ("DESIGN.md §4", "../shared/DESIGN.md §4", "see DESIGN §4"):
        assert len(citation_problems({"a.md": text}, sections)) == 1, text


def test_foreign_reference_check() -> None:
    assert foreign_references({"a.md": "Read `../shared/DESIGN.md` first"}) != []
    assert foreign_references({"a.py": "# OCR in seed/000.txt"}) != []
    assert foreign_references({"a.py": "# the shared t_f of both planes"}) == []


def test_self_reference_check() -> None:
    design = "## 1. A\n### 1.1 B\nsee §1.1 and §2; paper §IV\n"
    assert self_reference_problems(design, design_sections(design)) == [
        f"{DESIGN}:3: §2 is not a section of this file"
    ]


def test_slug_is_githubs() -> None:
    assert (
        slug("CAN protocol (hw_config/ballbot.dbc is the source of truth)")
        == "can-protocol-hw_configballbotdbc-is-the-source-of-truth"
    )
    assert slug("On-board runtime: `ballbot-rt run`") == "on-board-runtime-ballbot-rt-run"
    assert slug("4.5 Bus load") == "45-bus-load"
    assert anchors("# A\n## A\n```\n# not a heading\n```\n") == {"a", "a-1"}


def test_link_check_catches_dead_links(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "B.md").write_text("# B\n## Part two\n", encoding="utf-8")
    texts = {
        "A.md": "[ok](docs/B.md#part-two) [web](https://example.org) [self](#a)\n# A\n",
        "docs/B.md": "# B\n## Part two\n",
    }
    assert link_problems(texts, tmp_path) == []
    dead = {"A.md": "[x](docs/C.md) [y](docs/B.md#part-three) [z](../outside.md)\n"}
    assert len(link_problems({**texts, **dead}, tmp_path)) == 3
