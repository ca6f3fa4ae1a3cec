"""Output arguments of the command line (``--out``, ``--store``, ``--report``, ``--plot``).

Each is checked before the command starts work (:func:`check_file_target`,
:func:`check_dir_target`), and the writing itself runs inside
:func:`writing`, which turns an OSError into one line naming the argument:
:class:`~cosim.errors.OutputError` with exit status 2 for a bad path (a
directory where a file belongs, a path under a regular file, a read-only
folder) or 1 for an I/O failure (a full disk). The files themselves are
written atomically (:mod:`cosim.atomic`).
"""

from __future__ import annotations

import errno
import os
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from cosim.errors import OutputError

__all__ = ["IO_FAILURES", "check_dir_target", "check_file_target", "writing"]

#: errno values of an I/O failure (exit 1) rather than of a bad path (exit 2)
IO_FAILURES = frozenset({errno.ENOSPC, errno.EIO, errno.EFBIG, errno.EDQUOT})


def _nearest_existing(p: Path) -> Path:
    """``p`` or the closest of its ancestors that exists."""
    p = Path(os.path.abspath(p))
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_parent(arg: str, path: str, parent: Path) -> None:
    base = _nearest_existing(parent)
    if not base.is_dir():
        raise OutputError(f"{arg}: {path!r} is under {str(base)!r}, which is not a directory")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(f"{arg}: cannot write {path!r} (folder {str(base)!r} is read-only)")


def check_file_target(arg: str, path: str | os.PathLike[str]) -> None:
    """Refuse (exit 2) a file path that is a directory, under a regular file or read-only."""
    p = Path(path)
    if str(path) == "" or p.is_dir():
        raise OutputError(f"{arg}: {str(path)!r} is a directory, not a file")
    _check_parent(arg, str(path), p.parent)


def check_dir_target(arg: str, path: str | os.PathLike[str]) -> None:
    """Refuse (exit 2) a directory path that is a regular file, under one or read-only."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{arg}: {str(path)!r} exists and is not a directory")
    _check_parent(arg, str(path), p)


@contextmanager
def writing(arg: str, path: str | os.PathLike[str]) -> Iterator[None]:
    """OSError / SQLite I/O errors inside -> :class:`OutputError` naming ``arg``."""
    try:
        yield
    except OSError as exc:
        status = 1 if exc.errno in IO_FAILURES else 2
        what = "an I/O failure" if status == 1 else "a bad path"
        raise OutputError(f"{arg}: cannot write {str(path)!r} ({exc.strerror or exc}: "
                          f"{what})", status) from None
    except sqlite3.OperationalError as exc:
        text = str(exc)
        status = 1 if ("full" in text or "I/O" in text) else 2
        raise OutputError(f"{arg}: cannot write {str(path)!r} ({text})", status) from None
