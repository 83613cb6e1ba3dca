"""The one control loop: hardware + control step + recorders, paced by a policy.

    fb = hardware.start()                       # cycle 0's feedback
    for each cycle k (timing from the pacing):
        k > 0: pacing.before_read(hw, cmd)      # real time: the last command + SYNC k on the tick
               fb = hardware.read(limit)        # None: cycle k is missed (below)
        out = step(k, fb)                       # hil.control.step.ControlStep
        pacing.after_step(hw, out.cmd_wire)     # lock-step: the command goes out at once
        recorders: record(k, fb, out, timing)   # once cycle k's command is out (real time:
                                                # after the next tick's write)
    pacing.finish(hw, cmd); hardware.stop(None) # any error: hardware.stop(reason), re-raised

A missed cycle (feedback still incomplete at the read's limit) has no control step: the
last command is held (the next tick sends it again with the next SYNC), the recorders get
`record_missed`, and the loop goes on to the next tick. `pacing.watchdog_cycles`
consecutive missed cycles raise `SafetyStop` (lock-step: 1, the first incomplete read
after `feedback_timeout_s`); in real time also a missed cycle scheduled that many periods
after the last cycle with complete feedback (skipped slots, a send that blocked). Real time keeps the period: a read may wait up to the next
deadline (feedback after the due time is used and counted late), never longer, so SYNC
goes out every period whatever the feedback did, as a CANopen master's does.

Real time and lock-step are the two pacing policies (`RealTime`, `LockStep`): when the
command is written, how long a read may wait, and which clock drives the cycles (absolute
deadlines, or back to back). The loop keeps the cyclic garbage collector out of the
cycles (`hil.control.gc_pause.GcPause`) and counts what a summary reports.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from hil.control.gc_pause import GcPause
from hil.control.hardware import Hardware
from hil.control.pacing import CycleTiming, FixedPeriodLoop, LoopSummary, RtConfig
from hil.control.step import ControlStep, StepOutput
from hil.errors import ConfigError, SafetyStop
from hil.options import Mode
from hil.recording.schemas import ControllerCycle
from hil.sensors import DriveFeedback


class CycleRecorder(Protocol):
    """Something that keeps each cycle (an MCAP, a wire log, a trace)."""

    def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None: ...

    def record_missed(self, k: int, cycle: ControllerCycle) -> None:
        """Cycle k was missed: no feedback, no step; the last command was held
        (`cycle.feedback_complete_ns` is None)."""
        ...


class Pacing(Protocol):
    """When the loop's cycles run and when the command is written."""

    mode: Mode
    timeout_text: str  # how long a read may wait, for the message of a timeout
    writes_after_step: bool  # the command goes out in after_step (else on the next tick)
    watchdog_cycles: int  # consecutive missed cycles that stop the run
    watchdog_ns: int | None  # or this long since the last complete feedback's cycle (real time)

    def cycles(self, n_cycles: int) -> Iterator[CycleTiming]: ...

    def before_read(self, hw: Hardware, cmd: np.ndarray) -> None: ...

    def read_window(self, timing: CycleTiming) -> tuple[int, int]: ...

    def woke_ns(self, timing: CycleTiming) -> int: ...

    def after_step(self, hw: Hardware, cmd: np.ndarray) -> None: ...

    def missed(self, hw: Hardware, cmd: np.ndarray) -> None: ...

    def finish(self, hw: Hardware, cmd: np.ndarray) -> None: ...

    def summary(self) -> LoopSummary: ...

    def jitter_p99_us(self) -> float | None: ...


