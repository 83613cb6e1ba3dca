"""Benchmark: the two-process HIL per transport, lock-step and real time.

For each transport it runs `hil run` (plant + controller processes, recording on, as a
user runs it) and reads the controller's MCAP back:
- round trip SYNC -> all feedback (the controller's send until its last TPDO / F/T frame),
  median, p99, p99.9;
- lock-step speed: simulated seconds per wall second (issue goal >= 3x over Zenoh), for
  each placement: both on CPU 0, unpinned, plant CPU 1 / controller CPU 0 without and with
  PM QoS 0 us (`--cpu-dma-latency-us 0`, what `hil run --cpus auto` picks as root), the
  last with Zenoh's universal transport instead of the default lowlatency one, and with the
  plant timing after_step (FMU step on the round trip) beside the default at_sync;
- real-time mode at 1 kHz: wake-up jitter (median, p99, p99.9), overruns and cycles with
  missing feedback (goal p99 < 100 us, < 0.1 % overruns), SCHED_FIFO as root, without and
  with PM QoS;
- peak RSS and RSS growth of each process.
Baselines in the same run: the in-process closed loop (no bus at all) for speed, the
in-process `virtual` bus (both nodes as threads) for the transport cost, and the machine's
ceiling for lock-step over Zenoh (bench_floor.py, quick: 1 ms over a bare round trip + FMU
step + kinematics).

    python bench/bench_hil.py [--quick]

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
# The repository for hil, this folder for bench_floor, also when `hil bench` loads this by path.
for _p in (str(REPO), str(REPO / "bench")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from hil.benchreport import BenchReport, BenchRow, LatencyStats  # noqa: E402

# "Flat": under 16 pages a minute over the second half of the 60 s real-time run (session 3
# measured 0 there); a process that keeps allocating per cycle grows by MiB a minute.
FLAT_KIB_MIN = 64.0
UNIVERSAL = "zenoh, plant CPU 1 / controller CPU 0, PM QoS 0 us, Zenoh universal transport"
BEST_PLACEMENT = "zenoh, plant CPU 1 / controller CPU 0, PM QoS 0 us"
AFTER_STEP = BEST_PLACEMENT + ", plant timing after_step"


def _run(out: Path, *argv: str, allow_stop: bool = False) -> tuple[dict[str, object], Path]:
    from hil.apps import run as run_app
    from hil.errors import HilError

    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    args = p.parse_args(["plane_4_1", "--out", str(out), *argv])
    outcome = run_app.execute(args)
    if allow_stop and outcome.returncode == 3 and outcome.summary:
        return outcome.summary, outcome.out_dir / "controller.mcap"
    if outcome.returncode != 0:
        raise HilError(f"hil run {' '.join(argv)} failed: {outcome.message}")
    return outcome.summary, outcome.out_dir / "controller.mcap"


def _growth(s: dict[str, object]) -> str:
    """Both processes' 2nd-half RSS slopes, with the change and window behind them (a short
    run's slope extrapolates its warm-up)."""
    parts = []
    for who in ("controller", "plant"):
        parts.append(f"{s.get(f'{who}_rss_growth_kib_min', '')} ({s.get(f'{who}_rss_change_kib', '')} / "
                     f"{s.get(f'{who}_rss_window_s', '')})")
    return " / ".join(parts)


def _cycle_stats(mcap: Path) -> tuple[LatencyStats, LatencyStats]:
    from hil.recording.reader import open_recording

    cycles = list(open_recording(mcap).controller_cycles())
    rtt = np.array([c.feedback_complete_ns - c.actual_wake_ns for c in cycles[1:]
                    if c.feedback_complete_ns is not None])
    jitter = np.array([c.actual_wake_ns - c.scheduled_wake_ns for c in cycles[1:]])
    return LatencyStats.from_ns(rtt), LatencyStats.from_ns(jitter)


