"""Signals during a CasADi solve: held until it returns, then acted on in Python.

CasADi runs Python's signal handlers inside its own calls (its interrupt
check) and swallows what they raise: an IPOPT solve then ends as
``NonIpopt_Exception_Thrown``, raises a RuntimeError, or returns outputs that
are None (the ``'NoneType' object has no attribute 'ravel'`` of an interrupted
run). :func:`holding_signals` wraps each solve of the control stage
(docs/model.md section 2) so that SIGINT/SIGTERM reach their handlers after
it, where they stop the run like any other line of Python (the runner then
finishes the log).
"""

from __future__ import annotations

import functools
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

__all__ = ["holding_signals", "raise_if_interrupted", "signals_held"]

#: the outputs of a solve; one that is None means that CasADi's Python layer swallowed an
#: exception a signal handler raised inside it (:func:`raise_if_interrupted`)
_OUTPUTS = ("x", "f", "g", "lam_x", "lam_g")


F = TypeVar("F", bound=Callable[..., Any])
#: the signals held while CasADi runs (:func:`signals_held`)
_HELD = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT/SIGTERM while CasADi runs; their handlers run when the block ends.

    CasADi runs Python's signal handlers inside its own calls and swallows what
    they raise (a solve then ends as ``NonIpopt_Exception_Thrown``, with
    outputs that may be None, or raises a RuntimeError). So while the block
    runs, a handler that only records the signal stands in; at the end the
    original handlers are put back and called with what arrived (the runner's
    :class:`~cosim.runner.Interrupted`, or KeyboardInterrupt), in Python, after
    the solve. Only in the main thread (where Python runs handlers; a no-op
    elsewhere).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []

    def record(signum: int, frame: Any) -> None:  # noqa: ARG001
        got.append(signum)

    old = {s: signal.signal(s, record) for s in _HELD}
    try:
        yield
    finally:
        for s, h in old.items():  # None: a handler installed from C, not restorable
            signal.signal(s, signal.SIG_DFL if h is None else h)
        if got:
            _deliver(got[0], old[got[0]])


def holding_signals(solve: F) -> F:
    """Decorate a solve: it runs in :func:`signals_held` (SIGINT/SIGTERM act after it)."""
    @functools.wraps(solve)
    def held(*args: Any, **kwargs: Any) -> Any:
        with signals_held():
            return solve(*args, **kwargs)

    return held  # type: ignore[return-value]


def _deliver(signum: int, handler: Any) -> None:
    """Act on ``signum`` as ``handler`` (the one in force before :func:`signals_held`) would."""
    if callable(handler):
        handler(signum, None)
    elif handler == signal.SIG_DFL:
        signal.raise_signal(signum)
    elif handler is None:  # not installed from Python
        raise KeyboardInterrupt


def raise_if_interrupted(ret: str, sol: dict[str, Any] | None) -> None:  # noqa: ARG001
    """KeyboardInterrupt if the solve that returned ``sol`` was cut by a signal all the
    same (a handler that ran inside CasADi outside :func:`signals_held`): CasADi then
    returns outputs that are None (IPOPT's status ``NonIpopt_Exception_Thrown``, which
    alone is an ordinary failure: the fallback)."""
    if sol is None or any(sol.get(k) is None for k in _OUTPUTS):
        raise KeyboardInterrupt
