"""The lean open-loop path of the SimPy loop: its arrivals, departures and clock in few calls.

Units: time in s, data in bit.

An open-loop loop without a log (:class:`~cosim.engine.loop.Loop` with ``lean``)
does what docs/model.md sections 3.3 to 3.9 say of every loop, but nobody reads
its samples (the plant rests, every command is zero) and nothing is logged. So
its sensors put packets without a sample, a round whose uplink packets are all
resolved releases the zero command sequence at once (or is lost, if no sample
arrived: section 3.9), and a delivered command goes to the
:class:`~cosim.engine.actuator.LazyActuator`. :class:`LeanPath` is that
bookkeeping, with the loop's lists bound once: the same records, in the same
order, as the loop's general callbacks (``Loop._uplink_depart``,
``Loop._downlink_depart``), which :mod:`tests.test_lean` checks against the
per-step clock.
"""

from __future__ import annotations

from math import ceil, floor, nan
from typing import Any

import numpy as np

from cosim import events
from cosim.engine.actuator import event_at
from cosim.network.fixed_link import FixedFrameLink
from cosim.network.frame_plan import FramePlan
from cosim.network.packet import Packet
from cosim.round import BareRound, Round

PLAN_MIN_GAP = 20.0
"""Frames: the lean path plans its links' frames (:meth:`LeanPath.plan`) when the mean
Poisson gap is at least this many frames of either link (inf: never; docs/model.md
section 3.9)."""

PLAN_LOOKAHEAD = 0
"""Frames: :attr:`FrameService.lookahead` of a planned link (its searches past the plan)."""


