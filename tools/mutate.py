#!/usr/bin/env python3
"""Curated mutation testing of the safety core (issue 15): do the tests notice real bugs?

Each mutant is one small, realistic bug made on the AST of one module:

==================  ======================================================================
comparison          ``<`` ↔ ``<=``, ``>`` ↔ ``>=``, ``==`` ↔ ``!=``, ``is`` ↔ ``is not``,
                    ``in`` ↔ ``not in``
boolean             ``and`` ↔ ``or``; ``not x`` → ``x``; ``True`` ↔ ``False``
arithmetic          ``+`` ↔ ``-``, ``*`` ↔ ``/``, ``|`` ↔ ``&``, ``^`` → ``|``, ``<<`` ↔
                    ``>>`` (also in ``+=`` …); unary ``-x`` → ``x``
constant            a number n → n + 1 (off by one)
condition           ``if c`` / ``while c`` / ``a if c else b`` → ``not c``
statement           an expression statement, assignment or ``raise`` removed (``pass``);
                    ``return x`` → ``return None``
==================  ======================================================================

Not mutated: docstrings, annotations, f-string contents (diagnostic text: tests match the
reason's name, not its wording), decorators, ``if TYPE_CHECKING:`` blocks, module-level
statements other than their numbers (removing an import is caught at import time anyway).

For every mutant the module's fast test subset (:data:`MODULES`) runs with ``-x`` in a
private copy of the tree (one per job) — the working tree is never written, so Ctrl-C
cannot leave a mutated file behind. A mutant is *killed* when the tests fail (or time
out), *survives* when they pass. An *equivalent* mutant (no behaviour can tell it from the
original) is marked in the code on the mutated line — or on a comment line right above
it — with ``# mutate: equivalent — why``; ``# mutate: equivalent[<= → <] — why`` limits
the mark to mutants whose description contains the bracketed text (``[a; b]``: either). Marked mutants are not
run; they are listed and left out of the score.

    .venv/bin/python tools/mutate.py                      # every module, every mutant
    .venv/bin/python tools/mutate.py --module safety --list
    .venv/bin/python tools/mutate.py --max-mutants 40 --jobs 2

Run by hand (not in CI): it runs pytest once per mutant. Exit code 0, or 1 when the score
is below ``--fail-under``.
"""

from __future__ import annotations

import argparse
import ast
import compileall
import contextlib
import copy
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

#: Module → the tests that exercise it, fastest and most specific first (``-x`` stops at
#: the first failure, so a killed mutant usually costs one test file).
MODULES: dict[str, tuple[str, ...]] = {
    "ballbot_rt/runtime/safety.py": (
        "tests/runtime/test_safety.py",
        "tests/runtime/test_safety_boundaries.py",
        "tests/runtime/test_heartbeat_nodes.py",
        "tests/runtime/test_safe_stop_wire.py",
        "tests/runtime/test_fault_reasons.py",
        "tests/runtime/test_faults.py",
    ),
    "ballbot_rt/runtime/clocks.py": (
        "tests/runtime/test_clocks.py",
        "tests/runtime/test_sim_time.py",
    ),
    "ballbot_rt/runtime/loop.py": (
        "tests/runtime/test_clocks.py",
        "tests/runtime/test_safe_stop_wire.py",
        "tests/runtime/test_plan_index.py",
        "tests/runtime/test_faults.py",
        "tests/runtime/test_bus_errors.py",
        "tests/runtime/test_fault_reasons.py",
        "tests/runtime/test_lockstep.py",
    ),
    "ballbot_rt/runtime/link.py": (
        "tests/runtime/test_link.py",
        "tests/runtime/test_link_frames.py",
        "tests/runtime/test_bus_errors.py",
        "tests/runtime/test_safe_stop_wire.py",
        "tests/runtime/test_plan_index.py",
        "tests/runtime/test_faults.py",
    ),
    "ballbot_rt/runtime/states.py": (
        "tests/runtime/test_states.py",
        "tests/runtime/test_states_edges.py",
        "tests/runtime/test_link_frames.py",
        "tests/runtime/test_safe_stop_wire.py",
        "tests/runtime/test_plan_index.py",
        "tests/runtime/test_faults.py",
    ),
    "ballbot_rt/control/laws.py": (
        "tests/control/test_params_validation.py",
        "tests/control/test_laws_edges.py",
        "tests/control/test_laws.py",
        "tests/runtime/test_plan_index.py",
        "tests/gains/test_closed_loop.py",
    ),
    "ballbot_rt/control/pid.py": (
        "tests/control/test_pid_edges.py",
        "tests/control/test_pid.py",
        "tests/control/test_laws.py",
        "tests/runtime/test_plan_index.py",
    ),
    "ballbot_rt/protocol/e2e.py": (
        "tests/protocol/test_e2e.py",
        "tests/protocol/test_e2e_edges.py",
        "tests/runtime/test_link.py",
    ),
    "ballbot_rt/protocol/crc.py": (
        "tests/protocol/test_crc.py",
        "tests/protocol/test_codec.py",
    ),
    "ballbot_rt/protocol/codec.py": (
        "tests/protocol/test_codec_edges.py",
        "tests/protocol/test_codec.py",
        "tests/protocol/test_dbc.py",
        "tests/protocol/test_inproc.py",
        "tests/runtime/test_link.py",
    ),
}

