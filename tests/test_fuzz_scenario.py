"""Property tests of the bad input contract: fuzzed scenario files and ``--set`` strings.

Scenario TOML trees are drawn from the schema of known keys (a plausible value
near the default, or anything TOML can hold: booleans, integers beyond a float,
NaN, infinities, strings, dates, times, arrays, inline tables) plus unknown
keys and sections; ``--set`` strings from known keys and arbitrary text. Each
is run through ``cosim.cli.main`` in process. The property: it returns 0 or
2, never raises, and on 2 prints exactly one line ``cosim: error: <key>:
<reason>`` naming a key of the input, leaving no file behind.

The ``ci`` profile (tests/conftest.py) is derandomised; ``HYPOTHESIS_PROFILE=dev``
searches 2000 examples per property. What the searches found is kept as
explicit cases in tests/test_hostile_scenario.py.
"""

from __future__ import annotations

import datetime as dt
import os
from pathlib import Path
from typing import Any

import pytest
from hostile_support import TABLE1, cli, error_key, files_under, toml_text
from hypothesis import given
from hypothesis import strategies as st

from cosim.scenario import KEYS, SCHEMA

_SECTIONS = set(SCHEMA) | {"loops", "sweep", "metadata"}
_TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=10)

_SCALARS = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, 1, -1, 2**53 + 1, 2**63, 10**400, -(10**400)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e-300, 1e300, 5e-324, 1.7976931348623157e308, -0.0]),
    _TEXT,
    st.sampled_from(["inf", "-inf", "nan", "dare", "measured", "fading", "lti", "agv", ""]),
    st.dates(min_value=dt.date(1, 1, 1)),
    st.times(),
    st.datetimes(),
)
_ANY = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.sampled_from(["a", "x", "ks", "snr"]), inner,
                                      max_size=3), max_leaves=8)


def _plausible(key: str) -> st.SearchStrategy[Any]:
    """A value near the key's default (so that validation goes deep), of its own kind."""
    spec = KEYS[key]
    if spec.kind == "choice":
        return st.sampled_from(list(spec.choices))
    if spec.kind == "bool":
        return st.booleans()
    if spec.kind in ("float", "int"):
        base = spec.default if isinstance(spec.default, (int, float)) else 1.0
        factor = st.sampled_from([1, 2, 0.5, 10, 0.1, 1e3, 1e-3, 1e6, 1e-6, 0])
        if spec.kind == "int":
            return factor.map(lambda f: int(base * f) if f >= 1 or base * f >= 1 else 1)
        return factor.map(lambda f: float(base) * f)
    if spec.default is None:
        return _SCALARS
    return st.just(spec.default)


@st.composite
def scenario_trees(draw: st.DrawFn) -> dict[str, Any]:
    """A scenario as TOML would give it: sections of known keys, and some noise."""
    keys = draw(st.lists(st.sampled_from(sorted(KEYS)), max_size=8, unique=True))
    tree: dict[str, Any] = {}
    for key in keys:
        section, name = key.rsplit(".", 1)
        value = draw(st.one_of(_plausible(key), _ANY) if draw(st.booleans()) else
                     _plausible(key))
        tree.setdefault(section, {})[name] = value
    if draw(st.integers(0, 9)) == 0:  # an unknown key in a known section, or a new section
        section = draw(st.sampled_from(sorted(SCHEMA) + ["bogus"]))
        tree.setdefault(section, {})[draw(st.sampled_from(["zz", "k"]))] = draw(_SCALARS)
    if draw(st.integers(0, 9)) == 0:  # a sweep of a key, with hostile points
        tree["sweep"] = {"parameter": draw(st.sampled_from(sorted(KEYS))),
                         "values": draw(st.lists(_SCALARS, min_size=1, max_size=3))}
    return tree


def _check(status: int, err: str, inputs: str, folder: Path, path: str = "") -> None:
    assert status in (0, 2), f"status {status}: {err!r}"
    assert "Traceback" not in err
    if status == 2:
        key = error_key(err)
        head = key.split(".")[0].split("[")[0]
        assert head in _SECTIONS or key in inputs or key == path or _quoted(key), \
            f"{key!r} names no key of the input"
        assert files_under(folder) == [], "a refused command left a file"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@given(tree=scenario_trees())
def test_fuzzed_scenario_files_follow_the_contract(tree: dict[str, Any], workdir: Path) -> None:
    path = workdir / "fuzzed.toml"
    path.write_text(toml_text(tree), encoding="utf-8")
    out = workdir / "out"
    out.mkdir(exist_ok=True)
    status, _, err = cli(["bounds", str(path)])
    _check(status, err, path.read_text(), out, str(path))


_SET_VALUES = st.one_of(
    _TEXT,
    st.sampled_from(["1e999", "-1e999", "nan", "inf", "-inf", "1979-05-27", "07:32:00",
                     "1979-05-27T07:32:00Z", "[1, 2", "{a = 1}", "[[1]]", "'x'", '"', "0x10",
                     "1_000", "+1", "true", "[]", "1" + "0" * 400, "0.0", "-0", "1e-300"]),
    _SCALARS.map(lambda x: toml_text({"v": x}).split(" = ", 1)[1].strip()),
)


@given(key=st.one_of(st.sampled_from(sorted(KEYS)), _TEXT), value=_SET_VALUES,
       sep=st.sampled_from(["=", " = ", "==", ""]))
def test_fuzzed_set_strings_follow_the_contract(key: str, value: str, sep: str,
                                                workdir: Path) -> None:
    text = f"{key}{sep}{value}"
    status, _, err = cli(["bounds", TABLE1, f"--set={text}"])
    assert status in (0, 2), f"status {status}: {err!r}"
    assert "Traceback" not in err
    if status == 2:
        got = error_key(err)
        assert got == "--set" or got.split(".")[0].split("[")[0] in _SECTIONS \
            or got in text or _quoted(got), f"{got!r} for --set {text!r}"


def _quoted(key: str) -> bool:
    """A key quoted by the error line (it had characters a dotted name has not)."""
    return len(key) >= 2 and key[0] == key[-1] and key[0] in "'\""


#: keys whose valid values multiply a run's work (steps, packets, frames): left to bounds
_WORK_KEYS = {"run.duration", "plant.dt", "sensing.ks", "control.horizon",
              "network.bandwidth_total", "network.uplink.bandwidth", "network.downlink.bandwidth"}
_HOSTILE = st.one_of(
    st.sampled_from(["0", "-1", "1e-300", "1e300", "nan", "inf", "-inf", "1" + "0" * 400,
                     "123456789012345678901234567890", "1979-05-27", "07:32:00", '"abc"',
                     "[1, 2]", "{a = 1}", "true", "5e-324", "1.7976931348623157e308"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr).map(
        lambda r: {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(r, r)))


@given(key=st.sampled_from(sorted(k for k, s in KEYS.items()
                                  if s.kind in ("float", "int") and k not in _WORK_KEYS)),
       value=_HOSTILE)
def test_fuzzed_short_runs_follow_the_contract(key: str, value: str, workdir: Path) -> None:
    """``cosim run`` of 0.1 s with one hostile key: runs, or refuses before writing."""
    out = workdir / "runs"
    out.mkdir(exist_ok=True)
    log = out / "r.mcap"
    sets = ["--set", f"{key}={value}", "--set", "run.duration=0.1"]
    cwd = os.getcwd()
    os.chdir(out)
    try:
        status, _, err = cli(["run", TABLE1, "--out", str(log), *sets])
    finally:
        os.chdir(cwd)
    if status == 0:
        log.unlink()
    _check(status, err, f"{key}={value}", out)
