"""One report of a recording: what `hil report` prints, writes as JSON and shows as HTML.

`build_report(path)` reads the recording leniently (a truncated or damaged file gives
what is readable, and the report says where it breaks), then computes the controller's
timing, the plant's timing (its own file, or `plant_path`, if present), the bus load of
every bus from the frames, and the control metrics from the controller's signals. A
section that cannot be computed (a plant-only file has no control cycles, a recording
without internals has no F_e_W) carries the reason instead of failing the whole report.
"""

from __future__ import annotations

__all__ = ["Report", "build_report", "report_json", "text_summary", "write_report"]

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis.busload import bus_loads
from hil.analysis.context import run_info
from hil.analysis.control import (
    control_metrics,
    read_control_signals,
    trace_from_signals,
    true_trace,
)
from hil.analysis.metrics import RunMetrics
from hil.analysis.report_model import (
    BUS_HEAD,
    TIMING_HEAD,
    Report,
    _table,
    bus_rows,
    metric_head,
    metric_rows,
    round_trip_split,
    timing_rows,
)
from hil.analysis.timing import (
    PlantTiming,
    controller_timing,
    is_feedback_id,
    plant_timing,
)
from hil.errors import HilError
from hil.model import load_arm
from hil.recording.reader import ReadReport, open_recording
from hil.sensors import SensorSuite
from hil.types import Trace

log = logging.getLogger(__name__)

Progress = Callable[[str], None]


def _plant_sibling(path: Path) -> Path | None:
    if path.name == "controller.mcap":
        p = path.with_name("plant.mcap")
        if p.is_file():
            return p
    return None


# long function: one section after the other, each with its own fallback reason.
def build_report(path: str | Path, *, plant_path: str | Path | None = None, find_plant: bool = True,
                 controller: str | None = None, progress: Progress | None = None) -> Report:
    t_start = time.perf_counter()
    say = progress or (lambda _msg: None)
    path = Path(path)
    say(f"reading {path}")
    rec = open_recording(path)
    info = run_info(rec)
    notes: list[str] = []
    period = info.period_ns
    if period is None:
        period = 1_000_000
        notes.append("no period in the metadata: assuming 1 ms")
    say("timing")
    cycles = list(rec.controller_cycles())
    ct = controller_timing(cycles, period, info.mode) if cycles else None
    pt: PlantTiming | None = None
    pcycles = list(rec.plant_cycles())
    plant_read: ReadReport | None = None
    prec = rec  # the recording that holds the plant's cycles and frames
    pp = Path(plant_path) if plant_path is not None else (_plant_sibling(path) if find_plant else None)
    if pp is not None and not pcycles:
        say(f"reading {pp}")
        prec = open_recording(pp)
        pcycles = list(prec.plant_cycles())
    if pcycles:
        say("plant turnaround")
        fb_tx = [f.mono_ns for f in prec.iter_frames(direction="tx", process="plant")
                 if is_feedback_id(f.msg.arbitration_id)]
        pt = plant_timing(pcycles, fb_tx)
    say("bus load")
    # Control window: from cycle 0's wake-up to the last cycle's feedback (its SYNC goes out
    # after its wake-up); the enable sequence before and the disable after stay out.
    window = None
    if len(cycles) > 1:
        last = cycles[-1]
        hi = last.feedback_complete_ns or last.actual_wake_ns + period
        window = (cycles[0].actual_wake_ns, hi)
    loads = tuple(bus_loads(rec, info.layout, period, window))
    if info.layout is None:
        notes.append(f"layout {info.layout_name or '(none)'} unknown here: bus time not computed, "
                     "frame counts only")
    say("control metrics")
    metrics: RunMetrics | None = None
    metrics_true: RunMetrics | None = None
    trace: Trace | None = None
    trace_true: Trace | None = None
    kind = controller or info.controller or "?"
    if info.scenario is None:
        m_note = "no scenario in the metadata: no control metrics"
    elif not cycles:
        m_note = f"not a controller recording (process {info.process or '?'}): no control metrics"
    else:
        try:
            sig = read_control_signals(rec)
            sensors = SensorSuite.from_config(info.scenario.sensors, load_arm())
            trace = trace_from_signals(sig, info.scenario, sensors)
            metrics = control_metrics(trace, info.scenario, kind)
            m_note = (f"measured: from the controller's own signals, the F/T sensor's force (world "
                      f"axes F_e_W) and the tool point X against the scenario's surface; force "
                      f"settling = {metrics.settling_definition}")
            if prec is not rec:
                say("control metrics from the plant's truth")
                got = true_trace(trace, prec, info.scenario)
                if got is not None:
                    trace_true = got[0]
                    metrics_true = control_metrics(got[0], info.scenario, kind, measured=False)
                    m_note += (f". true: the plant's {got[1]} from {pp}, settling = "
                               f"{metrics_true.settling_definition}")
        except HilError as exc:
            m_note = f"control metrics not computed: {exc}"
    events = tuple(rec.events())
    stats = rec.recorder_stats()
    dropped = stats[-1].dropped if stats else 0
    if dropped:
        notes.append(f"the recorder dropped {dropped} records (queue overflow): gaps are real losses")
    if ct is not None and ct.gaps:
        notes.append(f"{len(ct.gaps)} gap(s) in the cycle records, first after cycle {ct.gaps[0][0]} "
                     f"({ct.gaps[0][1]} missing)")
    # Last, after every pass: a finished file's damaged chunk shows only when it is read.
    head = []
    if not rec.report.complete:
        head.append(f"recording is incomplete: {rec.report.describe()}; the report covers the readable part")
    if prec is not rec:
        plant_read = prec.report  # read last: a damaged chunk found while reading updates it
        if not prec.report.complete:
            head.append(f"plant recording is incomplete: {prec.report.describe()}")
    notes[:0] = head
    return Report(str(path), rec.report, info, ct, str(pp) if pp is not None and pt else None,
                  plant_read, pt, loads, metrics, m_note, events, dropped, tuple(notes),
                  time.perf_counter() - t_start, trace, metrics_true, trace_true)