class LockStep:
    """Next cycle as soon as the feedback is in: the command goes out the moment it is
    computed (the plant steps while this process records), a read waits up to
    `feedback_timeout_s`. Deterministic, as fast as the machine allows. An incomplete read
    stops the run (`watchdog_cycles` = 1); the replay of a recording with missed cycles
    passes more, its hardware reports those cycles missed at once."""

    mode: Mode = "lockstep"
    writes_after_step = True

    def __init__(self, period_ns: int, feedback_timeout_s: float = 5.0, *,
                 watchdog_cycles: int = 1) -> None:
        if not feedback_timeout_s > 0:
            raise ConfigError(f"feedback timeout {feedback_timeout_s} s: must be > 0")
        if watchdog_cycles < 1:
            raise ConfigError(f"watchdog_cycles = {watchdog_cycles}: must be >= 1")
        self.watchdog_cycles = watchdog_cycles
        self.watchdog_ns: int | None = None
        self.timeout_ns = int(feedback_timeout_s * 1e9)
        self.timeout_text = f"{feedback_timeout_s} s"
        self.loop = FixedPeriodLoop(RtConfig(period_ns=period_ns, spin_margin_ns=0, pacing=False))
        self._sent_ns: int | None = None

    def cycles(self, n_cycles: int) -> Iterator[CycleTiming]:
        self._sent_ns = None
        return self.loop.cycles(n_cycles)

    def before_read(self, hw: Hardware, cmd: np.ndarray) -> None:
        return None  # the command went out after the step

    def read_window(self, timing: CycleTiming) -> tuple[int, int]:
        limit = time.monotonic_ns() + self.timeout_ns
        return limit, limit

    def woke_ns(self, timing: CycleTiming) -> int:
        # The cycle's SYNC left at the end of the previous cycle: the "wake" the report
        # measures the round trip from.
        return timing.woke_ns if self._sent_ns is None else self._sent_ns

    def after_step(self, hw: Hardware, cmd: np.ndarray) -> None:
        self._sent_ns = time.monotonic_ns()
        hw.write(cmd)

    def missed(self, hw: Hardware, cmd: np.ndarray) -> None:
        self.after_step(hw, cmd)  # no step: the held command goes out, for the next read

    def finish(self, hw: Hardware, cmd: np.ndarray) -> None:
        return None  # the last command is out already

    def summary(self) -> LoopSummary:
        return self.loop.summary()

    def jitter_p99_us(self) -> float | None:
        return None


class RealTime:
    """Absolute deadlines at the period (`hil.control.pacing.FixedPeriodLoop`): cycle k-1's
    command goes out on cycle k's tick with SYNC k, as a fieldbus master sends SYNC: every
    period, whatever the feedback did. Feedback is due before the next deadline minus the
    spin margin; feedback after that but before the next deadline is still this cycle's
    sample (the plant's time advances per SYNC): it is used and counted late. Feedback
    still incomplete at the next deadline makes the cycle missed: no step, the command is
    held and SYNC k+1 goes out on its tick (the master discards the partial reply set), so
    one lost frame costs a cycle, not the run; `watchdog_cycles` consecutive missed cycles
    stop the run. (A peer that sent nothing at all of the cycle's reply is not lossy but
    slow or stalled: the CANopen master then waits for that reply up to the watchdog
    instead, `hil.control.canopen_hw`, so a slow machine's late answers are used and a
    stalled plant is not sent a backlog of SYNCs.) The control law learns
    of the gap from the next measurement's time (k * period), so it never computes on a
    stale sample nor differences samples as if they were one period apart."""

    mode: Mode = "realtime"
    writes_after_step = False

    def __init__(self, rt: RtConfig, watchdog_cycles: int, *,
                 clock: Callable[[], int] | None = None,
                 sleep_until: Callable[[int], None] | None = None) -> None:
        if watchdog_cycles < 1:
            raise ConfigError(f"watchdog_cycles = {watchdog_cycles}: must be >= 1")
        self.loop = FixedPeriodLoop(replace(rt, pacing=True), clock=clock, sleep_until=sleep_until)
        self.period_ns = rt.period_ns
        self.due_ns = rt.period_ns - rt.spin_margin_ns
        self.limit_ns = rt.period_ns  # the next deadline: SYNC k+1 is due then
        self.watchdog_cycles = watchdog_cycles
        # On the deadline grid: skipped slots (overruns) or a blocked send count too.
        self.watchdog_ns: int | None = rt.period_ns * watchdog_cycles
        self.timeout_text = f"{watchdog_cycles} cycles (watchdog)"

    def cycles(self, n_cycles: int) -> Iterator[CycleTiming]:
        return self.loop.cycles(n_cycles)

    def before_read(self, hw: Hardware, cmd: np.ndarray) -> None:
        hw.write(cmd)  # the command of cycle k-1, on the period's tick

    def read_window(self, timing: CycleTiming) -> tuple[int, int]:
        return timing.scheduled_ns + self.due_ns, timing.scheduled_ns + self.limit_ns

    def woke_ns(self, timing: CycleTiming) -> int:
        return timing.woke_ns

    def after_step(self, hw: Hardware, cmd: np.ndarray) -> None:
        return None  # written on the next tick

    def missed(self, hw: Hardware, cmd: np.ndarray) -> None:
        # The held command goes out on the next tick (before_read); the wait ended on that
        # tick's deadline on purpose: not an overrun, no slot skipped.
        self.loop.waited_for_next()

    def finish(self, hw: Hardware, cmd: np.ndarray) -> None:
        hw.write(cmd)  # the last command, so the plant steps n_cycles times

    def summary(self) -> LoopSummary:
        return self.loop.summary()

    def jitter_p99_us(self) -> float | None:
        return self.loop.summary().jitter.p99_us


