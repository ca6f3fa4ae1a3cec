"""Monotone searches shared by the network-stage solvers (pure functions)."""

from __future__ import annotations

from collections.abc import Callable


def largest_true(ok: Callable[[int], bool], lo: int, hi: int) -> int:
    """The largest n in [lo, hi) with ok(n), for ok true at lo and monotone (true, then false)."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def boundary(below: Callable[[float], bool], lo: float, hi: float, rel: float = 1e-12) -> float:
    """The point where ``below`` turns false, to ``rel`` relative: ``below(lo)`` is true,
    ``below(hi)`` false, and ``below`` is monotone; returns the false end."""
    while hi - lo > rel * hi:
        mid = 0.5 * (lo + hi)
        if below(mid):
            lo = mid
        else:
            hi = mid
    return hi
