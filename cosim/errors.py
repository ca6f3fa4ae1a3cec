"""The exceptions that cross module boundaries, in one leaf module.

Each is also importable from the module that raises it (``cosim.scenario.
ScenarioError``, ``cosim.log.LogError``, ...). ``str(err)`` is always one
line; the command line (:mod:`cosim.cli`) prints it as ``cosim: error: ...``
and exits with status 2.

This module imports nothing from cosim, so that any module may import it.
"""

from __future__ import annotations

__all__ = ["EngineError", "InputError", "LogError", "LogPathError", "OutputError",
           "ScenarioError", "StoreError", "UsageError"]


class UsageError(Exception):
    """A bad command-line argument (exit status 2)."""


class InputError(ValueError):
    """Bad input to the Python API or the command line: the base of :class:`ScenarioError`,
    :class:`LogError`, :class:`StoreError`, :class:`EngineError` and :class:`LogPathError`,
    so that one ``except`` catches every refusal of an input; ``str(err)`` is one line.
    An output that cannot be written is an :class:`OutputError` instead."""


class ScenarioError(InputError):
    """Bad scenario input; ``str(err)`` is one line naming the dotted key."""


class LogError(InputError):
    """The file is missing, not MCAP, corrupt, or lacks the cosim metadata.

    ``str(err)`` is one line naming the file and what is wrong.
    """


class StoreError(InputError):
    """The store file cannot be opened or is not a cosim validation store."""


class EngineError(InputError):
    """The chosen engine cannot run this scenario (a usage error: exit 2)."""


class LogPathError(InputError):
    """The log file cannot be created (a bad ``--out``)."""


class OutputError(Exception):
    """An output (log, store, report, figure) cannot be written; one line naming the argument.

    ``status``: 2 for a bad path (a directory, under a regular file, read-only),
    1 for an I/O failure (a full disk).
    """

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(message)
        self.status = status
