"""JSON Schemas (draft 2020-12) of the MCAP log topics (docs/model.md section 4).

Every message is a JSON object; every field is required and carries a
``description`` that states its unit (``s``, ``bit``, ``Hz``, ``bit/s``, ``1``
for dimensionless, ...). Numbers that may be NaN, infinite or absent are typed
``["number", "null"]``: the writer stores NaN and +-infinity as ``null``.
Extra fields are allowed, so a topic can grow without breaking old readers:
in a log of several loops on shared links (``network.sharing = "shared"``),
``/net/uplink/packet`` and ``/net/downlink/packet`` stand at the top level
(not under ``/loop/<name>``) and carry an extra string field ``loop``, the
name of the packet's loop, with ``seq`` counted over the shared link.

:data:`TOPIC_SCHEMAS` maps a topic to its schema; add a topic by adding an
entry (the writer registers schemas lazily from this table).
"""

from __future__ import annotations

import json
from typing import Any

__all__ = [
    "JSON_SCHEMA_DIALECT",
    "P1_STATUSES",
    "TOPIC_SCHEMAS",
    "loop_topic",
    "split_topic",
    "schema_bytes",
    "schema_for",
    "schema_name",
]

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: Allowed values of ``/control/p1`` ``status``.
P1_STATUSES: tuple[str, ...] = (
    "optimal",
    "acceptable",
    "infeasible_fallback",
    "solver_fallback",
    "skipped",
)

# --- field builders ---------------------------------------------------------


def _num(desc: str, *, nullable: bool = False) -> dict[str, Any]:
    return {"type": ["number", "null"] if nullable else "number", "description": desc}


def _int(desc: str, *, nullable: bool = False, minimum: int | None = 0) -> dict[str, Any]:
    out: dict[str, Any] = {
        "type": ["integer", "null"] if nullable else "integer",
        "description": desc,
    }
    if minimum is not None:
        out["minimum"] = minimum
    return out


def _bool(desc: str) -> dict[str, Any]:
    return {"type": "boolean", "description": desc}


def _vec(desc: str, *, nullable: bool = False) -> dict[str, Any]:
    """An array of numbers whose entries may be null (NaN or infinity)."""
    return {
        "type": ["array", "null"] if nullable else "array",
        "items": {"type": ["number", "null"]},
        "description": desc,
    }


def _command(desc: str) -> dict[str, Any]:
    """One command: a number (one input) or a list of m numbers; null if none."""
    return {"type": ["number", "array", "null"], "items": {"type": ["number", "null"]},
            "description": desc}


def _commands(desc: str) -> dict[str, Any]:
    """A command sequence: N numbers (one input) or N lists of m numbers; null if none."""
    return {
        "type": ["array", "null"],
        "items": {"type": ["number", "array", "null"], "items": {"type": ["number", "null"]}},
        "description": desc,
    }


def _object(title: str, description: str, props: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": list(props),
    }


_T_EVENT = "simulated time of the event [s]; equals the MCAP log time / 1e9"
_STATE = "[position m, velocity m/s, acceleration m/s^2] (an LTI plant: its n states)"
_U = "m/s^2 (commanded acceleration, the plant input U; an LTI plant: its input units)"


def _packet_fields(uplink: bool) -> dict[str, dict[str, Any]]:
    props: dict[str, dict[str, Any]] = {
        "t": _num("time the packet left the queue (= t_depart) [s]"),
        "seq": _int("per-link packet sequence number, from 0 [1]"),
        "round": _int("sensing round j the packet belongs to [1]"),
    }
    if uplink:
        props["sensor"] = _int("index of the sensor that sent the sample, from 0 [1]")
    props.update(
        {
            "bits": _int("packet size [bit]"),
            "t_enqueue": _num("time the packet entered the link queue [s]"),
            "t_depart": _num("delivery time, or drop time if dropped [s]"),
            "deadline": _num(
                "absolute time by which the packet had to be delivered [s]; null if none",
                nullable=True,
            ),
            "delay": _num("t_depart - t_enqueue, delivered or dropped [s]"),
            "dropped": _bool("true if the packet was dropped (deadline could not be met) [1]"),
        }
    )
    return props


# --- topic schemas ----------------------------------------------------------

PLANT_STATE = _object(
    "cosim.PlantState",
    "True plant state X_m after the update at plant step m, and the command applied.",
    {
        "t": _num(_T_EVENT),
        "x": _vec(f"true state {_STATE}; null entries: NaN/inf"),
        "u": _command(f"command U_m applied from this step [{_U}]; m > 1 inputs: a list"),
    },
)

SENSING_SAMPLE = _object(
    "cosim.SensingSample",
    "One noisy sample Y_i = X + N_i taken by one sensor in one sensing round.",
    {
        "t": _num("sampling time [s]"),
        "sensor": _int("sensor index i, from 0 [1]"),
        "round": _int("sensing round j [1]"),
        "y": _vec(f"measured state {_STATE}"),
    },
)

