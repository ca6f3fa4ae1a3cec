"""Several loops: the ``[[loops]]`` entries of a scenario and their per-loop overrides.

Each entry is the top-level plant, sensing and control plus its own overrides
of those sections, run ``count`` times (copies named ``name-0`` .. ``name-(count-1)``,
at most :data:`MAX_LOOPS` loops); the network section (W_0 [Hz], D_0 [s], the
links) is common to every loop of the cell (docs/model.md sections 3.10, 4.1). An
entry is checked by resolving its loop's whole scenario with the resolver that
:mod:`cosim.scenario` passes in (this module sits below it and does not import it).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from cosim import scenario_domain as domain
from cosim.errors import ScenarioError
from cosim.fmt import abridged
from cosim.fmt import literal as _fmt
from cosim.scenario_keys import KEYS, shown
from cosim.streams import first_collision

#: sections a loop entry may override
LOOP_SECTIONS = ("plant", "sensing", "control")
#: most loops a scenario may expand to
MAX_LOOPS = 1000
_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_")


def n_loops(data: dict[str, Any]) -> int:
    """How many loops a resolved scenario's data (or its JSON form) runs."""
    entries = data.get("loops") or []
    return sum(1 if e.get("count") is None else int(e["count"]) for e in entries) or 1


def loop_names(entry: dict[str, Any]) -> list[str]:
    """The loops an entry stands for: its name, or ``name-0`` .. ``name-(count-1)``."""
    if entry["count"] is None:
        return [entry["name"]]
    return [f"{entry['name']}-{i}" for i in range(entry["count"])]


def raw_loops(v: Any) -> list[dict[str, Any]]:
    """``[[loops]]`` as given: a list of {name, count, overrides (flat, unchecked)}."""
    if not isinstance(v, list) or not v or not all(isinstance(e, dict) for e in v):
        raise ScenarioError("loops: expected an array of tables ([[loops]] entries)")
    out = []
    for i, e in enumerate(v):
        name = e.get("name")
        if "name" not in e:
            raise ScenarioError(f"loops[{i}].name: missing (every [[loops]] entry needs a name: "
                                "letters, digits, - and _)")
        if not isinstance(name, str) or not name or not set(name) <= _NAME_CHARS:
            raise ScenarioError(f"loops[{i}].name: must be a name of letters, digits, - and _, "
                                f"got {_fmt(name)}")
        body = {k: x for k, x in e.items() if k not in ("name", "count")}
        ov = {loop_key(f"loops.{name}.{k}"): x for k, x in _dotted(body).items()}
        out.append({"name": name, "count": e.get("count"), "overrides": ov})
    return out


def _dotted(node: dict, prefix: str = "") -> dict[str, Any]:
    """A nested dict as dotted keys (no schema check)."""
    out: dict[str, Any] = {}
    for k, x in node.items():
        if isinstance(x, dict):
            out.update(_dotted(x, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = x
    return out


def loop_key(key: str) -> str:
    """The dotted key a ``loops.<name>.<key>`` override sets (``count`` or a per-loop key)."""
    parts = key.split(".")
    if len(parts) < 3:
        raise ScenarioError(f"{shown(key)}: expected loops.<name>.<section>.<key> or "
                            "loops.<name>.count")
    inner = ".".join(parts[2:])
    if inner == "count":
        return inner
    if inner not in KEYS:
        raise ScenarioError(f"{shown(key)}: unknown key")
    if inner.split(".")[0] not in LOOP_SECTIONS:
        raise ScenarioError(f"{shown(key)}: a loop may override only the "
                            f"{', '.join(LOOP_SECTIONS)} "
                            "sections")
    return inner


def set_flat(flat: dict[str, Any], key: str, value: Any) -> None:
    """Set dotted ``key`` in flat values: a top-level key, or ``loops.<name>.<key>``."""
    if not key.startswith("loops."):
        flat[key] = value
        return
    inner = loop_key(key)
    name = key.split(".")[1]
    for e in flat.get("loops") or []:
        if e["name"] == name:
            if inner == "count":
                e["count"] = value
            else:
                e["overrides"][inner] = value
            return
    names = ", ".join(e["name"] for e in flat.get("loops") or []) or "none"
    raise ScenarioError(f"{shown('loops.' + name)}: no such loop (names: {abridged(names)})")


def loop_flat(top: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A loop's own values: the top-level values as given (no sweep) and its overrides."""
    return {**{k: v for k, v in top.items() if not k.startswith("sweep.")}, **overrides}


def check_loops(entries: list[dict[str, Any]], top: dict[str, Any],
                resolve: Callable[[dict[str, Any]], Any]) -> list[dict[str, Any]]:
    """Validate the entries against the top-level values; their canonical form.

    ``resolve``: :func:`cosim.scenario.resolve`, which checks one loop's flat values."""
    out, names, scs, order = [], set(), [], []
    for e in entries:
        name, count = e["name"], e["count"]
        if count is not None and (isinstance(count, bool) or not isinstance(count, int)
                                  or not 1 <= count <= MAX_LOOPS):
            raise ScenarioError(f"loops.{name}.count: must be an integer in 1..{MAX_LOOPS}, "
                                f"got {_fmt(count)}")
        try:  # the loop's whole scenario: its values checked with its own plant's shapes
            resolved = resolve(loop_flat(top, e["overrides"]))
        except ScenarioError as exc:
            key = str(exc).split(":", 1)[0]
            sep = "." if key in e["overrides"] else ": "
            raise ScenarioError(f"loops.{name}{sep}{exc}") from None
        scs.append(resolved)
        ov = {key: resolved.get(key) for key in e["overrides"]}
        entry = {"name": name, "count": count, "overrides": ov}
        for n in loop_names(entry):
            if n in names:
                raise ScenarioError(f"loops.{name}: loop name {n!r} is not unique")
            names.add(n)
            order.append((n, name))
        out.append(entry)
    if len(names) > MAX_LOOPS:
        raise ScenarioError(f"loops: {len(names)} loops, at most {MAX_LOOPS}")
    if len(names) > 1:
        keys = ["", *(n for n, _ in order[1:])]  # the first loop keeps the plain names
        clash = first_collision(keys)
        if clash is not None:
            (a, _), (b, entry) = (order[keys.index(x)] for x in clash)
            raise ScenarioError(f"loops.{entry}.name: loop {b!r} would draw the same random "
                                f"numbers as loop {a!r} (their random streams' names have the "
                                "same CRC-32): rename one")
        domain.shared_snc_check(scs, len(names))
        for e in out:
            if loop_flat(top, e["overrides"]).get("control.p1") == "joint":
                raise ScenarioError(f"loops.{e['name']}.control.p1: 'joint' changes its own "
                                    "bandwidth, which several loops share: use 'two-stage'")
    return out
