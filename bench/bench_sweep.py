"""Benchmark: `hil sweep` throughput on Dask with 1 and 2 workers, against the same runs alone.

In one process and one run of this script:
- *alone*: N runs of scenario 4.1 with IFTC at 1 kHz (8 s of simulated time each; 1 s with
  --quick), one after the other through `hil.apps.sim.run_one` + `metrics_of`, exactly
  what `hil sim` does: the median wall time per run, and its inverse, runs per second;
- *1 worker* and *2 workers*: the same N runs (different noise seeds) through the sweep
  engine on an embedded LocalCluster, timed from submission to the last result, after the
  cluster is up and each worker has imported the project (start-up is reported apart);
- the per-run overhead of the sweep = (1-worker wall / N) / alone median - 1 (goal < 5 %),
  and the speed-up of 2 workers over 1 (goal >= 1.8x on 2 cores).
From the measured per-run cost it states what 16 cores, or nodes of 16, would give,
assuming the parallel efficiency measured here with 2 workers holds (runs are independent
and ship a few KB back, so the scheduler is far from being the limit at these rates).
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


def _dask_wall(tasks: list[Any], n_workers: int) -> tuple[float, float, list[float]]:
    """(start-up s, sweep wall s, per-run wall s inside the workers)."""
    from distributed import Client

    from hil.sweep.engine import _run_dask, local_cluster
    from hil.sweep.runner import warm_worker

    t0 = time.perf_counter()
    with local_cluster(n_workers) as cluster, Client(cluster) as client:
        client.wait_for_workers(n_workers)
        client.run(warm_worker)
        startup = time.perf_counter() - t0
        walls: list[float] = []

        def collect(r: dict[str, Any]) -> None:
            if r["status"] != "ok":
                raise RuntimeError(f"benchmark run failed: {r['error']}")
            walls.append(float(r["wall_s"]))

        t1 = time.perf_counter()
        _run_dask(client, tasks, collect)
        wall = time.perf_counter() - t1
    return startup, wall, walls


def run(quick: bool = False) -> BenchReport:
    from hil.apps.sim import metrics_of, run_one
    from hil.model import load_arm
    from plant_fmu.build import ensure_built

    ensure_built()
    duration_s = 1.0 if quick else 8.0
    n = 4 if quick else 8
    arm = load_arm()
    alone_tasks = _tasks(duration_s, n, first_seed=1)
    run_one(alone_tasks[0].scenario, "iftc", arm=arm)  # warm: imports, FMU unpack
    alone = []
    for t in alone_tasks:
        t0 = time.perf_counter()
        metrics_of(t.scenario, "iftc", run_one(t.scenario, "iftc", arm=arm))
        alone.append(time.perf_counter() - t0)
    alone_med = statistics.median(alone)
    start1, wall1, in1 = _dask_wall(_tasks(duration_s, n, first_seed=101), 1)
    start2, wall2, in2 = _dask_wall(_tasks(duration_s, n, first_seed=201), 2)
    per_run1 = wall1 / n
    overhead = per_run1 / alone_med - 1.0
    speedup = wall1 / wall2
    rps_alone = 1.0 / alone_med
    rps2 = n / wall2
    eff2 = speedup / 2.0
    rows = (
        BenchRow(f"in-process closed loop, 4.1 IFTC, {duration_s:g} s at 1 kHz: runs per second",
                 rps_alone, "runs/s"),
        BenchRow("sweep, 1 worker: wall per run (submission to last result / N)", per_run1, "s",
                 baseline=alone_med, baseline_name="the same run alone (median)",
                 goal=f"overhead < {GOAL_OVERHEAD:.0%}", met=overhead < GOAL_OVERHEAD),
        BenchRow("sweep, 1 worker: per-run overhead vs alone", 100.0 * overhead, "%",
                 goal=f"< {100 * GOAL_OVERHEAD:g} %", met=overhead < GOAL_OVERHEAD),
        BenchRow("sweep, 1 worker: throughput", n / wall1, "runs/s"),
        BenchRow("sweep, 2 workers: throughput", rps2, "runs/s", baseline=n / wall1,
                 baseline_name="1 worker"),
        BenchRow("sweep: speed-up of 2 workers over 1", speedup, "x", goal=f">= {GOAL_SPEEDUP}x",
                 met=speedup >= GOAL_SPEEDUP),
        BenchRow("LocalCluster start-up + worker warm-up, 1 / 2 workers", start1, "s", baseline=start2,
                 baseline_name="2 workers"),
    )
    in_med1 = statistics.median(in1) if in1 else float("nan")
    in_med2 = statistics.median(in2) if in2 else float("nan")
    notes = (
        f"{n} runs per configuration, {duration_s:g} s of simulated time each (scenario plane_4_1, "
        "IFTC, noise seeds differ so no result is reused); alone = hil.apps.sim.run_one + metrics_of.",
        f"median wall of one run measured inside the worker: {in_med1:.3f} s with 1 worker, "
        f"{in_med2:.3f} s with 2 (alone: {alone_med:.3f} s): with 2 workers each run is slower by "
        f"{100 * (in_med2 / alone_med - 1):.0f} % when the two cores are shared with other jobs.",
        "measured on a 2-vCPU VM shared with other jobs: wall-time numbers are noisy and the 2-worker "
        "speed-up depends on how much of the second core the other jobs leave.",
        f"projection from this run's per-run cost ({per_run1:.3f} s) and 2-worker efficiency "
        f"({eff2:.0%}): a 16-core node ~ {16 * eff2 / per_run1:.1f} runs/s "
        f"({3600 * 16 * eff2 / per_run1:.0f} runs/h); 4 such nodes ~ {4 * 16 * eff2 / per_run1:.1f} runs/s. "
        "At 100 % efficiency (idle dedicated cores): "
        f"{16 / alone_med:.1f} runs/s per 16-core node.",
    )
    return BenchReport(title="sweep (Dask): throughput with 1 and 2 workers, per-run overhead",
                       rows=rows, notes=notes)


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv).to_markdown())
