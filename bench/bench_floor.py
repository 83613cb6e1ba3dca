"""Benchmark: what this machine permits a lock-step cycle over Zenoh, whatever our Python does.

A lock-step cycle is serial by causality: the controller's command for cycle k needs the
plant's feedback of cycle k-1, and the plant's step needs the command. So no cycle can be
shorter than its three irreducible parts, each measured here bare, in one run:
- one Zenoh round trip between two processes, zenoh-python only (no python-can, no codec,
  no CAN frames: `put` of a bytes payload, `recv` on the subscriber's FIFO channel), with
  the project's loopback config (lowlatency transport, multicast and gossip off,
  tcp/127.0.0.1), payloads the size of a lock-step cycle's two samples on the CAN FD layout;
- one 1 ms `doStep` of the arm FMU (the plant's C++ physics, `ArmFmu`'s ctypes path);
- the bare Pinocchio part of a controller cycle (as in bench_controller's baseline).
floor = their medians summed; ceiling = 1 ms / floor, the fastest lock-step run over Zenoh
this machine could give today with zero cost everywhere else. Issue 4's goal (>= 3x real
time) is reachable on this machine only if the ceiling is above it.

For real time at 1 kHz the bound is on overruns: a cycle whose bare round trip alone exceeds
1 ms minus the fastest FMU step and kinematics seen overruns whatever else happens, so the
share of such round trips is a lower bound of the overrun share (goal < 0.1 %).

Three placements, alternated over rounds: the demo's (peer processes on CPUs 1 and 0 with PM
QoS 0 us when permitted), both on CPU 0, unpinned. The floor takes the best median.

    python bench/bench_floor.py [--quick]
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from multiprocessing.queues import Queue
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
# The repository for hil, this folder for bench_controller (and for spawned children, which
# get the parent's sys.path), also when `hil bench` loads this file by path.
for _p in (str(REPO), str(REPO / "bench")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from hil.benchreport import BenchReport, BenchRow, LatencyStats  # noqa: E402

PERIOD_US = 1000.0
GOAL_X = 3.0
GOAL_OVERRUN = 0.001
# One lock-step cycle on canfd_1bus: the command sample (one FD frame, which is the SYNC) and
# the feedback sample (six TPDOs + the F/T frames); sizes from hil.transport.zenoh_bus's batch
# format, rounded. Loopback cost barely depends on them.
CMD_BYTES = 80
FEEDBACK_BYTES = 320
KEY_PING = "hil/bench/floor/ping"
KEY_PONG = "hil/bench/floor/pong"
RECV_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class Placement:
    name: str
    controller_cpu: int | None  # the pinging process, as the controller
    plant_cpu: int | None  # the echoing process, as the plant
    pm_qos: bool  # hold /dev/cpu_dma_latency at 0 us during the case, when permitted


PLACEMENTS = (
    Placement("plant CPU 1 / controller CPU 0, PM QoS 0 us", 0, 1, True),
    Placement("both on CPU 0", 0, 0, False),
    Placement("unpinned", None, None, False),
)


@dataclass(frozen=True)
class Floor:
    """The bound itself, separate from measuring it (tested on its own)."""

    rtt_median_us: float
    fmu_median_us: float
    kin_median_us: float

    @property
    def floor_us(self) -> float:
        return self.rtt_median_us + self.fmu_median_us + self.kin_median_us

    @property
    def ceiling_x(self) -> float:
        """Simulated seconds per wall second at best: one control period per floor."""
        return PERIOD_US / self.floor_us


def overrun_lower_bound(rtt_us: np.ndarray, fmu_min_us: float, kin_min_us: float) -> float:
    """Share of round trips that alone leave less than the fastest step and kinematics seen:
    each such cycle overruns a 1 ms period whatever the rest costs."""
    budget = PERIOD_US - fmu_min_us - kin_min_us
    return float(np.mean(np.asarray(rtt_us) > budget)) if len(rtt_us) else float("nan")


# -- child processes (module level: spawn pickles them by name) ---------------------------
def _session(listen: list[str], connect: list[str]) -> Any:
    import zenoh

    from hil.transport.zenoh_config import zenoh_config

    return zenoh.open(zenoh_config(listen=listen, connect=connect))


def _pin(cpu: int | None) -> None:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


def _ping(port: int, cpu: int | None, n: int, warmup: int, status: Queue, out: Queue) -> None:
    _pin(cpu)
    from hil.transport.zenoh_config import tcp_endpoint

    s = _session([tcp_endpoint(port)], [])
    pub = s.declare_publisher(KEY_PING)
    sub = s.declare_subscriber(KEY_PONG)
    status.put("listening")
    pad = bytes(CMD_BYTES - 8)
    # The echo's subscriber may match after its session connects: probe until one comes back.
    # Probes carry sequence numbers below 0 (as u64: the top of the range), the timed pings
    # 0, 1, 2, ...; every reply echoes the number, so a late probe's reply is recognised and
    # skipped instead of pairing each ping with the previous reply.
    t_end = time.monotonic() + RECV_TIMEOUT_S
    probe = 2**64 - 1
    while sub.try_recv() is None:
        if time.monotonic() > t_end:
            raise RuntimeError("zenoh floor ping: no echo within 10 s")
        pub.put(probe.to_bytes(8, "little") + pad)
        probe -= 1
        time.sleep(0.01)
    samples = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n + warmup):
        tag = i.to_bytes(8, "little")
        t0 = clock()
        pub.put(tag + pad)
        while sub.recv().payload.to_bytes()[:8] != tag:
            pass  # a probe's late reply
        t1 = clock()
        if i >= warmup:
            samples[i - warmup] = t1 - t0
    pub.put(b"")  # stop
    out.put(samples.tolist())
    time.sleep(0.1)  # let the stop leave before the session closes
    s.close()


def _echo(port: int, cpu: int | None) -> None:
    _pin(cpu)
    from hil.transport.zenoh_config import tcp_endpoint

    s = _session([], [tcp_endpoint(port)])
    pub = s.declare_publisher(KEY_PONG)
    sub = s.declare_subscriber(KEY_PING)
    pad = bytes(FEEDBACK_BYTES - 8)
    while True:
        payload = sub.recv().payload.to_bytes()
        if not payload:
            break
        pub.put(payload[:8] + pad)
    s.close()


def _ctx() -> Any:
    return mp.get_context("spawn")


def zenoh_rtt(p: Placement, n: int, warmup: int) -> tuple[np.ndarray, str]:
    """Raw Zenoh round trips [us] for one placement, and what PM QoS did."""
    from hil.control.process_rt import hold_cpu_dma_latency, release_cpu_dma_latency
    from hil.transport.zenoh_config import free_tcp_port

    qos = "not requested"
    if p.pm_qos:
        step = hold_cpu_dma_latency(0)
        qos = f"{step.status}: {step.message}"
    ctx = _ctx()
    procs: list[Any] = []
    try:
        port = free_tcp_port()
        status, out = ctx.Queue(), ctx.Queue()
        # daemon: a child left behind by an error is killed at exit, never waited for.
        ping = ctx.Process(target=_ping, args=(port, p.controller_cpu, n, warmup, status, out),
                           name="floor-ping", daemon=True)
        ping.start()
        procs.append(ping)
        _get(status, ping, 60.0)
        echo = ctx.Process(target=_echo, args=(port, p.plant_cpu), name="floor-echo", daemon=True)
        echo.start()
        procs.append(echo)
        samples = _get(out, ping, 120.0)
        for proc in procs:
            proc.join(30)
        stuck = [proc.name for proc in procs if proc.is_alive()]
        if stuck:
            raise RuntimeError(f"floor benchmark: {', '.join(stuck)} did not exit")
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.kill()
                proc.join(5)
        if p.pm_qos:
            release_cpu_dma_latency()
    return np.asarray(samples, dtype=np.float64) / 1e3, qos


def _get(q: Queue, ping: Any, timeout_s: float) -> Any:
    """The next item of `q`; fails at once, with its exit code, if the ping process died."""
    import queue as queue_mod

    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return q.get(timeout=0.5)
        except queue_mod.Empty:
            if ping.exitcode is not None:
                raise RuntimeError(f"floor benchmark: {ping.name} exited {ping.exitcode} "
                                   "(its error is above)") from None
            if time.monotonic() > t_end:
                raise RuntimeError(f"floor benchmark: no answer from {ping.name} within "
                                   f"{timeout_s:g} s") from None


def fmu_step_us(n: int) -> np.ndarray:
    from bench_fmu import LIGHT_CONTACT_ENV, LIGHT_CONTACT_PARAMS, LIGHT_CONTACT_TAU_NM

    from hil.plant.fmu import ArmFmu
    from plant_fmu.build import ensure_built

    tau = np.array(LIGHT_CONTACT_TAU_NM)
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    with ArmFmu(ensure_built(), parameters=LIGHT_CONTACT_PARAMS) as fmu:
        fmu.set_environment(*LIGHT_CONTACT_ENV)
        for _ in range(50):
            fmu.step(tau, 1e-3)
        for i in range(n):
            t0 = clock()
            fmu.step(tau, 1e-3)
            out[i] = clock() - t0
    return out / 1e3


def kinematics_us(n: int) -> np.ndarray:
    from bench_controller import _time_baseline_ns

    return _time_baseline_ns(n) / 1e3


def run(quick: bool = False) -> BenchReport:
    rounds = 1 if quick else 3
    n_rt, warm = (1500, 100) if quick else (10_000, 300)
    n_step = 1000 if quick else 5000
    t_start = time.perf_counter()
    rtts: dict[str, list[np.ndarray]]
    qos_note = ""
    fmu_parts: list[np.ndarray] = []
    kin_parts: list[np.ndarray] = []
    # Placements that need a CPU 1 only where there is one.
    placements = [p for p in PLACEMENTS
                  if (os.cpu_count() or 1) > max(c for c in (p.controller_cpu, p.plant_cpu, 0) if c is not None)]
    rtts = {p.name: [] for p in placements}
    for _ in range(rounds):  # alternated, so a slow minute hits every part alike
        for p in placements:
            a, qos = zenoh_rtt(p, n_rt, warm)
            rtts[p.name].append(a)
            if p.pm_qos:
                qos_note = qos
        fmu_parts.append(fmu_step_us(n_step))
        kin_parts.append(kinematics_us(n_step))
    fmu = np.concatenate(fmu_parts)
    kin = np.concatenate(kin_parts)
    fmu_st = LatencyStats.from_ns(fmu * 1e3)
    kin_st = LatencyStats.from_ns(kin * 1e3)
    per = {name: np.concatenate(parts) for name, parts in rtts.items()}
    st = {name: LatencyStats.from_ns(a * 1e3) for name, a in per.items()}
    best = min(st, key=lambda nm: st[nm].median_us)
    floor = Floor(st[best].median_us, fmu_st.median_us, kin_st.median_us)
    # The bound must hold for any placement a user may pick: the smallest over them.
    bounds = {name: overrun_lower_bound(a, float(fmu.min()), float(kin.min())) for name, a in per.items()}
    bound_at = min(bounds, key=lambda nm: bounds[nm])
    bound = bounds[bound_at]

    rows = (
        BenchRow(f"bare Zenoh round trip ({best}), {CMD_BYTES} B / {FEEDBACK_BYTES} B, median",
                 floor.rtt_median_us, "us"),
        BenchRow("FMU doStep 1 ms (ArmFmu's ctypes call), median", floor.fmu_median_us, "us"),
        BenchRow("bare Pinocchio kinematics + solve, median", floor.kin_median_us, "us"),
        BenchRow("floor of a lock-step cycle over Zenoh (sum of the three)", floor.floor_us, "us",
                 goal=f"<= {PERIOD_US / GOAL_X:.0f} for {GOAL_X:g}x", met=floor.ceiling_x >= GOAL_X),
        BenchRow("ceiling of lock-step speed over Zenoh on this machine now", floor.ceiling_x, "x real time",
                 goal=f">= {GOAL_X:g} (issue 4's goal reachable at all)", met=floor.ceiling_x >= GOAL_X),
        BenchRow(f"1 kHz real time: cycles that overrun on the bare round trip alone (lower bound, "
                 f"smallest over placements: {bound_at})",
                 100.0 * bound, "% of cycles", goal=f"< {100 * GOAL_OVERRUN:g} (reachable at all)",
                 met=bound < GOAL_OVERRUN),
    )
    lines = ["| part | placement | n | median us | p99 us | p99.9 us | max us |", "|---|---|---|---|---|---|---|"]
    for name, s in st.items():
        lines.append(f"| bare Zenoh round trip | {name} | {s.n} | {s.median_us:.1f} | {s.p99_us:.1f} | "
                     f"{s.p999_us:.1f} | {s.max_us:.0f} |")
    for part, s in (("FMU doStep 1 ms", fmu_st), ("Pinocchio kinematics + solve", kin_st)):
        lines.append(f"| {part} | one process | {s.n} | {s.median_us:.1f} | {s.p99_us:.1f} | "
                     f"{s.p999_us:.1f} | {s.max_us:.0f} |")
    per_round = ", ".join(f"{float(np.median(a)):.0f}" for a in rtts[best])
    notes = (
        f"{rounds} round(s), placements alternated; per round {n_rt} round trips after {warm} "
        f"warm-up, {n_step} FMU steps and kinematics calls; best placement's medians by round: "
        f"{per_round} us",
        "zenoh-python only (publisher put, subscriber FIFO recv), two spawned processes, the "
        "project's config: tcp/127.0.0.1, peer mode, multicast and gossip off, lowlatency transport",
        f"PM QoS for the first placement: {qos_note}",
        "docs/design.md, Performance measured the same bare round trip at 45 us median on one CPU; the ceiling "
        "moves with the machine, which is why it is measured in the same run as anything it bounds",
        f"overrun bound: round trips longer than 1 ms - fastest FMU step ({fmu.min():.0f} us) - "
        f"fastest kinematics ({kin.min():.0f} us), per placement: "
        + ", ".join(f"{nm} {100 * b:.3f} %" for nm, b in bounds.items()),
        f"benchmark wall time {time.perf_counter() - t_start:.1f} s" + (" (quick mode)" if quick else ""),
    )
    return BenchReport("Floor: what this machine permits a lock-step cycle over Zenoh", rows, notes,
                       ("\n".join(lines),))


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv[1:]).to_markdown())
