"""Hand-packed cyclic CANopen frames (the fast path) and the NMT/heartbeat/EMCY frames.

The cyclic path does not go through canopen's PDO machinery (measured 3-4x slower, see
docs/design.md, Fieldbus): each frame is one precompiled `struct.Struct`, little-endian as CANopen
requires. Layouts (byte offsets are the PDO mapping objects of `hil/data/cia402_drive.eds`):

- SYNC 0x080: empty, or 1-byte counter 1..240 (CiA 301 0x1019)
- RPDO1 0x200+id, 4 B: controlword 0x6040 u16, target torque 0x6071 i16 (per-mille of 0x6076)
- TPDO1 0x180+id, 8 B: statusword 0x6041 u16, position actual 0x6064 i32 (counts),
  torque actual 0x6077 i16 (per-mille)
- TPDO2 0x280+id, 7 B: velocity actual 0x606C i32 (counts/s), error code 0x603F u16,
  modes of operation display 0x6061 i8
- heartbeat 0x700+id, 1 B NMT state; EMCY 0x080+id, 8 B: error code u16, error register
  0x1001 u8, 5 vendor bytes; NMT 0x000, 2 B: command, node id (0 = all)
- CAN FD packed (not CiA 301; a documented project profile): one broadcast command frame
  `FD_COMMAND_ID` with 4 B per joint slot (controlword u16, target torque i16), padded to
  a valid FD length, which also acts as SYNC; per-node FD TPDO 0x180+id, 12 B: statusword
  u16, position i32, velocity i32, torque actual i16.

Every decoder checks ID, frame type and length and raises `FrameError` (nothing else) on
a malformed frame; encoders raise `FrameError` for out-of-range values.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import can

from hil.errors import FrameError

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700
FD_COMMAND_ID = 0x110  # unused by the CiA 301 predefined connection set (0x101..0x17F)

# NMT command specifiers (CiA 301) and heartbeat states.
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_COMMANDS = (NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION)
HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F
HB_STATES = (HB_BOOTUP, HB_STOPPED, HB_OPERATIONAL, HB_PRE_OPERATIONAL)

# CiA 301 / CiA 402 error codes used by the drive emulator.
EMCY_NO_ERROR = 0x0000
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_SYNC_LENGTH = 0x8240
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

_U8 = struct.Struct("<B")
_NMT = struct.Struct("<BB")
RPDO1 = struct.Struct("<Hh")
TPDO1 = struct.Struct("<Hih")
TPDO2 = struct.Struct("<iHb")
EMCY = struct.Struct("<HB5s")
FD_SLOT = struct.Struct("<Hh")
FD_TPDO = struct.Struct("<Hiih")

RPDO1_LEN = RPDO1.size  # 4
TPDO1_LEN = TPDO1.size  # 8
TPDO2_LEN = TPDO2.size  # 7
FD_TPDO_LEN = FD_TPDO.size  # 12


def fd_length(n: int) -> int:
    """Smallest valid CAN FD payload length holding `n` bytes."""
    if 0 <= n <= 64:
        return _FD_LENGTH_OF[n]
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise FrameError(f"{n} bytes do not fit one CAN FD frame (max 64); split the frame")


# fd_length(n) for n = 0..64, looked up on the cyclic path (every frame sent or checked).
_FD_LENGTH_OF = tuple(next(length for length in FD_LENGTHS if length >= n) for n in range(65))


def _check_node(node_id: int) -> None:
    if not 1 <= node_id <= 127:
        raise FrameError(f"CANopen node id {node_id} out of range 1..127")


def _node_of(msg: can.Message, base: int, length: int, what: str) -> int:
    """Validate a per-node frame's ID, type and length; returns the node id."""
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        raise FrameError(f"{what}: expected a standard data frame, got id 0x{msg.arbitration_id:X}")
    node = msg.arbitration_id - base
    if not 1 <= node <= 127:
        raise FrameError(f"{what}: id 0x{msg.arbitration_id:03X} is not 0x{base:03X}+node")
    if len(msg.data) != length:
        raise FrameError(
            f"{what} 0x{msg.arbitration_id:03X}: length {len(msg.data)}, expected {length}"
        )
    return node


def _msg(can_id: int, data: bytes, is_fd: bool = False) -> can.Message:
    return can.Message(
        arbitration_id=can_id, data=data, is_extended_id=False, is_fd=is_fd, bitrate_switch=is_fd
    )


# --- SYNC --------------------------------------------------------------------------------


