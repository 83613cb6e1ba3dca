"""ControllerNode without a plant: a layout it cannot serve, summaries, and how its CANopen
master classifies the frames it receives (EMCY, heartbeat, its own, strays), frame by frame."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest

from hil.control.node import ControllerNode, ControlResult, result_summary
from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.fieldbus.layout import load_layout
from hil.scenario import load_scenario
from hil.sensors import SensorSuite
from hil.transport.busset import BusSet


class _Law:
    def update(self, m: Any) -> np.ndarray:
        return np.zeros(6)

    def internals(self) -> dict[str, np.ndarray]:
        return {}


@pytest.fixture
def node(arm: Any) -> Iterator[ControllerNode]:
    sc = load_scenario("plane_4_1")
    layout = load_layout("canfd_1bus")
    bus = can.Bus(interface="virtual", channel=f"node-{uuid.uuid4().hex}")
    buses = BusSet({"can0": bus})
    n = ControllerNode(sc, layout, buses, _Law(), SensorSuite.from_config(sc.sensors, arm))
    yield n
    buses.close()


def test_a_layout_bus_that_was_not_opened_is_refused(arm: Any) -> None:
    sc = load_scenario("plane_4_1")
    bus = can.Bus(interface="virtual", channel=f"node-{uuid.uuid4().hex}")
    buses = BusSet({"other": bus})
    try:
        with pytest.raises(ConfigError, match=r"needs buses \['can0'\] that were not opened"):
            ControllerNode(sc, load_layout("canfd_1bus"), buses, _Law(), SensorSuite.from_config(sc.sensors, arm))
    finally:
        buses.close()


def test_summaries(node: ControllerNode) -> None:
    assert node.partial_summary()["cycles"] == 0
    r = ControlResult(cycles=500, period_s=1e-3, mode="realtime", wall_s=0.25, overruns=2,
                      missing_feedback_cycles=1, jitter_p99_us=12.5)
    assert r.speed_x_real_time == pytest.approx(2.0)
    assert ControlResult(cycles=5, period_s=1e-3, mode="lockstep", wall_s=0.0).speed_x_real_time == 0.0
    assert result_summary(r) == {"cycles": 500, "mode": "realtime", "wall_s": 0.25, "speed_x_real_time": 2.0,
                                 "overruns": 2, "missing_feedback_cycles": 1, "missed_cycles": 0,
                                 "jitter_p99_us": 12.5}


def test_frames_are_classified(node: ControllerNode) -> None:
    hw: Any = node.hw  # the CANopen master (hil.control.canopen_hw) classifies the frames
    # A fault EMCY from a drive is kept (the loop stops on it); "no error" is not.
    hw._on_frame("can0", pdo.encode_emcy(2, pdo.EMCY_NO_ERROR, 0))
    assert hw._emcy == []
    hw._on_frame("can0", pdo.encode_emcy(2, 0x8130, 0x11))
    assert [(e.node_id, e.error_code) for e in hw._emcy] == [(2, 0x8130)]
    # A drive heartbeat that is not OPERATIONAL mid-run is a bus fault (node guarding)...
    hw._on_frame("can0", pdo.encode_heartbeat(3, pdo.HB_PRE_OPERATIONAL))
    assert hw._bus_fault is None  # not running yet: ignored (start-up)
    hw._running = True
    hw._on_frame("can0", pdo.encode_heartbeat(3, pdo.HB_OPERATIONAL))
    assert hw._bus_fault is None
    hw._on_frame("can0", pdo.encode_heartbeat(3, pdo.HB_BOOTUP))
    assert hw._bus_fault == "node 3 heartbeat reports boot-up (it restarted)"
    # ...the first fault is kept.
    hw._on_frame("can0", pdo.encode_heartbeat(4, pdo.HB_STOPPED))
    assert hw._bus_fault == "node 3 heartbeat reports boot-up (it restarted)"
    # Its own frames (echoed by a bus) are not strays; a foreign ID is, and is counted.
    hw._on_frame("can0", pdo.encode_sync())
    assert hw.anomalies == {}
    hw._on_frame("can0", can.Message(arbitration_id=0x3FF, is_extended_id=False, data=b"\x01"))
    assert hw.anomalies == {"unexpected_frame": 1}
