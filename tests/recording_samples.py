"""Frames and times shared by the recording and export tests: one of each kind a CAN
bus carries (SYNC, classical, extended, remote, CAN FD with BRS/ESI, FD 12 bytes, error),
and a way to damage one chunk of a finished recording."""

from __future__ import annotations

from pathlib import Path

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


def damage_a_chunk(path: Path, which: float = 0.5) -> tuple[bytes, int]:
    """The bytes of the finished MCAP at `path` with one byte flipped in the middle of the
    compressed data of one chunk (the one at `which` of the file's chunks), and its offset.
    Aimed through the summary's chunk index: a byte flipped at random may land in a
    MessageIndex record, which no reader of the messages ever looks at."""
    from mcap.reader import make_reader

    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes, f"{path}: no chunk index"
    ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[
        min(len(summary.chunk_indexes) - 1, int(which * len(summary.chunk_indexes)))]
    # Chunk record: opcode u8, length u64; then start u64, end u64, uncompressed size u64,
    # CRC u32, compression string (u32 length + bytes), records (u64 length + bytes).
    comp = len(ci.compression.encode())
    start = ci.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + comp + 8
    pos = start + ci.compressed_size // 2
    data[pos] ^= 0xFF
    return bytes(data), pos