MARK = re.compile(r"#\s*mutate:\s*equivalent(?:\[(?P<only>[^\]]*)\])?\s*(?:[—:-]+\s*(?P<why>.*))?")
COPY_IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "__pycache__", ".hypothesis", ".pytest_cache", "runs", ".hil-scratch", "*.pyc"
)

_CMP_SWAP: dict[type, type] = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
}
_BIN_SWAP: dict[type, type] = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.BitOr: ast.BitAnd,
    ast.BitAnd: ast.BitOr,
    ast.BitXor: ast.BitOr,
    ast.LShift: ast.RShift,
    ast.RShift: ast.LShift,
}
_SYMBOL = {
    ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=",
    ast.Is: "is", ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in",
    ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.BitOr: "|",
    ast.BitAnd: "&", ast.BitXor: "^", ast.LShift: "<<", ast.RShift: ">>",
    ast.And: "and", ast.Or: "or",
}  # fmt: skip


# --- mutants ------------------------------------------------------------------------------


@dataclass
class Mutant:
    path: str  # repo-relative
    index: int  # position in the module's site order (stable for a given source)
    line: int
    description: str  # "`<` → `<=`"
    original: str  # the code before / after, one line each
    mutated: str
    equivalent: str | None = None  # the reason, when marked
    outcome: str = ""  # killed | survived | timeout | equivalent
    seconds: float = 0.0

    @property
    def where(self) -> str:
        return f"{self.path}:{self.line}"


@dataclass
class _Site:
    line: int
    description: str
    apply: Callable[[], tuple[ast.AST, ast.AST]]  # mutates the tree: (before, after) nodes


def _short(node: ast.AST, width: int = 90) -> str:
    text = " ".join(ast.unparse(node).split())
    return text if len(text) <= width else text[: width - 1] + "…"


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _is_docstring(stmt: ast.stmt) -> bool:
    return (
        isinstance(stmt, ast.Expr)
        and isinstance(stmt.value, ast.Constant)
        and isinstance(stmt.value.value, str)
    )


def _negation_is_new(test: ast.expr) -> bool:
    """False where negating the test is already another mutant (`not x`, `==` ↔ `!=` …)."""
    if isinstance(test, ast.UnaryOp) and isinstance(test.op, ast.Not):
        return False
    return not (
        isinstance(test, ast.Compare)
        and len(test.ops) == 1
        and isinstance(test.ops[0], (ast.Eq, ast.NotEq, ast.Is, ast.IsNot, ast.In, ast.NotIn))
    )


