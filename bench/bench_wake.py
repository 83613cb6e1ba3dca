"""Benchmark: what one blocking wait does to the next control cycle's compute on this VM.

Every HIL cycle blocks at least once (the controller waits for feedback, the plant for the
SYNC). This runs the IFTC update, pinned to CPU 0, back to back and after each kind of
gap of the size a lock-step cycle has: a 500 us spin on the clock (no kernel), a short
system call burst, a pipe round trip, a 50 us and a 500 us sleep, and the 500 us sleep
with PM QoS 0 us held (`hil.control.process_rt.hold_cpu_dma_latency`: idle CPUs poll instead of halting).
Baseline: the same update back to back. On the 2-vCPU VM the update after any sleep took
1.5-4.5x its back-to-back time, PM QoS or not; a spin of the same length did not: the cost
comes with going idle and waking up (the hypervisor's work on the vCPU), not with the wait.

    python bench/bench_wake.py [--quick]
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hil.benchreport import BenchReport, BenchRow, LatencyStats  # noqa: E402


def _spin_ns(ns: int) -> None:
    end = time.perf_counter_ns() + ns
    while time.perf_counter_ns() < end:
        pass


def _time_after(gap: Callable[[], None] | None, n: int) -> LatencyStats:
    from bench_controller import _measurements

    from controller import make_controller
    from hil.model import load_arm
    from hil.scenario import load_scenario

    sc = load_scenario("plane_4_1")
    ctrl = make_controller("iftc", sc.controller, load_arm(), sc.scenario.period_s)
    ms = _measurements(n + 300, np.zeros(6))
    for m in ms[:300]:
        ctrl.update(m)
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i, m in enumerate(ms[300:]):
        if gap is not None:
            gap()
        t0 = clock()
        ctrl.update(m)
        out[i] = clock() - t0
    return LatencyStats.from_ns(out)


def run(quick: bool = False) -> BenchReport:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from hil.control import process_rt

    n = 500 if quick else 3000
    with contextlib.suppress(OSError):
        os.sched_setaffinity(0, {0})
    r, w = os.pipe()

    def syscalls() -> None:
        for _ in range(50):
            os.getppid()

    def pipe_round_trip() -> None:
        os.write(w, b"x")
        os.read(r, 1)

    cases: list[tuple[str, Callable[[], None] | None]] = [
        ("back to back (baseline)", None),
        ("after a 500 us spin on the clock", lambda: _spin_ns(500_000)),
        ("after 50 getppid() system calls", syscalls),
        ("after a pipe write + read", pipe_round_trip),
        ("after a 50 us sleep", lambda: time.sleep(50e-6)),
        ("after a 500 us sleep", lambda: time.sleep(500e-6)),
    ]
    stats = [(name, _time_after(gap, n)) for name, gap in cases]
    step = process_rt.hold_cpu_dma_latency(0)
    if step.status == "applied":
        stats.append(("after a 500 us sleep, PM QoS 0 us", _time_after(lambda: time.sleep(500e-6), n)))
        process_rt.release_cpu_dma_latency()
    os.close(r)
    os.close(w)
    base = stats[0][1]
    rows = [BenchRow(f"IFTC update {name}, median", st.median_us, "us", baseline=base.median_us,
                     baseline_name="back to back") for name, st in stats[1:]]
    lines = ["| IFTC update (3-D task) | median [us] | p99 [us] | x back to back |", "|---|---|---|---|"]
    lines += [f"| {name} | {st.median_us:.1f} | {st.p99_us:.1f} | {st.median_us / base.median_us:.2f} |"
              for name, st in stats]
    notes = [f"{n} updates per case, pinned to CPU 0; PM QoS: {step.status} ({step.message})"]
    return BenchReport("What a blocking wait costs the next cycle (IFTC update after a gap)", tuple(rows),
                       tuple(notes), ("\n".join(lines),))


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv).to_markdown())
