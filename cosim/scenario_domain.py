"""The model's domain: derived quantities of a scenario, computed once at validation.

A value may be "> 0" and still lie outside the range where the model is
defined and computable: an SNR at which the finite-blocklength rate is zero,
an SNR in dB whose linear value overflows, a noise whose variance overflows,
a step so short that a run has 1e301 plant steps. :func:`time_grid` and
:func:`model_checks` compute the quantities the engines and the theory derive
from the keys (plant steps, rounds, packets and frames per run, bits per
frame, the effective capacity at the design exponent, the minimum bandwidths,
the discretised plant and its Riccati solution; docs/model.md sections 2-3)
and refuse a non-finite result, or work above a generous cap, with a
:class:`ScenarioError` naming the key (docs/model.md section 4.1). Units: s,
Hz, bit.

``v`` is the dict of resolved dotted values; ``ref`` maps a dotted key to its
default, against which the key most responsible for an extreme product is
chosen (:func:`_worst`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import numpy as np

from cosim.errors import ScenarioError

__all__ = ["MAX_DELAY_STEPS", "MAX_FRAME_BITS", "MAX_HORIZON", "MAX_INT", "MAX_NAKAGAMI_M",
           "MAX_NEED_RATIO", "MAX_PREDICTION_GROWTH", "MAX_SCALE", "MAX_SPAN_FRAMES",
           "MAX_WORK", "model_checks", "snr_from_db", "time_grid"]

#: most plant steps, packets, frames (each link) or commands one run may take
MAX_WORK = 1e9
#: longest deadline [frames]: t + D stays exact to a fraction of a frame
MAX_SPAN_FRAMES = 1e12
#: longest simulated solve time [plant steps] (t + delay stays on the time grid)
MAX_DELAY_STEPS = 1e15
#: largest growth rho(Ad)^N of the plant's prediction over the horizon
MAX_PREDICTION_GROWTH = 1e8
#: most commands per downlink packet N (the controller's matrices grow as N^2)
MAX_HORIZON = 1000
#: most bits one frame may serve, n log2(1 + snr) (exact in a float far below 2^53)
MAX_FRAME_BITS = 1e15
#: largest Nakagami shape m at which the gain quadrature is accurate (awgn beyond)
MAX_NAKAGAMI_M = 1e4
#: largest magnitude of the noise sigma and of the initial state [state units]
MAX_SCALE = 1e100
#: largest ratio of the two links' minimum bandwidths (the fallback splits W_0 by it)
MAX_NEED_RATIO = 1e12
#: largest integer a key takes (SQLite's INTEGER, and far inside a float)
MAX_INT = 2**63 - 1

_LINKS = ("uplink", "downlink")


def _g(x: float) -> str:
    return f"{x:.3g}"


def _worst(v: Mapping[str, Any], ref: Mapping[str, Any], powers: Mapping[str, float]) -> str:
    """The key of ``powers`` (exponents of a product q = prod v_k^p_k) that departs most from
    its default in the direction that makes q large."""
    def pull(key: str) -> float:
        x, r = abs(float(v[key])), abs(float(ref.get(key) or 1.0))
        if x == 0.0:
            return math.inf if powers[key] < 0 else -math.inf
        return powers[key] * (math.log(x) - math.log(r))

    return max(powers, key=pull)


def snr_from_db(key: str, db: float) -> float:
    """The linear SNR of ``db`` [dB]; refused when it overflows a float."""
    try:
        snr = 10.0 ** (db / 10.0)
    except OverflowError:
        snr = math.inf
    if not math.isfinite(snr):
        raise ScenarioError(f"{key}: {db:g} dB overflows a float as a linear SNR "
                            "(at most about 3082 dB)")
    return snr


def time_grid(v: Mapping[str, Any], ref: Mapping[str, Any]) -> None:
    """Plant steps duration / T_d, rounds, packets and commands of one run, capped."""
    duration, dt, period = v["run.duration"], v["plant.dt"], v["sensing.period"]
    steps = duration / dt
    if not steps <= MAX_WORK:
        key = _worst(v, ref, {"run.duration": 1.0, "plant.dt": -1.0})
        raise ScenarioError(f"{key}: {_g(duration)} s at plant.dt = {_g(dt)} s is "
                            f"{_g(steps)} plant steps, above the cap of 1e9")
    rounds = max(1.0, duration / period)
    packets = v["sensing.ks"] * rounds
    if not packets <= MAX_WORK:
        key = _worst(v, ref, {"sensing.ks": 1.0, "run.duration": 1.0, "sensing.period": -1.0})
        raise ScenarioError(f"{key}: {v['sensing.ks']} sensors over {_g(rounds)} rounds is "
                            f"{_g(packets)} packets, above the cap of 1e9")
    delay = v["control.compute_delay"]
    if isinstance(delay, float) and not delay / dt <= MAX_DELAY_STEPS:
        raise ScenarioError(f"control.compute_delay: {_g(delay)} s is {_g(delay / dt)} plant "
                            f"steps of {_g(dt)} s, above the cap of 1e15 (a later completion "
                            "time loses the time grid)")
    if v["control.horizon"] > MAX_HORIZON:
        raise ScenarioError(f"control.horizon: {v['control.horizon']} commands per packet, "
                            f"above the cap of {MAX_HORIZON}")


def model_checks(v: Mapping[str, Any], ref: Mapping[str, Any]) -> None:
    """Every derived quantity of the links, the traffic and the plant (see the module)."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a refused value is said in one line, not warned
        for link in _LINKS:
            _link(v, ref, link)
        _traffic(v, ref)
        if v["run.mode"] == "closed-loop":  # the controller's quantities
            if v["plant.model"] == "agv":
                _agv_plant(v, ref)
            _prediction(v, ref)
        _noise(v)


