"""Output of the command line: JSON on stdout.

Numbers in text are formatted by :mod:`cosim.fmt`.
"""

from __future__ import annotations

import json
from typing import Any

from cosim.jsonsafe import clean

__all__ = ["print_json"]


def print_json(obj: Any) -> None:
    """Print ``obj`` as indented JSON, NaN/inf as null (:func:`cosim.jsonsafe.clean`)."""
    print(json.dumps(clean(obj), indent=2, allow_nan=False))
