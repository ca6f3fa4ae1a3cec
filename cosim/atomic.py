"""Atomic output files: written under a unique temporary name, renamed when complete.

Every output of cosim (report pages, figures, a new store) goes through
:func:`atomic_path` or :func:`write_atomic`: the bytes are written to a
unique hidden name in the target's own folder (``.NAME.XXXXXXXX.tmp.EXT``,
same file system, so the rename is atomic), and only a complete file is
renamed onto the final name. On any failure, or a signal, the temporary
file is removed and nothing is left under the final name; two writers of
one path never interleave their bytes (the last rename wins, whole).

Errors are the OSError of the failing call (the caller names its argument).
This module imports nothing from cosim.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["TMP_MARK", "atomic_path", "temp_name", "write_atomic"]

#: part of every temporary name (so that leftovers of a SIGKILL can be recognised)
TMP_MARK = ".tmp"


def temp_name(path: str | os.PathLike[str]) -> Path:
    """Create (empty, mode 0600 then the umask's) and return a unique temporary file
    beside ``path``; its name keeps ``path``'s extension (matplotlib chooses the format by it).
    """
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=f"{TMP_MARK}{p.suffix}",
                               dir=p.parent if str(p.parent) else ".")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    return Path(tmp)


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is renamed onto ``path``.

    Refuses (IsADirectoryError) a ``path`` that is an existing directory before
    anything is written. ``fsync``: flush the file to disk before the rename.
    """
    final = Path(path)
    if final.is_dir():
        raise IsADirectoryError(21, "Is a directory", str(final))
    tmp = temp_name(final)
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, final)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_atomic(path: str | os.PathLike[str], data: bytes | str, *,
                 fsync: bool = True) -> None:
    """Write ``data`` (str: UTF-8) to ``path`` atomically (:func:`atomic_path`)."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path, fsync=fsync) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(raw)
