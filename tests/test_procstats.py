"""Tests of hil.procstats: /proc status parsing, the growth fit and the bounded sampler."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.procstats import (
    MemStatus,
    RssSampler,
    fit_growth_kib_per_min,
    parse_status,
    peak_rss_kib,
    read_status,
    rss_kib,
)

STATUS = """Name:\tpython
VmPeak:\t  400000 kB
VmLck:\t       12 kB
VmHWM:\t   51234 kB
VmRSS:\t   50000 kB
RssAnon:\t   30000 kB
"""


def test_parse_status_fields() -> None:
    assert parse_status(STATUS) == MemStatus(rss_kib=50000, hwm_kib=51234, locked_kib=12)
    with pytest.raises(ConfigError, match="VmHWM"):
        parse_status("VmRSS:\t 1 kB\nVmLck:\t 0 kB\n")
    with pytest.raises(ConfigError):
        parse_status(STATUS.replace("51234 kB", "51234 MB"))


def test_growth_fit_is_exact_on_a_line() -> None:
    t_ns = np.arange(0, 11) * 1_000_000_000 + 123  # 0..10 s
    y = 1000 + 6 * np.arange(0, 11)  # 6 KiB/s = 360 KiB/min
    assert fit_growth_kib_per_min(t_ns, y) == pytest.approx(360.0, rel=1e-12)
    assert fit_growth_kib_per_min(t_ns, np.full(11, 5000)) == 0.0
    assert fit_growth_kib_per_min(t_ns[:1], y[:1]) == 0.0
    rng = np.random.default_rng(1)
    noisy = 2000 - 0.5 * np.arange(0, 11) + rng.normal(0, 0.01, 11)
    assert fit_growth_kib_per_min(t_ns, noisy) == pytest.approx(-30.0, abs=0.2)
    with pytest.raises(ConfigError):
        fit_growth_kib_per_min(t_ns, y[:5])


class _Fake:
    def __init__(self) -> None:
        self.now = 0
        self.rss = 1000

    def clock(self) -> int:
        return self.now

    def read(self) -> MemStatus:
        return MemStatus(rss_kib=self.rss, hwm_kib=self.rss + 7, locked_kib=0)


def test_sampler_interval_growth_and_warmup() -> None:
    f = _Fake()
    s = RssSampler(interval_s=1.0, reader=f.read, clock=f.clock)
    sampled = 0
    for k in range(0, 121 * 10):  # 121 s in 100 ms steps
        f.now = k * 100_000_000
        # warm-up: +5000 KiB in the first 10 s, then 2 KiB per second
        f.rss = 1000 + min(k, 100) * 50 + max(0, k - 100) * 2 // 10
        sampled += s.maybe_sample()
    assert sampled == 121
    g = s.growth(warmup_s=10.0)
    assert g.growth_kib_per_min == pytest.approx(120.0, rel=0.01)
    assert g.start_rss_kib == 6000 and g.n_samples == 111
    assert g.peak_rss_kib == g.end_rss_kib + 7 == 6227
    assert g.duration_s == pytest.approx(110.0)
    assert "KiB/min" in g.summary()
    # The second half (60.5 s on) is steady: 2 KiB/s; a warm-up of 10 s was a sixth of it.
    steady = s.steady_growth()
    assert steady.growth_kib_per_min == pytest.approx(120.0, rel=0.01)
    assert steady.n_samples == 61 and steady.duration_s == pytest.approx(60.0)


def test_sampler_buffer_is_bounded_and_halves_its_rate() -> None:
    f = _Fake()
    s = RssSampler(interval_s=1.0, capacity=4, reader=f.read, clock=f.clock)
    for k in range(5):
        f.now = k * 1_000_000_000
        s.sample()
    t, _rss = s.samples()
    # full at 4 -> kept samples 0 and 2, then appended the 5th
    assert t.tolist() == [0, 2_000_000_000, 4_000_000_000]
    assert s.interval_s == 2.0
    with pytest.raises(ConfigError):
        RssSampler(capacity=3)
    with pytest.raises(ConfigError):
        RssSampler(reader=f.read).growth()


def test_real_proc_status_tracks_a_large_allocation() -> None:
    st = read_status()
    assert 0 < st.rss_kib <= st.hwm_kib
    before = rss_kib()
    block = np.ones(64 * 1024 * 1024 // 8)  # 64 MiB, every page touched
    after = rss_kib()
    assert after - before > 48 * 1024
    assert peak_rss_kib() >= after
    del block


def test_sampler_thread_samples_and_stops() -> None:
    s = RssSampler(interval_s=0.01).start()
    time.sleep(0.2)
    s.stop()
    t, y = s.samples()
    assert t.size >= 2 and np.all(y > 0) and np.all(np.diff(t) > 0)
    with pytest.raises(ConfigError):
        RssSampler(interval_s=0)


def test_exited_process_reads_as_gone() -> None:
    import subprocess
    import sys
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    while True:  # wait for the exit without reaping: the child stays a zombie
        try:
            with open(f"/proc/{child.pid}/status") as f:
                text = f.read()
        except FileNotFoundError:
            break
        if "State:\tZ" in text:
            break
        time.sleep(0.01)
    with pytest.raises(ProcessLookupError):
        read_status(child.pid)
    child.wait(timeout=10)
    with pytest.raises(OSError):
        read_status(child.pid)
