"""Drive-side communication-fault reactions: RPDO timeout, SYNC timeout, master heartbeat
loss (0x1016 consumer), bad SYNC length / counter, and the CiA 402 fault-reset procedure."""

from __future__ import annotations

import struct
from collections import deque

import can

from hil.fieldbus import pdo
from hil.fieldbus.cia402 import State as S
from hil.fieldbus.drive import (
    EMCY_SYNC_TIMEOUT,
    DriveConfig,
    DriveHost,
    EmulatedDrive,
    JointSample,
    consumer_heartbeat_entry,
)
from hil.transport.faults import FaultPlan, FaultRule, FaultyBus

MS = 1_000_000
MASTER = 0x7F


def operational(cfg: DriveConfig) -> EmulatedDrive:
    d = EmulatedDrive(cfg)
    d.start()
    d.on_frame(pdo.encode_nmt(pdo.NMT_START, 0))
    d.mode = 10
    return d


def step(d: EmulatedDrive, cw: int, tq: int, now_ns: int) -> tuple[int, list[can.Message]]:
    out = d.tick(now_ns)
    out += d.on_frame(pdo.encode_rpdo1(d.node_id, cw, tq))
    return d.latch(), out + d.sample(JointSample(0, 0))


def emcys(frames: list[can.Message]) -> list[pdo.Emcy]:
    return [pdo.decode_emcy(m) for m in frames if m.arbitration_id & 0x780 == 0x080
            and m.arbitration_id != 0x080]


def enable(d: EmulatedDrive, t0_ns: int = 0) -> None:
    for i, cw in enumerate((0x06, 0x0F)):
        step(d, cw, 0, t0_ns + i * MS)
    assert d.state == S.OPERATION_ENABLED


def reset(d: EmulatedDrive, now_ns: int) -> list[can.Message]:
    out = step(d, 0x00, 0, now_ns)[1]
    return out + step(d, 0x80, 0, now_ns + MS)[1]


def test_rpdo_timeout_through_a_faulty_bus() -> None:
    """RPDOs of node 3 dropped from cycle 5 on: EMCY 0x8250 after 3 SYNCs, torque off."""
    class Sink(can.BusABC):
        def __init__(self) -> None:
            self.q: deque[can.Message] = deque()
            super().__init__(channel="sink")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self.q.append(msg)

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            return None, False

    sink = Sink()
    bus = FaultyBus(sink, FaultPlan(rules=(FaultRule("drop", ids=(0x203,), start_cycle=5),)))
    d = operational(DriveConfig(node_id=3, rpdo_timeout_syncs=3))
    torques, codes = [], []
    for k in range(12):
        bus.send(pdo.encode_rpdo1(3, 0x06 if k == 0 else 0x0F, 200))
        bus.send(pdo.encode_sync())
        while sink.q:
            m = sink.q.popleft()
            if m.arbitration_id == pdo.SYNC_ID:
                torques.append(d.latch())
                codes += [e.error_code for e in emcys(d.sample(JointSample(0, 0)))]
            else:
                d.on_frame(m)
    # SYNC k opens cycle k+1: RPDOs of cycles >= 5 (k >= 4) are lost; 3 SYNCs hold the last
    # value, the 4th without RPDO faults.
    assert torques == [0, 200, 200, 200, 200, 200, 200, 0, 0, 0, 0, 0]
    assert codes == [0x8250] and d.state == S.FAULT
    bus.shutdown()


def test_sync_timeout_faults_on_the_callers_clock() -> None:
    d = operational(DriveConfig(node_id=2, sync_timeout_ms=5))
    enable(d)
    assert step(d, 0x0F, 300, 2 * MS)[0] == 300  # last SYNC at t = 2 ms
    assert d.next_deadline_ns() == 7 * MS + 1
    assert d.tick(7 * MS) == []  # exactly the limit: still fine
    frames = d.tick(7 * MS + 1)
    (e,) = emcys(frames)
    assert (e.error_code, e.vendor[:1]) == (EMCY_SYNC_TIMEOUT, b"\x01") and EMCY_SYNC_TIMEOUT == 0x8100
    assert d.state == S.FAULT_REACTION_ACTIVE and d.applied_torque_permille == 0
    assert d.fault_log == [(7 * MS + 1, 0x8100)]
    torque, _ = step(d, 0x0F, 300, 8 * MS)  # SYNCs come back: still no torque
    assert torque == 0 and d.state == S.FAULT
    out = reset(d, 9 * MS)
    assert d.state == S.SWITCH_ON_DISABLED and [x.error_code for x in emcys(out)] == [0]
    assert d.error_code == 0


