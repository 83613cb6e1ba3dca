"""Plots of a sweep's table: metric vs one parameter per controller, heat maps for two.

Per study and scenario:
- one varying parameter: for each metric, the median over the noise seeds (and fault
  plans) per controller as a line, the seeds' min..max as a shaded band; a value that
  never settled (inf) is drawn at the top edge as an "x", a diverged run as an open circle;
- two varying parameters: for each metric, a heat map per controller of the seed median
  (a grid; a cell without a finite value is grey, labelled "never" or "n/a" in black), or
  a scatter coloured by the metric (random / Latin-hypercube samples; a point that never
  settled is a red "x", one without a value a dark "x", both named in the legend);
- more than two: no plot (the table has it all), said so in the index.
One PNG per plot in `plots/`, and `index.html` beside the table listing them with the run
counts per status. Failed runs have no metrics and appear only in the counts; a study
whose runs all failed gets no section, only a mention at the end of the index.
"""

from __future__ import annotations

import html
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.sweep.spec import Plan, StudySpec

# (column, label, absolute value?)
METRICS: tuple[tuple[str, str, bool], ...] = (
    ("settle_force_s", "force settling, slowest segment [s]", False),
    ("steady_force_error_n", "|steady-state force error| [N]", True),
    ("peak_force_n", "peak contact force [N]", False),
    ("saturation_time_s", "time any drive saturated [s]", False),
    ("force_rms_error_n", "force RMS error [N]", False),
    ("peak_tau_max_nm", "peak joint torque (any joint) [N.m]", False),
)
COLORS = {"iftc": "tab:blue", "ic": "tab:orange", "avic": "tab:green"}


def _varying(st: StudySpec, rows: Sequence[dict[str, Any]]) -> list[str]:
    out = []
    for p in st.parameters:
        vals = {r[p.key] for r in rows if r.get(p.key) is not None}
        if len(vals) > 1:
            out.append(p.key)
    return out


def _is_log(st: StudySpec, key: str) -> bool:
    p = next(p for p in st.parameters if p.key == key)
    return p.kind == "log" or (p.kind == "sample" and p.scale == "log")


def _value(r: dict[str, Any], col: str, absolute: bool) -> float:
    v = r.get(col)
    if v is None or r["status"] == "failed":
        return math.nan
    v = float(v)
    return abs(v) if absolute else v


def _has_values(rows: Sequence[dict[str, Any]]) -> bool:
    """Whether any run of these rows has metrics (a failed run has none)."""
    return any(r["status"] != "failed" for r in rows)


def _line_plot(path: Path, st: StudySpec, scen: str, key: str, rows: Sequence[dict[str, Any]],
               col: str, label: str, absolute: bool) -> bool:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    drew = _draw_line(ax, st, scen, key, rows, col, label, absolute)
    if drew:
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return drew


