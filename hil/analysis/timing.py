"""Per-cycle timing of a recording: wake-up jitter, SYNC -> feedback latency, compute time.

From the controller's `/controller/cycle` records (hil.recording.schemas.ControllerCycle):
- wake error: actual wake-up minus the scheduled one, against the absolute deadline grid
  (real-time mode). Lock-step has no schedule: its "wake-up" is when the cycle's SYNC went
  out, which is before the previous cycle's recording ends, so the difference was negative
  and meant nothing; it is left empty (n = 0) there.
- interval error: time between successive wake-ups minus the period (real-time mode; in
  lock-step the interval is the whole cycle and its "error" is how far from real time
  the run was, reported but not a jitter).
- latency: feedback_complete - actual wake: the controller sends SYNC right after it
  wakes, so this is SYNC -> last feedback frame received (bus, plant step, transport).
- compute: from the feedback to the command, from the record: decoding the measurement, the
  control law's update, the safety checks and encoding the command.
From the plant's `/plant/cycle` records and its sent frames:
- plant turnaround: the plant took up a SYNC (`sync_arrival_ns`) -> its last feedback
  frame of that cycle (TPDOs, F/T) was handed to the bus (the recorder stamps a batch just
  before it is sent), over the cycles that stepped the FMU (control cycles, as the SYNC
  latency counts). Both ends are on the plant's clock and the SYNC latency on the
  controller's, so `SYNC -> feedback` minus the turnaround is the transport both ways
  with each side's send and receive, even when the two processes run on different hosts
  with unsynchronised clocks.
The mode is inferred from the schedule: a paced loop's scheduled wake-ups lie on a grid of
exactly one period. Cycle indices that are absent (a recorder overflow or a truncated
file) are reported as gaps, never silently joined.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from hil.analysis.stats import Distribution, distribution
from hil.recording.schemas import ControllerCycle, PlantCycle


@dataclass(frozen=True)
class ControllerTiming:
    n_cycles: int
    first_cycle: int
    last_cycle: int
    mode: str  # "realtime" | "lockstep" | "unknown"
    period_ns: int
    wake_error: Distribution
    interval_error: Distribution
    latency: Distribution
    compute: Distribution
    overrun_cycles: int  # records with overrun = true
    overrun_count: int  # the loop's own counter in the last record
    missing_feedback_cycles: int  # feedback_complete null: feedback never complete
    missing_frames: int
    late_frames: int
    gaps: tuple[tuple[int, int], ...]  # (last cycle before the gap, cycles missing)
    # Raw series for plots and histograms (ns; latency only where feedback completed).
    cycle: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    wake_error_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    interval_error_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    latency_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    latency_cycle: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    compute_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))

    def distributions(self) -> list[Distribution]:
        return [self.wake_error, self.interval_error, self.latency, self.compute]


@dataclass(frozen=True)
class PlantTiming:
    n_cycles: int
    sync_interval: Distribution  # between successive SYNC arrivals
    fmu_step: Distribution
    turnaround: Distribution  # SYNC taken up -> last feedback frame to the bus (n = 0: no frames)
    sync_interval_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    fmu_step_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    turnaround_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))


# Frames a plant sends that are not a cycle's feedback: EMCY 0x081-0x0FF, SDO responses
# 0x580-0x5FF, NMT error control (heartbeat, boot-up) 0x700-0x77F.
_NOT_FEEDBACK = ((0x081, 0x0FF), (0x580, 0x5FF), (0x700, 0x77F))


def is_feedback_id(can_id: int) -> bool:
    """A frame the plant sends in answer to a SYNC (TPDO or F/T sensor frame)."""
    return not any(lo <= can_id <= hi for lo, hi in _NOT_FEEDBACK)


def _gaps(idx: np.ndarray) -> tuple[tuple[int, int], ...]:
    if idx.size < 2:
        return ()
    d = np.diff(idx)
    where = np.nonzero(d != 1)[0]
    return tuple((int(idx[i]), int(d[i] - 1)) for i in where)


def infer_mode(scheduled_ns: np.ndarray, period_ns: int) -> str:
    if scheduled_ns.size < 3:
        return "unknown"
    d = np.diff(scheduled_ns)
    # Paced: deadlines differ by whole periods (a skipped slot is several); unpaced: the
    # previous cycle's end, which is never an exact multiple for long.
    on_grid = np.mean((d % period_ns) == 0)
    return "realtime" if on_grid > 0.99 else "lockstep"


def controller_timing(cycles: Iterable[ControllerCycle], period_ns: int,
                      mode: str | None = None) -> ControllerTiming:
    """Timing of the cycles; `mode` from the recording's metadata, else inferred."""
    recs: Sequence[ControllerCycle] = sorted(cycles, key=lambda c: c.cycle)
    idx = np.array([c.cycle for c in recs], dtype=np.int64)
    sched = np.array([c.scheduled_wake_ns for c in recs], dtype=np.int64)
    woke = np.array([c.actual_wake_ns for c in recs], dtype=np.int64)
    comp = np.array([c.compute_ns for c in recs], dtype=np.int64)
    fb_ok = np.array([c.feedback_complete_ns is not None for c in recs], dtype=bool)
    fb = np.array([c.feedback_complete_ns or 0 for c in recs], dtype=np.int64)
    mode = mode if mode in ("lockstep", "realtime") else infer_mode(sched, period_ns)
    wake_err = woke - sched if mode != "lockstep" else np.zeros(0, np.int64)
    # Successive wake-ups only across consecutive cycle indices (a gap is not an interval).
    consecutive = np.diff(idx) == 1 if idx.size > 1 else np.zeros(0, bool)
    interval_err = (np.diff(woke) - period_ns)[consecutive] if idx.size > 1 else np.zeros(0, np.int64)
    # Cycle 0 has no SYNC of its own (its feedback is the enable sequence's): skip it.
    lat_sel = fb_ok & (idx > 0)
    latency = (fb - woke)[lat_sel]
    return ControllerTiming(
        n_cycles=int(idx.size),
        first_cycle=int(idx[0]) if idx.size else 0,
        last_cycle=int(idx[-1]) if idx.size else -1,
        mode=mode,
        period_ns=period_ns,
        wake_error=distribution("wake-up error vs schedule", wake_err),
        interval_error=distribution("wake-up interval - period", interval_err),
        latency=distribution("SYNC -> feedback complete", latency),
        compute=distribution("compute (decode, law, safety, encode)", comp),
        overrun_cycles=int(sum(c.overrun for c in recs)),
        overrun_count=int(recs[-1].overrun_count) if recs else 0,
        missing_feedback_cycles=int((~fb_ok).sum()),
        missing_frames=int(sum(c.missing_frames for c in recs)),
        late_frames=int(sum(c.late_frames for c in recs)),
        gaps=_gaps(idx),
        cycle=idx, wake_error_ns=wake_err, interval_error_ns=interval_err,
        latency_ns=latency, latency_cycle=idx[lat_sel], compute_ns=comp,
    )


