"""Tests of real time (hil.control.pacing, process_rt, gc_pause): the loop's scheduling logic on a fake clock, and the real-time setup.

Timing on this VM is noisy, so the logic (deadline grid, overrun detection and skipping,
no drift, stats) is checked on an injected fake clock with exact expected values; the only
real-clock test is a short smoke run with loose sanity bounds. The process settings are
applied in a subprocess so the test process keeps its own scheduling.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from hil.control.gc_pause import GcPause
from hil.control.pacing import CycleTiming, FixedPeriodLoop, LoopStats, RtConfig, make_sleep_until
from hil.control.process_rt import apply_process_rt, get_timer_slack_ns
from hil.errors import ConfigError

P = 1_000_000  # 1 ms period, ns
T0 = 10_000_000_000  # fake clock origin, ns


class FakeClock:
    """Monotonic ns that only moves when told: sleeps land at target + a scripted latency."""

    def __init__(self, now_ns: int = T0, read_cost_ns: int = 0) -> None:
        self.now = now_ns
        self.read_cost_ns = read_cost_ns
        self.latencies: list[int] = []  # per sleep, ns late; 0 when exhausted
        self._next_latency = 0
        self.sleeps: list[int] = []  # absolute targets requested

    def clock(self) -> int:
        t = self.now
        self.now += self.read_cost_ns
        return t

    def sleep_until(self, t_ns: int) -> None:
        self.sleeps.append(t_ns)
        i = self._next_latency
        lat = self.latencies[i] if i < len(self.latencies) else 0
        self._next_latency = i + 1
        self.now = max(self.now, t_ns + lat)

    def advance(self, dt_ns: int) -> None:
        self.now += dt_ns


def make_loop(fc: FakeClock, **kw: object) -> FixedPeriodLoop:
    cap = kw.pop("stats_capacity", 1 << 12)
    cfg = RtConfig(**{"period_ns": P, "spin_margin_ns": 0, **kw})  # type: ignore[arg-type]
    return FixedPeriodLoop(cfg, clock=fc.clock, sleep_until=fc.sleep_until,
                           stats_capacity=cap)  # type: ignore[arg-type]


def test_deadlines_advance_by_exactly_one_period() -> None:
    fc = FakeClock()
    loop = make_loop(fc)
    ts = list(loop.cycles(50, start_ns=T0 + 5 * P))
    assert [t.scheduled_ns for t in ts] == [T0 + 5 * P + k * P for k in range(50)]
    assert [t.slot for t in ts] == list(range(50))
    assert [t.index for t in ts] == list(range(50))
    assert all(t.jitter_ns == 0 and t.woke_ns == t.scheduled_ns for t in ts)
    assert not any(t.overrun for t in ts) and all(t.missed == 0 for t in ts)
    # margin 0: the loop sleeps right to each deadline
    assert fc.sleeps == [t.scheduled_ns for t in ts]


def test_default_first_deadline_is_one_period_from_now() -> None:
    fc = FakeClock()
    t = next(iter(make_loop(fc).cycles(1)))
    assert t.scheduled_ns == T0 + P


def test_sleep_until_margin_then_spin_to_the_deadline() -> None:
    margin = 200_000
    fc = FakeClock(read_cost_ns=1_000)  # the spin needs a clock that moves when read
    fc.latencies = [30_000, 150_000, 199_000]  # all early enough for the spin to cover
    loop = make_loop(fc, spin_margin_ns=margin)
    ts = list(loop.cycles(3, start_ns=T0 + P))
    # the sleep targets deadline - margin ...
    assert fc.sleeps == [T0 + P + k * P - margin for k in range(3)]
    # ... and the spin releases at the first clock read at or after the deadline
    assert all(0 <= t.jitter_ns < fc.read_cost_ns for t in ts)


def test_late_wakeup_shows_as_jitter_without_moving_the_grid() -> None:
    fc = FakeClock()
    fc.latencies = [0, 300_000, 0, 750_000, 0]
    loop = make_loop(fc)
    ts = list(loop.cycles(5, start_ns=T0 + P))
    assert [t.jitter_ns for t in ts] == [0, 300_000, 0, 750_000, 0]
    assert [t.scheduled_ns - T0 for t in ts] == [P, 2 * P, 3 * P, 4 * P, 5 * P]
    s = loop.summary()
    assert s.overruns == 0 and s.missed == 0
    assert s.max_jitter_all_us == 750.0


def test_overrun_skips_to_next_deadline_ahead_and_counts_missed() -> None:
    fc = FakeClock()
    loop = make_loop(fc)
    seen = []
    for t in loop.cycles(6, start_ns=T0):
        seen.append(t)
        if t.index == 2:
            fc.advance(2_500_000)  # work of slot 2 ends at slot 4.5: slots 3 and 4 are lost
        else:
            fc.advance(100_000)
    assert [t.slot for t in seen] == [0, 1, 2, 5, 6, 7]
    assert [t.missed for t in seen] == [0, 0, 0, 2, 0, 0]
    assert [t.overrun for t in seen] == [False, False, False, True, False, False]
    assert all(t.scheduled_ns == T0 + t.slot * P for t in seen)
    assert seen[3].jitter_ns == 0  # skipping lands on a deadline that is still ahead
    s = loop.summary()
    assert (s.cycles, s.overruns, s.missed) == (6, 1, 2)
    assert s.overrun_fraction == pytest.approx(1 / 6)
    assert loop.stats.overrun_flags().tolist() == [False, False, True, False, False, False]
    np.testing.assert_array_equal(loop.stats.work_ns(), [100_000, 100_000, 2_500_000] + [100_000] * 3)


def test_work_ending_exactly_on_the_next_deadline_is_not_an_overrun() -> None:
    fc = FakeClock()
    loop = make_loop(fc)
    seen = []
    for t in loop.cycles(3, start_ns=T0):
        seen.append(t)
        fc.advance(P)  # ends exactly at the next deadline
    assert [t.slot for t in seen] == [0, 1, 2]
    assert loop.summary().overruns == 0
    fc2 = FakeClock()
    loop2 = make_loop(fc2)
    seen = []
    for t in loop2.cycles(3, start_ns=T0):
        seen.append(t)
        fc2.advance(P + 1)  # one ns past it
    assert [t.slot for t in seen] == [0, 2, 4]
    # the third overrun ends the run: no cycle follows it, so its skip is not counted
    assert loop2.summary().overruns == 3 and loop2.summary().missed == 2


def test_catch_up_policy_runs_late_slots_back_to_back() -> None:
    fc = FakeClock()
    loop = make_loop(fc, overrun_policy="catch_up")
    seen = []
    for t in loop.cycles(6, start_ns=T0):
        seen.append(t)
        fc.advance(2_500_000 if t.index == 1 else 100_000)
    assert [t.slot for t in seen] == list(range(6))
    # slot 1 ends at 3.5 ms: slot 2 starts then (1.5 ms late), slot 3 at 3.6 ms (0.6 ms late)
    assert [t.jitter_ns for t in seen] == [0, 0, 1_500_000, 600_000, 0, 0]
    assert [t.overrun for t in seen] == [False, False, True, True, False, False]
    s = loop.summary()
    assert (s.overruns, s.missed) == (2, 0)
    assert s.late_over_period == 1


def test_no_drift_over_a_million_cycles() -> None:
    n = 1_000_000
    rng = np.random.default_rng(4)
    fc = FakeClock()
    # wake-up latencies: mostly small, 0.1 % of them 1.2-3 ms (VM stalls -> overruns)
    lat = rng.integers(0, 50_000, n)
    stall = rng.random(n) < 1e-3
    lat[stall] = rng.integers(1_200_000, 3_000_000, int(stall.sum()))
    fc.latencies = lat.tolist()
    loop = make_loop(fc, stats_capacity=n)
    for _ in loop.cycles(n, start_ns=T0):
        fc.advance(20_000)
    st = loop.stats
    s = loop.summary()
    assert s.cycles == n
    sched = st.scheduled_ns
    # every deadline on the grid, consecutive deadlines 1 + missed periods apart
    assert np.all((sched - T0) % P == 0)
    np.testing.assert_array_equal(np.diff(sched), P * (1 + st.missed[1:].astype(np.int64)))
    last_slot = (int(sched[-1]) - T0) // P
    assert last_slot == n - 1 + s.missed
    # every stall past the next deadline was an overrun; the skip left no more than that
    assert s.overruns == int(st.overrun.sum())
    assert 0 < s.overruns <= int(stall.sum())
    np.testing.assert_array_equal(st.jitter_ns(), st.woke_ns - sched)
    assert int(st.jitter_ns().max()) == round(s.max_jitter_all_us * 1e3)


def test_duration_and_stop_and_break() -> None:
    fc = FakeClock()
    loop = make_loop(fc)
    ts = list(loop.cycles(duration_ns=10 * P + P // 2, start_ns=T0))
    assert [t.slot for t in ts] == list(range(11))  # deadlines T0 .. T0 + 10 ms
    fc = FakeClock()
    loop = make_loop(fc)
    for t in loop.cycles(start_ns=T0):  # unbounded until stop()
        fc.advance(10_000)
        if t.index == 6:
            loop.stop()
    assert loop.summary().cycles == 7
    fc = FakeClock()
    loop = make_loop(fc)
    for t in loop.cycles(start_ns=T0):
        fc.advance(3 * P)  # the last cycle's work, ended by a break, still counts as overrun
        if t.index == 1:
            break
    s = loop.summary()
    assert s.cycles == 2 and s.overruns == 2
    assert s.duration_ns == (int(loop.stats.end_ns[1]) - T0)


def test_run_with_step_fn_and_early_false() -> None:
    fc = FakeClock()
    loop = make_loop(fc)
    calls = []

    def step(t: CycleTiming) -> bool:
        calls.append(t.index)
        fc.advance(1_000)
        return t.index < 4
    s = loop.run(step, 100)
    assert calls == [0, 1, 2, 3, 4] and s.cycles == 5


def test_unpaced_runs_back_to_back_and_records_timings() -> None:
    fc = FakeClock(read_cost_ns=100)
    loop = make_loop(fc, pacing=False)
    works = [5_000, 70_000, 1_000, 3_000_000]
    ts = []
    for t in loop.cycles(4):
        ts.append(t)
        fc.advance(works[t.index])
    assert fc.sleeps == []  # never sleeps
    assert all(not t.overrun and t.missed == 0 for t in ts)
    # each cycle starts right when the previous one ended
    for a, b in itertools.pairwise(ts):
        assert b.scheduled_ns >= a.woke_ns + works[a.index]
        assert b.jitter_ns == b.woke_ns - b.scheduled_ns <= 300
    s = loop.summary()
    assert s.overruns == 0 and not s.pacing
    np.testing.assert_array_equal(loop.stats.work_ns(), np.array(works) + 100)
    fc = FakeClock(read_cost_ns=1_000)
    loop = make_loop(fc, pacing=False)
    n = sum(1 for _ in loop.cycles(duration_ns=50_000))
    assert 10 <= n <= 30  # ~2 clock reads per cycle of 1 us each


def test_ring_buffer_keeps_the_last_window_and_whole_run_counters() -> None:
    fc = FakeClock()
    jit = [(k * 7_919) % 50_000 for k in range(20)]
    fc.latencies = list(jit)
    loop = make_loop(fc, stats_capacity=8)
    for _ in loop.cycles(20, start_ns=T0 + P):  # every cycle sleeps, the first too
        fc.advance(1_000)
    st = loop.stats
    np.testing.assert_array_equal(st.jitter_ns(), jit[-8:])  # oldest first
    s = loop.summary()
    assert s.cycles == 20 and s.window_cycles == 8
    assert s.max_jitter_all_us == max(jit) / 1e3
    w = np.array(jit[-8:]) / 1e3
    assert s.jitter.median_us == pytest.approx(float(np.median(w)))
    assert s.jitter.p99_us == pytest.approx(float(np.percentile(w, 99)))
    assert s.jitter.max_us == pytest.approx(w.max())
    assert s.work.median_us == 1.0


def test_stats_need_a_cycle_and_config_is_validated() -> None:
    with pytest.raises(ConfigError):
        LoopStats(8).summary(P, True)
    with pytest.raises(ConfigError, match="spin_margin_ns"):
        RtConfig(period_ns=200_000, spin_margin_ns=200_000)  # would spin the whole 5 kHz period
    with pytest.raises(ConfigError, match="timer_slack_ns"):
        RtConfig(timer_slack_ns=0)
    with pytest.raises(ConfigError):
        RtConfig(sched_fifo_priority=100)
    with pytest.raises(ConfigError):
        RtConfig(cpu_affinity=())
    with pytest.raises(ConfigError):
        RtConfig(overrun_policy="drift")  # type: ignore[arg-type]
    cfg = RtConfig.for_rate_hz(5000)
    assert cfg.period_ns == 200_000 and cfg.spin_margin_ns == 50_000
    assert RtConfig.for_rate_hz(1000).spin_margin_ns == 200_000
    assert RtConfig.for_rate_hz(250).rate_hz == 250.0


def test_real_clock_smoke_run() -> None:
    # Behaviour only (timing belongs in bench/): slots on the period grid, never early.
    loop = FixedPeriodLoop(RtConfig(period_ns=P), stats_capacity=1024)
    ts = list(loop.cycles(200))
    s = loop.summary()
    assert s.cycles == 200 and len(ts) == 200
    t0 = ts[0].scheduled_ns
    assert all((t.scheduled_ns - t0) % P == 0 and t.jitter_ns >= 0 for t in ts)
    assert ts[-1].slot == 199 + s.missed
    # 200 absolute deadlines one period apart cannot all pass in less than 199 periods.
    assert s.duration_ns >= 199 * P


def test_sleep_until_methods_do_not_wake_early() -> None:
    import time
    for method in ("clock_nanosleep", "time_sleep"):
        sleep_until = make_sleep_until(method)
        for _ in range(5):
            target = time.monotonic_ns() + 300_000
            sleep_until(target)
            # clock_nanosleep(TIMER_ABSTIME) never returns before the target; time.sleep
            # converts through float seconds, so allow 2 us of rounding
            assert time.monotonic_ns() >= target - (0 if method == "clock_nanosleep" else 2_000)
        sleep_until(time.monotonic_ns() - 1_000_000)  # a past deadline returns at once


def test_timer_slack_applies_in_this_thread() -> None:
    rep = apply_process_rt(RtConfig(timer_slack_ns=1))
    assert rep.ok and rep.step("timer slack").status == "applied"
    assert get_timer_slack_ns() == 1
    assert rep.step("SCHED_FIFO").status == "not requested"
    assert "sched_rt_runtime_us" in rep.rt_throttle or rep.rt_throttle == "unknown"


_CHILD = textwrap.dedent("""
    import json, os, resource, sys
    from hil.control.pacing import RtConfig, RtSetupError
    from hil.control.process_rt import apply_process_rt, get_timer_slack_ns
    from hil.procstats import read_status
    drop = sys.argv[1] == "drop"
    if drop:
        # no real-time rights: no rtprio, no memlock, and no root capabilities
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
        if os.geteuid() == 0:
            os.setgid(65534); os.setuid(65534)
    cpu = min(os.sched_getaffinity(0))
    cfg = RtConfig(cpu_affinity=(cpu,), sched_fifo_priority=10, mlockall=True, timer_slack_ns=1)
    rep = apply_process_rt(cfg)
    out = {s.name: [s.status, s.message] for s in rep.steps}
    out["euid"] = os.geteuid()
    out["policy_fifo"] = os.sched_getscheduler(0) == os.SCHED_FIFO
    out["affinity"] = sorted(os.sched_getaffinity(0))
    out["cpu"] = cpu
    out["slack"] = get_timer_slack_ns()
    out["locked_kib"] = read_status().locked_kib
    try:
        apply_process_rt(RtConfig(sched_fifo_priority=10, mlockall=True, required=True))
        out["required_raised"] = False
    except RtSetupError as exc:
        out["required_raised"] = isinstance(exc, PermissionError) and "SCHED_FIFO" in str(exc)
    print(json.dumps(out))
