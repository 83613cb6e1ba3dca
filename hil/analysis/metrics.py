"""Metrics of one closed-loop run, with the definitions docs/results.md states.

The contact force F is the true one (the plant's, not the noisy sensor's), as a magnitude
along the surface normal into the material: F = side * n . f_W. A run is cut into segments
at its events (t = 0 and every stiffness switch); per segment:
- `settle_force_s`: time from the segment start after which |F - F_d| stays within the band
  (band = max(band_rel * F_d, band_abs_n); defaults 2 % and 0.1 N) to the segment's end;
  None if it never gets there (IC by design).
- `settle_pen_s`: the same for the penetration d = side (n.p - x_e) against its own final
  value (mean of the last 10 % of the segment), band max(2 % |d_final|, 0.05 mm): the
  position-tracking settling time that the paper's "stable tracking" times describe.
- `overshoot_mm`: the largest excursion of d beyond d_final in the direction of its change.
Whole run: force RMS and peak error (F - F_d), steady-state force error (mean over the last
10 % of the run), peak and RMS of each joint's applied torque, and the time during which any
drive clamped its command at 0x6072.

On a measured force (`force_noise_n` > 0: the F/T sensor's, as in a controller recording)
"last exit from a 0.2 N band" is decided by the sensor noise: with sigma = 0.05 N the band
is 4 sigma, and one noise spike late in a segment moves its settling time by most of the
segment (0.118 s -> 0.757 s in the demo's last segment). So for a measured force the
settling uses the force filtered by a causal moving average of `filter_window_s` (20 ms,
N samples) and the band max(2 % F_d, 0.1 N, k sigma / sqrt(N)) with k = 4 and sigma the
sensor's noise std combined with its quantisation (resolution / sqrt(12)); RMS, peak and
steady-state errors stay on the raw signal. `RunMetrics.force_signal` and
`settling_definition` say which signal and which definition each row used.
"""

from __future__ import annotations

import csv
import io
import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from hil.types import Trace


@dataclass(frozen=True)
class SegmentMetrics:
    start_s: float
    end_s: float
    settle_force_s: float | None
    settle_pen_s: float | None
    steady_force_n: float
    overshoot_mm: float


@dataclass(frozen=True)
class RunMetrics:
    scenario: str
    controller: str
    desired_force_n: float
    band_n: float
    segments: tuple[SegmentMetrics, ...]
    force_rms_error_n: float
    force_peak_error_n: float
    steady_force_error_n: float
    max_overshoot_mm: float
    peak_tau_nm: tuple[float, ...]
    rms_tau_nm: tuple[float, ...]
    saturation_time_s: float
    diverged_at_s: float | None
    force_signal: str = "true contact force (plant)"
    settling_definition: str = "last exit of |F - F_d| from the band max(2 % F_d, 0.1 N)"


def contact_force_n(trace: Trace, normal: Sequence[float], side: int) -> np.ndarray:
    return side * (trace.wrench_W[:, :3] @ np.asarray(normal, dtype=np.float64))