# ----------------------------------------------------------------------------- output


# Events that record a fault: injected by a plan, or found on the bus (a stranger's frames).
FAULT_EVENT_KINDS = ("fault_injected", "stranger_frames", "unexpected_frame")
MAX_FAULT_LINES = 20


def stop_line(r: Report) -> str:
    """Why the run ended, from its events: the safe stop or error that stopped it, or the end."""
    stops = [e for e in r.events if e.kind == "safe_stop"] or \
        [e for e in r.events if e.level in ("error", "fatal")]
    if stops:
        return f"run stopped: {stops[0].kind}: {stops[0].message}"
    if r.truncated:
        return "run stopped: the recording ends early (the process was killed?)"
    return "run ended: no safe stop or error recorded"


def text_summary(r: Report) -> str:
    i = r.info
    out = [f"recording  {r.path}  ({i.process or 'process ?'}, scenario {i.scenario_name or '?'}, "
           f"controller {r.metrics.controller if r.metrics else (i.controller or '?')}, layout "
           f"{i.layout_name or '?'}, transport {i.transport or '?'})"]
    if r.truncated:
        out.append(f"TRUNCATED: {r.read.describe()}")
    if r.controller is not None:
        c = r.controller
        out.append(f"cycles {c.n_cycles} ({c.first_cycle}..{c.last_cycle}), mode {c.mode}, period "
                   f"{c.period_ns / 1e3:.0f} us; overruns {c.overrun_cycles}, cycles without complete "
                   f"feedback {c.missing_feedback_cycles}, missing frames {c.missing_frames}, late "
                   f"frames {c.late_frames}, cycle gaps {len(c.gaps)}")
    rows = timing_rows(r)
    if rows:
        out += ["", *_table(TIMING_HEAD, rows)]
    split = round_trip_split(r)
    if split:
        out.append(split)
    if r.buses:
        out += ["", *_table(BUS_HEAD, bus_rows(r))]
    mr = metric_rows(r)
    out.append("")
    if mr:
        out += _table(metric_head(r), mr)
        out.append(f"({r.metrics_note})")
    else:
        out.append(r.metrics_note)
    errs = [e for e in r.events if e.level in ("error", "fatal")]
    if errs:
        out.append(f"events: {len(r.events)} ({len(errs)} errors), first error: {errs[0].kind}: {errs[0].message}")
    out.append(stop_line(r))
    faults = [e for e in r.events if e.kind in FAULT_EVENT_KINDS]
    if faults:
        kinds: dict[str, int] = {}
        for e in faults:
            kinds[e.kind] = kinds.get(e.kind, 0) + e.count
        out.append("fault events: " + ", ".join(f"{k} {n}" for k, n in kinds.items()))
        out += [f"  {e.process} {e.kind}: {e.message}" for e in faults[:MAX_FAULT_LINES]]
        if len(faults) > MAX_FAULT_LINES:
            out.append(f"  ... {len(faults) - MAX_FAULT_LINES} more in report.json")
    out += [f"note: {n}" for n in r.notes]
    return "\n".join(out)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return None  # raw series stay in the plots
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, np.integer | np.floating):
        return v.item()
    return v