def plant_timing(cycles: Iterable[PlantCycle], feedback_tx_ns: Sequence[int] | None = None) -> PlantTiming:
    """`feedback_tx_ns`: monotonic send stamps of the plant's feedback frames (`is_feedback_id`);
    without them the turnaround is empty."""
    recs = sorted(cycles, key=lambda c: c.sync_arrival_ns)
    arr = np.array([c.sync_arrival_ns for c in recs], dtype=np.int64)
    step = np.array([c.fmu_step_ns for c in recs], dtype=np.int64)
    interval = np.diff(arr) if arr.size > 1 else np.zeros(0, np.int64)
    turn = np.zeros(0, np.int64)
    if feedback_tx_ns is not None and arr.size > 1:
        tx = np.sort(np.asarray(feedback_tx_ns, dtype=np.int64))
        # A cycle's frames are those sent before the next SYNC was taken up; the last cycle
        # has no such bound (what follows is the end of the run) and is left out.
        stepped = step[:-1] > 0  # enable / braked cycles do not step the FMU: not control cycles
        start, end = arr[:-1][stepped], arr[1:][stepped]
        lo = np.searchsorted(tx, start, side="left")
        hi = np.searchsorted(tx, end, side="left")
        has = hi > lo
        turn = tx[hi[has] - 1] - start[has]
    return PlantTiming(len(recs), distribution("SYNC arrival interval", interval),
                       distribution("FMU step", step),
                       distribution("plant turnaround (SYNC -> feedback sent)", turn),
                       interval, step, turn)
