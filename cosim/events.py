"""Ordering of simultaneous events.

At one instant the loop's events happen in this order (docs/model.md section 3):
link deliveries and drops; the plant update; the sensors sampling; the
controller; the actuator. SimPy orders events of equal time by priority, then
by insertion; link deliveries and drops use priority 0 (URGENT), ordinary
timeouts 1, and :func:`at_phase` schedules an event with a later priority.
The loop runs its actuator a hair (1e-9 T_d) after the step instant, so that
a delivery whose float time lands just after m T_d still counts for step m.
"""

from __future__ import annotations

import simpy
from simpy.events import Event

PLANT = 2
SENSORS = 3
CONTROLLER = 4
ACTUATOR = 5


def at_phase(env: simpy.Environment, delay: float, phase: int) -> Event:
    """An event that fires ``delay`` s from now, after all lower phases of that instant."""
    ev = Event(env)
    ev._ok = True
    ev._value = None
    env.schedule(ev, phase, delay)
    return ev
