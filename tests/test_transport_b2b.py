"""Back-to-back tests: two buses on one channel, one test class, every transport.

Modelled on python-can's test/back2back_test.py. Parametrized over:
- `virtual`: python-can's in-process bus, a unique channel per test;
- `zenoh`: two ZenohBus peers on loopback (one listens, one connects), fresh port per test;
- `zenoh-router`: a ZenohBus in router mode and one in client mode (the topology for more
  than two nodes on a bus: peers without gossip do not relay for each other);
- `socketcan`: two sockets on vcan0 (or $HIL_VCAN_CHANNEL), marked `vcan`. The host run
  deselects it (`-m "not vcan"`); inside the VM runner (`-m vcan`) it runs, and if the
  interface is missing it fails: it is never skipped.
"""

from __future__ import annotations

import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest
from can.interfaces.socketcan import SocketcanBus

from hil.transport.zenoh_bus import ZenohBus
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint

PairFactory = Callable[..., tuple[can.BusABC, can.BusABC]]
RECV_TIMEOUT_S = 2.0  # generous: the VM emulates a CPU; a missing frame still fails fast enough

TRANSPORTS = [
    "virtual",
    pytest.param("zenoh", marks=pytest.mark.zenoh),
    pytest.param("zenoh-router", marks=pytest.mark.zenoh),
    pytest.param("socketcan", marks=pytest.mark.vcan),
]


def _open(transport: str, role: str, ctx: dict[str, Any], **kw: Any) -> can.BusABC:
    if transport == "virtual":
        return can.Bus(interface="virtual", channel=ctx["channel"], ignore_config=True, **kw)
    if transport.startswith("zenoh"):
        router = transport == "zenoh-router"
        if role == "a":
            return can.Bus(interface="zenoh", channel=ctx["channel"], ignore_config=True, fd=True,
                           listen=[tcp_endpoint(ctx["port"])], mode="router" if router else "peer", **kw)
        return can.Bus(interface="zenoh", channel=ctx["channel"], ignore_config=True, fd=True,
                       connect=[tcp_endpoint(ctx["port"])], mode="client" if router else "peer", **kw)
    if transport == "socketcan":
        bus = can.Bus(interface="socketcan", channel=os.environ.get("HIL_VCAN_CHANNEL", "vcan0"),
                      ignore_config=True, fd=True, **kw)
        assert isinstance(bus, SocketcanBus)
        # vcan drops frames when a socket's receive buffer is full (measured: 88 of a 1000-frame
        # burst inside the emulated VM); give the test's sockets room, as a logger would.
        bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        return bus
    raise AssertionError(transport)


@pytest.fixture(params=TRANSPORTS)
def make_pair(request: pytest.FixtureRequest) -> Iterator[PairFactory]:
    transport: str = request.param
    opened: list[can.BusABC] = []
    ctx = {"channel": f"b2b-{uuid.uuid4().hex[:12]}", "port": free_tcp_port()}

    def factory(a_kw: dict[str, Any] | None = None, b_kw: dict[str, Any] | None = None
                ) -> tuple[can.BusABC, can.BusABC]:
        a = _open(transport, "a", ctx, **(a_kw or {}))
        opened.append(a)
        b = _open(transport, "b", ctx, **(b_kw or {}))
        opened.append(b)
        for bus in (a, b):
            if isinstance(bus, ZenohBus):
                assert bus.wait_for_peer(5.0), f"{bus} found no peer within 5 s"
        return a, b

    yield factory
    for bus in opened:
        bus.shutdown()
    for bus in opened:
        if isinstance(bus, ZenohBus):
            s = bus.stats()
            assert s.rx_malformed == 0 and s.rx_lost == 0 and s.rx_queue_full == 0, s


def _recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(RECV_TIMEOUT_S)
    assert msg is not None, f"{bus}: no frame within {RECV_TIMEOUT_S} s"
    return msg


def _assert_same(sent: can.Message, got: can.Message) -> None:
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.is_remote_frame == sent.is_remote_frame
    assert got.is_error_frame == sent.is_error_frame
    assert got.is_fd == sent.is_fd
    assert got.bitrate_switch == sent.bitrate_switch
    assert got.error_state_indicator == sent.error_state_indicator
    assert got.dlc == sent.dlc
    if not sent.is_remote_frame:
        assert bytes(got.data) == bytes(sent.data)


def _assert_rx(bus: can.BusABC, got: can.Message, expected: bool = True) -> None:
    """python-can's SocketCAN marks every frame that came from a socket on this host as not
    received (MSG_DONTROUTE), and on vcan every frame does: is_rx only means "from another
    host" there, so only the other interfaces are held to it."""
    if type(bus).__name__ == "SocketcanBus":
        return
    assert got.is_rx is expected


