"""ballbot_rt — planner, real-time controller and CAN plant simulator of a ballbot.

After Nagarajan, Kantor & Hollis, "Trajectory Planning and Control of an Underactuated
Dynamically Stable Single Spherical Wheeled Mobile Robot", ICRA 2009.

Layering (imports only go downwards):

    cli      → runtime, sim, planner
    runtime  → control, protocol, planner.planfile, config
    sim      → model, protocol, config
    planner  → model, config
    control  → model (gain design only)
    protocol → config
    model, config, errors  (pure, no I/O besides config loading)
"""

__version__ = "0.1.0"

import os as _os
import sys as _sys
from importlib.machinery import SOURCE_SUFFIXES as _SOURCE_SUFFIXES
from importlib.machinery import FileFinder as _FileFinder
from importlib.machinery import SourceFileLoader as _SourceFileLoader

PURE_ENV = "BALLBOT_RT_PURE"  # "1": import the .py sources even where compiled ones exist


def source_digest(text: bytes) -> str:
    """``length:CRC-32`` of a module's source: what a build records (setup.py) and checks."""
    import zlib  # CRC-32 + length: cheap to import (hashlib's OpenSSL costs ~3 ms)

    return f"{len(text)}:{zlib.crc32(text):08x}"


def stale_sources(compiled: dict[str, str], root: str) -> list[str]:
    """The sources under ``root`` whose length:CRC-32 differs from ``compiled`` (module → it)."""
    stale = []
    for mod, digest in compiled.items():
        path = _os.path.join(root, *mod.split(".")) + ".py"
        try:
            with open(path, "rb") as f:
                text = f.read()
        except OSError:
            stale.append(path)
            continue
        if source_digest(text) != digest:
            stale.append(path)
    return stale


class _SourceFinder:
    """Meta-path finder: ``ballbot_rt.*`` from its ``.py`` unless its compiled module may be
    used — built by setup.py from this very source (docs/DESIGN.md §5.8).

    The mypyc modules call each other natively, so the choice is all or nothing: any compiled
    module's source changed since the build (length and CRC-32 in ``_build_info``), or
    ``BALLBOT_RT_PURE=1``, and every module comes from its ``.py``; decided once, at the
    first compiled module's import.
    """

    def __init__(self) -> None:
        self._built: dict[str, str] | None = None  # _build_info.COMPILED
        self._native: frozenset[str] | None = None  # the modules whose extension may load
        self._finders: dict[str, _FileFinder] = {}

    def native(self) -> frozenset[str]:
        """The compiled modules that load (none if pure, if any is stale, or never built)."""
        if self._native is None:
            built = self._build_info()
            self._native = frozenset()
            if built and _os.environ.get(PURE_ENV) != "1":
                root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
                stale = stale_sources(built, root)
                if not stale:
                    self._native = frozenset(built)
                else:
                    import logging

                    logging.getLogger(__name__).warning(
                        "ballbot_rt: %s changed since its compiled module was built; running "
                        "the pure-Python sources (slower): re-run `pip install -e .`",
                        stale[0],
                    )
        return self._native

    def _build_info(self) -> dict[str, str]:
        if self._built is None:
            try:
                from ._build_info import COMPILED
            except ImportError:  # a source tree never built by setup.py
                COMPILED = {}
            self._built = COMPILED
        return self._built

    def find_spec(self, name: str, path: object = None, target: object = None) -> object:
        """The source spec of ``name`` where its extension must not load (else None)."""
        if (
            not name.startswith("ballbot_rt.")
            or name.endswith("__mypyc")
            or name == "ballbot_rt._build_info"
            or path is None
        ):
            return None
        if name in self._build_info() and name in self.native():
            return None  # the default finders: the extension module (it is current)
        for entry in path:  # type: ignore[attr-defined]  # the parent's __path__
            finder = self._finders.get(entry)
            if finder is None:
                finder = self._finders[entry] = _FileFinder(
                    entry, (_SourceFileLoader, _SOURCE_SUFFIXES)
                )
            spec = finder.find_spec(name)
            if spec is not None:
                return spec
        return None


def native_modules() -> frozenset[str]:
    """The ``ballbot_rt`` modules that run compiled in this process (docs/DESIGN.md §5.8)."""
    return next(f for f in _sys.meta_path if isinstance(f, _SourceFinder)).native()


if not any(isinstance(f, _SourceFinder) for f in _sys.meta_path):
    _sys.meta_path.insert(0, _SourceFinder())
