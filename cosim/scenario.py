"""Scenarios: TOML files, defaults, validation and dotted overrides.

Every key has a documented default (Table I of the paper where it gives one),
so a file lists only what it changes. ``load(path, overrides)`` returns a
:class:`Scenario` whose ``data`` is the fully resolved nested dict; it
serialises to JSON (``to_json``) with infinity written as the string "inf".
Any problem raises :class:`ScenarioError` whose message starts with the
dotted key at fault. One concept, the scenario schema and its validation
(docs/model.md section 4); reading the file and parsing TOML (bounded) is in
:mod:`cosim.scenario_text`, the key table (kinds, defaults, units) in
:mod:`cosim.scenario_keys`, the ``[[loops]]`` entries in :mod:`cosim.scenario_loops`,
the validation of one value in :mod:`cosim.scenario_values`, the plant's
dimensions, LTI matrices, input limits and DARE check in
:mod:`cosim.scenario_plant`. :meth:`Scenario.canonical`
(what is hashed and logged) leaves out the plant-model keys at their defaults,
so an AGV scenario hashes and logs as before they existed.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from cosim import scenario_domain as domain
from cosim.errors import ScenarioError
from cosim.fmt import abridged
from cosim.scenario_keys import DEFAULTS as _DEFAULTS
from cosim.scenario_keys import KEYS, SCHEMA, shown
from cosim.scenario_keys import keys as keys
from cosim.scenario_loops import LOOP_SECTIONS as LOOP_SECTIONS
from cosim.scenario_loops import MAX_LOOPS as MAX_LOOPS
from cosim.scenario_loops import check_loops as _check_loops
from cosim.scenario_loops import loop_flat as _loop_flat
from cosim.scenario_loops import loop_key as _loop_key
from cosim.scenario_loops import loop_names, n_loops
from cosim.scenario_loops import raw_loops as _raw_loops
from cosim.scenario_loops import set_flat as _set_flat
from cosim.scenario_plant import lti_checks, plant_dims
from cosim.scenario_text import check_depth, parse, parse_value, read_file
from cosim.scenario_values import plain
from cosim.scenario_values import value as _value


def _flatten(raw: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in raw.items():
        dotted = f"{prefix}{k}"
        if dotted == "loops":
            out["loops"] = _raw_loops(v)
            continue
        if isinstance(v, dict):
            if dotted not in SCHEMA:
                raise ScenarioError(f"{shown(dotted)}: unknown section")
            out.update(_flatten(v, dotted + "."))
        else:
            if dotted in SCHEMA:
                raise ScenarioError(f"{dotted}: expected a table")
            if dotted not in KEYS:
                raise ScenarioError(f"{shown(dotted)}: unknown key")
            out[dotted] = v
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``dotted.key=value`` with the value parsed as TOML (bare words as strings)."""
    if "=" not in text:
        raise ScenarioError(f"--set: expected dotted.key=value, got {abridged(text, quote=True)}")
    key, raw = (s.strip() for s in text.split("=", 1))
    if not key:
        raise ScenarioError(f"--set: expected dotted.key=value, got {abridged(text, quote=True)}")
    if key not in KEYS and not key.startswith("loops."):
        raise ScenarioError(f"{shown(key)}: unknown key (in --set {abridged(text, quote=True)})")
    return key, parse_value(raw, key)


