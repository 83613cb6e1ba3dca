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


def compute_metrics(trace: Trace, *, scenario: str, controller: str, events_s: Sequence[float],
                    desired_force_n: float, normal: Sequence[float], side: int,
                    band_rel: float = 0.02, band_abs_n: float = 0.1) -> RunMetrics:
    t = trace.t_s
    f = contact_force_n(trace, normal, side)
    pen = trace.penetration_m
    band = max(band_rel * desired_force_n, band_abs_n)
    t_end = float(t[-1]) + trace.period_s
    # Events at or after the end of a (shortened) run have no samples: no segment for them.
    bounds = [*(e for e in events_s if e < t_end - 1e-12), t_end]
    segs = []
    for a, b in itertools.pairwise(bounds):
        sel = (t >= a - 1e-12) & (t < b - 1e-12)
        ts, fs, ps = t[sel], f[sel], pen[sel]
        n_tail = max(1, len(ts) // 10)
        p_final = float(np.mean(ps[-n_tail:]))
        p_band = max(0.02 * abs(p_final), 5e-5)
        direction = np.sign(p_final - ps[0])
        overshoot = float(max(0.0, np.nanmax(direction * (ps - p_final)))) if direction else 0.0
        segs.append(SegmentMetrics(
            start_s=float(a), end_s=float(b),
            settle_force_s=_settle_time(ts, fs - desired_force_n, band),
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
