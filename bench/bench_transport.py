"""Transport benchmark: CAN frame round trip and one-way throughput, virtual vs Zenoh.

Round trip: A sends an 8-byte frame, B echoes it, A receives it; median / p99 / p99.9 of
the wall time per round trip, with both ends pinned to one CPU (`os.sched_setaffinity`,
set before any thread or Zenoh runtime exists, so every thread inherits it) beside both
ends unpinned, in the same run. `virtual` runs its two ends as threads of one process
(python-can's virtual bus is in-process only); Zenoh runs them as two processes (spawn) on
loopback TCP, the realistic plant/controller case. One-way throughput: one sender pushes a
bounded burst as fast as it can, the receiver counts until the last frame (frames/s from
the sender's first send to the receiver's last receive, CLOCK_MONOTONIC is system-wide).
Every case runs in fresh processes so a pinned run cannot leak affinity into another.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.queues import Queue
from pathlib import Path
from typing import Any

from hil.benchreport import BenchReport, BenchRow, LatencyStats

STOP_ID = 0x7FF  # ends the echo loop
RECV_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Counts:
    rt: int
    warmup: int
    burst: int


QUICK = Counts(rt=1500, warmup=100, burst=20_000)
FULL = Counts(rt=20_000, warmup=500, burst=200_000)


def _pin(cpu: int | None) -> None:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


def _frame(i: int) -> Any:
    import can

    return can.Message(arbitration_id=0x181, is_extended_id=False, data=i.to_bytes(8, "little"))


# -- child process bodies (module level: spawn pickles them by name) -----------------------
def _virtual_rt(cpu: int | None, n: int, warmup: int, out: Queue) -> None:
    _pin(cpu)
    import can

    a = can.Bus(interface="virtual", channel="bench-rt", ignore_config=True)
    b = can.Bus(interface="virtual", channel="bench-rt", ignore_config=True)

    def echo() -> None:
        while True:
            m = b.recv(RECV_TIMEOUT_S)
            if m is None or m.arbitration_id == STOP_ID:
                return
            b.send(m)

    t = threading.Thread(target=echo)
    t.start()
    samples = _ping_loop(a, n, warmup)
    a.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
    t.join(RECV_TIMEOUT_S)
    a.shutdown()
    b.shutdown()
    out.put(samples)


def _ping_loop(bus: Any, n: int, warmup: int) -> list[int]:
    samples: list[int] = []
    for i in range(n + warmup):
        t0 = time.perf_counter_ns()
        bus.send(_frame(i))
        m = bus.recv(RECV_TIMEOUT_S)
        t1 = time.perf_counter_ns()
        if m is None:
            raise RuntimeError(f"round trip {i}: no echo within {RECV_TIMEOUT_S} s")
        if i >= warmup:
            samples.append(t1 - t0)
    return samples


def _zenoh_ping(port: int, cpu: int | None, n: int, warmup: int, status: Queue, out: Queue) -> None:
    _pin(cpu)
    import can

    from hil.transport.zenoh_bus import ZenohBus
    from hil.transport.zenoh_config import tcp_endpoint

    bus = ZenohBus("bench", listen=[tcp_endpoint(port)])
    status.put("listening")
    if not bus.wait_for_peer(10.0):
        raise RuntimeError("zenoh ping: no echo peer within 10 s")
    samples = _ping_loop(bus, n, warmup)
    bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
    out.put(samples)
    time.sleep(0.1)  # let the stop frame leave before the session closes
    bus.shutdown()


def _zenoh_echo(port: int, cpu: int | None) -> None:
    _pin(cpu)
    from hil.transport.zenoh_bus import ZenohBus
    from hil.transport.zenoh_config import tcp_endpoint

    bus = ZenohBus("bench", connect=[tcp_endpoint(port)])
    bus.wait_for_peer(10.0)
    while True:
        m = bus.recv(RECV_TIMEOUT_S)
        if m is None or m.arbitration_id == STOP_ID:
            break
        bus.send(m)
    bus.shutdown()


def _zenoh_sink(port: int, n: int, status: Queue, out: Queue) -> None:
    from hil.transport.zenoh_bus import ZenohBus
    from hil.transport.zenoh_config import tcp_endpoint

    bus = ZenohBus("bench-tp", listen=[tcp_endpoint(port)])
    status.put("listening")
    bus.wait_for_peer(10.0)
    got = 0
    t_last = 0
    while got < n:
        m = bus.recv(RECV_TIMEOUT_S)
        if m is None:
            break
        got += 1
        t_last = time.monotonic_ns()
    lost = bus.stats().rx_lost
    bus.shutdown()
    out.put((got, t_last, lost))


def _zenoh_source(port: int, n: int, out: Queue) -> None:
    from hil.transport.zenoh_bus import ZenohBus
    from hil.transport.zenoh_config import tcp_endpoint

    bus = ZenohBus("bench-tp", connect=[tcp_endpoint(port)])
    if not bus.wait_for_peer(10.0):
        raise RuntimeError("zenoh source: no sink within 10 s")
    time.sleep(0.05)  # the sink's subscriber route settles after matching
    frames = [_frame(i) for i in range(n)]
    t0 = time.monotonic_ns()
    for f in frames:
        bus.send(f)
    t_sent = time.monotonic_ns()
    out.put((t0, t_sent))
    time.sleep(0.5)
    bus.shutdown()


def _virtual_throughput(n: int, out: Queue) -> None:
    import can

    a = can.Bus(interface="virtual", channel="bench-tp", ignore_config=True)
    b = can.Bus(interface="virtual", channel="bench-tp", ignore_config=True)
    frames = [_frame(i) for i in range(n)]
    result: list[int] = []

    def sink() -> None:
        got = 0
        t_last = 0
        while got < n:
            if b.recv(RECV_TIMEOUT_S) is None:
                break
            got += 1
            t_last = time.monotonic_ns()
        result.extend((got, t_last))

    t = threading.Thread(target=sink)
    t.start()
    t0 = time.monotonic_ns()
    for f in frames:
        a.send(f)
    t.join(60)
    a.shutdown()
    b.shutdown()
    out.put((result[0], result[1] - t0))


# -- orchestration -----------------------------------------------------------------------
def _ctx() -> Any:
    # Spawned children import this module by name ("bench_transport", as `hil bench` and a
    # script run both call it); spawn hands the parent's sys.path to them, so put our folder on it.
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    return mp.get_context("spawn")


def _get(q: Queue, what: str, timeout_s: float = 120.0) -> Any:
    try:
        return q.get(timeout=timeout_s)
    except Exception as exc:
        raise RuntimeError(f"benchmark {what}: no result within {timeout_s} s") from exc


def _join(procs: list[Any], what: str) -> None:
    for p in procs:
        p.join(30)
        if p.is_alive():
            p.kill()
            raise RuntimeError(f"benchmark {what}: process {p.name} did not exit")
        if p.exitcode != 0:
            raise RuntimeError(f"benchmark {what}: process {p.name} exited {p.exitcode}")


def virtual_rt(cpu: int | None, c: Counts) -> LatencyStats:
    ctx = _ctx()
    out = ctx.Queue()
    p = ctx.Process(target=_virtual_rt, args=(cpu, c.rt, c.warmup, out), name="virtual-rt")
    p.start()
    samples = _get(out, "virtual round trip")
    _join([p], "virtual round trip")
    return LatencyStats.from_ns(samples)


def zenoh_rt(cpu: int | None, c: Counts) -> LatencyStats:
    from hil.transport.zenoh_config import free_tcp_port

    ctx = _ctx()
    port = free_tcp_port()
    status, out = ctx.Queue(), ctx.Queue()
    ping = ctx.Process(target=_zenoh_ping, args=(port, cpu, c.rt, c.warmup, status, out), name="zenoh-ping")
    ping.start()
    _get(status, "zenoh ping start", 60)  # listen first: a connect before it retries after 1 s
    echo = ctx.Process(target=_zenoh_echo, args=(port, cpu), name="zenoh-echo")
    echo.start()
    samples = _get(out, "zenoh round trip")
    _join([ping, echo], "zenoh round trip")
    return LatencyStats.from_ns(samples)


def zenoh_throughput(c: Counts) -> tuple[float, int, int]:
    from hil.transport.zenoh_config import free_tcp_port

    ctx = _ctx()
    port = free_tcp_port()
    status, out_sink, out_src = ctx.Queue(), ctx.Queue(), ctx.Queue()
    sink = ctx.Process(target=_zenoh_sink, args=(port, c.burst, status, out_sink), name="zenoh-sink")
    sink.start()
    _get(status, "zenoh sink start", 60)
    src = ctx.Process(target=_zenoh_source, args=(port, c.burst, out_src), name="zenoh-source")
    src.start()
    t0, _t_sent = _get(out_src, "zenoh source")
    got, t_last, lost = _get(out_sink, "zenoh sink")
    _join([sink, src], "zenoh throughput")
    return got / ((t_last - t0) / 1e9), got, lost


def virtual_throughput(c: Counts) -> tuple[float, int]:
    ctx = _ctx()
    out = ctx.Queue()
    p = ctx.Process(target=_virtual_throughput, args=(c.burst, out), name="virtual-tp")
    p.start()
    got, dt_ns = _get(out, "virtual throughput")
    _join([p], "virtual throughput")
    return got / (dt_ns / 1e9), got


def run(quick: bool) -> BenchReport:
    c = QUICK if quick else FULL
    cpu = min(os.sched_getaffinity(0))
    t_start = time.perf_counter()
    results: dict[tuple[str, str], LatencyStats] = {}
    for name, fn in (("virtual", virtual_rt), ("zenoh", zenoh_rt)):
        results[(name, "pinned")] = fn(cpu, c)
        results[(name, "unpinned")] = fn(None, c)
    v_fps, v_got = virtual_throughput(c)
    z_fps, z_got, z_lost = zenoh_throughput(c)
    elapsed_s = time.perf_counter() - t_start

    rows: list[BenchRow] = []
    lines = ["| transport | CPUs | n | median us | p99 us | p99.9 us | max us |", "|---|---|---|---|---|---|---|"]
    for name in ("virtual", "zenoh"):
        pin, unp = results[(name, "pinned")], results[(name, "unpinned")]
        for stat in ("median_us", "p99_us", "p999_us"):
            label = {"median_us": "median", "p99_us": "p99", "p999_us": "p99.9"}[stat]
            rows.append(BenchRow(name=f"{name} round trip {label}, both ends on CPU{cpu}",
                                 value=getattr(pin, stat), unit="us", baseline=getattr(unp, stat),
                                 baseline_name="unpinned"))
        for tag, s in ((f"pinned CPU{cpu}", pin), ("unpinned", unp)):
            lines.append(f"| {name} | {tag} | {s.n} | {s.median_us:.1f} | {s.p99_us:.1f} | "
                         f"{s.p999_us:.1f} | {s.max_us:.1f} |")
    rows.append(BenchRow(name="zenoh one-way throughput, 2 processes, unpinned", value=z_fps,
                         unit="frames/s", baseline=v_fps, baseline_name="virtual, 2 threads"))
    notes = (
        f"round trips: {c.rt} per case after {c.warmup} warm-up, 8-byte classical frames; "
        "virtual = 2 threads of one process, zenoh = 2 spawned processes, tcp/127.0.0.1, "
        "peer mode, multicast and gossip off, reliable + blocking congestion control",
        f"throughput: burst of {c.burst} frames; zenoh received {z_got}/{c.burst} "
        f"(sequence gaps {z_lost}), virtual {v_got}/{c.burst}",
        "ratio column = unpinned / pinned: how much pinning both ends to one CPU helps "
        "(this 2-vCPU VM wakes a thread on the other vCPU slowly; see docs/design.md, Performance)",
        f"machine: {os.cpu_count()} CPUs, benchmark wall time {elapsed_s:.1f} s"
        + (" (quick mode: p99.9 of a short run is close to its max)" if quick else ""),
    )
    return BenchReport(title="Transports: CAN round trip and throughput (virtual, Zenoh)",
                       rows=tuple(rows), notes=notes, tables=("\n".join(lines),))


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv[1:]).to_markdown())
