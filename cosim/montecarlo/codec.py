"""The storage codec of a replication's arrays: zlib-compressed JSON of float lists.

Written by the workers, read by the analysis and the reports; NaN and
infinity travel as JSON null and come back as NaN. Times in s, positions in m.
"""

from __future__ import annotations

import json
import math
import zlib
from typing import Any

import numpy as np


def pack_arrays(arrays: dict[str, Any]) -> bytes:
    """zlib-compressed JSON of a dict of float lists (NaN as null)."""
    clean = {k: [None if (v is None or not math.isfinite(v)) else v for v in vals]
             for k, vals in arrays.items()}
    return zlib.compress(json.dumps(clean, separators=(",", ":")).encode(), 6)


def unpack_arrays(blob: bytes | None) -> dict[str, np.ndarray]:
    """Inverse of :func:`pack_arrays` (null becomes NaN)."""
    if not blob:
        return {}
    raw = json.loads(zlib.decompress(blob).decode())
    return {k: np.array([math.nan if v is None else v for v in vals], dtype=float)
            for k, vals in raw.items()}
