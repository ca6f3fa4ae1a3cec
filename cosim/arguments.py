"""The integer arguments that the command line and the Python API share, with their ranges.

``cosim run --seed`` and ``cosim.simulate(seed=...)``, ``cosim validate --reps``
and ``cosim.validate(reps=...)``, ... refuse the same values with the same line,
naming the argument as the caller wrote it: :func:`integer` (the API, ``seed``)
raises :class:`~cosim.errors.ScenarioError`, :func:`parse_integer` (the command
line, ``--seed``) :class:`~cosim.errors.UsageError` (exit status 2). The ranges
(:data:`SEED`, :data:`REPS`, :data:`WORKERS`, :data:`POSITIVE`):

- seed: 0..2^63 - 1, what ``run.seed`` accepts (a log stores it as a signed
  64-bit integer, and ``cosim replay`` refuses any other).
- reps: 1..1000000 replications per sweep point (a validation holds the list of
  its replications in memory: 1e8 ran out of it).
- workers: 1..1024 worker processes (``--workers 100000`` forked that many; a
  validation starts at most one per batch it runs, :mod:`cosim.montecarlo.sweep`).
- batch size: >= 1.

A bound is written in decimal digits (``1..1000000``, not ``1..1e6``: the command
line takes digits only), 2^63 - 1 aside, which also gives its digits.

An integer is an ``int`` or a numpy integer scalar; a bool is not one, nor is a
float (3.0 included). On the command line it is written in decimal digits.

This module imports nothing from cosim but :mod:`cosim.errors`, :mod:`cosim.fmt` and
:data:`cosim.scenario_domain.MAX_INT`.
"""

from __future__ import annotations

import operator
import re
from collections.abc import Callable
from typing import Any, NamedTuple

from cosim.errors import ScenarioError, UsageError
from cosim.fmt import abridged, literal
from cosim.fmt import integer as short_integer
from cosim.scenario_domain import MAX_INT

__all__ = ["MAX_REPS", "MAX_SEED", "MAX_WORKERS", "POSITIVE", "REPS", "SEED", "WORKERS", "Range",
           "integer", "option", "parse_integer"]

#: the largest seed [1]: ``run.seed``'s bound
MAX_SEED = MAX_INT
#: the most replications per sweep point [1] of one validation
MAX_REPS = 10**6
#: the most worker processes [1] of one validation (each is a Python process of its own)
MAX_WORKERS = 1024


class Range(NamedTuple):
    """The integers ``lo..hi`` (``hi`` None: no upper bound); above ``hi`` is "above the
    cap" of ``hi_text`` ``unit`` if ``unit`` is given, out of range otherwise."""

    lo: int
    hi: int | None = None
    hi_text: str = ""
    unit: str = ""


SEED = Range(0, MAX_SEED, "2^63 - 1")
REPS = Range(1, MAX_REPS, str(MAX_REPS), "replications per sweep point")
WORKERS = Range(1, MAX_WORKERS, str(MAX_WORKERS), "worker processes")
POSITIVE = Range(1)

_DECIMAL = re.compile(r"[+-]?[0-9]+")


def integer(name: str, v: Any, allowed: Range) -> int:
    """``v`` as an int in ``allowed``, or ScenarioError naming ``name`` (and ``v``'s type)."""
    if isinstance(v, bool) or type(v).__name__ in ("bool", "bool_"):  # numpy's bool too
        raise ScenarioError(f"{name}: expected an integer, got {literal(bool(v))} (a bool)")
    try:
        n = operator.index(v)
    except TypeError:
        shown = literal(v)
        if type(v).__module__ == "builtins":  # literal() names any other type itself
            shown += f" (a {type(v).__qualname__})"
        raise ScenarioError(f"{name}: expected an integer, got {shown}") from None
    _check(name, n, allowed)
    return n


def parse_integer(name: str, text: str, allowed: Range) -> int:
    """A command-line integer (decimal digits 0-9) in ``allowed``: UsageError otherwise."""
    if not _DECIMAL.fullmatch(text):
        raise UsageError(f"{name}: expected an integer, got {text!r}")
    digits = text.lstrip("+-").lstrip("0") or "0"
    if len(digits) > 20:  # beyond every bound (and int() refuses a very long text)
        sign = "-" if text.startswith("-") else ""
        raise UsageError(f"{name}: {_range(allowed)}, got {sign}"
                         f"{abridged(digits, 20, 6, 'digits')}")
    n = int(text)
    try:
        _check(name, n, allowed)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    return n


def option(name: str, allowed: Range) -> Callable[[str], int]:
    """The argparse ``type`` of option ``name``: :func:`parse_integer` (its UsageError is
    not one argparse rewrites, so the line names ``name`` first)."""
    def parse(text: str) -> int:
        return parse_integer(name, text, allowed)

    return parse


def _range(allowed: Range) -> str:
    if allowed.hi is None:
        return f"must be an integer >= {allowed.lo}"
    return f"must be an integer in {allowed.lo}..{allowed.hi_text or allowed.hi}"


def _check(name: str, n: int, allowed: Range) -> None:
    if allowed.unit and allowed.hi is not None and n > allowed.hi:
        raise ScenarioError(f"{name}: {short_integer(n)} {allowed.unit}, above the cap of "
                            f"{allowed.hi_text}")
    if n < allowed.lo or (allowed.hi is not None and n > allowed.hi):
        raise ScenarioError(f"{name}: {_range(allowed)}, got {short_integer(n)}")