def _draw_line(ax: Any, st: StudySpec, scen: str, key: str, rows: Sequence[dict[str, Any]],
               col: str, label: str, absolute: bool, small: bool = False) -> bool:
    by: dict[str, dict[float, list[tuple[float, bool]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        v = _value(r, col, absolute)
        if r.get(key) is None or math.isnan(v):
            continue
        by[r["controller"]][float(r[key])].append((v, r["status"] == "diverged"))
    if not by:
        return False
    finite = [v for d in by.values() for pts in d.values() for v, _ in pts if math.isfinite(v)]
    top = (max(finite) if finite else 1.0) * 1.15 or 1.0
    for ctrl, d in sorted(by.items()):
        xs = sorted(d)
        c = COLORS.get(ctrl)
        med, lo, hi = [], [], []
        for x in xs:
            vals = np.array([v for v, _ in d[x]])
            capped = np.where(np.isfinite(vals), vals, top)
            m = float(np.median(vals))  # inf when most seeds never settled: no line there
            med.append(m if math.isfinite(m) else math.nan)
            lo.append(float(capped.min()))
            hi.append(float(capped.max()))
            nev = [x for v, _ in d[x] if not math.isfinite(v)]
            if nev:
                ax.plot([x], [top], "x", color=c, ms=8)
            div = [capped[i] for i, (_, dv) in enumerate(d[x]) if dv]
            if div:
                ax.plot([x] * len(div), div, "o", mfc="none", color=c, ms=8)
        ax.plot(xs, med, "-o", color=c, label=ctrl.upper(), ms=4)
        ax.fill_between(xs, lo, hi, color=c, alpha=0.2)
    if _is_log(st, key):
        ax.set_xscale("log")
    xs_all = sorted({x for d in by.values() for x in d})
    if len(xs_all) <= 12:  # tick the swept values themselves, not the log decades
        ax.set_xticks(xs_all, [f"{x:.4g}" for x in xs_all])
        ax.minorticks_off()
    pos = [v for v in finite if v > 0.0]
    if col.endswith("error_n") and len(pos) == len(finite) and pos and min(pos) < max(pos) / 300.0 and not any(not math.isfinite(v) for d in by.values()
                                                        for pts in d.values() for v, _ in pts):
        # Errors spanning decades (IFTC's mN beside IC's 10 N): a log axis shows both.
        ax.set_yscale("log")
        ax.set_ylim(bottom=min(pos) / 2.0, top=max(pos) * 2.0)
    else:
        ax.set_ylim(bottom=0.0, top=top * 1.08)  # every plotted metric is >= 0
    ax.set_xlabel(key)
    ax.set_ylabel(label)
    n_seeds = max(len(pts) for d in by.values() for pts in d.values())
    ax.set_title(f"{scen}, study {st.name}: median of {n_seeds} run(s), band = min..max", fontsize=9)
    if any(not math.isfinite(v) for d in by.values() for pts in d.values() for v, _ in pts):
        ax.axhline(top, color="0.6", lw=0.6, ls=":")
        ax.text(ax.get_xlim()[0], top, " x = never settled", va="bottom", fontsize=7, color="0.3")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6 if small else 8)
    if small:
        ax.set_title(f"{st.name}: {label}", fontsize=8)
        ax.set_ylabel("")
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_size(7)
    return True


def overview_png(path: Path, rows: Sequence[dict[str, Any]], plan: Plan, scen: str,
                 metrics: Sequence[str] = ("settle_force_s", "steady_force_error_n", "peak_force_n",
                                           "saturation_time_s")) -> bool:
    """One figure for one scenario: a row per one-parameter study, a column per metric."""
    import matplotlib.pyplot as plt

    studies = []
    for st in plan.spec.studies:
        rs = [r for r in rows if r["study"] == st.name and r["scenario"] == scen]
        keys = _varying(st, rs)
        if len(keys) == 1 and _has_values(rs):
            studies.append((st, keys[0], rs))
    if not studies:
        return False
    meta = {c: (label, absolute) for c, label, absolute in METRICS}
    fig, axes = plt.subplots(len(studies), len(metrics), figsize=(3.6 * len(metrics), 2.9 * len(studies)),
                             squeeze=False)
    for i, (st, key, rs) in enumerate(studies):
        for j, col in enumerate(metrics):
            label, absolute = meta[col]
            _draw_line(axes[i][j], st, scen, key, rs, col, label, absolute, small=True)
    n_seeds = len({r["seed"] for r in rows})
    fig.suptitle(f"{scen}: median over {n_seeds} noise seed(s), band = min..max, x = never settled, "
                 "o = diverged", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


BAD_COLOR = "0.72"  # a heat-map cell with no finite value (never settled, or no value)
NEVER_MARK = {"marker": "x", "color": "red", "s": 46, "linewidths": 1.6, "zorder": 3}
NOVALUE_MARK = {"marker": "x", "color": "0.25", "s": 36, "linewidths": 1.2, "zorder": 3}


def scatter_parts(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Masks of a scatter's points: finite (coloured by the metric), never settled (inf: a red
    x), no value (NaN: failed or diverged; a dark x)."""
    v = np.asarray(values, dtype=float)
    return np.isfinite(v), np.isinf(v), np.isnan(v)


def _draw_scatter(fig: Any, ax: Any, arr: np.ndarray) -> None:
    fin, never, none = scatter_parts(arr[:, 2])
    if fin.any():
        sc = ax.scatter(arr[fin, 0], arr[fin, 1], c=arr[fin, 2], s=40)
        fig.colorbar(sc, ax=ax, shrink=0.8)
    if never.any():
        ax.scatter(arr[never, 0], arr[never, 1], label=f"never settled ({int(never.sum())})", **NEVER_MARK)
    if none.any():
        ax.scatter(arr[none, 0], arr[none, 1], label=f"no value: failed / diverged ({int(none.sum())})",
                   **NOVALUE_MARK)
    if never.any() or none.any():
        ax.legend(fontsize=6, loc="best")


def _cell_label(v: float, had_rows: bool) -> str:
    if v == math.inf:
        return "never"
    if np.isnan(v):
        return "n/a" if had_rows else ""
    return f"{v:.3g}"


def heat_figure(st: StudySpec, scen: str, keys: Sequence[str], rows: Sequence[dict[str, Any]],
                col: str, label: str, absolute: bool) -> tuple[Any, bool]:
    """The figure of `_heat_plot`, unsaved (the caller closes it): a grid as a heat map whose
    cells without a finite value are grey and labelled in black ("never" = never settled,
    "n/a" = no value), or samples as a scatter with the non-finite points marked."""
    import matplotlib.pyplot as plt

    kx, ky = keys
    ctrls = sorted({r["controller"] for r in rows})
    sampled = any(p.kind == "sample" for p in st.parameters if p.key in keys)
    fig, axes = plt.subplots(1, len(ctrls), figsize=(4.2 * len(ctrls), 3.8), squeeze=False)
    drew = False
    for ax, ctrl in zip(axes[0], ctrls, strict=True):
        pts = [(float(r[kx]), float(r[ky]), _value(r, col, absolute)) for r in rows
               if r["controller"] == ctrl and r.get(kx) is not None and r.get(ky) is not None]
        if not pts:
            continue
        if sampled:
            _draw_scatter(fig, ax, np.array(pts))
            if _is_log(st, kx):
                ax.set_xscale("log")
            if _is_log(st, ky):
                ax.set_yscale("log")
        else:
            xs, ys = sorted({p[0] for p in pts}), sorted({p[1] for p in pts})
            grid = np.full((len(ys), len(xs)), np.nan)
            cells: dict[tuple[int, int], list[float]] = defaultdict(list)
            for x, y, v in pts:
                cells[(ys.index(y), xs.index(x))].append(v)
            for (i, j), vs in cells.items():
                arr_v = np.array(vs)
                arr_v = arr_v[~np.isnan(arr_v)]
                grid[i, j] = float(np.median(arr_v)) if arr_v.size else np.nan
            cmap = plt.get_cmap("viridis").with_extremes(bad=BAD_COLOR)
            shown = np.ma.masked_invalid(grid)
            im = ax.imshow(shown, origin="lower", aspect="auto", cmap=cmap)
            fig.colorbar(im, ax=ax, shrink=0.8)
            norm = im.norm
            for (i, j), v in np.ndenumerate(grid):
                # Black on the grey of a bad cell and on viridis' light end, white elsewhere.
                light = not math.isfinite(v) or (norm.vmax > norm.vmin and float(norm(v)) > 0.6)
                ax.text(j, i, _cell_label(v, (i, j) in cells), ha="center", va="center", fontsize=7,
                        color="k" if light else "w")
            ax.set_xticks(range(len(xs)), [f"{x:.3g}" for x in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [f"{y:.3g}" for y in ys], fontsize=7)
        ax.set_xlabel(kx, fontsize=8)
        ax.set_ylabel(ky, fontsize=8)
        ax.set_title(f"{ctrl.upper()}: {label}", fontsize=8)
        drew = True
    fig.suptitle(f"{scen}, study {st.name} (median over seeds)", fontsize=9)
    fig.tight_layout()
    return fig, drew


def _heat_plot(path: Path, st: StudySpec, scen: str, keys: Sequence[str], rows: Sequence[dict[str, Any]],
               col: str, label: str, absolute: bool) -> bool:
    import matplotlib.pyplot as plt

    fig, drew = heat_figure(st, scen, keys, rows, col, label, absolute)
    if drew:
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return drew


def write_plots(rows: Sequence[dict[str, Any]], plan: Plan, out_dir: Path) -> tuple[Path, list[Path]]:
    import matplotlib

    matplotlib.use("Agg")
    pdir = out_dir / "plots"
    pdir.mkdir(parents=True, exist_ok=True)
    pngs: list[Path] = []
    sections: list[str] = []
    unplotted: list[str] = []
    for st in plan.spec.studies:
        srows = [r for r in rows if r["study"] == st.name]
        for scen in sorted({r["scenario"] for r in srows}):
            rs = [r for r in srows if r["scenario"] == scen]
            if not _has_values(rs):  # every run failed: nothing to plot, no section
                unplotted.append(f"{html.escape(st.name)} / {html.escape(scen)} ({len(rs)} failed)")
                continue
            keys = _varying(st, rs)
            counts: dict[str, int] = defaultdict(int)
            for r in rs:
                counts[r["status"]] += 1
            head = (f"<h2>study {html.escape(st.name)}, {html.escape(scen)}</h2><p>{len(rs)} runs: "
                    + ", ".join(f"{n} {html.escape(s)}" for s, n in sorted(counts.items())) + "</p>")
            imgs = []
            if len(keys) in (1, 2):
                for col, label, absolute in METRICS:
                    name = f"{st.name}_{Path(scen).stem}_{col}.png"
                    ok = (_line_plot(pdir / name, st, scen, keys[0], rs, col, label, absolute) if len(keys) == 1
                          else _heat_plot(pdir / name, st, scen, keys, rs, col, label, absolute))
                    if ok:
                        pngs.append(pdir / name)
                        imgs.append(f"<figure><img src='plots/{html.escape(name)}'><figcaption>"
                                    f"{html.escape(label)}</figcaption></figure>")
            else:
                imgs.append(f"<p>{len(keys)} varying parameters: no plot (see results.parquet)</p>")
            sections.append(head + "".join(imgs))
    for scen in sorted({r["scenario"] for r in rows}):
        name = f"overview_{Path(scen).stem}.png"
        if overview_png(pdir / name, rows, plan, scen):
            pngs.append(pdir / name)
            sections.insert(0, f"<h2>{html.escape(scen)}: overview</h2><img src='plots/{html.escape(name)}'>")
    if unplotted:
        sections.append("<p>Every run failed, nothing plotted (errors in results.csv): "
                        + ", ".join(unplotted) + "</p>")
    index = out_dir / "index.html"
    index.write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>hil sweep: "
        f"{html.escape(plan.spec.name)}</title><style>body{{font-family:sans-serif;max-width:1100px;"
        "margin:1em auto}img{max-width:100%}figure{display:inline-block;width:48%;margin:0 1% 1em 0}"
        "</style></head><body>"
        f"<h1>hil sweep: {html.escape(plan.spec.name)}</h1><p>{len(rows)} rows; table: "
        "<a href='results.csv'>results.csv</a>, results.parquet</p>" + "".join(sections) + "</body></html>\n")
    return index, pngs
