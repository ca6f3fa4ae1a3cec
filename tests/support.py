"""Helpers shared by the tests that compare two summaries or records, or copy logs."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from cosim.log import LogReader, LogWriter


def without_wall(d: Any, *, prefix: str = "wall", drop: tuple[str, ...] = ()) -> Any:
    """``d`` (nested dicts and lists) without its wall-clock fields (keys starting with
    ``prefix``) and the keys in ``drop`` (for instance "log", a path that differs)."""
    if isinstance(d, dict):
        return {k: without_wall(v, prefix=prefix, drop=drop) for k, v in d.items()
                if not k.startswith(prefix) and k not in drop}
    if isinstance(d, list):
        return [without_wall(v, prefix=prefix, drop=drop) for v in d]
    return d


def copy_log(src: Path, dst: Path, *, change=None, scenario=None, version=None,
             chunk_size: int = 1 << 20) -> None:
    """Copy every message of ``src`` to ``dst`` with LogWriter; ``change(topic, i, msg)``."""
    r = LogReader(src)
    meta = r.metadata
    index: Counter = Counter()
    with LogWriter(dst, scenario=scenario or meta["scenario"], seed=meta["seed"],
                   cosim_version=version or meta["cosim_version"], chunk_size=chunk_size) as w:
        for topic, ns, msg in r.messages():
            if change is not None:
                msg = change(topic, index[topic], msg)
            index[topic] += 1
            w.write(topic, ns / 1e9, msg)
