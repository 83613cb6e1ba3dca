"""Every cyclic / NMT / EMCY frame round-trips, and decoders raise only FrameError on junk."""

from __future__ import annotations

import contextlib

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import FrameError
from hil.fieldbus import ftsensor, pdo

node = st.integers(1, 127)
u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-32768, 32767)
i32 = st.integers(-(2**31), 2**31 - 1)


@given(node, u16, i16)
def test_rpdo1_roundtrip(n: int, cw: int, tq: int) -> None:
    m = pdo.encode_rpdo1(n, cw, tq)
    assert m.arbitration_id == 0x200 + n and len(m.data) == 4
    assert pdo.decode_rpdo1(m) == (n, cw, tq)


@given(node, u16, i32, i16)
def test_tpdo1_roundtrip(n: int, sw: int, pos: int, tq: int) -> None:
    m = pdo.encode_tpdo1(n, sw, pos, tq)
    assert m.arbitration_id == 0x180 + n and len(m.data) == 8
    assert pdo.decode_tpdo1(m) == (n, sw, pos, tq)


@given(node, i32, u16, st.integers(-128, 127))
def test_tpdo2_roundtrip(n: int, vel: int, err: int, mode: int) -> None:
    m = pdo.encode_tpdo2(n, vel, err, mode)
    assert m.arbitration_id == 0x280 + n and len(m.data) == 7
    assert pdo.decode_tpdo2(m) == (n, vel, err, mode)


@given(node, u16, i32, i32, i16)
def test_fd_tpdo_roundtrip(n: int, sw: int, pos: int, vel: int, tq: int) -> None:
    m = pdo.encode_fd_tpdo(n, sw, pos, vel, tq)
    assert m.is_fd and len(m.data) == 12
    assert pdo.decode_fd_tpdo(m) == (n, sw, pos, vel, tq)


@given(st.lists(st.tuples(u16, i16), min_size=1, max_size=16))
def test_fd_command_roundtrip(slots: list[tuple[int, int]]) -> None:
    m = pdo.encode_fd_command(slots)
    assert m.is_fd and m.arbitration_id == pdo.FD_COMMAND_ID
    assert len(m.data) in pdo.FD_LENGTHS and len(m.data) >= 4 * len(slots)
    assert pdo.decode_fd_command(m, len(slots)) == slots
    for i, s in enumerate(slots):
        assert pdo.decode_fd_command_slot(m, i, len(slots)) == s


def test_fd_command_six_joints_is_24_bytes() -> None:
    assert pdo.fd_command_length(6) == 24
    assert pdo.fd_command_length(3) == 12
    assert pdo.fd_length(13) == 16
    with pytest.raises(FrameError):
        pdo.fd_length(65)


def test_sync_roundtrip() -> None:
    assert pdo.decode_sync(pdo.encode_sync()) is None
    for c in (1, 17, 240):
        assert pdo.decode_sync(pdo.encode_sync(c)) == c
    with pytest.raises(FrameError):
        pdo.encode_sync(0)
    with pytest.raises(FrameError):
        pdo.decode_sync(can.Message(arbitration_id=0x80, data=b"\x01\x02", is_extended_id=False))


@given(node, st.sampled_from(pdo.HB_STATES))
def test_heartbeat_roundtrip(n: int, state: int) -> None:
    assert pdo.decode_heartbeat(pdo.encode_heartbeat(n, state)) == (n, state)


@given(node, u16, st.integers(0, 255), st.binary(max_size=5))
def test_emcy_roundtrip(n: int, code: int, reg: int, vendor: bytes) -> None:
    e = pdo.decode_emcy(pdo.encode_emcy(n, code, reg, vendor))
    assert (e.node_id, e.error_code, e.error_register) == (n, code, reg)
    assert e.vendor == vendor.ljust(5, b"\x00")


@given(st.sampled_from(pdo.NMT_COMMANDS), st.integers(0, 127))
def test_nmt_roundtrip(cmd: int, n: int) -> None:
    assert pdo.decode_nmt(pdo.encode_nmt(cmd, n)) == (cmd, n)


def test_encoders_reject_out_of_range() -> None:
    with pytest.raises(FrameError):
        pdo.encode_rpdo1(1, 0x10000, 0)
    with pytest.raises(FrameError):
        pdo.encode_tpdo1(1, 0, 2**31, 0)
    with pytest.raises(FrameError):
        pdo.encode_rpdo1(0, 0, 0)
    with pytest.raises(FrameError):
        pdo.encode_fd_command([(0, 40000)])


def test_wrong_length_and_id_rejected() -> None:
    good = pdo.encode_tpdo1(3, 0x237, 10, 5)
    short = can.Message(
        arbitration_id=good.arbitration_id, data=good.data[:7], is_extended_id=False
    )
    with pytest.raises(FrameError, match="length 7"):
        pdo.decode_tpdo1(short)
    with pytest.raises(FrameError):
        pdo.decode_rpdo1(good)  # a TPDO1 id is not an RPDO1
    ext = can.Message(arbitration_id=0x183, data=good.data, is_extended_id=True)
    with pytest.raises(FrameError):
        pdo.decode_tpdo1(ext)


def _decoders() -> list:
    return [
        pdo.decode_sync,
        pdo.decode_rpdo1,
        pdo.decode_tpdo1,
        pdo.decode_tpdo2,
        pdo.decode_fd_tpdo,
        pdo.decode_heartbeat,
        pdo.decode_emcy,
        pdo.decode_nmt,
        lambda m: pdo.decode_fd_command(m, 6),
        lambda m: pdo.decode_fd_command_slot(m, 2, 6),
        ftsensor.decode_ft_a,
        ftsensor.decode_ft_b,
    ]


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 0x7FF),
    st.binary(max_size=64),
    st.booleans(),
    st.booleans(),
)
def test_decoders_raise_only_frame_error(can_id: int, data: bytes, ext: bool, fd: bool) -> None:
    msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=ext, is_fd=fd, check=False)
    for dec in _decoders():
        with contextlib.suppress(FrameError):
            dec(msg)
