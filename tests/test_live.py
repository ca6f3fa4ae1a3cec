"""``cosim run --live`` (Foxglove WebSocket server) and ``--realtime`` (pacing to wall time).

The live test is a real client: the ``websockets`` package speaking the Foxglove
WebSocket protocol to a ``cosim run`` subprocess. The protocol's subprotocol name
was ``foxglove.websocket.v1``; foxglove-sdk servers (0.30) accept only its new
name ``foxglove.sdk.v1`` (the same protocol), so the client offers both. Every
wait is bounded.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import websockets

from cosim.cli import main

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # binary opcode: uint32 subscription id, uint64 timestamp [ns], payload


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cosim(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "cosim", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


async def _receive_plant_state(port: int, deadline: float,
                               proc: subprocess.Popen) -> tuple[dict, int, dict]:
    """Connect (retrying until the server is up), subscribe to /plant/state, return
    (serverInfo, the message time [ns], the decoded payload) of its first message."""
    from websockets.asyncio.client import connect

    def left() -> float:
        rest = deadline - time.monotonic()
        if rest <= 0:
            raise TimeoutError("no /plant/state message from the live server in time")
        return rest

    while True:
        try:
            ws = await asyncio.wait_for(
                connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                        open_timeout=2), timeout=left())
            break
        except (TimeoutError, OSError, websockets.exceptions.InvalidHandshake):
            assert proc.poll() is None, f"cosim run ended before a client connected: " \
                                        f"{proc.communicate(timeout=10)[1]}"
            left()
            await asyncio.sleep(0.05)
    async with ws:
        assert ws.subprotocol in SUBPROTOCOLS
        info = None
        channel = None
        while channel is None:  # serverInfo, then advertise (channels appear as topics start)
            frame = await asyncio.wait_for(ws.recv(), timeout=left())
            if isinstance(frame, bytes):
                continue
            op = json.loads(frame)
            if op["op"] == "serverInfo":
                info = op
            elif op["op"] == "advertise":
                for ch in op["channels"]:
                    if ch["topic"] == "/plant/state":
                        channel = ch
        assert info is not None
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        assert json.loads(channel["schema"])["title"] == "cosim.PlantState"
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        while True:
            frame = await asyncio.wait_for(ws.recv(), timeout=left())
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                sub_id, ns = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 7
                return info, ns, json.loads(frame[13:])


def test_live_serves_plant_state_over_the_foxglove_websocket_protocol():
    port = _free_port()
    # 5 s of wall time to connect and subscribe in (1.5 s was too short on a loaded machine:
    # the run ended, and the server closed, before the first message)
    proc = _cosim("run", TABLE1, "--live", "--port", str(port), "--realtime", "1", "--no-log",
                  "--set", "run.duration=5")
    try:
        info, ns, msg = asyncio.run(_receive_plant_state(port, time.monotonic() + 60, proc))
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert f"ws://127.0.0.1:{port}" in err
    assert info["name"] == "cosim"
    assert set(msg) >= {"t", "x", "u"}
    assert len(msg["x"]) == 3 and isinstance(msg["u"], float | int)
    assert ns == round(msg["t"] * 1e9)  # message time = simulated time, as in the MCAP log
    assert "log written" not in out


def test_live_port_in_use_is_a_usage_error_naming_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = _cosim("run", TABLE1, "--live", "--port", str(port), "--no-log",
                      "--set", "run.duration=0.1")
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert f"--port {port}" in err and err.count("\n") == 1


def test_live_without_foxglove_sdk_is_a_usage_error(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove -> ImportError
    assert main(["run", TABLE1, "--live", "--no-log", "--set", "run.duration=0.1"]) == 2
    err = capsys.readouterr().err
    assert "--live" in err and "pip install foxglove-sdk" in err and "extra" not in err


@pytest.mark.parametrize("bad", ["0", "-1", "nan", "inf"])
def test_realtime_factor_must_be_finite_and_positive(bad, capsys):
    assert main(["run", TABLE1, "--no-log", "--realtime", bad]) == 2
    assert "--realtime" in capsys.readouterr().err


def test_live_and_realtime_need_the_simpy_engine(capsys):
    assert main(["run", str(ROOT / "scenarios" / "validate-uplink-tail.toml"), "--engine",
                 "vector", "--realtime", "1"]) == 2
    assert "--engine vector" in capsys.readouterr().err


def test_realtime_paces_to_wall_time_and_changes_no_result(capsys):
    args = ["run", TABLE1, "--no-log", "--json", "--set", "run.duration=1"]
    assert main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    w0 = time.perf_counter()
    assert main([*args, "--realtime", "1"]) == 0
    wall = time.perf_counter() - w0
    paced = json.loads(capsys.readouterr().out)
    assert wall >= 0.99 and paced["wall_seconds"] >= 0.99  # 1 s simulated at 1x: >= 1 s
    plain.pop("wall_seconds")
    paced.pop("wall_seconds")
    assert paced == plain


def test_live_and_realtime_leave_the_mcap_log_identical(tmp_path):
    from cosim.log.compare import compare_logs

    args = ["run", TABLE1, "--set", "run.duration=0.5"]
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    assert main([*args, "--out", str(a)]) == 0
    assert main([*args, "--out", str(b), "--live", "--port", "0", "--realtime", "5"]) == 0
    ok, _, line = compare_logs(str(a), str(b))
    assert ok, line


def test_the_foxglove_layout_plots_fields_of_the_logged_topics():
    from cosim.log.schemas import TOPIC_SCHEMAS

    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    values = [s["value"] for p in panels.values() for s in p["paths"]]
    assert {"/plant/state.x[0]", "/net/uplink/packet.delay", "/net/downlink/packet.delay",
            "/control/p1.W_u", "/control/p1.W_d", "/control/p1.eps_c"} <= set(values)
    for v in values:
        topic, _, field = v.partition(".")
        assert field.split("[")[0] in TOPIC_SCHEMAS[topic]["properties"], v

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
