"""Output of the command line: JSON on stdout.

Numbers in text are formatted by :mod:`cosim.fmt`.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any

from cosim.cli.boundary import one_line
from cosim.fmt import num
from cosim.jsonsafe import clean

__all__ = ["loops_header", "note", "per_loop", "print_json"]


def print_json(obj: Any) -> None:
    """Print ``obj`` as indented JSON, NaN/inf as null (:func:`cosim.jsonsafe.clean`)."""
    print(json.dumps(clean(obj), indent=2, allow_nan=False))


def note(text: str, flush: bool = False) -> None:
    """One line on stderr (``cosim: ...``), control characters escaped."""
    print(one_line(text), file=sys.stderr, flush=flush)


def loops_header(s: dict[str, Any]) -> str:
    """The totals line of a run of several loops (``cosim run``, ``cosim replay``)."""
    return (f"{s['n_loops']} loops, {s['rounds']} rounds, {s['rounds_lost']} lost (pooled loss "
            f"rate {num(s['loss_rate'])}, worst loop {num(s['loss_rate_worst'])}); packets "
            + ", ".join(f"{k} {v}" for k, v in s["packets"].items()))


def per_loop(s: dict[str, Any], block: Callable[[dict[str, Any]], str]) -> str:
    """One text block per loop of a summary of several loops, each from ``block``."""
    lines = []
    for name, ls in s["loops"].items():
        lines.append(f"loop {name}:")
        lines += ["  " + line for line in block(ls).splitlines()]
    return "\n".join(lines)
