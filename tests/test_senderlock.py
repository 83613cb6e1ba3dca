"""SenderLock forwards the batch interface and the peer wait, and checks every frame of a batch.

Without the forwarding a Zenoh sample of nine frames came through the sender lock one
`recv()` at a time (and recorded one by one), and `wait_for_peer` answered True at once,
skipping Zenoh's discovery wait: both were silent (the frames still arrived).
"""

from __future__ import annotations

import can
import pytest

from hil.transport.batch import BatchBus, recv_batch, wait_for_peer
from hil.transport.senderlock import SenderLock, StrangerFrame
from hil.transport.zenoh_codec import ZenohMessage


def _zmsg(can_id: int, sender: int) -> ZenohMessage:
    m = ZenohMessage(arbitration_id=can_id, data=b"\x01", is_extended_id=False)
    m.sender_id, m.sender_timestamp_ns, m.seq = sender, 0, 0
    return m


class _Inner(BatchBus):
    """Hands out prepared batches; records how it was asked."""

    def __init__(self, batches: list[list[can.Message]], peer_ready: bool) -> None:
        self.batches = batches
        self.peer_ready = peer_ready
        self.batch_calls = 0
        self.waited: list[float] = []
        super().__init__(channel="inner")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise AssertionError("a batch bus under the lock must be read by batch")

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        self.batch_calls += 1
        return self.batches.pop(0) if self.batches else []

    def wait_for_peer(self, timeout_s: float) -> bool:
        self.waited.append(timeout_s)
        return self.peer_ready


def test_a_batch_from_the_peer_comes_through_in_one_call() -> None:
    batch: list[can.Message] = [_zmsg(0x181 + i, sender=7) for i in range(8)]
    inner = _Inner([batch], peer_ready=True)
    lock = SenderLock(inner, name="can0")
    got = recv_batch(lock, 0.1)
    assert [m.arbitration_id for m in got] == [0x181 + i for i in range(8)]
    assert inner.batch_calls == 1 and lock.peer == 7 and lock.strangers == 0
    lock.shutdown()


def test_a_stranger_inside_a_batch_is_refused() -> None:
    inner = _Inner([[_zmsg(0x181, 7)], [_zmsg(0x182, 7), _zmsg(0x110, 9)]], peer_ready=True)
    seen: list[int] = []
    lock = SenderLock(inner, name="can0", on_stranger=lambda sid, m: seen.append(sid))
    assert len(recv_batch(lock, 0.1)) == 1
    with pytest.raises(StrangerFrame, match="0x110 from a second sender"):
        recv_batch(lock, 0.1)
    assert lock.strangers == 1 and seen == [9]
    lock.shutdown()


@pytest.mark.parametrize("ready", [True, False])
def test_the_peer_wait_reaches_the_transport(ready: bool) -> None:
    inner = _Inner([], peer_ready=ready)
    lock = SenderLock(inner, name="can0")
    assert wait_for_peer(lock, 2.5) is ready
    assert inner.waited == [2.5]
    lock.shutdown()
