"""`summary.md` of a sweep: per study, point and controller, the seed medians of the headline
metrics (force settling of the slowest segment, steady force error, peak contact force,
saturation time, force RMS error) and how many runs diverged or failed. It is the table
docs/robustness.md quotes; the full numbers are in results.parquet.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from hil.sweep.spec import Plan

COLUMNS = (("settle_force_s", "F settling [s]"), ("steady_force_error_n", "steady F err [N]"),
           ("peak_force_n", "peak F [N]"), ("saturation_time_s", "saturated [s]"),
           ("force_rms_error_n", "F RMS err [N]"), ("peak_tau_max_nm", "peak tau [N.m]"))


def _median(vals: list[float]) -> str:
    if not vals:
        return "-"
    m = float(np.median(np.array(vals)))
    if m == math.inf:
        return "never"
    spread = (max(vals) - min(vals)) if all(math.isfinite(v) for v in vals) else math.inf
    s = f"{m:.3g}"
    return s if len(vals) == 1 or spread < 5e-4 * max(1.0, abs(m)) else f"{s} ({min(vals):.3g}..{max(vals):.3g})" \
        if math.isfinite(spread) else f"{s} (some never)"


def summary_markdown(rows: Sequence[dict[str, Any]], plan: Plan) -> str:
    out = [f"# hil sweep summary: {plan.spec.name}", "",
           "Medians over the noise seeds (min..max when they differ by more than 0.05 %); "
           "'never' = the slowest segment never settled in the force band for most seeds.", ""]
    for st in plan.spec.studies:
        keys = [p.key for p in st.parameters]
        srows = [r for r in rows if r["study"] == st.name]
        if not srows:
            continue
        out += [f"## study {st.name}", "",
                "| scenario | " + " | ".join(keys) + (" | " if keys else "") + "controller | runs | "
                + " | ".join(label for _, label in COLUMNS) + " | diverged | failed |",
                "|" + "---|" * (len(keys) + 5 + len(COLUMNS))]
        groups: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
        for r in srows:
            groups[(r["scenario"], *(r.get(k) for k in keys), r["controller"])].append(r)
        for g, rs in sorted(groups.items(), key=lambda kv: tuple(str(x) if not isinstance(x, float) else f"{x:020.6f}"
                                                                 for x in kv[0])):
            ok = [r for r in rs if r["status"] != "failed"]
            cells = [_median([float(r[c]) for r in ok if r.get(c) is not None and not math.isnan(float(r[c]))])
                     for c, _ in COLUMNS]
            vals = [f"{v:g}" if isinstance(v, float) else str(v) for v in g]
            out.append("| " + " | ".join(vals) + f" | {len(rs)} | " + " | ".join(cells)
                       + f" | {sum(r['status'] == 'diverged' for r in rs)} | {sum(r['status'] == 'failed' for r in rs)} |")
        out.append("")
    return "\n".join(out)
