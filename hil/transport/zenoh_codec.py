"""The Zenoh CAN wire format: one frame, a batch of frames, and a whole sample in one call.

Wire format (little-endian), 28-byte header + data per frame:

    u8  version (1)      u8 flags (bit0 extended, 1 RTR, 2 error frame, 3 FD, 4 BRS, 5 ESI)
    u8  dlc (bytes)      u8 data length (0 for RTR)
    u32 arbitration id   u64 sender id (random per ZenohBus instance)
    u32 sequence number (per sender, wraps; gaps are counted as lost frames)
    i64 sender timestamp, integer ns since the Unix epoch
    data

A batch (one Zenoh sample holding the frames a node sends back to back in a cycle):
u8 version (2), u8 reserved, u16 count, then `count` version-1 frames as above.

`SampleCodec` packs and unpacks a whole sample with ONE `struct` call: the layout of a
sample depends only on its frames' data lengths, and a cyclic node sends the same lengths
every cycle, so the Struct of each shape is built once and cached; a header already
validated (id, flags, dlc, length) is remembered, so the per-frame checks of python-can's
rules run once per distinct frame kind, not per frame. Its bytes are exactly those of
`encode_batch([encode_frame(...)])` (tested), and it refuses what `encode_frame` /
`decode_frame` refuse, with the same errors.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import can

from hil.errors import FrameError

WIRE_VERSION = 1
HEADER = struct.Struct("<BBBBIQIq")
HEADER_SIZE = HEADER.size  # 28
FLAG_EXTENDED = 0x01
FLAG_RTR = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BRS = 0x10
FLAG_ESI = 0x20
_KNOWN_FLAGS = FLAG_EXTENDED | FLAG_RTR | FLAG_ERROR | FLAG_FD | FLAG_BRS | FLAG_ESI
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
_SENDER_OFFSET = 8  # byte offset of the sender id in a version-1 frame header


class ZenohMessage(can.Message):
    """A received frame plus what travelled with it: sender id, its sequence number and
    the sender's timestamp in integer ns (`msg.timestamp` is the receive time)."""

    __slots__ = ("sender_id", "sender_timestamp_ns", "seq")

    sender_id: int
    sender_timestamp_ns: int
    seq: int


def frame_problem(can_id: int, flags: int, dlc: int, data_len: int) -> str | None:
    """Why a frame is not a valid CAN / CAN FD frame (python-can's `Message._check` rules,
    same messages, plus the CAN FD lengths), or None. Plain integer tests: constructing a
    checked `can.Message` to validate cost ~4 us per frame on the cyclic path."""
    remote = flags & FLAG_RTR
    fd = flags & FLAG_FD
    if remote:
        if flags & FLAG_ERROR:
            return "a message cannot be a remote and an error frame at the same time"
        if fd:
            return "CAN FD does not support remote frames"
    if can_id < 0:
        return "arbitration IDs may not be negative"
    if flags & FLAG_EXTENDED:
        if can_id >= 0x20000000:
            return "Extended arbitration IDs must be less than 2^29"
    elif can_id >= 0x800:
        return "Normal arbitration IDs must be less than 2^11"
    if dlc < 0:
        return "DLC may not be negative"
    if fd:
        if dlc > 64:
            return f"DLC was {dlc} but it should be <= 64 for CAN FD frames"
    elif dlc > 8:
        return f"DLC was {dlc} but it should be <= 8 for normal CAN frames"
    if remote:
        if data_len:
            return "remote frames may not carry any data"
    elif dlc != data_len:
        return "the DLC and the length of the data must match up for non remote frames"
    if not fd:
        if flags & FLAG_BRS:
            return "bitrate switch is only allowed for CAN FD frames"
        if flags & FLAG_ESI:
            return "error state indicator is only allowed for CAN FD frames"
    return None


def message_flags(msg: can.Message) -> int:
    return ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_RTR if msg.is_remote_frame else 0)
            | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0)
            | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_ESI if msg.error_state_indicator else 0))


def encode_frame(msg: can.Message, sender_id: int, seq: int, timestamp_ns: int) -> bytes:
    """Pack one frame (validates it first: an invalid frame raises `hil.errors.FrameError`)."""
    flags = message_flags(msg)
    data = b"" if flags & FLAG_RTR else bytes(msg.data)
    can_id = msg.arbitration_id
    dlc = msg.dlc
    problem = frame_problem(can_id, flags, dlc, len(data))
    if problem is None and flags & FLAG_FD and dlc not in FD_LENGTHS:
        problem = f"length {dlc} is not one of {sorted(FD_LENGTHS)} (CAN FD)"
    if problem is not None:
        raise FrameError(f"cannot send CAN{' FD' if flags & FLAG_FD else ''} frame 0x{can_id:x}: {problem}")
    return HEADER.pack(WIRE_VERSION, flags, dlc, len(data), can_id,
                       sender_id, seq & 0xFFFFFFFF, timestamp_ns) + data


