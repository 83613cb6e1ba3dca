"""The sender lock (hil/transport/senderlock.py) in the process, without a run: the first
sender is the peer, a second sender's frame is refused, counted, reported once and stops
the run, frames without a sender id pass, and the batch interface reaches the bus below
(`hil.transport.batch`: every wrapper must forward it)."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import can
import pytest

from hil.errors import SafetyStop
from hil.recording.reader import open_recording
from hil.recording.recorder import Recorder
from hil.transport.batch import BatchBus, recv_batch, send_batch, wait_for_peer
from hil.transport.busset import BusSet
from hil.transport.senderlock import SenderLock, StrangerFrame
from hil.transport.zenoh_bus import ZenohMessage

PEER, STRANGER, OTHER = 0x1111, 0x2222, 0x3333


def _zm(can_id: int, sender: int) -> ZenohMessage:
    m = ZenohMessage(arbitration_id=can_id, is_extended_id=False, data=bytes([can_id & 0xFF]))
    m.sender_id, m.seq, m.sender_timestamp_ns = sender, 0, 0
    return m


class Inner(BatchBus):
    """Hands out what is queued in `rx` (all of it per recv_batch), records what is sent."""

    def __init__(self) -> None:
        self.rx: deque[can.Message] = deque()
        self.batches: list[list[int]] = []
        self.peer_waits: list[float] = []
        self.closed = False
        self.channel_info = "fake-inner"
        super().__init__(channel="inner")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.batches.append([msg.arbitration_id])

    def send_batch(self, msgs: list[can.Message]) -> None:
        self.batches.append([m.arbitration_id for m in msgs])

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.rx.popleft() if self.rx else None), False

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        out = list(self.rx)
        self.rx.clear()
        return out

    def wait_for_peer(self, timeout_s: float) -> bool:
        self.peer_waits.append(timeout_s)
        return False  # no peer yet: the wrapper must say so, not True

    def shutdown(self) -> None:
        self.closed = True
        super().shutdown()


def test_the_first_sender_is_the_peer_and_a_second_one_stops_the_run() -> None:
    inner = Inner()
    reported: list[tuple[int, int]] = []
    lock = SenderLock(inner, name="can0", on_stranger=lambda sid, m: reported.append((sid, m.arbitration_id)))
    inner.rx.extend([_zm(0x181, PEER), _zm(0x182, PEER)])
    assert [lock.recv(0).arbitration_id for _ in range(2)] == [0x181, 0x182]  # type: ignore[union-attr]
    assert lock.peer == PEER and lock.strangers == 0
    inner.rx.append(_zm(0x200, STRANGER))
    with pytest.raises(StrangerFrame) as exc:
        lock.recv(0)
    assert isinstance(exc.value, SafetyStop)  # the controller's safe stop handles it
    text = str(exc.value)
    assert text.startswith("bus can0: frame 0x200 from a second sender")
    assert f"{STRANGER:016x}" in text and f"peer is {PEER:016x}" in text
    # The same stranger again: refused and counted, reported once; a new one is reported.
    inner.rx.extend([_zm(0x201, STRANGER), _zm(0x202, OTHER)])
    for _ in range(2):
        with pytest.raises(StrangerFrame):
            lock.recv(0)
    assert lock.strangers == 3 and reported == [(STRANGER, 0x200), (OTHER, 0x202)]
    inner.rx.append(_zm(0x183, PEER))  # the peer's frames still pass
    got = lock.recv(0)
    assert got is not None and got.arbitration_id == 0x183 and lock.peer == PEER


def test_frames_without_a_sender_id_pass_and_pick_no_peer() -> None:
    inner = Inner()
    lock = SenderLock(inner)
    inner.rx.append(can.Message(arbitration_id=0x80, is_extended_id=False))  # SocketCAN-like
    got = lock.recv(0)
    assert got is not None and got.arbitration_id == 0x80
    assert lock.peer is None and lock.strangers == 0
    assert lock.recv(0) is None
    assert lock.name == "fake-inner" and lock.channel_info == "senderlock:fake-inner"  # named after inner


def test_the_batch_interface_reaches_the_bus_below() -> None:
    inner = Inner()
    lock = SenderLock(inner, name="can0")
    assert wait_for_peer(lock, 0.5) is False and inner.peer_waits == [0.5]
    send_batch(lock, [can.Message(arbitration_id=i, is_extended_id=False) for i in (1, 2, 3)])
    lock.send(can.Message(arbitration_id=4, is_extended_id=False))
    assert inner.batches == [[1, 2, 3], [4]]  # one batch stays one batch
    inner.rx.extend([_zm(0x181, PEER), _zm(0x182, PEER), _zm(0x183, PEER)])
    assert [m.arbitration_id for m in recv_batch(lock, 0)] == [0x181, 0x182, 0x183]
    # A stranger anywhere in what is ready stops the run; none of it is delivered.
    inner.rx.extend([_zm(0x184, PEER), _zm(0x300, STRANGER)])
    with pytest.raises(StrangerFrame, match="0x300"):
        recv_batch(lock, 0)
    assert lock.strangers == 1
    lock.shutdown()
    assert inner.closed


def test_through_a_recorded_bus_set(tmp_path: Path) -> None:
    """The stack the nodes use (BusSet -> RecordedBus -> SenderLock -> bus): the master's
    wait for its peer and the cycle's batch go through to the bus at the bottom."""
    path = tmp_path / "lock.mcap"
    inner = Inner()
    with Recorder(path) as rec:
        buses = BusSet({"can0": SenderLock(inner, name="can0")}, recorder=rec, process="controller")
        assert buses.wait_for_peer("can0", 0.25) is False and inner.peer_waits == [0.25]
        buses.send_all("can0", [can.Message(arbitration_id=i, is_extended_id=False) for i in (5, 6)])
        assert inner.batches == [[5, 6]]
        inner.rx.extend([_zm(0x181, PEER), _zm(0x182, PEER)])
        got = [buses.recv(0), buses.recv(0)]
        assert [g[1].arbitration_id if g else None for g in got] == [0x181, 0x182]
        buses.close()
    frames = [(f.direction, f.msg.arbitration_id) for f in open_recording(path, strict=True).iter_frames()]
    assert sorted(frames) == [("rx", 0x181), ("rx", 0x182), ("tx", 5), ("tx", 6)]
