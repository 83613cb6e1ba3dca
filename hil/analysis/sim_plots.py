"""PNG plots of closed-loop runs in the style of the paper's Figures 2-19.

Per scenario, one panel per law, (a) IC, (b) AVIC, (c) IFTC as in the paper, on shared
axes (overlaid on one axis, the law drawn last hid the others):
- `<scenario>_position.png`: tool position along the contact normal, the compliant
  reference X_c and the surface x_e;
- `<scenario>_error.png`: the paper's position error e = X - X_c along the normal (the
  inner loop's tracking error; X - X_d would read as a large "error" along a force axis,
  where X_d is 10 mm inside the surface by design);
- `<scenario>_force.png`: the true contact force with F_d;
- `<scenario>_torques.png`: the applied torques of joints 1-3;
- `<scenario>_overview.png`: those four rows x one column per law;
- `<scenario>_zoom.png`: the transients, where the laws differ: force and e in 0-0.6 s
  and in the 0.6 s after each stiffness step, the laws overlaid (distinct line styles).
matplotlib runs with the Agg backend (no display needed).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from hil.analysis.metrics import contact_force_n
from hil.types import Trace

COLORS = {"ic": "tab:blue", "avic": "tab:orange", "iftc": "tab:green"}
LABELS = {"ic": "IC", "avic": "AVIC", "iftc": "IFTC"}
STYLES = {"ic": "-", "avic": "--", "iftc": "-."}
ORDER = ("ic", "avic", "iftc")  # the paper's (a), (b), (c)
ZOOM_S = 0.6


def _axis(normal: Sequence[float]) -> int:
    return int(np.argmax(np.abs(normal)))


def _ordered(traces: Mapping[str, Trace]) -> list[tuple[str, Trace]]:
    return sorted(traces.items(), key=lambda kv: ORDER.index(kv[0]) if kv[0] in ORDER else len(ORDER))


def position_error_mm(tr: Trace, normal: Sequence[float]) -> np.ndarray | None:
    """e = X - X_c along the normal axis [mm] (None if X_c was not recorded)."""
    x_c = tr.internals.get("X_c")
    if x_c is None:
        return None
    i = _axis(normal)
    x = tr.internals.get("X")
    x_i = x[:, i] if x is not None else tr.p_WE[:, i]
    return np.asarray(1e3 * (x_i - x_c[:, i]))


def _draw(ax: Axes, what: str, kind: str, tr: Trace, normal: Sequence[float], side: int,
          desired_force_n: float, *, style: str = "-") -> None:
    i = _axis(normal)
    c, lab = COLORS.get(kind), LABELS.get(kind, kind)
    if what == "position":
        ax.plot(tr.t_s, tr.p_WE[:, i], color=c, label=f"{lab} X", lw=1.0, ls=style)
        x_c = tr.internals.get("X_c")
        if x_c is not None:
            ax.plot(tr.t_s, x_c[:, i], color="0.4", lw=0.8, ls=":", label="$X_c$")
        ax.plot(tr.t_s, tr.surface_pos_m, "k--", lw=0.8, label="surface $x_e$")
    elif what == "error":
        e = position_error_mm(tr, normal)
        if e is not None:
            ax.plot(tr.t_s, e, color=c, label=lab, lw=1.0, ls=style)
    elif what == "force":
        ax.plot(tr.t_s, contact_force_n(tr, normal, side), color=c, label=lab, lw=1.0, ls=style)
    elif what == "torques":
        for j, shade in zip(range(3), ("tab:red", "tab:purple", "tab:olive"), strict=True):
            ax.plot(tr.t_s, tr.tau_applied_nm[:, j], color=shade, lw=0.8, label=f"$\\tau_{j + 1}$")


def _decorate(ax: Axes, what: str, normal: Sequence[float], desired_force_n: float) -> None:
    axis_name = "xyz"[_axis(normal)]
    if what == "position":
        ax.set_ylabel(f"tool {axis_name} [m]")
    elif what == "error":
        ax.set_ylabel(f"e = X - $X_c$ ({axis_name}) [mm]")
    elif what == "force":
        ax.axhline(desired_force_n, color="k", ls="--", lw=0.8, label="$F_d$")
        ax.set_ylabel("contact force [N]")
    elif what == "torques":
        ax.set_ylabel("applied torque [N.m]")
    ax.grid(True, alpha=0.3)


TITLES = {"position": "position tracking", "error": "position error e = X - X_c",
          "force": "force tracking", "torques": "torques of joints 1-3 (applied)"}


def _per_law(axes: Sequence[Axes], what: str, traces: Mapping[str, Trace], normal: Sequence[float],
             side: int, desired_force_n: float) -> None:
    for k, (ax, (kind, tr)) in enumerate(zip(axes, _ordered(traces), strict=False)):
        _draw(ax, what, kind, tr, normal, side, desired_force_n)
        _decorate(ax, what, normal, desired_force_n)
        ax.set_title(f"({'abcdef'[k]}) {LABELS.get(kind, kind)}: {TITLES[what]}", fontsize=10)
        ax.legend(loc="best", fontsize=7)


def _windows(t_end: float, events_s: Sequence[float]) -> list[tuple[float, float, str]]:
    wins = [(0.0, min(ZOOM_S, t_end), "start, 0-0.6 s")]
    for e in events_s:
        if 0.0 < e < t_end:
            wins.append((e - 0.05, min(e + ZOOM_S, t_end), f"step at {e:g} s"))
    return wins


def plot_scenario(out_dir: Path, scenario: str, traces: Mapping[str, Trace], *, normal: Sequence[float],
                  side: int, desired_force_n: float, events_s: Sequence[float] = ()) -> list[Path]:
    """Write `<scenario>_{position,error,force,torques,overview,zoom}.png`; returns the paths.
    `events_s`: the scenario's stiffness steps (zoomed on), t = 0 included or not."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    n = max(1, len(traces))

    def save(fig: plt.Figure, name: str) -> None:
        fig.tight_layout()
        p = out_dir / f"{scenario}_{name}.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)

    for what in ("position", "error", "force", "torques"):
        fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.6), dpi=100, sharey=True, squeeze=False)
        _per_law(list(axes[0]), what, traces, normal, side, desired_force_n)
        for ax in axes[0]:
            ax.set_xlabel("t [s]")
        fig.suptitle(f"{scenario}: {TITLES[what]}")
        save(fig, what)
    rows = ("position", "error", "force", "torques")
    fig, axes = plt.subplots(len(rows), n, figsize=(4.6 * n, 11), dpi=90, sharex=True, squeeze=False)
    for r, what in enumerate(rows):
        _per_law(list(axes[r]), what, traces, normal, side, desired_force_n)
        # One y range per row, so the panels compare at a glance.
        lo = min(ax.get_ylim()[0] for ax in axes[r])
        hi = max(ax.get_ylim()[1] for ax in axes[r])
        for ax in axes[r]:
            ax.set_ylim(lo, hi)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"{scenario}: (a) IC, (b) AVIC, (c) IFTC")
    save(fig, "overview")

    t_end = max(float(tr.t_s[-1]) for tr in traces.values()) if traces else 0.0
    wins = _windows(t_end, events_s)
    fig, axes = plt.subplots(2, len(wins), figsize=(4.2 * len(wins), 6.5), dpi=90, squeeze=False)
    for c, (a, b, label) in enumerate(wins):
        for r, what in enumerate(("force", "error")):
            ax = axes[r, c]
            for kind, tr in _ordered(traces):
                sel = (tr.t_s >= a) & (tr.t_s <= b)
                sub = _slice(tr, sel)
                _draw(ax, what, kind, sub, normal, side, desired_force_n, style=STYLES.get(kind, "-"))
            _decorate(ax, what, normal, desired_force_n)
            ax.set_xlim(a, b)
            ax.set_title(f"{TITLES[what]}, {label}", fontsize=9)
            ax.legend(loc="best", fontsize=7)
            if r == 1:
                ax.set_xlabel("t [s]")
    fig.suptitle(f"{scenario}: transients (laws overlaid)")
    save(fig, "zoom")
    return paths


def _slice(tr: Trace, sel: np.ndarray) -> Trace:
    """The rows `sel` of the per-sample arrays plotted here (t, p_WE, wrench, torques, e)."""
    import dataclasses

    return dataclasses.replace(
        tr, t_s=tr.t_s[sel], p_WE=tr.p_WE[sel], wrench_W=tr.wrench_W[sel],
        surface_pos_m=tr.surface_pos_m[sel], tau_applied_nm=tr.tau_applied_nm[sel],
        internals={k: v[sel] for k, v in tr.internals.items()
                   if isinstance(v, np.ndarray) and v.shape[:1] == tr.t_s.shape})