BATCH_VERSION = 2
BATCH_HEADER = struct.Struct("<BBH")
# Largest sample send_batch builds: ~180 CAN FD frames, far below the 48 kB that Zenoh's
# lowlatency transport still carried in a burst (56 kB broke the link).
MAX_SAMPLE_BYTES = 16 * 1024


def encode_batch(frames: list[bytes]) -> bytes:
    """Several encoded version-1 frames as one batch sample."""
    if not 0 < len(frames) <= 0xFFFF:
        raise FrameError(f"a batch holds 1..65535 frames, got {len(frames)}")
    return BATCH_HEADER.pack(BATCH_VERSION, 0, len(frames)) + b"".join(frames)


def _chunks(parts: list[bytes]) -> list[list[bytes]]:
    """Consecutive runs of encoded frames whose batch stays within MAX_SAMPLE_BYTES."""
    total = BATCH_HEADER.size + sum(map(len, parts))
    if total <= MAX_SAMPLE_BYTES and len(parts) <= 0xFFFF:
        return [parts]
    out: list[list[bytes]] = [[]]
    size = BATCH_HEADER.size
    for part in parts:
        if out[-1] and (size + len(part) > MAX_SAMPLE_BYTES or len(out[-1]) == 0xFFFF):
            out.append([])
            size = BATCH_HEADER.size
        out[-1].append(part)
        size += len(part)
    return out


def split_batch(payload: bytes) -> list[bytes]:
    """The version-1 frame payloads of a batch sample; raises `FrameError` when malformed."""
    if len(payload) < BATCH_HEADER.size:
        raise FrameError(f"zenoh CAN batch of {len(payload)} bytes is shorter than its header")
    _v, _r, count = BATCH_HEADER.unpack_from(payload)
    out = []
    off = BATCH_HEADER.size
    for i in range(count):
        if off + HEADER_SIZE > len(payload):
            raise FrameError(f"zenoh CAN batch: frame {i} of {count} cut at byte {off}")
        data_len = payload[off + 3]
        end = off + HEADER_SIZE + data_len
        if end > len(payload):
            raise FrameError(f"zenoh CAN batch: frame {i} of {count} runs past the end")
        out.append(payload[off:end])
        off = end
    if off != len(payload):
        raise FrameError(f"zenoh CAN batch: {len(payload) - off} bytes after the last frame")
    return out


def decode_frame(payload: bytes) -> ZenohMessage:
    """Unpack and validate one frame; raises `FrameError` (a ValueError) when malformed.
    `timestamp` is left at 0: the receiver sets it."""
    if len(payload) < HEADER_SIZE:
        raise FrameError(f"zenoh CAN frame of {len(payload)} bytes is shorter than the "
                         f"{HEADER_SIZE}-byte header")
    version, flags, dlc, data_len, can_id, sender_id, seq, ts_ns = HEADER.unpack_from(payload)
    if version != WIRE_VERSION:
        raise FrameError(f"zenoh CAN frame version {version}, this build speaks {WIRE_VERSION}")
    if flags & ~_KNOWN_FLAGS:
        raise FrameError(f"zenoh CAN frame has unknown flag bits 0x{flags & ~_KNOWN_FLAGS:02x}")
    if len(payload) != HEADER_SIZE + data_len:
        raise FrameError(f"zenoh CAN frame says {data_len} data bytes but carries "
                         f"{len(payload) - HEADER_SIZE}")
    is_fd = bool(flags & FLAG_FD)
    if is_fd and dlc not in FD_LENGTHS:
        raise FrameError(f"CAN FD frame length {dlc} is not a valid FD length")
    remote = bool(flags & FLAG_RTR)
    # The data of a remote frame is ignored (python-can's Message drops it too).
    problem = frame_problem(can_id, flags, dlc, 0 if remote else data_len)
    if problem is not None:
        raise FrameError(f"zenoh CAN frame is not a valid CAN frame: {problem}")
    msg = ZenohMessage(
        arbitration_id=can_id, is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=remote, is_error_frame=bool(flags & FLAG_ERROR),
        is_fd=is_fd, bitrate_switch=bool(flags & FLAG_BRS),
        error_state_indicator=bool(flags & FLAG_ESI), dlc=dlc,
        data=None if remote else bytearray(payload[HEADER_SIZE:]), is_rx=True)
    msg.sender_id = sender_id
    msg.sender_timestamp_ns = ts_ns
    msg.seq = seq
    return msg