UPLINK_PACKET = _object(
    "cosim.UplinkPacket",
    "A sensing packet leaving the uplink queue (delivered to the controller or dropped).",
    _packet_fields(uplink=True),
)

DOWNLINK_PACKET = _object(
    "cosim.DownlinkPacket",
    "A command packet leaving the downlink queue (delivered to the actuator or dropped).",
    _packet_fields(uplink=False),
)

#: the allocation in force, logged with every solve: field -> description [unit]
_ALLOCATION_FIELDS = {
    "W_u": "uplink bandwidth [Hz]",
    "W_d": "downlink bandwidth [Hz]",
    "eps_u": "uplink violation probability [1]",
    "eps_d": "downlink violation probability [1]",
    "eps_c": "loop loss probability 1-(1-eps_u)(1-eps_d) [1]",
    "D_u_max": "uplink delay bound [s]",
    "D_d_max": "downlink delay bound [s]",
    "C_u": "uplink effective capacity at theta_u [bit/s]",
    "C_d": "downlink effective capacity at theta_d [bit/s]",
    "lambda_u": "uplink arrival rate [bit/s]",
    "lambda_d": "downlink arrival rate [bit/s]",
}

CONTROL_P1 = _object(
    "cosim.ControlP1",
    "One solve (or skip) of problem P1 by the controller for one sensing round.",
    {
        "t": _num("time the controller solved (or skipped) the round [s]"),
        "round": _int("sensing round j [1]"),
        "xhat": _vec(f"fused state estimate {_STATE}; null if none", nullable=True),
        "n_samples": _int("number of delivered samples fused [1]"),
        "u_sequence": _commands(
            f"command sequence; entry k is for plant step m_j + k [{_U}] (m > 1 inputs: a "
            "list per entry); null if none"),
        **{k: _num(desc, nullable=True) for k, desc in _ALLOCATION_FIELDS.items()},
        "solver": {"type": "string", "enum": ["exact", "ipopt"],
                   "description": "the control stage's solver [1]"},
        "J": _num("optimal cost of P1 [1] (units of the quadratic cost)", nullable=True),
        "slack": _num("slack of the stability inequality [1] (units of F1, F2)", nullable=True),
        "status": {
            "type": "string",
            "enum": list(P1_STATUSES),
            "description": "outcome of the solve [1]",
        },
        "iterations": _int("solver iterations [1]; null if not solved", nullable=True),
        "wall_solve_ms": _num("wall-clock solve time [ms] (machine dependent)", nullable=True),
    },
)

LOOP_CYCLE = _object(
    "cosim.LoopCycle",
    "Outcome of one control cycle (sensing round), written once it is known.",
    {
        "t": _num("time the record was written [s]"),
        "round": _int("sensing round j [1]"),
        "t_sense": _num("sensing time t_j of the round [s]"),
        "t_applied": _num(
            "time of the first plant step that used one of its commands [s]; null if none",
            nullable=True,
        ),
        "cycle_time": _num("command delivery time minus t_sense [s]; null if lost", nullable=True),
        "lost": _bool("true if the command was never delivered [1]"),
    },
)

#: topic -> JSON Schema. Add entries here to log more topics.
TOPIC_SCHEMAS: dict[str, dict[str, Any]] = {
    "/plant/state": PLANT_STATE,
    "/sensing/sample": SENSING_SAMPLE,
    "/net/uplink/packet": UPLINK_PACKET,
    "/net/downlink/packet": DOWNLINK_PACKET,
    "/control/p1": CONTROL_P1,
    "/loop/cycle": LOOP_CYCLE,
}


#: a loop's topics in a log of several loops: ``/loop/<name>`` + a topic above
LOOP_PREFIX = "/loop/"


def loop_topic(name: str, topic: str) -> str:
    """Topic ``topic`` of loop ``name`` in a log of several loops (``/loop/agv-0/plant/state``)."""
    return f"{LOOP_PREFIX}{name}{topic}"


def split_topic(topic: str) -> tuple[str, str]:
    """(loop name, base topic): ``("", topic)`` for a single loop's topic."""
    if topic in TOPIC_SCHEMAS or not topic.startswith(LOOP_PREFIX):
        return "", topic
    name, _, rest = topic[len(LOOP_PREFIX):].partition("/")
    return name, "/" + rest


def schema_for(topic: str) -> dict[str, Any]:
    """The JSON Schema of ``topic`` (or of a loop's ``/loop/<name>/...`` topic);
    ``KeyError`` naming the topic if unknown."""
    try:
        return TOPIC_SCHEMAS[split_topic(topic)[1]]
    except KeyError:
        raise KeyError(f"no schema for log topic {topic!r}") from None


def schema_name(topic: str) -> str:
    """The MCAP schema name of ``topic`` (the schema's title)."""
    return str(schema_for(topic)["title"])


def schema_bytes(topic: str) -> bytes:
    """The schema of ``topic`` serialised as UTF-8 JSON (MCAP schema data)."""
    return json.dumps(schema_for(topic), separators=(",", ":")).encode()
