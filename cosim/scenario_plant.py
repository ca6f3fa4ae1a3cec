"""The plant part of scenario validation: dimensions, LTI matrices, input limits, the DARE.

``plant.model = "agv"`` has n = 3 states and m = 1 input; ``"lti"`` takes n and
m from ``plant.A``, ``plant.B`` (continuous, 1/s and state units per input unit
per s) or ``plant.Ad``, ``plant.Bd`` (discrete, per step). The check that the
DARE of (Ad, Bd, P, R) has a stabilising solution runs here, once, when the
scenario is resolved; the spec builder never meets an unstabilisable plant
(docs/model.md section 2.7).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cosim.errors import ScenarioError
from cosim.fmt import literal as _fmt

#: (n, m) of the paper's AGV
AGV_DIMS = (3, 1)
_LTI_KEYS = ("A", "B", "Ad", "Bd")


def finite_float(x: Any) -> float | None:
    """``x`` as a finite float, or None (not a number, a bool, NaN, infinite, or an integer
    beyond the range of a float)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    try:
        f = float(x)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def entry(key: str, x: Any) -> float:
    """A matrix entry: a finite number, or ScenarioError naming ``key`` and the entry."""
    f = finite_float(x)
    if f is None:
        raise ScenarioError(f"{key}: entries must be finite numbers, got {_fmt(x)}")
    return f


def real_matrix(key: str, v: Any) -> list[list[float]]:
    """A finite real matrix: a list of equal-length lists, or a flat list (one column)."""
    if not isinstance(v, list) or not v:
        raise ScenarioError(f"{key}: expected a non-empty list of lists (one list per row)")
    if all(not isinstance(r, list) for r in v):
        return [[entry(key, x)] for x in v]
    if not all(isinstance(r, list) and r for r in v) or len({len(r) for r in v}) != 1:
        raise ScenarioError(f"{key}: every row must be a non-empty list of the same length")
    return [[entry(key, x) for x in r] for r in v]


def plant_dims(flat: dict[str, Any]) -> tuple[int, int]:
    """(n, m) of the plant described by the dotted values ``flat`` (shapes checked)."""
    model = flat.get("plant.model", "agv")
    given = {k: flat.get(f"plant.{k}") for k in _LTI_KEYS}
    if model != "lti":  # "agv" (a bad choice is reported by the key itself)
        for k, v in given.items():
            if v is not None:
                raise ScenarioError(f"plant.{k}: only with plant.model = 'lti'")
        return AGV_DIMS
    cont = given["A"] is not None or given["B"] is not None
    disc = given["Ad"] is not None or given["Bd"] is not None
    if cont and disc:
        bad = "plant.Ad" if given["Ad"] is not None else "plant.Bd"
        raise ScenarioError(f"{bad}: give A, B (continuous) or Ad, Bd (discrete), not both")
    a_key, b_key = ("plant.Ad", "plant.Bd") if disc else ("plant.A", "plant.B")
    for key in (a_key, b_key):
        if flat.get(key) is None:
            raise ScenarioError(f"{key}: required with plant.model = 'lti' "
                                "(give A and B, or Ad and Bd)")
    a = real_matrix(a_key, flat[a_key])
    n = len(a)
    if any(len(r) != n for r in a):
        raise ScenarioError(f"{a_key}: must be square (n x n), got {n} x {len(a[0])}")
    b = real_matrix(b_key, flat[b_key])
    if len(b) != n:
        raise ScenarioError(f"{b_key}: must have n = {n} rows (as {a_key}), got {len(b)}")
    return n, len(b[0])


