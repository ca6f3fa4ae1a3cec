"""FixedFrameLink against FrameLink, its second implementation: the same events in the same order.

A tandem of two links (every delivery on the first puts a packet on the second, as a
round's command follows its sample) on coinciding frame grids, with deadlines on both,
so that departures and drops of both links fall on the same instants: the sequence of
(link, packet, time, dropped) callbacks, across both links, must be FrameLink's to the
float and to the order (docs/model.md sections 3.2, 3.4), and so must the counters.
"""

from __future__ import annotations

import math
from itertools import accumulate

import pytest
import simpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cosim.network.fixed_link import FixedFrameLink
from cosim.network.link import FrameLink
from cosim.network.packet import Packet
from cosim.network.service import FrameService

N = 200  # channel uses per frame
DEADLINES = [math.inf, 0.0, 0.0005, 0.0015, 0.002, 0.0041, 0.01]


def _tandem(cls, seed, times, sizes, d_up, d_dn, w_up, w_dn, urgent):
    env = simpy.Environment()
    log: list[tuple] = []

    def svc(k):
        return FrameService(20.0, N, 0.05, fading_seed=seed + k, error_seed=seed + k + 1)

    def dn_depart(p, t, dropped):
        assert env.now == t
        log.append(("d", p.meta, p.seq, t, dropped))

    dn = cls(env, "d", frames=svc(2), bandwidth=w_dn, deadline=d_dn, on_depart=dn_depart)

    def up_depart(p, t, dropped):
        assert env.now == t
        log.append(("u", p.seq, t, dropped))
        if not dropped:
            dn.put(Packet(300.0, p.seq))

    up = cls(env, "u", frames=svc(0), bandwidth=w_up, deadline=d_up, on_depart=up_depart)

    for t, bits in zip(times, sizes, strict=False):
        ev = simpy.Event(env)
        ev._ok, ev._value = True, None
        ev.callbacks.append(lambda _e, b=bits: up.put(Packet(float(b))))
        env.schedule(ev, simpy.events.URGENT if urgent else simpy.events.NORMAL, t)
    env.run()
    counts = [(lk.arrived, lk.delivered, lk.dropped, lk.queued_packets, lk.delivered_bits,
               lk.dropped_bits) for lk in (up, dn)]
    return log, counts


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    gaps=st.lists(st.sampled_from([0.0, 0.0, 0.001, 0.002, 0.002, 0.004, 0.013]), min_size=1,
                  max_size=80),
    sizes=st.lists(st.integers(1, 3000), min_size=80, max_size=80),
    d_up=st.sampled_from(DEADLINES),
    d_dn=st.sampled_from(DEADLINES),
    w_dn=st.sampled_from([100e3, 100e3, 50e3, 300e3]),
    on_grid=st.booleans(),
    urgent=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_tandem_events_are_framelinks(gaps, sizes, d_up, d_dn, w_dn, on_grid, urgent, seed):
    w_up = 100e3  # T_f = 2 ms
    if on_grid:  # arrivals at frame starts (i * T_f, as the link computes them)
        steps, times, k = [round(g / 0.002) for g in gaps], [], 0
        for s in steps:
            k += s
            times.append(k * (N / w_up))
    else:
        times = list(accumulate(gaps))
    args = (seed, times, sizes, d_up, d_dn, w_up, w_dn, urgent)
    assert _tandem(FixedFrameLink, *args) == _tandem(FrameLink, *args)


def test_fixed_link_refuses_changes():
    env = simpy.Environment()
    link = FixedFrameLink(env, "u", frames=FrameService(20.0, N, 0.05, fading_seed=1,
                                                        error_seed=2),
                          bandwidth=100e3, deadline=0.01)
    link.set_deadline(0.01)  # unchanged: fine
    with pytest.raises(ValueError):
        link.set_deadline(0.02)
    with pytest.raises(ValueError):
        link.set_bandwidth(50e3)
