"""A completion exactly at its deadline on the verification servers (docs/model.md section 3.4).

The rule: a packet reaching the head of the line is dropped at once if its
deadline *precedes* its completion. So a completion exactly at the deadline is
delivered (at the deadline); a deadline one ulp earlier drops the packet when
it reaches the server; one ulp later delivers it as at the tie. The times below
are worked out by hand and exact in binary floating point.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import simpy

from cosim.network.link import make_link
from cosim.network.packet import Packet
from cosim.network.server_queue import ServerQueue
from cosim.network.service import server_stream

BEFORE, AT, AFTER = -1, 0, 1


def shifted(x: float, where: int) -> float:
    """x, or the float just below (-1) or just above (+1) it."""
    return x if where == AT else math.nextafter(x, x + where)


def run_server(puts: list[tuple[float, float]], deadline: float, **link) -> list[tuple]:
    """Put (time s, bits) packets on a ServerLink; (seq, t_depart, dropped) in departure order."""
    env = simpy.Environment()
    out: list[tuple] = []

    def on_depart(p, t, dropped):
        assert t == env.now
        out.append((p.seq, t, dropped))

    ln = make_link(env, "u", bandwidth=1.0, deadline=deadline, on_depart=on_depart, **link)

    def put(t, bits):
        yield env.timeout(t)
        ln.put(Packet(bits))

    for t, bits in puts:
        env.process(put(t, bits))
    env.run()
    return out


@pytest.mark.parametrize("scheduler", ["fifo", "edf"])
@pytest.mark.parametrize("where", [BEFORE, AT, AFTER])
def test_deterministic_alone_completes_at_its_deadline(where, scheduler):
    # 1000 bit at 1000 bit/s, put at 0: completion 0 + 1000 / 1000 = 1.0 s exactly
    out = run_server([(0.0, 1000.0)], shifted(1.0, where), service="deterministic",
                     rate=1000.0, scheduler=scheduler)
    if where == BEFORE:
        assert out == [(0, 0.0, True)]  # dropped at once, on reaching the server
    else:
        assert out == [(0, 1.0, False)]  # delivered at (not after) the deadline


@pytest.mark.parametrize("where", [BEFORE, AT, AFTER])
def test_deterministic_queued_packet_completes_at_its_deadline(where):
    # A (500 bit) and B (500 bit) put at 0.25 s on a 1000 bit/s server: A leaves at 0.75,
    # B reaches the server then and completes at 0.25 + 1000 / 1000 = 1.25 = its deadline
    # 0.25 + 1.0 (both sums exact). A completes well before its own deadline. The
    # relative deadline is chosen so that the absolute one is 1.25 or one ulp off it.
    rel = shifted(1.25, where) - 0.25
    assert 0.25 + rel == shifted(1.25, where)
    out = run_server([(0.25, 500.0), (0.25, 500.0)], rel, service="deterministic",
                     rate=1000.0)
    assert out[0] == (0, 0.75, False)
    if where == BEFORE:
        assert out[1] == (1, 0.75, True)  # dropped when it reaches the head, at 0.75
    else:
        assert out[1] == (1, 1.25, False)


@pytest.mark.parametrize("where", [BEFORE, AT, AFTER])
def test_exponential_completes_at_its_deadline(where):
    mu, seed = 4.0, 11
    s0 = float(server_stream("exponential", mu, None, np.random.SeedSequence(seed)).value(0)) / mu
    # put at 0: completion 0 + s0 = s0; deadline 0 + D with D = s0 (or one ulp off)
    out = run_server([(0.0, 100.0)], shifted(s0, where), service="exponential", mu=mu,
                     service_seed=np.random.SeedSequence(seed))
    if where == BEFORE:
        assert out == [(0, 0.0, True)]
    else:
        assert out == [(0, s0, False)]


@pytest.mark.parametrize("where", [BEFORE, AT, AFTER])
def test_vector_server_queue_same_tie_rule(where):
    # the numpy counterpart of the same two cases as above
    q = ServerQueue("deterministic", rate=1000.0, deadline=shifted(1.25, where) - 0.25,
                    t_end=10.0)
    t_out, dropped = q.run(np.array([0.25, 0.25]), np.array([500.0, 500.0]))
    assert t_out[0] == 0.75 and not dropped[0]
    if where == BEFORE:
        assert t_out[1] == 0.75 and dropped[1]
    else:
        assert t_out[1] == 1.25 and not dropped[1]
    mu, seed = 4.0, 11
    s0 = float(server_stream("exponential", mu, None, np.random.SeedSequence(seed)).value(0)) / mu
    q = ServerQueue("exponential", mu=mu, seed=np.random.SeedSequence(seed),
                    deadline=shifted(s0, where), t_end=10.0)
    t_out, dropped = q.run(np.array([0.0]), np.array([100.0]))
    assert (t_out[0], bool(dropped[0])) == ((0.0, True) if where == BEFORE else (s0, False))
