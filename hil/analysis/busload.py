"""Bus load per bus from the recorded frames, against the layout's computed cycle time.

Each bus's frames (both directions, as the recording process saw them) are put in time
order and cut into cycles at every cycle-start frame: SYNC (0x080) on a CiA 402 bus, the
broadcast command frame on a packed CAN FD bus (it is also the SYNC). A cycle's bus time
is the sum of the worst-case durations of its frames (`BusConfig.message_time_ns`,
stuffing included), its load that time over the control period; this is the quantity
`Layout.loads()` computes from the layout alone, so the two agree when the recorded
traffic is the planned one and differ by exactly the extra frames otherwise (heartbeats,
EMCY, a retransmission a real adapter recorded). A frame seen in both directions in one
cycle (receive-own-messages echo) is counted once. Error frames take no data-frame time
and are counted apart. Without a layout the frame counts are still reported.

The max load is what a real bus at the control period would need in the worst cycle: its
cyclic frames plus the acyclic frames of the busiest period-long window inside it (a
lock-step cycle lasts several periods of wall time, and the heartbeats sent meanwhile
would be spread over as many periods on a real bus). Heartbeats of drives on one shared
grid land in one window and push it over the period; each drive at its own phase does not.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.fieldbus.layout import BusConfig, Layout
from hil.recording.reader import FrameRecord, Recording


@dataclass(frozen=True)
class BusLoadStats:
    bus: str
    period_ns: int
    frames_total: int  # every frame of this bus in the recording
    error_frames: int
    cycles: int  # cycle groups inside the window
    frames_per_cycle_median: float
    frames_per_cycle_min: int
    frames_per_cycle_max: int
    time_per_cycle_median_ns: float | None  # None without a layout entry for this bus
    time_per_cycle_max_ns: float | None
    load_median: float | None  # time per cycle / period
    # What a real bus at the period would need in the worst cycle, over the period: the
    # cycle's cyclic frames (the layout's `cycle_frames` IDs) plus the acyclic frames
    # (heartbeats, EMCY, NMT, SDO) of the busiest period-long window inside the cycle
    # (`time_per_period_max_ns` / period). A lock-step cycle lasts 2-4 periods here and a
    # stall more: the time-driven frames sent meanwhile would be spread over as many
    # periods on a real bus, so the raw `time_per_cycle_max_ns` over the period overstates
    # the load; the share of the cycle's own length (`load_max_of_cycle`) understates it.
    load_max: float | None
    time_per_period_max_ns: float | None
    # bus time / max(period, the cycle's length): the share of its wall time the bus took.
    load_max_of_cycle: float | None
    utilization: float | None  # bus time in the window / window length (real-time meaning)
    layout_cycle_time_ns: float | None  # what hil.fieldbus.layout computes for this bus
    layout_frames_per_cycle: int | None
    cycle_start_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    cycle_time_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    cycle_frames: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))


def _is_cycle_start(bus: BusConfig | None, fr: FrameRecord) -> bool:
    m = fr.msg
    if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
        return False
    if bus is not None and bus.fd_packed:
        return m.arbitration_id == bus.fd_command_id
    return m.arbitration_id == pdo.SYNC_ID and len(m.data) <= 1


def _timer(bus: BusConfig | None) -> Callable[[FrameRecord], float] | None:
    if bus is None:
        return None
    cache: dict[tuple[int, bool, bool, bool], float] = {}

    def t(fr: FrameRecord) -> float:
        m = fr.msg
        key = (len(m.data), m.is_fd, m.bitrate_switch, m.is_extended_id)
        v = cache.get(key)
        if v is None:
            try:
                v = bus.message_time_ns(m)
            except ConfigError:
                v = float("nan")  # a length the bus type cannot carry: shows up as NaN load
            cache[key] = v
        return v

    return t


def _window_max(stamps: list[int], times: list[float], window_ns: int) -> float:
    """Largest sum of `times` whose `stamps` (sorted) lie in one window of `window_ns`."""
    best = cur = 0.0
    lo = 0
    for hi, t in enumerate(times):
        cur += t
        while stamps[hi] - stamps[lo] >= window_ns:
            cur -= times[lo]
            lo += 1
        best = max(best, cur)
    return best


def _load_max_of_cycle(starts: np.ndarray, times: np.ndarray, period_ns: int) -> float:
    """max over cycles of bus time / max(period, cycle length); the last cycle: the period."""
    length = np.full(times.shape, float(period_ns))
    if starts.size > 1:
        length[:-1] = np.maximum(np.diff(starts).astype(np.float64), float(period_ns))
    return float((times / length).max())


# long function: one pass over the frames, per-cycle sums in locals.
def bus_load(frames: list[FrameRecord], bus_name: str, bus: BusConfig | None, period_ns: int,
             window_ns: tuple[int, int] | None = None) -> BusLoadStats:
    """Load of one bus from its recorded frames (any order: sorted here by monotonic time)."""
    frames = sorted(frames, key=lambda f: f.mono_ns)
    timer = _timer(bus)
    starts: list[int] = []
    counts: list[int] = []
    times: list[float] = []
    period_times: list[float] = []  # cyclic frames + the busiest period-long acyclic window
    cyclic_ids = {s.can_id for s in bus.cycle_frames()} if bus is not None else set()
    errors = 0
    cur_n = 0
    cur_t = cur_cyc = 0.0
    acyc_at: list[int] = []
    acyc_t: list[float] = []
    seen: dict[tuple[int, bytes], str] = {}
    for fr in frames:
        m = fr.msg
        if m.is_error_frame:
            errors += 1
            continue
        if _is_cycle_start(bus, fr):
            if starts:
                counts.append(cur_n)
                times.append(cur_t)
                period_times.append(cur_cyc + _window_max(acyc_at, acyc_t, period_ns))
            starts.append(fr.mono_ns)
            cur_n, cur_t, cur_cyc = 0, 0.0, 0.0
            acyc_at, acyc_t = [], []
            seen = {}
        if not starts:
            continue
        key = (m.arbitration_id, bytes(m.data))
        prev = seen.get(key)
        if prev is not None and prev != fr.direction:
            continue  # the echo of a frame this process sent (or received) in this cycle
        seen[key] = fr.direction
        cur_n += 1
        if timer is not None:
            ft = timer(fr)
            cur_t += ft
            if m.arbitration_id in cyclic_ids and not m.is_extended_id:
                cur_cyc += ft
            else:
                acyc_at.append(fr.mono_ns)
                acyc_t.append(ft)
    if starts:
        counts.append(cur_n)
        times.append(cur_t)
        period_times.append(cur_cyc + _window_max(acyc_at, acyc_t, period_ns))
    st = np.asarray(starts, dtype=np.int64)
    ct = np.asarray(times, dtype=np.float64)
    cp = np.asarray(period_times, dtype=np.float64)
    cf = np.asarray(counts, dtype=np.int64)
    if window_ns is not None and st.size:
        lo, hi = window_ns
        sel = (st >= lo) & (st <= hi)
        # The last group of a run is cut by the end of the recording: never a full cycle.
        st, ct, cp, cf = st[sel], ct[sel], cp[sel], cf[sel]
    elif st.size > 2:
        st, ct, cp, cf = st[1:-1], ct[1:-1], cp[1:-1], cf[1:-1]
    has_t = timer is not None and cf.size > 0
    util: float | None = None
    if has_t and st.size > 1:
        util = float(ct[:-1].sum() / (st[-1] - st[0]))
    return BusLoadStats(
        bus=bus_name, period_ns=period_ns, frames_total=len(frames), error_frames=errors,
        cycles=int(cf.size),
        frames_per_cycle_median=float(np.median(cf)) if cf.size else float("nan"),
        frames_per_cycle_min=int(cf.min()) if cf.size else 0,
        frames_per_cycle_max=int(cf.max()) if cf.size else 0,
        time_per_cycle_median_ns=float(np.median(ct)) if has_t else None,
        time_per_cycle_max_ns=float(ct.max()) if has_t else None,
        load_median=float(np.median(ct)) / period_ns if has_t else None,
        load_max=float(cp.max()) / period_ns if has_t else None,
        time_per_period_max_ns=float(cp.max()) if has_t else None,
        load_max_of_cycle=_load_max_of_cycle(st, ct, period_ns) if has_t else None,
        utilization=util,
        layout_cycle_time_ns=bus.cycle_time_ns() if bus is not None else None,
        layout_frames_per_cycle=len(bus.cycle_frames()) if bus is not None else None,
        cycle_start_ns=st, cycle_time_ns=ct, cycle_frames=cf,
    )


def bus_loads(rec: Recording, layout: Layout | None, period_ns: int,
              window_ns: tuple[int, int] | None = None) -> list[BusLoadStats]:
    """One BusLoadStats per bus that has recorded frames, in bus-name order.

    `window_ns` (monotonic, inclusive) keeps the cycles that start inside it, e.g. the
    control cycles' wake-ups; without it the first and last (partial) groups are dropped.
    """
    names = sorted({str(c.metadata.get("bus", "")) for c in rec.frame_channels()})
    by_name = {b.name: b for b in layout.buses} if layout is not None else {}
    out = []
    for name in names:
        frames = list(rec.iter_frames(bus=name))
        out.append(bus_load(frames, name, by_name.get(name), period_ns, window_ns))
    return out
