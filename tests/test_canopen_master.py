"""A third-party CANopen master (python canopen RemoteNode) and hil's master helper
talk to emulated drives on a python-can `virtual` bus (unique channel per test)."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest

from hil.errors import ProtocolError
from hil.fieldbus import pdo
from hil.fieldbus.cia402 import State
from hil.fieldbus.drive import EDS_PATH, DriveConfig, DriveHost, EmulatedDrive, JointSample
from hil.fieldbus.master import (
    CyclicCodec,
    configure_drives,
    enable_operation,
    next_controlword,
    nmt_start,
)


class DriveServer:
    """The plant side in a thread: frames to the drives, SYNC -> latch + sample."""

    def __init__(self, channel: str, drives: list[EmulatedDrive]) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.host = DriveHost(drives)
        self.applied: dict[int, int] = {}
        self.syncs = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        for m in self.host.start():
            self.bus.send(m)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for m in self.host.tick(time.monotonic_ns()):
                self.bus.send(m)
            msg = self.bus.recv(0.005)
            if msg is None:
                continue
            for m in self.host.on_frame(msg):
                self.bus.send(m)
            if self.host.is_sync(msg):
                self.syncs += 1
                for d in self.host.drives:
                    self.applied[d.node_id] = d.latch()
                    sample = JointSample(
                        position_counts=1000 * d.node_id + self.syncs,
                        velocity_counts_s=-7 * d.node_id,
                    )
                    for m in d.sample(sample):
                        self.bus.send(m)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


@pytest.fixture
def channel() -> str:
    return f"hil-test-{uuid.uuid4().hex}"


@pytest.fixture
def server(channel: str) -> Iterator[DriveServer]:
    drives = [
        EmulatedDrive(DriveConfig(node_id=1, serial=11, max_torque_permille=600)),
        EmulatedDrive(DriveConfig(node_id=2, serial=22, rated_torque_mnm=50_000, heartbeat_ms=20)),
    ]
    srv = DriveServer(channel, drives)
    yield srv
    srv.close()


def test_third_party_master_sdo_nmt_tpdo(channel: str, server: DriveServer) -> None:
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        node = network.add_node(2, str(EDS_PATH))
        server.start()
        assert node.sdo[0x1000].raw == 0x00020192
        assert node.sdo[0x1018][4].raw == 22
        assert node.sdo[0x1018][2].raw == 0x402
        assert node.sdo[0x6076].raw == 50_000
        assert node.sdo[0x608F][1].raw == 1 << 20
        node.sdo[0x6060].raw = 10
        assert node.sdo[0x6061].raw == 10
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo[0x6060].raw = 8  # CSP is not implemented: abort 0x06090030
        node.nmt.state = "OPERATIONAL"
        node.nmt.wait_for_heartbeat(1.0)
        assert node.nmt.state == "OPERATIONAL"
        # canopen's own PDO machinery reads the mapping over SDO and decodes the TPDOs.
        node.tpdo.read()
        node.rpdo.read()
        names = [v.name for v in node.tpdo[1].map]
        assert names == ["Statusword", "Position actual value", "Torque actual value"]
        assert node.tpdo[1].cob_id == 0x182 and node.tpdo[2].cob_id == 0x282
        for cw in (0x06, 0x0F):
            node.rpdo[1]["Controlword"].raw = cw
            node.rpdo[1]["Target torque"].raw = 250
            node.rpdo[1].transmit()
            time.sleep(0.02)
            network.sync.transmit()
            assert node.tpdo[1].wait_for_reception(1.0) is not None
        time.sleep(0.02)
        network.sync.transmit()
        node.tpdo[1].wait_for_reception(1.0)
        node.tpdo[2].wait_for_reception(1.0)
        assert node.tpdo[1]["Statusword"].raw & 0x6F == 0x27  # operation enabled
        assert node.tpdo[1]["Torque actual value"].raw == 250
        assert node.tpdo[1]["Position actual value"].raw == 2000 + server.syncs
        assert node.tpdo[2]["Velocity actual value"].raw == -14
        assert node.tpdo[2]["Modes of operation display"].raw == 10
    finally:
        network.disconnect()


def test_hil_master_configure_enable_and_cycle(channel: str, server: DriveServer) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        server.start()
        infos = configure_drives(bus, [1, 2])
        assert infos[1].serial == 11 and infos[2].rated_torque_mnm == 50_000
        assert infos[1].max_torque_permille == 600 and infos[2].mode_display == 10
        nmt_start(bus)
        codec = CyclicCodec([1, 2])
        cws = enable_operation(bus, codec, period_s=0.05, timeout_s=2.0)
        assert cws == [0x0F, 0x0F]
        assert codec.feedback.states() == [State.OPERATION_ENABLED] * 2
        for m in codec.cycle_frames(cws, [900, -300]):
            bus.send(m)
        deadline = time.monotonic() + 1.0
        while not codec.feedback.complete and time.monotonic() < deadline:
            msg = bus.recv(0.05)
            if msg is not None:
                codec.feedback.on_frame(msg)
        assert codec.feedback.complete
        assert codec.feedback.torque_permille == [600, -300]  # node 1 clamped at 0x6072 = 600
        assert codec.feedback.statusword[0] & 0x0800  # internal limit active
        assert codec.feedback.velocity_counts_s == [-7, -14]
        assert server.applied == {1: 600, 2: -300}
    finally:
        bus.shutdown()


def test_configure_rejects_non_cia402(channel: str) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    node = canopen.LocalNode(9, str(EDS_PATH))
    net = canopen.Network(peer)
    net.notifier = can.Notifier(peer, net.listeners, 0.05)
    net.add_node(node)
    device_type = node.sdo[0x1000]
    assert isinstance(device_type, canopen.sdo.SdoVariable)
    device_type.raw = 0x00000191  # CiA 401 I/O module
    try:
        with pytest.raises(ProtocolError, match="not CiA 402"):
            configure_drives(bus, [9])
    finally:
        net.notifier.stop(0.5)
        peer.shutdown()
        bus.shutdown()


def test_fd_packed_drive_cycle() -> None:
    drives = [EmulatedDrive(DriveConfig(node_id=n, fd_slot=n - 1, fd_slots=3)) for n in (1, 2, 3)]
    host = DriveHost(drives)
    host.start()
    host.on_frame(pdo.encode_nmt(pdo.NMT_START))
    for d in drives:
        d.mode = 10
    codec = CyclicCodec([1, 2, 3], fd_packed=True)
    cws = [0, 0, 0]
    for _ in range(4):
        (cmd,) = codec.cycle_frames(cws, [100, -200, 300])
        assert host.is_sync(cmd) and cmd.is_fd and len(cmd.data) == 12
        host.on_frame(cmd)
        for d in drives:
            d.latch()
            for m in d.sample(JointSample(5, 6)):
                assert codec.feedback.on_frame(m)
        assert codec.feedback.complete
        cws = [next_controlword(s, c) for s, c in zip(codec.feedback.states(), cws, strict=True)]
    assert [d.applied_torque_permille for d in drives] == [100, -200, 300]
    assert codec.feedback.velocity_counts_s == [6, 6, 6]
