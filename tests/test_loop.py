"""The one control loop (hil/control/loop.py) over a scripted hardware: where each pacing
policy writes the command, how a missing feedback ends the run, and that every run ends
in exactly one hardware.stop."""

from __future__ import annotations

import re

import numpy as np
import pytest

from hil.control.gc_pause import GcPause
from hil.control.loop import ControlLoop, LockStep, RealTime
from hil.control.pacing import RtConfig
from hil.control.step import ControlStep
from hil.errors import SafetyStop
from hil.model import load_arm
from hil.scenario import load_scenario
from hil.sensors import DriveFeedback, Measurement, SensorSuite

P = 1_000_000


class Script:
    """Hardware that logs the calls; read k returns None when k is in `missing`."""

    def __init__(self, missing: frozenset[int] = frozenset()) -> None:
        self.calls: list[str] = []
        self.k = 0
        self.missing_cycles = missing

    def _fb(self) -> DriveFeedback:
        z = np.zeros(6, np.int64)
        return DriveFeedback(z.copy(), z.copy(), z.copy(), z.copy())

    def start(self) -> DriveFeedback:
        self.calls.append("start")
        return self._fb()

    def read(self, deadline_ns: int) -> DriveFeedback | None:
        self.k += 1
        self.calls.append(f"read{self.k}")
        return None if self.k in self.missing_cycles else self._fb()

    def write(self, command_wire: np.ndarray) -> None:
        self.calls.append(f"write{int(command_wire[0])}")

    def stop(self, reason: str | None) -> None:
        self.calls.append("stop" if reason is None else "safe_stop")

    def missing(self) -> str:
        return "drives [False]"


class Counting:
    """A law whose output is the cycle number (so each write says which cycle's command it is)."""

    def __init__(self, sensors: SensorSuite) -> None:
        self.k = 0
        self.unit = float(sensors.torque.decode(np.ones(6, np.int64))[0])

    def update(self, m: Measurement) -> np.ndarray:
        u = np.full(6, self.k * self.unit)
        self.k += 1
        return u

    def internals(self) -> dict[str, np.ndarray]:
        return {}


def _step() -> ControlStep:
    sc = load_scenario("plane_4_1")
    sensors = SensorSuite.from_config(sc.sensors, load_arm())
    return ControlStep(Counting(sensors), sensors, P)


def test_lock_step_writes_each_command_right_after_its_step() -> None:
    hw = Script()
    r = ControlLoop(hw, _step(), LockStep(P), gc=GcPause(enabled=False)).run(3)
    assert hw.calls == ["start", "write0", "read1", "write1", "read2", "write2", "stop"]
    assert (r.cycles, r.mode, r.jitter_p99_us) == (3, "lockstep", None)


def test_real_time_writes_the_previous_command_on_the_tick_and_the_last_one_at_the_end() -> None:
    now = [10**12]

    def clock() -> int:
        now[0] += 1000  # 1 us per look at the clock: every cycle well inside its period
        return now[0]

    def sleep_until(t: int) -> None:
        now[0] = max(now[0], t)

    hw = Script()
    pacing = RealTime(RtConfig(period_ns=P), watchdog_cycles=3, clock=clock, sleep_until=sleep_until)
    r = ControlLoop(hw, _step(), pacing, gc=GcPause(enabled=False)).run(3)
    assert hw.calls == ["start", "write0", "read1", "write1", "read2", "write2", "stop"]
    assert r.mode == "realtime" and r.jitter_p99_us is not None


@pytest.mark.parametrize("pacing, what, missing, stop_at", [
    (LockStep(P, 0.25), "0.25 s", {2}, 2),
    # Real time misses cycles and stops only after the watchdog's consecutive misses.
    (None, "3 cycles (watchdog)", {2, 3, 4}, 4)])
def test_missing_feedback_is_a_safe_stop_naming_the_limit(pacing: LockStep | None, what: str,
                                                          missing: set[int], stop_at: int) -> None:
    hw = Script(missing=frozenset(missing))
    if pacing is None:
        now = [10**12]

        def clock() -> int:
            now[0] += 1000
            return now[0]

        pacing = RealTime(RtConfig(period_ns=P), 3, clock=clock,  # type: ignore[assignment]
                          sleep_until=lambda t: now.__setitem__(0, max(now[0], t)))
    loop = ControlLoop(hw, _step(), pacing, gc=GcPause(enabled=False))  # type: ignore[arg-type]
    with pytest.raises(SafetyStop, match=re.escape(f"cycle {stop_at}: feedback incomplete after {what} "
                                                   "(drives [False])")):
        loop.run(6)
    assert hw.calls[-1] == "safe_stop" and hw.calls.count("safe_stop") == 1 and "stop" not in hw.calls
    assert loop.partial_summary()["cycles"] == stop_at
    assert loop.partial_summary()["missed_cycles"] == len(missing)


def test_the_three_hardwares_implement_the_protocol() -> None:
    """mypy checks the assignment against the Protocol; the loop below checks the names."""
    from hil.analysis.replay import RecordedFeedback
    from hil.control.canopen_hw import CanopenMaster
    from hil.control.hardware import Hardware
    from hil.sim.plant_hw import InProcessPlant

    kinds: list[type[Hardware]] = [CanopenMaster, InProcessPlant, RecordedFeedback, Script]
    for cls in kinds:
        assert all(callable(getattr(cls, m)) for m in ("start", "read", "write", "stop", "missing")), cls
