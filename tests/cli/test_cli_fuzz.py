"""Fuzzer: command lines of ``ballbot-rt`` and ``ballbot-plan`` (issue 9, item 8).

``main(argv)`` is called in-process with stdout/stderr captured. Invariant: exit 0 (help,
``show``, ``report``), or exit 2 with exactly one stderr line — never a traceback, never
``internal error`` (exit 1). So that no example runs long, the points where a command
would *start* (the session, the bus check, the simulated robot, planning, rendering a
figure) raise :class:`_WouldStart`: reaching one means every argument was accepted.
Everything runs in a temporary working directory; nothing is written by any example.
"""

from __future__ import annotations

import contextlib
import functools
import io
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.app.robot import load_robot_config
from ballbot_rt.cli import plan as plan_cli
from ballbot_rt.cli import rt as rt_cli
from ballbot_rt.cli import run_cmd, sim_cmd
from ballbot_rt.config import HwConfig
from ballbot_rt.errors import BallbotError
from ballbot_rt.protocol.codec import Codec

REPO = Path(__file__).resolve().parents[2]
PLAN = str(REPO / "plans" / "1m_diag.npz")
EXAMPLES = 2000
SETTINGS = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


class _WouldStart(BaseException):
    """Raised where the command would start working (not caught by the CLI)."""


def _would_start(*_args, **_kwargs):
    raise _WouldStart


STARTS = (
    "ballbot_rt.app.session.run_session",
    "ballbot_rt.app.check.check_bus",
    "ballbot_rt.sim.nodes.SimulatedRobot",
    "ballbot_rt.app.report.plot_run",
    "ballbot_rt.planner.optimize.plan_static",
    "ballbot_rt.planner.waypoints.plan_waypoints",
    "ballbot_rt.cli.plan._render_png",
)


def _memo(fn):
    """Remember ``fn``'s result (or its BallbotError) per argument: the hardware YAML and
    the DBC are re-read and re-compiled by every example otherwise (≈ 30 ms), the files
    do not change during the fuzz, and the argument checks under test are untouched."""
    cache: dict[tuple, tuple] = {}

    def wrapper(*args):
        key = tuple(id(a) if isinstance(a, HwConfig) else str(a) for a in args)
        if key not in cache:
            try:
                cache[key] = (fn(*args), None)
            except BallbotError as exc:
                cache[key] = (None, exc)
        value, exc = cache[key]
        if exc is not None:
            raise exc.with_traceback(None)
        return value

    return wrapper


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory) -> Iterator[dict[str, str]]:
    """A working directory with a file, a directory and a real run dir to point at."""
    root = tmp_path_factory.mktemp("fuzz")
    logs = root / "logs"
    code = rt_cli.main(["balance", "--sim", "--lockstep", "--quiet", "--duration", "0.2",
                        "--log-dir", str(logs), "--name", "r"])  # fmt: skip
    assert code == 0
    (run_dir,) = logs.iterdir()
    (root / "file.txt").write_text("not a plan")
    with pytest.MonkeyPatch.context() as mp:
        for target in STARTS:
            mp.setattr(target, _would_start)
        load = _memo(load_robot_config)
        for module in (run_cmd, sim_cmd, plan_cli):
            mp.setattr(module, "load_robot_config", load)
        mp.setattr(Codec, "from_config", staticmethod(_memo(Codec.from_config)))
        # argparse parsers are reusable; building one (≈ 3 ms, five sub-parsers) per
        # example would be most of the fuzz's time.
        for cli in (rt_cli, plan_cli):
            mp.setattr(cli, "build_parser", functools.cache(cli.build_parser))
        mp.chdir(root)
        yield {"run_dir": str(run_dir), "root": str(root), "file": str(root / "file.txt")}


NUMBERS = ["0", "1", "-1", "0.5", "-0.5", "1e3", "-1e3", "1e12", "nan", "inf", "-inf", "1,1",
           "-1,0", "-1,-1", "0.3,0.7,0.1,0.1", "1,2,3", "2,3", "4294967296", "-0", "1_0",
           "0x10", "600", "601", "99", "100"]  # fmt: skip
WORDS = ["", " ", "a/b", "..", ".x", "x" * 300, "a\x1bb", "é", "virtual", "socketcan", "vcan0",
         "drop@1:rate=0.5", "push@1:torque=1e9", "stall@0.1:ms=0.01", "nan@1:signal=Speed",
         "silent@0.5", "bogus", "latency@1:ms=5", "flood@1:count=2", "exact", "nelder-mead"]  # fmt: skip


def _paths(sb: dict[str, str]) -> list[str]:
    root = sb["root"]
    return [PLAN, sb["run_dir"], sb["file"], root, f"{root}/missing/x", f"{sb['file']}/x",
            f"{root}/out.npz", f"{root}/fig.png", "/nonexistent", "-", "hw_config/none.yaml"]  # fmt: skip


RT_OPTIONS = ["--plan", "--hw", "--sim", "--interface", "--channel", "--lockstep",
              "--lockstep-timeout", "--log-dir", "--name", "--fault", "--seed", "--rt", "--no-rt",
              "--rt-priority", "--cpu", "--quiet", "--feedforward", "--no-feedforward", "--hold",
              "--settle", "--duration", "--sync", "--json", "--plot", "--debug", "--bogus", "-q",
              "--help"]  # fmt: skip
