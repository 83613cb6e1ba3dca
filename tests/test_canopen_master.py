"""A third-party CANopen master (python canopen RemoteNode) and hil's master helper
talk to emulated drives on a python-can `virtual` bus (unique channel per test)."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any

import can
import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable
from canopen.sdo import SdoAbortedError
from drive_server import DriveServer

from hil.errors import ConfigError, HilTimeoutError, ProtocolError
from hil.fieldbus import pdo
from hil.fieldbus.checks import JointScaling, drive_findings
from hil.fieldbus.cia402 import State
from hil.fieldbus.drive import EDS_PATH, DriveConfig, DriveHost, EmulatedDrive, JointSample
from hil.fieldbus.master import (
    CyclicCodec,
    configure_drives,
    enable_operation,
    ensure_pdo_config,
    next_controlword,
    nmt_start,
    read_pdo_differences,
)
from hil.fieldbus.pdo_map import COB_ID_INVALID, DUMMY_U16, PdoEntry, pdo_objects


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


def test_configure_times_out_when_no_drive_answers(channel: str) -> None:
    """A drive that never answers its SDO: two attempts of half the timeout each (a lost
    request is sent again), then the clear error within the timeout (canopen's MAX_RETRIES
    counts tries: 0 used to mean retry forever, a hung controller)."""
    import threading

    from hil.errors import HilTimeoutError

    bus = can.Bus(interface="virtual", channel=channel)
    sdo_requests: list[can.Message] = []
    spy = can.Bus(interface="virtual", channel=channel)
    result: dict[str, BaseException | None] = {}

    def configure() -> None:
        try:
            configure_drives(bus, [5], sdo_timeout_s=0.2)
            result["exc"] = None
        except BaseException as exc:
            result["exc"] = exc

    th = threading.Thread(target=configure, daemon=True)
    try:
        th.start()
        th.join(timeout=20.0)  # a bound on a hang, not a timing claim
        assert not th.is_alive(), "configure_drives kept retrying a drive that never answers"
        exc = result["exc"]
        assert isinstance(exc, HilTimeoutError), exc
        assert str(exc).startswith("node 5: ") and "no SDO answer" in str(exc) and "within 0.2 s" in str(exc)
        while (m := spy.recv(0.05)) is not None:
            if m.arbitration_id == 0x600 + 5:
                sdo_requests.append(m)
        # Two upload requests of 0x1000, then at most the abort canopen sends after the timeout.
        uploads = [m for m in sdo_requests if bytes(m.data[:4]) == bytes([0x40, 0x00, 0x10, 0x00])]
        assert len(uploads) == 2, [bytes(m.data).hex() for m in sdo_requests]
        assert sdo_requests[:2] == uploads
        assert len(sdo_requests) <= 3, [bytes(m.data).hex() for m in sdo_requests]
    finally:
        spy.shutdown()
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


# --- PDO configuration: the master checks it, remaps where it may, refuses where it may not ---


def _mapped_bytes(entries: tuple[PdoEntry, ...], mapping_index: int) -> list[int]:
    """Byte widths of a PDO's mapped objects, in order."""
    count = next(e.value for e in entries if (e.index, e.subindex) == (mapping_index, 0))
    return [next(e.value for e in entries if (e.index, e.subindex) == (mapping_index, i)) & 0xFF
            for i in range(1, count + 1)]


