"""Test helper: a second CiA 402 slave, written from CiA 301 / CiA 402, not from hil's emulator.

Each `IndependentSlave` is a python canopen `LocalNode` on its own minimal EDS
(tests/data/cia402_independent.eds: no 0x1016, no factor group, a 3-entry RPDO1, dynamic
mapping) with what CiA 301 / 402 ask of a servo drive in cyclic synchronous torque mode,
implemented here without importing hil.fieldbus:

- NMT (CiA 301 7.2.8): reset node / communication -> boot-up frame (0x700 + id, 0x00) and
  PRE-OPERATIONAL; start -> OPERATIONAL; stop; enter pre-operational. Heartbeat producer on
  0x1017 from a timer thread (canopen's LocalNode sends no boot-up on an NMT reset and
  starts its heartbeat only on its own commands, so this class does both).
- PDOs (CiA 301 7.2.2): an RPDO is decoded through the mapping the master wrote (0x1600),
  latched, and applied at the next SYNC (transmission type 1..240); each valid TPDO
  (0x1800/0x1801, bit 31 clear) is built from its mapping (0x1A00/0x1A01) at SYNC.
- The CiA 402 state machine (CiA 402-2, figure "state machine"): controlword commands
  shutdown (xxxx x110), switch on (xxxx 0111), enable operation (xxxx 1111), disable
  voltage (xxxx xx0x), quick stop (xxxx x01x), fault reset (bit 7 rising edge); the
  statusword of each state. Torque (0x6071, clamped at +-0x6072) is applied only in
  Operation enabled with 0x6061 = 10; the "arm" does not move (position is fixed).

`IndependentBusServer` serves a set of slaves on one python-can bus (virtual, socketcan,
Zenoh ...) through a canopen Network with its Notifier; an optional F/T responder answers
the ATI request frame on that bus.
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import can
import canopen

EDS = Path(__file__).resolve().parent / "data" / "cia402_independent.eds"

# Statusword values (mask 0x6F) and the states of CiA 402.
SW_SWITCH_ON_DISABLED = 0x0040
SW_READY = 0x0021
SW_SWITCHED_ON = 0x0023
SW_OPERATION_ENABLED = 0x0027
SW_FAULT = 0x0008
_SIZES = {8: "b", 16: "h", 32: "i"}
_UNSIGNED = {0x6040, 0x6041, 0x603F}


class IndependentSlave:
    def __init__(self, node_id: int, *, rated_torque_mnm: int, position: int = 0) -> None:
        self.node_id = node_id
        self.node = canopen.LocalNode(node_id, str(EDS))
        self.node.data_store.setdefault(0x6076, {})[0] = struct.pack("<I", rated_torque_mnm)
        self.position = position
        self.nmt_state = 0x00  # boot-up / initialising
        self.sw = SW_SWITCH_ON_DISABLED
        self.cw = 0
        self._prev_cw = 0
        self._rx: dict[int, int] = {}  # values of the last RPDO, latched at SYNC
        self.applied_torque = 0
        self.peak_torque = 0  # largest |torque| applied in Operation enabled
        self.mode = 0
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)

    def _read(self, index: int, subindex: int, od: object) -> int | None:
        return {0x6041: self.sw, 0x6061: self.mode, 0x6064: self.position,
                0x6077: self.applied_torque, 0x606C: 0, 0x603F: 0, 0x6040: self.cw}.get(index)

    def _write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index == 0x6060:
            value = struct.unpack("<b", data[:1])[0]
            if value not in (0, 10):  # CST only
                raise canopen.SdoAbortedError(0x06090030)
            self.mode = value

    def _u(self, index: int, sub: int) -> int:
        return int.from_bytes(self.node.get_data(index, sub), "little")

    # --- NMT ---------------------------------------------------------------------------

    def on_nmt(self, cmd: int, target: int, send: Callable[[can.Message], None]) -> None:
        if target not in (0, self.node_id):
            return
        if cmd in (0x81, 0x82):  # reset node / reset communication
            if cmd == 0x81:
                self.sw, self.mode, self.cw = SW_SWITCH_ON_DISABLED, 0, 0
            self.nmt_state = 0x7F
            send(can.Message(arbitration_id=0x700 + self.node_id, data=[0], is_extended_id=False))
        elif cmd == 0x01:
            self.nmt_state = 0x05
        elif cmd == 0x02:
            self.nmt_state = 0x04
        elif cmd == 0x80:
            self.nmt_state = 0x7F
        if self.nmt_state != 0x05:
            self.applied_torque = 0

    # --- PDO -------------------------------------------------------------------------

    def _mapping(self, index: int) -> list[tuple[int, int]]:
        """(object index, bits) of a PDO mapping object, as the master left it."""
        return [((v := self._u(index, i)) >> 16, v & 0xFF) for i in range(1, self._u(index, 0) + 1)]

    def on_rpdo(self, data: bytes) -> None:
        if self.nmt_state != 0x05 or self._u(0x1400, 1) & 0x8000_0000:
            return
        offset = 0
        for index, bits in self._mapping(0x1600):
            n = bits // 8
            fmt = _SIZES[bits].upper() if index in _UNSIGNED else _SIZES[bits]
            if offset + n > len(data):
                return  # too short: CiA 301 says EMCY 0x8210; not needed here
            self._rx[index] = struct.unpack_from("<" + fmt, data, offset)[0]
            offset += n

    def on_sync(self) -> list[can.Message]:
        if self.nmt_state != 0x05:
            return []
        if 0x6040 in self._rx:
            self._state_machine(self._rx[0x6040])
        if 0x6060 in self._rx and self._rx[0x6060] in (0, 10):
            self.mode = self._rx[0x6060]
        limit = self._u(0x6072, 0)
        torque = max(-limit, min(limit, self._rx.get(0x6071, 0)))
        enabled = self.sw & 0x6F == SW_OPERATION_ENABLED and self.mode == 10
        self.applied_torque = torque if enabled else 0
        self.peak_torque = max(self.peak_torque, abs(self.applied_torque))
        out = []
        for comm, mapping in ((0x1800, 0x1A00), (0x1801, 0x1A01)):
            cob = self._u(comm, 1)
            if cob & 0x8000_0000 or not 1 <= self._u(comm, 2) <= 240:
                continue
            data = b"".join(int(self._read(i, 0, None) or 0).to_bytes(b // 8, "little", signed=i not in _UNSIGNED)
                            for i, b in self._mapping(mapping))
            out.append(can.Message(arbitration_id=cob & 0x7FF, data=data, is_extended_id=False))
        return out

    def _state_machine(self, cw: int) -> None:
        state = self.sw & 0x6F
        rising_reset = cw & 0x80 and not self._prev_cw & 0x80
        self._prev_cw = cw
        self.cw = cw
        if self.sw & 0x4F == SW_FAULT:
            if rising_reset:
                self.sw = SW_SWITCH_ON_DISABLED
            return
        if cw & 0x02 == 0 or cw & 0x06 == 0x02:  # disable voltage
            self.sw = SW_SWITCH_ON_DISABLED
        elif cw & 0x87 == 0x06:  # shutdown
            self.sw = SW_READY
        elif cw & 0x8F == 0x07 and state in (SW_READY, SW_OPERATION_ENABLED):  # switch on
            self.sw = SW_SWITCHED_ON
        elif cw & 0x8F == 0x0F:  # enable operation (from ready: switch on first)
            self.sw = SW_SWITCHED_ON if state == SW_READY else (
                SW_OPERATION_ENABLED if state in (SW_SWITCHED_ON, SW_OPERATION_ENABLED) else self.sw)


class IndependentBusServer:
    """Slaves (and optionally the F/T responder) on one bus, in canopen's Notifier thread."""

    def __init__(self, bus: can.BusABC, slaves: Sequence[IndependentSlave], *,
                 ft_base_id: int | None = None) -> None:
        self.bus = bus
        self.slaves = list(slaves)
        self.network = canopen.Network(bus)
        self.network.notifier = can.Notifier(bus, self.network.listeners, 0.05)
        for s in self.slaves:
            self.network.add_node(s.node)
            self.network.subscribe(0x200 + s.node_id, self._rpdo_of(s))
        self.network.subscribe(0x000, self._nmt)
        self.network.subscribe(0x080, self._sync)
        self.ft_base_id = ft_base_id
        self.ft_counter = 0
        if ft_base_id is not None:
            self.network.subscribe(ft_base_id, self._ft_request)
        self._stop = threading.Event()
        self._hb = threading.Thread(target=self._heartbeats, daemon=True)
        self._hb.start()
        for s in self.slaves:  # power on
            s.on_nmt(0x81, s.node_id, self.bus.send)

    @staticmethod
    def _rpdo_of(slave: IndependentSlave) -> Callable[[int, bytearray, float], None]:
        def on_rpdo(_can_id: int, data: bytearray, _ts: float) -> None:
            slave.on_rpdo(bytes(data))
        return on_rpdo

    def _nmt(self, _can_id: int, data: bytearray, _ts: float) -> None:
        if len(data) == 2:
            for s in self.slaves:
                s.on_nmt(data[0], data[1], self.bus.send)

    def _sync(self, _can_id: int, _data: bytearray, _ts: float) -> None:
        self.ft_counter = (self.ft_counter + 1) & 0xFFFF
        for s in self.slaves:
            for m in s.on_sync():
                self.bus.send(m)

    def _ft_request(self, _can_id: int, data: bytearray, _ts: float) -> None:
        if data[:1] != b"\x01":
            return
        # ATI Net F/T layout: base+5 Fx Tx Fy Ty, base+6 Fz Tz status counter, big-endian.
        base = self.ft_base_id
        assert base is not None
        self.bus.send(can.Message(arbitration_id=base + 5, data=bytes(8), is_extended_id=False))
        self.bus.send(can.Message(arbitration_id=base + 6, is_extended_id=False,
                                  data=struct.pack(">hhHH", 0, 0, 0, self.ft_counter)))

    def _heartbeats(self) -> None:
        while not self._stop.wait(0.05):
            for s in self.slaves:
                if s.nmt_state != 0x00 and s._u(0x1017, 0):
                    self.bus.send(can.Message(arbitration_id=0x700 + s.node_id,
                                              data=[s.nmt_state], is_extended_id=False))

    def close(self) -> None:
        self._stop.set()
        self._hb.join(1.0)
        if self.network.notifier is not None:
            self.network.notifier.stop(0.5)
