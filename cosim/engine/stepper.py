"""SimPy's event loop for the lean open-loop path: ``Environment.run(until=event)`` inlined.

Units: time in s.

:func:`run_until` does what ``env.run(until=event)`` does (SimPy 4), with
``Environment.step`` written into the loop instead of called once per event:
pop the earliest ``(time, priority, eid, event)`` off the environment's queue,
set ``env.now`` to its time, take the event's callbacks (leaving ``None``, so it
counts as processed) and call them in order; an event that failed and was not
defused raises a copy of its exception, as SimPy does. So it processes the
very same events in the very same order (time, then priority, then event id:
docs/model.md section 3.2), only with one Python call fewer per event; the
lean path (:mod:`cosim.engine.lean`, docs/model.md section 3.9) runs with it.
"""

from __future__ import annotations

from heapq import heappop, heappush

import simpy
from simpy.core import StopSimulation
from simpy.events import Event

STOPPED = -1
"""The priority SimPy gives an event whose callbacks a stop cut short (they run first, if
the environment is run again)."""


def run_until(env: simpy.Environment, until: Event) -> None:
    """Process ``env``'s events until ``until`` has been processed (at once if it has been).

    RuntimeError if the queue runs dry first, as ``env.run(until=until)``.
    """
    if until.callbacks is None:
        return
    until.callbacks.append(StopSimulation.callback)
    queue = env._queue
    while queue:
        env._now, _, _, ev = heappop(queue)
        callbacks, ev.callbacks = ev.callbacks, None
        try:
            for callback in callbacks:
                callback(ev)
        except StopSimulation:  # as Environment.step: the rest wait for the next run
            ev.callbacks = callbacks[callbacks.index(callback) + 1:]
            heappush(queue, (env._now, STOPPED, next(env._eid), ev))
            return
        if not ev._ok and not hasattr(ev, "_defused"):
            value = ev._value
            exc = type(value)(*value.args)
            exc.__cause__ = value
            raise exc
    raise RuntimeError(f'No scheduled events left but "until" event was not triggered: '
                       f'{until}')
