"""A scenario's text: the file read with bounds, TOML parsed, nesting bounded.

:func:`read_file` reads a scenario file: a regular file (not a directory, FIFO,
device or socket: ``cosim run /dev/zero`` read without end), at most
:data:`MAX_FILE_BYTES` of it, UTF-8 with or without a byte-order mark (UTF-16 is
refused by its mark).
:func:`parse` parses TOML text, refusing text nested deeper than the parser's
recursion can go (or an integer longer than ``int()`` converts) as invalid TOML;
:func:`check_depth` refuses a parsed value (or an API dict) of more than
:data:`MAX_DEPTH` levels of tables and arrays before any code recurses over it.
:func:`parse_value` parses the value of a ``--set`` (TOML, or a bare word as a
string). Every problem raises :class:`~cosim.errors.ScenarioError`, one line naming
the file or the key.
"""

from __future__ import annotations

import os
import stat
import sys
import tomllib
from pathlib import Path
from typing import Any

from cosim.errors import ScenarioError
from cosim.files import file_kind
from cosim.fmt import abridged
from cosim.scenario_keys import shown

__all__ = ["MAX_DEPTH", "MAX_FILE_BYTES", "check_depth", "parse", "parse_value", "read_file"]

#: the largest scenario file [byte] (Table I's is 1 kB; a sweep of 10^5 values ~1 MB)
MAX_FILE_BYTES = 16 * 2**20
#: most levels of tables and arrays in a scenario (a matrix of a loop in a sweep needs 5)
MAX_DEPTH = 32
_UTF8_BOM = b"\xef\xbb\xbf"
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")


def read_file(path: str | os.PathLike[str]) -> str:
    """The text of scenario file ``path``: a regular file of at most :data:`MAX_FILE_BYTES`
    bytes, UTF-8 (a leading byte-order mark is dropped, as editors on Windows write one),
    or ScenarioError naming ``path``.

    It is opened without blocking (a FIFO is refused, not waited on) and at most
    MAX_FILE_BYTES + 1 bytes are read (a file whose size the system does not tell, as
    in /proc, cannot make it read more)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario ({exc.strerror or exc})") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ScenarioError(f"{path}: {file_kind(mode)}, not a scenario file (a TOML file)")
        chunks, left = [], MAX_FILE_BYTES + 1
        while left > 0 and (chunk := os.read(fd, min(left, 2**20))):
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > MAX_FILE_BYTES:
        raise ScenarioError(f"{path}: more than {MAX_FILE_BYTES // 2**20} MiB, too large for "
                            "a scenario file")
    if data.startswith(_UTF16_BOMS):
        raise ScenarioError(f"{path}: UTF-16 text (by its byte-order mark), not UTF-8")
    try:
        return data.removeprefix(_UTF8_BOM).decode("utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a UTF-8 text file") from None


def parse(text: str, where: str | Path) -> dict[str, Any]:
    """TOML ``text`` as a dict of at most :data:`MAX_DEPTH` levels; ScenarioError naming
    ``where`` (the file) if it is invalid TOML, or naming the key nested too deeply."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: invalid TOML ({exc})") from None
    except (RecursionError, ValueError) as exc:
        raise ScenarioError(f"{where}: invalid TOML ({_beyond(exc)})") from None
    check_depth(raw)
    return raw


def parse_value(raw: str, key: str) -> Any:
    """The value ``raw`` of ``--set key=raw``: TOML, or a bare word (letters, digits,
    ``-_.``) as a string; ScenarioError naming ``key`` otherwise."""
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if raw and all(c.isalnum() or c in "-_." for c in raw):
            return raw
        raise ScenarioError(f"{shown(key)}: cannot parse value {abridged(raw, quote=True)} "
                            "(use TOML syntax)") from None
    except (RecursionError, ValueError) as exc:
        raise ScenarioError(f"{shown(key)}: invalid TOML ({_beyond(exc)})") from None
    check_depth(value, key)
    return value


def _beyond(exc: Exception) -> str:
    """What of the text is beyond the TOML parser's reach (``exc``: what it raised): nesting
    deeper than its recursion, or an integer longer than ``int()`` converts."""
    if isinstance(exc, RecursionError):  # arrays or inline tables ~300-500 deep
        return "nested too deeply"
    if "integer string conversion" in str(exc):
        return f"an integer of more than {sys.get_int_max_str_digits()} digits"
    raise exc


def check_depth(tree: Any, name: str = "") -> None:
    """ScenarioError if ``tree`` has more than :data:`MAX_DEPTH` levels of dicts and lists,
    naming the dotted key (``name`` and the path below it) where it does.

    Iterative: it holds for a value nested deeper than Python's recursion limit (or one
    that contains itself), which the recursive walks of scenario values could not. Only
    tables and arrays are visited, and the path is written out only for the error line."""
    # (container, its depth, (the parent's entry, key or index) or None for the top)
    stack: list[tuple[Any, int, Any]] = [(tree, 0, None)]
    while stack:
        node, depth, where = stack.pop()
        if isinstance(node, dict):
            items: Any = node.items()
        elif isinstance(node, list | tuple):  # an API value may hold tuples
            items = enumerate(node)
        else:
            continue
        if depth >= MAX_DEPTH:
            raise ScenarioError(f"{shown(_path(name, where))}: nested too deeply (more than "
                                f"{MAX_DEPTH} levels of tables and arrays)")
        stack += [(v, depth + 1, (where, k)) for k, v in items
                  if isinstance(v, dict | list | tuple)]


def _path(name: str, where: Any) -> str:
    """The dotted key of a :func:`check_depth` entry (``name`` below which it lies)."""
    parts = []
    while where is not None:
        where, k = where
        parts.append(f"[{k}]" if isinstance(k, int) else f".{k}")
    path = name + "".join(reversed(parts))
    return path.removeprefix(".")
