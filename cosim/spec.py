"""The loop spec: one immutable description of a loop, built from a scenario in one place.

(Immutable in its fields and compared by identity; the SeedSequences it holds
are only read: the engines derive their generators from them.)

Every engine (the SimPy loop, the vector engine), the Monte Carlo worker and
the model of a sweep point read a :class:`LoopSpec`; none of them re-derives
times, counts, the allocation, deadlines or seeds from the scenario. Units:
time in s, data in bit, bandwidth in Hz (docs/model.md sections 1-3).
:func:`loop_specs` gives one spec per loop of a scenario (section 3.10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cosim.budget import design_allocation, multi_loop_allocations, network_model
from cosim.scenario import Scenario
from cosim.scenario_plant import discrete_pair
from cosim.streams import component_rng, component_seed, stream_name
from cosim.theory import Allocation, NetworkModel, agv_discrete

INF = math.inf


def resolve_deadline(explicit: float | None, d_max: float) -> float:
    """The deadline a link enforces [s, relative to enqueueing]: >= 0, or inf for none.

    ``explicit`` is the link's ``deadline`` key (None when not given), ``d_max``
    the allocation's D_i,max. The one rule for every engine: NaN (no deadline in
    the model) is inf; a value <= 0, which the fallback allocation can produce as
    D_0 - D_d, is 0: every packet misses, and is dropped at the first frame start
    at or after its enqueueing.
    """
    d = float(d_max if explicit is None else explicit)
    if math.isnan(d):
        return INF
    return d if d > 0 else 0.0


@dataclass(frozen=True, eq=False)
class LinkSpec:
    """One link (uplink or downlink) as every engine builds it.

    ``bandwidth`` [Hz] and ``deadline`` [s] are those in force from t = 0 (the
    joint P1 may change them during a run); ``service`` is "fading" (frame
    service, section 2), "exponential" (``mu`` packets/s) or "deterministic"
    (``rate`` bit/s); ``ideal``: lossless and zero-delay. ``deadline_key`` is
    the link's own ``deadline`` key (None if not given), which wins over any
    D_max the controller puts in force later (:func:`resolve_deadline`).
    """

    name: str
    service: str
    bandwidth: float
    deadline: float
    blocklength: int
    snr: float
    error_prob: float
    fading: str
    nakagami_m: float
    rate_model: str
    mu: float | None
    rate: float | None
    ideal: bool
    deadline_key: float | None
    fading_seed: np.random.SeedSequence = field(repr=False)
    error_seed: np.random.SeedSequence = field(repr=False)
    service_seed: np.random.SeedSequence = field(repr=False)


@dataclass(frozen=True, eq=False)
class ControlSpec:
    """The controller's constants: weights, P1's options, the estimator, the actuator.

    ``R`` is a float for one input (as the scenario gives it), an m x m array for
    m inputs; ``u_min``, ``u_max`` (m,) [input units] are the command limits
    (-inf, +inf: none), imposed in P1 and clipped by the actuator.
    """

    P: np.ndarray
    R: Any
    S: Any  # "dare" or a matrix
    lyapunov: Any  # "dare" or a matrix
    p1: str
    stability_constraint: bool
    slack_penalty: float
    x_floor: float
    compute_delay: Any  # seconds, or "measured"
    estimator: str
    actuator: str
    u_min: np.ndarray = field(default_factory=lambda: _frozen([-INF]))
    u_max: np.ndarray = field(default_factory=lambda: _frozen([INF]))
    #: the two-stage control stage's solver: "ipopt" or "exact" (docs/model.md section 2.10)
    solver: str = "exact"

    @property
    def bounded(self) -> bool:
        """True when some command limit is finite."""
        return bool(np.any(np.isfinite(self.u_min)) or np.any(np.isfinite(self.u_max)))


@dataclass(frozen=True, eq=False)
class LoopSpec:
    """One loop: its clock, traffic, plant, controller, allocation and links.

    Times: ``duration``, ``dt`` (T_d), ``period`` (T_s = ``ratio`` T_d), ``t_end``
    (the last plant step, ``steps`` T_d) in s. Traffic: ``ks`` sensors of
    ``beta``-bit packets, ``arrivals`` ("periodic" | "poisson"), ``phase``;
    commands: ``horizon`` N per packet of ``command_bits`` = N gamma bits. The
    plant (``plant_model`` "agv" or "lti") is X_{m+1} = ``at`` X_m + ``bt`` U_m
    from ``x0``, n states and m = ``inputs`` inputs; sensors add
    N(0, ``sigma``^2 I_n). ``alloc`` is the allocation in force before the first
    solve (``alloc_status``: "optimal", "infeasible_fallback" or "fixed").
    """

    name: str
    stream: str
    seed: int
    mode: str
    duration: float
    dt: float
    period: float
    ratio: int
    steps: int
    ks: int
    sigma: float
    beta: float
    arrivals: str
    phase: str
    horizon: int
    command_bits: float
    x0: tuple[float, ...]
    at: np.ndarray = field(repr=False)
    bt: np.ndarray = field(repr=False)
    control: ControlSpec = field(repr=False)
    net_model: NetworkModel = field(repr=False)
    alloc: Allocation = field(repr=False)
    alloc_status: str
    ideal: bool
    uplink: LinkSpec = field(repr=False)
    downlink: LinkSpec = field(repr=False)
    cycle_deadline: float
    plant_model: str = "agv"
    #: "fdma" (own links) or "shared" (the cell's one uplink and one downlink; the links
    #: above are then the shared ones' specs, the same for every loop)
    sharing: str = "fdma"
    #: order of the shared links' queues: "fifo" or "edf" (network.scheduler)
    scheduler: str = "fifo"
    #: edge-server cores shared by the cell's controllers (None: unlimited)
    cores: int | None = None

    @property
    def inputs(self) -> int:
        """m, the number of inputs (values per command)."""
        return int(self.bt.shape[1])

    @property
    def closed(self) -> bool:
        """True in closed loop (a controller solves P1 every round)."""
        return self.mode == "closed-loop"

    @property
    def t_end(self) -> float:
        """Time [s] of the last plant step: the run ends after its actuator."""
        return self.steps * self.dt

    @property
    def links(self) -> tuple[LinkSpec, LinkSpec]:
        """(uplink, downlink)."""
        return self.uplink, self.downlink

    def rng(self, component: str, index: int = 0) -> np.random.Generator:
        """The sequential random stream of ``component`` (e.g. "sensor", "arrivals")."""
        return component_rng(self.seed, stream_name(self.stream, component), index)


def _frozen(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


def _link_spec(sc: Scenario, seed: int, name: str, bandwidth: float, d_max: float,
               loop: str = "") -> LinkSpec:
    net, ln = sc["network"], sc["network"][name]
    return LinkSpec(
        name=name, service=ln["service"], bandwidth=float(bandwidth),
        deadline=resolve_deadline(ln["deadline"], d_max),
        blocklength=int(net["blocklength"]), snr=float(ln["snr"]),
        error_prob=float(ln["decoding_error"]), fading=net["fading"],
        nakagami_m=float(net["nakagami_m"]), rate_model=net["rate_model"],
        mu=ln["mu"], rate=ln["rate"], ideal=bool(net["ideal"]), deadline_key=ln["deadline"],
        fading_seed=component_seed(seed, stream_name(loop, f"{name}.fading")),
        error_seed=component_seed(seed, stream_name(loop, f"{name}.errors")),
        service_seed=component_seed(seed, stream_name(loop, f"{name}.service")),
    )


def loop_spec(sc: Scenario, seed: int | None = None, *, name: str = "", stream: str = "",
              allocation: tuple[Allocation, str] | None = None) -> LoopSpec:
    """The :class:`LoopSpec` of scenario ``sc``; ``seed`` overrides ``run.seed``.

    ``name``: the loop's name ("" for a scenario of one loop); ``stream``: the key
    of its random streams (:func:`stream_name`); ``allocation``: (allocation,
    status) decided for it among several loops (default: its own network stage).
    """
    run, plant, sensing, ctl = sc["run"], sc["plant"], sc["sensing"], sc["control"]
    seed = int(run["seed"] if seed is None else seed)
    dt = float(plant["dt"])
    period = float(sensing["period"])
    duration = float(run["duration"])
    if plant["model"] == "lti":
        at, bt = discrete_pair({f"plant.{k}": v for k, v in plant.items()})
    else:
        at, bt = agv_discrete(float(plant["varsigma"]), dt, plant["discretization"])
    m_in = bt.shape[1]
    net_model = network_model(sc)
    alloc, status = allocation or design_allocation(sc, net_model)
    horizon = int(ctl["horizon"])
    control = ControlSpec(
        P=_frozen(ctl["P"]), R=ctl["R"] if m_in == 1 else _frozen(ctl["R"]),
        S=ctl["S"] if ctl["S"] == "dare" else _frozen(ctl["S"]),
        lyapunov=ctl["lyapunov"] if ctl["lyapunov"] == "dare" else _frozen(ctl["lyapunov"]),
        p1=ctl["p1"], stability_constraint=bool(ctl["stability_constraint"]),
        slack_penalty=ctl["slack_penalty"], x_floor=ctl["x_floor"],
        compute_delay=ctl["compute_delay"], estimator=sensing["estimator"],
        actuator=ctl["actuator"], u_min=_frozen(ctl["u_min"]), u_max=_frozen(ctl["u_max"]),
        solver=ctl["solver"])
    return LoopSpec(
        name=name, stream=stream, seed=seed, mode=run["mode"], duration=duration, dt=dt,
        period=period,
        ratio=int(round(period / dt)), steps=int(math.floor(duration / dt + 1e-9)),
        ks=int(sensing["ks"]), sigma=float(sensing["sigma"]),
        beta=float(sensing["packet_bits"]), arrivals=sensing["arrivals"],
        phase=sensing["phase"], horizon=horizon,
        command_bits=horizon * float(ctl["command_bits"]),
        x0=tuple(float(v) for v in plant["x0"]), at=_frozen(at), bt=_frozen(bt),
        control=control, net_model=net_model, alloc=alloc, alloc_status=status,
        ideal=bool(sc["network"]["ideal"]),
        uplink=_link_spec(sc, seed, "uplink", alloc.W_u, alloc.D_u_max, stream),
        downlink=_link_spec(sc, seed, "downlink", alloc.W_d, alloc.D_d_max, stream),
        cycle_deadline=float(sc["network"]["cycle_deadline"]), plant_model=plant["model"],
        sharing=sc["network"]["sharing"], scheduler=sc["network"]["scheduler"],
        cores=sc["edge"]["cores"],
    )


def loop_specs(sc: Scenario, seed: int | None = None) -> tuple[LoopSpec, ...]:
    """Every loop of ``sc``, in the scenario's order (copies expanded).

    Without ``[[loops]]``, or with one entry of one copy: the one loop of today
    (same streams, summary and log topics). With several, the network stage is
    solved once for all of them (:func:`cosim.budget.multi_loop_allocations`):
    jointly under FDMA, or on the merged traffic of one shared pair of links
    (``network.sharing = "shared"``, every loop then gets that allocation and the
    first loop's link streams are the shared links'); the first loop keeps
    today's random streams and the others' derive from their names
    (:func:`stream_name`).
    """
    loops = sc.loop_scenarios()
    if len(loops) == 1:
        return (loop_spec(loops[0][1], seed),)
    allocs = multi_loop_allocations([lsc for _, lsc in loops])
    return tuple(loop_spec(lsc, seed, name=name, stream="" if i == 0 else name, allocation=a)
                 for i, ((name, lsc), a) in enumerate(zip(loops, allocs, strict=True)))