def test_sync_timeout_not_armed_before_first_sync_and_off_outside_operation() -> None:
    d = operational(DriveConfig(node_id=2, sync_timeout_ms=5))
    d.tick(10_000 * MS)
    assert d.fault_log == [] and not d.sync_lost
    d.latch(now_ns=10_000 * MS)  # armed, but not OPERATION ENABLED: no fault
    d.tick(20_000 * MS)
    assert d.state == S.SWITCH_ON_DISABLED and d.sync_lost and d.fault_log == []


def test_master_heartbeat_loss_faults_with_0x8130_and_blocks_reset() -> None:
    d = operational(DriveConfig(node_id=4, master_node_id=MASTER, master_heartbeat_ms=50))
    d.tick(1_000 * MS)
    assert d.fault_log == []  # not armed before the first heartbeat (CiA 301)
    enable(d, 1_000 * MS)
    hb = pdo.encode_heartbeat(MASTER, pdo.HB_OPERATIONAL)
    d.on_frame(hb, now_ns=1_010 * MS)
    d.on_frame(pdo.encode_heartbeat(0x7E, pdo.HB_OPERATIONAL), now_ns=1_055 * MS)  # other node
    d.tick(1_060 * MS)  # exactly 50 ms after the last heartbeat: still fine
    assert d.fault_log == []
    assert d.next_deadline_ns() is not None
    frames = d.tick(1_060 * MS + 1)
    assert [e.error_code for e in emcys(frames)] == [0x8130]
    assert d.master_heartbeat_lost and d.state == S.FAULT_REACTION_ACTIVE
    assert step(d, 0x0F, 500, 1_061 * MS)[0] == 0
    reset(d, 1_062 * MS)  # refused: the master is still silent
    assert d.state == S.FAULT
    d.on_frame(hb, now_ns=1_070 * MS)  # master back
    assert not d.master_heartbeat_lost
    step(d, 0x00, 0, 1_071 * MS)
    step(d, 0x80, 0, 1_072 * MS)
    assert d.state == S.SWITCH_ON_DISABLED


def test_heartbeat_consumer_via_sdo_0x1016_and_host_routing() -> None:
    d = operational(DriveConfig(node_id=5))
    host = DriveHost([d])
    value = consumer_heartbeat_entry(MASTER, 20)
    assert value == 0x007F0014
    req = can.Message(arbitration_id=0x605, is_extended_id=False,
                      data=struct.pack("<BHBI", 0x23, 0x1016, 1, value))
    (resp,) = host.on_frame(req)
    assert resp.arbitration_id == 0x585 and resp.data[0] == 0x60  # download confirmed
    up = can.Message(arbitration_id=0x605, is_extended_id=False,
                     data=struct.pack("<BHBI", 0x40, 0x1016, 1, 0))
    (resp,) = host.on_frame(up)
    assert struct.unpack("<I", bytes(resp.data[4:]))[0] == value
    assert (d.master_node_id, d.master_heartbeat_ms) == (MASTER, 20)
    host.tick(0)
    host.on_frame(pdo.encode_heartbeat(MASTER, pdo.HB_OPERATIONAL), now_ns=0)
    assert host.next_deadline_ns() == 20 * MS + 1  # before the next own heartbeat (100 ms)
    out = host.tick(21 * MS)
    assert 0x8130 in [e.error_code for e in emcys(out)]
    bad = can.Message(arbitration_id=0x605, is_extended_id=False,
                      data=struct.pack("<BHBI", 0x23, 0x1016, 1, consumer_heartbeat_entry(5, 20)))
    (resp,) = host.on_frame(bad)
    assert resp.data[0] == 0x80  # abort: a drive cannot consume its own heartbeat


def test_check_sync_length_and_counter() -> None:
    d = operational(DriveConfig(node_id=6))
    host = DriveHost([d])
    ok, out = host.check_sync(can.Message(arbitration_id=0x080, data=b"\x01\x02",
                                          is_extended_id=False))
    assert not ok and [e.error_code for e in emcys(out)] == [0x8240] and d.bad_syncs == 1
    for c in (1, 2, 3, 5, 6, 240, 1):
        assert host.check_sync(pdo.encode_sync(c)) == (True, [])
    assert d.sync_counter_gaps == 2  # 3 -> 5 and 6 -> 240
    assert host.check_sync(pdo.encode_rpdo1(6, 0, 0)) == (True, [])  # not a SYNC: untouched
