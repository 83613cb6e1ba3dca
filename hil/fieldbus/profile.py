"""CiA 402 profile constants that both ends of the bus agree on: the device type a servo
drive reports (0x1000), the cyclic synchronous torque mode (0x6060 = 10) and the EDS that
describes the drive's object dictionary. The master (`hil.fieldbus.master`) checks them,
the emulated drive (`hil.fieldbus.drive`) implements them; neither imports the other.
"""

from __future__ import annotations

from pathlib import Path

EDS_PATH = Path(__file__).resolve().parent.parent / "data" / "cia402_drive.eds"
MODE_CST = 10  # 0x6060 modes of operation: cyclic synchronous torque
DEVICE_TYPE = 0x00020192  # 0x1000: CiA 402, servo drive
SUPPORTED_MODES = (0, MODE_CST)  # 0 = no mode assigned (power-on value)
