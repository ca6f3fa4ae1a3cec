"""The scenario key table: every key's kind, default, unit and meaning, and how keys are named.

:data:`SCHEMA` maps a section (``network.uplink`` is one) to its keys; :data:`KEYS`
is the same table by dotted key and :data:`DEFAULTS` each key's default (Table I of
the paper where it gives one; units as each key's ``unit`` says: s, Hz, bit, ...).
:func:`shown` writes a key as an error line names it. The schema is documented in
docs/model.md section 4.1 and listed by ``cosim keys``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from cosim.names import FADINGS, RATE_MODELS, SCHEDULERS, SERVICES
from cosim.scenario_values import MATRIX_DOC, Key
from cosim.scenario_values import ge0 as _ge0
from cosim.scenario_values import ge1 as _ge1
from cosim.scenario_values import gt0 as _gt0
from cosim.scenario_values import prob_open as _prob_open


def _link_keys(snr: float, e: float, theta: float) -> dict[str, Key]:
    return {
        "snr": Key("float", snr, "linear", "mean SNR (linear; Table I)", check=_gt0),
        "snr_db": Key("float", None, "dB", "mean SNR in dB (instead of snr, never both)",
                      optional=True),
        "decoding_error": Key("float", e, "1", "decoding error probability e per frame",
                              check=_prob_open),
        "theta": Key("float", theta, "1/bit", "QoS exponent theta of the design", check=_gt0),
        "service": Key("choice", "fading", "", "frame service, or a verification model",
                       choices=SERVICES),
        "mu": Key("float", None, "packet/s", "exponential service rate (service = exponential)",
                  check=_gt0, optional=True),
        "rate": Key("float", None, "bit/s", "constant bit rate (service = deterministic)",
                    check=_gt0, optional=True),
        "bandwidth": Key("float", None, "Hz", "fixed bandwidth in open-loop mode "
                         "(default: the network-stage allocation)", check=_gt0, optional=True),
        "eps": Key("float", None, "1", "fixed loss target in open-loop mode (sets D_max)",
                   check=_prob_open, optional=True),
        "deadline": Key("float", None, "s", "relative packet deadline overriding D_max "
                        "(inf: none)", check=_gt0, optional=True, allow_inf=True),
    }


_MATRIX_DOC = MATRIX_DOC
_LTI = "(plant.model = 'lti'; a list of rows)"

SCHEMA: dict[str, dict[str, Key]] = {
    "run": {
        "duration": Key("float", 20.0, "s", "simulated time", check=_gt0),
        "seed": Key("int", 1, "", "root seed of every random stream", check=_ge0),
        "mode": Key("choice", "closed-loop", "", "closed loop with P1, or fixed allocation",
                    choices=("closed-loop", "open-loop")),
    },
    "plant": {
        "x0": Key("vector", [100.0, 0.0, 0.0], "m, m/s, m/s^2 (lti: state units)",
                  "initial state X_ini (n entries; required for lti)"),
        "varsigma": Key("float", 0.125, "s", "engine constant (Table I)", check=_gt0),
        "dt": Key("float", 0.05, "s", "plant step T_d (Table I)", check=_gt0),
        "discretization": Key("choice", None, "", "Euler as eq. (20), or zero-order hold "
                              "(default: euler for agv, zoh for lti)", choices=("euler", "zoh"),
                              optional=True),
        "model": Key("choice", "agv", "", "the paper's AGV, or any linear plant (lti)",
                     choices=("agv", "lti")),
        "A": Key("rmatrix", None, "1/s", "continuous state matrix, n x n " + _LTI, optional=True),
        "B": Key("rmatrix", None, "state units/(input unit s)", "continuous input matrix, "
                 "n x m " + _LTI, optional=True),
        "Ad": Key("rmatrix", None, "1", "discrete state matrix per step T_d, n x n (instead "
                  "of A, B; no discretisation) " + _LTI, optional=True),
        "Bd": Key("rmatrix", None, "state units/input unit", "discrete input matrix, n x m "
                  + _LTI, optional=True),
    },
    "sensing": {
        "ks": Key("int", 10, "", "number of sensors k_s", check=_ge1),
        "sigma": Key("float", 1.5, "state units", "sensing noise standard deviation (Table I)",
                     check=_ge0),
        "period": Key("float", 0.05, "s", "sensing period T_s (Table I)", check=_gt0),
        "packet_bits": Key("float", 1000.0, "bit", "sensing packet beta (Table I)", check=_gt0),
        "phase": Key("choice", "synchronous", "", "all sensors at t_j, or spread over T_s",
                     choices=("synchronous", "staggered")),
        "arrivals": Key("choice", "periodic", "", "periodic rounds, or Poisson (verification)",
                        choices=("periodic", "poisson")),
        "estimator": Key("choice", "ml", "", "fusion: mean of samples, or Kalman",
                         choices=("ml", "kalman")),
    },
    "control": {
        "horizon": Key("int", 10, "", "commands per packet N (Table I)", check=_ge1),
        "command_bits": Key("float", 20.0, "bit", "one command gamma (Table I)", check=_gt0),
        "P": Key("matrix", [1.0, 1.0, 0.1], "", "state weight, " + _MATRIX_DOC
                 + " (lti: n x n or n entries; default identity)"),
        "R": Key("matrix1", 0.01, "", "command weight (scalar or [[r]]; m inputs: m x m, "
                 "its diagonal, or r meaning r I)"),
        "S": Key("matrix_or_dare", "dare", "", "terminal weight: 'dare' (infinite-horizon "
                 "LQR cost) or " + _MATRIX_DOC),
        "lyapunov": Key("matrix_or_dare", "dare", "", "Lyapunov matrix P_L of Theorem 3: "
                        "'dare' or " + _MATRIX_DOC),
        "p1": Key("choice", "two-stage", "", "how P1 is solved", choices=("two-stage", "joint")),
        "solver": Key("choice", "exact", "", "solver of the two-stage control stage: exact "
                      "(numpy, no IPOPT) or ipopt (the reference; the joint P1 is solved by "
                      "IPOPT, and 'exact' beside it is refused)", choices=("exact", "ipopt")),
        "stability_constraint": Key("bool", True, "", "impose Theorem 3 as a penalised slack"),
        "slack_penalty": Key("float", 1.0, "J", "weight of the stability slack", check=_ge0),
        "x_floor": Key("float", 1.0, "state units", "floor of |X_hat| in the minimum-norm gain",
                       check=_gt0),
        "actuator": Key("choice", "fresh-only", "", "command selection at the device",
                        choices=("fresh-only", "buffer")),
        "compute_delay": Key("float", 0.0, "s", "simulated solve time: a constant, or "
                             "'measured'", check=_ge0, allow_measured=True),
        "u_min": Key("bound", -math.inf, "input units (AGV: m/s^2)", "lower limit of every "
                     "command: a number or one per input (-inf: none)", allow_inf=True),
        "u_max": Key("bound", math.inf, "input units (AGV: m/s^2)", "upper limit of every "
                     "command: a number or one per input (inf: none)", allow_inf=True),
    },
    "network": {
        "bandwidth_total": Key("float", 1.5e6, "Hz", "total bandwidth W_0", check=_gt0),
        "cycle_deadline": Key("float", 0.15, "s", "cycle-time threshold D_0", check=_gt0),
        "eps_max": Key("float", 0.1, "1", "cap on the loop loss eps_c", check=_prob_open),
        "blocklength": Key("int", 200, "channel uses", "frame length n (Table I's L)",
                           check=_ge1),
        "fading": Key("choice", "rayleigh", "", "block fading of the power gain",
                      choices=FADINGS),
        "nakagami_m": Key("float", 1.0, "1", "Nakagami shape m in [1/2, 1e4] (fading = "
                          "nakagami)", check=lambda v: None if v >= 0.5 else "must be >= 0.5"),
        "rate_model": Key("choice", "fbl", "", "service rate formula",
                          choices=RATE_MODELS),
        "departure_model": Key("choice", "chang", "", "downlink arrival model of Theorem 2",
                               choices=("chang", "paper")),
        "frame_aware": Key("bool", False, "", "add frame and batch limits to the network stage"),
        "bound": Key("choice", "effective-capacity", "", "the delay and loss bound the network "
                     "stage designs with: the paper's exp(-theta C d) (effective-capacity) or "
                     "the stochastic network calculus bound (snc)",
                     choices=("effective-capacity", "snc")),
        "ideal": Key("bool", False, "", "lossless zero-delay network (control oracle)"),
        "sharing": Key("choice", "fdma", "", "several loops: own links each (FDMA), or one "
                       "uplink and one downlink for all (shared)", choices=("fdma", "shared")),
        "scheduler": Key("choice", "fifo", "", "order of a shared link's queue: arrival "
                         "(fifo), or earliest absolute deadline first, non-preemptive (edf; "
                         "needs sharing = 'shared')", choices=SCHEDULERS),
    },
    "network.uplink": _link_keys(20.0, 1e-3, 1e-3),
    "network.downlink": _link_keys(30.0, 2e-3, 2e-3),
    "edge": {
        "cores": Key("int", None, "cores", "edge-server cores shared by every loop's "
                     "controller; ready rounds queue FIFO (not set: unlimited)", check=_ge1,
                     optional=True),
    },
    "sweep": {
        "parameter": Key("str", None, "", "dotted key swept (e.g. 'sensing.ks')", optional=True),
        "values": Key("list", None, "", "values of the swept key", optional=True),
        "label": Key("str", None, "", "label of the sweep in figures", optional=True),
    },
}


def keys() -> Iterable[tuple[str, Key]]:
    """All (dotted key, spec) pairs of the schema."""
    for section, fields in SCHEMA.items():
        for name, spec in fields.items():
            yield f"{section}.{name}", spec


KEYS: dict[str, Key] = dict(keys())
#: the default of every dotted key (None: not given)
DEFAULTS = {k: spec.default for k, spec in KEYS.items()}


_KEY_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.[]")


#: the longest key [characters] that :func:`shown` writes whole
LONGEST_KEY = 80


def shown(key: str) -> str:
    """A key as an error line names it: as is if it is a plain dotted name, else quoted
    (``repr``: control characters and spaces escaped, so the line stays one line); a key
    longer than :data:`LONGEST_KEY` by its first 48 characters and ``...``."""
    if len(key) > LONGEST_KEY:
        return shown(key[:48]) + "..."
    return key if key and set(key) <= _KEY_CHARS else repr(key)
