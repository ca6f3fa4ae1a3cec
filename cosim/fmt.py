"""Number formatting of the text outputs: SI prefixes and short numbers.

:func:`si` writes a quantity with an SI prefix (``3.951 ms``, ``891.4 kHz``),
:func:`num` a dimensionless number (``0.05263``, ``1.3e-111``), :func:`fixed`
a number with fixed decimals and a unit (``3.45 s``), :func:`pct` a share as a
percentage (``1.2 %``), :func:`literal` a value as the user wrote it (in error
messages). None and NaN are ``n/a``. :func:`abridged` cuts what an error line echoes
(a key, a value, a ``--set`` string) to its head and its length, :func:`integer` a
huge integer to its leading digits (``123456... (5000 digits)``), so that a line
stays short.

This module imports nothing from cosim.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from typing import Any

__all__ = ["abridged", "fixed", "integer", "literal", "num", "pct", "si"]

#: the longest value [characters] that :func:`literal` writes whole
LONGEST_LITERAL = 120
_PREFIXES = ((1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "u"))


def _missing(x: Any) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def si(x: Any, unit: str = "s") -> str:
    """``x`` [``unit``] with an SI prefix from G to u, 4 significant digits.

    Times of 1 s and more keep 6 digits (``12.3456 s``: a simulated time, not
    a delay); 0 is ``0 unit``, infinity ``inf unit``, None and NaN ``n/a``.
    """
    if _missing(x):
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return f"{'-' if x < 0 else ''}inf {unit}"
    if x == 0:
        return f"0 {unit}"
    if unit == "s" and abs(x) >= 1:
        return f"{x:.6g} s"
    factor, prefix = next((p for p in _PREFIXES if abs(x) >= p[0]), _PREFIXES[-1])
    return f"{x / factor:.4g} {prefix}{unit}"


def num(x: Any, digits: int = 4) -> str:
    """A float with ``digits`` significant digits (``inf``, ``-inf``), other values by ``str``.

    None and NaN are ``n/a``.
    """
    if _missing(x):
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def fixed(x: Any, unit: str = "", digits: int = 2, missing: str = "n/a") -> str:
    """``x`` with ``digits`` decimals and ``unit`` appended as given (``" s"``);
    ``missing`` for None, NaN and infinity."""
    if x is None or not math.isfinite(x):
        return missing
    return f"{x:.{digits}f}{unit}"


def pct(x: Any) -> str:
    """A share in [0, 1] as a percentage: 1 decimal, 2 significant digits below 0.1 %."""
    if x is None or not math.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    return f"{100 * x:.2g} %" if x < 1e-3 else f"{100 * x:.1f} %"


def abridged(text: str, longest: int = 80, keep: int = 48, unit: str = "characters", *,
             quote: bool = False) -> str:
    """``text`` for an error line: whole if it has at most ``longest`` characters, else its
    first ``keep`` and its length (``network.upl... (100000 characters)``); ``quote``:
    ``repr`` of it, or of its head (``'network.upl'... (100000 characters)``)."""
    if len(text) <= longest:
        return repr(text) if quote else text
    head = text[:keep]
    return f"{head!r}... ({len(text)} {unit})" if quote else f"{head}... ({len(text)} {unit})"


def integer(v: int) -> str:
    """An integer for an error line: up to 20 digits whole, else its first 6 and how many
    (``123456... (5000 digits)``), or its size in bits where ``str`` refuses it."""
    sign = "-" if v < 0 else ""
    if abs(v).bit_length() > 10_000:  # str() refuses more than 4300 digits
        return f"{sign}an integer of {abs(v).bit_length()} bits"
    return sign + abridged(str(abs(v)), 20, 6, "digits")


def literal(v: Any) -> str:
    """A value as it would be written in TOML/JSON (floats by ``repr``), for error messages,
    abridged beyond :data:`LONGEST_LITERAL` characters (huge integers to their leading
    digits, :func:`integer`).

    Dates and times are written as TOML writes them (``1979-05-27``); a value
    of any other type (a Python object that TOML cannot give) by ``repr`` and
    its type (``Decimal('3') (a decimal.Decimal)``), never as if it were a string.
    """
    return abridged(repr(v) if isinstance(v, float) else _json(v), LONGEST_LITERAL, 80)


def _json(v: Any) -> str:
    if isinstance(v, int) and not isinstance(v, bool):
        return integer(v)
    if v is None or isinstance(v, (str, int, float)):
        return json.dumps(v)
    if isinstance(v, (dt.date, dt.time)):
        return v.isoformat()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_json(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {_json(x)}" for k, x in v.items()) + "}"
    t = type(v)
    name = t.__qualname__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__qualname__}"
    return f"{v!r} (a {name})"
