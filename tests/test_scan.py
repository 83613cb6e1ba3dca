"""`hil scan`: read-only, bounded, and saying what `hil control` would accept, change or
refuse, with the same checks (issue 18). Emulated drives on a python-can virtual bus, and
the CLI over Zenoh against `hil plant`."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest
from drive_server import DriveServer

from hil.cli import main
from hil.fieldbus.checks import joint_scaling
from hil.fieldbus.drive import EmulatedDrive
from hil.fieldbus.layout import load_layout
from hil.fieldbus.scan import ScanReport, format_report, scan_bus
from hil.model import load_arm
from hil.plant.node import drive_configs
from hil.scenario import load_scenario
from hil.sensors import SensorSuite


def _scan(change: dict[int, dict[str, object]], consumer_ms: int = 500,
          drop_1016: tuple[int, ...] = (), layout_name: str = "classical_3bus", bus_index: int = 1,
          sync_ids: dict[int, int] | None = None) -> tuple[ScanReport, list[EmulatedDrive]]:
    """Scan one bus of a layout (default classical_3bus can1: nodes 3, 4, joints 3, 4);
    `sync_ids`: node id -> the frame that drive takes as SYNC (and serves as 0x1005)."""
    layout = load_layout(layout_name)
    b = layout.buses[bus_index]
    sensors = SensorSuite.from_config(load_scenario("plane_4_1").sensors, load_arm())
    cfgs = drive_configs(layout, sensors)
    drives = []
    for j in b.joints:
        c = cfgs[j]
        drives.append(EmulatedDrive(dataclasses.replace(c, **change.get(c.node_id, {}))))  # type: ignore[arg-type]
        if c.node_id in drop_1016:
            del drives[-1]._node.object_dictionary[0x1016]
        if sync_ids and c.node_id in sync_ids:
            drives[-1].sync_id = sync_ids[c.node_id]
    channel = f"hil-scan-{uuid.uuid4().hex}"
    srv = DriveServer(channel, drives)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        srv.start()
        scaling = {nid: joint_scaling(sensors, j) for j, nid in zip(b.joints, b.node_ids, strict=True)}
        nodes, ft = scan_bus(bus, b, scaling, consumer_ms=consumer_ms, sdo_timeout_s=0.5,
                             listen_s=0.15)
        return ScanReport(nodes, ft), drives
    finally:
        bus.shutdown()
        srv.close()


def test_drives_that_fit_are_accepted_with_the_changes_the_setup_makes() -> None:
    rep, drives = _scan({})
    text = format_report(rep)
    assert not rep.refused, text
    assert [n.node_id for n in rep.nodes] == [3, 4]
    assert "can1 node 3 (joint 3): boot-up, " in text and ", SDO\n" in text
    assert "device type 0x00020192, vendor 0x00000000, product 0x00000402" in text
    assert "change  node 3: 0x6060 = 0, 0x6061 mode 0 -> 0x6060 = 10 (CST) at set-up" in text
    assert "change  node 3: 0x1016:1 = 0x00000000 -> consumer of the master's heartbeat, 500 ms" in text
    assert "accept  node 4: PDO configuration as the layout" in text
    assert text.endswith("hil control would accept these devices (after the changes listed)")
    # Read-only: nothing was written, nothing moves.
    assert all(d.mode == 0 and d.master_heartbeat_ms == 0 for d in drives)


def test_a_drive_that_does_not_fit_is_refused_with_the_reasons() -> None:
    rep, drives = _scan({4: {"rated_torque_mnm": 12_345, "max_torque_permille": 900,
                             "velocity_tpdo": True}}, drop_1016=(4,))
    text = format_report(rep)
    assert rep.refused
    assert "REFUSE  drive 4 (joint 4) reports 0x6076 rated torque 12345 mN.m" in text
    assert "change  drive 4 (joint 4): 0x6072 max torque 900 -> 1000 per-mille" in text
    assert "REFUSE  node 4: it has no consumer heartbeat object 0x1016" in text
    assert "--consumer-heartbeat-ms 0" in text
    assert "change  node 4: PDO configuration differs from layout bus can1" in text
    assert "0x1801:1 TPDO2 COB-ID (not valid) is 0x00000284" in text
    assert text.endswith("hil control would REFUSE this bus set-up (see REFUSE above)")
    assert drives[1].max_torque_permille == 900  # scan wrote nothing


def test_fd_packed_drives_are_checked_for_the_sync_cob_id_0x1005() -> None:
    """canfd_1bus: the command frame 0x110 is every drive's SYNC. The emulated drives accept;
    one whose 0x1005 is the standard 0x080 is refused, as hil control refuses it."""
    rep, _ = _scan({}, layout_name="canfd_1bus", bus_index=0, sync_ids={4: 0x080})
    text = format_report(rep)
    by_node = {n.node_id: n for n in rep.nodes}
    assert [n.node_id for n in rep.nodes] == [1, 2, 3, 4, 5, 6]
    assert "accept  node 1: SYNC COB-ID 0x1005 = 0x00000110: takes the command frame 0x110 as its " \
           "SYNC (fd_packed)" in text
    assert "REFUSE  node 4: has SYNC COB-ID 0x1005 = 0x00000080; the fd_packed layout needs " \
           "0x1005 = 0x00000110" in text
    assert [n.node_id for n in rep.nodes if n.refused] == [4]
    assert [f.kind for f in by_node[4].findings if f.level == "refuse"] == ["sync_cob_id"]
    # A classical bus does not read 0x1005.
    classical, _ = _scan({})
    assert not any(f.kind == "sync_cob_id" for n in classical.nodes for f in n.findings)


def test_a_silent_node_is_refused_within_the_timeout() -> None:
    layout = load_layout("classical_3bus")
    b = layout.buses[2]
    sensors = SensorSuite.from_config(load_scenario("plane_4_1").sensors, load_arm())
    bus = can.Bus(interface="virtual", channel=f"hil-scan-{uuid.uuid4().hex}")
    try:
        t0 = time.monotonic()
        nodes, _ = scan_bus(bus, b, {n: joint_scaling(sensors, j) for j, n in zip(b.joints, b.node_ids,
                                                                                 strict=True)},
                            consumer_ms=0, sdo_timeout_s=0.2, listen_s=0.1)
        assert time.monotonic() - t0 < 2.0
    finally:
        bus.shutdown()
    text = format_report(ScanReport(nodes, []))
    assert "can2 node 5 (joint 5): nothing heard" in text
    assert ("REFUSE  node 5: read device type 0x1000: no SDO answer for 0x1000:0 (Device type) "
            "within 0.2 s") in text


@pytest.mark.zenoh
@pytest.mark.fmu
def test_hil_scan_over_zenoh_against_hil_plant(arm_fmu_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = 7600 + uuid.uuid4().int % 300
    endpoint = f"tcp/127.0.0.1:{port}"
    ft = ["--set", "sensors.ft.counts_per_n=50"]  # the layout's F/T scaling
    plant = subprocess.Popen([sys.executable, "-m", "hil.cli", "plant", "plane_4_1", *ft, "--transport",
                              "zenoh", "--endpoint", endpoint],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        time.sleep(1.0)
        rc = main(["scan", "plane_4_1", *ft, "--transport", "zenoh", "--endpoint", endpoint,
                   "--sdo-timeout", "2", "--listen", "0.5"])
        out = capsys.readouterr().out
        assert plant.poll() is None, plant.communicate()[1]
        assert rc == 0, out
        assert "hil scan: layout canfd_1bus" in out
        for n in range(1, 7):
            assert f"can0 node {n} (joint {n}): " in out
        assert "accept  node 1: PDO configuration as the layout" in out
        assert "F/T accept  F/T sensor (model ati_netft) answered the request at 0x020" in out
    finally:
        plant.terminate()
        plant.wait(10)


def test_scan_of_a_drive_nobody_here_wrote() -> None:
    """The independent slave (tests/cia402_slave.py): no 0x1016, no factor group, 3-entry
    RPDO1 with transmission type 255. Refused for the consumer heartbeat, warned for the
    unchecked scaling, and told which PDO objects the set-up would rewrite."""
    from cia402_slave import IndependentBusServer, IndependentSlave

    layout = load_layout("classical_3bus")
    b = layout.buses[1]
    sensors = SensorSuite.from_config(load_scenario("plane_4_1").sensors, load_arm())
    scaling = {nid: joint_scaling(sensors, j) for j, nid in zip(b.joints, b.node_ids, strict=True)}
    channel = f"hil-scan-{uuid.uuid4().hex}"
    peer = can.Bus(interface="virtual", channel=channel)
    slaves = [IndependentSlave(n, rated_torque_mnm=s.rated_torque_mnm) for n, s in scaling.items()]
    srv = IndependentBusServer(peer, slaves)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        nodes, _ = scan_bus(bus, b, scaling, consumer_ms=500, sdo_timeout_s=0.5, listen_s=0.15)
    finally:
        bus.shutdown()
        srv.close()
        peer.shutdown()
    text = format_report(ScanReport(nodes, []))
    assert "vendor 0x000000AB, product 0x00004020" in text
    assert "REFUSE  node 3: it has no consumer heartbeat object 0x1016" in text
    assert "warn    drive 3 (joint 3) states no position scaling" in text
    assert ("0x1400:2 RPDO1 transmission type is 0xFF, the layout needs 0x01; 0x1600:0 RPDO1 "
            "number of mapped objects is 0x03, the layout needs 0x02") in text
    assert "0x1801:1 TPDO2 COB-ID (not valid) is 0x00000284, the layout needs 0x80000284" in text
    assert all(s._u(0x1600, 0) == 3 for s in slaves)  # read-only: nothing remapped


def test_probe_finds_a_node_outside_the_layout_and_skips_silent_ids() -> None:
    from cia402_slave import IndependentBusServer, IndependentSlave

    layout = load_layout("classical_3bus")
    b = dataclasses.replace(layout.buses[1], node_ids=(), joints=())
    channel = f"hil-scan-{uuid.uuid4().hex}"
    peer = can.Bus(interface="virtual", channel=channel)
    srv = IndependentBusServer(peer, [IndependentSlave(9, rated_torque_mnm=1000)])
    srv.slaves[0].node.data_store.setdefault(0x1017, {})[0] = bytes(2)  # no heartbeat: SDO only
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        nodes, _ = scan_bus(bus, b, {}, consumer_ms=0, sdo_timeout_s=0.2, listen_s=0.1, probe=(8, 9))
    finally:
        bus.shutdown()
        srv.close()
        peer.shutdown()
    assert [n.node_id for n in nodes] == [9]
    assert nodes[0].identity == "device type 0x00020192, vendor 0x000000AB, product 0x00004020"
    assert nodes[0].findings[0].kind == "not_in_layout"
