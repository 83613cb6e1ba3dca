"""PNG figures of a report: timing histograms and series, bus time per cycle, control signals.

matplotlib with the Agg backend (no display). Each function writes one PNG and returns
its path; the HTML page (`hil.analysis.html`) embeds them by relative path.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from hil.analysis.busload import BusLoadStats
from hil.analysis.metrics import contact_force_n
from hil.analysis.stats import histogram
from hil.analysis.timing import ControllerTiming, PlantTiming
from hil.types import Trace


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def timing_histograms(t: ControllerTiming, path: Path, bins: int = 60) -> Path:
    series = [(t.wake_error, t.wake_error_ns), (t.interval_error, t.interval_error_ns),
              (t.latency, t.latency_ns), (t.compute, t.compute_ns)]
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5))
    for ax, (d, v) in zip(axes.ravel(), series, strict=True):
        if not d.n:  # e.g. the wake-up error of a lock-step run: there is no schedule
            ax.set_title(d.name, fontsize=10)
            ax.text(0.5, 0.5, f"no samples ({t.mode})", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_axis_off()
            continue
        counts, edges = histogram(np.asarray(v) * 1e-3, bins)
        ax.stairs(counts, edges, fill=True, alpha=0.7)
        ax.set_yscale("log" if counts.max(initial=0) > 0 else "linear")
        ax.set_title(d.name, fontsize=10)
        ax.set_xlabel("us (range to p99.9; above it in the last bin)")
        ax.set_ylabel("cycles")
        if d.n:
            for val, lab, ls in ((d.median, "median", "-"), (d.p99, "p99", "--")):
                ax.axvline(val, color="k", ls=ls, lw=0.8, label=f"{lab} {val:.1f}")
            ax.legend(fontsize=8)
    fig.suptitle(f"controller timing ({t.mode}, {t.n_cycles} cycles, period {t.period_ns / 1e3:.0f} us)")
    return _save(fig, path)


def timing_series(t: ControllerTiming, path: Path, plant: PlantTiming | None = None) -> Path:
    rows = 3 if plant is not None and plant.n_cycles else 2
    fig, axes = plt.subplots(rows, 1, figsize=(10, 2.6 * rows), sharex=False)
    axes[0].plot(t.latency_cycle, t.latency_ns * 1e-3, lw=0.6)
    axes[0].set_ylabel("SYNC -> feedback [us]")
    axes[1].plot(t.cycle, t.compute_ns * 1e-3, lw=0.6, color="tab:orange")
    axes[1].set_ylabel("compute [us]")
    axes[1].set_xlabel("control cycle")
    if rows == 3 and plant is not None:
        axes[2].plot(plant.fmu_step_ns * 1e-3, lw=0.6, color="tab:green")
        axes[2].set_ylabel("plant FMU step [us]")
        axes[2].set_xlabel("plant cycle")
    for ax in axes:
        ax.grid(alpha=0.3)
    return _save(fig, path)


def bus_time(loads: Sequence[BusLoadStats], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(10, 3.5))
    period_us = loads[0].period_ns / 1e3 if loads else 1000.0
    t0 = min((int(b.cycle_start_ns[0]) for b in loads if b.cycle_start_ns.size), default=0)
    for b in loads:
        if b.cycle_time_ns.size and b.time_per_cycle_median_ns is not None:
            x = (b.cycle_start_ns - t0) * 1e-9
            line = ax.plot(x, b.cycle_time_ns * 1e-3, lw=0.7, label=f"{b.bus} recorded")[0]
            if b.layout_cycle_time_ns is not None:
                ax.axhline(b.layout_cycle_time_ns / 1e3, color=line.get_color(), ls="--", lw=0.8,
                           label=f"{b.bus} layout {b.layout_cycle_time_ns / 1e3:.1f} us")
    ax.axhline(period_us, color="r", lw=1.0, label=f"period {period_us:.0f} us")
    ax.set_xlabel("time since first cycle [s] (recording process's clock)")
    ax.set_ylabel("bus time per cycle [us]")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def control_signals(tr: Trace, path: Path, *, normal: Sequence[float], side: int,
                    desired_force_n: float, band_n: float, truth: Trace | None = None) -> Path:
    """Force, penetration and torques as the controller saw them; `truth` (the plant's
    file): its contact force and penetration drawn beside them."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    f = contact_force_n(tr, normal, side)
    axes[0].plot(tr.t_s, f, lw=0.7, label="F measured (controller's F/T)")
    if truth is not None:
        axes[0].plot(truth.t_s, contact_force_n(truth, normal, side), lw=0.7, ls="--",
                     label="F true (plant)")
        axes[1].plot(truth.t_s, truth.penetration_m * 1e3, lw=0.7, ls="--",
                     label="penetration d true (plant)")
    axes[0].axhline(desired_force_n, color="k", lw=0.8, label="F_d")
    axes[0].axhspan(desired_force_n - band_n, desired_force_n + band_n, color="k", alpha=0.1,
                    label=f"settling band +-{band_n:.2f} N")
    axes[0].set_ylabel("contact force [N]")
    axes[0].legend(fontsize=8)
    axes[1].plot(tr.t_s, tr.penetration_m * 1e3, lw=0.8, label="penetration d measured (X vs x_e)")
    axes[1].set_ylabel("penetration [mm]")
    axes[1].legend(fontsize=8)
    for j in range(3):
        axes[2].plot(tr.t_s, tr.tau_applied_nm[:, j], lw=0.7, label=f"joint {j + 1}")
    axes[2].set_ylabel("commanded torque [N.m]")
    axes[2].set_xlabel("t [s]")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    return _save(fig, path)