class TestBackToBack:
    def test_classical_all_dlcs_both_directions(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        for dlc in range(9):
            for src, dst in ((a, b), (b, a)):
                sent = can.Message(arbitration_id=0x100 + dlc, is_extended_id=False,
                                   data=bytes((dlc * 16 + i) & 0xFF for i in range(dlc)))
                src.send(sent)
                got = _recv(dst)
                _assert_same(sent, got)
                _assert_rx(dst, got)

    def test_extended_ids(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        for can_id in (0x0, 0x7FF, 0x800, 0x12345678, 0x1FFFFFFF):
            sent = can.Message(arbitration_id=can_id, is_extended_id=True, data=b"\x01\x02")
            a.send(sent)
            got = _recv(b)
            _assert_same(sent, got)
        # 0x123 standard and 0x123 extended are different frames
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"s"))
        assert not _recv(b).is_extended_id

    def test_remote_frames(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        for dlc in (0, 1, 4, 8):
            sent = can.Message(arbitration_id=0x700 + dlc, is_extended_id=False,
                               is_remote_frame=True, dlc=dlc)
            a.send(sent)
            got = _recv(b)
            assert got.is_remote_frame and got.dlc == dlc and got.arbitration_id == 0x700 + dlc

    def test_fd_64_bytes_brs_and_all_fd_lengths(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        sent = can.Message(arbitration_id=0x181, is_extended_id=False, is_fd=True,
                           bitrate_switch=True, data=bytes(range(64)))
        a.send(sent)
        got = _recv(b)
        _assert_same(sent, got)
        assert got.dlc == 64 and bytes(got.data) == bytes(range(64)) and got.bitrate_switch
        for n in (0, 1, 8, 12, 16, 20, 24, 32, 48, 64):
            m = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_fd=True,
                            bitrate_switch=n % 2 == 0, data=bytes([n]) * n)
            b.send(m)
            _assert_same(m, _recv(a))

    def test_burst_of_1000_keeps_order(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        n = 1000
        received: list[can.Message] = []

        def reader() -> None:
            deadline = time.monotonic() + 20.0
            while len(received) < n and time.monotonic() < deadline:
                m = b.recv(0.5)
                if m is not None:
                    received.append(m)

        t = threading.Thread(target=reader)
        t.start()
        for i in range(n):
            a.send(can.Message(arbitration_id=0x200, is_extended_id=False,
                               data=i.to_bytes(4, "little")))
        t.join(25.0)
        assert [int.from_bytes(m.data, "little") for m in received] == list(range(n))

    def test_timestamps_monotonic_and_bounded(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        t_before = time.time()
        for i in range(50):
            a.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=bytes([i])))
        got = [_recv(b) for _ in range(50)]
        t_after = time.time()
        stamps = [m.timestamp for m in got]
        assert stamps == sorted(stamps)
        # python-can convention: seconds on the time.time() clock; 10 ms slack for clock
        # granularity and the VM.
        assert t_before - 0.01 <= stamps[0] and stamps[-1] <= t_after + 0.01

    def test_filters(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        b.set_filters([{"can_id": 0x100, "can_mask": 0x7F0, "extended": False},
                       {"can_id": 0x1234, "can_mask": 0x1FFFFFFF, "extended": True}])
        for can_id, ext in ((0x100, False), (0x10F, False), (0x200, False), (0x100, True),
                            (0x1234, True), (0x234, False)):
            a.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=b"x"))
        got = []
        while (m := b.recv(0.5)) is not None:
            got.append((m.arbitration_id, m.is_extended_id))
        assert got == [(0x100, False), (0x10F, False), (0x1234, True)]
        b.set_filters(None)  # back to everything
        a.send(can.Message(arbitration_id=0x555, is_extended_id=False, data=b""))
        assert _recv(b).arbitration_id == 0x555

    def test_receive_own_messages_semantics(self, make_pair: PairFactory) -> None:
        a, b = make_pair(b_kw={"receive_own_messages": True})
        # default off: a never sees its own frame; b does see it from a
        a.send(can.Message(arbitration_id=0x301, is_extended_id=False, data=b"a"))
        got_b = _recv(b)
        assert got_b.arbitration_id == 0x301
        _assert_rx(b, got_b)
        assert a.recv(0.2) is None
        # on: b gets its own frame back, marked is_rx False; a gets it as received
        b.send(can.Message(arbitration_id=0x302, is_extended_id=False, data=b"b"))
        own = _recv(b)
        assert own.arbitration_id == 0x302 and not own.is_rx  # own frames: never rx
        got_a = _recv(a)
        assert got_a.arbitration_id == 0x302
        _assert_rx(a, got_a)
        assert b.recv(0.2) is None

    def test_timeout_returns_none_in_bounded_time(self, make_pair: PairFactory) -> None:
        a, _b = make_pair()
        t0 = time.monotonic()
        assert a.recv(0.1) is None
        dt = time.monotonic() - t0
        assert dt >= 0.09, dt  # waited (how promptly it returns is timing: bench/, not here)
        assert a.recv(0) is None

    def test_shutdown_idempotent(self, make_pair: PairFactory) -> None:
        a, b = make_pair()
        a.send(can.Message(arbitration_id=1, is_extended_id=False, data=b"z"))
        assert _recv(b).arbitration_id == 1
        b.shutdown()
        b.shutdown()
        with a:
            pass  # context-manager exit shuts down ...
        a.shutdown()  # ... and a second shutdown is harmless