def _snr_key(v: Mapping[str, Any], p: str) -> str:
    return p + "snr_db" if v[p + "snr_db"] is not None else p + "snr"


def _link_model(v: Mapping[str, Any], link: str) -> Any:
    from cosim.theory import LinkModel

    p = f"network.{link}."
    return LinkModel(snr=float(v[p + "snr"]), blocklength=float(v["network.blocklength"]),
                     error_prob=float(v[p + "decoding_error"]), theta=float(v[p + "theta"]),
                     fading=v["network.fading"], nakagami_m=float(v["network.nakagami_m"]),
                     rate_model=v["network.rate_model"])


def _link(v: Mapping[str, Any], ref: Mapping[str, Any], link: str) -> None:
    """Bits per frame, frames per run, the mean rate and C(theta_i) per Hz of one link."""
    p = f"network.{link}."
    n, snr = v["network.blocklength"], v[p + "snr"]
    if v["network.fading"] == "nakagami" and v["network.nakagami_m"] > MAX_NAKAGAMI_M:
        raise ScenarioError(f"network.nakagami_m: {_g(v['network.nakagami_m'])} is above "
                            f"{MAX_NAKAGAMI_M:g}, where the gain quadrature is accurate "
                            "(the gain is then deterministic: use fading = 'awgn')")
    bits = n * math.log2(1.0 + snr)
    if not bits <= MAX_FRAME_BITS:
        raise ScenarioError(f"network.blocklength: a frame of {n} channel uses at {p}snr = "
                            f"{_g(snr)} serves up to {_g(bits)} bits, above the cap of "
                            f"1e15")
    if v[p + "bandwidth"] is not None and not math.isfinite(n / v[p + "bandwidth"]):
        raise ScenarioError(f"{p}bandwidth: at {_g(v[p + 'bandwidth'])} Hz the frame time "
                            f"n / W of {n} channel uses overflows a float")
    if v[p + "service"] == "fading" and not v["network.ideal"]:
        w_key = p + "bandwidth" if v[p + "bandwidth"] is not None else "network.bandwidth_total"
        frames = v["run.duration"] * v[w_key] / n
        if not frames <= MAX_WORK:
            key = _worst({**v, "w": v[w_key]}, {**ref, "w": ref["network.bandwidth_total"]},
                         {"w": 1.0, "run.duration": 1.0, "network.blocklength": -1.0})
            key = w_key if key == "w" else key
            raise ScenarioError(f"{key}: {_g(v[w_key])} Hz over {_g(v['run.duration'])} s is "
                                f"{_g(frames)} frames of {n} channel uses, above the cap of "
                                f"1e9")
        for key, d in ((p + "deadline", v[p + "deadline"]),
                       ("network.cycle_deadline", v["network.cycle_deadline"])):
            if d is not None and math.isfinite(d) and not d * v[w_key] / n <= MAX_SPAN_FRAMES:
                raise ScenarioError(f"{key}: {_g(d)} s is {_g(d * v[w_key] / n)} frames of {n} "
                                    f"channel uses at {_g(v[w_key])} Hz, above the cap of 1e12"
                                    + (" (inf: no deadline)" if key.endswith(".deadline")
                                       else ""))
    model = _link_model(v, link)
    try:
        c0 = model.capacity(0.0, 1.0)
        c = model.capacity(model.theta, 1.0)
    except (ArithmeticError, ValueError, RuntimeError) as exc:
        raise ScenarioError(f"{_snr_key(v, p)}: the link's capacity cannot be computed "
                            f"({type(exc).__name__}: {exc})") from None
    if not (math.isfinite(c0) and c0 > 0):
        raise ScenarioError(f"{_snr_key(v, p)}: {_zero_rate_reason(v, p, model)}")
    if not (math.isfinite(c) and c > 0):
        raise ScenarioError(f"{p}theta: the effective capacity at theta = {_g(model.theta)} "
                            f"1/bit is {_g(c)} bit/s/Hz (underflows; the mean rate is "
                            f"{_g(c0)} bit/s/Hz)")


