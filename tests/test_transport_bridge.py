"""CanBridge: frames from a virtual bus forwarded to a Zenoh bus and back (the "Zenoh bus
bridges to a SocketCAN bus on another host" case, with `virtual` standing in for SocketCAN
and a second Zenoh peer for the other host)."""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from hil.errors import ConfigError
from hil.transport.bridge import CanBridge
from hil.transport.zenoh_bus import ZenohBus
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint


@pytest.mark.zenoh
def test_virtual_to_zenoh_and_back() -> None:
    ch = f"br-{uuid.uuid4().hex[:8]}"
    port = free_tcp_port()
    local_node = can.Bus(interface="virtual", channel=ch, ignore_config=True)  # a drive on "SocketCAN"
    bridge_side = can.Bus(interface="virtual", channel=ch, ignore_config=True)
    z_bridge = ZenohBus("br", listen=[tcp_endpoint(port)], fd=True)
    z_remote = ZenohBus("br", connect=[tcp_endpoint(port)], fd=True)  # the controller, elsewhere
    try:
        assert z_bridge.wait_for_peer(5) and z_remote.wait_for_peer(5)
        with CanBridge(bridge_side, z_bridge, queue_size=2048) as bridge:
            n = 300
            for i in range(n):
                local_node.send(can.Message(arbitration_id=0x180 + (i % 6), is_extended_id=False,
                                            data=i.to_bytes(2, "little")))
            got = [z_remote.recv(2.0) for _ in range(n)]
            assert all(m is not None for m in got)
            assert [int.from_bytes(m.data, "little") for m in got if m] == list(range(n))
            assert [m.arbitration_id for m in got if m] == [0x180 + (i % 6) for i in range(n)]
            # and back: the remote controller's FD frame reaches the local node unchanged
            cmd = can.Message(arbitration_id=0x12345, is_extended_id=True, is_fd=True,
                              bitrate_switch=True, data=bytes(range(48)))
            z_remote.send(cmd)
            back = local_node.recv(2.0)
            assert back is not None and back.is_fd and back.bitrate_switch and back.is_extended_id
            assert back.arbitration_id == 0x12345 and bytes(back.data) == bytes(range(48))
            # nothing loops: no echo of the forwarded frames on either side
            assert local_node.recv(0.2) is None and z_remote.recv(0.2) is None
        stats = bridge.stats()
        assert stats["a->b"].forwarded == n and stats["b->a"].forwarded == 1
        assert stats["a->b"].dropped_queue_full == 0 and stats["a->b"].send_errors == 0
        assert bridge.errors == []
    finally:
        for bus in (local_node, bridge_side, z_bridge, z_remote):
            bus.shutdown()


def test_bounded_queue_drops_and_counts() -> None:
    ch_a = f"qa-{uuid.uuid4().hex[:8]}"
    src_node = can.Bus(interface="virtual", channel=ch_a, ignore_config=True)
    a = can.Bus(interface="virtual", channel=ch_a, ignore_config=True)
    gate = threading.Event()
    sent: list[int] = []

    class StalledBus(can.BusABC):  # a destination that blocks until the gate opens
        def __init__(self) -> None:
            super().__init__(channel="stalled")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            assert gate.wait(10.0)
            if msg.arbitration_id == 0x7FF:
                raise can.CanOperationError("bus off")
            sent.append(msg.arbitration_id)

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            return None, False

    dst = StalledBus()
    bridge = CanBridge(a, dst, one_way=True, queue_size=4).start()
    for i in range(20):
        src_node.send(can.Message(arbitration_id=i, is_extended_id=False))
    deadline = time.monotonic() + 5.0
    while bridge.stats()["a->b"].dropped_queue_full < 15 and time.monotonic() < deadline:
        time.sleep(0.01)
    gate.set()
    # the failing frame goes in only once the queue has drained: sent earlier, it could meet
    # a still-full queue and be dropped instead of failing in send (seen in CI under load)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        s = bridge.stats()["a->b"]
        if s.forwarded + s.dropped_queue_full == 20:
            break
        time.sleep(0.01)
    src_node.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))  # will fail to send
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        s = bridge.stats()["a->b"]
        if s.forwarded + s.dropped_queue_full + s.send_errors == 21:
            break
        time.sleep(0.01)
    bridge.stop()
    s = bridge.stats()["a->b"]
    # 4 queued + at most 1 in the stalled send survive; the rest is dropped, never blocking rx
    assert s.forwarded in (4, 5) and s.forwarded + s.dropped_queue_full == 20, s
    assert s.send_errors == 1
    assert sent == sorted(sent) and len(sent) == s.forwarded
    for bus in (src_node, a, dst):
        bus.shutdown()


def test_receive_own_messages_would_loop() -> None:
    ch = f"l-{uuid.uuid4().hex[:8]}"
    a = can.Bus(interface="virtual", channel=ch, receive_own_messages=True, ignore_config=True)
    b = can.Bus(interface="virtual", channel=ch + "x", ignore_config=True)
    with pytest.raises(ConfigError, match="loop"):
        CanBridge(a, b)
    a.shutdown()
    b.shutdown()


class _FailingBus(can.BusABC):
    """recv raises after `good` frames (a bus that went away); send always fails."""

    def __init__(self, good: int = 0) -> None:
        self.good = good
        super().__init__(channel="failing")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanError("tx: bus off")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.good > 0:
            self.good -= 1
            return can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"), False
        raise can.CanError("rx: device gone")


def test_a_failing_source_ends_its_direction_and_send_errors_are_counted() -> None:
    src = _FailingBus(good=3)
    dst = _FailingBus()
    br = CanBridge(src, dst, one_way=True, name="fail").start()
    assert br.start() is br  # starting twice is a no-op
    deadline = time.monotonic() + 10.0  # a bound on a hang, not a timing claim
    while br._dirs[0].error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    br.stop()
    d = br._dirs[0]
    assert isinstance(d.error, can.CanError) and "device gone" in str(d.error)
    s = br.stats()["a->b"]
    assert (s.forwarded, s.send_errors, s.dropped_queue_full) == (0, 3, 0)
    assert br.errors == [d.error]


def test_queue_size_must_be_positive() -> None:
    a = can.Bus(interface="virtual", channel=f"q-{uuid.uuid4().hex}")
    try:
        with pytest.raises(ConfigError, match="queue_size must be > 0, got 0"):
            CanBridge(a, a, queue_size=0)
    finally:
        a.shutdown()