def encode_sync(counter: int | None = None) -> can.Message:
    if counter is None:
        return _msg(SYNC_ID, b"")
    if not 1 <= counter <= 240:
        raise FrameError(f"SYNC counter {counter} out of range 1..240")
    return _msg(SYNC_ID, _U8.pack(counter))


def decode_sync(msg: can.Message) -> int | None:
    """The SYNC counter, or None for a counter-less SYNC."""
    if msg.arbitration_id != SYNC_ID or msg.is_extended_id or msg.is_remote_frame:
        raise FrameError(f"SYNC: id 0x{msg.arbitration_id:X} is not 0x080")
    n = len(msg.data)
    if n == 0:
        return None
    if n == 1:
        c = msg.data[0]
        if 1 <= c <= 240:
            return int(c)
        raise FrameError(f"SYNC counter {c} out of range 1..240")
    raise FrameError(f"SYNC: length {n}, expected 0 or 1 (EMCY 0x8240 on a real drive)")


# --- RPDO1 / TPDO1 / TPDO2 ---------------------------------------------------------------


def encode_rpdo1(node_id: int, controlword: int, torque_permille: int) -> can.Message:
    _check_node(node_id)
    try:
        return _msg(RPDO1_BASE + node_id, RPDO1.pack(controlword, torque_permille))
    except struct.error as exc:
        raise FrameError(f"RPDO1 node {node_id}: value out of range ({exc})") from None


def decode_rpdo1(msg: can.Message) -> tuple[int, int, int]:
    """(node_id, controlword, target torque per-mille)."""
    node = _node_of(msg, RPDO1_BASE, RPDO1_LEN, "RPDO1")
    cw, tq = RPDO1.unpack(msg.data)
    return node, cw, tq


def encode_tpdo1(
    node_id: int, statusword: int, position_counts: int, torque_permille: int
) -> can.Message:
    _check_node(node_id)
    try:
        data = TPDO1.pack(statusword, position_counts, torque_permille)
    except struct.error as exc:
        raise FrameError(f"TPDO1 node {node_id}: value out of range ({exc})") from None
    return _msg(TPDO1_BASE + node_id, data)


def decode_tpdo1(msg: can.Message) -> tuple[int, int, int, int]:
    """(node_id, statusword, position actual counts, torque actual per-mille)."""
    node = _node_of(msg, TPDO1_BASE, TPDO1_LEN, "TPDO1")
    sw, pos, tq = TPDO1.unpack(msg.data)
    return node, sw, pos, tq


def encode_tpdo2(
    node_id: int, velocity_counts_s: int, error_code: int = 0, mode_display: int = 10
) -> can.Message:
    _check_node(node_id)
    try:
        data = TPDO2.pack(velocity_counts_s, error_code, mode_display)
    except struct.error as exc:
        raise FrameError(f"TPDO2 node {node_id}: value out of range ({exc})") from None
    return _msg(TPDO2_BASE + node_id, data)


def decode_tpdo2(msg: can.Message) -> tuple[int, int, int, int]:
    """(node_id, velocity actual counts/s, error code 0x603F, modes of operation display)."""
    node = _node_of(msg, TPDO2_BASE, TPDO2_LEN, "TPDO2")
    vel, err, mode = TPDO2.unpack(msg.data)
    return node, vel, err, mode


# --- heartbeat, EMCY, NMT ----------------------------------------------------------------


def encode_heartbeat(node_id: int, state: int) -> can.Message:
    _check_node(node_id)
    if state not in HB_STATES:
        raise FrameError(f"heartbeat state 0x{state:X} is not a CiA 301 NMT state")
    return _msg(HEARTBEAT_BASE + node_id, _U8.pack(state))


def decode_heartbeat(msg: can.Message) -> tuple[int, int]:
    """(node_id, NMT state: 0 boot-up, 4 stopped, 5 operational, 0x7F pre-operational)."""
    node = _node_of(msg, HEARTBEAT_BASE, 1, "heartbeat")
    state = msg.data[0] & 0x7F  # bit 7 is the node-guarding toggle bit
    if state not in HB_STATES:
        raise FrameError(f"heartbeat node {node}: state 0x{state:X} unknown")
    return node, state


@dataclass(frozen=True)
class Emcy:
    node_id: int
    error_code: int
    error_register: int
    vendor: bytes