""")


def _child(mode: str) -> dict:
    r = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True,
                       timeout=60, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_not_permitted_is_reported_with_what_to_do_and_raises_only_if_required() -> None:
    out = _child("drop")
    status, msg = out["SCHED_FIFO"]
    assert status == "not permitted"
    assert "CAP_SYS_NICE" in msg and "rtprio" in msg
    status, msg = out["mlockall"]
    assert status == "not permitted" and "memlock" in msg
    assert not out["policy_fifo"] and out["locked_kib"] == 0
    # affinity and timer slack of one's own thread need no privilege
    assert out["cpu affinity"][0] == "applied" and out["affinity"] == [out["cpu"]]
    assert out["timer slack"][0] == "applied" and out["slack"] == 1
    assert out["required_raised"] is True


def test_privileged_setup_applies_every_step_as_root() -> None:
    out = _child("keep")
    if out["euid"] != 0:
        # (without root the same steps fail cleanly: the test above checks that)
        pytest.skip(f"needs root (euid {out['euid']}): SCHED_FIFO and mlockall are privileged")
    for name in ("timer slack", "cpu affinity", "mlockall", "SCHED_FIFO"):
        assert out[name][0] == "applied", out[name]
    # slack 1 ns was set; Linux >= 6.7 then zeroes the timer slack of RT tasks
    assert out["policy_fifo"] and out["affinity"] == [out["cpu"]] and out["slack"] <= 1
    assert out["locked_kib"] > 1000  # the interpreter's pages are locked
    assert out["required_raised"] is False


def test_pm_qos_request_is_written_held_and_refused_clearly(tmp_path: Path) -> None:
    """The PM QoS request is the int32 cyclictest writes; a device that cannot be opened is
    reported (not raised) with what to do."""
    from hil.control import process_rt

    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    step = process_rt.hold_cpu_dma_latency(0, path=dev)
    assert step.status == "applied", step.message
    assert dev.read_bytes() == (0).to_bytes(4, "little")
    assert len(process_rt._PM_QOS_FD) == 1  # held open: closing it would drop the request
    missing = process_rt.hold_cpu_dma_latency(0, path=tmp_path / "nope")
    assert missing.status == "failed" and "PM QoS" in missing.message
    with pytest.raises(ConfigError):
        RtConfig(cpu_dma_latency_us=-1)
    process_rt.release_cpu_dma_latency()


class _Cycle:
    """A reference cycle: garbage only the cyclic collector can free."""

    def __init__(self) -> None:
        self.me = self


def test_gc_pause_keeps_the_collector_out_and_measures_what_is_left() -> None:
    import gc

    assert gc.isenabled()
    pause = GcPause()
    with pause:
        assert not gc.isenabled()
        assert pause.frozen_objects > 0 and gc.get_freeze_count() > 0
        # Far more container allocations than the 700 that trigger a gen-0 pass.
        keep = [[i] for i in range(5000)]
        for _ in range(3):
            _Cycle()
        pause.guard()  # below the guard: nothing happens
        del keep
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0
    assert pause.collections == 0 and pause.forced == 0
    assert pause.garbage_after >= 3  # the three cycles, found by the collection at the end
    summary = pause.summary()
    assert summary["gc_mode"] == "pause"
    assert summary["gc_collections_in_loop"] == 0


def test_gc_guard_collects_once_objects_pile_up_and_default_mode_counts_passes() -> None:
    import gc

    pause = GcPause(guard_objects=1000)
    with pause:
        keep = [[i] for i in range(3000)]
        pause.guard()
        assert pause.forced == 1 and pause.collections == 1
        del keep
    assert gc.isenabled()

    default = GcPause(enabled=False)
    with default:
        assert gc.isenabled()
        keep = [[i] for i in range(20000)]  # crosses the gen-0 threshold many times
        del keep
    assert default.collections > 0  # CPython's own passes, counted
    assert default.frozen_objects == 0 and default.garbage_after == 0
    with pytest.raises(ConfigError, match="guard_objects"):
        GcPause(guard_objects=0)


def test_gc_pause_prepared_ahead_enters_without_a_collection() -> None:
    import gc

    pause = GcPause()
    passes: list[int] = []

    def count(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            passes.append(info["generation"])

    gc.callbacks.append(count)
    try:
        pause.prepare()  # the full pass happens here, ahead of the loop
        assert passes == [2] and gc.isenabled() and gc.get_freeze_count() > 0
        made_since = [[i] for i in range(100)]
        passes.clear()
        with pause:
            assert passes == []  # entry only froze: no pass, no stall at the loop's start
            assert not gc.isenabled() and pause.frozen_objects >= gc.get_freeze_count() > 0
        del made_since
    finally:
        gc.callbacks.remove(count)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    # A prepare() that no loop entered (set-up failed) is undone by release().
    pause.prepare()
    pause.release()
    assert gc.get_freeze_count() == 0 and gc.isenabled()
    GcPause(enabled=False).prepare()  # the "default" mode never touches the collector
    assert gc.get_freeze_count() == 0


def test_gc_pause_left_by_an_exception_skips_the_final_collection() -> None:
    import gc

    pause = GcPause()
    with pytest.raises(RuntimeError), pause:
        _Cycle()
        raise RuntimeError("loop failed")
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert pause.final_collect_us == 0.0 and pause.garbage_after == 0