class Scenario:
    """A resolved scenario: ``data`` is the nested dict with every key filled in."""

    def __init__(self, data: dict[str, Any], source: str = "") -> None:
        self.data = data
        self.source = source

    def __getitem__(self, section: str) -> dict[str, Any]:
        node: Any = self.data
        for part in section.split("."):
            node = node[part]
        return node

    def get(self, dotted: str) -> Any:
        """The value of a dotted key."""
        section, name = dotted.rsplit(".", 1)
        return self[section][name]

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, infinity as "inf")."""
        return json.dumps(_jsonable(self.canonical()), sort_keys=True, separators=(",", ":"))

    def canonical(self) -> dict[str, Any]:
        """``data`` without the plant-model keys at their defaults (an AGV scenario reads,
        logs and hashes as before those keys existed)."""
        out = {sec: dict(v) if isinstance(v, dict) else v for sec, v in self.data.items()}
        for dotted, default in _OMITTED_AT_DEFAULT.items():
            section, name = dotted.split(".")
            value = out[section].get(name)
            if value is None or value == default or (
                    isinstance(value, list) and all(x == default for x in value)):
                out[section].pop(name, None)
                if not out[section]:  # a section of omitted keys only (``[edge]``)
                    del out[section]
        return out

    def digest(self) -> str:
        """SHA-256 of the canonical JSON (identifies the scenario in stores)."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def with_overrides(self, overrides: Overrides) -> Scenario:
        """A new scenario with dotted overrides (a mapping or ``--set`` strings) applied and
        validated (an override of a link's snr replaces its snr_db, and the reverse)."""
        return resolve(_apply_overrides(_flatten_resolved(self.data), overrides), self.source)

    @property
    def n_loops(self) -> int:
        """How many loops the scenario runs (copies counted; 1 without ``[[loops]]``)."""
        return n_loops(self.data)

    def loop_scenarios(self) -> list[tuple[str, Scenario]]:
        """(name, scenario) of every loop, copies expanded (``agv-0``, ``agv-1``, ...).

        A scenario without ``[[loops]]`` is one loop named "" (itself)."""
        entries = self.data.get("loops")
        if not entries:
            return [("", self)]
        base = self.data["loops_base"]
        out: list[tuple[str, Scenario]] = []
        for e in entries:
            sc = resolve(_loop_flat(base, e["overrides"]), self.source)
            out += [(n, sc) for n in loop_names(e)]
        return out

    def sweep_points(self) -> list[dict[str, Any]]:
        """Override dicts of the sweep table ([{}] when there is none)."""
        sw = self.data["sweep"]
        if not sw["parameter"]:
            return [{}]
        return [{sw["parameter"]: v} for v in sw["values"]]


#: keys left out of :meth:`Scenario.canonical` when at these defaults
_OMITTED_AT_DEFAULT: dict[str, Any] = {
    "plant.model": "agv", "plant.A": None, "plant.B": None, "plant.Ad": None, "plant.Bd": None,
    "control.u_min": -math.inf, "control.u_max": math.inf, "control.solver": "exact",
    "network.sharing": "fdma", "network.scheduler": "fifo", "network.bound": "effective-capacity",
    "edge.cores": None}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def _flatten_resolved(data: dict) -> dict[str, Any]:
    """Dotted values of a resolved scenario, as given (snr_db wins over its derived snr)."""
    flat = {key: data_get(data, key) for key in KEYS if _has(data, key)}
    for link in ("uplink", "downlink"):
        if flat.get(f"network.{link}.snr_db") is not None:
            del flat[f"network.{link}.snr"]
    out = {k: v for k, v in flat.items() if v is not None}
    if data.get("loops"):  # the top-level values as given: every loop starts from them
        out = dict(data["loops_base"])
        out["loops"] = [{"name": e["name"], "count": e["count"], "overrides": dict(e["overrides"])}
                        for e in data["loops"]]
    return out


def _has(data: dict, dotted: str) -> bool:
    section, name = dotted.rsplit(".", 1)
    node: Any = data
    for part in section.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return isinstance(node, dict) and name in node


def data_get(data: dict, dotted: str) -> Any:
    """Value of a dotted key in a nested dict."""
    node = data
    for part in dotted.split("."):
        node = node[part]
    return node


def resolve(flat: dict[str, Any], source: str = "") -> Scenario:
    """Validate flat dotted values, fill defaults and check cross-key rules."""
    flat = dict(flat)
    raw_loops = flat.pop("loops", None)
    values: dict[str, Any] = {}
    dims = plant_dims(flat)
    lti = flat.get("plant.model") == "lti"
    if lti and "plant.x0" not in flat:
        raise ScenarioError(f"plant.x0: required with plant.model = 'lti' ({dims[0]} entries)")
    for key, spec in KEYS.items():
        v = flat.get(key, [1.0] * dims[0] if lti and key == "control.P" else spec.default)
        values[key] = _value(key, v, spec, dims) if v is not None else None
    _cross_checks(values, flat, dims)
    data: dict[str, Any] = {}
    for key, v in values.items():
        section, name = key.rsplit(".", 1)
        node = data
        for part in section.split("."):
            node = node.setdefault(part, {})
        node[name] = v
    if raw_loops is not None:
        data["loops"] = _check_loops(raw_loops, flat, resolve)
        data["loops_base"] = {k: v for k, v in flat.items() if v is not None}
    param = values["sweep.parameter"]
    if param is not None and param.startswith("loops."):
        _resolve_loop_points(flat, raw_loops or [], param, values["sweep.values"])
    return Scenario(data, source)


