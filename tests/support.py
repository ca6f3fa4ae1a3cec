"""Helpers shared by the tests that compare two summaries or records."""

from __future__ import annotations

from typing import Any


def without_wall(d: Any, *, prefix: str = "wall", drop: tuple[str, ...] = ()) -> Any:
    """``d`` (nested dicts and lists) without its wall-clock fields (keys starting with
    ``prefix``) and the keys in ``drop`` (for instance "log", a path that differs)."""
    if isinstance(d, dict):
        return {k: without_wall(v, prefix=prefix, drop=drop) for k, v in d.items()
                if not k.startswith(prefix) and k not in drop}
    if isinstance(d, list):
        return [without_wall(v, prefix=prefix, drop=drop) for v in d]
    return d
