"""The CANopen master after a missed real-time cycle, frame by frame (no plant, no clock).

Cycle k's feedback is incomplete at its deadline: the loop misses it and sends SYNC k+1.
The partial reply set is discarded with that SYNC, and the frames of SYNC k still in
flight must not pass for SYNC k+1's: the F/T sample counter tags its frames; a TPDO whose
ID was outstanding at the miss counts for the new cycle only once its bus has shown a
frame of the new set, or when it comes a second time (hil/control/canopen_hw.py).
Layout classical_3bus: can0 drives 1, 2 and the F/T sensor, can1 drives 3, 4, can2 5, 6.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest

from hil.control.node import ControllerNode
from hil.fieldbus import pdo
from hil.fieldbus.ftsensor import encode_ft
from hil.fieldbus.layout import load_layout
from hil.scenario import load_scenario
from hil.sensors import SensorSuite
from hil.transport.busset import BusSet

SW_OP = 0x0027  # statusword OPERATION ENABLED
BUS_OF = {1: "can0", 2: "can0", 3: "can1", 4: "can1", 5: "can2", 6: "can2"}


class _Law:
    def update(self, m: Any) -> np.ndarray:
        return np.zeros(6)

    def internals(self) -> dict[str, np.ndarray]:
        return {}


@pytest.fixture
def hw(arm: Any) -> Iterator[Any]:
    sc = load_scenario("plane_4_1")
    layout = load_layout("classical_3bus")
    buses = BusSet({b.name: can.Bus(interface="virtual", channel=f"miss-{b.name}-{uuid.uuid4().hex}")
                    for b in layout.buses})
    node = ControllerNode(sc, layout, buses, _Law(), SensorSuite.from_config(sc.sensors, arm))
    m: Any = node.hw
    # As after start(): running, cycle 0's F/T sample counter is 0.
    m._running, m._ft_expected, m._k = True, 0, 0
    yield m
    buses.close()


def tpdo(node: int, pos: int) -> tuple[str, can.Message]:
    return BUS_OF[node], pdo.encode_tpdo1(node, SW_OP, pos, 0)


def ft(counter: int, fz: int) -> list[tuple[str, can.Message]]:
    a, b = encode_ft(0x20, [0, 0, fz, 0, 0, 0], 0, counter)
    return [("can0", a), ("can0", b)]


def reply_set(counter: int, pos: int, without: int = 0) -> list[tuple[str, can.Message]]:
    """SYNC `counter`'s replies: every drive's TPDO (but node `without`'s), then the F/T frames."""
    return [tpdo(n, pos) for n in range(1, 7) if n != without] + ft(counter, pos)


def feed(m: Any, frames: list[tuple[str, can.Message]]) -> None:
    for bus, msg in frames:
        m._on_frame(bus, msg)


def miss(m: Any) -> None:
    """The deadline has passed with the feedback incomplete: read gives None."""
    assert m.read(time.monotonic_ns()) is None


def used(m: Any) -> Any:
    assert m._feedback_complete()
    fb = m.read(time.monotonic_ns() + 10**9)  # complete already: returns at once
    assert fb is not None
    return fb


CMD = np.zeros(6, np.int64)


def test_a_late_tpdo_of_the_missed_sync_does_not_complete_the_next_cycle(hw: Any) -> None:
    hw.write(CMD)  # SYNC 1
    feed(hw, reply_set(1, 100, without=3))  # node 3's TPDO is late
    miss(hw)
    hw.write(CMD)  # SYNC 2: the partial set of SYNC 1 is discarded
    assert not hw._feedback_complete()
    feed(hw, [tpdo(3, 100)])  # SYNC 1's late frame arrives after SYNC 2
    # SYNC 2's set, node 3 last: without the bus-order rule the stale frame would
    # complete the cycle before the fresh one arrives.
    feed(hw, [tpdo(4, 200), tpdo(1, 200), tpdo(2, 200), tpdo(5, 200), tpdo(6, 200), *ft(2, 200)])
    assert not hw._feedback_complete()
    feed(hw, [tpdo(3, 200)])
    fb = used(hw)
    assert fb.position_counts.tolist() == [200] * 6 and int(fb.ft_counts[2]) == 200
    assert hw.anomalies["missed_cycle"] == 1 and hw.anomalies["stale_feedback"] == 1


def test_a_lost_tpdo_costs_one_missed_cycle(hw: Any) -> None:
    hw.write(CMD)
    feed(hw, reply_set(1, 100, without=4))  # node 4's TPDO is lost
    miss(hw)
    hw.write(CMD)
    # Node 3 (not outstanding) first on can1: node 4's frame after it is SYNC 2's.
    feed(hw, reply_set(2, 200))
    assert used(hw).position_counts.tolist() == [200] * 6
    assert hw.anomalies == {"missed_cycle": 1}


def test_a_lost_first_tpdo_of_its_bus_costs_two_missed_cycles_never_a_stale_sample(hw: Any) -> None:
    hw.write(CMD)
    feed(hw, reply_set(1, 100, without=3))  # lost, and first on can1
    miss(hw)
    hw.write(CMD)
    # Node 3's frame comes first on can1: SYNC 1's late one, or SYNC 2's? Not counted.
    feed(hw, reply_set(2, 200))
    assert not hw._feedback_complete()
    miss(hw)
    hw.write(CMD)  # SYNC 3: every TPDO of SYNC 2 was heard, nothing outstanding
    feed(hw, reply_set(3, 300))
    assert used(hw).position_counts.tolist() == [300] * 6
    assert hw.anomalies == {"missed_cycle": 2}


def test_a_whole_late_reply_set_is_discarded_by_the_sample_counter(hw: Any) -> None:
    hw.write(CMD)
    feed(hw, [tpdo(3, 100), tpdo(4, 100), tpdo(5, 100), tpdo(6, 100)])  # can0 and the F/T late
    miss(hw)
    hw.write(CMD)
    feed(hw, [tpdo(1, 100), tpdo(2, 100), *ft(1, 100)])  # SYNC 1's rest: stale counter, dropped
    assert hw.anomalies["stale_feedback"] == 1
    feed(hw, reply_set(2, 200))
    fb = used(hw)
    assert fb.position_counts.tolist() == [200] * 6 and int(fb.ft_counts[2]) == 200


# --- a silent peer: nothing at all of the reply by the deadline --------------------------


@pytest.fixture
def rt_hw(arm: Any) -> Iterator[tuple[Any, dict[str, can.BusABC]]]:
    """The master as real time builds it (silent wait = the watchdog), and the drives' ends."""
    from hil.options import RunOptions

    sc = load_scenario("plane_4_1")
    layout = load_layout("classical_3bus")
    chans = {b.name: f"silent-{b.name}-{uuid.uuid4().hex}" for b in layout.buses}
    buses = BusSet({n: can.Bus(interface="virtual", channel=c) for n, c in chans.items()})
    peers: dict[str, can.BusABC] = {n: can.Bus(interface="virtual", channel=c) for n, c in chans.items()}
    opts = RunOptions(heartbeat_ms=0, consumer_heartbeat_ms=0, mode="realtime", watchdog_cycles=400)
    node = ControllerNode(sc, layout, buses, _Law(), SensorSuite.from_config(sc.sensors, arm), options=opts)
    m: Any = node.hw
    m._running, m._ft_expected, m._k = True, 0, 0
    yield m, peers
    for p in peers.values():
        p.shutdown()
    buses.close()


def test_a_late_whole_reply_is_waited_for_not_missed(rt_hw: tuple[Any, dict[str, can.BusABC]]) -> None:
    """A slow peer (not one frame by the deadline): the reply is this cycle's and is used;
    no missed cycle, and no new SYNC pushed behind it."""
    import threading

    m, peers = rt_hw
    m.write(CMD)  # SYNC 1
    def answer() -> None:
        time.sleep(0.02)  # 20 periods late
        for bus, msg in reply_set(1, 100):
            peers[bus].send(msg)
    t = threading.Thread(target=answer)
    t.start()
    fb = m.read(time.monotonic_ns() + 1_000_000)  # the deadline: one period
    t.join()
    assert fb is not None and fb.position_counts.tolist() == [100] * 6
    assert "missed_cycle" not in m.anomalies


def test_a_peer_silent_for_the_watchdog_stops_the_run(rt_hw: tuple[Any, dict[str, can.BusABC]]) -> None:
    from hil.errors import SafetyStop

    m, _peers = rt_hw
    m.write(CMD)
    with pytest.raises(SafetyStop, match=r"cycle 1: feedback incomplete after 400 cycles \(watchdog\)"):
        m.read(time.monotonic_ns() + 1_000_000)


def test_a_partial_reply_is_missed_at_the_deadline_even_in_real_time(
        rt_hw: tuple[Any, dict[str, can.BusABC]]) -> None:
    """The peer is alive (part of the reply came): the deadline holds. Node 4's TPDO comes
    50 periods late; a master that waited like for a silent peer would complete with it."""
    import threading

    m, peers = rt_hw
    m.write(CMD)
    feed(m, reply_set(1, 100, without=4))
    def late() -> None:
        time.sleep(0.05)
        bus, msg = tpdo(4, 100)
        peers[bus].send(msg)
    t = threading.Thread(target=late)
    t.start()
    assert m.read(time.monotonic_ns() + 1_000_000) is None
    t.join()
    assert m.anomalies == {"missed_cycle": 1}


# --- a corrupt F/T sample counter (found by the 10-minute soak) ----------------------------


def test_a_corrupt_counter_ahead_is_used_once_and_never_resyncs(hw: Any) -> None:
    """One set whose counter reads ahead (a flipped bit, not skipped SYNCs) is this cycle's;
    the next, normal sets stay current. Resyncing on it made every later set read as stale
    (the soak stopped on the watchdog 50 cycles later)."""
    hw.write(CMD)  # SYNC 1
    feed(hw, reply_set(1 + 40, 100))  # counter corrupted: 41 instead of 1
    assert used(hw).position_counts.tolist() == [100] * 6
    for k in (2, 3, 4):
        hw.write(CMD)
        feed(hw, reply_set(k, 100 * k))
        assert used(hw).position_counts.tolist() == [100 * k] * 6
    assert "stale_feedback" not in hw.anomalies and hw.anomalies["sample_counter_jump"] == 1


def test_skipped_syncs_resync_on_the_second_set(hw: Any) -> None:
    """A sensor that really skipped (SYNCs lost on its way): two consecutive sets agree on
    the jump; the first is used, the second resyncs, the third is current."""
    hw.write(CMD)  # SYNC 1, but the sensor counts 6
    feed(hw, reply_set(6, 100))
    assert used(hw) is not None
    hw.write(CMD)  # expected 2; the sensor's next is 7: the jump confirmed
    feed(hw, reply_set(7, 200))
    assert used(hw).position_counts.tolist() == [200] * 6
    hw.write(CMD)
    feed(hw, reply_set(8, 300))
    assert used(hw).position_counts.tolist() == [300] * 6
    assert "stale_feedback" not in hw.anomalies


def test_a_corrupt_counter_behind_misses_one_cycle_at_the_deadline(
        rt_hw: tuple[Any, dict[str, can.BusABC]]) -> None:
    """A set whose counter reads behind is discarded as stale; the peer is alive, so the
    cycle is missed at its deadline (not waited for as a silent peer's, which ended the
    run). It cannot be told from a really late set, so the next cycle is judged by the bus
    order as after any miss (its TPDOs were all outstanding: missed too); the one after is
    current."""
    from hil.errors import SafetyStop

    m, _peers = rt_hw
    m.write(CMD)  # SYNC 1
    feed(m, reply_set((1 - 0x100) & 0xFFFF, 100))  # counter corrupted far behind
    assert m.anomalies["stale_feedback"] == 1
    try:
        got = m.read(time.monotonic_ns() + 1_000_000)
    except SafetyStop as exc:  # the silent peer's wait: what this must not be
        raise AssertionError(f"a live peer's discarded set was waited for: {exc}") from exc
    assert got is None and m.anomalies["missed_cycle"] == 1
    m.write(CMD)  # SYNC 2
    feed(m, reply_set(2, 200))
    assert m.read(time.monotonic_ns() + 1_000_000) is None
    m.write(CMD)  # SYNC 3
    feed(m, reply_set(3, 300))
    fb = m.read(time.monotonic_ns() + 10**9)
    assert fb is not None and fb.position_counts.tolist() == [300] * 6


def test_a_reply_already_received_at_the_deadline_is_taken_whole(hw: Any) -> None:
    """The deadline passed while the frames of one batch waited to be decoded: they were
    received in time, so the cycle is complete, not missed (in a 40 s real-time run this
    alone had missed 2177 cycles)."""
    m = hw
    m.write(CMD)
    # The frames in the BusSet's queue, as its readers put them on receipt; then a read
    # whose deadline has already passed.
    for item in reply_set(1, 100):
        m.buses._queue.put(item)
    fb = m.read(time.monotonic_ns() - 1)
    assert fb is not None and fb.position_counts.tolist() == [100] * 6
    assert "missed_cycle" not in m.anomalies


def test_a_late_partial_reply_ends_the_silent_wait(rt_hw: tuple[Any, dict[str, can.BusABC]]) -> None:
    """Nothing by the deadline (a slow peer), then part of the reply: one TPDO was lost on
    the way. The wait ends with the frames that came (a missed cycle, the next SYNC can go
    out), not at the watchdog 400 periods later (the 10-minute soak stopped on this)."""
    import threading

    m, peers = rt_hw
    m.write(CMD)
    def late() -> None:
        time.sleep(0.02)
        for bus, msg in reply_set(1, 100, without=3):
            peers[bus].send(msg)
    t = threading.Thread(target=late)
    t.start()
    t0 = time.monotonic()
    assert m.read(time.monotonic_ns() + 1_000_000) is None
    waited_s = time.monotonic() - t0
    t.join()
    assert m.anomalies.get("missed_cycle") == 1
    # Ordering, not timing: the read returned with the partial reply, long before the
    # silent wait's 0.4 s limit would have (that limit raises SafetyStop, not None).
    assert waited_s < 0.4


# --- the F/T sample counter: one step per request ------------------------------------------


def test_the_ft_sample_counter_must_step_by_one_per_request(hw: Any) -> None:
    """What the master assumes of the F/T sensor's sample counter (docs/fieldbus.md, "What
    the controller assumes"): it goes up by exactly 1 per request (per SYNC on
    `sync_stream`), wrapping at 0x10000. Such a sensor runs clean through the wrap; one that
    counts its own internal samples instead (here 7 per 1 ms cycle, a 7 kHz sensor) gets a
    `sample_counter_jump` on every set that is never confirmed, and once its counter has run
    half the range (0x8000) ahead, every set reads as an earlier SYNC's and is discarded."""
    hw._ft_expected = 0xFFF0  # the wrap comes 16 cycles in
    for k in range(1, 40):
        hw.write(CMD)
        feed(hw, reply_set((0xFFF0 + k) & 0xFFFF, k))
        assert used(hw).position_counts.tolist() == [k] * 6
    assert hw.anomalies == {}

    hw._ft_expected = 0
    first_stale = None
    for k in range(1, 6000):
        hw.write(CMD)
        feed(hw, reply_set((7 * k) & 0xFFFF, k))
        if "stale_feedback" in hw.anomalies:
            first_stale = k
            break
        assert used(hw) is not None
    assert first_stale == 5462  # 6 x 5462 >= 0x8000: the counter reads half the range behind
    assert hw.anomalies["sample_counter_jump"] == first_stale - 1  # every set, never resynced
    assert not hw._feedback_complete()  # the discarded set: the cycle is missed at its deadline
