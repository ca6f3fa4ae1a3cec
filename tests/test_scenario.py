"""Scenario loading, defaults, validation and overrides."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim import scenario
from cosim.scenario import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "scenarios" / "paper-table1.toml"


def test_defaults_are_table_one():
    sc = scenario.from_dict({})
    assert sc.get("sensing.sigma") == 1.5
    assert sc.get("sensing.packet_bits") == 1000
    assert sc.get("control.command_bits") == 20
    assert sc.get("network.uplink.snr") == 20 and sc.get("network.downlink.snr") == 30
    assert sc.get("network.uplink.decoding_error") == 1e-3
    assert sc.get("network.downlink.decoding_error") == 2e-3
    assert sc.get("network.blocklength") == 200
    assert sc.get("plant.dt") == 0.05 and sc.get("sensing.period") == 0.05
    assert sc.get("network.uplink.theta") == 1e-3 and sc.get("network.downlink.theta") == 2e-3
    assert sc.get("plant.varsigma") == 0.125 and sc.get("control.horizon") == 10
    assert sc.get("control.P") == [[1, 0, 0], [0, 1, 0], [0, 0, 0.1]]
    assert sc.get("control.R") == 0.01 and sc.get("control.S") == "dare"


def test_table_one_file_matches_defaults():
    assert scenario.load(TABLE1).data == scenario.from_dict({}).data


def test_every_key_has_a_documented_default_and_unit_text(capsys):
    from cosim.cli import main

    assert main(["keys"]) == 0
    listing = dict(line.split(" = ", 1) for line in capsys.readouterr().out.splitlines())
    for key, spec in scenario.KEYS.items():
        assert spec.doc, key
        if not spec.optional:
            assert spec.default is not None, key
        if spec.kind == "float":  # a quantity: its unit ("1" if dimensionless), as listed
            assert spec.unit, key
            assert f"[{spec.unit}]  {spec.doc}" in listing[key], key


@pytest.mark.parametrize(
    ("raw", "key", "words"),
    [
        ({"network": {"foo": 1}}, "network.foo", "unknown key"),
        ({"netwrk": {"ks": 1}}, "netwrk", "unknown section"),
        ({"sensing": {"ks": 2.5}}, "sensing.ks", "integer"),
        ({"sensing": {"ks": True}}, "sensing.ks", "integer"),
        ({"sensing": {"ks": 0}}, "sensing.ks", ">= 1"),
        ({"sensing": {"sigma": "big"}}, "sensing.sigma", "number"),
        ({"network": {"bandwidth_total": -1.0}}, "network.bandwidth_total", "> 0"),
        ({"network": {"uplink": {"decoding_error": 1.5}}}, "network.uplink.decoding_error",
         "(0, 1)"),
        ({"network": {"uplink": {"snr": 20.0, "snr_db": 13.0}}}, "network.uplink.snr_db",
         "not both"),
        ({"sensing": {"period": 0.07}}, "sensing.period", "integer"),
        ({"sensing": {"arrivals": "poisson", "ks": 1}}, "sensing.arrivals", "open-loop"),
        ({"run": {"mode": "open-loop"}, "sensing": {"arrivals": "poisson"}},
         "sensing.arrivals", "ks = 1"),
        ({"network": {"uplink": {"service": "exponential", "mu": 5.0}}},
         "network.uplink.service", "open-loop"),
        ({"run": {"mode": "open-loop"}, "network": {"uplink": {"service": "exponential"}}},
         "network.uplink.mu", "required"),
        ({"control": {"p1": "joint", "solver": "exact"}}, "control.solver", "IPOPT solves"),
        ({"control": {"P": [1.0, 2.0]}}, "control.P", "3 diagonal"),
        ({"control": {"P": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}}, "control.P", "symmetric"),
        ({"control": {"P": [-1.0, 1.0, 1.0]}}, "control.P", "semidefinite"),
        ({"control": {"S": "lqr"}}, "control.S", "dare"),
        ({"run": {"mode": "closed"}}, "run.mode", "one of"),
        ({"sweep": {"parameter": "sensing.kss", "values": [1]}}, "sweep.parameter", "unknown"),
        ({"sweep": {"parameter": "sensing.ks", "values": [1, 2.5]}}, "sweep.values[1]",
         "integer"),
        ({"network": {"uplink": 3}}, "network.uplink", "table"),
        # the fixed allocation of open loop is refused in closed loop (it would be ignored)
        ({"network": {"uplink": {"bandwidth": 2e5}}}, "network.uplink.bandwidth", "open-loop"),
        ({"network": {"downlink": {"eps": 0.5}}}, "network.downlink.eps", "open-loop"),
    ],
)
def test_bad_input_names_the_key(raw, key, words):
    with pytest.raises(ScenarioError) as exc:
        scenario.from_dict(raw)
    msg = str(exc.value)
    assert msg.startswith(key + ":") or msg.startswith(key), msg
    assert words in msg, msg
    assert "\n" not in msg


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        scenario.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nduration = 1")
    with pytest.raises(ScenarioError, match="invalid TOML"):
        scenario.load(bad)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(ScenarioError):
        scenario.load(binary)


def test_overrides_parse_as_toml_values():
    sc = scenario.load(TABLE1, ["network.bandwidth_total=1e6", "control.p1=joint",
                                "network.uplink.deadline=inf", "plant.x0=[1, 2, 3]",
                                "network.frame_aware=true"])
    assert sc.get("network.bandwidth_total") == 1e6
    assert sc.get("control.p1") == "joint"
    assert math.isinf(sc.get("network.uplink.deadline"))
    assert sc.get("plant.x0") == [1.0, 2.0, 3.0]
    assert sc.get("network.frame_aware") is True


@pytest.mark.parametrize("text", ["nokey", "sensing.ks", "bogus.key=1", "sensing.ks=1 2"])
def test_bad_overrides(text):
    with pytest.raises(ScenarioError):
        scenario.load(TABLE1, [text])


def test_snr_db_override_replaces_the_file_snr():
    sc = scenario.load(TABLE1, ["network.uplink.snr_db=13"])
    assert sc.get("network.uplink.snr") == pytest.approx(10 ** 1.3)


def test_json_round_trip_and_digest():
    sc = scenario.load(TABLE1, ["network.uplink.deadline=inf", "network.downlink.snr_db=10"])
    text = sc.to_json()
    assert json.loads(text)["network"]["uplink"]["deadline"] == "inf"
    back = scenario.from_json(text)
    assert back.data == sc.data
    assert back.digest() == sc.digest()
    assert scenario.load(TABLE1).digest() != sc.digest()


def test_sweep_points():
    sc = scenario.from_dict({"sweep": {"parameter": "sensing.ks", "values": [1, 5, 10]}})
    assert sc.sweep_points() == [{"sensing.ks": 1}, {"sensing.ks": 5}, {"sensing.ks": 10}]
    assert scenario.from_dict({}).sweep_points() == [{}]
    point = sc.with_overrides({"sensing.ks": 5})
    assert point.get("sensing.ks") == 5


@settings(max_examples=40, deadline=None)
@given(
    ks=st.integers(1, 500),
    w0=st.floats(1e3, 1e9),
    sigma=st.floats(0, 10),
    snr_db=st.floats(-10, 40),
    ratio=st.integers(1, 8),
)
def test_valid_scenarios_round_trip(ks, w0, sigma, snr_db, ratio):
    sc = scenario.from_dict({
        "sensing": {"ks": ks, "sigma": sigma, "period": 0.01 * ratio},
        "plant": {"dt": 0.01},
        "network": {"bandwidth_total": w0, "uplink": {"snr_db": snr_db}},
    })
    assert sc.get("network.uplink.snr") == pytest.approx(10 ** (snr_db / 10))
    assert scenario.from_json(sc.to_json()).data == sc.data