def test_pdo_objects_describe_the_hand_packed_frames() -> None:
    classical = pdo_objects(3)
    # Field widths of the precompiled structs, in order (pdo.RPDO1 "<Hh", TPDO1 "<Hih", TPDO2 "<iHb").
    assert [b // 8 for b in _mapped_bytes(classical, 0x1600)] == [2, 2]
    assert [b // 8 for b in _mapped_bytes(classical, 0x1A00)] == [2, 4, 2]
    assert [b // 8 for b in _mapped_bytes(classical, 0x1A01)] == [4, 2, 1]
    assert sum(_mapped_bytes(classical, 0x1A00)) // 8 == pdo.TPDO1_LEN
    assert sum(_mapped_bytes(classical, 0x1A01)) // 8 == pdo.TPDO2_LEN
    cob = {e.name: e.value for e in classical if e.subindex == 1 and e.index in (0x1400, 0x1800, 0x1801)}
    assert cob == {"0x1400:1": 0x203, "0x1800:1": 0x183, "0x1801:1": 0x283}
    no_vel = {e.name: e.value for e in pdo_objects(3, velocity_tpdo=False)}
    assert no_vel["0x1801:1"] == COB_ID_INVALID | 0x283 and "0x1A01:0" not in no_vel
    fd = pdo_objects(4, fd_slot=2, fd_slots=6)
    # Slot 2 of the 24-byte command frame: 4 dummy u16 (8 bytes) before its controlword and
    # torque, 6 after (slots 3-5): the mapping is as long as the frame.
    rpdo = [e.value for e in fd if e.index == 0x1600 and e.subindex >= 1]
    assert rpdo == [DUMMY_U16] * 4 + [0x6040_0010, 0x6071_0010] + [DUMMY_U16] * 6
    assert sum(_mapped_bytes(fd, 0x1600)) // 8 == pdo.fd_command_length(6) == 24
    # 16 slots fill a 64-byte frame: 32 entries, the most the EDS lists.
    assert len([e for e in pdo_objects(1, fd_slot=0, fd_slots=16) if e.index == 0x1600]) == 1 + 32
    assert sum(_mapped_bytes(fd, 0x1A00)) // 8 == pdo.FD_TPDO_LEN
    assert {e.name: e.value for e in fd}["0x1400:1"] == pdo.FD_COMMAND_ID


@pytest.mark.parametrize("profile", [{}, {"velocity_tpdo": False}, {"fd_slot": 1, "fd_slots": 2}])
def test_emulated_drives_serve_the_pdo_configuration_the_master_expects(
        channel: str, profile: dict[str, Any]) -> None:
    drives = [EmulatedDrive(DriveConfig(node_id=n, **profile)) for n in (1, 2)]
    srv = DriveServer(channel, drives)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        srv.start()
        expected = {n: pdo_objects(n, **profile) for n in (1, 2)}
        infos = configure_drives(bus, [1, 2], pdo_config=expected)  # reads every object back
        assert set(infos) == {1, 2}
        # The same drives against a layout they do not speak: every difference is named.
        other = {"fd_slot": None} if profile.get("fd_slot") is not None else {"fd_slot": 0, "fd_slots": 2}
        wrong = {n: pdo_objects(n, **{**profile, **other}) for n in (1, 2)}
        with pytest.raises(ConfigError, match=r"node 1: .*refused to be remapped.*0x1400:1") as exc:
            configure_drives(bus, [1, 2], pdo_config=wrong)
        have, need = (4, 3) if profile.get("fd_slot") is not None else (3, 4)
        assert (f"0x1A00:0 TPDO1 number of mapped objects is 0x{have:02X}, the layout needs "
                f"0x{need:02X}") in str(exc.value)
    finally:
        srv.close()
        bus.shutdown()


class _PdoDrive:
    """A canopen LocalNode from the shipped EDS on a virtual bus, with chosen PDO objects
    writable (dynamic mapping, as most servo drives) and some values preset; every SDO
    write it receives is logged in order. `remote` is the master's view of it."""

    def __init__(self, channel: str, writable: tuple[int, ...], preset: dict[tuple[int, int], bytes],
                 *, absent: tuple[int, ...] = (),
                 refuse: tuple[tuple[int, int, int], ...] = ()) -> None:
        od = canopen.import_od(str(EDS_PATH), 9)
        for index in writable:
            record = od[index]
            assert isinstance(record, ODRecord)
            for sub in record.values():
                sub.access_type = "rw"
        for index in absent:
            del od[index]
        self.node = canopen.LocalNode(9, od)
        for (index, sub), data in preset.items():
            self.node.set_data(index, sub, data)
        self.writes: list[tuple[int, int, int]] = []
        self.refuse = refuse  # (index, subindex, value) writes aborted with 0x06040041

        def on_write(index: int, subindex: int, od: Any, data: bytes) -> None:
            write = (index, subindex, int.from_bytes(data, "little"))
            if write in self.refuse:
                raise SdoAbortedError(0x0604_0041)  # object cannot be mapped to the PDO
            self.writes.append(write)
        self.node.add_write_callback(on_write)
        self._peer = can.Bus(interface="virtual", channel=channel)
        self._server = canopen.Network(self._peer)
        self._server.notifier = can.Notifier(self._peer, self._server.listeners, 0.05)
        self._server.add_node(self.node)
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._net = canopen.Network(self._bus)
        self._net.notifier = can.Notifier(self._bus, self._net.listeners, 0.05)
        self.remote = canopen.RemoteNode(9, str(EDS_PATH))
        self._net.add_node(self.remote)

    def close(self) -> None:
        for net in (self._net, self._server):
            assert net.notifier is not None
            net.notifier.stop(0.5)
        self._bus.shutdown()
        self._peer.shutdown()


ALL_PDOS = (0x1400, 0x1600, 0x1800, 0x1801, 0x1A00, 0x1A01)


def _u32(v: int) -> bytes:
    return v.to_bytes(4, "little")


def test_a_drive_with_writable_pdos_is_remapped_in_cia301_order(channel: str) -> None:
    """A drive whose defaults differ (TPDO1 maps 0x6078 current, TPDO2 on, event-driven): remapped."""
    d = _PdoDrive(channel, ALL_PDOS, {(0x1A00, 3): _u32(0x6078_0010), (0x1800, 2): bytes([255])})
    try:
        expected = pdo_objects(9, velocity_tpdo=False)
        assert read_pdo_differences(d.remote, expected) == [
            "0x1800:2 TPDO1 transmission type is 0xFF, the layout needs 0x01",
            "0x1A00:3 TPDO1 mapped object 3 is 0x60780010, the layout needs 0x60770010",
            "0x1801:1 TPDO2 COB-ID (not valid) is 0x00000289, the layout needs 0x80000289"]
        ensure_pdo_config(d.remote, expected)
        assert read_pdo_differences(d.remote, expected) == []
        # CiA 301: a PDO is switched off (COB-ID bit 31) before its mapping changes, the
        # mapping count is 0 while entries are written, and the COB-ID comes back last.
        tpdo1 = [w for w in d.writes if w[0] in (0x1800, 0x1A00)]
        assert tpdo1[0] == (0x1800, 1, COB_ID_INVALID | 0x189)
        assert tpdo1[1] == (0x1A00, 0, 0)
        assert tpdo1[-1] == (0x1800, 1, 0x189)
        assert tpdo1.index((0x1A00, 0, 3)) > tpdo1.index((0x1A00, 3, 0x6077_0010))
        # TPDO2 must be off: switched off, nothing else written to it.
        assert [w for w in d.writes if w[0] in (0x1801, 0x1A01)] == [(0x1801, 1, COB_ID_INVALID | 0x289)]
        assert not [w for w in d.writes if w[0] in (0x1400, 0x1600)]  # RPDO1 was right: untouched
    finally:
        d.close()


def test_a_new_can_id_is_set_only_while_the_pdo_is_off(channel: str) -> None:
    """Classical defaults remapped to CAN FD slot 0 of 2: RPDO1 moves from 0x209 to the
    command frame 0x110; it is switched off under its old ID first (bits 0-29 may not change
    while it is valid), and its mapping covers the whole 8-byte frame (2 trailing dummies)."""
    d = _PdoDrive(channel, ALL_PDOS, {})
    try:
        expected = pdo_objects(9, fd_slot=0, fd_slots=2)
        ensure_pdo_config(d.remote, expected)
        assert read_pdo_differences(d.remote, expected) == []
        rpdo1 = [w for w in d.writes if w[0] in (0x1400, 0x1600)]
        assert rpdo1[0] == (0x1400, 1, COB_ID_INVALID | 0x209)
        assert rpdo1[-1] == (0x1400, 1, pdo.FD_COMMAND_ID)
        assert (0x1600, 0, 4) in rpdo1 and (0x1600, 4, DUMMY_U16) in rpdo1
    finally:
        d.close()


def test_only_the_differing_pdo_is_written_and_bit_30_and_absent_pdos_are_no_difference(
        channel: str) -> None:
    """RPDO1 and TPDO1 read-only and right (TPDO1 reports bit 30, RTR not allowed, as many
    stacks do); only TPDO2, writable and on, differs: it alone is written, so the read-only
    PDOs never see a write they would refuse. A drive without TPDO2 at all needs nothing."""
    d = _PdoDrive(channel, (0x1801, 0x1A01), {(0x1800, 1): _u32(0x4000_0189)})
    try:
        expected = pdo_objects(9, velocity_tpdo=False)
        ensure_pdo_config(d.remote, expected)
        assert d.writes == [(0x1801, 1, COB_ID_INVALID | 0x289)]
        assert read_pdo_differences(d.remote, expected) == []
    finally:
        d.close()
    d = _PdoDrive(channel, (), {}, absent=(0x1801, 0x1A01))
    try:
        ensure_pdo_config(d.remote, pdo_objects(9, velocity_tpdo=False))
        assert d.writes == []
        # ... but a PDO the layout needs cannot be absent.
        with pytest.raises(ConfigError, match=r"0x1801:1 TPDO2 COB-ID is absent, the layout needs 0x00000289"):
            ensure_pdo_config(d.remote, pdo_objects(9))
    finally:
        d.close()


def test_a_drive_refusing_part_way_is_given_back_its_previous_configuration(channel: str) -> None:
    """TPDO1 maps 0x6078 and refuses 0x6077 as entry 3: by then it is off with an empty
    mapping. The master writes its previous configuration back and says so."""
    preset = {(0x1A00, 3): _u32(0x6078_0010)}
    d = _PdoDrive(channel, ALL_PDOS, preset, refuse=((0x1A00, 3, 0x6077_0010),))
    try:
        before = {(i, s): d.remote.sdo.upload(i, s) for i, s in
                  ((0x1800, 1), (0x1800, 2), (0x1A00, 0), (0x1A00, 1), (0x1A00, 2), (0x1A00, 3))}
        with pytest.raises(ConfigError, match=r"node 9: .* refused to be remapped .*; its previous "
                           r"PDO configuration was written back\. Differences: 0x1A00:3 TPDO1"):
            ensure_pdo_config(d.remote, pdo_objects(9))
        assert {k: d.remote.sdo.upload(*k) for k in before} == before
        assert (0x1A00, 0, 0) in d.writes  # it had been emptied before the refusal
        assert d.writes[-1] == (0x1800, 1, 0x189)  # and is valid again, last
    finally:
        d.close()


def test_a_static_mapping_behind_a_writable_cob_id_gets_its_pdo_switched_back_on(
        channel: str) -> None:
    """The common real case: the COB-ID is writable, the mapping is not. The remap switches
    TPDO1 off, then the mapping refuses; the restore must not try the mapping again but put
    the COB-ID back, valid, bit 30 (RTR not allowed) as the drive had it."""
    preset = {(0x1A00, 3): _u32(0x6078_0010), (0x1800, 1): _u32(0x4000_0189)}
    d = _PdoDrive(channel, (0x1800,), preset)
    try:
        with pytest.raises(ConfigError, match=r"previous PDO configuration was written back"):
            ensure_pdo_config(d.remote, pdo_objects(9))
        assert d.writes == [(0x1800, 1, 0xC000_0189), (0x1800, 1, 0x4000_0189)]
        assert d.remote.sdo.upload(0x1800, 1) == _u32(0x4000_0189)
    finally:
        d.close()
    # Refused at the first write (switching off, bit 30 set): nothing changed, nothing written.
    d = _PdoDrive(channel, ALL_PDOS, preset, refuse=((0x1800, 1, 0xC000_0189),))
    try:
        with pytest.raises(ConfigError, match=r"refused to be remapped .*; it had not changed\."):
            ensure_pdo_config(d.remote, pdo_objects(9))
        assert d.writes == []
    finally:
        d.close()


def test_third_party_master_reads_the_fd_packed_mapping_through_the_eds(channel: str) -> None:
    """canopen reads an FD slot's PDOs with the shipped EDS: the command frame's COB-ID, the
    dummy entries that skip the earlier slots, TPDO1's four objects, TPDO2 off. (canopen
    warns that 80 / 96 bits exceed a classical PDO; CAN FD carries up to 64 bytes.)"""
    drives = [EmulatedDrive(DriveConfig(node_id=n, fd_slot=n - 1, fd_slots=3)) for n in (1, 2, 3)]
    srv = DriveServer(channel, drives)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        srv.start()
        node = network.add_node(3, str(EDS_PATH))
        node.tpdo.read()
        node.rpdo.read()
        assert [v.name for v in node.tpdo[1].map] == [
            "Statusword", "Position actual value", "Velocity actual value", "Torque actual value"]
        assert sum(v.length for v in node.tpdo[1].map) // 8 == pdo.FD_TPDO_LEN
        assert node.tpdo[1].cob_id == 0x183 and not node.tpdo[2].enabled
        assert [v.name for v in node.rpdo[1].map] == ["Dummy0006"] * 4 + ["Controlword", "Target torque"]
        assert node.rpdo[1].cob_id == pdo.FD_COMMAND_ID
    finally:
        network.disconnect()
        srv.close()


def test_the_shipped_eds_defaults_are_the_classical_pdo_configuration() -> None:
    """A master that configures from the EDS alone (defaults) gets the classical layout."""
    od = canopen.import_od(str(EDS_PATH), 7)
    for e in pdo_objects(7):
        obj = od[e.index]
        assert isinstance(obj, ODRecord)
        assert obj[e.subindex].default == e.value, e.name


# --- issue 18: start-up that cannot hang, and says what failed where ------------------------


def _in_thread(fn: Any, limit_s: float) -> tuple[bool, BaseException | None, float]:
    """Run `fn` in a daemon thread: (finished within limit_s, what it raised, seconds)."""
    box: list[BaseException | None] = [None]

    def body() -> None:
        try:
            fn()
        except BaseException as exc:  # handed to the test
            box[0] = exc

    t0 = time.monotonic()
    t = threading.Thread(target=body, daemon=True)
    t.start()
    t.join(limit_s)
    return not t.is_alive(), box[0], time.monotonic() - t0


def test_a_node_that_boots_but_never_answers_sdo_times_out_naming_node_and_object(channel: str) -> None:
    """canopen counts MAX_RETRIES down before testing it: with 0 the client retried for ever
    and --sdo-timeout never fired. A node that sent its boot-up and then stays silent."""
    bus = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        peer.send(pdo.encode_heartbeat(5, pdo.HB_BOOTUP))
        done, exc, took = _in_thread(lambda: configure_drives(bus, [5], sdo_timeout_s=0.2), 5.0)
        assert done, "configure_drives hung on a node that does not answer SDO"
        assert isinstance(exc, HilTimeoutError)
        assert took < 1.5
        msg = str(exc)
        assert "node 5: read device type: no SDO answer for 0x1000:0 (Device type) within 0.2 s" in msg
        assert "--sdo-timeout" in msg
    finally:
        peer.shutdown()
        bus.shutdown()


def _served(channel: str, *drives: EmulatedDrive) -> DriveServer:
    srv = DriveServer(channel, list(drives))
    srv.start()
    return srv


def _set_up_refusal(channel: str, drive: EmulatedDrive) -> str:
    """`configure_drives` against `drive` alone: the ProtocolError's message it must raise."""
    srv = _served(channel, drive)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with pytest.raises(ProtocolError) as info:
            configure_drives(bus, [drive.node_id])
        return str(info.value)
    finally:
        bus.shutdown()
        srv.close()


def test_a_drive_without_0x1016_is_refused_naming_the_object_and_the_flag(channel: str) -> None:
    d = EmulatedDrive(DriveConfig(node_id=4))
    del d._node.object_dictionary[0x1016]  # a drive with no heartbeat consumer
    srv = _served(channel, d)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with pytest.raises(ConfigError, match=r"node 4: it has no consumer heartbeat object 0x1016.*"
                           r"--consumer-heartbeat-ms 0.*abort 0x06020000: Object does not exist"):
            configure_drives(bus, [4], consumer_heartbeat=(0x7F, 500))
        # With the flag (no consumer heartbeat) it is configured, and the check warns what is lost.
        info = configure_drives(bus, [4])[4]
        assert info.consumer_heartbeat is None
        s = JointScaling(0, info.rated_torque_mnm, info.max_torque_permille, None)
        (f,) = [f for f in drive_findings(info, s, consumer_ms=0, before_setup=False)
                if f.kind == "consumer_heartbeat"]
        assert f.level == "warn" and "will not switch its torque off" in f.message
    finally:
        bus.shutdown()
        srv.close()


def test_an_sdo_abort_names_step_object_eds_name_and_abort_text(channel: str) -> None:
    d = EmulatedDrive(DriveConfig(node_id=2))
    mode = d._node.object_dictionary[0x6060]
    assert isinstance(mode, ODVariable)
    mode.access_type = "ro"  # a drive that refuses the mode write
    assert _set_up_refusal(channel, d) == (
        "node 2: write modes of operation 0x6060 = 10 (CST): SDO transfer of 0x6060:0 "
        "(Modes of operation) aborted by the drive with code 0x06010002 (Attempt to write a "
        "read only object)")


def test_every_object_of_the_shipped_eds_uploads_from_the_drive(channel: str) -> None:
    """[DummyUsage] made python canopen create an object 0x0006 without a value: its upload
    aborted. Every object the EDS lists, 0x1016 included, now answers."""
    srv = _served(channel, EmulatedDrive(DriveConfig(node_id=3)))
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        node = network.add_node(3, str(EDS_PATH))
        assert 0x1016 in node.object_dictionary
        failed = []
        for obj in node.object_dictionary.values():
            subs = [obj] if not isinstance(obj, ODRecord | ODArray) else list(obj.values())
            for var in subs:
                try:
                    node.sdo.upload(var.index, var.subindex)
                except SdoAbortedError as exc:
                    failed.append(f"0x{var.index:04X}:{var.subindex} {exc}")
        assert failed == []
        assert int.from_bytes(node.sdo.upload(0x0006, 0), "little") == 16  # UNSIGNED16: 16 bits
    finally:
        network.disconnect()
        srv.close()


def test_a_lost_sdo_request_is_sent_again_within_the_timeout(channel: str) -> None:
    """A node that misses the first request (a frame lost by a loaded socket or adapter)
    answers the second: the set-up goes on, still bounded by --sdo-timeout."""
    drive = EmulatedDrive(DriveConfig(node_id=7))
    drive.start()
    peer = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    dropped: list[int] = []
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            msg = peer.recv(0.01)
            if msg is None:
                continue
            if msg.arbitration_id == 0x607 and not dropped:
                dropped.append(msg.arbitration_id)  # the first SDO request never arrives
                continue
            for m in drive.on_frame(msg):
                peer.send(m)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        t0 = time.monotonic()
        info = configure_drives(bus, [7], sdo_timeout_s=1.0)[7]
        assert dropped == [0x607] and info.device_type == 0x00020192
        assert time.monotonic() - t0 < 10.0
    finally:
        stop.set()
        t.join(2.0)
        peer.shutdown()
        bus.shutdown()


def _fd_drive(node_id: int, **change: Any) -> tuple[EmulatedDrive, dict[str, Any]]:
    """Drive `node_id` as the canfd_1bus layout's profile has it (command frame 0x110 = SYNC)."""
    from hil.fieldbus.layout import load_layout

    (b,) = load_layout("canfd_1bus").buses
    profile = b.drive_profile(node_id)
    return EmulatedDrive(DriveConfig(node_id=node_id, **{**profile, **change})), profile


def test_an_fd_packed_drive_passes_the_sync_cob_id_check(channel: str) -> None:
    """The emulated drive serves 0x1005 = the command frame's ID on fd_packed (0x080 otherwise)."""
    from hil.fieldbus.layout import load_layout

    d, profile = _fd_drive(3)
    srv = _served(channel, d, EmulatedDrive(DriveConfig(node_id=4)))
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        sync = load_layout("canfd_1bus").buses[0].drive_sync_cob_id
        assert sync == pdo.FD_COMMAND_ID == 0x110
        infos = configure_drives(bus, [3], sync_cob_id=sync,
                                 pdo_config={3: pdo_objects(3, **profile)})
        assert infos[3].mode_display == 10
        net = canopen.Network(bus)
        net.notifier = can.Notifier(bus, net.listeners, 0.05)
        try:
            for nid, want in ((3, 0x110), (4, 0x080)):
                node = net.add_node(nid, str(EDS_PATH))
                assert node.sdo[0x1005].raw == want
                with pytest.raises(SdoAbortedError):  # fixed by the profile: read-only
                    node.sdo[0x1005].raw = 0x123
        finally:
            net.notifier.stop(0.5)
    finally:
        bus.shutdown()
        srv.close()


def test_a_drive_whose_sync_cob_id_is_not_the_fd_command_frame_is_refused(channel: str) -> None:
    """A standard drive (SYNC 0x080) on an fd_packed layout never applies a command: refused
    before anything is written, naming 0x1005, the value needed and the value it has."""
    std = EmulatedDrive(DriveConfig(node_id=2, max_torque_permille=700))
    absent, _ = _fd_drive(5)
    del absent._node.object_dictionary[0x1005]
    srv = _served(channel, std, absent)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with pytest.raises(ConfigError) as info:
            configure_drives(bus, [2], sync_cob_id=0x110, max_torque_permille={2: 1000},
                             consumer_heartbeat=(0x7F, 500))
        assert str(info.value) == (
            "node 2: has SYNC COB-ID 0x1005 = 0x00000080; the fd_packed layout needs 0x1005 = "
            "0x00000110 (CiA 301 COB-ID SYNC): the CAN FD command frame 0x110 is every drive's "
            "SYNC on that profile. Set the drive's 0x1005 to that value (a drive that cannot "
            "treat the command frame as its SYNC does not fit fd_packed), or use a classical "
            "layout (SYNC 0x080)")
        assert std.max_torque_permille == 700 and std.master_heartbeat_ms == 0  # nothing written
        with pytest.raises(ConfigError, match=r"^node 5: has no SYNC COB-ID object 0x1005; "
                           r"the fd_packed layout needs 0x1005 = 0x00000110"):
            configure_drives(bus, [5], sync_cob_id=0x110)
    finally:
        bus.shutdown()
        srv.close()


def test_sync_cob_id_bits_30_and_29_are_refused_bit_31_is_not() -> None:
    from hil.fieldbus.master import sync_cob_id_problem

    assert sync_cob_id_problem(1, 0x110, 0x110) is None
    assert sync_cob_id_problem(1, 0x8000_0110, 0x110) is None  # bit 31: don't care (CiA 301)
    gen = sync_cob_id_problem(1, 0x4000_0110, 0x110)
    assert gen is not None and "0x1005 = 0x40000110 (bit 30: it generates SYNC)" in gen
    ext = sync_cob_id_problem(1, 0x2000_0110, 0x110)
    assert ext is not None and "(bit 29: a 29-bit ID)" in ext


# --- every set-up abort names node, step, object (index:sub, EDS name) and the abort text ----


def test_a_pdo_read_back_and_remap_abort_name_step_object_eds_name_and_abort_text(
        channel: str) -> None:
    """TPDO1's mapped object 2 aborts its upload (0x08000020); the drive is read-only, so the
    remap that follows is refused at its first write. Both aborts are named in full."""
    d = _PdoDrive(channel, (), {})

    def on_read(index: int, subindex: int, od: Any) -> None:
        if (index, subindex) == (0x1A00, 2):
            raise SdoAbortedError(0x0800_0020)
    d.node.add_read_callback(on_read)
    try:
        with pytest.raises(ConfigError) as info:
            ensure_pdo_config(d.remote, pdo_objects(9))
        assert str(info.value) == (
            "node 9: its PDO configuration does not match the layout and it refused to be "
            "remapped (node 9: remap the PDOs (CiA 301 sequence): SDO transfer of 0x1800:1 "
            "(TPDO1 communication parameter: COB-ID) aborted by the drive with code 0x06010002 "
            "(Attempt to write a read only object)); its PDO configuration could not be read "
            "first, so it was not restored. Differences: 0x1A00:2 TPDO1 mapped object 2 cannot "
            "be read: read back the PDO configuration: SDO transfer of 0x1A00:2 (TPDO1 mapping "
            "parameter: Mapped object 2) aborted by the drive with code 0x08000020 (Data cannot "
            "be transferred or stored to the application); the layout needs 0x60640020. "
            "Configure the drive's PDOs to the layout (docs/fieldbus.md, 'PDO configuration') "
            "or pick the layout that matches the drive")
        assert d.writes == []
    finally:
        d.close()


def test_a_refused_restore_names_the_object_eds_name_and_abort_text(channel: str) -> None:
    """The remap is refused part-way (0x1A00:3 = 0x6077 cannot be mapped, with the mapping
    emptied), and so is the write-back of its previous count (3 entries): the failure of the
    restore is named in full too."""
    preset = {(0x1A00, 3): _u32(0x6078_0010)}
    d = _PdoDrive(channel, ALL_PDOS, preset,
                  refuse=((0x1A00, 3, 0x6077_0010), (0x1A00, 0, 3)))
    try:
        with pytest.raises(ConfigError) as info:
            ensure_pdo_config(d.remote, pdo_objects(9))
        remap = ("SDO transfer of 0x1A00:3 (TPDO1 mapping parameter: Mapped object 3) aborted by "
                 "the drive with code 0x06040041 (Object cannot be mapped to the PDO)")
        restore = ("SDO transfer of 0x1A00:0 (TPDO1 mapping parameter: Number of mapped "
                   "objects) aborted by the drive with code 0x06040041 (Object cannot be mapped "
                   "to the PDO)")
        msg = str(info.value)
        assert f"(node 9: remap the PDOs (CiA 301 sequence): {remap}); " in msg
        assert (f"; write back the previous PDO configuration failed too ({restore}): NMT reset "
                "node restores the drive's stored values. Differences: 0x1A00:3 TPDO1") in msg
        assert d.writes[-1] == (0x1800, 1, 0x189)  # the COB-ID comes back in any case
    finally:
        d.close()


def test_a_read_drive_info_abort_names_step_object_eds_name_and_abort_text(channel: str) -> None:
    d = EmulatedDrive(DriveConfig(node_id=2))

    def on_read(index: int, subindex: int, od: Any) -> None:
        if index == 0x6076:
            raise SdoAbortedError(0x0800_0000)
    d._node.add_read_callback(on_read)
    assert _set_up_refusal(channel, d) == (
        "node 2: read identity 0x1018, torque scaling, factor group, polarity 0x607E, 0x1016: "
        "SDO transfer of 0x6076:0 (Motor rated torque) aborted by the drive with code "
        "0x08000000 (General error)")


class _ModeStuckDrive(EmulatedDrive):
    """Takes 0x6060 = 10 but keeps reporting another mode in 0x6061."""

    def _on_sdo_read(self, index: int, subindex: int, od: Any) -> int | None:
        if index == 0x6061:
            return 8  # cyclic synchronous position
        return super()._on_sdo_read(index, subindex, od)


def test_a_drive_whose_0x6061_does_not_read_back_10_is_refused(channel: str) -> None:
    d = _ModeStuckDrive(DriveConfig(node_id=3))
    assert _set_up_refusal(channel, d) == (
        "node 3: read modes of operation display 0x6061: 0x6061 reads 8 after writing "
        "0x6060 = 10 (CST): the drive did not switch to cyclic synchronous torque, the only "
        "mode the controller commands (check 0x6502 bit 9 and the drive's mode settings)")
    assert d.mode == 10  # the write was taken; only the read-back differs