def _zero_rate_reason(v: Mapping[str, Any], p: str, model: Any) -> str:
    what = {"fbl": "FBL", "shannon": "Shannon", "paper": "paper's"}[model.rate_model]
    why = (f"the {what} rate is zero at snr = {_g(model.snr)} (blocklength "
           f"{v['network.blocklength']}, decoding error {_g(model.error_prob)}): the link "
           "serves nothing")
    if model.rate_model == "fbl":
        from cosim.theory.capacity import _zero_rate_snr

        s0 = _zero_rate_snr(model.blocklength, model.error_prob)
        why += f" (the FBL rate is positive above snr = {_g(s0)} without fading)"
    return why


def _traffic(v: Mapping[str, Any], ref: Mapping[str, Any]) -> None:
    """Arrival rates of Theorem 2 and the minimum bandwidths they need, finite."""
    ks, beta, period = v["sensing.ks"], v["sensing.packet_bits"], v["sensing.period"]
    lam_u = up_rate = beta * ks / period
    lam_d = v["control.horizon"] * v["control.command_bits"] / period
    scale = lam_d / lam_u
    up = {"sensing.packet_bits": 1.0, "sensing.ks": 1.0, "sensing.period": -1.0}
    down = {"control.command_bits": 1.0, "control.horizon": 1.0, "sensing.period": -1.0}
    for rate, powers, link in ((lam_u, up, "uplink"), (lam_d, down, "downlink")):
        c = _link_model(v, link).capacity(v[f"network.{link}.theta"], 1.0)
        w_min = rate / c
        if not math.isfinite(w_min):
            key = _worst(v, ref, powers)
            raise ScenarioError(f"{key}: the {link} traffic of {_g(rate)} bit/s needs "
                                f"{_g(w_min)} Hz at {_g(c)} bit/s/Hz (not finite)")
    w_min = [up_rate / _link_model(v, "uplink").capacity(v["network.uplink.theta"], 1.0),
             lam_d / _link_model(v, "downlink").capacity(v["network.downlink.theta"], 1.0)]
    ratio = w_min[0] / w_min[1]
    if not 1.0 / MAX_NEED_RATIO <= ratio <= MAX_NEED_RATIO:
        sign = 1.0 if ratio > 1.0 else -1.0
        key = _worst(v, ref, {"sensing.packet_bits": sign, "sensing.ks": sign,
                              "network.uplink.theta": sign, "control.command_bits": -sign,
                              "control.horizon": -sign, "network.downlink.theta": -sign})
        raise ScenarioError(f"{key}: the uplink needs {_g(w_min[0])} Hz and the downlink "
                            f"{_g(w_min[1])} Hz at their design exponents, a ratio of "
                            f"{_g(ratio)} outside [1e-12, 1e12]: no split of a band "
                            "serves both")
    w0, n = v["network.bandwidth_total"], v["network.blocklength"]
    share = w0 * min(w_min) / (w_min[0] + w_min[1])
    if not (share > 0 and math.isfinite(n / share)):
        raise ScenarioError(f"network.bandwidth_total: {_g(w0)} Hz split by the links' needs "
                            f"leaves {_g(share)} Hz, whose frame time n / W overflows a float")
    _fallback(v, ref, w_min[0], scale)
    if not (math.isfinite(scale) and scale > 0 and math.isfinite(scale * v[
            "network.downlink.theta"])):
        key = _worst(v, ref, {**{k: -p for k, p in up.items() if k != "sensing.period"},
                              "control.command_bits": 1.0, "control.horizon": 1.0})
        raise ScenarioError(f"{key}: the downlink carries {_g(scale)} bits per uplink bit "
                            "(N gamma / (beta k_s)), outside the range of a float")