def _resolve_loop_points(flat: dict[str, Any], raw_loops: list[dict[str, Any]], param: str,
                         points: list[Any]) -> None:
    """Resolve every point of a sweep of a ``loops.<name>.<key>`` whole (as
    :func:`_resolve_point` does for a top-level key)."""
    for i, x in enumerate(points):
        point = {k: v for k, v in flat.items() if not k.startswith("sweep.")}
        point["loops"] = [{**e, "overrides": dict(e["overrides"])} for e in raw_loops]
        try:
            _set_flat(point, param, x)
            resolve(point)
        except ScenarioError as exc:
            raise ScenarioError(f"sweep.values[{i}]: {exc}") from None


def _cross_checks(v: dict[str, Any], given: dict[str, Any], dims: tuple[int, int]) -> None:
    if v["plant.discretization"] is None:
        v["plant.discretization"] = "zoh" if v["plant.model"] == "lti" else "euler"
    lti_checks(v)
    domain.time_grid(v, _DEFAULTS)
    ratio = v["sensing.period"] / v["plant.dt"]
    if not math.isfinite(ratio) or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) \
            or round(ratio) < 1:
        raise ScenarioError(f"sensing.period: T_s / T_d must be a positive integer, got "
                            f"{v['sensing.period']!r} / {v['plant.dt']!r} = {ratio!r}")
    closed = v["run.mode"] == "closed-loop"
    if v["sensing.arrivals"] == "poisson":
        if closed:
            raise ScenarioError("sensing.arrivals: 'poisson' is a verification mode and needs "
                                "run.mode = 'open-loop'")
        if v["sensing.ks"] != 1:
            raise ScenarioError("sensing.arrivals: 'poisson' requires sensing.ks = 1")
    for link in ("uplink", "downlink"):
        p = f"network.{link}."
        if given.get(p + "snr") is not None and given.get(p + "snr_db") is not None:
            raise ScenarioError(f"{p}snr_db: give snr or snr_db, not both")
        if v[p + "snr_db"] is not None:
            v[p + "snr"] = domain.snr_from_db(p + "snr_db", v[p + "snr_db"])
        for key in ("bandwidth", "eps"):
            if v[p + key] is not None and closed:
                raise ScenarioError(f"{p}{key}: a fixed allocation of run.mode = 'open-loop'; "
                                    "in closed loop the network stage sets it")
        service = v[p + "service"]
        if service != "fading" and closed:
            raise ScenarioError(f"{p}service: {service!r} is a verification mode and needs "
                                "run.mode = 'open-loop'")
        if service == "exponential" and v[p + "mu"] is None:
            raise ScenarioError(f"{p}mu: required when {p}service = 'exponential'")
        if service == "deterministic" and v[p + "rate"] is None:
            raise ScenarioError(f"{p}rate: required when {p}service = 'deterministic'")
        if v[p + "eps"] is not None and v[p + "deadline"] is not None:
            raise ScenarioError(f"{p}eps: give eps or deadline, not both")
    if v["network.scheduler"] == "edf" and v["network.sharing"] != "shared":
        raise ScenarioError("network.scheduler: 'edf' orders the queue of a shared link and "
                            "needs network.sharing = 'shared'")
    if v["control.p1"] == "joint" and given.get("control.solver") == "exact":
        raise ScenarioError("control.solver: 'exact' solves the two-stage P1's control stage; "
                            "control.p1 = 'joint' is one NLP that IPOPT solves (give "
                            "control.solver = 'ipopt' or leave it out)")
    if v["network.sharing"] == "shared" and v["control.p1"] == "joint":
        raise ScenarioError("control.p1: 'joint' changes a loop's own bandwidths and needs "
                            "network.sharing = 'fdma' (the shared links are split once)")
    if v["network.bound"] == "snc" and closed and v["control.p1"] == "joint":
        raise ScenarioError("network.bound: 'snc' designs in the network stage of "
                            "control.p1 = 'two-stage'; the joint P1 uses exp(-theta C d)")
    if v["network.bound"] == "snc" and closed and (
            v["control.compute_delay"] == "measured"
            or (v["edge.cores"] is not None and v["control.compute_delay"] > 0)):
        raise ScenarioError("network.bound: 'snc' needs a constant control.compute_delay, "
                            "0 with edge.cores (a measured delay or a shared edge server's "
                            "queue has no bound)")
    if v["run.duration"] < v["plant.dt"]:
        raise ScenarioError("run.duration: must be at least one plant step plant.dt")
    domain.model_checks(v, _DEFAULTS)
    param = v["sweep.parameter"]
    if param is not None:
        is_loop = param.startswith("loops.")
        if (param not in KEYS and not is_loop) or param.startswith("sweep."):
            raise ScenarioError(f"sweep.parameter: unknown key {param!r}")
        if v["sweep.values"] is None:
            raise ScenarioError("sweep.values: required with sweep.parameter")
        for i, x in enumerate(v["sweep.values"]):
            try:
                if is_loop:  # checked with the loops, point by point
                    _loop_key(param)
                else:
                    _value(param, x, KEYS[param], dims)
                    _resolve_point(given, param, x)
            except ScenarioError as exc:
                raise ScenarioError(f"sweep.values[{i}]: {exc}") from None
    elif v["sweep.values"] is not None:
        raise ScenarioError("sweep.parameter: required with sweep.values")