def _sites(tree: ast.Module) -> Iterator[_Site]:
    """Every mutation site of ``tree`` in a fixed order (depth first, source order)."""

    def expr_sites(node: ast.AST) -> Iterator[_Site]:
        if isinstance(node, ast.JoinedStr):
            return  # diagnostic text
        if isinstance(node, ast.Lambda):
            yield from expr_sites(node.body)
            return
        if isinstance(node, ast.Compare):
            for j, op in enumerate(node.ops):
                new = _CMP_SWAP.get(type(op))
                if new is not None:
                    yield _op_site(node, "ops", j, op, new)
        elif isinstance(node, ast.BoolOp):
            new = ast.Or if isinstance(node.op, ast.And) else ast.And
            yield _op_site(node, "op", None, node.op, new)
        elif isinstance(node, ast.BinOp):
            new = _BIN_SWAP.get(type(node.op))
            if new is not None:
                yield _op_site(node, "op", None, node.op, new)
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.Not, ast.USub)):
            yield _unwrap_site(node)
        elif isinstance(node, ast.IfExp) and _negation_is_new(node.test):
            yield _negate_site(node)
        elif isinstance(node, ast.Constant):
            site = _constant_site(node)
            if site is not None:
                yield site
        for child in ast.iter_child_nodes(node):
            yield from expr_sites(child)

    def stmt_sites(stmts: list[ast.stmt], *, top: bool) -> Iterator[_Site]:
        for i, stmt in enumerate(stmts):
            if _is_docstring(stmt):
                continue
            if isinstance(stmt, (ast.Import, ast.ImportFrom)):
                continue
            if isinstance(stmt, ast.If) and _is_type_checking(stmt.test):
                continue
            if isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for d in stmt.args.defaults + [d for d in stmt.args.kw_defaults if d]:
                    yield from expr_sites(d)
                yield from stmt_sites(stmt.body, top=False)
                continue
            if isinstance(stmt, ast.ClassDef):
                body = [
                    s
                    for s in stmt.body
                    if not (
                        isinstance(s, ast.Assign)
                        and any(isinstance(t, ast.Name) and t.id == "__slots__" for t in s.targets)
                    )
                ]
                yield from stmt_sites(body, top=True)
                continue
            if (
                not top
                and isinstance(
                    stmt, (ast.Expr, ast.Assign, ast.AugAssign, ast.AnnAssign, ast.Raise)
                )
                and not (isinstance(stmt, ast.AnnAssign) and stmt.value is None)
            ):
                yield _remove_site(stmts, i)
            if (
                isinstance(stmt, ast.Return)
                and stmt.value is not None
                and not (isinstance(stmt.value, ast.Constant) and stmt.value.value is None)
            ):
                yield _return_none_site(stmt)
            if isinstance(stmt, (ast.If, ast.While)) and _negation_is_new(stmt.test):
                yield _negate_site(stmt)
            # expressions of this statement (not its annotation), then nested blocks
            for name, value in ast.iter_fields(stmt):
                if name in ("annotation", "returns", "decorator_list", "type_comment"):
                    continue
                if name in ("body", "orelse", "finalbody"):
                    continue
                if name == "handlers":
                    for h in value:
                        yield from stmt_sites(h.body, top=False)
                    continue
                if isinstance(value, ast.AST):
                    yield from expr_sites(value)
                elif isinstance(value, list):
                    for v in value:
                        if isinstance(v, ast.expr):
                            yield from expr_sites(v)
                        elif isinstance(v, ast.withitem):
                            yield from expr_sites(v.context_expr)
                        elif isinstance(v, ast.match_case):
                            yield from stmt_sites(v.body, top=False)
            for name in ("body", "orelse", "finalbody"):
                block = getattr(stmt, name, None)
                if block:
                    yield from stmt_sites(block, top=top)

    yield from stmt_sites(tree.body, top=True)


def _op_site(node: ast.AST, fname: str, j: int | None, op: ast.AST, new: type) -> _Site:
    def apply() -> tuple[ast.AST, ast.AST]:
        before = copy.deepcopy(node)
        if j is None:
            setattr(node, fname, new())
        else:
            getattr(node, fname)[j] = new()
        return before, node

    desc = f"`{_SYMBOL[type(op)]}` → `{_SYMBOL[new]}`"
    return _Site(node.lineno, desc, apply)


def _unwrap_site(node: ast.UnaryOp) -> _Site:
    is_not = isinstance(node.op, ast.Not)

    def apply() -> tuple[ast.AST, ast.AST]:
        before = copy.deepcopy(node)
        # The parent holds this node, so it is rewritten in place: `not x` → `not not x`
        # (the truth value of x), `-x` → `+x`.
        if is_not:
            shown = node.operand
            node.operand = ast.UnaryOp(op=ast.Not(), operand=node.operand)
            return before, shown
        node.op = ast.UAdd()
        return before, node.operand

    return _Site(node.lineno, "`not x` → `x`" if is_not else "`-x` → `x`", apply)


def _negate_site(node: ast.If | ast.While | ast.IfExp) -> _Site:
    def apply() -> tuple[ast.AST, ast.AST]:
        before = copy.deepcopy(node.test)
        node.test = ast.UnaryOp(op=ast.Not(), operand=node.test)
        return before, node.test

    return _Site(node.lineno, "negate condition", apply)