def run(quick: bool = False) -> BenchReport:
    from hil.apps._simulate import run_one
    from hil.scenario import load_scenario

    dur_ls = 1.0 if quick else 4.0
    dur_rt = 5.0 if quick else 60.0
    rows: list[BenchRow] = []
    notes: list[str] = []
    table = ["| run | speed [sim s / wall s] | RTT median [us] | RTT p99 [us] | RTT p99.9 [us] | "
             "peak RSS ctrl / plant [MiB] | RSS growth ctrl / plant, 2nd half [KiB/min] (change [KiB] / window [s]) |", "|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory(prefix="bench_hil_") as tmp:
        sc = load_scenario("plane_4_1", [("scenario.duration_s", str(dur_ls))])
        t0 = time.perf_counter()
        run_one(sc, "iftc")
        ref_speed = dur_ls / (time.perf_counter() - t0)
        table.append(f"| in-process closed loop (no bus) | {ref_speed:.2f} | | | | | |")
        speeds: dict[str, float] = {}
        for name, argv in (
            ("virtual (threads, one process)", ("--transport", "virtual")),
            ("zenoh, both processes on CPU 0", ("--transport", "zenoh", "--cpus", "0,0")),
            ("zenoh, unpinned", ("--transport", "zenoh", "--cpus", "none")),
            ("zenoh, plant CPU 1 / controller CPU 0", ("--transport", "zenoh", "--cpus", "1,0")),
            ("zenoh, plant CPU 1 / controller CPU 0, PM QoS 0 us",
             ("--transport", "zenoh", "--cpus", "1,0", "--cpu-dma-latency-us", "0")),
            (UNIVERSAL, ("--transport", "zenoh", "--cpus", "1,0", "--cpu-dma-latency-us", "0",
                         "--zenoh-transport", "universal")),
            # The plant timing before issue #16: the FMU step on the round trip (the default
            # at_sync answers first and steps while the controller computes).
            (AFTER_STEP, ("--transport", "zenoh", "--cpus", "1,0", "--cpu-dma-latency-us", "0",
                          "--set", 'plant.timing="after_step"')),
        ):
            s, mcap = _run(Path(tmp) / f"ls{len(speeds)}", "--set", f"scenario.duration_s={dur_ls}", *argv)
            rtt, _ = _cycle_stats(mcap)
            speed = float(s["speed_x_real_time"])  # type: ignore[arg-type]
            speeds[name] = speed
            table.append(f"| lock-step, {name} | {speed:.2f} | {rtt.median_us:.0f} | {rtt.p99_us:.0f} | "
                         f"{rtt.p999_us:.0f} | {s.get('controller_peak_rss_mib', '')} / "
                         f"{s.get('plant_peak_rss_mib', '')} | {_growth(s)} |")
        # --live (Foxglove WebSocket server in both writer processes, no viewer connected),
        # beside the same placement without it, in the same run.
        from hil.apps._common import check_live_port
        from hil.errors import ConfigError

        live = 18765
        while True:
            try:
                check_live_port(live)
                check_live_port(live + 1)
                break
            except ConfigError:
                live += 2
        s, _ = _run(Path(tmp) / "live", "--set", f"scenario.duration_s={dur_ls}", "--transport", "zenoh",
                    "--cpus", "1,0", "--live", str(live))
        live_speed = float(s["speed_x_real_time"])  # type: ignore[arg-type]
        table.append(f"| lock-step, zenoh, plant CPU 1 / controller CPU 0, --live (no viewer) | "
                     f"{live_speed:.2f} | | | | | |")
        rows.append(BenchRow("lock-step over Zenoh, CPU 1 / 0, with --live (server up, no viewer)", live_speed,
                             "x real time", baseline=speeds["zenoh, plant CPU 1 / controller CPU 0"],
                             baseline_name="same placement without --live"))
        best_name = max((n for n in speeds if n.startswith("zenoh") and n not in (UNIVERSAL, AFTER_STEP)),
                        key=lambda n: speeds[n])
        best = speeds[best_name]
        rows.append(BenchRow(f"lock-step over Zenoh ({best_name[7:]}), sim s per wall s", best, "x real time",
                             baseline=ref_speed, baseline_name="in-process closed loop", goal=">= 3",
                             met=best >= 3.0))
        # The machine's own bound, measured in the same run (bench_floor, quick): how far the
        # stack is from it, and whether the goal is reachable here at all.
        from bench_floor import run as floor_run

        try:
            ceiling = next(r.value for r in floor_run(quick=True).rows if r.name.startswith("ceiling"))
        except Exception as exc:  # the rows measured so far must not be lost with it
            ceiling = float("nan")
            notes.append(f"the ceiling could not be measured: {type(exc).__name__}: {exc}")
        rows.append(BenchRow("ceiling of lock-step over Zenoh on this machine (bench_floor, same run)", ceiling,
                             "x real time", goal=">= 3 (the goal reachable here at all)", met=ceiling >= 3.0))
        rows.append(BenchRow("best lock-step over Zenoh against that ceiling", best, "x real time",
                             baseline=ceiling, baseline_name="ceiling (bare round trip + FMU step + kinematics)",
                             goal=">= 0.6 x ceiling" + (" and >= 3" if ceiling >= 5.0 else ""),
                             met=best >= 0.6 * ceiling and (best >= 3.0 or ceiling < 5.0)))
        rows.append(BenchRow("lock-step over Zenoh, plant timing at_sync (default), CPU 1 / 0, PM QoS",
                             speeds[BEST_PLACEMENT], "x real time", baseline=speeds[AFTER_STEP],
                             baseline_name="plant timing after_step, same placement"))
        notes.append("ceiling = 1 ms / (bare zenoh-python round trip + FMU doStep + bare Pinocchio "
                     "kinematics), medians of bench/bench_floor.py --quick in this run; the ratio of the row "
                     "'best lock-step over Zenoh against that ceiling' is how many times slower than "
                     "that floor the whole stack runs")
        pm = speeds["zenoh, plant CPU 1 / controller CPU 0, PM QoS 0 us"]
        rows.append(BenchRow("lock-step over Zenoh, lowlatency transport (default), CPU 1 / 0, PM QoS",
                             pm, "x real time", baseline=speeds[UNIVERSAL],
                             baseline_name="Zenoh's universal transport, same placement"))
        # Real time: plant and controller on their own CPUs; a late sample is used (and
        # counted), the run stops only after 20 cycles without feedback. Side by side: the
        # kernel's idle states as they are, and PM QoS 0 us (idle CPUs poll, as cyclictest
        # asks); the goals are judged on the second, the documented real-time set-up.
        # The third: the documented set-up with --live (server up, no viewer), side by side.
        for label, extra in (("default CPU idle", ()), ("PM QoS 0 us", ("--cpu-dma-latency-us", "0")),
                             ("PM QoS 0 us, --live", ("--cpu-dma-latency-us", "0", "--live", str(live)))):
            s, mcap = _run(Path(tmp) / f"rt{len(table)}", "--set", f"scenario.duration_s={dur_rt}",
                           "--transport", "zenoh", "--mode", "realtime", "--fifo", "80", "--cpus", "1,0",
                           "--watchdog-cycles", "20", *extra, allow_stop=True)
            try:
                rtt, jit = _cycle_stats(mcap)
            except ValueError:  # the run stopped within its first cycles: nothing to take percentiles of
                notes.append(f"the real-time run ({label}) had no cycles to measure: {s.get('outcome')}: "
                             f"{s.get('reason')}")
                rows.append(BenchRow(f"real time 1 kHz, {label}: overruns", float("nan"), "% of cycles",
                                     goal="< 0.1" if extra else "", met=False if extra else None))
                continue
            cycles = int(s.get("cycles", 0))  # type: ignore[call-overload]
            overruns = int(s.get("overruns", 0))  # type: ignore[call-overload]
            missing = int(s.get("missing_feedback_cycles", 0))  # type: ignore[call-overload]
            goal = label == "PM QoS 0 us"
            rows.append(BenchRow(f"real time 1 kHz over Zenoh, {label}, {dur_rt:g} s: wake-up jitter p99",
                                 jit.p99_us, "us", goal="< 100" if goal else "",
                                 met=(jit.p99_us < 100.0) if goal else None))
            rows.append(BenchRow(f"real time 1 kHz, {label}: overruns", 100.0 * overruns / max(cycles, 1),
                                 "% of cycles", goal="< 0.1" if goal else "",
                                 met=(overruns / max(cycles, 1) < 0.001) if goal else None))
            rows.append(BenchRow(f"real time 1 kHz, {label}: cycles with late feedback (used, counted)",
                                 100.0 * missing / max(cycles, 1), "% of cycles"))
            rows.append(BenchRow(f"real time 1 kHz, {label}: SYNC -> feedback complete, p99", rtt.p99_us, "us",
                                 goal="< 500" if goal else "", met=(rtt.p99_us < 500.0) if goal else None))
            if goal:
                growth = max(float(s.get("controller_rss_growth_kib_min", 0.0)),  # type: ignore[arg-type]
                             float(s.get("plant_rss_growth_kib_min", 0.0)))  # type: ignore[arg-type]
                rows.append(BenchRow(f"real time 1 kHz, {label}: RSS growth over the run's 2nd half, "
                                     "larger of controller / plant", growth, "KiB/min",
                                     goal=f"flat (< {FLAT_KIB_MIN:g})", met=growth < FLAT_KIB_MIN))
            table.append(f"| real time 1 kHz, zenoh, SCHED_FIFO, plant CPU 1 / controller CPU 0, {label}, "
                         f"{dur_rt:g} s | | {rtt.median_us:.0f} | "
                         f"{rtt.p99_us:.0f} | {rtt.p999_us:.0f} | {s.get('controller_peak_rss_mib', '')} / "
                         f"{s.get('plant_peak_rss_mib', '')} | {_growth(s)} |")
            if s.get("outcome") != "completed":
                notes.append(f"the real-time run ({label}) ended early: {s.get('outcome')}: {s.get('reason')}")
            notes.append(f"real-time jitter ({label}): median {jit.median_us:.1f} us, p99 {jit.p99_us:.1f} us, "
                         f"p99.9 {jit.p999_us:.1f} us, max {jit.max_us:.0f} us over {cycles} cycles; "
                         f"{overruns} overruns, {missing} cycles whose feedback came after its due time")
    notes.append("lock-step runs record both processes to MCAP (as users run them); socketcan/vcan "
                 "numbers come from bench/bench_vm.py inside the VM")
    return BenchReport("Two-process HIL: lock-step speed, round trip, real-time jitter", tuple(rows),
                       tuple(notes), ("\n".join(table),))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    print(run(ap.parse_args().quick).to_markdown())
