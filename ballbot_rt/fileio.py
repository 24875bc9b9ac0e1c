"""Atomic file writes, shared by every writer in the package (plans, run dirs, figures,
YAML): a temp file in the same directory, fsync, ``os.replace``. A reader never sees a
half-written file and a failed write leaves the old one (or none) in place.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str = "", mode: int = 0o644) -> Iterator[Path]:
    """Yield a temp path next to ``path``; when the block succeeds, fsync and rename it.

    ``suffix`` keeps writers that infer the format from the name (matplotlib) happy;
    ``mode`` replaces mkstemp's 0600 (plans and run dirs are shared artefacts).
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f"{path.name}.tmp-", suffix=suffix, dir=directory)
    tmp_path = Path(tmp)
    try:
        os.fchmod(fd, mode)
        os.close(fd)
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
