"""How a sweep point of several loops is modelled, stored and split again, loop by loop.

A point whose scenario runs one loop (no ``[[loops]]``, or entries that expand to a
single loop) is stored exactly as a one-loop point always was. A point of several
loops (docs/model.md section 3.10) nests the one-loop forms by loop name, in the
scenario's order:

* model (:func:`cosim.montecarlo.model.point_model`): ``{"loops": {name: the
  one-loop model of that loop}}``;
* record (:func:`cosim.montecarlo.worker.run_replication`): ``point``, ``rep``,
  ``seed``, ``cosim_version``, ``loops`` = {name: the one-loop record of that
  loop, as :func:`~cosim.montecarlo.worker._reduce` gives it}, ``wall_seconds`` and
  ``wall_simulation_seconds`` (the whole cell);
* arrays: the one-loop arrays of every loop in one flat dict, each key prefixed
  with the loop's name and :data:`SEP` (``"agv-0/cycle_time"``); loop names hold
  letters, digits, ``-`` and ``_`` only, so the prefix is unambiguous.

:func:`loop_rows` turns the stored rows of such a point back into one-loop rows per
loop, which :mod:`cosim.montecarlo.analysis` and :mod:`cosim.report` then treat
exactly like the rows of a one-loop point.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cosim.montecarlo.codec import unpack_arrays

#: separator between a loop's name and an array's key in a multi-loop replication
SEP = "/"


def is_multi(model: dict[str, Any]) -> bool:
    """True when ``model`` is the model of a point of several loops."""
    return "loops" in model


def loop_names(model: dict[str, Any]) -> list[str]:
    """The loops of a point's model, in the scenario's order (``[""]`` for one loop)."""
    return list(model["loops"]) if is_multi(model) else [""]


def nest_arrays(name: str, arrays: dict[str, list[float]]) -> dict[str, list[float]]:
    """One loop's arrays with their keys prefixed by ``name`` and :data:`SEP`."""
    return {f"{name}{SEP}{k}": v for k, v in arrays.items()}


def split_arrays(arrays: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Inverse of :func:`nest_arrays` over every loop: {name: {key: array}}."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, v in arrays.items():
        name, _, inner = key.partition(SEP)
        out.setdefault(name, {})[inner] = v
    return out


def loop_rows(model: dict[str, Any], rows: list[tuple[dict[str, Any], bytes | None]]
              ) -> dict[str, tuple[list[dict[str, Any]], list[dict[str, np.ndarray]]]]:
    """Per loop of a multi-loop point: (its one-loop records, its unpacked arrays).

    ``rows``: (record, arrays blob) pairs (:meth:`cosim.montecarlo.store.Store.records`);
    arrays are empty lists when the rows were read without them.
    """
    names = loop_names(model)
    with_arrays = bool(rows) and rows[0][1] is not None
    split = [split_arrays(unpack_arrays(blob)) for _, blob in rows] if with_arrays else []
    return {name: ([rec["loops"][name] for rec, _ in rows],
                   [s.get(name, {}) for s in split])
            for name in names}
