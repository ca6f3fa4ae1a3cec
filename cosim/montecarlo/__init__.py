"""Monte Carlo validation of the analytical model (``cosim validate``).

N seeded replications of every sweep point, run in batches on a local
process pool or a Dask cluster (:mod:`~cosim.montecarlo.executors`), stored
in SQLite so that an interrupted sweep resumes (:mod:`~cosim.montecarlo.store`),
pooled and judged bound by bound with 95 % intervals
(:mod:`~cosim.montecarlo.analysis`, :mod:`~cosim.montecarlo.stats`); a point of
several loops loop by loop (:mod:`~cosim.montecarlo.loops`).
Entry point: :func:`validate`. The names below are imported on first use, so
that importing a submodule (``cosim.cli.validate`` imports ``cosim.montecarlo.store`` for
every ``cosim`` command) stays light.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_LAZY = {
    "DEFAULT_STORE": "cosim.montecarlo.store",
    "Store": "cosim.montecarlo.store",
    "replication_seed": "cosim.montecarlo.sweep",
    "validate": "cosim.montecarlo.sweep",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'cosim.montecarlo' has no attribute {name!r}")