class LeanPath:
    """The lean callbacks of ``loop`` (a lean :class:`~cosim.engine.loop.Loop`): its Poisson
    arrivals (:meth:`poisson`), its links' departures, its rounds' closing (:meth:`close`,
    the actuator's too) and its clock processes."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop
        self.act = loop._act
        self.rounds = loop.rounds
        self.ks = loop.ks
        self.dt = loop.dt
        self.beta = loop.spec.beta
        self.command_bits = loop.spec.command_bits
        self.zeros = loop._zeros
        self.uplink = loop.uplink
        self.downlink = loop.downlink
        self._delivered = self.act.delivered
        up, dn = "uplink", "downlink"
        self._up_delay = loop.delays[up].append
        self._up_depart = loop.departures[up].append
        self._up_bits = loop.departed_bits[up].append
        self._dn_delay = loop.delays[dn].append
        self._dn_depart = loop.departures[dn].append
        self._dn_bits = loop.departed_bits[dn].append
        self._c_time = loop.cycle_times.append
        self._c_lost = loop.cycle_lost.append
        self._c_drop = loop.cycle_any_drop.append
        self._c_round = loop.cycle_rounds.append
        self._c_applied = loop.cycle_applied.append
        self._forget = loop.rounds.pop
        #: one sensor on a FixedFrameLink uplink: Poisson rounds are bare (:meth:`_one_depart`)
        self._bare = self.ks == 1 and isinstance(self.uplink, FixedFrameLink)
        if self._bare:
            self.uplink_depart = self._one_depart
        #: whether a departed command packet is free for reuse (a FixedFrameLink keeps no
        #: reference to a packet gone), and the last one, which :meth:`poisson` reuses
        self._recycle = isinstance(self.downlink, FixedFrameLink)
        self._spare: Packet | None = None
        #: :meth:`plan` where the lean path plans its links' frames, else None
        self.on_batch = self.plan if self._set_up_plans() else None

    def _set_up_plans(self) -> bool:
        """Whether to plan frames: one Poisson sensor on two non-"paper" frame links, whose
        packets are at least :data:`PLAN_MIN_GAP` frames apart on average; if so, set up."""
        up, dn, spec = self.uplink, self.downlink, self.loop.spec
        if not (spec.arrivals == "poisson" and self.ks == 1 and isinstance(up, FixedFrameLink)
                and isinstance(dn, FixedFrameLink) and not up.frames.bandwidth_dependent
                and not dn.frames.bandwidth_dependent):
            return False
        tf_u, tf_d = up.frame_duration, dn.frame_duration
        if not self.loop.period >= PLAN_MIN_GAP * max(tf_u, tf_d):
            return False
        self._up_plan = FramePlan(up.frames, PLAN_LOOKAHEAD)
        self._dn_plan = FramePlan(dn.frames, PLAN_LOOKAHEAD)
        up.search_in(self._up_plan)
        dn.search_in(self._dn_plan)
        self._tf_u, self._tf_d = tf_u, tf_d
        self._w_u = ceil(1.25 * self.beta / up.frames.mean_bits()) + 2
        self._w_d = ceil(1.25 * self.command_bits / dn.frames.mean_bits()) + 1
        return True

    def plan(self, times: list[float]) -> None:
        """Plan the frames that the packets of Poisson arrivals at ``times`` [s] most likely
        use, one draw per link (docs/model.md section 3.9): on the uplink the frames from
        each arrival's first frame on, on the downlink those from the frame after each
        one's predicted uplink departure frame on (as if the uplink were idle there, in
        arrival order). Hints only: a search outside the plan draws its own frames."""
        if not times:
            return
        now, tf_u = self.loop.env._now, self._tf_u
        s = np.ceil(np.array(times) / tf_u).astype(np.int64)
        up = self._up_plan
        up.draw(s, s + self._w_u, floor(now / tf_u))
        f = up.idle_finish(s, self.beta)
        np.maximum.accumulate(np.where(f < 0, s + self._w_u, f), out=f)  # FIFO: in order
        d = np.ceil((f + 1) * (tf_u / self._tf_d)).astype(np.int64)
        self._dn_plan.draw(d, d + self._w_d, floor(now / self._tf_d))

    def poisson(self, j: int, t: float) -> None:
        """The j-th Poisson arrival, at ``t`` [s]: round j and its one uplink packet."""
        m = floor(t / self.dt + 1e-9)
        rnd = BareRound(j, t, m) if self._bare else Round(j, t, m, self.ks, self.loop)
        self.rounds[j] = rnd
        p = self._spare
        if p is None:
            p = Packet(self.beta, (rnd, 0, None))
        else:  # as Packet(beta, (rnd, 0, None)), without allocating (put sets the rest)
            self._spare = None
            p.bits = self.beta
            p.meta = (rnd, 0, None)
            p.t_depart = nan
            p.dropped = False
            p._gone = False
        self.uplink.put(p)

    def uplink_depart(self, p: Packet, t: float, dropped: bool) -> None:
        """An uplink packet left at ``t`` [s]; its round, once resolved, is released or lost."""
        rnd: Round = p.meta[0]
        if dropped:
            rnd.any_drop = True
        else:
            rnd.samples.append(None)
            self._up_delay(t - p.t_enqueue)
            self._up_depart(t)
            self._up_bits(p.bits)
        resolved = rnd.resolved + 1
        rnd.resolved = resolved
        if resolved == rnd.expected:
            rnd.t_ready = t
            if rnd.samples:  # release the zero commands (Loop.send_command)
                rnd.u_sequence = self.zeros
                # rnd.command is left None: no one reads it here, and without the cycle
                # (round -> packet -> round) a closed round is freed at once
                self.downlink.put(Packet(self.command_bits, rnd))
            else:
                self.lose(rnd)

    def _one_depart(self, p: Packet, t: float, dropped: bool) -> None:
        """:meth:`uplink_depart` of one sensor (k_s = 1) on a :class:`FixedFrameLink`: the
        packet resolves its round, and once gone (the link keeps no reference to it)
        becomes its command packet. Nothing reads the samples, ``t_ready`` or the commands
        of a lean round, so a Poisson round is a :class:`BareRound`."""
        rnd: Round | BareRound = p.meta[0]
        if dropped:
            rnd.any_drop = True
            self.lose(rnd)
            return
        self._up_delay(t - p.t_enqueue)
        self._up_depart(t)
        self._up_bits(p.bits)
        p.bits = self.command_bits  # as Packet(command_bits, rnd), without allocating: it
        p.meta = rnd  # left undropped, and put sets the rest
        p.t_depart = nan
        p._gone = False
        self.downlink.put(p)

    def downlink_depart(self, p: Packet, t: float, dropped: bool) -> None:
        """A command packet left at ``t`` [s]: its round is lost, or its command delivered."""
        rnd: Round | BareRound = p.meta
        if self._recycle:
            self._spare = p
        if dropped:
            rnd.any_drop = True
            self.lose(rnd)
            return
        self._dn_delay(t - p.t_enqueue)
        self._dn_depart(t)
        self._dn_bits(p.bits)
        rnd.t_delivered = t
        self._delivered(rnd, t)

    def lose(self, rnd: Round | BareRound) -> None:
        """Round ``rnd``'s command will never be delivered (``Loop.lose``)."""
        rnd.lost = True
        self.act.catch_up(self.loop.env._now)
        self.close(rnd)

    def close(self, rnd: Round | BareRound) -> None:
        """Record round ``rnd``'s fate and forget it (``Loop._close_round`` without a log)."""
        if rnd.done:
            return
        rnd.done = True
        lost = rnd.lost
        self._c_time(None if lost else rnd.t_delivered - rnd.t_sense)
        self._c_lost(lost)
        self._c_drop(rnd.any_drop)
        self._c_round(rnd.j)
        self._c_applied(rnd.t_applied)
        self._forget(rnd.j, None)

    def clock(self):
        """The lean clock process: synchronous sensing and the last actuator instant only."""
        loop, act, put, beta = self.loop, self.act, self.uplink.put, self.beta
        env, spec = loop.env, loop.spec
        if spec.arrivals == "periodic" and spec.phase == "synchronous":
            for m in range(0, loop.steps + 1, loop.ratio):
                yield event_at(env, act.plant_at[m], events.PLANT)
                j = m // loop.ratio
                rnd = loop._new_round(j, j * loop.period, m)
                for i in range(self.ks):  # Loop._sample without a sample
                    put(Packet(beta, (rnd, i, None)))
        yield event_at(env, act.at[loop.steps], events.ACTUATOR)

    def ticker(self):
        """The lean loop's progress reports (every 20 steps; they change nothing)."""
        loop = self.loop
        for m in range(0, loop.steps + 1, 20):
            yield event_at(loop.env, self.act.plant_at[m], events.ACTUATOR)
            loop.progress(m * loop.dt)