def _settle_time(t: np.ndarray, err: np.ndarray, band: float) -> float | None:
    """First time after which |err| <= band holds to the end; None if the last sample is out."""
    out = np.abs(err) > band
    if out[-1] or not np.all(np.isfinite(err)):
        return None
    idx = np.nonzero(out)[0]
    k = 0 if idx.size == 0 else int(idx[-1]) + 1
    return float(t[k] - t[0])


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Causal moving average over n samples (the first n-1 average what there is)."""
    if n <= 1:
        return x
    c = np.cumsum(np.concatenate([[0.0], x]))
    k = np.arange(1, x.size + 1)
    lo = np.maximum(k - n, 0)
    return (c[k] - c[lo]) / (k - lo)


def compute_metrics(trace: Trace, *, scenario: str, controller: str, events_s: Sequence[float],
                    desired_force_n: float, normal: Sequence[float], side: int,
                    band_rel: float = 0.02, band_abs_n: float = 0.1, force_noise_n: float = 0.0,
                    filter_window_s: float = 0.02, k_sigma: float = 4.0,
                    force_signal: str | None = None) -> RunMetrics:
    """Metrics of `trace`; `force_noise_n` > 0 marks its force as measured with that noise
    std (N, quantisation included) and switches settling to the filtered definition."""
    t = trace.t_s
    f = contact_force_n(trace, normal, side)
    pen = trace.penetration_m
    band = max(band_rel * desired_force_n, band_abs_n)
    f_settle = f
    definition = (f"last exit of |F - F_d| from the band max({100 * band_rel:g} % F_d, "
                  f"{band_abs_n:g} N) = {band:.3g} N")
    if force_noise_n > 0.0:
        n_win = max(1, round(filter_window_s / trace.period_s))
        f_settle = moving_average(f, n_win)
        band = max(band, k_sigma * force_noise_n / np.sqrt(n_win))
        definition = (f"last exit of the {n_win}-sample ({1e3 * n_win * trace.period_s:g} ms) moving "
                      f"average of F from the band max({100 * band_rel:g} % F_d, {band_abs_n:g} N, "
                      f"{k_sigma:g} sigma/sqrt({n_win})) = {band:.3g} N, sensor sigma "
                      f"{force_noise_n:.3g} N")
    t_end = float(t[-1]) + trace.period_s
    # Events at or after the end of a (shortened) run have no samples: no segment for them.
    bounds = [*(e for e in events_s if e < t_end - 1e-12), t_end]
    segs = []
    for a, b in itertools.pairwise(bounds):
        sel = (t >= a - 1e-12) & (t < b - 1e-12)
        ts, fs, ps, fss = t[sel], f[sel], pen[sel], f_settle[sel]
        n_tail = max(1, len(ts) // 10)
        p_final = float(np.mean(ps[-n_tail:]))
        p_band = max(0.02 * abs(p_final), 5e-5)
        direction = np.sign(p_final - ps[0])
        overshoot = float(max(0.0, np.nanmax(direction * (ps - p_final)))) if direction else 0.0
        segs.append(SegmentMetrics(
            start_s=float(a), end_s=float(b),
            settle_force_s=_settle_time(ts, fss - desired_force_n, band),
            settle_pen_s=_settle_time(ts, ps - p_final, p_band),
            steady_force_n=float(np.mean(fs[-n_tail:])),
            overshoot_mm=1e3 * overshoot,
        ))
    err = f - desired_force_n
    finite = np.isfinite(err)
    n_tail = max(1, int(finite.sum()) // 10)
    tau = trace.tau_applied_nm[finite]
    return RunMetrics(
        scenario=scenario, controller=controller, desired_force_n=desired_force_n, band_n=band,
        segments=tuple(segs),
        force_rms_error_n=float(np.sqrt(np.mean(err[finite] ** 2))),
        force_peak_error_n=float(np.max(np.abs(err[finite]))),
        steady_force_error_n=float(np.mean(err[finite][-n_tail:])),
        max_overshoot_mm=max(s.overshoot_mm for s in segs),
        peak_tau_nm=tuple(float(v) for v in np.max(np.abs(tau), axis=0)),
        rms_tau_nm=tuple(float(v) for v in np.sqrt(np.mean(tau ** 2, axis=0))),
        saturation_time_s=float(trace.saturated[finite].any(axis=1).sum() * trace.period_s),
        diverged_at_s=trace.diverged_at_s,
        force_signal=force_signal or ("measured force" if force_noise_n > 0.0
                                      else "true contact force (plant)"),
        settling_definition=definition,
    )


def _fmt_t(v: float | None) -> str:
    return "never" if v is None else f"{v:.3f}"


def markdown_table(rows: Sequence[RunMetrics]) -> str:
    head = ("| scenario | controller | force settling [s] per segment | penetration settling [s] | "
            "overshoot [mm] | F RMS err [N] | F peak err [N] | steady F err [N] | "
            "peak tau j1/j2/j3 [N.m] | RMS tau j1/j2/j3 [N.m] | saturated [s] |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        if r.diverged_at_s is not None:
            lines.append(f"| {r.scenario} | {r.controller} | diverged at {r.diverged_at_s:.3f} s |"
                         + " |" * 8)
            continue
        lines.append(
            f"| {r.scenario} | {r.controller} | "
            + " / ".join(_fmt_t(s.settle_force_s) for s in r.segments) + " | "
            + " / ".join(_fmt_t(s.settle_pen_s) for s in r.segments) + " | "
            + f"{r.max_overshoot_mm:.2f} | {r.force_rms_error_n:.3f} | {r.force_peak_error_n:.2f} | "
            + f"{r.steady_force_error_n:+.4f} | "
            + "/".join(f"{v:.0f}" for v in r.peak_tau_nm[:3]) + " | "
            + "/".join(f"{v:.1f}" for v in r.rms_tau_nm[:3]) + " | "
            + f"{r.saturation_time_s:.3f} |")
    return "\n".join(lines)


def csv_text(rows: Sequence[RunMetrics]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["scenario", "controller", "segment", "start_s", "end_s", "settle_force_s",
                "settle_pen_s", "steady_force_n", "overshoot_mm", "force_rms_error_n",
                "force_peak_error_n", "steady_force_error_n", "saturation_time_s", "diverged_at_s"]
               + [f"peak_tau_{i}_nm" for i in range(1, 7)] + [f"rms_tau_{i}_nm" for i in range(1, 7)])
    for r in rows:
        for i, s in enumerate(r.segments):
            d = asdict(s)
            w.writerow([r.scenario, r.controller, i, d["start_s"], d["end_s"],
                        "" if s.settle_force_s is None else f"{s.settle_force_s:.4f}",
                        "" if s.settle_pen_s is None else f"{s.settle_pen_s:.4f}",
                        f"{s.steady_force_n:.5f}", f"{s.overshoot_mm:.4f}",
                        f"{r.force_rms_error_n:.5f}", f"{r.force_peak_error_n:.5f}",
                        f"{r.steady_force_error_n:.6f}", f"{r.saturation_time_s:.4f}",
                        "" if r.diverged_at_s is None else f"{r.diverged_at_s:.4f}"]
                       + [f"{v:.4f}" for v in r.peak_tau_nm] + [f"{v:.4f}" for v in r.rms_tau_nm])
    return buf.getvalue()
