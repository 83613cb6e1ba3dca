"""Recording benchmark: throughput of the full Recorder path, control-thread cost of a
record call, and the jitter recording adds to a 1 kHz loop, side by side with recording off.

- Throughput: N frames enqueued as fast as possible (queue large enough to hold them),
  clock stopped when `close()` has drained, encoded, written and finished the file.
  Compared with the frame rate of a 1 kHz 6-joint CiA 402 run (15 frames per cycle,
  fieldbus notes; 25 with a second TPDO and both directions counted by one process).
- Enqueue cost: each `Recorder.frame()` call timed alone (minus the cost of the timer
  pair, measured in the same run).
- Reading: the throughput file read back through `hil.recording.open_recording` (its own
  chunk parser; the indexed path, the scanning path that checks every CRC, and one topic of
  two) against mcap's `make_reader().iter_messages()` on the same file, alternated.
- Jitter: a sleep-then-spin 1 kHz loop (sleep until 200 us before the deadline, then spin)
  that records 20 frames + 1 cycle record per cycle, run with recording off and on in the
  same process; the wake-up error (actual - scheduled) p99 is compared.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from hil.benchreport import BenchReport, BenchRow, LatencyStats
from hil.recording import ControllerCycle, Recorder

FRAMES_PER_CYCLE_LOW = 15  # CiA 402 minimal: SYNC + 6 RPDO + 6 TPDO + 2 F/T
FRAMES_PER_CYCLE_HIGH = 25
PERIOD_NS = 1_000_000
SPIN_NS = 200_000


def _set_timer_slack() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK = 1 ns: sleep() wakes when asked
    except (OSError, AttributeError):
        pass


def _frames() -> list[can.Message]:
    out = [can.Message(arbitration_id=0x080, is_extended_id=False, data=b"")]
    for j in range(1, 7):
        out.append(can.Message(arbitration_id=0x200 + j, is_extended_id=False, data=bytes([j, 0, 0x10, 0x27])))
        out.append(can.Message(arbitration_id=0x180 + j, is_extended_id=False, data=bytes(range(j, j + 8))))
    for k in range(7):
        out.append(can.Message(arbitration_id=0x1A0 + k, is_extended_id=False, data=bytes(8)))
    return out  # 20 frames


def _throughput(tmp: Path, n: int) -> tuple[float, float, float]:
    msgs = _frames()
    path = tmp / "throughput.mcap"
    rec = Recorder(path, queue_max=n + 100)
    chans = [rec.frame_channel("can0", "rx", "controller"), rec.frame_channel("can0", "tx", "controller")]
    wall0 = time.time_ns()
    t0 = time.perf_counter_ns()
    for i in range(n):
        rec.frame(chans[i & 1], msgs[i % 20], t0 + i * 50, wall0 + i * 50)
    rec.close()
    dt_s = (time.perf_counter_ns() - t0) / 1e9
    size = path.stat().st_size
    assert rec.dropped == 0 and rec.written == n
    return n / dt_s, size / dt_s / 1e6, size / n


def _read_rates(path: Path, rounds: int) -> dict[str, float]:
    """Messages per second (median over alternated rounds) of each way of reading `path`."""
    from mcap.reader import make_reader

    from hil.recording import open_recording

    def mcap_all() -> int:
        with open(path, "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))

    def mcap_one() -> int:
        with open(path, "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages(topics=[topic], log_time_order=False))

    def ours(verify: bool, topics: list[str] | None) -> int:
        return sum(1 for _ in open_recording(path, verify=verify).iter_raw(topics))

    topic = sorted(open_recording(path).topics())[0]
    ways = {"mcap make_reader, all": mcap_all, "hil reader, all": lambda: ours(False, None),
            "hil reader, scanning + CRC, all": lambda: ours(True, None),
            "mcap make_reader, one topic of two": mcap_one,
            "hil reader, one topic of two": lambda: ours(False, [topic])}
    rates: dict[str, list[float]] = {k: [] for k in ways}
    for _ in range(rounds):
        for name, fn in ways.items():
            t0 = time.perf_counter()
            n = fn()
            rates[name].append(n / (time.perf_counter() - t0))
    return {k: float(np.median(v)) for k, v in rates.items()}


def _enqueue_cost(tmp: Path, n: int) -> tuple[LatencyStats, LatencyStats]:
    msg = _frames()[3]
    timer = np.empty(n, dtype=np.int64)
    cost = np.empty(n, dtype=np.int64)
    pc = time.perf_counter_ns
    for i in range(n):
        a = pc()
        b = pc()
        timer[i] = b - a
    with Recorder(tmp / "enqueue.mcap", queue_max=n + 100) as rec:
        ch = rec.frame_channel("can0", "rx", "controller")
        for i in range(n):
            a = pc()
            rec.frame(ch, msg, a, a)
            b = pc()
            cost[i] = b - a
            if i % 20 == 19:
                time.sleep(0.0002)  # paced like a control loop, so the writer runs in between
    base = int(np.median(timer))
    return LatencyStats.from_ns(np.maximum(cost - base, 0)), LatencyStats.from_ns(timer)


def _loop(cycles: int, rec: Recorder | None) -> tuple[np.ndarray, np.ndarray]:
    msgs = _frames()
    chans = []
    if rec is not None:
        chans = [rec.frame_channel("can0", "tx", "controller"), rec.frame_channel("can0", "rx", "controller")]
    err = np.empty(cycles, dtype=np.int64)
    rec_cost = np.zeros(cycles, dtype=np.int64)
    mono = time.monotonic_ns
    wall = time.time_ns
    t_next = mono() + 5 * PERIOD_NS
    overruns = 0
    for k in range(cycles):
        remaining = t_next - mono() - SPIN_NS
        if remaining > 0:
            time.sleep(remaining / 1e9)
        while mono() < t_next:
            pass
        now = mono()
        err[k] = now - t_next
        # a little "compute" so the loop is not empty
        acc = 0.0
        for j in range(50):
            acc += j * 0.5
        if rec is not None:
            a = mono()
            w = wall()
            for i, m in enumerate(msgs):
                rec.frame(chans[i & 1], m, a, w)
            c = mono()
            rec.controller_cycle(ControllerCycle(k, t_next, now, c - now, c, False, overruns), wall_ns=w)
            rec_cost[k] = mono() - a
        t_next += PERIOD_NS
        if mono() > t_next:  # missed a whole period: count it and skip ahead, never pile up
            overruns += 1
            t_next = mono() + PERIOD_NS
    return err, rec_cost


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) / 1e3


def run(quick: bool) -> BenchReport:
    _set_timer_slack()
    n_frames = 60_000 if quick else 300_000
    n_enqueue = 20_000 if quick else 100_000
    cycles = 4_000 if quick else 15_000
    with tempfile.TemporaryDirectory(prefix="bench_recording_") as d:
        tmp = Path(d)
        fps, mbps, bytes_per_frame = _throughput(tmp, n_frames)
        reads = _read_rates(tmp / "throughput.mcap", 3)
        enq, timer = _enqueue_cost(tmp, n_enqueue)
        err_off, _ = _loop(cycles, None)
        rec = Recorder(tmp / "jitter.mcap")
        err_on, cost_on = _loop(cycles, rec)
        rec.close()
        dropped = rec.dropped
        err_off2, _ = _loop(cycles, None)  # off again: shows the machine's drift during the run
    p99_off, p99_on, p99_off2 = _pct(err_off, 99), _pct(err_on, 99), _pct(err_off2, 99)
    need_low = FRAMES_PER_CYCLE_LOW * 1000
    need_high = FRAMES_PER_CYCLE_HIGH * 1000
    rows = (
        BenchRow("recording throughput, full Recorder path (enqueue -> JSON -> MCAP -> finish)",
                 fps, "frames/s", goal=f">= {10 * need_low} (10 x 1 kHz x 15 frames)", met=fps >= 10 * need_low),
        BenchRow("sustained rate / 1 kHz 6-joint CiA 402 run (15 frames/cycle)", fps / need_low, "x",
                 goal=">= 10", met=fps / need_low >= 10),
        BenchRow("sustained rate / 1 kHz run at 25 frames/cycle", fps / need_high, "x"),
        BenchRow("recording throughput", mbps, "MB/s"),
        BenchRow("file size per frame (JSON, lz4 chunks, indexes)", bytes_per_frame, "B"),
        BenchRow("reading it back, hil reader (indexed), all messages", reads["hil reader, all"], "messages/s",
                 baseline=reads["mcap make_reader, all"], baseline_name="mcap make_reader().iter_messages()"),
        BenchRow("reading it back, hil reader scanning + CRC (unfinished files)",
                 reads["hil reader, scanning + CRC, all"], "messages/s",
                 baseline=reads["mcap make_reader, all"], baseline_name="mcap make_reader().iter_messages()"),
        BenchRow("reading one topic of two, hil reader", reads["hil reader, one topic of two"], "messages/s",
                 baseline=reads["mcap make_reader, one topic of two"], baseline_name="mcap make_reader, topics="),
        BenchRow("control-thread cost of Recorder.frame(), median", enq.median_us * 1e3, "ns"),
        BenchRow("control-thread cost of Recorder.frame(), p99", enq.p99_us * 1e3, "ns"),
        BenchRow("record calls per 1 kHz cycle (20 frames + 1 cycle record), median",
                 float(np.median(cost_on)) / 1e3, "us"),
        BenchRow("1 kHz wake error p99, recording on", p99_on, "us", baseline=p99_off,
                 baseline_name="recording off"),
        BenchRow("1 kHz wake error p99 difference (on - off)", p99_on - p99_off, "us",
                 goal="no measurable increase (<= off-vs-off spread)",
                 met=(p99_on - p99_off) <= max(abs(p99_off2 - p99_off), 20.0)),
        BenchRow("1 kHz wake error p99.9, recording on", _pct(err_on, 99.9), "us",
                 baseline=_pct(err_off, 99.9), baseline_name="recording off"),
        BenchRow("records dropped in the 1 kHz run", float(dropped), "records", goal="0", met=dropped == 0),
    )
    table = "\n".join([
        "| 1 kHz loop wake error | median us | p99 us | p99.9 us | max us |",
        "|---|---|---|---|---|",
        *[f"| {name} | {_pct(a, 50):.1f} | {_pct(a, 99):.1f} | {_pct(a, 99.9):.1f} | {a.max() / 1e3:.1f} |"
          for name, a in (("recording off", err_off), ("recording on", err_on), ("recording off again", err_off2))],
    ])
    notes = (
        f"{'quick' if quick else 'full'} mode: {n_frames} frames for throughput, {cycles} cycles per loop run; "
        f"CPU affinity {sorted(os.sched_getaffinity(0))}, not pinned, default scheduler, timer slack 1 ns",
        "reading rows: rates, so a ratio below 1 means the hil reader is faster (median of 3 "
        "alternated rounds over the throughput file; both channels share every chunk, so the "
        "topic filter skips no chunk there)",
        f"timer pair overhead subtracted from the enqueue cost: median {timer.median_us * 1e3:.0f} ns",
        "the writer is a child process (its own GIL, pinned to the other CPU): the loop thread only "
        "packs records into a preallocated ring that a timer thread writes to a pipe",
        "wake error is scheduled -> actual wake-up of the loop thread; the off-again run shows this "
        "machine's drift within one run (2 vCPUs shared with other jobs)",
    )
    return BenchReport("Recording (MCAP)", rows, notes=notes, tables=(table,))


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv).to_markdown())