def _fallback(v: Mapping[str, Any], ref: Mapping[str, Any], w_u_min: float,
              scale: float) -> None:
    """The downlink rate of Theorem 2 at the uplink's minimum bandwidth, finite: the fallback
    allocation splits W_0 by the two links' needs there (docs/model.md section 2.10)."""
    from cosim.theory import NetworkModel

    net = NetworkModel(
        uplink=_link_model(v, "uplink"), downlink=_link_model(v, "downlink"),
        ks=int(v["sensing.ks"]), beta=float(v["sensing.packet_bits"]),
        gamma=float(v["control.command_bits"]), horizon=int(v["control.horizon"]),
        period=float(v["sensing.period"]), bandwidth_total=float(v["network.bandwidth_total"]),
        cycle_deadline=float(v["network.cycle_deadline"]), eps_max=float(v["network.eps_max"]),
        departure_model=v["network.departure_model"], frame_aware=bool(v["network.frame_aware"]))
    try:
        lam_d = net.lambda_d(w_u_min)
        w_d = net.downlink.min_bandwidth(lam_d)
    except (ArithmeticError, ValueError, RuntimeError):
        lam_d = w_d = math.nan
    if not (math.isfinite(lam_d) and math.isfinite(w_d)):
        key = _worst(v, ref, {"sensing.packet_bits": -1.0, "sensing.ks": -1.0,
                              "control.command_bits": 1.0, "control.horizon": 1.0,
                              "network.downlink.theta": 1.0})
        raise ScenarioError(f"{key}: the downlink arrival rate of Theorem 2 at the uplink's "
                            f"minimum bandwidth ({_g(w_u_min)} Hz) is {_g(lam_d)} bit/s, with "
                            f"{_g(scale)} downlink bits per uplink bit (N gamma / (beta k_s)): "
                            "no allocation, not even the fallback, serves it")


def _agv_plant(v: Mapping[str, Any], ref: Mapping[str, Any]) -> None:
    """The discretised AGV (eq. 20) and the Riccati solution of its weights, finite."""
    ratio = v["plant.dt"] / v["plant.varsigma"]
    sign = 1.0 if ratio >= 1.0 else -1.0  # which way it fails
    key = _worst(v, ref, {"plant.dt": sign, "plant.varsigma": -sign})
    p = tuple(float(x) for row in v["control.P"] for x in row)
    why = _agv_riccati(float(v["plant.varsigma"]), float(v["plant.dt"]),
                       v["plant.discretization"], p, float(v["control.R"]))
    if why:
        raise ScenarioError(f"{key}: {why} (plant.dt / plant.varsigma = {_g(ratio)})")


