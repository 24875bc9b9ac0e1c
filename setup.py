"""Build of ballbot_rt: the lockstep hot path compiled with mypyc (docs/DESIGN.md §5.8).

The project's metadata lives in pyproject.toml; this file only adds the compiled modules.
``BALLBOT_RT_PURE=1`` at install time builds none (pure Python). Every build writes
``ballbot_rt/_build_info.py``: the length and CRC-32 of each compiled module's source, which
``ballbot_rt/__init__.py`` checks before it lets an extension module shadow its ``.py``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from setuptools import setup
from setuptools.command.build_ext import build_ext as _build_ext

try:  # setuptools' vendored distutils (Python ≥ 3.12 has no stdlib distutils)
    from distutils.errors import CCompilerError, DistutilsError
except ImportError:  # pragma: no cover
    from setuptools._distutils.errors import CCompilerError, DistutilsError

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # the package's own digest (ballbot_rt/__init__.py: stdlib only)
from ballbot_rt import source_digest  # noqa: E402

# The modules compiled by mypyc (paths below the repo root): the per-cycle path of a
# lockstep run, controller then simulator. Chosen by cProfile of
# ``ballbot-rt run --plan plans/1m_diag.npz --sim --lockstep`` and tools/bench_cycle.py.
# Extend here; a module in this list may
# not be monkeypatched or subclassed from interpreted code (docs/DESIGN.md §5.8).
COMPILED = [
    # controller: the loop, the link's frame handling, safety, state machine, control laws
    "ballbot_rt/runtime/loop.py",
    "ballbot_rt/runtime/link.py",
    "ballbot_rt/runtime/safety.py",
    "ballbot_rt/runtime/states.py",
    "ballbot_rt/runtime/telemetry.py",  # the columns, and can.log's candump writer
    "ballbot_rt/control/laws.py",
    "ballbot_rt/control/pid.py",
    "ballbot_rt/control/quiet.py",
    "ballbot_rt/protocol/e2e.py",
    "ballbot_rt/protocol/crc.py",
    "ballbot_rt/protocol/_codec_gen.py",  # the DBC's encoders/decoders (tools/gen_codec.py)
    # simulator: the planar plant (stick–slip sub-steps) and the simulated nodes
    "ballbot_rt/sim/plant.py",
    "ballbot_rt/sim/nodes.py",
]

# The shared library of the group: ballbot_rt/_native__mypyc.*.so (one per build).
GROUP_NAME = "ballbot_rt._native"


def _write_build_info(compiled: list[str]) -> None:
    """``ballbot_rt/_build_info.py``: module name → length:CRC-32 of the source it was built from."""
    lines = [
        '"""Written by setup.py at build time (not in git): the mypyc-compiled modules."""',
        "",
        "# module → length:CRC-32 of the .py it was compiled from (ballbot_rt/__init__.py checks)",
        "COMPILED: dict[str, str] = {",
    ]
    for rel in compiled:
        mod = rel.removesuffix(".py").replace("/", ".")
        text = (HERE / rel).read_bytes()
        lines.append(f'    "{mod}": "{source_digest(text)}",')
    lines.append("}")
    (HERE / "ballbot_rt" / "_build_info.py").write_text("\n".join(lines) + "\n")


# setuptools commands that build extensions (metadata-only runs skip mypyc's seconds).
BUILD_COMMANDS = {"build", "build_ext", "bdist_wheel", "editable_wheel", "install", "develop"}


def _ext_modules() -> list[Any]:
    """mypyc's extensions for COMPILED (none if pure or if only metadata is asked for)."""
    if not BUILD_COMMANDS.intersection(sys.argv[1:]):
        return []
    if os.environ.get("BALLBOT_RT_PURE") == "1":
        _write_build_info([])
        return []
    from mypyc.build import mypycify

    _write_build_info(COMPILED)
    # mypy checks only the compiled modules; ballbot_rt's other modules are read for their
    # types, installed packages (numpy, python-can) are not: the same C code whether built
    # in pip's isolated build env or in a venv that has them.
    flags = ["--ignore-missing-imports", "--follow-imports=silent", "--no-site-packages"]
    return mypycify([*flags, *COMPILED], opt_level="3", debug_level="0", group_name=GROUP_NAME)


class BuildExt(_build_ext):
    """build_ext that falls back to pure Python when the C build fails (no gcc, no headers).

    The package is then exactly as ``BALLBOT_RT_PURE=1`` builds it: every module runs from
    its ``.py`` (correct, ≈ 3× slower in lockstep), and the build says so in one line.
    """

    def run(self) -> None:
        """Build the extensions; on a compiler failure record none and go on pure."""
        try:
            super().run()
        except (CCompilerError, DistutilsError, OSError) as exc:
            _write_build_info([])
            self.extensions = []
            print(
                f"ballbot_rt: the compiled hot path could not be built ({exc}); installing "
                "pure Python (lockstep ≈ 3× slower; docs/DESIGN.md §5.8)",
                file=sys.stderr,
            )


setup(ext_modules=_ext_modules(), cmdclass={"build_ext": BuildExt})
