"""Fixed-period pacing on absolute deadlines, the clock of the controller's real-time mode.

`FixedPeriodLoop` paces a read -> update -> write cycle on absolute deadlines of the
monotonic clock: deadline k is `t0 + k * period`, computed by multiplication, so the loop
never drifts whatever the wake-up errors. Each cycle sleeps (absolute `clock_nanosleep`)
until `spin_margin_ns` before its deadline and spins on the clock for the rest, because
on this VM a plain sleep wakes 50-300 us late and a spin the whole period would be
throttled by the kernel (sched_rt_runtime: a SCHED_FIFO thread that never sleeps is
stopped ~50 ms every second). When a cycle's work ends after the *next* deadline it is
an overrun: by default the loop skips to the first deadline still ahead and counts the
skipped slots, so the schedule stays on the grid (a cycle that waited up to the next
deadline on purpose, `waited_for_next`, is no overrun). Timings go into preallocated numpy ring
buffers (nothing grows per cycle) and summarise into `hil.types.LatencyStats`.
`pacing=False` runs the same cycles back to back (lock-step mode: the caller's wait for
feedback paces the loop), still recording timings. The clock and the sleep are injectable
so the scheduling logic is tested on a fake clock, not by timing a noisy VM. `RtConfig`
also carries the process settings `hil.control.process_rt` applies.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np

from hil.errors import ConfigError, HilError
from hil.types import LatencyStats

OverrunPolicy = Literal["skip", "catch_up"]
SleepMethod = Literal["clock_nanosleep", "time_sleep"]

DEFAULT_SPIN_MARGIN_NS = 200_000

# Linux ABI constants (glibc headers): <time.h>.
_CLOCK_MONOTONIC = 1  # the clock behind time.monotonic_ns()
_TIMER_ABSTIME = 1


class RtSetupError(HilError, PermissionError):
    """A real-time setting that the configuration marked `required` could not be applied."""


@dataclass(frozen=True)
class RtConfig:
    """How the fixed-period loop paces itself and which process real-time settings it wants."""

    period_ns: int = 1_000_000  # control period, ns (1 ms = 1 kHz)
    # Sleep until deadline - spin_margin_ns, then spin on the clock up to the deadline, ns.
    # At most half the period: spinning the whole period gets a SCHED_FIFO thread throttled.
    spin_margin_ns: int = DEFAULT_SPIN_MARGIN_NS
    cpu_affinity: tuple[int, ...] | None = None  # CPUs to pin the calling thread to; None = leave
    sched_fifo_priority: int | None = None  # SCHED_FIFO priority 1..99; None = leave the policy
    mlockall: bool = False  # lock current and future pages in RAM (no page faults mid-cycle)
    timer_slack_ns: int | None = 1  # prctl(PR_SET_TIMERSLACK) of the calling thread, ns; None = leave
    # "skip": after an overrun jump to the first deadline still ahead and count the skipped
    # slots; "catch_up": run every slot, late ones back to back. Both stay on the t0 + k*period grid.
    overrun_policy: OverrunPolicy = "skip"
    pacing: bool = True  # False: no deadlines, cycles back to back (lock-step mode), timings still kept
    sleep_method: SleepMethod = "clock_nanosleep"  # absolute ctypes clock_nanosleep or time.sleep
    required: bool = False  # True: a requested setting that cannot be applied raises RtSetupError
    # PM QoS: hold /dev/cpu_dma_latency at this many us while the process lives (0: idle CPUs
    # poll instead of halting, as cyclictest requests); None = leave the CPU idle states alone.
    cpu_dma_latency_us: int | None = None

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ConfigError(f"RtConfig.period_ns={self.period_ns}: must be > 0 ns")
        if not 0 <= self.spin_margin_ns <= self.period_ns // 2:
            raise ConfigError(
                f"RtConfig.spin_margin_ns={self.spin_margin_ns}: must be in 0..period_ns/2 = "
                f"{self.period_ns // 2} ns; a spin over most of the period gets a SCHED_FIFO "
                f"thread throttled by the kernel (use RtConfig.for_rate_hz to pick it)")
        if self.cpu_affinity is not None and (
                not self.cpu_affinity or any(c < 0 for c in self.cpu_affinity)):
            raise ConfigError(f"RtConfig.cpu_affinity={self.cpu_affinity}: a non-empty tuple "
                              f"of CPU numbers >= 0, or None")
        if self.sched_fifo_priority is not None and not 1 <= self.sched_fifo_priority <= 99:
            raise ConfigError(f"RtConfig.sched_fifo_priority={self.sched_fifo_priority}: "
                              f"SCHED_FIFO priorities are 1..99 (or None to keep the policy)")
        if self.timer_slack_ns is not None and self.timer_slack_ns < 1:
            # prctl(PR_SET_TIMERSLACK, 0) means "reset to the default 50 us", not "zero".
            raise ConfigError(f"RtConfig.timer_slack_ns={self.timer_slack_ns}: must be >= 1 ns "
                              f"(0 would reset the kernel default of 50 us) or None")
        if self.cpu_dma_latency_us is not None and self.cpu_dma_latency_us < 0:
            raise ConfigError(f"RtConfig.cpu_dma_latency_us={self.cpu_dma_latency_us}: >= 0 us or None")
        if self.overrun_policy not in ("skip", "catch_up"):
            raise ConfigError(f"RtConfig.overrun_policy={self.overrun_policy!r}: 'skip' or 'catch_up'")
        if self.sleep_method not in ("clock_nanosleep", "time_sleep"):
            raise ConfigError(f"RtConfig.sleep_method={self.sleep_method!r}: "
                              f"'clock_nanosleep' or 'time_sleep'")

    @classmethod
    def for_rate_hz(cls, rate_hz: float, **kwargs: object) -> RtConfig:
        """Config for a loop rate in Hz; the spin margin defaults to min(200 us, period / 4)."""
        if rate_hz <= 0:
            raise ConfigError(f"RtConfig.for_rate_hz({rate_hz}): rate must be > 0 Hz")
        period_ns = round(1e9 / rate_hz)
        kwargs.setdefault("spin_margin_ns", min(DEFAULT_SPIN_MARGIN_NS, period_ns // 4))
        return cls(period_ns=period_ns, **kwargs)  # type: ignore[arg-type]

    @property
    def rate_hz(self) -> float:
        return 1e9 / self.period_ns


def libc() -> ctypes.CDLL:
    """The C library, with errno kept (ctypes calls of the real-time set-up and the sleep)."""
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


# ---------------------------------------------------------------------------------------
# Sleeping until an absolute monotonic time


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def make_sleep_until(method: SleepMethod = "clock_nanosleep") -> Callable[[int], None]:
    """A function that sleeps until an absolute time.monotonic_ns() value.

    "clock_nanosleep" calls clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) through ctypes
    (the GIL is released; an interrupted sleep resumes on the same absolute deadline);
    "time_sleep" uses time.sleep(deadline - now).
    """
    if method == "time_sleep":
        def sleep_rel(deadline_ns: int) -> None:
            dt = deadline_ns - time.monotonic_ns()
            if dt > 0:
                time.sleep(dt / 1e9)
        return sleep_rel
    lib = libc()
    fn = lib.clock_nanosleep
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    fn.restype = ctypes.c_int
    ts = _Timespec()  # reused: no allocation per cycle
    ref = ctypes.byref(ts)

    def sleep_abs(deadline_ns: int) -> None:
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while True:
            rc = fn(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ref, None)
            if rc != errno.EINTR:
                break
        if rc != 0:
            raise OSError(rc, f"clock_nanosleep: {os.strerror(rc)}")
    return sleep_abs


# ---------------------------------------------------------------------------------------
# The loop


@dataclass(frozen=True, slots=True)
class CycleTiming:
    """Timing of one cycle, handed to the caller right after the wake-up."""

    index: int  # cycles run so far before this one (0, 1, 2, ...); skipped slots not counted
    slot: int  # position on the deadline grid: scheduled_ns = t0 + slot * period
    scheduled_ns: int  # deadline of this cycle on the monotonic clock, ns
    woke_ns: int  # when the loop handed the cycle over, monotonic ns
    jitter_ns: int  # woke_ns - scheduled_ns, ns (>= 0: the spin never releases early)
    # The previous cycle's work ended after the deadline that followed it (an overrun);
    # this cycle therefore starts late (catch_up) or after skipped slots (skip).
    overrun: bool
    missed: int  # grid slots skipped just before this cycle (skip policy), count


@dataclass(frozen=True)
class LoopSummary:
    cycles: int  # cycles run
    overruns: int  # cycles whose work ended after the next deadline
    missed: int  # grid slots skipped because of overruns
    overrun_fraction: float  # overruns / cycles
    jitter: LatencyStats  # wake-up jitter over the retained window, us
    work: LatencyStats  # woke -> end of the caller's work, over the retained window, us
    max_jitter_all_us: float  # largest jitter over the whole run, even beyond the window, us
    late_over_period: int  # cycles woken more than one period late, whole run, count
    window_cycles: int  # cycles the percentiles are computed from (ring buffer size)
    duration_ns: int  # first deadline -> end of the last cycle's work, ns
    period_ns: int
    pacing: bool

    def summary(self) -> str:
        j = self.jitter
        return (f"{self.cycles} cycles at {1e9 / self.period_ns:.0f} Hz"
                f"{'' if self.pacing else ' (unpaced)'}: jitter median {j.median_us:.1f} us, "
                f"p99 {j.p99_us:.1f} us, p99.9 {j.p999_us:.1f} us, max {self.max_jitter_all_us:.1f} us; "
                f"{self.overruns} overruns ({100 * self.overrun_fraction:.3f} %), {self.missed} "
                f"slots missed, work median {self.work.median_us:.1f} us")


class LoopStats:
    """Per-cycle timings in preallocated ring buffers plus whole-run counters."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ConfigError(f"LoopStats capacity={capacity}: must be >= 1 cycle")
        self.capacity = capacity
        self.scheduled_ns = np.zeros(capacity, dtype=np.int64)
        self.woke_ns = np.zeros(capacity, dtype=np.int64)
        self.end_ns = np.zeros(capacity, dtype=np.int64)
        self.missed = np.zeros(capacity, dtype=np.int32)
        self.overrun = np.zeros(capacity, dtype=np.bool_)
        # np.zeros maps untouched zero pages: the first write of each page would fault
        # mid-cycle and RSS would creep up over the run. Touch every page now instead.
        for a in (self.scheduled_ns, self.woke_ns, self.end_ns, self.missed, self.overrun):
            a.fill(0)
        self.cycles = 0
        self.overruns = 0
        self.missed_total = 0
        self.max_jitter_ns = 0
        self.late_over_period = 0
        self.first_scheduled_ns: int | None = None
        self.last_end_ns = 0

    def _window(self) -> slice | np.ndarray:
        n = min(self.cycles, self.capacity)
        if self.cycles <= self.capacity:
            return slice(0, n)
        start = self.cycles % self.capacity  # oldest retained entry
        return np.r_[start:self.capacity, 0:start]

    def jitter_ns(self) -> np.ndarray:
        """Wake-up jitter of the retained cycles, oldest first, ns."""
        w = self._window()
        return self.woke_ns[w] - self.scheduled_ns[w]

    def work_ns(self) -> np.ndarray:
        """Woke -> work end of the retained cycles, oldest first, ns."""
        w = self._window()
        return self.end_ns[w] - self.woke_ns[w]

    def overrun_flags(self) -> np.ndarray:
        return self.overrun[self._window()].copy()

    def summary(self, period_ns: int, pacing: bool) -> LoopSummary:
        if self.cycles == 0:
            raise ConfigError("loop summary: no cycle has run yet")
        first = self.first_scheduled_ns or 0
        return LoopSummary(
            cycles=self.cycles, overruns=self.overruns, missed=self.missed_total,
            overrun_fraction=self.overruns / self.cycles,
            jitter=LatencyStats.from_ns(self.jitter_ns()), work=LatencyStats.from_ns(self.work_ns()),
            max_jitter_all_us=self.max_jitter_ns / 1e3, late_over_period=self.late_over_period,
            window_cycles=min(self.cycles, self.capacity), duration_ns=self.last_end_ns - first,
            period_ns=period_ns, pacing=pacing)


