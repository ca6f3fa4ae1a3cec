"""A loop spec's links as SNC objects: the arrivals and services the bounds of
:mod:`cosim.theory.snc` take (docs/model.md section "SNC bounds").

Units: bits, seconds, Hz. The uplink's arrivals are the sensing model: k_s
packets of beta bits every T_s at once ("synchronous"), evenly spread
("staggered"), or Poisson (``sensing.arrivals = "poisson"``). The downlink
carries one command packet of N gamma bits per round, put when the round's
last uplink packet is resolved plus the wait for the solver and the compute
delay c (at most 2 c): at most ``jitter`` = (last sensor's offset) + (the
latest an uplink packet is resolved) + 2 c after the round's sensing time.
A frame uplink resolves a packet by max(D_u, T_f) after its arrival; a
verification server may drop a packet later than its deadline, so its jitter
is unbounded (the downlink bound is then 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cosim.spec import LoopSpec
from cosim.theory.snc import Service, exponential_service, frame_service
from cosim.theory.snc_arrivals import Arrivals, sensor_arrivals

LINK_NAMES = ("uplink", "downlink")


class SncUnsupported(ValueError):
    """The link has no SNC model (ideal, deterministic or shared links, measured compute)."""


@dataclass(frozen=True)
class SncLoop:
    """Both links of a loop as SNC objects, with what the cycle bound needs.

    ``deadline_u``, ``deadline_d``: enforced deadlines [s] (inf: none);
    ``compute``: the longest time [s] between a round's readiness and its
    command's put (twice the compute delay: the wait for the solver, the solve);
    ``cycle_cap_u`` [s]: the uplink budget beyond which the round is lost or
    stale: min(D_u, T_s - offset) in closed loop with c = 0 (a round is stale
    only if a newer one is ready no later, which needs its last packet's
    sojourn >= T_s - offset), D_u otherwise.
    """

    arr_u: Arrivals
    svc_u: Service
    arr_d: Arrivals
    svc_d: Service
    deadline_u: float
    deadline_d: float
    compute: float
    cycle_cap_u: float


def _service(spec: LoopSpec, name: str) -> Service:
    ln = getattr(spec, name)
    if spec.ideal or ln.ideal:
        raise SncUnsupported(f"{name}: ideal link")
    if ln.service == "fading":
        model = getattr(spec.net_model, name)
        return frame_service(model, ln.bandwidth)
    if ln.service == "exponential":
        return exponential_service(float(ln.mu))
    raise SncUnsupported(f"{name}: service {ln.service!r} has no SNC model")


def _compute_delay(spec: LoopSpec) -> float:
    """Longest time [s] from a round's readiness to its command's put.

    A solve takes the compute delay c; a round that becomes ready while the
    loop's solver is busy waits at most c for it (only the newest waiting
    round is solved), so 2 c. Cores shared by several controllers
    (``edge.cores``) make the wait unbounded unless c = 0.
    """
    if not spec.closed:
        return 0.0
    c = spec.control.compute_delay
    if c == "measured":
        raise SncUnsupported("control.compute_delay: measured compute delays have no bound")
    c = float(c)
    if c > 0 and spec.cores is not None:
        raise SncUnsupported("edge.cores: a shared edge server's queue has no SNC model")
    return 2.0 * c


def _uplink_arrivals(spec: LoopSpec) -> Arrivals:
    return sensor_arrivals(spec.arrivals, spec.phase, spec.beta, spec.ks, spec.period)


def _resolve_by(spec: LoopSpec, svc_u: Service) -> float:
    """Latest resolution of an uplink packet after its arrival [s] (inf: unbounded)."""
    d_u = spec.uplink.deadline
    if svc_u.kind != "frames":
        return math.inf
    return max(d_u, svc_u.frame_time)


def snc_link(spec: LoopSpec, name: str) -> tuple[Arrivals, Service]:
    """(Arrivals, Service) of ``spec``'s ``name`` link ("uplink" or "downlink").

    Raises :class:`SncUnsupported` for a link without an SNC model (ideal,
    deterministic, shared among loops, or a measured compute delay feeding
    the downlink).
    """
    if name not in LINK_NAMES:
        raise ValueError(f"link must be 'uplink' or 'downlink', got {name!r}")
    if spec.sharing == "shared":
        raise SncUnsupported(f"{name}: shared links (several loops' traffic) have no SNC model")
    svc = _service(spec, name)
    if name == "uplink":
        return _uplink_arrivals(spec), svc
    arr_u = _uplink_arrivals(spec)
    svc_u = _service(spec, "uplink")
    offset = (arr_u.packets - 1) * arr_u.period / arr_u.packets \
        if arr_u.kind == "staggered" else 0.0
    jitter = offset + _resolve_by(spec, svc_u) + _compute_delay(spec)
    if arr_u.kind == "poisson":
        return Arrivals("poisson", spec.command_bits, 1.0, spec.period, jitter), svc
    return Arrivals("periodic-jitter", spec.command_bits, 1.0, spec.period, jitter), svc


def snc_loop(spec: LoopSpec) -> SncLoop:
    """Both links of ``spec`` and the cycle bound's constants (:class:`SncLoop`)."""
    arr_u, svc_u = snc_link(spec, "uplink")
    arr_d, svc_d = snc_link(spec, "downlink")
    d_u, c = float(spec.uplink.deadline), _compute_delay(spec)
    cap = d_u
    if spec.closed and c == 0:
        # round j+1 is ready no earlier than (j+1) T_s + offset and round j's last packet
        # arrives at j T_s + offset: round j goes stale only after a sojourn of T_s
        cap = min(d_u, spec.period * (1 - 1e-9))
    return SncLoop(arr_u, svc_u, arr_d, svc_d, d_u, float(spec.downlink.deadline), c, cap)
