"""The error boundary of the command line: every command runs inside :func:`guarded`.

Exit statuses (README "Errors and exit statuses"):

* 0: done; 1: a failed run (an I/O failure, or an error the code did not
  foresee, reported as one line); 2: bad input (:data:`BAD_INPUT`, argparse
  errors, a bad path of an output argument);
* 130 / 143: SIGINT / SIGTERM, also during start-up and after the run (the
  output is then printed whole or not at all);
* 141: the reader of stdout went away (``| head``): quietly, as Unix tools do.

Every failure is ONE line on stderr, ``cosim: error: ...``, control characters
escaped (:func:`one_line`). ``--debug`` or ``COSIM_DEBUG=1`` also prints the
traceback. A command's stdout is kept in memory and written after the command
with SIGINT and SIGTERM blocked, so a signal cannot cut a summary in half.

This module imports nothing heavy: :func:`cosim.cli.main` installs the signal
handlers before the subcommands (numpy, CasADi, ...) are imported.
"""

from __future__ import annotations

import io
import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from cosim.errors import (
    EngineError,
    LogError,
    LogPathError,
    OutputError,
    ScenarioError,
    StoreError,
    UsageError,
)

__all__ = ["BAD_INPUT", "DEBUG_ENV", "Terminated", "early_handlers", "guarded", "one_line"]

#: exceptions that are bad input (exit status 2)
BAD_INPUT = (UsageError, ScenarioError, LogError, EngineError, LogPathError, StoreError)
#: environment variable that shows tracebacks (like ``--debug``)
DEBUG_ENV = "COSIM_DEBUG"
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Terminated(BaseException):
    """SIGTERM, raised like KeyboardInterrupt for SIGINT (exit status 143)."""


#: the last SIGINT/SIGTERM taken while a command ran (None: none), so that an exception
#: an extension made of the interrupt (an ImportError of a module whose initialisation
#: it cut, say) still ends as the signal it was
_received: int | None = None


def _raise_terminated(signum: int, frame: Any) -> None:  # noqa: ARG001
    global _received
    _received = signum
    raise Terminated()


def _raise_interrupt(signum: int, frame: Any) -> None:  # noqa: ARG001
    global _received
    _received = signum
    raise KeyboardInterrupt


def _die_quietly(signum: int, frame: Any) -> None:  # noqa: ARG001
    """Start-up: nothing is written yet, so a signal just ends the process."""
    try:
        os.write(2, b"cosim: interrupted\n")
    finally:
        os._exit(128 + signum)


def one_line(text: str) -> str:
    """``text`` with every non-printable character escaped (\\n, \\r, \\x1b, ...)."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii")
                   for c in text)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def early_handlers() -> None:
    """SIGINT/SIGTERM end the process at once (exit 130/143, one line): start-up only."""
    if _in_main_thread():
        for s in _SIGNALS:
            signal.signal(s, _die_quietly)


@contextmanager
def _command_handlers() -> Iterator[None]:
    """SIGINT -> KeyboardInterrupt, SIGTERM -> :class:`Terminated` while a command runs."""
    if not _in_main_thread():
        yield
        return
    signal.signal(signal.SIGINT, _raise_interrupt)
    signal.signal(signal.SIGTERM, _raise_terminated)
    yield


def _debug(argv: list[str]) -> bool:
    return "--debug" in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def _status_of(exc: BaseException) -> tuple[int, str | None]:
    """(exit status, the error line or None) of an exception that ended a command."""
    if isinstance(exc, KeyboardInterrupt):
        return 130, "cosim: interrupted"
    if isinstance(exc, Terminated):
        return 143, "cosim: terminated"
    status = getattr(exc, "status", None)  # cosim.runner.Interrupted
    if isinstance(status, int) and not isinstance(exc, Exception) and status in (130, 143):
        return status, "cosim: interrupted"
    if isinstance(exc, SystemExit):
        code = exc.code
        return (code if isinstance(code, int) else 0 if code is None else 2), (
            None if code is None or isinstance(code, int) else f"cosim: error: {code}")
    if isinstance(exc, BAD_INPUT):
        return 2, f"cosim: error: {exc}"
    if isinstance(exc, OutputError):
        return exc.status, f"cosim: error: {exc}"
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        return 1, f"cosim: error: {where}{exc.strerror or exc}"
    if isinstance(exc, MemoryError):
        return 1, "cosim: error: out of memory"
    return 1, (f"cosim: error: unexpected {type(exc).__name__}: {exc} (--debug or "
               f"{DEBUG_ENV}=1 shows the traceback)")


def _say(line: str, stderr: Any) -> None:
    try:
        stderr.write(one_line(line) + "\n")
        stderr.flush()
    except (OSError, ValueError):  # stderr is gone too: nothing more to say
        pass


def _quiet_stdout(stdout: Any) -> None:
    """Point fd 1 at /dev/null: no second error when Python flushes stdout at exit."""
    try:
        fd = stdout.fileno()
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def _flush_out(text: str, stdout: Any) -> tuple[int, str | None] | None:
    """Write a command's stdout; None if written, else (status, line)."""
    if not text:
        return None
    try:
        stdout.write(text)
        stdout.flush()
    except BrokenPipeError:
        _quiet_stdout(stdout)
        return 141, None
    except OSError as exc:
        _quiet_stdout(stdout)
        return 1, f"cosim: error: stdout: cannot write ({exc.strerror or exc})"
    return None


