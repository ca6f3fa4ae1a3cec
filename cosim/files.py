"""What an input path is, for the error line that refuses it.

A scenario file (:mod:`cosim.scenario_text`) and a validation store
(:mod:`cosim.montecarlo.store`) must be regular files: a directory cannot be
read as one, a FIFO blocks its reader, and a device such as ``/dev/zero`` never
ends. :func:`file_kind` names what the path is instead.

This module imports nothing from cosim.
"""

from __future__ import annotations

import stat

__all__ = ["file_kind"]

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def file_kind(mode: int) -> str:
    """What a file of ``os.stat`` mode ``mode`` is (``a directory``, ``a FIFO (named pipe)``,
    ...; ``a regular file``)."""
    if stat.S_ISREG(mode):
        return "a regular file"
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")