def _resolve_point(given: dict[str, Any], param: str, x: Any) -> None:
    """Resolve the sweep point ``param = x`` whole (its derived quantities too), so that a
    sweep is refused before any of its points runs."""
    point = {k: v for k, v in given.items() if not k.startswith("sweep.")}
    for link in ("uplink", "downlink"):
        p = f"network.{link}."
        if param in (p + "snr", p + "snr_db"):
            point.pop(p + "snr", None)
            point.pop(p + "snr_db", None)
    point[param] = x
    resolve(point)


Overrides = Iterable[str] | Mapping[str, Any]
"""``--set`` strings (``dotted.key=value``, TOML syntax) or a mapping of dotted keys to values."""


def load(path: str | Path, overrides: Overrides = ()) -> Scenario:
    """Read a TOML scenario and apply overrides (``--set`` strings or a mapping)."""
    raw = parse(read_file(path), path)
    return resolve(_apply_overrides(_flatten(raw), overrides), str(Path(path)))


def from_dict(raw: dict[str, Any], overrides: Overrides = ()) -> Scenario:
    """A scenario from a nested dict (as TOML would give, numpy values too: :func:`plain`),
    for tests and the API."""
    check_depth(raw)  # before anything recurses over it
    return resolve(_apply_overrides(_flatten(plain(raw)), overrides))


def override_items(overrides: Overrides) -> Iterable[tuple[str, Any]]:
    """(dotted key, value) of overrides given as a mapping or as ``--set`` strings."""
    if isinstance(overrides, Mapping):
        for key, value in overrides.items():
            if key not in KEYS and not key.startswith("loops."):
                raise ScenarioError(f"{shown(key)}: unknown key (in overrides)")
            check_depth(value, key)
            yield key, plain(value)
        return
    if isinstance(overrides, str):
        raise ScenarioError(f"overrides: expected a list of dotted.key=value strings or a "
                            f"mapping, got the string {overrides!r}")
    for text_override in overrides:
        yield parse_override(text_override)


#: a link's two ways of giving its SNR: each key -> the other
_SNR_PAIRS = {f"network.{link}.{a}": f"network.{link}.{b}" for link in ("uplink", "downlink")
              for a, b in (("snr", "snr_db"), ("snr_db", "snr"))}


def _apply_overrides(flat: dict[str, Any], overrides: Overrides) -> dict[str, Any]:
    """Apply overrides; an override of snr (snr_db) replaces the file's snr_db (snr), but
    overrides of both are refused, as both in a file are (docs/model.md section 4.1)."""
    given: set[str] = set()
    for key, value in override_items(overrides):
        if key.startswith("loops."):
            _set_flat(flat, key, value)
            continue
        other = _SNR_PAIRS.get(key)
        if other is not None:
            if other in given:
                snr, snr_db = sorted((key, other))
                raise ScenarioError(f"{snr_db}: give snr or snr_db, not both (overrides of "
                                    f"{snr} and {snr_db})")
            flat.pop(other, None)
        given.add(key)
        flat[key] = value
    return flat


def from_json(text: str) -> Scenario:
    """Inverse of :meth:`Scenario.to_json` (used by replay --verify and the store); a log's
    or store's JSON nested too deeply is refused as a file's TOML is."""
    try:
        data = json.loads(text)
    except RecursionError:
        raise ScenarioError("scenario: invalid JSON (nested too deeply)") from None
    check_depth(data)  # before anything recurses over it (an error line's literal, say)
    return resolve(_flatten_resolved(data))
