"""ATI Net F/T CAN layout: emulator on SYNC / request, decoder, saturation."""

from __future__ import annotations

import pytest

from hil.errors import ConfigError, FrameError
from hil.fieldbus.ftsensor import (
    OPCODE_READ_LONG,
    STATUS_SATURATED,
    FtDecoder,
    FtSensorConfig,
    FtSensorEmulator,
    decode_ft_a,
    decode_ft_b,
    encode_request,
)


def test_sample_roundtrip_and_byte_order() -> None:
    cfg = FtSensorConfig(base_id=0x20, model="sync_stream")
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
    emu, dec = FtSensorEmulator(FtSensorConfig(model="sync_stream")), FtDecoder(FtSensorConfig())
    for m in emu.sample([40000, 0, -40000, 0, 0, 0]):
        dec.on_frame(m)
    assert dec.wrench_counts[0] == 32767 and dec.wrench_counts[2] == -32768
    assert dec.status & STATUS_SATURATED


def test_request_answers_last_sample_and_counter_wraps() -> None:
    emu = FtSensorEmulator(FtSensorConfig(model="ati_netft"))
    a, b = emu.on_frame(encode_request())  # nothing sampled yet: zeros, sample counter 0
    assert decode_ft_a(a) == (0, 0, 0, 0) and decode_ft_b(b) == (0, 0, 0, 0)
    assert emu.sample([1, 2, 3, 4, 5, 6]) == []
    assert len(emu.on_frame(encode_request())) == 2
    emu.counter = 0xFFFF
    emu.sample([0] * 6)
    assert emu.counter == 0


def test_bad_frames_and_config() -> None:
    emu = FtSensorEmulator(FtSensorConfig(model="sync_stream"))
    a, _ = emu.sample([0] * 6)
    with pytest.raises(FrameError):
        decode_ft_a(a, base_id=0x30)
    with pytest.raises(ConfigError):
        FtSensorConfig(counts_per_force=0)
    with pytest.raises(ConfigError):
        emu.sample([0] * 5)


def test_polled_model_the_controller_requests_and_the_sensor_answers_only_requests() -> None:
    """ATI Net F/T: nothing without a request; the request is the frame the decoder sends."""
    cfg = FtSensorConfig(base_id=0x30)
    emu, dec = FtSensorEmulator(cfg), FtDecoder(cfg)
    (req,) = dec.cycle_frames()
    assert (req.arbitration_id, bytes(req.data)) == (0x30, bytes([OPCODE_READ_LONG]))
    assert emu.sample([1, 2, 3, 4, 5, 6]) == []  # no request: the sensor stays silent
    for m in emu.on_frame(req):
        assert dec.on_frame(m)
    assert dec.complete and dec.wrench_counts == [1, 2, 3, 4, 5, 6]


def test_a_request_before_the_sync_sample_is_answered_with_that_sample() -> None:
    """Several buses: the plant samples once every bus's SYNC is in, so the sensor's request
    can come first; it must get the new sample, not the previous one."""
    emu = FtSensorEmulator(FtSensorConfig())
    emu.on_sync()
    emu.sample([1] * 6)
    emu.on_sync()  # SYNC 2 on the sensor's bus; the other buses' SYNCs still to come
    assert emu.on_frame(encode_request()) == []
    a, b = emu.sample([2] * 6)
    assert decode_ft_a(a)[0] == 2 and decode_ft_b(b)[3] == 2  # sample counter of SYNC 2
    assert emu.on_frame(encode_request())  # a later request: the same, latest sample


def test_streaming_model_sends_on_sync_and_ignores_requests() -> None:
    cfg = FtSensorConfig(model="sync_stream")
    emu, dec = FtSensorEmulator(cfg), FtDecoder(cfg)
    assert dec.cycle_frames() == []
    assert len(emu.sample([0] * 6)) == 2
    assert emu.on_frame(encode_request()) == []
    with pytest.raises(ConfigError, match="F/T model 'netft' unknown"):
        FtSensorConfig(model="netft")


def test_bus_timing_model_answers_ahead_and_the_request_is_not_answered_twice() -> None:
    emu = FtSensorEmulator(FtSensorConfig())
    emu.on_sync()
    assert len(emu.sample([3] * 6, anticipate_request=True)) == 2  # queued with the TPDOs
    assert emu.on_frame(encode_request()) == []  # its request: already answered
    assert len(emu.on_frame(encode_request())) == 2  # a further request is answered
