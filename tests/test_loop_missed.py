"""Real-time pacing keeps the period when a cycle's feedback never completes (fake clock).

A missed cycle: no control step, the last command held and sent again with the next SYNC
on the next tick, a missed-cycle count, a record for the recorders; `watchdog_cycles`
consecutive misses stop the run. Plus the control step after a miss: the velocity from
positions over the real elapsed time.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from hil.control.gc_pause import GcPause
from hil.control.loop import ControlLoop, RealTime
from hil.control.pacing import RtConfig
from hil.control.records import McapCycles, WireLog
from hil.control.step import ControlStep, StepOutput
from hil.errors import SafetyStop
from hil.model import load_arm
from hil.recording.schemas import ControllerCycle
from hil.scenario import load_scenario
from hil.sensors import DriveFeedback, Measurement, SensorSuite

P = 1_000_000
T0 = 10**12


class Clock:
    """1 us per look; a sleep jumps to its deadline."""

    def __init__(self) -> None:
        self.now = T0

    def __call__(self) -> int:
        self.now += 1000
        return self.now

    def sleep_until(self, t: int) -> None:
        self.now = max(self.now, t)


class Plant:
    """Hardware on the fake clock: a read of a cycle in `missing` waits until its limit and
    gives None; every write (a SYNC) is logged with its time. Feedback k has position k."""

    def __init__(self, clock: Clock, missing: set[int] | None = None, dead_from: int | None = None) -> None:
        self.clock = clock
        self.missing_cycles = missing or set()
        self.dead_from = dead_from
        self.k = 0
        self.writes: list[tuple[int, int]] = []  # (time, command[0])

    def _fb(self, k: int) -> DriveFeedback:
        z = np.zeros(6, np.int64)
        return DriveFeedback(np.full(6, 1000 * k, np.int64), z.copy(), z.copy(), z.copy())

    def start(self) -> DriveFeedback:
        return self._fb(0)

    def read(self, deadline_ns: int) -> DriveFeedback | None:
        self.k += 1
        if self.k in self.missing_cycles or (self.dead_from is not None and self.k >= self.dead_from):
            self.clock.now = max(self.clock.now, deadline_ns)
            return None
        return self._fb(self.k)

    def write(self, command_wire: np.ndarray) -> None:
        self.writes.append((self.clock.now, int(command_wire[0])))

    def stop(self, reason: str | None) -> None:
        return None

    def missing(self) -> str:
        return "drives [False], F/T True"


class Counting:
    """Output = number of updates so far; records the measurement's time and velocity."""

    def __init__(self, sensors: SensorSuite) -> None:
        self.n = 0
        self.unit = float(sensors.torque.decode(np.ones(6, np.int64))[0])
        self.seen: list[tuple[int, np.ndarray]] = []

    def update(self, m: Measurement) -> np.ndarray:
        self.seen.append((m.t_ns, m.dq_rad_s.copy()))
        u = np.full(6, self.n * self.unit)
        self.n += 1
        return u

    def internals(self) -> dict[str, np.ndarray]:
        return {"x": np.zeros(1)}


class Keep:
    def __init__(self) -> None:
        self.done: list[int] = []
        self.missed: list[ControllerCycle] = []

    def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None:
        self.done.append(k)

    def record_missed(self, k: int, cycle: ControllerCycle) -> None:
        self.missed.append(cycle)


class FakeRecorder:
    def __init__(self) -> None:
        self.cycles: list[ControllerCycle] = []

    def controller_cycle(self, c: ControllerCycle, wall_ns: int | None = None) -> bool:
        self.cycles.append(c)
        return True

    def __getattr__(self, name: str) -> Any:
        return lambda *a, **k: None


def _setup(hw_kw: dict[str, Any], *, velocity_from_position: bool = False,
           watchdog: int = 5) -> tuple[Clock, Plant, Counting, RealTime, ControlStep]:
    sc = load_scenario("plane_4_1")
    sensors = SensorSuite.from_config(sc.sensors, load_arm())
    clock = Clock()
    hw = Plant(clock, **hw_kw)
    law = Counting(sensors)
    step = ControlStep(law, sensors, P, velocity_from_position=velocity_from_position)
    pacing = RealTime(RtConfig(period_ns=P), watchdog, clock=clock, sleep_until=clock.sleep_until)
    return clock, hw, law, pacing, step