# Shapes (data lengths of a sample's frames) kept at most: a node sends a handful of shapes.
_MAX_SHAPES = 256
_MAX_HEADERS = 4096


class SampleCodec:
    """A whole sample's frames encoded / decoded in one struct call (module docstring)."""

    def __init__(self) -> None:
        self._structs: dict[tuple[int, ...], struct.Struct] = {}
        self._tx_ok: set[tuple[int, int, int, int]] = set()  # (id, flags, dlc, data length)
        self._rx_ok: set[tuple[int, int, int, int, int]] = set()  # (version, flags, dlc, length, id)

    def _struct(self, lengths: tuple[int, ...]) -> struct.Struct:
        st = self._structs.get(lengths)
        if st is None:
            if len(self._structs) >= _MAX_SHAPES:
                self._structs.clear()
            head = "BH" if len(lengths) > 1 else ""
            st = struct.Struct("<" + (f"B{head}" if head else "") +
                               "".join(f"BBBBIQIq{n}s" for n in lengths))
            self._structs[lengths] = st
        return st

    def encode(self, msgs: Sequence[can.Message], sender_id: int, seq: int, now_ns: int) -> bytes:
        """One frame (version 1) or a batch (version 2) of `msgs`, sequence numbers from
        `seq`; a frame without its own timestamp gets `now_ns`. Raises FrameError."""
        n = len(msgs)
        if not 0 < n <= 0xFFFF:
            raise FrameError(f"a batch holds 1..65535 frames, got {n}")
        values: list[object] = [BATCH_VERSION, 0, n] if n > 1 else []
        lengths = []
        ok = self._tx_ok
        for msg in msgs:
            remote = msg.is_remote_frame
            flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_RTR if remote else 0)
                     | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0)
                     | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_ESI if msg.error_state_indicator else 0))
            data = b"" if remote else bytes(msg.data)
            nd = len(data)
            can_id = msg.arbitration_id
            dlc = msg.dlc
            key = (can_id, flags, dlc, nd)
            if key not in ok:
                encode_frame(msg, 0, 0, 0)  # raises the FrameError of an invalid frame
                if len(ok) < _MAX_HEADERS:
                    ok.add(key)
            ts = msg.timestamp
            values += (WIRE_VERSION, flags, dlc, nd, can_id, sender_id, seq & 0xFFFFFFFF,
                       int(ts * 1e9) if ts > 0 else now_ns, data)
            lengths.append(nd)
            seq += 1
        return self._struct(tuple(lengths)).pack(*values)

    def decode(self, payload: bytes) -> list[ZenohMessage]:
        """The frames of a sample (one frame or a batch), validated; raises FrameError."""
        size = len(payload)
        if payload[:1] != b"\x02":
            return [decode_frame(payload)]
        if size < BATCH_HEADER.size:
            raise FrameError(f"zenoh CAN batch of {size} bytes is shorter than its header")
        count = payload[2] | payload[3] << 8
        lengths = []
        off = BATCH_HEADER.size
        for _ in range(count):
            if off + HEADER_SIZE > size:
                break
            nd = payload[off + 3]
            lengths.append(nd)
            off += HEADER_SIZE + nd
        if off != size or len(lengths) != count or count < 2:
            # Cut, overlong or odd: the per-frame path says exactly what is wrong.
            return [decode_frame(p) for p in split_batch(payload)]
        vals = self._struct(tuple(lengths)).unpack(payload)
        ok = self._rx_ok
        out = []
        new = ZenohMessage
        for i in range(3, len(vals), 9):
            version, flags, dlc, nd, can_id, sender, seq, ts_ns, data = vals[i:i + 9]
            key = (version, flags, dlc, nd, can_id)
            if key not in ok:
                decode_frame(HEADER.pack(version, flags, dlc, nd, can_id, sender, seq, ts_ns) + data)
                if len(ok) < _MAX_HEADERS:
                    ok.add(key)
            remote = bool(flags & FLAG_RTR)
            msg = new(arbitration_id=can_id, is_extended_id=bool(flags & FLAG_EXTENDED),
                      is_remote_frame=remote, is_error_frame=bool(flags & FLAG_ERROR),
                      is_fd=bool(flags & FLAG_FD), bitrate_switch=bool(flags & FLAG_BRS),
                      error_state_indicator=bool(flags & FLAG_ESI), dlc=dlc,
                      data=None if remote else bytearray(data), is_rx=True)
            msg.sender_id = sender
            msg.sender_timestamp_ns = ts_ns
            msg.seq = seq
            out.append(msg)
        return out