class FixedPeriodLoop:
    """Absolute-deadline fixed-period loop: sleep, spin, hand the cycle to the caller.

        loop = FixedPeriodLoop(RtConfig(period_ns=1_000_000))
        for t in loop.cycles(duration_ns=10 * 10**9):
            read(); update(); write()   # the cycle's work, timed until the next iteration
        print(loop.summary().summary())

    The work of a cycle is everything the caller does between two iterations. `clock`
    (monotonic ns) and `sleep_until` (absolute ns) default to the real ones; tests inject
    a fake pair. `stats_capacity` bounds the per-cycle buffers (a ring buffer, 29 bytes a
    cycle, prefaulted; the default 131072 cycles is 131 s at 1 kHz, 3.6 MiB): percentiles
    cover the last `stats_capacity` cycles, counters and the max cover the whole run.
    """

    def __init__(
        self,
        cfg: RtConfig,
        *,
        clock: Callable[[], int] | None = None,
        sleep_until: Callable[[int], None] | None = None,
        stats_capacity: int = 1 << 17,
    ) -> None:
        self.cfg = cfg
        self._clock: Callable[[], int] = clock or time.monotonic_ns
        self._sleep_until = sleep_until or make_sleep_until(cfg.sleep_method)
        self.stats = LoopStats(stats_capacity)
        self._stop = False
        self._waited = False

    def stop(self) -> None:
        """Ask the loop to end before its next cycle (e.g. from a signal handler)."""
        self._stop = True

    def waited_for_next(self) -> None:
        """The cycle the caller holds ended by waiting up to the next deadline on purpose
        (real time: its feedback never came, the cycle is missed). That is no overrun: the
        next cycle runs at once, on its own deadline; it overruns only when it ended after
        the deadline after that one."""
        self._waited = True

    def summary(self) -> LoopSummary:
        return self.stats.summary(self.cfg.period_ns, self.cfg.pacing)

    def cycles(self, n_cycles: int | None = None, *, duration_ns: int | None = None,
               start_ns: int | None = None) -> Iterator[CycleTiming]:
        """Yield one `CycleTiming` per cycle, right after its wake-up.

        Stops after `n_cycles` cycles run (skipped slots do not count), or when the next
        deadline is `duration_ns` or more past the first one (unpaced: when `duration_ns`
        of wall time has passed), or on `stop()` / `break`; all None runs until stopped.
        The first deadline is `start_ns` (monotonic ns), default one period from now.
        """
        if n_cycles is not None and n_cycles < 0:
            raise ConfigError(f"cycles(n_cycles={n_cycles}): must be >= 0")
        if duration_ns is not None and duration_ns < 0:
            raise ConfigError(f"cycles(duration_ns={duration_ns}): must be >= 0 ns")
        if self.cfg.pacing:
            return self._paced(n_cycles, duration_ns, start_ns)
        return self._unpaced(n_cycles, duration_ns)

    def run(self, step_fn: Callable[[CycleTiming], object], n_cycles: int | None = None, *,
            duration_ns: int | None = None) -> LoopSummary:
        """Call `step_fn(timing)` once per cycle; it may return False to end the loop."""
        for t in self.cycles(n_cycles, duration_ns=duration_ns):
            if step_fn(t) is False:
                break
        return self.summary()

    # The two generators below are the hot path: locals instead of attributes on purpose.

    # long function: the real-time hot path: locals instead of attributes, no calls split off.
    def _paced(self, n_cycles: int | None, duration_ns: int | None,
               start_ns: int | None) -> Iterator[CycleTiming]:
        cfg = self.cfg
        period = cfg.period_ns
        margin = cfg.spin_margin_ns
        skip = cfg.overrun_policy == "skip"
        clock = self._clock
        sleep_until = self._sleep_until
        st = self.stats
        cap = st.capacity
        sched_a, woke_a, end_a, missed_a, over_a = (st.scheduled_ns, st.woke_ns, st.end_ns,
                                                    st.missed, st.overrun)
        self._stop = False
        self._waited = False
        t0 = clock() + period if start_ns is None else start_ns
        if st.first_scheduled_ns is None:
            st.first_scheduled_ns = t0
        limit_slot = None if duration_ns is None else -(-duration_ns // period)  # ceil
        slot = 0
        run = 0
        missed = 0
        prev_overrun = False
        pos = -1
        try:
            while not self._stop and (n_cycles is None or run < n_cycles) and (
                    limit_slot is None or slot < limit_slot):
                deadline = t0 + slot * period
                wake_at = deadline - margin
                now = clock()
                if now < wake_at:
                    sleep_until(wake_at)
                    now = clock()
                while now < deadline:  # the spin: at most `margin` ns
                    now = clock()
                pos = st.cycles % cap
                sched_a[pos] = deadline
                woke_a[pos] = now
                missed_a[pos] = missed
                # Skipped slots are counted by the cycle that follows them, so a run that
                # ends on an overrun does not count slots nobody was going to run.
                st.missed_total += missed
                jitter = now - deadline
                if jitter > st.max_jitter_ns:
                    st.max_jitter_ns = jitter
                if jitter > period:
                    st.late_over_period += 1
                st.cycles += 1
                yield CycleTiming(run, slot, deadline, now, jitter, prev_overrun, missed)
                end = clock()
                end_a[pos] = end
                if self._waited:  # a missed cycle: its wait ends on the next deadline
                    self._waited = False
                    prev_overrun = end > deadline + period + period
                else:
                    prev_overrun = end > deadline + period
                over_a[pos] = prev_overrun
                pos = -1
                run += 1
                if prev_overrun:
                    st.overruns += 1
                    if skip:
                        # First slot whose deadline is still ahead of `end`.
                        nxt = (end - t0) // period + 1
                        missed = nxt - slot - 1
                        slot = nxt
                        continue
                missed = 0
                slot += 1
        finally:
            if pos >= 0:  # closed by break / exception while the caller held the cycle
                end = clock()
                end_a[pos] = end
                over_a[pos] = end > sched_a[pos] + period
                if over_a[pos]:
                    st.overruns += 1
            if st.cycles:
                st.last_end_ns = int(end_a[(st.cycles - 1) % cap])

    def _unpaced(self, n_cycles: int | None, duration_ns: int | None) -> Iterator[CycleTiming]:
        clock = self._clock
        st = self.stats
        cap = st.capacity
        sched_a, woke_a, end_a, missed_a, over_a = (st.scheduled_ns, st.woke_ns, st.end_ns,
                                                    st.missed, st.overrun)
        self._stop = False
        start = clock()
        if st.first_scheduled_ns is None:
            st.first_scheduled_ns = start
        stop_at = None if duration_ns is None else start + duration_ns
        ready = start  # when the cycle could start: the end of the previous one
        run = 0
        pos = -1
        try:
            while not self._stop and (n_cycles is None or run < n_cycles):
                now = clock()
                if stop_at is not None and now >= stop_at:
                    break
                pos = st.cycles % cap
                sched_a[pos] = ready
                woke_a[pos] = now
                missed_a[pos] = 0
                over_a[pos] = False  # no deadlines, no overruns: only the timings are kept
                jitter = now - ready
                if jitter > st.max_jitter_ns:
                    st.max_jitter_ns = jitter
                st.cycles += 1
                yield CycleTiming(run, run, ready, now, jitter, False, 0)
                ready = clock()
                end_a[pos] = ready
                pos = -1
                run += 1
        finally:
            if pos >= 0:
                end_a[pos] = clock()
            if st.cycles:
                st.last_end_ns = int(end_a[(st.cycles - 1) % cap])