def _pending_signal() -> int | None:
    """The SIGINT/SIGTERM that arrived while they were blocked (consumed), if any."""
    got = None
    while hasattr(signal, "sigtimedwait"):
        info = signal.sigtimedwait(_SIGNALS, 0)
        if info is None:
            break
        got = info.si_signo if got is None else got
    return got


def guarded(argv: list[str], command: Callable[[list[str]], int], *,
            process: bool) -> int:
    """Run ``command(argv)`` inside the boundary; returns the exit status.

    ``process``: this is the program (``cosim`` / ``python -m cosim``), not an
    in-process call: the signal handlers are left ignoring SIGINT/SIGTERM once
    the output is written (the interpreter's exit cannot be cut either);
    otherwise the caller's handlers are restored.
    """
    global _received
    _received = None
    debug = _debug(argv)
    argv = [a for a in argv if a != "--debug"]
    main_thread = _in_main_thread()
    old = {s: signal.getsignal(s) for s in _SIGNALS} if main_thread else {}
    real_out, real_err = sys.stdout, sys.stderr
    buf = io.StringIO()
    status, line = 0, None
    blocked = main_thread and hasattr(signal, "pthread_sigmask")
    try:
        sys.stdout = buf
        try:
            with _command_handlers():
                status = int(command(argv) or 0)
        finally:
            sys.stdout = real_out
            if blocked:  # from here on a signal waits (_pending_signal), so none escapes
                signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    except BaseException as exc:  # the boundary: whatever it was, one line and a status
        if isinstance(exc, BrokenPipeError):
            status, line = 141, None
        else:
            status, line = _status_of(exc)
        if _received is not None and status < 128:  # the signal, whatever it was made into
            status = 128 + _received
            line = "cosim: interrupted" if _received == signal.SIGINT else "cosim: terminated"
        if debug and line is not None and not isinstance(exc, SystemExit):
            traceback.print_exception(exc, file=real_err)
    try:
        failed = _flush_out(buf.getvalue(), real_out)
        if failed is not None and status in (0, 1):
            status, line = failed
        if line is not None:
            _say(line, real_err)
        if blocked:
            sig = _pending_signal()
            if sig is not None and status < 128:
                status = 128 + sig
                _say("cosim: interrupted after the output was written", real_err)
    finally:
        if main_thread:
            for s, h in old.items():
                # None: a handler installed from C, which Python cannot put back
                signal.signal(s, signal.SIG_IGN if process else signal.SIG_DFL if h is None
                              else h)
        if blocked:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, _SIGNALS)
    return status