def report_json(r: Report) -> dict[str, Any]:
    """Machine-readable summary (no raw series)."""
    def strip(obj: Any) -> Any:
        d = asdict(obj)
        return _jsonable({k: v for k, v in d.items() if not isinstance(v, np.ndarray)})

    i = r.info
    return {
        "recording": r.path,
        "read": {"complete": r.read.complete, "describe": r.read.describe(),
                 "readable_until": r.read.readable_until, "file_size": r.read.file_size},
        "run": {"process": i.process, "scenario": i.scenario_name, "layout": i.layout_name,
                "transport": i.transport, "period_ns": i.period_ns, "controller": i.controller,
                "overrides": list(i.overrides)},
        "controller_timing": strip(r.controller) if r.controller else None,
        "plant_timing": strip(r.plant) if r.plant else None,
        "buses": [strip(b) for b in r.buses],
        "metrics": _jsonable(asdict(r.metrics)) if r.metrics else None,
        "metrics_true": _jsonable(asdict(r.metrics_true)) if r.metrics_true else None,
        "metrics_note": r.metrics_note,
        "events": [_jsonable(asdict(e)) for e in r.events],
        "dropped_records": r.dropped_records,
        "notes": list(r.notes),
        "elapsed_s": r.elapsed_s,
    }


def write_report(r: Report, out_dir: str | Path, *, plots: bool = True,
                 progress: Progress | None = None) -> list[Path]:
    """PNG plots, report.json and report.html into `out_dir`; returns the files written."""
    from hil.analysis import html
    from hil.analysis import plots as P

    say = progress or (lambda _msg: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    images: list[tuple[str, Path]] = []
    if plots:
        say("plots")
        if r.controller is not None and r.controller.n_cycles:
            images.append(("Timing histograms", P.timing_histograms(r.controller, out / "timing_hist.png")))
            images.append(("Timing per cycle", P.timing_series(r.controller, out / "timing_series.png", r.plant)))
        if any(b.cycle_time_ns.size and b.time_per_cycle_median_ns is not None for b in r.buses):
            images.append(("Bus time per cycle", P.bus_time(r.buses, out / "bus_time.png")))
        if r.trace is not None and r.metrics is not None and r.info.scenario is not None:
            env = r.info.scenario.environment
            images.append(("Control signals", P.control_signals(
                r.trace, out / "control.png", normal=env.normal, side=env.material_side,
                desired_force_n=r.metrics.desired_force_n, band_n=r.metrics.band_n,
                truth=r.trace_true)))
    js = out / "report.json"
    js.write_text(json.dumps(report_json(r), indent=1))
    page = out / "report.html"
    page.write_text(html.render(r, [(title, p.name) for title, p in images]))
    return [p for _t, p in images] + [js, page]
