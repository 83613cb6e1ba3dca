"""The PDO configuration a bus layout's cyclic frames need from each drive, as CiA 301 objects.

The cyclic path packs and unpacks frames by hand (`hil.fieldbus.pdo`), so a drive must send
and take exactly those bytes. On a real drive that is its PDO configuration: communication
parameters (0x1400 / 0x1800: COB-ID, bit 31 = PDO not valid; transmission type 1 = on every
SYNC) and mapping (0x1600 / 0x1A00: sub 0 = number of entries, then (index << 16 | sub << 8
| bits) each). `pdo_objects` lists the values one drive needs on one layout:
- classical: RPDO1 0x200+id <- controlword, target torque; TPDO1 0x180+id -> statusword,
  position actual, torque actual; TPDO2 0x280+id -> velocity actual, error code, mode
  display, or TPDO2 not valid when the layout has no velocity TPDO;
- CAN FD packed: RPDO1 is the broadcast command frame (`fd_command_id`): the other slots
  and the padding are mapped to dummy UNSIGNED16 entries (object 0x0006, CiA 301 7.4.7.1),
  so the drive takes its 4 bytes at offset 4 x slot and its mapping is as long as the
  frame (a drive may answer a longer RPDO than mapped with EMCY 0x8220); TPDO1 ->
  statusword, position, velocity, torque actual (12 bytes); TPDO2 not valid. The command
  frame also stands in for SYNC, which a standard drive does not do (its SYNC COB-ID 0x1005
  would have to be the same frame; the master checks it, `master.sync_cob_id_problem`):
  the profile is the project's own.
The master checks these over SDO before it enables a drive (`hil.fieldbus.master`); the
emulated drive serves the same values (`hil.fieldbus.drive`), so both sides come from
this one list.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.errors import ConfigError
from hil.fieldbus import pdo

COB_ID_INVALID = 0x8000_0000  # bit 31 of a PDO COB-ID: the PDO does not exist / is off
TRANSMISSION_SYNC = 1  # synchronous, every SYNC (RPDO: actuate at the next SYNC)
DUMMY_U16 = 0x0006_0010  # dummy mapping entry: skip 16 bits

CONTROLWORD = 0x6040_0010
TARGET_TORQUE = 0x6071_0010
STATUSWORD = 0x6041_0010
POSITION_ACTUAL = 0x6064_0020
VELOCITY_ACTUAL = 0x606C_0020
TORQUE_ACTUAL = 0x6077_0010
ERROR_CODE = 0x603F_0010
MODE_DISPLAY = 0x6061_0008

MAX_MAPPED = 64  # CiA 301: at most 64 entries per PDO (CAN FD: 64 bytes, 8 bits each)


@dataclass(frozen=True)
class PdoEntry:
    index: int
    subindex: int
    value: int
    size: int  # bytes on SDO: 1 (counts, transmission type) or 4 (COB-ID, mapping entry)
    what: str

    @property
    def name(self) -> str:
        return f"0x{self.index:04X}:{self.subindex}"

    @property
    def comm_index(self) -> int:
        """The PDO's communication object (0x14xx / 0x18xx); a mapping object is 0x200 above it."""
        mapping = 0x1600 <= self.index < 0x1800 or 0x1A00 <= self.index < 0x1C00
        return self.index - 0x200 if mapping else self.index

    @property
    def is_cob_id(self) -> bool:
        return self.subindex == 1 and self.index == self.comm_index


def _comm(index: int, cob_id: int, what: str, valid: bool = True) -> list[PdoEntry]:
    entries = [PdoEntry(index, 1, cob_id if valid else cob_id | COB_ID_INVALID, 4,
                        f"{what} COB-ID" + ("" if valid else " (not valid)"))]
    if valid:
        entries.append(PdoEntry(index, 2, TRANSMISSION_SYNC, 1, f"{what} transmission type"))
    return entries


def _mapping(index: int, entries: list[int], what: str) -> list[PdoEntry]:
    out = [PdoEntry(index, 0, len(entries), 1, f"{what} number of mapped objects")]
    out += [PdoEntry(index, i + 1, v, 4, f"{what} mapped object {i + 1}") for i, v in enumerate(entries)]
    return out


def pdo_objects(node_id: int, *, velocity_tpdo: bool = True, fd_slot: int | None = None,
                fd_slots: int = 0, fd_command_id: int = pdo.FD_COMMAND_ID) -> tuple[PdoEntry, ...]:
    """The PDO objects drive `node_id` needs (arguments as `BusConfig.drive_profile` gives)."""
    out: list[PdoEntry] = []
    if fd_slot is not None:
        frame_len = pdo.fd_command_length(max(fd_slots, fd_slot + 1))
        after = (frame_len - 4 * (fd_slot + 1)) // 2
        rpdo_map = [DUMMY_U16, DUMMY_U16] * fd_slot + [CONTROLWORD, TARGET_TORQUE] + [DUMMY_U16] * after
        if len(rpdo_map) > MAX_MAPPED:
            raise ConfigError(f"node {node_id}: an RPDO of {len(rpdo_map)} entries exceeds the "
                              f"{MAX_MAPPED} CiA 301 allows")
        out += _comm(0x1400, fd_command_id, "RPDO1 (FD command frame)")
        out += _mapping(0x1600, rpdo_map, "RPDO1")
        out += _comm(0x1800, pdo.TPDO1_BASE + node_id, "TPDO1")
        out += _mapping(0x1A00, [STATUSWORD, POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL],
                        "TPDO1")
        out += _comm(0x1801, pdo.TPDO2_BASE + node_id, "TPDO2", valid=False)
        return tuple(out)
    out += _comm(0x1400, pdo.RPDO1_BASE + node_id, "RPDO1")
    out += _mapping(0x1600, [CONTROLWORD, TARGET_TORQUE], "RPDO1")
    out += _comm(0x1800, pdo.TPDO1_BASE + node_id, "TPDO1")
    out += _mapping(0x1A00, [STATUSWORD, POSITION_ACTUAL, TORQUE_ACTUAL], "TPDO1")
    out += _comm(0x1801, pdo.TPDO2_BASE + node_id, "TPDO2", valid=velocity_tpdo)
    if velocity_tpdo:
        out += _mapping(0x1A01, [VELOCITY_ACTUAL, ERROR_CODE, MODE_DISPLAY], "TPDO2")
    return tuple(out)
