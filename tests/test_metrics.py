"""Metrics against closed-form signals: settling time of an exponential, overshoot, RMS, saturation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.analysis.metrics import compute_metrics, markdown_table
from hil.sim.closed_loop import Trace


def _trace(t: np.ndarray, force_n: np.ndarray, pen: np.ndarray, tau: np.ndarray, sat: np.ndarray) -> Trace:
    n = len(t)
    w = np.zeros((n, 6))
    w[:, 1] = -force_n  # material below: F_e points -y
    z6 = np.zeros((n, 6))
    return Trace(t_s=t, q_rad=z6, dq_rad_s=z6, p_WE=np.zeros((n, 3)), wrench_W=w, wrench_S_meas=w,
                 penetration_m=pen, surface_pos_m=np.zeros(n), stiffness_n_m=np.ones(n), tau_request_nm=tau,
                 tau_applied_nm=tau, tau_cmd_wire=np.zeros((n, 6), dtype=np.int64), saturated=sat,
                 compute_ns=np.zeros(n, dtype=np.int64), internals={}, period_s=float(t[1] - t[0]),
                 diverged_at_s=None)


def test_settling_overshoot_rms_and_saturation_closed_form() -> None:
    L, T = 1e-3, 0.1
    t = np.arange(4000) * L
    # Segment 0: F = 10 + 10.5 exp(-t/T); segment 1 (from 2 s): F = 10 - 5 exp(-(t-2)/T).
    f = np.where(t < 2.0, 10 + 10.5 * np.exp(-t / T), 10 - 5 * np.exp(-(t - 2.0) / T))
    # Penetration overshoots its final 10 mm by 2 mm in segment 0.
    bump = 0.002 * np.sin(math.pi * np.clip(t, 0, 1)) * (t < 1)
    pen = np.where(t < 2.0, 0.010 * (1 - np.exp(-t / T)) + bump, 0.0033)
    tau = np.zeros((4000, 6))
    tau[:, 0] = 3.0
    tau[100, 1] = -250.0
    sat = np.zeros((4000, 6), dtype=bool)
    sat[10:30, 2] = True
    m = compute_metrics(_trace(t, f, pen, tau, sat), scenario="x", controller="iftc", events_s=(0.0, 2.0),
                        desired_force_n=10.0, normal=(0, 1, 0), side=-1)
    band = 0.2  # 2 % of 10 N
    s0, s1 = m.segments
    assert s0.settle_force_s == pytest.approx(T * math.log(10.5 / band), abs=1.5 * L)
    assert s1.settle_force_s == pytest.approx(T * math.log(5 / band), abs=1.5 * L)
    assert s0.steady_force_n == pytest.approx(10.0, abs=1e-6)
    final = np.mean(pen[1800:2000])
    assert s0.overshoot_mm == pytest.approx(1e3 * np.max(pen[:2000] - final), rel=1e-9)
    assert 1.9 < s0.overshoot_mm < 2.0
    assert m.force_peak_error_n == pytest.approx(10.5)
    exact_ms = (10.5**2 * T / 2 * (1 - math.exp(-40)) + 25 * T / 2) / 4.0
    assert m.force_rms_error_n == pytest.approx(math.sqrt(exact_ms), rel=2e-2)
    assert m.peak_tau_nm[0] == 3.0 and m.peak_tau_nm[1] == 250.0
    assert m.rms_tau_nm[0] == pytest.approx(3.0)
    assert m.saturation_time_s == pytest.approx(20 * L)
    assert "iftc" in markdown_table([m])


def test_never_settles_when_far_from_fd() -> None:
    t = np.arange(1000) * 1e-3
    f = np.full(1000, 0.099)  # IC's offset
    m = compute_metrics(_trace(t, f, np.full(1000, 1e-4), np.zeros((1000, 6)), np.zeros((1000, 6), bool)),
                        scenario="x", controller="ic", events_s=(0.0,), desired_force_n=10.0,
                        normal=(0, 1, 0), side=-1)
    assert m.segments[0].settle_force_s is None
    assert m.steady_force_error_n == pytest.approx(0.099 - 10.0)
    assert "never" in markdown_table([m])


def test_measured_settling_is_robust_to_the_sensor_noise() -> None:
    """An exponential settling at T ln(10.5 / 0.2) = 0.396 s, plus sensor noise (sigma
    0.05 N) and one 5-sigma spike near the end: the raw definition (last exit from 0.2 N)
    lands on the spike; the measured definition (20 ms moving average, band max(2 % F_d,
    4 sigma / sqrt(20))) stays within the filter's delay of the truth."""
    L, T = 1e-3, 0.1
    t = np.arange(2000) * L
    truth = 10 + 10.5 * np.exp(-t / T)
    rng = np.random.default_rng(7)
    meas = truth + rng.standard_normal(t.size) * 0.05
    meas[1900] = 10.0 + 0.3  # one spike out of the 0.2 N band, 0.1 s before the end
    z = np.zeros((t.size, 6))
    zb = np.zeros((t.size, 6), dtype=bool)
    kw = dict(scenario="x", controller="iftc", events_s=(0.0,), desired_force_n=10.0,
              normal=(0, 1, 0), side=-1)
    exact = T * math.log(10.5 / 0.2)
    true_m = compute_metrics(_trace(t, truth, np.zeros(t.size), z, zb), **kw)  # type: ignore[arg-type]
    raw = compute_metrics(_trace(t, meas, np.zeros(t.size), z, zb), **kw)  # type: ignore[arg-type]
    robust = compute_metrics(_trace(t, meas, np.zeros(t.size), z, zb), force_noise_n=0.05, **kw)  # type: ignore[arg-type]
    assert true_m.segments[0].settle_force_s == pytest.approx(exact, abs=1.5 * L)
    assert raw.segments[0].settle_force_s == pytest.approx(1.901, abs=1.5 * L)  # the spike
    # The moving average lags by (N - 1) / 2 samples: settled within 15 ms of the truth.
    assert abs(robust.segments[0].settle_force_s - exact) < 0.015  # type: ignore[operator]
    assert robust.band_n == pytest.approx(0.2) and "moving average" in robust.settling_definition
    assert robust.force_signal == "measured force" and true_m.force_signal.startswith("true")