@dataclass(frozen=True)
class LoopResult:
    cycles: int  # control cycles run (missed ones included)
    mode: Mode
    wall_s: float  # wall time of the control cycles
    overruns: int  # real time: cycles whose work ended after the next deadline
    late_cycles: int  # cycles whose feedback came after its due time (used)
    jitter_p99_us: float | None
    missed_cycles: int = 0  # cycles whose feedback was incomplete at the limit (no step)


class ControlLoop:
    """Run `step` over `hardware` at the pace of `pacing`, handing each cycle to `recorders`.

    `gc` keeps the cyclic collector out of the cycles (default: paused); `progress(done,
    total)` is called every `progress_every` cycles (default: 50 times a run).
    """

    def __init__(self, hardware: Hardware, step: ControlStep, pacing: Pacing, *,
                 recorders: Sequence[CycleRecorder] = (), gc: GcPause | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 progress_every: int | None = None) -> None:
        self.hardware = hardware
        self.step = step
        self.pacing = pacing
        self.recorders = tuple(recorders)
        self.gc = gc if gc is not None else GcPause()
        self.progress = progress
        self.progress_every = progress_every
        self.cycles_done = 0
        self.late_done = 0
        self.overruns_done = 0
        self.missed_done = 0

    def partial_summary(self) -> dict[str, object]:
        """What a run that ended early had done (for the summary of a safe stop)."""
        return {"cycles": self.cycles_done, "mode": self.pacing.mode, "overruns": self.overruns_done,
                "missing_feedback_cycles": self.late_done, "missed_cycles": self.missed_done}

    def run(self, n_cycles: int) -> LoopResult:
        """Start the hardware, run `n_cycles` cycles, stop it (torque off or safe stop)."""
        if n_cycles <= 0:
            raise ConfigError(f"n_cycles = {n_cycles}: must be > 0")
        # The GC's full pass before the loop took up to 115 ms: do it before the hardware
        # starts (its first heartbeat starts the drives' consumer timeout).
        self.gc.prepare()
        try:
            return self._run(n_cycles)
        finally:
            self.gc.release()

    # The cycle is the hot path: locals instead of attributes, the missed cycle's path inline.
    # long function: the hot path, one function on purpose (a split would add calls per cycle).
    def _run(self, n_cycles: int) -> LoopResult:
        hw, step, pacing, recorders, gc = self.hardware, self.step, self.pacing, self.recorders, self.gc
        progress = self.progress
        every = self.progress_every or max(1, n_cycles // 50)
        clock = time.monotonic_ns
        fb = hw.start()
        step.reset()
        cmd = np.zeros(6, np.int64)
        late = overruns = k = missed = run_missed = 0
        watchdog, watchdog_ns = pacing.watchdog_cycles, pacing.watchdog_ns
        last_ok_ns = 0  # scheduled time of the last cycle with complete feedback
        # A cycle is recorded right after its command went out: lock-step writes it after the
        # step, real time on the next tick, so there the recording runs during the next
        # round trip's wait instead of between the feedback and the deadline.
        record_now = pacing.writes_after_step
        held: tuple[int, DriveFeedback, StepOutput, ControllerCycle] | None = None
        t_start = time.perf_counter()
        try:
            with gc:
                for timing in pacing.cycles(n_cycles):
                    k = timing.index
                    fb_ns = clock()
                    is_late = False
                    if k > 0:
                        pacing.before_read(hw, cmd)
                        if held is not None:
                            for r in recorders:
                                r.record(*held)
                            held = None
                        due, limit = pacing.read_window(timing)
                        got = hw.read(limit)
                        if got is None:
                            # Missed: no step; the last command is held. Enough in a row: stop.
                            missed += 1
                            run_missed += 1
                            self.missed_done = missed
                            if run_missed >= watchdog or (watchdog_ns is not None and timing.scheduled_ns
                                                          - last_ok_ns >= watchdog_ns):
                                raise SafetyStop(f"cycle {k}: feedback incomplete after "
                                                 f"{pacing.timeout_text} ({hw.missing()})")
                            pacing.missed(hw, cmd)
                            if timing.overrun:
                                overruns += 1
                            if recorders:
                                cycle = ControllerCycle(k, timing.scheduled_ns, pacing.woke_ns(timing), 0,
                                                        None, timing.overrun, overruns, 1, 0)
                                for r in recorders:
                                    r.record_missed(k, cycle)
                            self.cycles_done = k + 1
                            self.overruns_done = overruns
                            continue
                        run_missed = 0
                        fb = got
                        fb_ns = clock()
                        if fb_ns > due:
                            is_late = True
                            late += 1
                    last_ok_ns = timing.scheduled_ns
                    c0 = clock()
                    out = step(k, fb)
                    compute_ns = clock() - c0
                    woke = pacing.woke_ns(timing)
                    cmd = out.cmd_wire
                    pacing.after_step(hw, cmd)
                    if timing.overrun:
                        overruns += 1
                    if recorders:
                        cycle = ControllerCycle(k, timing.scheduled_ns, woke, compute_ns, fb_ns,
                                                timing.overrun, overruns, 0, 1 if is_late else 0)
                        if record_now:
                            for r in recorders:
                                r.record(k, fb, out, cycle)
                        else:
                            held = (k, fb, out, cycle)
                    self.cycles_done = k + 1
                    self.late_done = late
                    self.overruns_done = overruns
                    gc.guard()
                    if progress is not None and (k + 1) % every == 0:
                        progress(k + 1, n_cycles)
                pacing.finish(hw, cmd)
                if held is not None:
                    for r in recorders:
                        r.record(*held)
                    held = None
        except BaseException as exc:
            hw.stop(f"{type(exc).__name__}: {exc}")
            if held is not None:  # the last computed cycle, after the safe stop went out
                for r in recorders:
                    r.record(*held)
            raise
        wall = time.perf_counter() - t_start
        hw.stop(None)
        return LoopResult(cycles=k + 1, mode=pacing.mode, wall_s=wall,
                          overruns=pacing.summary().overruns, late_cycles=late,
                          jitter_p99_us=pacing.jitter_p99_us(), missed_cycles=missed)
