"""Frames and times shared by the recording and export tests: one of each kind a CAN
bus carries (SYNC, classical, extended, remote, CAN FD with BRS/ESI, FD 12 bytes, error)."""

from __future__ import annotations

import can

T0_WALL = 1_700_000_000_000_000_000


def sample_frames() -> list[can.Message]:
    return [
        can.Message(arbitration_id=0x080, is_extended_id=False, data=b""),  # SYNC
        can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\xff\x00\x7f"),
        can.Message(arbitration_id=0x601, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x222, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=bytes(range(64))),
        can.Message(arbitration_id=0x333, is_extended_id=False, is_fd=True, data=bytes(range(12))),
        can.Message(is_error_frame=True, arbitration_id=0, is_extended_id=False, data=b""),
    ]
