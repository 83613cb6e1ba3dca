"""Smoke tests of the real Linux SocketCAN stack on vcan, run inside the qemu VM.

`python tools/vcan_vm.py pytest` boots the VM, creates vcan0..vcan2 with the CAN FD MTU (72)
and vcan3 with the classical MTU (16), and runs `pytest -m vcan` there. On the host these
tests are deselected (`-m "not vcan"`); run anywhere else they fail loudly through the
module guard below, never skip. Everything is lock-step (send, then wait for that frame
with a generous bound): inside software emulation there is no real time to pace against.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

pytestmark = pytest.mark.vcan

# Bound on waiting for one frame: software emulation is slow, but a lost frame must not hang.
RECV_TIMEOUT_S = 10.0
ARPHRD_CAN = 280  # include/uapi/linux/if_arp.h
CAN_MTU = 16
CANFD_MTU = 72
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
CHANNELS = tuple(os.environ.get("HIL_VCAN_CHANNELS", "vcan0,vcan1,vcan2,vcan3").split(","))


def _net(name: str) -> Path:
    return Path("/sys/class/net") / name


def _mtu(name: str) -> int:
    return int((_net(name) / "mtu").read_text())


@pytest.fixture(autouse=True, scope="module")
def _require_socketcan() -> None:
    """Fail (never skip) when this is not a kernel with AF_CAN and the runner's vcan set."""
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (AttributeError, OSError) as exc:
        pytest.fail(f"AF_CAN/CAN_RAW unavailable on this kernel ({exc}): the vcan tests run "
                    "inside the VM: `python tools/vcan_vm.py pytest`", pytrace=False)
    sock.close()
    missing = [n for n in ("vcan0", "vcan1", "vcan2") if not _net(n).exists()]
    if missing:
        pytest.fail(f"vcan interfaces {missing} missing: run through "
                    "`python tools/vcan_vm.py pytest`, which creates them", pytrace=False)


