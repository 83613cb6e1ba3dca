"""CiA 402 profile constants that both ends of the bus agree on: the device type a servo
drive reports (0x1000), the cyclic synchronous torque mode (0x6060 = 10) and the EDS that
describes the drive's object dictionary. The master (`hil.fieldbus.master`) checks them,
the emulated drive (`hil.fieldbus.drive`) implements them; neither imports the other. Also
the 0x1016 entry format and the CiA 301 meaning of the EDS's [DummyUsage] objects, which
both ends build their object dictionaries with.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from canopen.objectdictionary import UNSIGNED32, ODVariable

EDS_PATH = Path(__file__).resolve().parent.parent / "data" / "cia402_drive.eds"
MODE_CST = 10  # 0x6060 modes of operation: cyclic synchronous torque
DEVICE_TYPE = 0x00020192  # 0x1000: CiA 402, servo drive
SUPPORTED_MODES = (0, MODE_CST)  # 0 = no mode assigned (power-on value)


# Bits of the static data types CiA 301 places at 0x0001..0x0007 (BOOLEAN .. UNSIGNED32).
_DATA_TYPE_BITS = {0x0001: 1, 0x0002: 8, 0x0003: 16, 0x0004: 32, 0x0005: 8, 0x0006: 16, 0x0007: 32}


def define_dummy_objects(od: Any) -> None:
    """Make the objects an EDS's [DummyUsage] creates what CiA 301 (7.4.7.1) says they are.

    `DummyNNNN=1` says the device accepts data type NNNN as a dummy PDO mapping entry (the
    CAN FD profile skips the other slots with 0x0006 UNSIGNED16 entries). python canopen
    turns each into an object NNNN of that data type with no value, whose upload aborts.
    CiA 301 lets a device answer a read of a data type index with the type's length in bits
    as UNSIGNED32: that is what the object now holds (read-only)."""
    for index, bits in _DATA_TYPE_BITS.items():
        if index in od and isinstance(od[index], ODVariable):
            var = od[index]
            var.data_type, var.access_type, var.default = UNSIGNED32, "ro", bits
            var.value = bits


def consumer_heartbeat_entry(master_node_id: int, time_ms: int) -> int:
    """0x1016:n value: node id in bits 16..23, time in ms in bits 0..15 (CiA 301)."""
    return ((master_node_id & 0xFF) << 16) | (time_ms & 0xFFFF)
