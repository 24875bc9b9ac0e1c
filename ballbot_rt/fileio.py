"""Atomic file writes, shared by every writer in the package (plans, run dirs, figures,
YAML): a temp file in the same directory, fsync, ``os.replace``. A reader never sees a
half-written file and a failed write leaves the old one (or none) in place. And the
bounded reader of untrusted ``.npz`` files (:func:`read_npz`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

RUN_FILE_MODE = 0o644  # plans, run dirs and figures are shared artefacts (mkstemp: 0600)


class StagedFile:
    """A file written under a temp name next to ``path`` and moved into place on commit.

    The one atomic-write path of the package: :func:`atomic_path` for writers that finish
    in one block, a ``StagedFile`` held open for a writer that streams (``can.log``).
    """

    def __init__(self, path: str | Path, *, suffix: str = "", mode: int = RUN_FILE_MODE) -> None:
        self.path = Path(path)
        directory = self.path.parent if str(self.path.parent) else Path(".")
        fd, tmp = tempfile.mkstemp(prefix=f"{self.path.name}.tmp-", suffix=suffix, dir=directory)
        self.tmp = Path(tmp)
        try:
            os.fchmod(fd, mode)
        except BaseException:
            os.close(fd)
            self.discard()
            raise
        os.close(fd)

    def commit(self) -> None:
        """fsync the temp file and rename it to ``path`` (removed on failure)."""
        try:
            with open(self.tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(self.tmp, self.path)
        except BaseException:
            self.discard()
            raise

    def discard(self) -> None:
        """Remove the temp file (no-op once committed or removed)."""
        with contextlib.suppress(FileNotFoundError):
            self.tmp.unlink()


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str = "", mode: int = RUN_FILE_MODE) -> Iterator[Path]:
    """Yield a temp path next to ``path``; when the block succeeds, fsync and rename it.

    ``suffix`` keeps writers that infer the format from the name (matplotlib) happy.
    """
    staged = StagedFile(path, suffix=suffix, mode=mode)
    try:
        yield staged.tmp
    except BaseException:
        staged.discard()
        raise
    staged.commit()


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def read_npy_header(fp: Any) -> tuple[tuple[int, ...], bool, Any]:
    """(shape, fortran_order, dtype) of one untrusted ``.npy`` stream; ValueError otherwise.

    numpy's header parser (``ast``, ``tokenize``) raises many kinds of errors on damaged
    text; the header is at most 10 000 characters (its ``max_header_size``). The one
    place both untrusted ``.npz`` readers (plans, run dirs) parse a header.
    """
    from numpy.lib import format as npy_format

    try:
        version = npy_format.read_magic(fp)
        if version == (1, 0):
            return npy_format.read_array_header_1_0(fp)
        if version == (2, 0):
            return npy_format.read_array_header_2_0(fp)
    except Exception as exc:
        raise ValueError(f"not a valid .npy header ({type(exc).__name__})") from None
    raise ValueError(f"unsupported .npy version {version}")


def read_npz(path: str | Path, *, max_bytes: int) -> dict[str, Any]:
    """Read every array of an ``.npz`` without trusting it: no pickles, nothing allocated
    beyond what the file really holds, at most ``max_bytes`` in all.

    Each member's ``.npy`` header is read first: a header claiming more elements than the
    member's bytes hold (``shape=(10**9,)`` in a 1 kB file) is refused before numpy
    allocates the array, and so is a file whose members add up to more than
    ``max_bytes``. Raises :class:`ValueError` with a one-line reason for anything that is
    not such a file (truncated, not a zip, compressed members lying about their size, …).
    """
    import zipfile
    import zlib

    from numpy.lib import format as npy_format

    out: dict[str, Any] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > max_bytes:
                raise ValueError(f"{total} bytes of arrays, more than {max_bytes}")
            for info in infos:
                name = info.filename.removesuffix(".npy")
                with zf.open(info) as fh:
                    try:
                        shape, _fortran, dtype = read_npy_header(fh)
                    except ValueError as exc:
                        raise ValueError(f"{info.filename}: {exc}") from None
                    if dtype.hasobject:
                        raise ValueError(f"{info.filename}: object arrays are not allowed")
                    count = 1
                    for dim in shape:
                        count *= dim
                    if count * dtype.itemsize > info.file_size - fh.tell():
                        raise ValueError(
                            f"{info.filename}: header claims {shape} {dtype}, more than the "
                            f"{info.file_size} bytes it holds"
                        )
                with zf.open(info) as fh:
                    out[name] = npy_format.read_array(fh, allow_pickle=False)
    except ValueError:
        raise
    except (OSError, EOFError, KeyError, RuntimeError, NotImplementedError, zlib.error,
            zipfile.BadZipFile, TypeError, SyntaxError) as exc:  # fmt: skip
        raise ValueError(f"{type(exc).__name__}: {exc}") from None
    return out
