"""One value of one scenario key: the :class:`Key` type and the validation of a value.

A value is checked against its key's kind, sized by the plant's (n, m) where
the kind depends on them (x0, P, R, S, the input limits; docs/model.md
section 4.1). Every problem raises :class:`ScenarioError` naming the key.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.errors import ScenarioError
from cosim.fmt import integer as _big
from cosim.fmt import literal as _fmt
from cosim.scenario_domain import MAX_INT
from cosim.scenario_plant import AGV_DIMS, entry, input_bound, real_matrix, weight_r

MATRIX_DOC = "a 3x3 list of lists or a flat list of the diagonal"


def plain(v: Any) -> Any:
    """``v`` with numpy values as the Python values TOML gives (for the API's dicts).

    A numpy bool, integer or floating scalar becomes a bool, int or float, a
    numpy array of them (of any shape) nested lists; dicts and lists are
    walked. Anything else is left as it is (and refused by its key, by type).
    """
    if isinstance(v, dict):
        return {k: plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [plain(x) for x in v]
    if isinstance(v, (np.ndarray, np.bool_, np.integer, np.floating)) and v.dtype.kind in "biuf":
        return v.tolist()
    return v

@dataclass(frozen=True)
class Key:
    """One scenario key: kind, default, unit and meaning (shown by ``cosim keys``)."""

    kind: str  # float | int | bool | choice | str | list | vector | matrix | matrix1 |
    #            matrix_or_dare | rmatrix | bound (vector, matrix*, bound: sized by n, m)
    default: Any
    unit: str
    doc: str
    choices: tuple[str, ...] = ()
    check: Callable[[Any], str | None] | None = None
    optional: bool = False  # default None means "not given"
    allow_inf: bool = False
    allow_measured: bool = False


def gt0(v):
    """Check: > 0."""
    return None if v > 0 else "must be > 0"


def ge0(v):
    """Check: >= 0."""
    return None if v >= 0 else "must be >= 0"


def ge1(v):
    """Check: >= 1."""
    return None if v >= 1 else "must be >= 1"


def prob_open(v):
    """Check: a probability in (0, 1)."""
    return None if 0 < v < 1 else "must be a probability in (0, 1)"


def number(key: str, v: Any, spec: Key) -> float:
    """A finite number (or inf where ``spec.allow_inf``)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        if spec.allow_inf and isinstance(v, str) and v.strip().lower() in ("inf", "+inf"):
            return math.inf
        raise ScenarioError(f"{key}: expected a number, got {_fmt(v)}")
    try:
        x = float(v)
    except OverflowError:  # an integer beyond the range of a float
        raise ScenarioError(f"{key}: {_big(v)} is too large for a float") from None
    if math.isnan(x) or (math.isinf(x) and not spec.allow_inf):
        raise ScenarioError(f"{key}: must be finite, got {_fmt(v)}")
    if x == -math.inf:  # only +inf has a meaning ("none")
        raise ScenarioError(f"{key}: cannot be -inf (inf: none)")
    return x


def matrix(key: str, v: Any, size: int = 3) -> list[list[float]]:
    """A symmetric positive semidefinite ``size`` x ``size`` matrix (or its diagonal)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool) and size == 1:
        m = [[entry(key, v)]]
    elif isinstance(v, list) and v and all(not isinstance(r, list) for r in v):
        if len(v) != size:
            raise ScenarioError(f"{key}: a flat list must give the {size} diagonal entries, "
                                f"got {len(v)}")
        m = [[entry(key, v[i]) if i == j else 0.0 for j in range(size)] for i in range(size)]
    elif isinstance(v, list) and len(v) == size and all(
            isinstance(r, list) and len(r) == size for r in v):
        m = [[entry(key, x) for x in r] for r in v]
    else:
        raise ScenarioError(f"{key}: expected " + (
            MATRIX_DOC if size == 3 else "a number" if size == 1 else
            f"a {size}x{size} list of lists or a flat list of the {size} diagonal entries"))
    a = np.array(m)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12):
        raise ScenarioError(f"{key}: must be symmetric")
    if np.min(np.linalg.eigvalsh(a)) < -1e-12:
        raise ScenarioError(f"{key}: must be positive semidefinite")
    return m


def value(key: str, v: Any, spec: Key, dims: tuple[int, int] = AGV_DIMS) -> Any:
    """Validate and normalise one value of ``spec`` for a plant of ``dims`` = (n, m)."""
    n, m_in = dims
    k = spec.kind
    if v is None and spec.optional:
        return None
    if k == "float":
        if spec.allow_measured and v == "measured":
            return "measured"
        if spec.allow_measured and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ScenarioError(f"{key}: expected a number [{spec.unit}] or \"measured\", got "
                                f"{_fmt(v)}")
        x = number(key, v, spec)
    elif k == "int":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (
                isinstance(v, float) and not v.is_integer()):
            raise ScenarioError(f"{key}: expected an integer, got {_fmt(v)}")
        if abs(v) > MAX_INT:
            raise ScenarioError(f"{key}: {_big(int(v))} is too large (at most 2^63 - 1)")
        x = int(v)
    elif k == "bool":
        if not isinstance(v, bool):
            raise ScenarioError(f"{key}: expected true or false, got {_fmt(v)}")
        return v
    elif k == "choice":
        if v not in spec.choices:
            raise ScenarioError(f"{key}: must be one of {', '.join(map(repr, spec.choices))}, "
                                f"got {_fmt(v)}")
        return v
    elif k == "str":
        if not isinstance(v, str):
            raise ScenarioError(f"{key}: expected a string, got {_fmt(v)}")
        return v
    elif k == "list":
        if not isinstance(v, list) or not v:
            raise ScenarioError(f"{key}: expected a non-empty list")
        return v
    elif k == "vector":
        if not (isinstance(v, list) and len(v) == n):
            raise ScenarioError(f"{key}: expected a list of {n} numbers")
        return [number(key, x, spec) for x in v]
    elif k == "matrix":
        return matrix(key, v, n)
    elif k == "matrix1":
        if m_in > 1:
            return weight_r(key, v, m_in)
        m = matrix(key, v, size=1)
        if m[0][0] <= 0:
            raise ScenarioError(f"{key}: must be > 0")
        return m[0][0]
    elif k == "matrix_or_dare":
        if v == "dare":
            return v
        if isinstance(v, str):
            raise ScenarioError(f"{key}: must be 'dare' or a matrix, got {_fmt(v)}")
        return matrix(key, v, n)
    elif k == "rmatrix":
        return real_matrix(key, v)
    elif k == "bound":
        return input_bound(key, v, m_in, 1.0 if spec.default > 0 else -1.0)
    else:  # pragma: no cover - schema bug
        raise AssertionError(k)
    if spec.check is not None and not (isinstance(x, float) and math.isinf(x)):
        msg = spec.check(x)
        if msg:
            raise ScenarioError(f"{key}: {msg}, got {_fmt(v)}")
    return x
