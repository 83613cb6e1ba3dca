"""The declared batch interface (hil/transport/batch.py) reaches the bottom of a wrapper
stack: RecordedBus(FaultyBus(bus)) forwards wait_for_peer, send_batch and recv_batch, and
a plain python-can bus gets the frame-by-frame meaning."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import can

from hil.recording.reader import open_recording
from hil.recording.recorder import Recorder
from hil.transport.batch import BatchBus, recv_batch, send_batch, wait_for_peer
from hil.transport.busset import BusSet
from hil.transport.faults import FaultPlan, FaultyBus


class FakeBatchBus(BatchBus):
    """Counts the batch calls it gets; frames fed to `rx` come back as one batch."""

    def __init__(self) -> None:
        self.peer_waits: list[float] = []
        self.batches: list[list[int]] = []
        self.rx: deque[can.Message] = deque()
        super().__init__(channel="fake")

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
        return True


class PlainBus(can.BusABC):
    def __init__(self) -> None:
        self.sent: list[int] = []
        super().__init__(channel="plain")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg.arbitration_id)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def _msg(i: int) -> can.Message:
    return can.Message(arbitration_id=i, is_extended_id=False, data=bytes(2))


def test_wait_for_peer_and_batches_reach_the_bottom_of_recorded_faulty_bus(tmp_path: Path) -> None:
    bottom = FakeBatchBus()
    with Recorder(tmp_path / "r.mcap") as rec:
        buses = BusSet({"can0": FaultyBus(bottom, FaultPlan(rules=()), name="can0")}, recorder=rec,
                       process="controller")
        assert buses.wait_for_peer("can0", 1.5)
        assert bottom.peer_waits == [1.5]  # not skipped two wrappers down
        buses.send_all("can0", [_msg(0x201), _msg(0x202), _msg(0x80)])
        assert bottom.batches == [[0x201, 0x202, 0x80]]  # one batch through both wrappers
        bottom.rx.extend([_msg(0x181), _msg(0x182)])
        got = [buses.recv(0.0), buses.recv(0.0)]
        assert [g[1].arbitration_id for g in got if g is not None] == [0x181, 0x182]
    frames = list(open_recording(tmp_path / "r.mcap").iter_frames())
    assert sorted(f.msg.arbitration_id for f in frames) == [0x80, 0x181, 0x182, 0x201, 0x202]


def test_a_plain_bus_gets_the_frame_by_frame_meaning() -> None:
    plain = PlainBus()
    assert wait_for_peer(plain, 0.1) is True
    send_batch(plain, [_msg(1), _msg(2)])
    assert plain.sent == [1, 2]
    assert recv_batch(plain, 0.0) == []
