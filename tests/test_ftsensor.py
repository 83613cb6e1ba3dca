"""ATI Net F/T CAN layout: emulator on SYNC / request, decoder, saturation."""

from __future__ import annotations

import pytest

from hil.errors import ConfigError, FrameError
from hil.fieldbus.ftsensor import (
    STATUS_SATURATED,
    FtDecoder,
    FtSensorConfig,
    FtSensorEmulator,
    decode_ft_a,
    encode_request,
)


def test_sample_roundtrip_and_byte_order() -> None:
    cfg = FtSensorConfig(base_id=0x20)
    emu, dec = FtSensorEmulator(cfg), FtDecoder(cfg)
    frames = emu.sample([100, -200, 300, -4, 5, -6])
    assert [m.arbitration_id for m in frames] == [0x25, 0x26]
    assert bytes(frames[0].data[:2]) == b"\x00\x64"  # Fx = 100, big-endian
    for m in frames:
        assert dec.on_frame(m)
    assert dec.complete
    assert dec.wrench_counts == [100, -200, 300, -4, 5, -6]
    assert (dec.status, dec.counter) == (0, 1)
    # 1.5 N at 50 counts/N is 75 counts: the scaling constants travel with the config
    assert cfg.counts_per_force == 50 and cfg.counts_per_torque == 1000


def test_saturation_sets_status() -> None:
    emu, dec = FtSensorEmulator(FtSensorConfig()), FtDecoder(FtSensorConfig())
    for m in emu.sample([40000, 0, -40000, 0, 0, 0]):
        dec.on_frame(m)
    assert dec.wrench_counts[0] == 32767 and dec.wrench_counts[2] == -32768
    assert dec.status & STATUS_SATURATED


def test_request_answers_last_sample_and_counter_wraps() -> None:
    emu = FtSensorEmulator(FtSensorConfig(respond_on_sync=False))
    assert emu.on_frame(encode_request()) == []  # nothing sampled yet
    assert emu.sample([1, 2, 3, 4, 5, 6]) == []
    assert len(emu.on_frame(encode_request())) == 2
    emu.counter = 0xFFFF
    emu.sample([0] * 6)
    assert emu.counter == 0


def test_bad_frames_and_config() -> None:
    emu = FtSensorEmulator(FtSensorConfig())
    a, _ = emu.sample([0] * 6)
    with pytest.raises(FrameError):
        decode_ft_a(a, base_id=0x30)
    with pytest.raises(ConfigError):
        FtSensorConfig(counts_per_force=0)
    with pytest.raises(ConfigError):
        emu.sample([0] * 5)