def _prediction(v: Mapping[str, Any], ref: Mapping[str, Any]) -> None:
    """The growth rho(Ad)^N of the plant's prediction over the horizon, at most
    :data:`MAX_PREDICTION_GROWTH` (the control stage's Hessian holds its square)."""
    from cosim.scenario_plant import discrete_pair
    from cosim.theory import agv_discrete

    n_h = v["control.horizon"]
    if v["plant.model"] == "agv":
        at, _ = agv_discrete(float(v["plant.varsigma"]), float(v["plant.dt"]),
                             v["plant.discretization"])
        ratio = v["plant.dt"] / v["plant.varsigma"]
        key = _worst(v, ref, {"plant.dt": 1.0 if ratio >= 1 else -1.0,
                              "plant.varsigma": -1.0 if ratio >= 1 else 1.0})
    else:
        at, _ = discrete_pair(v)
        key = "plant.Ad" if v["plant.Ad"] is not None else "plant.A"
    rho = float(np.max(np.abs(np.linalg.eigvals(at))))
    growth = n_h * math.log10(rho) if rho > 0 else -math.inf
    if growth > math.log10(MAX_PREDICTION_GROWTH):
        raise ScenarioError(f"{key}: the discretised plant's spectral radius {_g(rho)} grows "
                            f"its prediction over the horizon N = {n_h} by {_g(rho)}^{n_h} = "
                            f"1e{growth:.0f}, above 1e8: the control stage is numerically "
                            "singular (a shorter plant.dt or horizon)")


@lru_cache(maxsize=256)
def _agv_riccati(varsigma: float, dt: float, discretization: str, p: tuple[float, ...],
                 r: float) -> str:
    """Why the AGV of these constants has no finite plant or Riccati solution ("": it has)."""
    from cosim.theory import agv_discrete
    from cosim.theory.stability import dare_exists

    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        at, bt = agv_discrete(varsigma, dt, discretization)
        if not (np.all(np.isfinite(at)) and np.all(np.isfinite(bt))):
            return "the discretised plant is not finite"
        if float(np.max(np.abs(at))) > 1e150 or not dare_exists(
                at, bt, np.array(p).reshape(3, 3), np.array([[r]])):
            return "the Riccati equation of the discretised plant has no finite stabilising " \
                   "solution"
    return ""


def _noise(v: Mapping[str, Any]) -> None:
    """The sensing noise and the initial state within :data:`MAX_SCALE` (their squares enter
    the estimator's covariance and the cost)."""
    if v["sensing.sigma"] > MAX_SCALE:
        raise ScenarioError(f"sensing.sigma: {_g(v['sensing.sigma'])} is above {MAX_SCALE:g}, "
                            "beyond which the variance and the cost overflow a float")
    for i, x in enumerate(v["plant.x0"]):
        if abs(x) > MAX_SCALE:
            raise ScenarioError(f"plant.x0: entry {i} ({_g(x)}) is above {MAX_SCALE:g} in "
                                "magnitude, beyond which the cost overflows a float")


def shared_snc_check(loops: list[Any], n_loops: int) -> None:
    """Refuse ``network.bound = "snc"`` with ``network.sharing = "shared"`` unless it bounds.

    The shared design treats the loops' merged traffic as one batch per T_s
    (docs/model.md section 2.12), an envelope of the merged arrivals only when
    every loop senses synchronously, periodically, with the same period T_s
    [s]; all loops start at t = 0, so they then share the phase too. ``loops``:
    each loop's resolved ``Scenario`` (one per ``[[loops]]`` entry, whatever its
    ``count``); ``n_loops``: the loops they expand to.
    """
    if n_loops < 2 or not loops:
        return
    net = loops[0]["network"]
    if net["bound"] != "snc" or net["sharing"] != "shared":
        return
    for sc in loops:
        s = sc["sensing"]
        if s["phase"] != "synchronous" or s["arrivals"] != "periodic":
            raise ScenarioError("network.bound: 'snc' with network.sharing = 'shared' bounds "
                                "the merged traffic as one batch per period only when every "
                                "loop is synchronous and periodic (sensing.phase, "
                                "sensing.arrivals)")
    periods = {float(sc["sensing"]["period"]) for sc in loops}
    if len(periods) > 1:
        raise ScenarioError("network.bound: 'snc' with network.sharing = 'shared' bounds the "
                            "merged traffic as one batch per period only when every loop has "
                            "the same sensing.period (got "
                            + ", ".join(f"{p:g}" for p in sorted(periods)) + " s)")
