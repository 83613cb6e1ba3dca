"""Bus time per cycle with worst-case stuffing vs the docs/design.md fieldbus table and length.h."""

from __future__ import annotations

import pytest

from hil.errors import ConfigError
from hil.fieldbus.layout import FrameSpec, fd_nominal_bits, frame_bits, frame_time_ns

MBIT = 1_000_000


def _cc(n: int) -> float:
    return frame_time_ns(n, nominal_bitrate=MBIT) / 1e3


def _fd(n: int) -> float:
    return frame_time_ns(n, nominal_bitrate=MBIT, data_bitrate=5 * MBIT, fd=True, brs=True) / 1e3


@pytest.mark.parametrize("n", range(9))
def test_classical_is_55_plus_10n(n: int) -> None:
    assert frame_bits(n) == 55 + 10 * n


def test_classical_reference_values() -> None:
    assert _cc(8) == pytest.approx(135.0)
    assert _cc(0) == pytest.approx(55.0)
    # 29-bit ID: stuff(39 + 64 + 16) + 12 = 119 + 29 + 12
    assert frame_bits(8, extended=True) == 160
    assert frame_bits(0, extended=True) == 80


def test_canfd_length_h_values() -> None:
    # CAN FD total bits: stuff(22 + 8n) + CRC(28|33) + 12
    assert frame_bits(0, fd=True) == 22 + 5 + 28 + 12
    assert frame_bits(64, fd=True) == 534 + 133 + 33 + 12
    assert fd_nominal_bits() == 34
    assert fd_nominal_bits(extended=True) == 57
    assert _fd(64) == pytest.approx(169.6)  # notes: about 164-170 us
    assert _fd(12) == pytest.approx(64.6)
    assert _fd(24) == pytest.approx(89.6)
    with pytest.raises(ConfigError):
        frame_bits(13, fd=True)
    with pytest.raises(ConfigError):
        frame_bits(9)


def _bus_us(specs: list[FrameSpec]) -> float:
    return (
        sum(
            frame_time_ns(s.length, nominal_bitrate=MBIT, data_bitrate=5 * MBIT, fd=s.fd, brs=s.brs)
            for s in specs
        )
        / 1e3
    )


def _cc_frames(*lengths: int) -> list[FrameSpec]:
    return [FrameSpec("f", 0x100, n) for n in lengths]


def _fd_frames(*lengths: int) -> list[FrameSpec]:
    return [FrameSpec("f", 0x100, n, True, True) for n in lengths]


def test_notes_table() -> None:
    ft = (8, 8)
    minimal = _cc_frames(0, *[4] * 6, *[8] * 6, *ft)
    assert (len(minimal), _bus_us(minimal)) == (15, pytest.approx(1705.0))
    with_vel = minimal + _cc_frames(*[7] * 6)  # TPDO2: velocity i32 + 0x603F u16 + 0x6061 i8
    assert (len(with_vel), _bus_us(with_vel)) == (21, pytest.approx(2455.0))
    packed = _cc_frames(0, 8, 8, *[8] * 6, *ft)
    assert (len(packed), _bus_us(packed)) == (11, pytest.approx(1405.0))
    one_of_three = _cc_frames(0, 4, 4, 8, 8)
    assert (len(one_of_three), _bus_us(one_of_three)) == (5, pytest.approx(515.0))
    # CANopen-FD per node: FD SYNC, RPDO 4 B, TPDO1+TPDO2 merged (15 B -> 16), F/T 24 B.
    fd_per_node = _fd_frames(0, *[4] * 6, *[16] * 6, 24)
    assert (len(fd_per_node), round(_bus_us(fd_per_node))) == (14, 857)
    fd_packed = _fd_frames(24, *[12] * 6, 24)
    assert (len(fd_packed), round(_bus_us(fd_packed))) == (8, 567)


def test_without_brs_fd_runs_at_nominal() -> None:
    t = frame_time_ns(64, nominal_bitrate=MBIT, fd=True)
    assert t / 1e3 == pytest.approx(712.0)