def test_a_missed_cycle_holds_the_command_and_the_next_sync_goes_out_on_its_tick() -> None:
    _clock, hw, law, pacing, step = _setup({"missing": {3}})
    keep, log, rec = Keep(), WireLog(8), FakeRecorder()
    mcap = McapCycles(rec, law, record_internals=False)  # type: ignore[arg-type]
    loop = ControlLoop(hw, step, pacing, recorders=(keep, log, mcap), gc=GcPause(enabled=False))
    r = loop.run(8)
    assert (r.cycles, r.missed_cycles) == (8, 1)
    assert loop.partial_summary()["missed_cycles"] == 1
    # One SYNC per tick 1..7 (+ the last command at the end), none skipped, no overrun.
    sched = [w[0] for w in hw.writes[:7]]
    grid = sched[0]
    for i, t in enumerate(sched):  # each write in its own period: tick i+1
        assert grid + i * P <= t < grid + (i + 1) * P, (i, t - grid)
    assert pacing.summary().missed == 0 and r.overruns == 0
    # The commands: u_k = number of steps; cycle 3 missed, so SYNC 4 carries u_2 again.
    assert [w[1] for w in hw.writes] == [0, 1, 2, 2, 3, 4, 5, 6]
    assert keep.done == [0, 1, 2, 4, 5, 6, 7] and [c.cycle for c in keep.missed] == [3]
    c = keep.missed[0]
    assert c.feedback_complete_ns is None and c.missing_frames == 1 and c.compute_ns == 0
    # The MCAP got the missed cycle's record, null feedback time.
    assert [x.cycle for x in rec.cycles] == list(range(8))
    assert rec.cycles[3].feedback_complete_ns is None
    assert all(x.feedback_complete_ns is not None for i, x in enumerate(rec.cycles) if i != 3)
    # The wire log holds the held command for the missed cycle.
    assert log.cmd[:8, 0].tolist() == [0, 1, 2, 2, 3, 4, 5, 6]
    # The law saw cycle 4 right after cycle 2: the gap is in the measurement's time.
    assert [t // P for t, _ in law.seen] == [0, 1, 2, 4, 5, 6, 7]


def test_feedback_that_stops_for_good_stops_after_exactly_the_watchdogs_consecutive_misses() -> None:
    _clock, hw, _law, pacing, step = _setup({"dead_from": 4}, watchdog=5)
    keep = Keep()
    loop = ControlLoop(hw, step, pacing, recorders=(keep,), gc=GcPause(enabled=False))
    with pytest.raises(SafetyStop, match=re.escape(
            "cycle 8: feedback incomplete after 5 cycles (watchdog) (drives [False], F/T True)")):
        loop.run(50)
    assert [c.cycle for c in keep.missed] == [4, 5, 6, 7]  # the 5th miss (cycle 8) stops
    assert loop.partial_summary()["missed_cycles"] == 5
    # SYNC went out on every tick up to the stop: 8 writes for ticks 1..8.
    assert len(hw.writes) == 8 and [w[1] for w in hw.writes[3:]] == [3] * 5


def test_misses_that_are_not_consecutive_never_reach_the_watchdog() -> None:
    _clock, hw, _law, pacing, step = _setup({"missing": {2, 3, 5, 6, 8, 9}}, watchdog=3)
    r = ControlLoop(hw, step, pacing, gc=GcPause(enabled=False)).run(12)
    assert (r.cycles, r.missed_cycles) == (12, 6)


def test_the_velocity_from_positions_divides_by_the_elapsed_periods() -> None:
    _clock, hw, law, pacing, step = _setup({"missing": {3, 4}}, velocity_from_position=True)
    ControlLoop(hw, step, pacing, gc=GcPause(enabled=False)).run(7)
    q = {k: step.sensors.measurement(k * P, hw._fb(k)).q_rad for k in range(7)}
    (t2, _dq2), (t5, dq5), (t6, dq6) = law.seen[2], law.seen[3], law.seen[4]
    assert (t2, t5, t6) == (2 * P, 5 * P, 6 * P)
    np.testing.assert_array_equal(dq5, (q[5] - q[2]) / (3 * P * 1e-9))
    np.testing.assert_array_equal(dq6, (q[6] - q[5]) / (P * 1e-9))


def test_real_time_records_a_cycle_once_its_command_is_out() -> None:
    """The recording of cycle k runs after the next tick sent cycle k's command, so it sits
    in the next round trip's wait, not between the feedback and the deadline."""
    _clock, hw, _law, pacing, step = _setup({})

    class WhenRecorded(Keep):
        def __init__(self) -> None:
            super().__init__()
            self.writes_at_record: list[int] = []

        def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None:
            super().record(k, fb, out, cycle)
            self.writes_at_record.append(len(hw.writes))

    keep = WhenRecorded()
    ControlLoop(hw, step, pacing, recorders=(keep,), gc=GcPause(enabled=False)).run(6)
    assert keep.done == list(range(6))
    # writes[i] is tick i+1 carrying cycle i's command: cycle k is recorded after it.
    assert keep.writes_at_record == [k + 1 for k in range(6)]
    assert [w[1] for w in hw.writes] == [0, 1, 2, 3, 4, 5]