def _constant_site(node: ast.Constant) -> _Site | None:
    v = node.value
    if isinstance(v, bool):
        desc = f"`{v}` → `{not v}`"

        def apply_bool() -> tuple[ast.AST, ast.AST]:
            before = copy.deepcopy(node)
            node.value = not v
            return before, node

        return _Site(node.lineno, desc, apply_bool)
    if isinstance(v, (int, float)) and not isinstance(v, complex):
        new = v + 1

        def apply_num() -> tuple[ast.AST, ast.AST]:
            before = copy.deepcopy(node)
            node.value = new
            return before, node

        return _Site(node.lineno, f"`{v!r}` → `{new!r}`", apply_num)
    return None


def _remove_site(stmts: list[ast.stmt], i: int) -> _Site:
    stmt = stmts[i]

    def apply() -> tuple[ast.AST, ast.AST]:
        before = stmts[i]
        after = ast.Pass()
        ast.copy_location(after, before)
        stmts[i] = after
        return before, after

    return _Site(stmt.lineno, "remove statement", apply)


def _return_none_site(stmt: ast.Return) -> _Site:
    def apply() -> tuple[ast.AST, ast.AST]:
        before = copy.deepcopy(stmt)
        stmt.value = ast.Constant(value=None)
        return before, stmt

    return _Site(stmt.lineno, "return value → `None`", apply)


def _marks(source: str) -> dict[int, list[tuple[str | None, str]]]:
    """Line → [(only, why)] of ``# mutate: equivalent`` marks (a comment-only line marks
    the next code line)."""
    marks: dict[int, list[tuple[str | None, str]]] = {}
    lines = source.splitlines()
    for n, text in enumerate(lines, start=1):
        m = MARK.search(text)
        if m is None:
            continue
        target = n
        if text.lstrip().startswith("#"):
            target = n + 1
            while target <= len(lines) and lines[target - 1].lstrip().startswith("#"):
                target += 1
        marks.setdefault(target, []).append((m.group("only"), (m.group("why") or "").strip()))
    return marks


def mutants_of(path: str) -> list[Mutant]:
    """Every mutant of the module at ``path`` (repo-relative), equivalents marked."""
    source = (REPO / path).read_text(encoding="utf-8")
    marks = _marks(source)
    out: list[Mutant] = []
    tree = ast.parse(source)
    for index, site in enumerate(_sites(tree)):
        # describe it on a throw-away tree (apply mutates)
        out.append(Mutant(path, index, site.line, site.description, "", ""))
    for m in out:
        before, after = _apply(source, m.index)[1:]
        m.original, m.mutated = before, after
        for only, why in marks.get(m.line, ()):
            if only is None or any(
                o.strip() in m.description.replace("`", "")
                for o in only.replace("`", "").split(";")
            ):
                m.equivalent = why or "marked equivalent"
                break
    return out


def _apply(source: str, index: int) -> tuple[str, str, str]:
    """(mutated module source, original snippet, mutated snippet) of site ``index``."""
    tree = ast.parse(source)
    for i, site in enumerate(_sites(tree)):
        if i == index:
            before, after = site.apply()
            before_s = _short(before)
            after_s = "pass" if isinstance(after, ast.Pass) else _short(after)
            return ast.unparse(ast.fix_missing_locations(tree)), before_s, after_s
    raise IndexError(index)


def sample(mutants: list[Mutant], n: int, shift: float = 0.0) -> list[Mutant]:
    """``n`` mutants spread evenly over the module (deterministic), or all of them.

    ``shift`` ∈ [0, 1) moves every pick by that fraction of the spacing: 0.5 gives a
    second sample (almost) disjoint from the first, to check a score out of sample.
    """
    if n <= 0 or n >= len(mutants):
        return mutants
    step = len(mutants) / n
    return [mutants[min(len(mutants) - 1, int((i + shift) * step))] for i in range(n)]


# --- running --------------------------------------------------------------------------------