PLAN_OPTIONS = ["--to", "--from", "--tf", "--method", "--via", "--hw", "--out", "--plot", "--json",
                "--debug", "--bogus", "--help"]  # fmt: skip


def rt_bases(sb: dict[str, str]) -> list[list[str]]:
    """Valid command lines to start from (so that many examples get far)."""
    return [
        ["run", "--plan", PLAN, "--sim", "--lockstep"],
        ["balance", "--sim", "--lockstep"],
        ["check", "--sim"],
        ["sim", "--interface", "virtual", "--channel", "fuzz"],
        ["report", sb["run_dir"]],
    ]


PLAN_BASES = [["static", "--to", "1,1", "--out", "out.npz"], ["show", PLAN], ["plot", PLAN, "--out", "f.png"],
              ["waypoints", "--via", "0.3,0.7,0.1,0.1", "--to", "1,1", "--out", "out.npz"]]  # fmt: skip


GOOD_PAIRS = [["--hold", "0"], ["--hold", "600"], ["--settle", "-0"], ["--settle", "600"],
              ["--seed", "0"], ["--seed", "4294967295"], ["--name", "ok-1.x_y"], ["--quiet"],
              ["--fault", "drop@1:rate=0.5"], ["--fault", "push@86400:torque=-10000,duration=10"],
              ["--fault", "latency@0:ms=1000"], ["--fault", "stall@0.1:ms=1000,every=1000000"],
              ["--rt-priority", "1"], ["--rt-priority", "99"], ["--cpu", "0,1023"], ["--no-rt"],
              ["--lockstep-timeout", "60"], ["--no-feedforward"], ["--duration", "0.5"],
              ["--to", "-100,100"], ["--from", "-1,-1"], ["--tf", "300"], ["--json"],
              ["--method", "nelder-mead"], ["--via", "-0.5,0.5,-10,10"]]  # fmt: skip


def argv_strategy(
    commands: list[str], options: list[str], sb: dict[str, str], bases: list[list[str]]
) -> st.SearchStrategy:
    token = st.one_of(
        st.sampled_from(options),
        st.sampled_from(NUMBERS),
        st.sampled_from(WORDS),
        st.sampled_from(_paths(sb)),
        st.text(max_size=10),
    )
    pair = st.tuples(st.sampled_from(options), token).map(list)
    structured = st.tuples(
        st.sampled_from(commands), st.lists(st.one_of(pair, token.map(lambda t: [t])), max_size=8)
    ).map(lambda c: [c[0], *(t for p in c[1] for t in p)])
    # valid values at and inside their bounds, of the options this CLI has
    good = st.sampled_from([p for p in GOOD_PAIRS if p[0] in options])
    near_valid = st.tuples(
        st.sampled_from(bases), st.lists(st.one_of(good, good, pair), max_size=3)
    ).map(lambda c: [*c[0], *(t for p in c[1] for t in p)])
    return st.one_of(structured, near_valid, st.lists(token, max_size=6))


def _call(main, argv: list[str]) -> tuple[int | str, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code: int | str = main(argv)
        except SystemExit as exc:
            code = int(exc.code or 0)
        except _WouldStart:
            code = "started"
    return code, out.getvalue(), err.getvalue()


def _check(argv: list[str], code: int | str, err: str) -> None:
    assert "Traceback" not in err and "internal error" not in err, (argv, err)
    if code == 2:
        lines = err.splitlines()
        assert len(lines) == 1 and "error: " in lines[0], (argv, err)
    else:
        assert code in (0, "started"), (argv, code, err)


@st.composite
def rt_argv(draw: st.DrawFn, sb: dict[str, str]) -> list[str]:
    commands = ["run", "balance", "check", "report", "sim", "bogus"]
    return draw(argv_strategy(commands, RT_OPTIONS, sb, rt_bases(sb)))


def test_rt_argv(sandbox) -> None:
    seen: Counter = Counter()

    @SETTINGS
    @given(argv=rt_argv(sandbox))
    def fuzz(argv: list[str]) -> None:
        code, _out, err = _call(rt_cli.main, argv)
        _check(argv, code, err)
        seen[code] += 1

    fuzz()
    # both outcomes explored: command lines accepted up to the start, and refused ones
    assert seen["started"] + seen[0] >= 100 and seen[2] >= 1000, seen


def test_plan_argv(sandbox) -> None:
    seen: Counter = Counter()

    @SETTINGS
    @given(
        argv=argv_strategy(
            ["static", "waypoints", "show", "plot", "bogus"], PLAN_OPTIONS, sandbox, PLAN_BASES
        )
    )
    def fuzz(argv: list[str]) -> None:
        code, _out, err = _call(plan_cli.main, argv)
        _check(argv, code, err)
        seen[code] += 1

    fuzz()
    assert seen["started"] + seen[0] >= 100 and seen[2] >= 1000, seen
    assert sorted(p.name for p in Path(sandbox["root"]).iterdir()) == ["file.txt", "logs"]
