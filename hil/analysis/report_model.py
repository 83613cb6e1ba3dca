"""The report of a recording as data (`Report`) and its tables as rows of text, shared by
the text summary (`hil.analysis.report`) and the HTML page (`hil.analysis.html`), so the
page does not import the module that writes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.analysis.busload import BusLoadStats
from hil.analysis.context import RunInfo
from hil.analysis.metrics import RunMetrics
from hil.analysis.timing import ControllerTiming, PlantTiming
from hil.recording import schemas as S
from hil.recording.reader import ReadReport
from hil.types import Trace


@dataclass(frozen=True)
class Report:
    path: str
    read: ReadReport
    info: RunInfo
    controller: ControllerTiming | None
    plant_path: str | None
    plant_read: ReadReport | None
    plant: PlantTiming | None
    buses: tuple[BusLoadStats, ...]
    metrics: RunMetrics | None
    metrics_note: str  # why metrics are missing, or what they are computed from
    events: tuple[S.Event, ...]
    dropped_records: int  # recorder queue overflow, from the last RecorderStats
    notes: tuple[str, ...]
    elapsed_s: float
    trace: Trace | None = field(default=None, repr=False)
    metrics_true: RunMetrics | None = None  # the same from the plant's truth, if its file is here
    trace_true: Trace | None = field(default=None, repr=False)

    @property
    def truncated(self) -> bool:
        return not self.read.complete



def _table(head: tuple[str, ...], rows: list[tuple[str, ...]]) -> list[str]:
    w = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:{'<' if i == 0 else '>'}{n}}}" for i, n in enumerate(w))
    return [fmt.format(*head), *(fmt.format(*r) for r in rows)]


TIMING_HEAD = ("[us]", "n", "median", "p99", "p99.9", "max")
BUS_HEAD = ("bus", "frames/cycle", "layout", "time/cycle [us]", "layout [us]", "load",
            "max/period [us]", "max load")


def round_trip_split(r: Report) -> str | None:
    """Where the median round trip goes: the plant's turnaround and the rest (transport both
    ways and the controller's receive path); each measured on one process's own clock."""
    if r.controller is None or r.plant is None or not r.plant.turnaround.n \
            or not r.controller.latency.n:
        return None
    lat, turn = r.controller.latency.median, r.plant.turnaround.median
    return (f"round trip split (medians): SYNC -> feedback {lat:.0f} us = plant turnaround "
            f"{turn:.0f} us (FMU step {r.plant.fmu_step.median:.0f} us) + transport both ways, "
            f"with each side's send and receive, {lat - turn:.0f} us")


def timing_rows(r: Report) -> list[tuple[str, ...]]:
    rows: list[tuple[str, ...]] = []
    if r.controller is not None:
        rows += [d.row() for d in r.controller.distributions()]
    if r.plant is not None:
        rows += [r.plant.sync_interval.row(), r.plant.fmu_step.row()]
        if r.plant.turnaround.n:
            rows.append(r.plant.turnaround.row())
    return rows


def bus_rows(r: Report) -> list[tuple[str, ...]]:
    def us(v: float | None) -> str:
        return "-" if v is None else f"{v / 1e3:.1f}"

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f} %"

    return [(b.bus, f"{b.frames_per_cycle_median:g} ({b.frames_per_cycle_min}-{b.frames_per_cycle_max})",
             "-" if b.layout_frames_per_cycle is None else str(b.layout_frames_per_cycle),
             us(b.time_per_cycle_median_ns), us(b.layout_cycle_time_ns), pct(b.load_median),
             us(b.time_per_period_max_ns), pct(b.load_max)) for b in r.buses]


def _metric_values(m: RunMetrics) -> list[str]:
    def t(v: float | None) -> str:
        return "never" if v is None else f"{v:.3f} s"

    return [
        " / ".join(t(s.settle_force_s) for s in m.segments),
        " / ".join(t(s.settle_pen_s) for s in m.segments),
        f"{m.max_overshoot_mm:.3f} mm",
        f"{m.force_rms_error_n:.4f} N",
        f"{m.force_peak_error_n:.3f} N",
        f"{m.steady_force_error_n:+.4f} N (band +-{m.band_n:.2f} N)",
        " ".join(f"{v:.1f}" for v in m.peak_tau_nm) + " N.m",
        f"{m.saturation_time_s:.3f} s",
    ]


METRIC_NAMES = ("force settling per segment", "penetration settling", "overshoot", "force RMS error",
                "force peak error", "steady-state force error", "peak |tau| j1..j6", "saturated")


def metric_head(r: Report) -> tuple[str, ...]:
    """Column heads of `metric_rows`: the signal each column's numbers come from."""
    return ("control metric", "measured (controller)") + (("true (plant)",) if r.metrics_true else ())


def metric_rows(r: Report) -> list[tuple[str, ...]]:
    """One row per metric: its value on the measured signals and, if the plant file was
    there, on the truth. Torques and saturation are the commands in both columns."""
    m = r.metrics
    if m is None:
        return []
    cols = [_metric_values(m)] + ([_metric_values(r.metrics_true)] if r.metrics_true else [])
    return [(name, *(c[i] for c in cols)) for i, name in enumerate(METRIC_NAMES)]
