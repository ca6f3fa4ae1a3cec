"""JSON-safe copies of results: the one cleaner of the package.

:func:`clean` is what every JSON output goes through (``cosim run --json``,
the validation store, the MCAP log writer when a message holds NaN/inf).
It is on the log writer's hot path, so flat containers of plain scalars are
handled without recursion or ``isinstance`` chains.

This module imports nothing from cosim.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["clean"]

_PLAIN = frozenset({int, str, bool, type(None)})


def clean(obj: Any) -> Any:
    """A JSON-safe copy of ``obj``: NaN and +-inf become ``None`` (JSON null).

    Walks dicts (and other mappings), lists, tuples and sets; tuples and sets
    become lists. numpy arrays are converted with ``.tolist()`` and numpy
    scalars with ``.item()``; float subclasses (``np.float64``) become plain
    floats, which ``json`` writes with the same digits. Anything else is
    returned as it is.
    """
    tp = type(obj)
    if tp is float:
        return obj if obj - obj == 0.0 else None  # inf - inf and nan - nan are nan
    if tp is dict:
        out = {}
        for key, v in obj.items():
            tv = type(v)
            if tv is float:
                out[key] = v if v - v == 0.0 else None
            elif tv in _PLAIN:
                out[key] = v
            else:
                out[key] = clean(v)
        return out
    if tp is list or tp is tuple:
        return [
            (v if v - v == 0.0 else None)
            if type(v) is float
            else (v if type(v) in _PLAIN else clean(v))
            for v in obj
        ]
    if tp in _PLAIN:
        return obj
    if isinstance(obj, np.ndarray):
        return clean(obj.tolist())
    if isinstance(obj, np.generic):
        return clean(obj.item())
    if isinstance(obj, float):  # other float subclasses
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return clean(dict(obj))
    if isinstance(obj, list | tuple | set | frozenset):
        return clean(list(obj))
    return obj
