"""--live: a Foxglove WebSocket client (subprotocol foxglove.sdk.v1, what foxglove-sdk 0.30 serves) connected during a
recording receives the joint states and wrenches, decoded as JSON against the advertised
schema; the server is on 127.0.0.1 only and runs in the recorder's writer process."""

from __future__ import annotations

import argparse
import json
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from websockets.sync.client import connect
from websockets.typing import Subprotocol

from hil.apps._common import check_live_port
from hil.control.node import JOINT_NAMES
from hil.errors import ConfigError
from hil.recording import Recorder
from hil.recording import schemas as S

NAMES = ("j1", "j2", "j3", "j4", "j5", "j6")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _connect(port: int, timeout_s: float = 20.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol("foxglove.sdk.v1")],
                           open_timeout=2, proxy=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def receive(port: int, topics: set[str], n_each: int, timeout_s: float = 30.0) -> dict[str, list[dict[str, Any]]]:
    """Subscribe to `topics` and collect `n_each` decoded messages of each."""
    got: dict[str, list[dict[str, Any]]] = {t: [] for t in topics}
    with _connect(port) as ws:
        subs: dict[int, str] = {}
        schemas: dict[str, str] = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and any(len(v) < n_each for v in got.values()):
            try:
                msg = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                d = json.loads(msg)
                if d.get("op") == "advertise":
                    new = [c for c in d["channels"] if c["topic"] in topics
                           and c["topic"] not in subs.values()]
                    for c in new:
                        sid = len(subs) + 1
                        subs[sid] = c["topic"]
                        schemas[c["topic"]] = c["schemaName"]
                        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
                    if new:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": sid, "channelId": c["id"]}
                            for sid, c in zip(range(len(subs) - len(new) + 1, len(subs) + 1), new,
                                              strict=True)]}))
                continue
            if msg[0] != 0x01:  # binary opcode 1: message data
                continue
            sid, _log_time = struct.unpack_from("<IQ", msg, 1)
            got[subs[sid]].append(json.loads(msg[13:]))
    got["_schemas"] = [dict(schemas)]
    return got


def test_a_client_receives_what_the_recorder_writes(tmp_path: Path) -> None:
    port = _free_port()
    stop = threading.Event()
    rec = Recorder(tmp_path / "live.mcap", live_port=port)

    def produce() -> None:
        k = 0
        while not stop.is_set():
            t = time.time_ns()
            rec.joint_state(S.JointState(k, t, NAMES, (0.1 * k,) * 6, (0.0,) * 6, (1.0,) * 6),
                            topic="/controller/joint_state")
            rec.wrench(S.Wrench(k, t, "sensor", (1.0, 2.0, -10.0, 0.0, 0.0, 0.0)),
                       topic="/controller/wrench_measured")
            k += 1
            time.sleep(0.002)

    th = threading.Thread(target=produce)
    th.start()
    try:
        got = receive(port, {"/controller/joint_state", "/controller/wrench_measured",
                             "/controller/joint_states"}, 5)
    finally:
        stop.set()
        th.join()
        rec.close()
    assert got["_schemas"][0]["/controller/joint_states"] == S.FOXGLOVE_JOINT_STATES
    assert all(tuple(m["name"]) == NAMES for m in got["/controller/joint_state"])
    assert [m["force"]["z"] for m in got["/controller/wrench_measured"][:5]] == [-10.0] * 5
    assert got["/controller/joint_states"][0]["joints"][0]["name"] == "j1"
    # The server is gone with the recorder; the port is free again.
    check_live_port(port)


def test_live_refuses_a_taken_port_and_no_recording() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(ConfigError, match=r"cannot serve on 127\.0\.0\.1"):
            check_live_port(s.getsockname()[1])
    from hil.apps import run as run_app

    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    with pytest.raises(ConfigError, match="drop --no-record"):
        run_app.live_ports(p.parse_args(["plane_4_1", "--no-record", "--live"]))
    assert run_app.live_ports(p.parse_args(["plane_4_1", "--live", "9000"])) == (9000, 9001)


@pytest.mark.slow
@pytest.mark.fmu
def test_live_view_during_a_hil_run(tmp_path: Path, arm_fmu_path: Path) -> None:
    """hil run --live PORT: the controller's joint states and measured wrench on PORT, the
    plant's true wrench on PORT+1, while the run goes on."""
    from hil.apps import run as run_app

    port = _free_port()
    while True:  # PORT+1 must be free too
        try:
            check_live_port(port + 1)
            break
        except ConfigError:
            port = _free_port()
    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    args = p.parse_args(["plane_4_1", "--set", "scenario.duration_s=6", "--out", str(tmp_path),
                         "--live", str(port)])
    result: list[run_app.RunOutcome] = []
    th = threading.Thread(target=lambda: result.append(run_app.execute(args)))
    th.start()
    got: dict[str, dict[str, list[dict[str, Any]]]] = {}

    def watch(name: str, p: int, topics: set[str]) -> None:
        got[name] = receive(p, topics, 20)

    watchers = [threading.Thread(target=watch, args=("ctrl", port, {"/controller/joint_state",
                                                                   "/controller/wrench_measured"})),
                threading.Thread(target=watch, args=("plant", port + 1, {"/plant/wrench_true", "/plant/tf"}))]
    for w in watchers:
        w.start()
    try:
        for w in watchers:
            w.join()
    finally:
        th.join()
    ctrl, plant = got["ctrl"], got["plant"]
    assert result and result[0].returncode == 0
    assert len(ctrl["/controller/joint_state"]) >= 20 and len(ctrl["/controller/wrench_measured"]) >= 20
    assert tuple(ctrl["/controller/joint_state"][0]["name"]) == JOINT_NAMES
    assert len(plant["/plant/wrench_true"]) >= 20 and plant["/plant/tf"][0]["child_frame_id"] == "tool"
