"""The controller's batch receive path against frame-by-frame delivery.

`CanopenMaster` takes a transport batch (`BusSet.recv_batch`) in one pass and decodes a
well-formed TPDO with `Feedback.take`. These tests feed the same frames once as one batch
and once one frame per receive (how the loop read them before, and how a real SocketCAN
adapter delivers them) and require the same feedback, the same anomalies, the same stop
and the same frames left unread for the next cycle.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import can
import numpy as np
import pytest

from hil.control.canopen_hw import CanopenMaster
from hil.errors import FrameError, SafetyStop
from hil.fieldbus import pdo
from hil.fieldbus.cia402 import CW_ENABLE_OPERATION
from hil.fieldbus.ftsensor import encode_ft
from hil.fieldbus.layout import load_layout
from hil.fieldbus.master import Feedback
from hil.model import load_arm
from hil.scenario import load_scenario
from hil.sensors import SensorSuite
from hil.transport.batch import BatchBus
from hil.transport.busset import BusSet


class _QueueBus(BatchBus):
    """Hands out what was queued: all of it per receive (`whole`), or one frame per receive."""

    def __init__(self, whole: bool) -> None:
        self.whole = whole
        self.q: deque[can.Message] = deque()
        self.sent: list[can.Message] = []
        self.channel_info = "queue"
        super().__init__(channel="can0")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def send_batch(self, msgs: list[can.Message]) -> None:
        self.sent.extend(msgs)

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        if not self.q:
            if timeout:
                time.sleep(min(timeout, 0.001))
            return []
        if self.whole:
            out = list(self.q)
            self.q.clear()
            return out
        return [self.q.popleft()]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        got = self.recv_batch(timeout)
        return (got[0] if got else None), False


def _master(whole: bool) -> tuple[CanopenMaster, _QueueBus]:
    layout = load_layout("canfd_1bus")
    sensors = SensorSuite.from_config(load_scenario("plane_4_1").sensors, load_arm())
    bus = _QueueBus(whole)
    hw = CanopenMaster(layout, BusSet({layout.buses[0].name: bus}), sensors)
    hw._ft_expected = 0
    hw._running = True
    for c in hw.cycles:
        hw._cws[c.name] = [CW_ENABLE_OPERATION] * len(c.node_ids)
    return hw, bus


SW = 0x1237  # OPERATION ENABLED (0x27), voltage, remote, CST follows the command


def _tpdo(node: int, pos: int, sw: int = SW) -> can.Message:
    return pdo.encode_fd_tpdo(node, sw, pos, -pos, node * 3)


def _ft(counter: int, fz: int = 40) -> list[can.Message]:
    base = load_layout("canfd_1bus").ft_bus().ft_sensor.base_id  # type: ignore[union-attr]
    return list(encode_ft(base, [1, 2, fz, 4, 5, 6], 0, counter))


def _set(counter: int, offset: int = 0) -> list[can.Message]:
    return [_tpdo(n, 100 * n + offset) for n in range(1, 7)] + _ft(counter)


# Each case: per cycle (1-based counter c), the frames queued before that cycle's read.
CASES: dict[str, Callable[[int], list[can.Message]]] = {
    "complete sets": lambda c: _set(c, c),
    "extras after the set stay for the next cycle": lambda c: [*_set(c, c), pdo.encode_heartbeat(3, pdo.HB_OPERATIONAL), _tpdo(1, 999)],
    "a duplicate in the middle": lambda c: [*_set(c, c)[:3], _tpdo(2, 555), *_set(c, c)[3:]],
    "the F/T first": lambda c: _ft(c) + _set(c, c)[:6],
    "a stray frame": lambda c: [can.Message(arbitration_id=291, data=b"\x01", is_extended_id=False), *_set(c, c)],
    "an extended id": lambda c: [can.Message(arbitration_id=385, data=bytes(12), is_extended_id=True), *_set(c, c)],
    "a short TPDO": lambda c: [*_set(c, c)[:2], can.Message(arbitration_id=387, data=bytes(8), is_extended_id=False), *_set(c, c)[2:]],
    "an EMCY": lambda c: [*_set(c, c)[:4], pdo.encode_emcy(2, 33072, 17), *_set(c, c)[4:]],
    "a drive leaves operation enabled": lambda c: [_tpdo(1, 7, sw=563 if c == 3 else SW), *_set(c, c)[1:]],
    "an incomplete set": lambda c: _set(c, c)[:5] + _ft(c) if c == 2 else _set(c, c),
    "a stale F/T set": lambda c: (_ft(c - 1) + _set(c, c)) if c == 3 else _set(c, c),
    "a short F/T frame": lambda c: [*_set(c, c)[:7], can.Message(
        arbitration_id=_ft(c)[1].arbitration_id, data=bytes(5), is_extended_id=False)],
    "an F/T id as an error frame": lambda c: [*_set(c, c)[:6], can.Message(
        arbitration_id=_ft(c)[0].arbitration_id, is_error_frame=True), *_ft(c)],
    "a skipped F/T counter": lambda c: _set(c + (c >= 3), c),
}


def _reference_take(hw: CanopenMaster, bus_name: str, msgs: list[can.Message], limit: int) -> int:
    """`_take` without its shortcuts: every frame through `_on_frame` (the code before)."""
    n = 0
    for msg in msgs[:limit]:
        n += 1
        hw._on_frame(bus_name, msg)
        if hw._bus_fault is not None or hw._feedback_complete():
            break
    return n


def _run(whole: bool, frames_of: Callable[[int], list[can.Message]], reference: bool = False) -> list[object]:
    hw, bus = _master(whole)
    if reference:
        hw._take = lambda name, msgs, limit: _reference_take(hw, name, msgs, limit)  # type: ignore[method-assign,assignment]
    out: list[object] = []
    for c in range(1, 6):
        hw.write(np.zeros(6, np.int64))
        bus.q.extend(frames_of(c))
        try:
            fb = hw.read(time.monotonic_ns() + 30_000_000)
        except SafetyStop as exc:
            out.append(("stop", str(exc)))
            break
        out.append(None if fb is None else tuple(tuple(a.tolist()) for a in (
            fb.position_counts, fb.velocity_counts_s, fb.torque_actual_permille, fb.ft_counts)))
        out.append(dict(hw.anomalies))
        out.append(hw.buses.received)
    # What is left unread (in the bus or handed back) is the same too.
    left = [] if hw.buses._single is None else [m.arbitration_id for m in hw.buses._ready]
    out.append(left + [m.arbitration_id for m in bus.q])
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_a_batch_is_read_as_frame_by_frame(case: str) -> None:
    reference = _run(False, CASES[case], reference=True)
    one_by_one = _run(False, CASES[case])
    batched = _run(True, CASES[case])
    assert one_by_one == reference
    assert batched == reference
    assert any(x is not None for x in batched)  # the case produced feedback or a stop


def test_the_cases_exercise_what_they_say() -> None:
    """The frame-by-frame reference itself: stops, anomalies and leftovers where expected."""
    assert _run(False, CASES["an EMCY"])[0][0] == "stop"  # type: ignore[index]
    assert "malformed" in _run(False, CASES["a short TPDO"])[0][1]  # type: ignore[index]
    assert _run(False, CASES["complete sets"])[-1] == []
    assert len(_run(False, CASES["complete sets"])) == 5 * 3 + 1  # five cycles, no stop
    assert _run(False, CASES["a duplicate in the middle"])[1] == {"duplicate_frame": 1}
    assert _run(False, CASES["a stray frame"])[1] == {"unexpected_frame": 1}
    extras = _run(False, CASES["extras after the set stay for the next cycle"])
    # Cycle 1 ends at its complete set; cycle 2 reads the leftovers first, so its own TPDO
    # of node 1 is the duplicate.
    assert extras[1] == {} and extras[4] == {"duplicate_frame": 1}
    assert _run(False, CASES["an incomplete set"])[3] is None
    assert "drive states" in str(_run(False, CASES["a drive leaves operation enabled"]))
    assert "malformed" in str(_run(False, CASES["a short F/T frame"], reference=True))
    assert "error frame" in str(_run(False, CASES["an F/T id as an error frame"], reference=True))
    assert "sample_counter_jump" in str(_run(False, CASES["a skipped F/T counter"], reference=True))


def _fields(fb: Feedback) -> tuple[object, ...]:
    return (fb.statusword, fb.position_counts, fb.velocity_counts_s, fb.torque_permille,
            fb.error_code, sorted(fb._seen))


@pytest.mark.parametrize("fd", [True, False])
def test_take_stores_what_on_frame_stores_and_refuses_the_rest(fd: bool) -> None:
    rng = np.random.default_rng(7)
    frames: list[can.Message] = []
    for _ in range(300):
        node = int(rng.integers(1, 5))
        base = int(rng.choice([pdo.TPDO1_BASE, pdo.TPDO2_BASE, 0x300]))
        length = int(rng.choice([7, 8, 12, 3]))
        frames.append(can.Message(arbitration_id=base + node, data=rng.bytes(length),
                                  is_extended_id=bool(rng.random() < 0.1),
                                  is_fd=length > 8, is_remote_frame=bool(rng.random() < 0.05)))
    a = Feedback((1, 2, 3), fd_packed=fd, velocity_tpdo=True)
    b = Feedback((1, 2, 3), fd_packed=fd, velocity_tpdo=True)
    taken = 0
    for m in frames:
        try:
            want: object = a.on_frame(m)
        except FrameError as exc:
            want = type(exc)
        got: object = b.take(m)
        if got:
            taken += 1
            assert want is True
        else:
            try:
                got = b.on_frame(m)
            except FrameError as exc:
                got = type(exc)
            assert got == want
        assert _fields(a) == _fields(b)
    assert taken > 10  # the fast path was exercised


def test_busset_unread_frames_come_back_first_in_order() -> None:
    bus = _QueueBus(True)
    bs = BusSet({"can0": bus})
    bus.q.extend(_set(1))
    got = bs.recv_batch(0)
    assert got is not None and len(got[1]) == 8 and bs.received == 8
    bs.unread("can0", got[1][5:])
    assert bs.received == 5
    again = bs.recv(0)
    assert again is not None and again[1] is got[1][5]
    rest = bs.recv_batch(0)
    assert rest is not None and rest[1] == got[1][6:]
    assert bs.recv_batch(0) is None
