"""The plant's cycle with a polled F/T sensor: one reply per received batch, physics after it.

The master sends a cycle's frames as one batch (the FD command that is also SYNC, then the
sensor's request). The plant must answer them together, drive TPDOs and the sensor's reply
in one send per bus (over Zenoh one sample, not two), and with `plant.timing = at_sync` run
the FMU step only after that answer is out, never between SYNC and the request's reply.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hil.fieldbus import pdo
from hil.fieldbus.cia402 import CW_ENABLE_OPERATION
from hil.fieldbus.ftsensor import encode_request
from hil.fieldbus.layout import load_layout
from hil.fieldbus.master import next_controlword
from hil.model import load_arm
from hil.plant.factory import make_fmu_plant
from hil.plant.node import PlantNode
from hil.scenario import load_scenario
from hil.sensors import SensorSuite
from hil.transport.batch import BatchBus
from hil.transport.busset import BusSet

pytestmark = pytest.mark.fmu


class _Wire(BatchBus):
    """The plant's end of a bus: batches handed in by the test; every send logged in order."""

    def __init__(self, log: list[tuple[str, Any]]) -> None:
        self.inbox: list[list[can.Message]] = []
        self.log = log
        super().__init__(channel="can0")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.log.append(("send", [msg]))

    def send_batch(self, msgs: list[can.Message]) -> None:
        self.log.append(("send", list(msgs)))

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        return self.inbox.pop(0) if self.inbox else []

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        b = self.recv_batch(timeout)
        return (b[0] if b else None), False


class _LoggedPlant:
    """The FMU plant, its steps logged between the sends."""

    def __init__(self, inner: Any, log: list[tuple[str, Any]]) -> None:
        self.inner, self.log = inner, log

    def step(self, tau_nm: np.ndarray, dt_s: float) -> Any:
        self.log.append(("step", None))
        return self.inner.step(tau_nm, dt_s)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


@pytest.mark.parametrize("timing", ["at_sync", "after_step"])
def test_one_batch_in_one_reply_out_and_the_step_after_it(arm_fmu_path: Path, timing: str) -> None:
    sc = load_scenario("plane_4_1", [("plant.timing", timing)])
    layout = load_layout("canfd_1bus")
    assert layout.buses[0].ft_sensor is not None and layout.buses[0].ft_sensor.polled
    arm = load_arm()
    sensors = SensorSuite.from_config(sc.sensors, arm)
    log: list[tuple[str, Any]] = []
    wire = _Wire(log)
    buses = BusSet({"can0": wire})
    plant = _LoggedPlant(make_fmu_plant(sc, arm, arm_fmu_path), log)
    node = PlantNode(sc, layout, buses, plant, sensors)
    # Bring the drives to OPERATION ENABLED the way a master does (NMT start, then the
    # CiA 402 controlword sequence in the FD command frame), each frame as its own batch.
    node.start()  # the drives' boot-up
    wire.inbox.append([pdo.encode_nmt(pdo.NMT_START, 0)])
    while (item := buses.recv(0)) is not None:
        assert node.serve_ready(*item) is None
    for _ in range(10):
        if node.k >= 0:
            break
        cws = [next_controlword(d.state, 0) for d in node.drives]
        wire.inbox.append([pdo.encode_fd_command([(cw, 0) for cw in cws])])
        item = buses.recv(0)
        assert item is not None and node.serve_ready(*item) is None
        node.step_pending()
    assert node.k >= 0, "the drives never reached OPERATION ENABLED"
    ft_ids = {node.ft.config.base_id + 5, node.ft.config.base_id + 6}
    for _ in range(3):
        log.clear()
        wire.inbox.append([pdo.encode_fd_command([(CW_ENABLE_OPERATION, 10)] * 6),
                           encode_request(node.ft.config.base_id)])
        item = buses.recv(0)
        assert item is not None
        assert node.serve_ready(*item) is None
        node.step_pending()
        sends = [frames for kind, frames in log if kind == "send"]
        assert len(sends) == 1, f"expected one reply batch, got {len(sends)}: {log}"
        ids = [m.arbitration_id for m in sends[0]]
        assert ids[:6] == [pdo.TPDO1_BASE + n for n in range(1, 7)]
        assert set(ids[6:]) == ft_ids, ids
        kinds = [kind for kind, _ in log]
        # at_sync: the physics after the answer; after_step: before it (the answer is its result)
        assert kinds == (["send", "step"] if timing == "at_sync" else ["step", "send"])
    buses.close()
