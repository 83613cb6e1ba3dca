"""The controller against a CiA 402 slave this project did not write (tests/cia402_slave.py:
python canopen LocalNode on its own minimal EDS: no 0x1016, no factor group, a 3-entry RPDO,
dynamic mapping), the way a user swapping in real drives runs it (issue 18).

The clear outcome, both ways: with the default consumer heartbeat the start-up is refused
with a message naming 0x1016 and the flag; with `--consumer-heartbeat-ms 0` the controller
remaps the RPDO (3 entries -> 2), switches TPDO2 off and the transmission type to 1, warns
that positions are unchecked (no factor group), enables the drives and torque flows.
Host: over Zenoh on loopback and over python-can's virtual interface. VM: over vcan (marked
vcan, `tools/vcan_vm.py pytest`).
"""

from __future__ import annotations

import logging
import socket
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from cia402_slave import IndependentBusServer, IndependentSlave

from hil.control.node import ControllerNode
from hil.errors import ConfigError
from hil.fieldbus.layout import Layout, load_layout
from hil.model import load_arm
from hil.options import RunOptions
from hil.scenario import load_scenario
from hil.sensors import SensorSuite
from hil.transport.buses import TransportConfig, open_layout_buses
from hil.transport.busset import BusSet

LAYOUT = "classical_3bus"
OVERRIDES = [("sensors.ft.counts_per_n", "50"), ("scenario.duration_s", "0.03")]
# Host runs: the controller's defaults but for a 50 ms master heartbeat.
HOST_OPTIONS = {"heartbeat_ms": 50, "sdo_timeout_s": 2.0, "boot_timeout_s": 20.0}
# In the emulated VM, tests/test_vcan_hil.py's sizes and reasons (CI, 2026-12-16): an SDO
# answer once came after the 2 s default (guest speed ~1 % to ~0.2 % of real time), hence
# 30 s; the boot wait 240 s (there the plant's start-up took 38 s once; here the slaves
# start in this process first, so it is only a bound); heartbeat and consumer supervision
# run on the wall clock while a lock-step cycle takes ~100 ms of it, hence 1000 / 60000 ms;
# and the controller's feedback timeout 60 s, as its `--feedback-timeout 60` there.
VM_OPTIONS = {"heartbeat_ms": 1000, "sdo_timeout_s": 30.0, "boot_timeout_s": 240.0,
              "feedback_timeout_s": 60.0}
VM_CONSUMER_MS = 60_000


@contextmanager
def _slaves(layout: Layout, tc: TransportConfig) -> Iterator[list[IndependentSlave]]:
    sc = load_scenario("plane_4_1", OVERRIDES)
    sensors = SensorSuite.from_config(sc.sensors, load_arm())
    counts = sensors.encoder.encode_position(np.asarray(sc.start.q_rad))
    raw, release = open_layout_buses(layout, tc, "plant")
    servers, slaves = [], []
    try:
        for b in layout.buses:
            bus_slaves = [IndependentSlave(nid, rated_torque_mnm=round(sensors.torque.rated_nm[j] * 1000),
                                           position=int(counts[j]))
                          for j, nid in zip(b.joints, b.node_ids, strict=True)]
            slaves += bus_slaves
            ft = b.ft_sensor.base_id if b.ft_sensor is not None else None
            servers.append(IndependentBusServer(raw[b.name], bus_slaves, ft_base_id=ft))
        yield slaves
    finally:
        for s in servers:
            s.close()
        for bus in raw.values():
            bus.shutdown()
        release()


def _controller(layout: Layout, tc: TransportConfig, consumer_ms: int,
                vm: bool = False) -> tuple[ControllerNode, BusSet]:
    from controller import make_controller

    sc = load_scenario("plane_4_1", OVERRIDES)
    arm = load_arm()
    raw, release = open_layout_buses(layout, tc, "controller")
    buses = BusSet(raw)
    ctrl = make_controller("iftc", sc.controller, arm, sc.scenario.period_s)
    options = RunOptions(consumer_heartbeat_ms=consumer_ms,
                         **(VM_OPTIONS if vm else HOST_OPTIONS))  # type: ignore[arg-type]
    node = ControllerNode(sc, layout, buses, ctrl, SensorSuite.from_config(sc.sensors, arm),
                          options=options, keep_wire_log=True)
    node._release = release  # type: ignore[attr-defined]
    return node, buses


def _close(node: ControllerNode, buses: BusSet) -> None:
    buses.close()
    node._release()  # type: ignore[attr-defined]


def _refused_then_runs(tc_of: Callable[[], TransportConfig], caplog: pytest.LogCaptureFixture,
                       vm: bool = False) -> None:
    layout = load_layout(LAYOUT)
    tc = tc_of()
    with _slaves(layout, tc):
        node, buses = _controller(layout, tc, consumer_ms=VM_CONSUMER_MS if vm else 500, vm=vm)
        try:
            with pytest.raises(ConfigError, match=r"node 1: it has no consumer heartbeat object "
                               r"0x1016.*run hil control with --consumer-heartbeat-ms 0"):
                node.run(30)
        finally:
            _close(node, buses)
    tc = tc_of()
    with _slaves(layout, tc) as slaves, caplog.at_level(logging.WARNING):
        node, buses = _controller(layout, tc, consumer_ms=0, vm=vm)
        try:
            result = node.run(30)
        finally:
            _close(node, buses)
    assert result.cycles == 30
    assert np.any(result.tau_cmd_wire != 0)  # torque commands went out ...
    assert all(s.mode == 10 for s in slaves)  # ... to drives in CST, and torque flowed
    assert any(s.peak_torque > 0 for s in slaves)
    for s in slaves:
        # RPDO1 remapped to the layout's 2 entries, transmission type 1, TPDO2 switched off.
        assert s._u(0x1600, 0) == 2 and s._u(0x1400, 2) == 1
        assert s._u(0x1801, 1) & 0x8000_0000
        assert s._u(0x6072, 0) == 1000  # written from the scenario
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    for nid in range(1, 7):
        assert any(f"node {nid}: no consumer heartbeat object 0x1016 (--consumer-heartbeat-ms 0): "
                   "the drive will not switch its torque off" in w for w in warned), warned
        assert any(f"drive {nid} (joint {nid}) states no position scaling" in w for w in warned)


@pytest.mark.zenoh
def test_independent_slave_over_zenoh(caplog: pytest.LogCaptureFixture) -> None:
    def tc() -> TransportConfig:
        with socket.socket() as s:  # a free loopback port for this run's endpoint
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        return TransportConfig(kind="zenoh", zenoh_endpoint=f"tcp/127.0.0.1:{port}",
                               key_prefix=f"hil/test/{uuid.uuid4().hex[:8]}")
    _refused_then_runs(tc, caplog)


@pytest.mark.vcan
def test_independent_slave_over_vcan(caplog: pytest.LogCaptureFixture) -> None:
    def tc() -> TransportConfig:
        return TransportConfig(kind="socketcan")
    _refused_then_runs(tc, caplog, vm=True)


def test_independent_slave_over_a_python_can_interface(caplog: pytest.LogCaptureFixture) -> None:
    """python-can's `virtual` interface: the same path as vcan or a USB adapter, on the host."""
    def tc() -> TransportConfig:
        return TransportConfig(kind="virtual", virtual_prefix=f"indep-{uuid.uuid4().hex[:8]}")
    _refused_then_runs(tc, caplog)
