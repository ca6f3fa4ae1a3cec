"""What the hostile-input tests share: the entry point in process, TOML text, edited logs.

:func:`cli` runs ``cosim.cli.main(argv)`` in this process and returns its exit
status and what it printed; :func:`assert_refused` holds a refusal to the bad
input contract (exit 2, one line ``cosim: error: <key>: <reason>``, no
traceback). :func:`toml_text` writes a nested dict as TOML (dates, times,
NaN and infinities included). :func:`rewrite_metadata` copies a log with the
official ``mcap`` reader and writer, replacing its ``scenario`` metadata record.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
import math
import re
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.writer import Writer

from cosim.cli import main

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
ERROR = re.compile(r"^cosim: error: ('(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\"|\S+?): \S")


def cli(argv: Sequence[str]) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``cosim argv`` run in process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # a warning is a stderr line of the real command
        status = main(list(argv))
    lines = [f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}" for w in caught]
    return status, out.getvalue(), err.getvalue() + "".join(line + "\n" for line in lines)


def error_key(err: str) -> str:
    """The key a one-line refusal names (AssertionError if ``err`` is not one)."""
    lines = err.splitlines()
    assert len(lines) == 1, f"expected one stderr line, got {lines!r}"
    m = ERROR.match(lines[0])
    assert m, f"not 'cosim: error: <key>: <reason>': {lines[0]!r}"
    assert "Traceback" not in err
    return m.group(1)


def assert_refused(argv: Sequence[str], key: str | Callable[[str], bool],
                   reason: str | None = None) -> str:
    """``cosim argv`` exits 2 with one line naming ``key`` (or a key ``key(k)`` accepts)
    and, if given, containing ``reason``; returns the line."""
    status, _, err = cli(argv)
    assert status == 2, f"status {status}, stderr {err!r}"
    got = error_key(err)
    if callable(key):
        assert key(got), f"key {got!r} in {err!r}"
    else:
        assert got == key, f"expected key {key!r}, got {err!r}"
    if reason is not None:
        assert reason in err, f"{reason!r} not in {err!r}"
    return err.strip()


def files_under(path: Path) -> list[Path]:
    """Every file below ``path`` (what a command left behind)."""
    return sorted(p for p in path.rglob("*") if p.is_file())


# --- TOML text ---------------------------------------------------------------------------


def toml_value(x: Any) -> str:
    """``x`` as a TOML value (inline tables and arrays for containers)."""
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    if isinstance(x, str):
        return _basic_string(x)
    if isinstance(x, (dt.datetime, dt.date, dt.time)):
        return x.isoformat()
    if isinstance(x, list):
        return "[" + ", ".join(toml_value(v) for v in x) + "]"
    if isinstance(x, dict):
        return "{" + ", ".join(f"{_basic_string(str(k))} = {toml_value(v)}"
                               for k, v in x.items()) + "}"
    raise TypeError(type(x))


def _basic_string(x: str) -> str:
    """A TOML basic string: JSON escapes, but no surrogate pairs and DEL escaped."""
    return json.dumps(x, ensure_ascii=False).replace("\x7f", "\\u007f")


def toml_text(tree: dict[str, Any]) -> str:
    """A nested dict (sections of dotted names) as a TOML document."""
    top = [f"{_basic_string(k)} = {toml_value(v)}" for k, v in tree.items()
           if not isinstance(v, dict)]
    lines = list(top)
    for name, body in tree.items():
        if isinstance(body, dict):
            lines.append("[" + ".".join(_basic_string(p) for p in name.split(".")) + "]")
            lines += [f"{_basic_string(str(k))} = {toml_value(v)}" for k, v in body.items()]
    return "\n".join(lines) + "\n"


# --- edited logs -------------------------------------------------------------------------


def rewrite_metadata(src: Path, dst: Path,
                     edit: Callable[[dict[str, str]], dict[str, str]]) -> Path:
    """Copy log ``src`` to ``dst`` with its ``scenario`` metadata record replaced by
    ``edit(record)`` (every other record as it was), with the official mcap writer."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
    assert summary is not None
    meta["scenario"] = edit(dict(meta["scenario"]))
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start(header.profile, header.library)
        schemas = {s.id: w.register_schema(s.name, s.encoding, s.data)
                   for s in summary.schemas.values()}
        channels = {c.id: w.register_channel(c.topic, c.message_encoding,
                                             schemas.get(c.schema_id, 0), c.metadata)
                    for c in summary.channels.values()}
        for name, record in meta.items():
            w.add_metadata(name, record)
        for _, channel, m in messages:
            w.add_message(channels[channel.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return dst


def edit_scenario(change: Callable[[Any], Any]) -> Callable[[dict[str, str]], dict[str, str]]:
    """An ``edit`` of :func:`rewrite_metadata` that changes the logged scenario's JSON."""
    def edit(record: dict[str, str]) -> dict[str, str]:
        record["scenario"] = json.dumps(change(json.loads(record["scenario"])))
        return record

    return edit


def small_log(folder: Path) -> Path:
    """A valid log of 0.2 s of Table I (4 rounds), written by ``cosim run``."""
    path = folder / "small.mcap"
    status, _, err = cli(["run", TABLE1, "--set", "run.duration=0.2", "--out", str(path)])
    assert status == 0, err
    return path