@pytest.fixture
def pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two independent sockets on vcan0 (CAN FD enabled): sender and receiver."""
    tx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    rx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def _roundtrip(tx: can.BusABC, rx: can.BusABC, msg: can.Message) -> can.Message:
    tx.send(msg)
    got = rx.recv(timeout=RECV_TIMEOUT_S)
    assert got is not None, f"frame {msg} not received within {RECV_TIMEOUT_S} s"
    return got


def test_interfaces_are_vcan_with_fd_mtu() -> None:
    for name in ("vcan0", "vcan1", "vcan2"):
        assert int((_net(name) / "type").read_text()) == ARPHRD_CAN, name
        assert _mtu(name) == CANFD_MTU, name
        assert (_net(name) / "operstate").read_text().strip() in ("up", "unknown"), name
        assert int((_net(name) / "flags").read_text(), 16) & 0x1, f"{name} is not IFF_UP"


def test_classical_frames_all_dlcs(pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = pair
    for dlc in range(9):
        data = bytes((0x11 * (i + 1) + dlc) & 0xFF for i in range(dlc))
        got = _roundtrip(tx, rx, can.Message(arbitration_id=0x123, data=data,
                                             is_extended_id=False))
        assert (got.arbitration_id, got.dlc, bytes(got.data)) == (0x123, dlc, data)
        assert not got.is_extended_id and not got.is_fd and not got.is_remote_frame
        assert got.channel == "vcan0"
    # Own frames are not looped back to the sending socket (receive_own_messages=False).
    assert tx.recv(timeout=0.2) is None


def test_extended_ids(pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = pair
    for can_id in (0x0, 0x7FF, 0x800, 0x12345, 0x1FFFFFFF):
        got = _roundtrip(tx, rx, can.Message(arbitration_id=can_id, data=b"\xde\xad",
                                             is_extended_id=True))
        assert got.is_extended_id and got.arbitration_id == can_id
        assert bytes(got.data) == b"\xde\xad"
    # 11-bit and 29-bit frames with the same numeric ID are different frames on the wire.
    got = _roundtrip(tx, rx, can.Message(arbitration_id=0x100, is_extended_id=False))
    assert not got.is_extended_id and got.arbitration_id == 0x100


def test_remote_frames(pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = pair
    for dlc in (0, 4, 8):
        got = _roundtrip(tx, rx, can.Message(arbitration_id=0x701, is_remote_frame=True,
                                             dlc=dlc, is_extended_id=False))
        assert got.is_remote_frame and got.dlc == dlc and got.arbitration_id == 0x701


def test_canfd_brs_all_lengths(pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = pair
    for length in FD_LENGTHS:
        data = bytes((7 * i + length) & 0xFF for i in range(length))
        got = _roundtrip(tx, rx, can.Message(arbitration_id=0x18FF0001, data=data, is_fd=True,
                                             bitrate_switch=True, is_extended_id=True))
        assert got.is_fd and got.bitrate_switch and not got.error_state_indicator
        assert got.dlc == length and bytes(got.data) == data
    # Without BRS the flag stays clear: the flag is carried, not invented.
    got = _roundtrip(tx, rx, can.Message(arbitration_id=0x42, data=bytes(64), is_fd=True,
                                         bitrate_switch=False, is_extended_id=False))
    assert got.is_fd and not got.bitrate_switch and got.dlc == 64


def test_canfd_refused_on_classical_mtu() -> None:
    classical = [n for n in CHANNELS if _net(n).exists() and _mtu(n) == CAN_MTU]
    assert classical, (f"no classical-MTU vcan among {CHANNELS}: the pytest runner creates "
                       "vcan3 with MTU 16 (`python tools/vcan_vm.py pytest`)")
    name = classical[0]
    bus = can.Bus(interface="socketcan", channel=name, fd=True)
    rx = can.Bus(interface="socketcan", channel=name)
    try:
        with pytest.raises(can.CanError):
            bus.send(can.Message(arbitration_id=0x10, data=bytes(64), is_fd=True))
        # Classical frames still pass on the same interface.
        got = _roundtrip(bus, rx, can.Message(arbitration_id=0x10, data=b"\x01\x02",
                                              is_extended_id=False))
        assert not got.is_fd and bytes(got.data) == b"\x01\x02"
    finally:
        bus.shutdown()
        rx.shutdown()


def test_kernel_timestamps(pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = pair
    stamps = []
    for i in range(5):
        before = time.time()
        got = _roundtrip(tx, rx, can.Message(arbitration_id=0x200 + i, is_extended_id=False))
        after = time.time()
        # SO_TIMESTAMPNS: the kernel stamps the frame on receive, in wall-clock time,
        # between our send and our read of it.
        assert before - 1e-3 <= got.timestamp <= after + 1e-3, (before, got.timestamp, after)
        stamps.append(got.timestamp)
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def test_interfaces_are_separate_buses() -> None:
    buses = {n: can.Bus(interface="socketcan", channel=n, fd=True)
             for n in ("vcan0", "vcan1", "vcan2")}
    senders = {n: can.Bus(interface="socketcan", channel=n, fd=True)
               for n in ("vcan0", "vcan1", "vcan2")}
    try:
        for k, name in enumerate(("vcan0", "vcan1", "vcan2")):
            senders[name].send(can.Message(arbitration_id=0x300 + k, data=bytes([k]),
                                           is_extended_id=False))
        for k, name in enumerate(("vcan0", "vcan1", "vcan2")):
            got = buses[name].recv(timeout=RECV_TIMEOUT_S)
            assert got is not None and got.arbitration_id == 0x300 + k
            assert got.channel == name and bytes(got.data) == bytes([k])
            # Exactly one frame per bus: nothing leaked across from the other two.
            assert buses[name].recv(timeout=0.3) is None
    finally:
        for bus in (*buses.values(), *senders.values()):
            bus.shutdown()


def test_receive_filters_in_kernel() -> None:
    rx = can.Bus(interface="socketcan", channel="vcan1",
                 can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    tx = can.Bus(interface="socketcan", channel="vcan1")
    try:
        sent = [(0x0FF, False), (0x100, False), (0x100, True), (0x105, False),
                (0x110, False), (0x200, False), (0x10E, False), (0x1100, True)]
        for can_id, ext in sent:
            tx.send(can.Message(arbitration_id=can_id, is_extended_id=ext))
        tx.send(can.Message(arbitration_id=0x10F, is_extended_id=False))  # sentinel, passes
        got: list[tuple[int, bool]] = []
        while True:
            msg = rx.recv(timeout=RECV_TIMEOUT_S)
            assert msg is not None, f"sentinel 0x10F not received; so far {got}"
            got.append((msg.arbitration_id, msg.is_extended_id))
            if msg.arbitration_id == 0x10F:
                break
        # Frames arrive in send order on one vcan; only 11-bit IDs 0x100..0x10F pass.
        assert got == [(0x100, False), (0x105, False), (0x10E, False), (0x10F, False)]
    finally:
        rx.shutdown()
        tx.shutdown()


def test_open_bus_gives_socketcan_a_deep_receive_queue() -> None:
    """A master that configures its buses one after the other leaves the others unread for
    a while; the default queue (~170-300 frames) overflowed in the emulated VM. open_bus asks
    for 4 MiB, forced past rmem_max as root (the kernel reports twice what it keeps)."""
    from hil.transport.bus import SOCKETCAN_RCVBUF_BYTES, BusSpec, open_bus

    tx = can.Bus(interface="socketcan", channel="vcan1")
    rx = open_bus(BusSpec(interface="socketcan", channel="vcan1"))
    try:
        granted = rx.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # type: ignore[attr-defined]
        assert granted >= SOCKETCAN_RCVBUF_BYTES if os.geteuid() == 0 else granted > 0
        # 2000 frames sent while nobody reads: every one is still there, in order.
        for i in range(2000):
            tx.send(can.Message(arbitration_id=0x700 + (i % 64), is_extended_id=False,
                                data=i.to_bytes(2, "little")))
        for i in range(2000):
            got = rx.recv(timeout=RECV_TIMEOUT_S)
            assert got is not None, f"frame {i} of 2000 lost"
            assert int.from_bytes(got.data, "little") == i
    finally:
        tx.shutdown()
        rx.shutdown()
