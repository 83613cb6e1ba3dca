"""6-axis force/torque sensor frames: the ATI Net F/T CAN layout, emulator and decoder.

Layout (ATI Net F/T, CAN interface, as summarised in docs/design.md, Fieldbus): the master sends a
request frame at the sensor's base ID (1 byte, opcode 0x01 "read long data"); the sensor
answers with two 8-byte frames,

    base+5: Fx, Tx, Fy, Ty      int16 each
    base+6: Fz, Tz, status u16, sample counter u16

big-endian (ATI's byte order for its binary outputs), in counts: force = counts /
counts_per_force [N], torque = counts / counts_per_torque [N.m] (ATI's "CpF"/"CpT", read
from the sensor's calibration). Deviation from the real sensor, documented: here the
emulator also answers every SYNC with the two frames, without a request, so the wrench is
sampled at the same instant as the drives' TPDOs (a real Net F/T needs the request frame;
`respond_on_request` keeps that path). Status bit 0 = a channel saturated at int16 range.
Only integers cross this module; SI conversion lives in `hil.sensors`.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import can

from hil.errors import ConfigError, FrameError

DEFAULT_BASE_ID = 0x020  # free in the CiA 301 predefined connection set (0x001..0x07F)
OPCODE_READ_LONG = 0x01
STATUS_SATURATED = 0x0001

_A = struct.Struct(">hhhh")
_B = struct.Struct(">hhHH")
_I16_MIN, _I16_MAX = -32768, 32767


@dataclass(frozen=True)
class FtSensorConfig:
    base_id: int = DEFAULT_BASE_ID
    counts_per_force: int = 50  # counts/N: +-655 N range, 0.02 N resolution
    counts_per_torque: int = 1000  # counts/N.m: +-32.7 N.m range, 1 mN.m resolution
    respond_on_sync: bool = True
    respond_on_request: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.base_id <= 0x7F8:
            raise ConfigError(
                f"F/T base_id 0x{self.base_id:X} leaves no room for base+6 in 11 bits"
            )
        if self.counts_per_force <= 0 or self.counts_per_torque <= 0:
            raise ConfigError("F/T counts_per_force and counts_per_torque must be > 0")

    @property
    def frame_ids(self) -> tuple[int, int]:
        return self.base_id + 5, self.base_id + 6


def _sat(v: int) -> tuple[int, bool]:
    if v > _I16_MAX:
        return _I16_MAX, True
    if v < _I16_MIN:
        return _I16_MIN, True
    return v, False


def encode_ft(
    base_id: int, wrench_counts: Sequence[int], status: int, counter: int
) -> tuple[can.Message, can.Message]:
    """Two reply frames from (fx, fy, fz, tx, ty, tz) counts (already within int16)."""
    fx, fy, fz, tx, ty, tz = wrench_counts
    try:
        a = _A.pack(fx, tx, fy, ty)
        b = _B.pack(fz, tz, status, counter)
    except struct.error as exc:
        raise FrameError(f"F/T frame: value out of range ({exc})") from None
    return (
        can.Message(arbitration_id=base_id + 5, data=a, is_extended_id=False),
        can.Message(arbitration_id=base_id + 6, data=b, is_extended_id=False),
    )


def _check(msg: can.Message, can_id: int) -> None:
    if msg.arbitration_id != can_id or msg.is_extended_id or msg.is_remote_frame:
        raise FrameError(f"F/T: id 0x{msg.arbitration_id:X}, expected 0x{can_id:X}")
    if len(msg.data) != 8:
        raise FrameError(f"F/T 0x{can_id:X}: length {len(msg.data)}, expected 8")


def decode_ft_a(msg: can.Message, base_id: int = DEFAULT_BASE_ID) -> tuple[int, int, int, int]:
    """(fx, tx, fy, ty) counts from the base+5 frame."""
    _check(msg, base_id + 5)
    fx, tx, fy, ty = _A.unpack(msg.data)
    return fx, tx, fy, ty


def decode_ft_b(msg: can.Message, base_id: int = DEFAULT_BASE_ID) -> tuple[int, int, int, int]:
    """(fz, tz, status, sample counter) from the base+6 frame."""
    _check(msg, base_id + 6)
    fz, tz, status, counter = _B.unpack(msg.data)
    return fz, tz, status, counter


def encode_request(base_id: int = DEFAULT_BASE_ID) -> can.Message:
    return can.Message(arbitration_id=base_id, data=bytes([OPCODE_READ_LONG]), is_extended_id=False)


class FtSensorEmulator:
    """The sensor side: holds the last sampled wrench, answers SYNC and request frames."""

    def __init__(self, config: FtSensorConfig) -> None:
        self.config = config
        self.counter = 0
        self._last: tuple[can.Message, can.Message] | None = None

    def sample(self, wrench_counts: Sequence[int]) -> list[can.Message]:
        """SYNC: latch (fx, fy, fz, tx, ty, tz) counts (saturated to int16); returns the frames."""
        if len(wrench_counts) != 6:
            raise ConfigError(f"F/T sample needs 6 values, got {len(wrench_counts)}")
        status = 0
        vals = []
        for v in wrench_counts:
            s, saturated = _sat(int(v))
            vals.append(s)
            if saturated:
                status |= STATUS_SATURATED
        self.counter = (self.counter + 1) & 0xFFFF
        self._last = encode_ft(self.config.base_id, vals, status, self.counter)
        return list(self._last) if self.config.respond_on_sync else []

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """A request at the base ID gets the last sample (no frame before the first sample)."""
        if (
            self.config.respond_on_request
            and msg.arbitration_id == self.config.base_id
            and not msg.is_extended_id
            and len(msg.data) >= 1
            and msg.data[0] == OPCODE_READ_LONG
            and self._last is not None
        ):
            return list(self._last)
        return []


class FtDecoder:
    """The controller side: collects the two reply frames of one sample."""

    def __init__(self, config: FtSensorConfig) -> None:
        self.base_id = config.base_id
        self._id_a, self._id_b = config.frame_ids
        self.wrench_counts = [0] * 6  # fx, fy, fz, tx, ty, tz
        self.status = 0
        self.counter = 0
        self._have = 0

    def reset(self) -> None:
        self._have = 0

    @property
    def complete(self) -> bool:
        return self._have == 3

    def on_frame(self, msg: can.Message) -> bool:
        can_id = msg.arbitration_id
        if can_id == self._id_a:
            fx, tx, fy, ty = decode_ft_a(msg, self.base_id)
            w = self.wrench_counts
            w[0], w[1], w[3], w[4] = fx, fy, tx, ty
            self._have |= 1
            return True
        if can_id == self._id_b:
            fz, tz, self.status, self.counter = decode_ft_b(msg, self.base_id)
            self.wrench_counts[2], self.wrench_counts[5] = fz, tz
            self._have |= 2
            return True
        return False
