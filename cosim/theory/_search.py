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


def largest_true_near(ok: Callable[[int], bool], guess: int, hi: int) -> int:
    """The largest n in [0, hi) with ok(n), for ok monotone (true, then false) and taken as
    true at 0 (0: none), galloping out from ``guess`` (few calls when guess is close)."""

    def ok0(n: int) -> bool:
        return n == 0 or ok(n)

    g = min(max(int(guess), 0), hi - 1)
    step = 1
    if ok0(g):
        lo = g
        while g + step < hi and ok0(g + step):
            lo, step = g + step, 2 * step
        return largest_true(ok0, lo, min(g + step, hi))
    top = g
    while g - step > 0 and not ok0(g - step):
        top, step = g - step, 2 * step
    return largest_true(ok0, max(g - step, 0), top)
