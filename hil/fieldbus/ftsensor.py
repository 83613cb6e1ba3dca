"""6-axis force/torque sensor frames: the ATI Net F/T CAN layout, two sensor models, decoder.

Frames (ATI Net F/T, CAN interface): the master sends a request frame at the sensor's base
ID (1 byte, opcode 0x01 "read long data"); the sensor answers with two 8-byte frames,

    base+5: Fx, Tx, Fy, Ty      int16 each
    base+6: Fz, Tz, status u16, sample counter u16

big-endian (ATI's byte order for its binary outputs), in counts: force = counts /
counts_per_force [N], torque = counts / counts_per_torque [N.m] (ATI's "CpF"/"CpT", read
from the sensor's calibration). Status bit 0 = a channel saturated at int16 range.

The layout's `ft_sensor.model` says what makes the sensor answer (`FT_MODELS`):
- "ati_netft" (default): a polled sensor, as the ATI Net F/T is. The controller sends the
  request frame every cycle right after SYNC (`FtDecoder.cycle_frames`); the sensor answers
  each request with its latest sample. The emulator samples the wrench at SYNC, like the
  drives' TPDOs, and a request that arrives before that SYNC's sample is taken (a layout
  with several buses, whose SYNCs the plant gathers first) is answered with that sample.
- "sync_stream": a sensor that transmits both frames on every SYNC without a request, as a
  CANopen device with synchronous TPDOs (transmission type 1) does. The controller sends
  no request; the emulator ignores requests.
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


FT_MODELS = ("ati_netft", "sync_stream")  # see the module docstring


@dataclass(frozen=True)
class FtSensorConfig:
    base_id: int = DEFAULT_BASE_ID
    counts_per_force: int = 50  # counts/N: +-655 N range, 0.02 N resolution
    counts_per_torque: int = 1000  # counts/N.m: +-32.7 N.m range, 1 mN.m resolution
    model: str = "ati_netft"

    def __post_init__(self) -> None:
        if self.model not in FT_MODELS:
            raise ConfigError(f"F/T model {self.model!r} unknown; choose one of {FT_MODELS} "
                              "(docs/fieldbus.md, 'F/T sensor')")
        if not 0 <= self.base_id <= 0x7F8:
            raise ConfigError(
                f"F/T base_id 0x{self.base_id:X} leaves no room for base+6 in 11 bits"
            )
        if self.counts_per_force <= 0 or self.counts_per_torque <= 0:
            raise ConfigError("F/T counts_per_force and counts_per_torque must be > 0")

    @property
    def frame_ids(self) -> tuple[int, int]:
        return self.base_id + 5, self.base_id + 6

    @property
    def polled(self) -> bool:
        """The sensor answers a request frame (else it streams on SYNC)."""
        return self.model == "ati_netft"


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
    """The sensor side: samples at SYNC; answers requests ("ati_netft") or streams on SYNC."""

    def __init__(self, config: FtSensorConfig) -> None:
        self.config = config
        self.counter = 0
        self._last: tuple[can.Message, can.Message] | None = None
        self._sync_pending = False  # SYNC seen on the sensor's bus, its sample not taken yet
        self._requested = False  # a request came in meanwhile: answer with that sample
        self._ahead = False  # answered ahead of its request (bus-timing model)

    def on_sync(self) -> None:
        """A SYNC reached the sensor's bus; `sample` follows once the plant has stepped."""
        self._sync_pending = True

    def sample(self, wrench_counts: Sequence[int], *, anticipate_request: bool = False) -> list[can.Message]:
        """SYNC: latch (fx, fy, fz, tx, ty, tz) counts (saturated to int16); returns the frames
        to send now: both frames when streaming, or the answer to a request that waited.

        `anticipate_request` (the plant's bus-timing model): a polled sensor's answer to the
        request the controller sends right after this SYNC is returned now, so the model
        can queue it by arbitration with the drives' TPDOs; that request, when it comes, is
        then not answered a second time."""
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
        self._sync_pending = False
        if not self.config.polled:
            return list(self._last)
        if self._requested or anticipate_request:
            self._ahead = not self._requested
            self._requested = False
            return list(self._last)
        return []

    def is_request(self, msg: can.Message) -> bool:
        return (self.config.polled and msg.arbitration_id == self.config.base_id
                and not msg.is_extended_id)

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """A request at the base ID gets the latest sample (zeros with counter 0 before the
        first; after a SYNC whose sample is not taken yet, that sample, from `sample`)."""
        if (
            self.config.polled
            and msg.arbitration_id == self.config.base_id
            and not msg.is_extended_id
            and len(msg.data) >= 1
            and msg.data[0] == OPCODE_READ_LONG
        ):
            if self._sync_pending:
                self._requested = True
                return []
            if self._ahead:
                self._ahead = False
                return []
            if self._last is None:
                # Powered, nothing sampled through a SYNC yet: a real sensor answers with its
                # current reading; the emulator's arm has not moved, so zeros, counter 0.
                return list(encode_ft(self.config.base_id, [0] * 6, 0, 0))
            return list(self._last)
        return []


class FtDecoder:
    """The controller side: collects the two reply frames of one sample."""

    def __init__(self, config: FtSensorConfig) -> None:
        self.base_id = config.base_id
        self._id_a, self._id_b = config.frame_ids
        self._request = [encode_request(config.base_id)] if config.polled else []
        self.wrench_counts = [0] * 6  # fx, fy, fz, tx, ty, tz
        self.status = 0
        self.counter = 0
        self._have = 0

    def reset(self) -> None:
        self._have = 0

    def cycle_frames(self) -> list[can.Message]:
        """What the controller sends the sensor each cycle, after SYNC: the request frame of a
        polled sensor, nothing for one that streams."""
        return self._request

    @property
    def complete(self) -> bool:
        return self._have == 3

    @property
    def heard(self) -> bool:
        """Some frame of this cycle's reply came (complete or not)."""
        return self._have != 0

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
