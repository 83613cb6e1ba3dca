"""The report as one self-contained HTML page (tables inline, PNGs beside it by name)."""

from __future__ import annotations

import html as _h
from collections.abc import Sequence

from hil.analysis.report_model import (
    BUS_HEAD,
    TIMING_HEAD,
    Report,
    bus_rows,
    metric_head,
    metric_rows,
    round_trip_split,
    timing_rows,
)

_STYLE = """body{font-family:sans-serif;max-width:1100px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:2px 8px}
td{text-align:right}td:first-child{text-align:left}th{background:#eee}
.warn{background:#fee;border:1px solid #c66;padding:.4em}.note{color:#555}img{max-width:100%}"""


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    th = "".join(f"<th>{_h.escape(h)}</th>" for h in head)
    trs = "".join("<tr>" + "".join(f"<td>{_h.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{trs}</table>"


def render(r: Report, images: Sequence[tuple[str, str]]) -> str:
    i = r.info
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>hil report: "
             f"{_h.escape(r.path)}</title><style>{_STYLE}</style></head><body>",
             f"<h1>Recording report</h1><p><code>{_h.escape(r.path)}</code></p>"]
    parts.append(_table(("", ""), [
        ("process", i.process or "?"), ("scenario", i.scenario_name or "?"),
        ("controller", r.metrics.controller if r.metrics else (i.controller or "?")),
        ("layout", i.layout_name or "?"), ("transport", i.transport or "?"),
        ("period", f"{i.period_ns / 1e3:.0f} us" if i.period_ns else "?"),
        ("overrides", " ".join(i.overrides) or "-"), ("file", r.read.describe()),
    ]))
    if r.truncated:
        parts.append(f"<p class='warn'>Truncated or damaged: {_h.escape(r.read.describe())}. "
                     "Everything below is from the readable part.</p>")
    for n in r.notes:
        parts.append(f"<p class='note'>{_h.escape(n)}</p>")
    if r.controller is not None:
        c = r.controller
        parts.append("<h2>Timing</h2>")
        parts.append(_table(("cycles", "mode", "overruns", "no complete feedback", "missing frames",
                             "late frames", "cycle gaps"),
                            [(str(c.n_cycles), c.mode, str(c.overrun_cycles), str(c.missing_feedback_cycles),
                              str(c.missing_frames), str(c.late_frames), str(len(c.gaps)))]))
    rows = timing_rows(r)
    if rows:
        parts.append(_table(TIMING_HEAD, rows))
    split = round_trip_split(r)
    if split:
        parts.append(f"<p>{_h.escape(split)}</p>")
    if r.buses:
        parts.append("<h2>Bus load</h2><p>Sum of worst-case frame times per cycle (stuffing "
                     "included) over the period, from the recorded frames; 'layout' is what the "
                     "layout file computes.</p>")
        parts.append(_table(BUS_HEAD, bus_rows(r)))
    parts.append("<h2>Control metrics</h2>")
    mr = metric_rows(r)
    if mr:
        parts.append(_table(metric_head(r), mr))
    parts.append(f"<p class='note'>{_h.escape(r.metrics_note)}</p>")
    if r.events:
        parts.append("<h2>Events</h2>")
        parts.append(_table(("process", "level", "kind", "message", "count"),
                            [(e.process, e.level, e.kind, e.message, str(e.count)) for e in r.events[:200]]))
    for title, name in images:
        parts.append(f"<h2>{_h.escape(title)}</h2><img src='{_h.escape(name)}' alt='{_h.escape(title)}'>")
    parts.append(f"<p class='note'>report computed in {r.elapsed_s:.2f} s</p></body></html>")
    return "\n".join(parts)
