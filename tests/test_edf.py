"""EDF links (``network.scheduler = "edf"``): hand-worked cases, a naive frame-by-frame
reference, the equality with FIFO under equal relative deadlines, and the wiring.

Frames of the hand cases: AWGN, Shannon rate, snr = 3, n = 100 channel uses:
200 bits per frame, exactly; at W = 800 Hz a frame lasts T_f = 0.125 s (exact
in binary), frame k being [k/8, (k+1)/8). Deadlines differ by calling
``set_deadline`` before each put (docs/model.md section 3.4).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import simpy
from support import without_wall

from cosim import scenario
from cosim.engine.cell import Cell
from cosim.errors import ScenarioError
from cosim.log.reader import LogReader
from cosim.network.edf import DeadlineQueue
from cosim.network.link import EdfFrameLink, FrameLink, make_link
from cosim.network.packet import Packet
from cosim.network.server import EdfServerLink, ServerLink
from cosim.network.service import BIT_TOL, FrameService
from cosim.spec import loop_specs

ROOT = Path(__file__).resolve().parents[1]
INF = math.inf

# -- helpers ---------------------------------------------------------------------------------------


def shannon_awgn() -> FrameService:
    """200 bits per frame of 100 channel uses (2 bit per use at snr = 3), exactly."""
    return FrameService(3.0, 100, fading="awgn", rate_model="shannon")


def drive(link, puts, changes=()):
    """Put ``puts`` = [(t, bits, D)] (set_deadline(D) just before each put, at t) and apply
    bandwidth ``changes`` = [(t, W)]; run; return [(seq, t_depart, dropped)] in event order."""
    env = link.env
    rows: list[tuple[int, float, bool]] = []

    def on_depart(p, t, dropped):
        assert env.now == t and p.t_depart == t and p.dropped == dropped
        rows.append((p.seq, t, dropped))

    link.on_depart = on_depart

    def feed():
        for t, bits, d in puts:
            yield env.timeout(t - env.now)
            link.set_deadline(d)
            link.put(Packet(bits))

    def bw():
        for t, w in changes:
            yield env.timeout(t - env.now)
            link.set_bandwidth(w)

    env.process(feed())
    if changes:
        env.process(bw())
    env.run()
    return rows


def frame_link(cls, svc, w, d=INF):
    return cls(simpy.Environment(), "l", frames=svc, bandwidth=w, deadline=d)


def reference_edf(puts, n, w0, frame_bits, changes=()):
    """Frame-by-frame EDF truth, in the words of docs/model.md section 3.4.

    At each frame start: the packets put up to that instant join the queue; every
    queued packet whose deadline is before the frame's end is dropped; if no packet
    is in service, the first in (deadline, seq) order is put in service. The frame
    then serves the packet in service and, with bits left, the next ones in
    (deadline, seq) order among those queued at its start (each put in service in
    turn). ``changes``: (t, W) sorted, taking effect at the next frame boundary.
    Returns [(t_depart, dropped)] by put order."""
    out: list[tuple[float, bool] | None] = [None] * len(puts)
    te, ke, tf, w = 0.0, 0, n / w0, w0
    ci, ai, k, todo = 0, 0, 0, len(puts)
    queue: list[list] = []  # [seq, bits left, deadline]
    cur = None
    while todo:
        s = te + (k - ke) * tf
        while ci < len(changes) and changes[ci][0] < s:
            if ke != k:
                te, ke = s, k
            w = changes[ci][1]
            tf = n / w
            ci += 1
        end = te + (k + 1 - ke) * tf
        while ai < len(puts) and puts[ai][0] <= s:
            t, bits, d = puts[ai]
            queue.append([ai, float(bits), t + d])
            ai += 1
        for item in [*queue, *([cur] if cur else [])]:
            if item[2] < end:
                out[item[0]] = (s, True)
                todo -= 1
                if item is cur:
                    cur = None
                else:
                    queue.remove(item)
        queue.sort(key=lambda it: (it[2], it[0]))
        if cur is None and queue:
            cur = queue.pop(0)
        budget = frame_bits(k, w)
        while cur is not None and budget > 0.0:
            if cur[1] <= budget + BIT_TOL:
                budget = max(budget - cur[1], 0.0)
                out[cur[0]] = (end, False)
                todo -= 1
                cur = queue.pop(0) if (budget > 0.0 and queue) else None
            else:
                cur[1] -= budget
                budget = 0.0
        k += 1
        assert k < 10_000_000
    return out


def by_seq(rows):
    return {s: (t, d) for s, t, d in rows}


# -- (a) hand-worked frame cases -----------------------------------------------------------------


def test_edf_order_a_later_packet_overtakes():
    # A (300 bit, no deadline) is in service from frame 0: frames 0 and 1 (100 bits of
    # frame 1 left) -> 0.25. B (deadline 1.01) and C (0.52) are queued at frame 1's start:
    # C goes first and takes frame 1's leftover whole -> 0.25. E (put at 0.2, deadline
    # 0.4) overtakes B: frame 2 serves E (50) -> 0.375, then B (100) from the leftover.
    puts = [(0.0, 300, INF), (0.01, 100, 1.0), (0.02, 100, 0.5), (0.2, 50, 0.2)]
    rows = drive(frame_link(EdfFrameLink, shannon_awgn(), 800.0), puts)
    assert rows == [(0, 0.25, False), (2, 0.25, False), (3, 0.375, False), (1, 0.375, False)]
    # FIFO, for contrast: A, B at 0.25; C, E at 0.375
    fifo = drive(frame_link(FrameLink, shannon_awgn(), 800.0), puts)
    assert fifo == [(0, 0.25, False), (1, 0.25, False), (2, 0.375, False), (3, 0.375, False)]


def test_edf_leftover_goes_to_a_packet_queued_at_the_frame_start():
    # As above with C of 60 bit: C leaves 40 bits of frame 1, which go to B (queued at
    # frame 1's start), not to E (earlier deadline, but put during frame 1). B is then in
    # service: frame 2 finishes B (60) -> 0.375 before E (50) -> 0.375.
    puts = [(0.0, 300, INF), (0.01, 100, 1.0), (0.02, 60, 0.5), (0.2, 50, 0.2)]
    link = frame_link(EdfFrameLink, shannon_awgn(), 800.0)
    rows = drive(link, puts)
    assert rows == [(0, 0.25, False), (2, 0.25, False), (1, 0.375, False), (3, 0.375, False)]
    assert link.delivered == 4 and link.queued_packets == 0 and link.queued() == []


def test_edf_head_not_yet_served_gives_way():
    # Idle link. X (300 bit, deadline 1.3) put at 0.3, in frame 2: it waits for frame 3
    # (0.375). Y (100 bit, deadline 0.55) put at 0.35 and Z (50 bit, deadline 0.525) put
    # exactly at frame 3's start are queued at that start too, with earlier deadlines:
    # frame 3 serves Z, Y (-> 0.5) and 50 bits of X; X ends in frame 5 -> 0.75.
    puts = [(0.3, 300, 1.0), (0.35, 100, 0.2), (0.375, 50, 0.15)]
    rows = drive(frame_link(EdfFrameLink, shannon_awgn(), 800.0), puts)
    assert rows == [(2, 0.5, False), (1, 0.5, False), (0, 0.75, False)]
    # once frame 3 has started serving X, Y (put at 0.38, deadline 0.68 < 1.3) waits: X
    # ends in frame 4 (-> 0.625) and Y takes its leftover
    puts = [(0.3, 300, 1.0), (0.38, 100, 0.3)]
    rows = drive(frame_link(EdfFrameLink, shannon_awgn(), 800.0), puts)
    assert rows == [(0, 0.625, False), (1, 0.625, False)]


def test_edf_drops_by_hand():
    # Q (100 bit, deadline 1) then P (500 bit, deadline 0.3) at t = 0: P goes first (frame
    # 0 has not started serving Q when P is put at its start). R (100 bit, deadline 0.21,
    # put at 0.01) is dropped at frame 1's start (0.21 < 0.25) while waiting. P needs
    # frames 0..2 but its deadline precedes frame 2's end: dropped at 0.25 with 400 bits
    # served, which leave with it. Q is served by frame 2 -> 0.375.
    puts = [(0.0, 100, 1.0), (0.0, 500, 0.3), (0.01, 100, 0.2)]
    link = frame_link(EdfFrameLink, shannon_awgn(), 800.0)
    rows = drive(link, puts)
    assert rows == [(2, 0.125, True), (1, 0.25, True), (0, 0.375, False)]
    st = link.stats()
    assert st["dropped_bits"] == 600 and st["delivered_bits"] == 100
    # FIFO, for contrast: Q first (-> 0.125), R dropped at 0.125, P dropped at 0.25
    fifo = drive(frame_link(FrameLink, shannon_awgn(), 800.0), puts)
    assert fifo == [(0, 0.125, False), (2, 0.125, True), (1, 0.25, True)]


def test_edf_queued_lists_service_order():
    link = frame_link(EdfFrameLink, shannon_awgn(), 800.0)
    env = link.env
    for d, bits in ((INF, 1000), (2.0, 10), (1.0, 20), (1.5, 30)):
        link.set_deadline(d)
        link.put(Packet(bits))
    # the head is the packet of earliest deadline (no frame has started serving yet)
    assert [p.seq for p in link.queued()] == [2, 3, 1, 0]
    assert link.queued_bits == 1060.0
    env.run(until=0.1)
    assert [p.seq for p in link.queued()] == [2, 3, 1, 0]


# -- against the naive EDF reference --------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_edf_matches_the_frame_by_frame_reference(seed):
    rng = np.random.default_rng(seed)
    n, w0 = 200, 100e3  # T_f = 2 ms
    svc = FrameService(20.0, n, 0.05, fading="rayleigh", fading_seed=seed, error_seed=seed + 9,
                       block_size=64)
    count = 400
    gaps = rng.choice([0.0, 0.0, 0.0005, 0.001, 0.002, 0.003], count)
    if seed % 2:  # on the frame grid
        times = np.cumsum(np.round(gaps / 0.002)) * (n / w0)
    else:
        times = np.cumsum(gaps)
    ds = rng.choice([INF, 0.002, 0.004, 0.006, 0.01, 0.03], count)
    puts = [(float(t), int(b), float(d))
            for t, b, d in zip(times, rng.integers(50, 2500, count), ds, strict=True)]
    changes = [(0.1, 50e3), (0.2, 300e3)] if seed >= 3 else []
    rows = drive(frame_link(EdfFrameLink, svc, w0), puts, changes)
    cache = {"a": svc.bits(0, 4096)}

    def frame_bits(k, _w):
        if k >= len(cache["a"]):
            cache["a"] = svc.bits(0, 2 * k + 1)
        return float(cache["a"][k])

    truth = reference_edf(puts, n, w0, frame_bits, changes)
    got = by_seq(rows)
    assert [got[i] for i in range(count)] == truth
    assert sum(d for _, d in truth) > 10 and sum(not d for _, d in truth) > 100
    # the order differs from FIFO's somewhere
    fifo = by_seq(drive(frame_link(FrameLink, svc, w0), puts, changes))
    assert any(fifo[i] != got[i] for i in range(count))


def test_edf_paper_rate_with_bandwidth_changes_matches_the_reference():
    n, w0 = 200, 100e3
    svc = FrameService(20.0, n, 1e-3, rate_model="paper")
    rng = np.random.default_rng(21)
    times = np.cumsum(rng.choice([0.0, 0.0007, 0.002, 0.004], 600))
    ds = rng.choice([INF, 0.003, 0.008, 0.02], 600)
    puts = [(float(t), int(b), float(d))
            for t, b, d in zip(times, rng.integers(100, 3000, 600), ds, strict=True)]
    changes = [(0.2, 60e3), (0.45, 150e3), (0.7, 80e3)]
    got = by_seq(drive(frame_link(EdfFrameLink, svc, w0), puts, changes))
    truth = reference_edf(puts, n, w0, lambda k, w: svc.paper_frame_bits(w), changes)
    assert [got[i] for i in range(len(puts))] == truth


# -- (b) equal relative deadlines: EDF is FIFO, packet by packet -----------------------------------


@pytest.mark.parametrize("d, changes, d_later", [
    (0.004, [], None),
    (0.003, [(1.0, 50e3), (2.5, 300e3), (3.0, 100e3)], None),
    (0.002, [], 0.006),  # a larger deadline later: absolute deadlines still grow with arrival
    (INF, [], None),
])
def test_equal_deadlines_edf_is_fifo(d, changes, d_later):
    n, w = 200, 100e3
    rng = np.random.default_rng(11)
    times = np.cumsum(rng.exponential(1.0 / 1300.0, 5000))  # overloaded: drops
    half = times[len(times) // 2]
    puts = [(float(t), int(b), d_later if (d_later and t >= half) else d)
            for t, b in zip(times, rng.integers(50, 2000, len(times)), strict=True)]

    def once(cls):
        svc = FrameService(20.0, n, 1e-3, fading="rayleigh", fading_seed=4, error_seed=5)
        link = frame_link(cls, svc, w, d)
        return drive(link, puts, changes), link.stats()

    fifo, st_f = once(FrameLink)
    edf, st_e = once(EdfFrameLink)
    assert edf == fifo  # same packets, same times, same event order
    assert st_e == st_f
    if d < INF:
        assert st_f["dropped"] > 100


def test_equal_deadlines_paper_rate_with_changes():
    svc = lambda: FrameService(20.0, 200, 1e-3, rate_model="paper")  # noqa: E731
    rng = np.random.default_rng(2)
    times = np.cumsum(rng.exponential(1.0 / 600.0, 2000))
    puts = [(float(t), 1000, 0.01) for t in times]
    changes = [(0.5, 80e3), (1.2, 150e3), (2.0, 60e3)]
    fifo = drive(frame_link(FrameLink, svc(), 100e3), puts, changes)
    edf = drive(frame_link(EdfFrameLink, svc(), 100e3), puts, changes)
    assert edf == fifo and any(dr for _, _, dr in fifo)


# -- (c) the verification server -------------------------------------------------------------------


def test_edf_server_by_hand():
    # deterministic 10 kbit/s, 1000-bit packets (0.1 s each). A (no deadline) is in service
    # at 0. When it leaves (0.1) the earliest deadline waiting is E (0.18): its completion
    # would be 0.2 > 0.18, so it is dropped then; C (0.52) -> 0.2, B (1.01) -> 0.3.
    puts = [(0.0, 1000, INF), (0.01, 1000, 1.0), (0.02, 1000, 0.5), (0.03, 1000, 0.15)]
    link = EdfServerLink(simpy.Environment(), "u", kind="deterministic", rate=10_000.0)
    rows = drive(link, puts)
    assert rows == [(0, 0.1, False), (3, 0.1, True), (2, 0.2, False), (1, 0.3, False)]
    # FIFO: B -> 0.2, C -> 0.3, E dropped when it reaches the head at 0.3
    fifo = drive(ServerLink(simpy.Environment(), "u", kind="deterministic", rate=10_000.0),
                 puts)
    assert [(s, d) for s, _, d in fifo] == [(0, False), (1, False), (2, False), (3, True)]


def test_edf_server_in_service_stays_and_queued_order():
    link = EdfServerLink(simpy.Environment(), "u", kind="deterministic", rate=1000.0)
    for d in (INF, 5.0, 3.0, 4.0):
        link.set_deadline(d)
        link.put(Packet(1000))
    assert [p.seq for p in link.queued()] == [0, 2, 3, 1]  # the first is in service
    assert link.queued_bits == 4000.0
    rows = []
    link.on_depart = lambda p, t, dr: rows.append((p.seq, t, dr))
    link.env.run()
    assert rows == [(0, 1.0, False), (2, 2.0, False), (3, 3.0, False), (1, 4.0, False)]


@pytest.mark.parametrize("kind", ["exponential", "deterministic"])
def test_edf_server_equal_deadlines_is_fifo(kind):
    rng = np.random.default_rng(7)
    times = np.cumsum(rng.exponential(1.0 / 90.0, 3000))
    puts = [(float(t), int(b), 0.05) for t, b in zip(times, rng.integers(100, 1500, 3000),
                                                      strict=True)]
    kw = {"kind": kind, "mu": 100.0, "rate": 8e4, "seed": 3}
    fifo = drive(ServerLink(simpy.Environment(), "u", **kw), puts)
    edf = drive(EdfServerLink(simpy.Environment(), "u", **kw), puts)
    assert edf == fifo and any(d for _, _, d in fifo)


def test_make_link_scheduler():
    env = simpy.Environment()
    fr = {"bandwidth": 1e5, "snr": 10.0, "blocklength": 100, "fading": "awgn",
          "rate_model": "shannon"}
    assert type(make_link(env, "a", scheduler="edf", **fr)) is EdfFrameLink
    assert type(make_link(env, "b", **fr)) is FrameLink
    assert type(make_link(env, "c", service="exponential", mu=5.0, service_seed=1,
                          bandwidth=1.0, scheduler="edf")) is EdfServerLink
    assert make_link(env, "d", service="deterministic", rate=5.0, bandwidth=1.0).scheduler \
        == "fifo"
    with pytest.raises(ValueError, match="scheduler"):
        make_link(env, "e", scheduler="lifo", **fr)


def test_deadline_queue_drops_gone_packets():
    q = DeadlineQueue()
    ps = []
    for i, (dl, ka) in enumerate([(3.0, 0), (1.0, 2), (2.0, 1), (1.0, 0)]):
        p = Packet(1.0)
        p.seq, p.deadline, p._ka = i, dl, ka
        q.push(p)
        ps.append(p)
    assert [p.seq for p in q.live()] == [1, 3, 2, 0]
    assert q.pop_queued_by(1).seq == 3  # seq 1 (deadline 1, tie: lower seq) is queued by 2
    ps[1]._gone = True
    assert q.pop_queued_by(0).seq == 0
    assert q.pop().seq == 2 and q.pop() is None and not q


# -- (d) shared links: the proved equality, end to end ---------------------------------------------

FADING_TOML = """
[run]
duration = 1.5
seed = 5
[network]
sharing = "shared"
bandwidth_total = 1.5e5
[[loops]]
name = "agv"
count = 2
[[loops]]
name = "sparse"
sensing.ks = 2
"""

POISSON_TOML = """
[run]
mode = "open-loop"
duration = 20.0
seed = 3
[sensing]
ks = 1
arrivals = "poisson"
period = 0.05
[network]
sharing = "shared"
[network.uplink]
service = "exponential"
mu = 100.0
deadline = 0.08
[network.downlink]
service = "exponential"
mu = 150.0
[[loops]]
name = "m"
count = 3
"""


def _cosim(*args):
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


_no_wall = partial(without_wall, drop=("log",))


@pytest.mark.parametrize("text", [FADING_TOML, POISSON_TOML], ids=["fading", "poisson"])
def test_shared_edf_run_equals_fifo_and_replays(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(text)
    out = {}
    for sched in ("fifo", "edf"):
        r = _cosim("run", str(path), "--json", "--out", str(tmp_path / f"{sched}.mcap"),
                   "--set", f"network.scheduler='{sched}'")
        assert r.returncode == 0, r.stderr
        out[sched] = json.loads(r.stdout)
    assert _no_wall(out["edf"]) == _no_wall(out["fifo"])
    links = out["fifo"]["loops"]
    assert any(lp["links"]["uplink"]["dropped"] for lp in links.values())  # drops included
    topics = ("/net/uplink/packet", "/net/downlink/packet")
    msgs = {s: list(LogReader(str(tmp_path / f"{s}.mcap")).messages(topics))
            for s in ("fifo", "edf")}
    assert msgs["edf"] == msgs["fifo"] and msgs["fifo"]
    r = _cosim("replay", str(tmp_path / "edf.mcap"), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr


def test_shared_edf_builds_edf_links():
    data = tomllib.loads(POISSON_TOML)
    cell = Cell(loop_specs(scenario.from_dict(data, ["network.scheduler='edf'"])))
    assert [type(x) for x in cell.links] == [EdfServerLink, EdfServerLink]
    assert [type(x) for x in Cell(loop_specs(scenario.from_dict(data))).links] == [
        ServerLink, ServerLink]


# -- (e) bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize("sets, msg", [
    (["network.scheduler='edf'"], "network.sharing"),  # factory.toml: sharing = fdma
    (["network.sharing='shared'", "network.scheduler='lifo'"], "fifo"),
])
def test_bad_scheduler_exits_2_naming_the_key(sets, msg):
    args = [a for s in sets for a in ("--set", s)]
    r = _cosim("run", "scenarios/factory.toml", "--no-log", *args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cosim: error: network.scheduler:"), r.stderr
    assert msg in lines[0]


def test_edf_without_sharing_is_refused_in_the_api():
    with pytest.raises(ScenarioError, match=r"^network\.scheduler: .*network\.sharing"):
        scenario.from_dict({"network": {"scheduler": "edf"}})
    sc = scenario.from_dict({"network": {"scheduler": "edf", "sharing": "shared"}})
    assert json.loads(sc.to_json())["network"]["scheduler"] == "edf"
