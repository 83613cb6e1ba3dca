"""Resident-memory sampling for the benchmarks' "resident memory flat over the run" report.

Linux keeps a process's current resident set (`VmRSS`), its peak (`VmHWM`, the high-water
mark) and its locked memory (`VmLck`) in `/proc/<pid>/status`, in KiB. Reading that file
costs tens of microseconds, so it is sampled at a low rate (default 1 Hz), and preferably
from *another* process or thread than the control loop: `RssSampler(pid=child_pid)` lets a
benchmark parent watch its loop child with zero cost inside the loop. The samples live in a
fixed-size buffer that halves its resolution when full (every other sample dropped, the
interval doubled), so a sampler left running for hours holds constant memory. Growth is a
least-squares line through (time, RSS) in KiB per minute, optionally after a warm-up that
is excluded because imports, first-touch page faults and caches fill up at the start;
`steady_growth()` takes the second half of the run as the steady state (the run summaries
of `hil plant` / `hil control` report that, with the peak).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MemStatus:
    """One reading of /proc/<pid>/status."""

    rss_kib: int  # VmRSS: resident set now, KiB
    hwm_kib: int  # VmHWM: peak resident set since the process started, KiB
    locked_kib: int  # VmLck: memory locked by mlock/mlockall, KiB


def parse_status(text: str) -> MemStatus:
    """Parse the text of /proc/<pid>/status; a missing field is an error, never a silent 0."""
    fields: dict[str, int] = {}
    for line in text.splitlines():
        key, sep, rest = line.partition(":")
        if sep and key in ("VmRSS", "VmHWM", "VmLck"):
            parts = rest.split()
            # The kernel always writes "<n> kB"; anything else is not a status file.
            if len(parts) != 2 or parts[1] != "kB":
                raise ConfigError(f"/proc status line {line!r}: expected '<n> kB'")
            fields[key] = int(parts[0])
    missing = [k for k in ("VmRSS", "VmHWM", "VmLck") if k not in fields]
    if missing:
        raise ConfigError(f"/proc status text lacks {missing} (a kernel thread or not Linux?)")
    return MemStatus(rss_kib=fields["VmRSS"], hwm_kib=fields["VmHWM"], locked_kib=fields["VmLck"])


def read_status(pid: int | None = None) -> MemStatus:
    """Memory status of process `pid` (default: this process)."""
    path = Path("/proc/self/status" if pid is None else f"/proc/{pid}/status")
    text = path.read_text()
    if "\nState:\tZ" in text or "\nState:\tX" in text:
        # An exited, not yet reaped process has no memory fields: it is gone, like ENOENT.
        raise ProcessLookupError(f"process {pid} has exited (zombie): no memory to sample")
    return parse_status(text)


def rss_kib(pid: int | None = None) -> int:
    """Resident set size now, KiB."""
    return read_status(pid).rss_kib


def peak_rss_kib(pid: int | None = None) -> int:
    """Peak resident set size since the process started (VmHWM), KiB."""
    return read_status(pid).hwm_kib


def fit_growth_kib_per_min(t_ns: np.ndarray, rss_kib_samples: np.ndarray) -> float:
    """Least-squares slope of RSS over time, KiB per minute (0.0 for fewer than 2 samples)."""
    t = np.asarray(t_ns, dtype=np.float64)
    y = np.asarray(rss_kib_samples, dtype=np.float64)
    if t.shape != y.shape:
        raise ConfigError(f"growth fit: {t.size} times but {y.size} RSS samples")
    if t.size < 2 or float(t.max() - t.min()) == 0.0:
        return 0.0
    t_min = (t - t[0]) / 60e9  # minutes from the first sample, centred below for conditioning
    tc = t_min - t_min.mean()
    return float(np.dot(tc, y - y.mean()) / np.dot(tc, tc))


@dataclass(frozen=True)
class MemoryGrowth:
    """Resident memory of a process over a run."""

    n_samples: int  # samples used in the fit (after the warm-up)
    duration_s: float  # span of those samples, s
    start_rss_kib: int  # first sample after the warm-up, KiB
    end_rss_kib: int  # last sample, KiB
    peak_rss_kib: int  # largest VmHWM seen over the whole run (warm-up included), KiB
    locked_kib: int  # VmLck at the last sample, KiB (non-zero after mlockall)
    growth_kib_per_min: float  # least-squares slope of VmRSS after the warm-up, KiB/min

    def summary(self) -> str:
        return (f"peak RSS {self.peak_rss_kib / 1024:.1f} MiB, RSS {self.start_rss_kib / 1024:.1f} -> "
                f"{self.end_rss_kib / 1024:.1f} MiB over {self.duration_s:.1f} s "
                f"({self.growth_kib_per_min:+.1f} KiB/min, {self.n_samples} samples)")


class RssSampler:
    """Samples VmRSS / VmHWM of one process at a low rate into a bounded buffer.

    Use it either with `start()` / `stop()` (a daemon thread that sleeps between samples)
    or by calling `maybe_sample()` from a loop of your own. `reader` and `clock` are
    injectable so the logic is testable without /proc or real time.
    """

    def __init__(
        self,
        pid: int | None = None,
        *,
        interval_s: float = 1.0,
        capacity: int = 4096,
        reader: Callable[[], MemStatus] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if interval_s <= 0:
            raise ConfigError(f"RssSampler interval_s={interval_s}: must be > 0 s")
        if capacity < 4 or capacity % 2:
            raise ConfigError(f"RssSampler capacity={capacity}: must be an even number >= 4")
        self._reader: Callable[[], MemStatus] = reader or (lambda: read_status(pid))
        self._clock = clock
        self._interval_ns = int(interval_s * 1e9)
        self._t_ns = np.zeros(capacity, dtype=np.int64)
        self._rss = np.zeros(capacity, dtype=np.int64)
        self._n = 0
        self._peak_kib = 0
        self._locked_kib = 0
        self._next_ns: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def interval_s(self) -> float:
        return self._interval_ns / 1e9

    def sample(self) -> MemStatus:
        """Take one sample now (regardless of the interval)."""
        st = self._reader()
        now = self._clock()
        with self._lock:
            if self._n == self._t_ns.size:
                # Full: keep every other sample and sample half as often -> constant memory.
                half = self._n // 2
                self._t_ns[:half] = self._t_ns[0 : self._n : 2]
                self._rss[:half] = self._rss[0 : self._n : 2]
                self._n = half
                self._interval_ns *= 2
            self._t_ns[self._n] = now
            self._rss[self._n] = st.rss_kib
            self._n += 1
            self._peak_kib = max(self._peak_kib, st.hwm_kib, st.rss_kib)
            self._locked_kib = st.locked_kib
            self._next_ns = now + self._interval_ns
        return st

    def maybe_sample(self) -> bool:
        """Sample if the interval has elapsed since the last sample; True if it sampled."""
        if self._next_ns is not None and self._clock() < self._next_ns:
            return False
        self.sample()
        return True

    def start(self) -> RssSampler:
        """Sample in a daemon thread until `stop()`."""
        if self._thread is not None:
            raise ConfigError("RssSampler.start(): already started")
        self._stop.clear()
        self.sample()

        def _run() -> None:
            while not self._stop.wait(self._interval_ns / 1e9):
                try:
                    self.sample()
                except OSError:
                    # The watched process exited: the run is over, keep what we have.
                    log.debug("RssSampler: process gone, stopping")
                    return

        self._thread = threading.Thread(target=_run, name="rss-sampler", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """End the sampling thread. A run shorter than the interval gets one last sample, so
        it still has a start and an end to fit over; a longer one does not (stop() comes
        after the run's summary was built, whose arrays would read as growth)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
            if self._n < 2:
                try:
                    self.sample()
                except OSError:
                    log.debug("RssSampler: process gone, no final sample")

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (t_ns, rss_kib) of the retained samples."""
        with self._lock:
            return self._t_ns[: self._n].copy(), self._rss[: self._n].copy()

    def steady_growth(self, min_warmup_s: float = 1.0) -> MemoryGrowth:
        """Growth over the second half of the sampled time (at least `min_warmup_s` skipped):
        a process that fills its pools and caches early and then stays flat reads ~0 here,
        while one that keeps growing reads its rate. The run summaries report this."""
        t, _ = self.samples()
        span_s = float(t[-1] - t[0]) / 1e9 if t.size else 0.0
        return self.growth(warmup_s=max(min_warmup_s, span_s / 2))

    def growth(self, warmup_s: float = 0.0) -> MemoryGrowth:
        """RSS growth after excluding the first `warmup_s` seconds of samples."""
        t, y = self.samples()
        if t.size == 0:
            raise ConfigError("RssSampler.growth(): no samples taken (call sample() or start())")
        keep = t >= t[0] + int(warmup_s * 1e9)
        if keep.sum() < 2:
            # Too short a run for a warm-up cut: fit what there is rather than nothing.
            keep = np.ones_like(keep)
        t, y = t[keep], y[keep]
        return MemoryGrowth(
            n_samples=int(t.size),
            duration_s=float(t[-1] - t[0]) / 1e9,
            start_rss_kib=int(y[0]),
            end_rss_kib=int(y[-1]),
            peak_rss_kib=int(self._peak_kib),
            locked_kib=int(self._locked_kib),
            growth_kib_per_min=fit_growth_kib_per_min(t, y),
        )