def encode_emcy(
    node_id: int, error_code: int, error_register: int, vendor: bytes = b""
) -> can.Message:
    _check_node(node_id)
    if len(vendor) > 5:
        raise FrameError(f"EMCY node {node_id}: {len(vendor)} vendor bytes, max 5")
    try:
        data = EMCY.pack(error_code, error_register, vendor)
    except struct.error as exc:
        raise FrameError(f"EMCY node {node_id}: value out of range ({exc})") from None
    return _msg(EMCY_BASE + node_id, data)


def decode_emcy(msg: can.Message) -> Emcy:
    node = _node_of(msg, EMCY_BASE, 8, "EMCY")
    code, reg, vendor = EMCY.unpack(msg.data)
    return Emcy(node, code, reg, vendor)


def encode_nmt(command: int, node_id: int = 0) -> can.Message:
    if command not in NMT_COMMANDS:
        raise FrameError(f"NMT command 0x{command:X} unknown")
    if not 0 <= node_id <= 127:
        raise FrameError(f"NMT node id {node_id} out of range 0..127 (0 = all)")
    return _msg(NMT_ID, _NMT.pack(command, node_id))


def decode_nmt(msg: can.Message) -> tuple[int, int]:
    """(command specifier, node id; 0 addresses every node)."""
    if msg.arbitration_id != NMT_ID or msg.is_extended_id or msg.is_remote_frame:
        raise FrameError(f"NMT: id 0x{msg.arbitration_id:X} is not 0x000")
    if len(msg.data) != 2:
        raise FrameError(f"NMT: length {len(msg.data)}, expected 2")
    cmd, node = _NMT.unpack(msg.data)
    if cmd not in NMT_COMMANDS or node > 127:
        raise FrameError(f"NMT: command 0x{cmd:X} node {node} invalid")
    return cmd, node


# --- CAN FD packed profile ---------------------------------------------------------------


def fd_command_length(n_slots: int) -> int:
    return fd_length(FD_SLOT.size * n_slots)


def encode_fd_command(slots: Sequence[tuple[int, int]], can_id: int = FD_COMMAND_ID) -> can.Message:
    """One broadcast FD frame: (controlword, target torque per-mille) per joint slot."""
    n = len(slots)
    length = fd_command_length(n)
    buf = bytearray(length)
    try:
        for i, (cw, tq) in enumerate(slots):
            FD_SLOT.pack_into(buf, 4 * i, cw, tq)
    except struct.error as exc:
        raise FrameError(f"FD command: value out of range ({exc})") from None
    return _msg(can_id, bytes(buf), is_fd=True)


def decode_fd_command(
    msg: can.Message, n_slots: int, can_id: int = FD_COMMAND_ID
) -> list[tuple[int, int]]:
    if msg.arbitration_id != can_id or msg.is_extended_id or msg.is_remote_frame:
        raise FrameError(f"FD command: id 0x{msg.arbitration_id:X}, expected 0x{can_id:X}")
    expected = fd_command_length(n_slots)
    if len(msg.data) != expected:
        raise FrameError(f"FD command: length {len(msg.data)}, expected {expected}")
    data = msg.data
    return [FD_SLOT.unpack_from(data, 4 * i) for i in range(n_slots)]


def decode_fd_command_slot(msg: can.Message, slot: int, n_slots: int) -> tuple[int, int]:
    """One drive's (controlword, torque) from the broadcast frame, without decoding the rest."""
    if len(msg.data) != fd_command_length(n_slots) or not 0 <= slot < n_slots:
        raise FrameError(f"FD command: length {len(msg.data)} / slot {slot} of {n_slots} invalid")
    cw, tq = FD_SLOT.unpack_from(msg.data, 4 * slot)
    return cw, tq


def encode_fd_tpdo(
    node_id: int,
    statusword: int,
    position_counts: int,
    velocity_counts_s: int,
    torque_permille: int,
) -> can.Message:
    _check_node(node_id)
    try:
        data = FD_TPDO.pack(statusword, position_counts, velocity_counts_s, torque_permille)
    except struct.error as exc:
        raise FrameError(f"FD TPDO node {node_id}: value out of range ({exc})") from None
    return _msg(TPDO1_BASE + node_id, data, is_fd=True)


def decode_fd_tpdo(msg: can.Message) -> tuple[int, int, int, int, int]:
    """(node_id, statusword, position counts, velocity counts/s, torque per-mille)."""
    node = _node_of(msg, TPDO1_BASE, FD_TPDO_LEN, "FD TPDO")
    sw, pos, vel, tq = FD_TPDO.unpack(msg.data)
    return node, sw, pos, vel, tq