class Workspace:
    """A private copy of the tree for one job: mutants are written there, never in REPO."""

    def __init__(self, root: Path) -> None:
        self.root = root
        shutil.copytree(REPO, root, ignore=COPY_IGNORE)
        # checked-hash pycs: the unmutated modules load fast and a mutated source is
        # never shadowed by a stale pyc (its hash differs; nothing new is written).
        compileall.compile_dir(
            root / "ballbot_rt",
            quiet=1,
            invalidation_mode=compileall.py_compile.PycInvalidationMode.CHECKED_HASH,
        )
        self.env = dict(os.environ, PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1")
        self.env.pop("PYTEST_ADDOPTS", None)
        where = subprocess.run(
            [sys.executable, "-c", "import ballbot_rt; print(ballbot_rt.__file__)"],
            cwd=root,
            env=self.env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        if not Path(where).resolve().is_relative_to(root.resolve()):
            raise SystemExit(f"error: the workspace imports ballbot_rt from {where}, not {root}")

    def run_tests(self, tests: tuple[str, ...], timeout_s: float) -> tuple[str, float]:
        """Run ``tests`` here: ("passed" | "failed" | "timeout", seconds)."""
        shutil.rmtree(self.root / ".hypothesis", ignore_errors=True)  # no example memory
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
        t0 = time.monotonic()
        proc = subprocess.Popen(
            cmd,
            cwd=self.root,
            env=self.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # its own process group: killed as a whole
        )
        with _LIVE_LOCK:
            _LIVE.add(proc)
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill(proc)
            return "timeout", time.monotonic() - t0
        except BaseException:
            _kill(proc)
            raise
        finally:
            with _LIVE_LOCK:
                _LIVE.discard(proc)
        return ("passed" if rc == 0 else "failed"), time.monotonic() - t0


_LIVE: set[subprocess.Popen] = set()  # running pytest processes (killed on Ctrl-C)
_LIVE_LOCK = threading.Lock()


def _kill(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _in_pool(fn: Callable[[Any], None], items: list[Any], jobs: int) -> None:
    """``fn`` on every item, ``jobs`` at a time; on Ctrl-C / error the running tests are killed."""
    ex = ThreadPoolExecutor(max_workers=jobs)
    futures = [ex.submit(fn, item) for item in items]
    try:
        for fut in futures:
            fut.result()
    except BaseException:
        ex.shutdown(wait=False, cancel_futures=True)
        with _LIVE_LOCK:
            live = list(_LIVE)
        for proc in live:
            _kill(proc)
        ex.shutdown(wait=True)  # the running ones return (their tests were killed)
        raise
    ex.shutdown(wait=True)


@dataclass
class ModuleRun:
    path: str
    tests: tuple[str, ...]
    mutants: list[Mutant]
    baseline_s: float = 0.0
    timeout_s: float = 0.0
    results: list[Mutant] = field(default_factory=list)


def run(modules: list[ModuleRun], jobs: int, timeout_s: float | None) -> float:
    """Run every non-equivalent mutant of ``modules``; returns the wall time [s]."""
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="ballbot-mutate-") as tmp:
        pool: queue.Queue[Workspace] = queue.Queue()
        for j in range(jobs):
            pool.put(Workspace(Path(tmp) / f"job{j}"))

        # baseline: each module's tests pass on the unmutated (but re-printed) source
        def baseline(mod: ModuleRun) -> None:
            ws = pool.get()
            target = ws.root / mod.path
            original = (REPO / mod.path).read_text(encoding="utf-8")
            try:
                target.write_text(ast.unparse(ast.parse(original)), "utf-8")
                status, secs = ws.run_tests(mod.tests, timeout_s=600.0)
            finally:
                target.write_text(original, "utf-8")
                pool.put(ws)
            if status != "passed":
                raise SystemExit(f"error: {mod.path}: its tests do not pass unmutated ({status})")
            mod.baseline_s = secs
            mod.timeout_s = timeout_s if timeout_s else max(30.0, 3.0 * secs + 10.0)
            print(f"baseline {mod.path}: {secs:.1f} s ({len(mod.tests)} test files)", flush=True)

        _in_pool(baseline, modules, jobs)

        lock = threading.Lock()
        todo = [(mod, m) for mod in modules for m in mod.mutants if m.equivalent is None]
        done = [0]

        def one(item: tuple[ModuleRun, Mutant]) -> None:
            mod, m = item
            source = (REPO / mod.path).read_text(encoding="utf-8")
            mutated = _apply(source, m.index)[0]
            ws = pool.get()
            target = ws.root / mod.path
            try:
                target.write_text(mutated, "utf-8")
                status, m.seconds = ws.run_tests(mod.tests, mod.timeout_s)
            finally:
                target.write_text(source, "utf-8")
                pool.put(ws)
            m.outcome = {"passed": "survived", "failed": "killed"}.get(status, status)
            with lock:
                done[0] += 1
                if m.outcome == "survived":
                    print(
                        f"  [{done[0]}/{len(todo)}] SURVIVED {m.where}: {m.description}: "
                        f"{m.original}  →  {m.mutated}",
                        flush=True,
                    )
                elif done[0] % 25 == 0:
                    print(f"  [{done[0]}/{len(todo)}] …", flush=True)

        _in_pool(one, todo, jobs)
        for mod in modules:
            for m in mod.mutants:
                if m.equivalent is not None:
                    m.outcome = "equivalent"
            mod.results = mod.mutants
    return time.monotonic() - t0


def report(modules: list[ModuleRun], wall_s: float, jobs: int) -> float:
    """Print the per-module table, the score, the survivors and the equivalents."""
    killed = scored = 0
    print()
    print(f"{'module':36} {'mutants':>7} {'equiv':>5} {'killed':>6} {'timeout':>7} {'survived':>8}")
    for mod in modules:
        ms = mod.results
        n_eq = sum(m.outcome == "equivalent" for m in ms)
        n_k = sum(m.outcome == "killed" for m in ms)
        n_t = sum(m.outcome == "timeout" for m in ms)
        n_s = sum(m.outcome == "survived" for m in ms)
        killed += n_k + n_t
        scored += n_k + n_t + n_s
        print(f"{mod.path:36} {len(ms):7d} {n_eq:5d} {n_k:6d} {n_t:7d} {n_s:8d}")
    score = 100.0 * killed / scored if scored else 100.0
    print(
        f"\nscore: {killed}/{scored} killed = {score:.1f} % (equivalent mutants excluded) "
        f"— {wall_s:.0f} s wall, {jobs} job(s)"
    )
    survivors = [m for mod in modules for m in mod.results if m.outcome == "survived"]
    if survivors:
        print("\nsurviving mutants:")
        for m in survivors:
            print(f"  {m.where}: {m.description}: {m.original}  →  {m.mutated}")
    eq = [m for mod in modules for m in mod.results if m.outcome == "equivalent"]
    if eq:
        print("\nequivalent mutants (marked in the code):")
        for m in eq:
            print(f"  {m.where}: {m.description}: {m.original}  →  {m.mutated}  — {m.equivalent}")
    return score


def _select(names: list[str] | None) -> list[str]:
    if not names:
        return list(MODULES)
    out = []
    for name in names:
        hits = [p for p in MODULES if name in p]
        if not hits:
            raise SystemExit(f"error: --module {name!r}: not one of {', '.join(MODULES)}")
        out += [h for h in hits if h not in out]
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--module", action="append", help="a module (substring of its path); repeat")
    ap.add_argument(
        "--max-mutants",
        type=int,
        default=0,
        help="per module, spread evenly over it (default 0: all)",
    )
    ap.add_argument(
        "--shift",
        type=float,
        default=0.0,
        help="with --max-mutants: move the sample by this fraction of its spacing (0..1)",
    )
    ap.add_argument("--jobs", type=int, default=2, help="parallel pytest runs (default 2)")
    ap.add_argument(
        "--timeout", type=float, default=None, help="per mutant [s] (default 3×baseline+10)"
    )
    ap.add_argument("--list", action="store_true", help="list the mutants, run nothing")
    ap.add_argument("--fail-under", type=float, default=0.0, help="exit 1 below this score [%%]")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        raise SystemExit("error: --jobs must be ≥ 1")
    if not 0.0 <= args.shift < 1.0:
        raise SystemExit("error: --shift must be in [0, 1)")

    modules = []
    for path in _select(args.module):
        all_mutants = mutants_of(path)
        chosen = sample(all_mutants, args.max_mutants, args.shift)
        # the equivalents are listed whether sampled or not
        chosen_ids = {m.index for m in chosen}
        chosen += [m for m in all_mutants if m.equivalent and m.index not in chosen_ids]
        chosen.sort(key=lambda m: m.index)
        modules.append(ModuleRun(path, MODULES[path], chosen))
    if args.list:
        for mod in modules:
            for m in mod.mutants:
                eq = f"  [equivalent — {m.equivalent}]" if m.equivalent else ""
                print(f"{m.where}: {m.description}: {m.original}  →  {m.mutated}{eq}")
        print(f"{sum(len(m.mutants) for m in modules)} mutants")
        return 0
    n = sum(len(m.mutants) for m in modules)
    print(f"mutate: {len(modules)} module(s), {n} mutants, {args.jobs} job(s)", flush=True)

    def _terminate(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM cleans up like Ctrl-C

    signal.signal(signal.SIGTERM, _terminate)
    try:
        wall = run(modules, args.jobs, args.timeout)
    except KeyboardInterrupt:
        print("\ninterrupted (the working tree was never modified)", file=sys.stderr)
        return 130
    score = report(modules, wall, args.jobs)
    return 1 if score < args.fail_under else 0


if __name__ == "__main__":
    sys.exit(main())