def input_bound(key: str, v: Any, m: int, sign: float) -> list[float]:
    """``control.u_min`` (``sign`` -1) or ``u_max`` (+1): a number or m of them, as m floats.

    Entries may be infinite with the sign of the default ("-inf" / "inf" strings too).
    """
    def num(x: Any) -> float:
        if isinstance(x, str) and x.strip().lower() in ("inf", "+inf", "-inf"):
            x = -math.inf if x.strip().startswith("-") else math.inf
        if not (isinstance(x, float) and math.isinf(x)) and finite_float(x) is None:
            raise ScenarioError(f"{key}: expected a number or a list of {m}, got {_fmt(v)}")
        if math.isinf(x) and (x > 0) != (sign > 0):
            raise ScenarioError(f"{key}: cannot be {_fmt(x)}")
        return float(x)

    if isinstance(v, list):
        if len(v) != m:
            raise ScenarioError(f"{key}: expected a number or a list of m = {m} entries, "
                                f"got {len(v)}")
        return [num(x) for x in v]
    return [num(v)] * m


def weight_r(key: str, v: Any, m: int) -> Any:
    """``control.R``: a float r > 0 for one input; for m inputs an m x m positive definite
    list of lists (from a matrix, its diagonal, or a number r meaning r I)."""
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        if len(v) != m or any(len(r) != m for r in v):
            raise ScenarioError(f"{key}: expected an {m}x{m} matrix, a flat list of its "
                                f"{m} diagonal entries or a number")
        mat = [[entry(key, x) for x in r] for r in v]
    elif isinstance(v, list) and v:
        if len(v) != m:
            raise ScenarioError(f"{key}: a flat list must give the {m} diagonal entries, "
                                f"got {len(v)}")
        mat = [[entry(key, v[i]) if i == j else 0.0 for j in range(m)] for i in range(m)]
    elif isinstance(v, (int, float)) and not isinstance(v, bool):
        r = entry(key, v)
        mat = [[r if i == j else 0.0 for j in range(m)] for i in range(m)]
    else:
        raise ScenarioError(f"{key}: expected a number or an {m}x{m} matrix")
    a = np.array(mat)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12):
        raise ScenarioError(f"{key}: must be symmetric")
    if np.min(np.linalg.eigvalsh(a)) <= 0:
        raise ScenarioError(f"{key}: must be > 0 (positive definite)")
    return mat


def discrete_pair(v: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of a resolved LTI plant (``v``: dotted values)."""
    from cosim.theory.stability import lti_discrete

    if v["plant.Ad"] is not None:
        return np.array(v["plant.Ad"], dtype=float), np.array(v["plant.Bd"], dtype=float)
    return lti_discrete(np.array(v["plant.A"], dtype=float), np.array(v["plant.B"], dtype=float),
                        float(v["plant.dt"]), v["plant.discretization"])


def _as_square(x: Any, n: int) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    return np.diag(a) if a.ndim == 1 else a.reshape(n, n)


def lti_checks(v: dict[str, Any]) -> None:
    """Cross-key rules of the plant: bounds in order, P1 options, the DARE (all models)."""
    lo, hi = v["control.u_min"], v["control.u_max"]
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if a > b:
            raise ScenarioError(f"control.u_min: entry {i} ({a:g}) exceeds control.u_max "
                                f"({b:g})")
    bounded = any(math.isfinite(x) for x in lo + hi)
    if v["control.p1"] == "joint" and (v["plant.model"] != "agv" or bounded):
        raise ScenarioError("control.p1: 'joint' needs plant.model = 'agv' and no input "
                            "limits (control.u_min, control.u_max)")
    if v["plant.model"] != "lti":
        return
    from cosim.theory.stability import dare_exists

    ad, bd = discrete_pair(v)
    n, m = bd.shape
    if not (np.all(np.isfinite(ad)) and np.all(np.isfinite(bd))):
        raise ScenarioError("plant.A: the discretised plant is not finite (plant.dt too large?)")
    p = _as_square(v["control.P"], n)
    r = np.array(v["control.R"], dtype=float).reshape(m, m)
    if not dare_exists(ad, bd, p, r):
        key = "plant.Ad" if v["plant.Ad"] is not None else "plant.A"
        raise ScenarioError(f"{key}: the plant is not stabilisable: the DARE of (Ad, Bd, P, R) "
                            "has no stabilising solution")
