"""A log file written safely: a unique ``.part`` beside it, an advisory lock, an atomic rename.

docs/model.md section 4.6 ("The MCAP log"). :class:`OutFile` holds

- an exclusive ``fcntl.flock`` on ``RUN.mcap.lock`` (next to the log, holding
  the writer's pid) for as long as the log is written, so that a second writer
  to the same path is refused at once with :class:`LogBusy` naming the pid;
- the data file ``RUN.mcap.<pid>.<random>.part``, created exclusively in the
  target folder, so that two writers never share bytes;

and :meth:`OutFile.commit` fsyncs, renames the ``.part`` file onto the final
name (atomic on POSIX) and fsyncs the folder; :meth:`OutFile.discard` removes
it. A SIGKILL-ed writer leaves its ``.part`` file (and a lock file no process
holds, which the next writer takes over); :func:`find_part` finds the newest.
"""

from __future__ import annotations

import errno
import fcntl
import glob
import os
import secrets
import time
from typing import IO

from cosim.errors import LogPathError

__all__ = ["LOCK_SUFFIX", "PART_SUFFIX", "LogBusy", "LogWriteError", "OutFile", "find_part"]

#: Suffix of the file being written; renamed away on close.
PART_SUFFIX = ".part"
#: Suffix of the lock file next to the log.
LOCK_SUFFIX = ".lock"


class LogBusy(LogPathError):
    """Another process is writing the same log path (a usage error: exit 2)."""

    def __init__(self, path: str, pid: str) -> None:
        super().__init__(f"{path} is being written by another cosim run (pid {pid})")
        self.path = path
        self.pid = pid


class LogWriteError(OSError):
    """Writing the log failed after it was opened (disk full, file too large, I/O error).

    ``str(err)`` is one line naming the file; the partial file has been removed.
    """

    def __str__(self) -> str:
        return f"cannot write {self.filename} ({self.strerror})"


def find_part(path: str) -> str | None:
    """The newest ``.part`` file a writer of ``path`` left (``path.part`` or
    ``path.<pid>.<random>.part``), or None."""
    found = glob.glob(glob.escape(path) + ".*" + PART_SUFFIX)
    if os.path.exists(path + PART_SUFFIX):
        found.append(path + PART_SUFFIX)
    best: tuple[float, str] | None = None
    for p in found:
        try:
            key = (os.stat(p).st_mtime, p)
        except OSError:
            continue
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def _holder(fd: int) -> str:
    """The pid the lock's holder wrote into the lock file ("unknown" if none): the holder
    writes it just after taking the lock, so an empty file is read again a few times."""
    for _ in range(20):
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        if text:
            return text
        time.sleep(0.005)
    return "unknown"


def _lock(path: str) -> int:
    """An fd holding the exclusive lock of ``path``'s lock file; :class:`LogBusy` if taken.

    The lock file is removed by its holder when done, so after taking the lock
    the fd must still be the file at that name (else retry with the new one).
    """
    lock_path = path + LOCK_SUFFIX
    while True:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                pid = _holder(fd)
            finally:
                os.close(fd)
            raise LogBusy(path, pid) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock_path))
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return fd
        os.close(fd)  # its holder removed it as we took it: take the new one


class OutFile:
    """The final path ``path``, written through a unique ``.part`` file under a lock.

    :raises IsADirectoryError: ``path`` is a directory (checked before anything is made).
    :raises LogBusy: another process holds the lock of ``path``.
    :raises OSError: the lock or ``.part`` file cannot be created.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        if os.path.isdir(path):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), path)
        self._lock_fd: int | None = _lock(path)
        try:
            while True:
                part = f"{path}.{os.getpid()}.{secrets.token_hex(4)}{PART_SUFFIX}"
                try:
                    fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC,
                                 0o666)
                    break
                except FileExistsError:
                    continue
            self.part_path: str = part
            self.file: IO[bytes] = os.fdopen(fd, "wb")
        except BaseException:
            self._unlock()
            raise

    def sync(self) -> None:
        """Flush Python's buffer and fsync the ``.part`` file."""
        self.file.flush()
        os.fsync(self.file.fileno())

    def commit(self) -> None:
        """fsync, close, rename onto the final name, fsync the folder, release the lock.

        On failure the ``.part`` file is removed and the lock released
        (:class:`LogWriteError`).
        """
        try:
            self.sync()
            self.file.close()
            if os.path.isdir(self.path):  # made while we wrote
                raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), self.path)
            os.replace(self.part_path, self.path)
        except OSError as exc:
            self.discard()
            raise LogWriteError(exc.errno, exc.strerror or str(exc), self.path) from None
        except BaseException:
            self.discard()
            raise
        _fsync_dir(os.path.dirname(os.path.abspath(self.path)))
        self._unlock()

    def discard(self) -> None:
        """Close and remove the ``.part`` file, release the lock; never raises OSError."""
        try:
            self.file.close()
        except OSError:
            pass  # the buffered bytes could not be written: they are discarded anyway
        _remove(self.part_path)
        self._unlock()

    def _unlock(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is None:
            return
        _remove(self.path + LOCK_SUFFIX)  # while holding the lock (see _lock)
        os.close(fd)


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


def _fsync_dir(directory: str) -> None:
    """Make a rename durable (POSIX); silently skipped where unsupported."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
