"""Benchmark: wake-up jitter and overruns of the fixed-period loop, side by side.

Each configuration runs in its own child process (fresh scheduling state, its own memory
numbers), while this parent samples the child's VmRSS / VmHWM from /proc at 2 Hz, so the
sampling costs the loop nothing. Configurations at 1 kHz:
  (a) relative loop, `time.sleep(period)` after each cycle: the naive baseline (drifts);
  (b1) absolute deadlines, `time.sleep(deadline - now)`, no spin;
  (b2) absolute deadlines, ctypes `clock_nanosleep(TIMER_ABSTIME)`, no spin;
  (c) absolute `clock_nanosleep` to 200 us before the deadline, then spin;
  (d) (c) + SCHED_FIFO 80 + pinned to one CPU + mlockall + timer slack 1 ns;
and (e) = (d) at 5 kHz (spin margin 50 us). (a)-(c) keep the kernel's default 50 us timer
slack. Every cycle does the same small work (a 6x6 solve and a few vector operations,
about 20-60 us here, like a controller update), warmed up before the first deadline. Jitter is woke - deadline; for (a) it is woke -
(previous wake + period), and the drift it accumulates is reported as missed slots.
Full mode: 60 s for (d), 10 s for the others, 5 s for (e); quick mode: 3 s each.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hil.benchreport import BenchReport, BenchRow, LatencyStats  # noqa: E402
from hil.control.pacing import FixedPeriodLoop, RtConfig  # noqa: E402
from hil.control.process_rt import apply_process_rt, get_timer_slack_ns  # noqa: E402
from hil.procstats import RssSampler, read_status  # noqa: E402

KERNEL_DEFAULT_SLACK_NS = 50_000


@dataclass(frozen=True)
class Case:
    key: str
    label: str
    rate_hz: float
    full_s: float
    quick_s: float
    mode: str  # "relative" or "loop"
    cfg: dict  # RtConfig fields for mode "loop" (period from rate_hz)


def _rt_cpu() -> int:
    # The highest allowed CPU: CPU0 usually takes more of the VM's interrupts.
    return max(os.sched_getaffinity(0))


def cases() -> list[Case]:
    cpu = _rt_cpu()
    slack = {"timer_slack_ns": KERNEL_DEFAULT_SLACK_NS}
    return [
        Case("a", "(a) relative time.sleep(period)", 1000, 10, 3, "relative", slack),
        Case("b1", "(b1) absolute, time.sleep, no spin", 1000, 10, 3, "loop",
             {**slack, "spin_margin_ns": 0, "sleep_method": "time_sleep"}),
        Case("b2", "(b2) absolute, clock_nanosleep, no spin", 1000, 10, 3, "loop",
             {**slack, "spin_margin_ns": 0}),
        Case("c", "(c) sleep + spin 200 us", 1000, 10, 3, "loop", {**slack, "spin_margin_ns": 200_000}),
        Case("d", f"(d) sleep + spin + SCHED_FIFO 80 + CPU {cpu} + mlockall + slack 1 ns", 1000, 60, 3,
             "loop", {"spin_margin_ns": 200_000, "sched_fifo_priority": 80, "cpu_affinity": [cpu],
                      "mlockall": True, "timer_slack_ns": 1}),
        Case("e", "(e) = (d) at 5 kHz, spin 50 us", 5000, 5, 3, "loop",
             {"spin_margin_ns": 50_000, "sched_fifo_priority": 80, "cpu_affinity": [cpu],
              "mlockall": True, "timer_slack_ns": 1}),
    ]


# ----------------------------------------------------------------------------- child side


def _make_work() -> Callable[[], None]:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6)) + 6 * np.eye(6)
    b = rng.normal(size=6)
    x = np.zeros(6)

    def work() -> None:
        y = np.linalg.solve(a, b)
        np.multiply(y, 0.5, out=x)
        np.add(x, b, out=x)
    return work


def _child(spec: dict) -> dict:
    rate_hz = float(spec["rate_hz"])
    duration_s = float(spec["duration_s"])
    cfg_fields = dict(spec["cfg"])
    if "cpu_affinity" in cfg_fields:
        cfg_fields["cpu_affinity"] = tuple(cfg_fields["cpu_affinity"])
    cfg = RtConfig.for_rate_hz(rate_hz, **cfg_fields)
    period = cfg.period_ns
    n = round(duration_s * rate_hz)
    work = _make_work()
    setup = apply_process_rt(cfg)
    # Warm up before the first deadline, as a controller should: the first LAPACK call
    # initialises lazily, and under mlockall that first cycle measured 86 ms.
    for _ in range(10):
        work()
    # Tell the parent the loop starts now: memory growth is fitted from here on, so the
    # import ramp (10 -> 38 MiB, seconds long on a loaded VM) is not taken for a leak.
    print("READY", flush=True)
    out: dict = {"setup": setup.summary(), "rt_throttle": setup.rt_throttle, "setup_ok": setup.ok,
                 "timer_slack_ns": get_timer_slack_ns()}
    if spec["mode"] == "relative":
        woke = np.zeros(n + 1, dtype=np.int64)
        woke.fill(0)
        sleep = time.sleep
        clock = time.monotonic_ns
        dt = period / 1e9
        woke[0] = clock()
        for k in range(1, n + 1):
            sleep(dt)
            woke[k] = clock()
            work()
        _done()
        interval = np.diff(woke)
        jitter = interval - period
        drift_ns = int(woke[-1] - (woke[0] + n * period))
        out.update(
            cycles=n, jitter=_stats(jitter), max_jitter_us=float(jitter.max()) / 1e3,
            overruns=int((interval > 2 * period).sum()), missed=max(0, drift_ns // period),
            late_over_period=int((jitter > period).sum()), late_over_1ms=int((jitter > 1_000_000).sum()),
            drift_ms=drift_ns / 1e6, work_median_us=float("nan"))
    else:
        loop = FixedPeriodLoop(cfg, stats_capacity=n + 16)
        for _ in loop.cycles(n):
            work()
        _done()
        s = loop.summary()
        jit = loop.stats.jitter_ns()
        last = loop.stats.scheduled_ns[s.cycles - 1]
        drift_ns = int(last - (loop.stats.first_scheduled_ns or 0) - (s.cycles - 1 + s.missed) * period)
        out.update(
            cycles=s.cycles, jitter=_stats(jit), max_jitter_us=s.max_jitter_all_us,
            overruns=s.overruns, missed=s.missed, late_over_period=s.late_over_period,
            late_over_1ms=int((jit > 1_000_000).sum()), drift_ms=drift_ns / 1e6,
            work_median_us=s.work.median_us)
    out["child_hwm_kib"] = read_status().hwm_kib
    return out


def _done() -> None:
    """End of the memory window: wait while the parent takes its last sample, because the
    statistics computed next allocate and would show up as "growth" of a short run."""
    print("DONE", flush=True)
    sys.stdin.readline()


def _stats(jitter_ns: np.ndarray) -> dict:
    ls = LatencyStats.from_ns(jitter_ns)
    return {"median_us": ls.median_us, "p99_us": ls.p99_us, "p999_us": ls.p999_us,
            "max_us": ls.max_us, "mean_us": ls.mean_us}


# ---------------------------------------------------------------------------- parent side


def _steal_ms() -> dict[str, int]:
    """Per-CPU steal time from /proc/stat, ms: time the hypervisor ran someone else."""
    out: dict[str, int] = {}
    tick_ms = 1000 // os.sysconf("SC_CLK_TCK")
    for line in Path("/proc/stat").read_text().splitlines():
        parts = line.split()
        if parts and parts[0].startswith("cpu") and parts[0] != "cpu" and len(parts) > 8:
            out[parts[0]] = int(parts[8]) * tick_ms
    return out


def _run_case(case: Case, duration_s: float) -> dict:
    spec = {"mode": case.mode, "rate_hz": case.rate_hz, "duration_s": duration_s, "cfg": case.cfg}
    # One BLAS thread: OpenBLAS worker threads spin and would compete with the loop.
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryFile(mode="w+") as err:
        proc = subprocess.Popen([sys.executable, __file__, "--child", json.dumps(spec)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
                                text=True, env=env, cwd=REPO)
        # A hung child must not hang the benchmark: kill it after a generous bound.
        watchdog = threading.Timer(duration_s * 3 + 60, proc.kill)
        watchdog.start()
        sampler = RssSampler(pid=proc.pid, interval_s=0.5)
        steal0 = _steal_ms()
        try:
            assert proc.stdout is not None
            ready = proc.stdout.readline()  # blocks through the child's imports
            if ready.strip() == "READY":
                sampler.start()
                done = proc.stdout.readline()  # "DONE": the loop has ended, the child waits
                sampler.stop()
                if done.strip() == "DONE":
                    with contextlib.suppress(OSError):  # unless it died meanwhile
                        sampler.sample()
            assert proc.stdin is not None
            with contextlib.suppress(BrokenPipeError):
                proc.stdin.write("go\n")
                proc.stdin.close()
            stdout = proc.stdout.read()
            proc.wait()
        finally:
            watchdog.cancel()
            sampler.stop()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        steal1 = _steal_ms()
        err.seek(0)
        stderr = err.read()
    if proc.returncode != 0:
        raise RuntimeError(f"bench_rt child {case.key} failed ({proc.returncode}): {stderr.strip()}")
    res = json.loads(stdout.strip().splitlines()[-1])
    g = sampler.growth(warmup_s=0.5)  # first-touch pages of the first cycles
    res["steal_ms"] = {cpu: steal1[cpu] - steal0.get(cpu, 0) for cpu in steal1}
    res["peak_rss_kib"] = max(g.peak_rss_kib, res["child_hwm_kib"])
    res["growth_kib_per_min"] = g.growth_kib_per_min
    res["mem"] = g.summary()
    res["duration_s"] = duration_s
    return res


def run(quick: bool) -> BenchReport:
    results: dict[str, dict] = {}
    labels: dict[str, str] = {}
    for case in cases():
        dur = case.quick_s if quick else case.full_s
        results[case.key] = _run_case(case, dur)
        labels[case.key] = case.label
    a, d, e = results["a"], results["d"], results["e"]

    def pct(r: dict) -> float:
        return 100.0 * r["overruns"] / r["cycles"]

    rows = (
        BenchRow("1 kHz p99 wake-up jitter, (d) best config", d["jitter"]["p99_us"], "us",
                 a["jitter"]["p99_us"], "(a) time.sleep(period)", "< 100 us", d["jitter"]["p99_us"] < 100),
        BenchRow("1 kHz overruns, (d)", pct(d), "% of cycles", pct(a), "(a) time.sleep(period)",
                 "< 0.1 %", pct(d) < 0.1),
        BenchRow("1 kHz median wake-up jitter, (d)", d["jitter"]["median_us"], "us",
                 a["jitter"]["median_us"], "(a) time.sleep(period)"),
        BenchRow("1 kHz p99.9 wake-up jitter, (d)", d["jitter"]["p999_us"], "us",
                 a["jitter"]["p999_us"], "(a) time.sleep(period)"),
        BenchRow("1 kHz max wake-up jitter, (d)", d["max_jitter_us"], "us",
                 a["max_jitter_us"], "(a) time.sleep(period)"),
        BenchRow("1 kHz missed slots, (d)", float(d["missed"]), "slots", float(a["missed"]),
                 "(a) drift of time.sleep(period), in periods"),
        BenchRow("5 kHz p99 wake-up jitter, (e)", e["jitter"]["p99_us"], "us"),
        BenchRow("5 kHz overruns, (e)", pct(e), "% of cycles"),
        BenchRow("loop process peak RSS, (d)", d["peak_rss_kib"] / 1024, "MiB"),
        BenchRow("loop process RSS growth, (d)", d["growth_kib_per_min"], "KiB/min", goal="flat",
                 met=abs(d["growth_kib_per_min"]) < 64.0),
    )
    head = ("| config | s | cycles | median us | p99 us | p99.9 us | max us | overruns | overrun % "
            "| missed slots | > 1 ms late | drift ms | work median us | peak RSS MiB | RSS growth KiB/min |")
    lines = [head, "|" + "---|" * 15]
    for key, r in results.items():
        j = r["jitter"]
        lines.append(
            f"| {labels[key]} | {r['duration_s']:g} | {r['cycles']} | {j['median_us']:.1f} | "
            f"{j['p99_us']:.1f} | {j['p999_us']:.1f} | {r['max_jitter_us']:.0f} | {r['overruns']} | "
            f"{pct(r):.3f} | {r['missed']} | {r['late_over_1ms']} | {r['drift_ms']:.1f} | "
            f"{r['work_median_us']:.1f} | {r['peak_rss_kib'] / 1024:.1f} | "
            f"{r['growth_kib_per_min']:+.1f} |")
    notes = (
        f"{'quick' if quick else 'full'} mode; each config in its own child process, one run each: "
        "this VM varies 1.5-4x between runs, compare within the table.",
        "jitter = wake-up time - deadline (for (a): - previous wake-up - period); overrun = a "
        "cycle's work ended after the next deadline (for (a): two wake-ups more than 2 periods "
        "apart); missed slots = deadlines skipped after overruns (for (a): its drift, in periods).",
        f"real-time setup of (d): {d['setup']}; {d['rt_throttle']}.",
        "the multi-millisecond maxima are VM stalls (the hypervisor deschedules the vCPU); "
        "they are counted in the '> 1 ms late' column, not filtered out.",
        f"hypervisor steal time during (d), per vCPU: {d['steal_ms']} ms (from /proc/stat): "
        "time the vCPU was not running at all, consistent with the multi-ms late wake-ups.",
        f"memory of (d), from the first deadline + 0.5 s to the last cycle: {d['mem']}; mlockall locks every mapped page, so (d)/(e) start with "
        "a larger, but flat, RSS.",
    )
    return BenchReport(title="Real-time loop: wake-up jitter and overruns", rows=rows,
                       notes=notes, tables=("\n".join(lines),))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 s per configuration")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(json.loads(args.child))))
        return 0
    print(run(quick=args.quick).to_markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
