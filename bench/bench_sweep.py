"""Benchmark: `hil sweep` throughput on Dask with 1 and 2 workers, against the same runs alone.

In one process and one run of this script:
- *alone*: runs of scenario 4.1 with IFTC at 1 kHz (8 s of simulated time each; 1 s with
  --quick), one after the other through `hil.apps._simulate.run_one` + `metrics_of`, exactly
  what `hil sim` does: the median wall time per run, and its inverse, runs per second;
- *1 worker* and *2 workers*: runs of the same scenario (other noise seeds) through the
  sweep engine on two embedded LocalClusters, timed from submission to the last result,
  after the clusters are up and each worker has imported the project (start-up is
  reported apart);
- in rounds that interleave the three, so the drifting load of a shared machine hits each
  alike: the per-run overhead of the sweep = (1-worker wall) / (alone wall) - 1 for the
  same number of runs (goal < 5 %), and the speed-up of 2 workers over 1 (goal >= 1.8x on
  2 cores), medians over the rounds;
- the CPU time per run, alone (this process) and in a worker (the worker's whole process,
  its Dask threads included): the overhead that does not depend on how much of the
  machine other jobs take, and each run's share of a core (CPU / wall), which says how
  much of the second core there was to speed up with.
From the measured CPU cost per run it states what 16 dedicated cores, or nodes of 16,
would give (runs are independent and ship a few KB back, so the scheduler is far from
being the limit at these rates), and what the wall times measured here would give.
Run: `python bench/bench_sweep.py [--quick]` or `hil bench sweep`.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hil.benchreport import BenchReport, BenchRow  # noqa: E402

GOAL_SPEEDUP = 1.8
GOAL_OVERHEAD = 0.05


def _tasks(duration_s: float, n: int, first_seed: int) -> list[Any]:
    from hil.sweep.spec import plan_sweep, spec_from_dict

    plan = plan_sweep(spec_from_dict({"sweep": {
        "scenarios": ["plane_4_1"], "controllers": ["iftc"],
        "noise_seeds": list(range(first_seed, first_seed + n)),
        "set": {"scenario.duration_s": duration_s}}}))
    return list(plan.tasks.values())


def _batch(client: Any, tasks: list[Any]) -> tuple[float, list[tuple[float, float]]]:
    """(wall s from submission to the last result, per run (wall s, CPU s) inside the workers)."""
    from hil.sweep.engine import _run_dask

    walls: list[tuple[float, float]] = []

    def collect(r: dict[str, Any]) -> None:
        if r["status"] != "ok":
            raise RuntimeError(f"benchmark run failed: {r['error']}")
        walls.append((float(r["wall_s"]), float(r["cpu_s"])))

    t0 = time.perf_counter()
    _run_dask(client, tasks, collect)
    return time.perf_counter() - t0, walls


def run(quick: bool = False) -> BenchReport:
    from distributed import Client

    from hil.apps._simulate import metrics_of, run_one
    from hil.model import load_arm
    from hil.sweep.engine import local_cluster
    from hil.sweep.runner import warm_worker
    from plant_fmu.build import ensure_built

    ensure_built()
    duration_s = 1.0 if quick else 8.0
    rounds = 2 if quick else 4
    per = 2  # runs per worker per batch
    arm = load_arm()
    seed = iter(range(1, 10_000))
    run_one(_tasks(0.05, 1, 9999)[0].scenario, "iftc", arm=arm)  # warm: imports, FMU unpack
    t0 = time.perf_counter()
    c1, c2 = local_cluster(1), local_cluster(2)
    with c1, c2, Client(c1) as cl1, Client(c2) as cl2:
        for cl, n in ((cl1, 1), (cl2, 2)):
            cl.wait_for_workers(n)
            cl.run(warm_worker)
        startup = time.perf_counter() - t0
        # Rounds interleave the three ways, so that the load of other jobs on this shared
        # machine, which drifts by several x within minutes, hits each about alike; the
        # ratios are taken within a round and their median reported.
        alone_all: list[float] = []
        alone_cpu: list[float] = []
        in1: list[tuple[float, float]] = []
        in2: list[tuple[float, float]] = []
        overheads, speedups, wall1s, wall2s = [], [], [], []
        for _ in range(rounds):
            alone = []
            for t in _tasks(duration_s, per, next(seed) * 100):
                a0, p0 = time.perf_counter(), time.process_time()
                metrics_of(t.scenario, "iftc", run_one(t.scenario, "iftc", arm=arm))
                alone.append(time.perf_counter() - a0)
                alone_cpu.append(time.process_time() - p0)
            w1, r1 = _batch(cl1, _tasks(duration_s, per, next(seed) * 100))
            w2, r2 = _batch(cl2, _tasks(duration_s, 2 * per, next(seed) * 100))
            w1b, r1b = _batch(cl1, _tasks(duration_s, 2 * per, next(seed) * 100))
            alone_all += alone
            in1 += r1 + r1b
            in2 += r2
            overheads.append((w1 / per) / (sum(alone) / per) - 1.0)
            speedups.append(w1b / w2)
            wall1s.append(w1b / (2 * per))
            wall2s.append(w2 / (2 * per))
    alone_med = statistics.median(alone_all)
    overhead = statistics.median(overheads)
    speedup = statistics.median(speedups)
    per_run1 = statistics.median(wall1s)
    per_run2 = statistics.median(wall2s)
    eff2 = speedup / 2.0
    cpu_alone = statistics.median(alone_cpu)
    cpu_in1 = statistics.median(c for _, c in in1)
    cpu_overhead = cpu_in1 / cpu_alone - 1.0
    share = {name: statistics.median(c / w for w, c in runs) for name, runs in
             (("alone", list(zip(alone_all, alone_cpu, strict=True))), ("1 worker", in1), ("2 workers", in2))}
    rows = (
        BenchRow(f"in-process closed loop, 4.1 IFTC, {duration_s:g} s at 1 kHz: runs per second",
                 1.0 / alone_med, "runs/s"),
        BenchRow("sweep, 1 worker: per-run overhead vs the same runs alone (median of rounds)",
                 100.0 * overhead, "%", goal=f"< {100 * GOAL_OVERHEAD:g} %", met=overhead < GOAL_OVERHEAD),
        BenchRow("CPU time per run: in a worker (its whole process) vs alone", cpu_in1, "s CPU",
                 baseline=cpu_alone, baseline_name="alone (this process)",
                 goal=f"overhead < {100 * GOAL_OVERHEAD:g} %", met=cpu_overhead < GOAL_OVERHEAD),
        BenchRow("sweep, 1 worker: CPU overhead per run vs alone", 100.0 * cpu_overhead, "%",
                 goal=f"< {100 * GOAL_OVERHEAD:g} %", met=cpu_overhead < GOAL_OVERHEAD),
        BenchRow("sweep, 1 worker: wall per run", per_run1, "s", baseline=alone_med,
                 baseline_name="one run alone (median)"),
        BenchRow("sweep, 2 workers: wall per run (throughput^-1)", per_run2, "s", baseline=per_run1,
                 baseline_name="1 worker"),
        BenchRow("sweep: speed-up of 2 workers over 1 (median of rounds)", speedup, "x",
                 goal=f">= {GOAL_SPEEDUP}x", met=speedup >= GOAL_SPEEDUP),
        BenchRow("two LocalClusters (1 and 2 workers) start-up + worker warm-up", startup, "s"),
    )
    notes = (
        f"{rounds} rounds; each: {per} runs alone, {per} on 1 worker, {2 * per} on 2 workers, "
        f"{2 * per} on 1 worker; {duration_s:g} s of simulated time per run (scenario plane_4_1, "
        "IFTC, a new noise seed each run so no result is reused); alone = hil.apps._simulate.run_one + "
        "metrics_of in this process; the clusters are up and warm before the timing.",
        "per-round overheads: " + ", ".join(f"{100 * o:+.0f} %" for o in overheads)
        + "; per-round speed-ups: " + ", ".join(f"{s:.2f}x" for s in speedups) + ".",
        f"median wall of one run inside a worker: {statistics.median(w for w, _ in in1):.3f} s on the "
        f"1-worker cluster, {statistics.median(w for w, _ in in2):.3f} s on the 2-worker one "
        f"(alone: {alone_med:.3f} s).",
        "share of a core a run got (CPU s / wall s, median): " + ", ".join(
            f"{k} {100 * v:.0f} %" for k, v in share.items())
        + ": what the other jobs left; with 2 workers the two runs together got "
        f"{200 * share['2 workers']:.0f} % of a core, which bounds the speed-up.",
        "measured on a 2-vCPU VM shared with other jobs (see the load average at the time): wall "
        "times drift by several x within minutes, so these ratios are noisy; on idle cores the "
        "sweep adds only a submission and a few KB of result per run.",
        f"projection: a run costs {cpu_in1:.3f} s of CPU in a worker; runs are independent and "
        "return a few KB, so a node of 16 dedicated cores (one worker each) gives about "
        f"{16 / cpu_in1:.2f} runs/s ({3600 * 16 / cpu_in1:.0f} runs/h) and 4 such nodes about "
        f"{4 * 16 / cpu_in1:.2f} runs/s, until the scheduler's few ms per task matter (hundreds "
        "of runs/s). From this run's wall times instead (1-worker wall per run "
        f"{per_run1:.3f} s, 2-worker efficiency {eff2:.0%}, i.e. as loaded as this machine): "
        f"{16 * eff2 / per_run1:.2f} runs/s per 16-core node.",
    )
    return BenchReport(title="sweep (Dask): throughput with 1 and 2 workers, per-run overhead",
                       rows=rows, notes=notes)


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv).to_markdown())
