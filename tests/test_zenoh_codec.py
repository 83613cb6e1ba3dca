"""zenoh_codec.SampleCodec: a whole sample in one struct call, byte for byte the per-frame
format (`encode_frame` + `encode_batch`), and refusing what the per-frame path refuses."""

from __future__ import annotations

import random

import can
import pytest

from hil.errors import FrameError
from hil.transport import zenoh_codec as zc


def _frames(rng: random.Random, n: int) -> list[can.Message]:
    out = []
    for _ in range(n):
        fd = rng.random() < 0.5
        ext = rng.random() < 0.3
        length = rng.choice(sorted(zc.FD_LENGTHS)) if fd else rng.randint(0, 8)
        remote = not fd and rng.random() < 0.1
        out.append(can.Message(arbitration_id=rng.randrange(1 << 29 if ext else 1 << 11), is_extended_id=ext,
                               is_fd=fd, bitrate_switch=fd and rng.random() < 0.5, is_remote_frame=remote,
                               dlc=length, data=None if remote else bytes(rng.randrange(256) for _ in range(length)),
                               timestamp=rng.choice([0.0, 1234.5])))
    return out


@pytest.mark.parametrize("n", [1, 2, 8, 40])
def test_sample_codec_bytes_equal_the_per_frame_format(n: int) -> None:
    rng = random.Random(n)
    codec = zc.SampleCodec()
    for trial in range(20):
        msgs = _frames(rng, n)
        seq0 = rng.randrange(1 << 32)
        now = 1_700_000_000_000_000_000 + trial
        parts = [zc.encode_frame(m, 0xABCDEF, (seq0 + i) & 0xFFFFFFFF,
                                 int(m.timestamp * 1e9) if m.timestamp > 0 else now) for i, m in enumerate(msgs)]
        want = zc.encode_batch(parts) if n > 1 else parts[0]
        got = codec.encode(msgs, 0xABCDEF, seq0, now)
        assert got == want
        decoded = codec.decode(got)
        ref = [zc.decode_frame(p) for p in (zc.split_batch(want) if n > 1 else [want])]
        assert len(decoded) == len(ref) == n
        for a, b in zip(decoded, ref, strict=True):
            assert a.equals(b, timestamp_delta=None)
            assert (a.sender_id, a.seq, a.sender_timestamp_ns) == (b.sender_id, b.seq, b.sender_timestamp_ns)


def test_sample_codec_refuses_invalid_frames_and_malformed_samples() -> None:
    codec = zc.SampleCodec()
    ok = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(8))
    with pytest.raises(FrameError, match="FD"):
        codec.encode([ok, can.Message(arbitration_id=1, is_fd=True, data=bytes(13), check=False)], 1, 0, 0)
    with pytest.raises(FrameError, match="2\\^11"):
        codec.encode([ok, can.Message(arbitration_id=0x800, is_extended_id=False, check=False)], 1, 0, 0)
    good = codec.encode([ok, ok], 1, 0, 5)
    assert len(codec.decode(good)) == 2
    with pytest.raises(FrameError):
        codec.decode(good[:-1])  # cut
    with pytest.raises(FrameError):
        codec.decode(good + b"x")  # trailing bytes
    bad_version = bytearray(good)
    bad_version[4] = 9  # second header's version byte... the first frame's
    with pytest.raises(FrameError, match="version"):
        codec.decode(bytes(bad_version))
    bad_id = bytearray(good)
    bad_id[4 + 28 + 8 + 4:4 + 28 + 8 + 8] = (0x900).to_bytes(4, "little")  # second frame, 11-bit id too big
    with pytest.raises(FrameError, match="valid CAN frame"):
        codec.decode(bytes(bad_id))
