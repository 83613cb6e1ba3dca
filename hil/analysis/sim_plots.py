"""PNG plots of closed-loop runs in the style of the paper's Figures 2-19.

Per scenario, IC / AVIC / IFTC overlaid: tool position along the contact normal with the
surface x_e, the position error (tool minus X_d along the normal), the contact force with
F_d, and the torques of joints 1-3; each as its own PNG and all together in an overview.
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


def _axis(normal: Sequence[float]) -> int:
    return int(np.argmax(np.abs(normal)))


def _panel(ax: Axes, what: str, traces: Mapping[str, Trace], normal: Sequence[float], side: int,
           desired_force_n: float, joint: int = 0) -> None:
    i = _axis(normal)
    axis_name = "xyz"[i]
    first = next(iter(traces.values()))
    for kind, tr in traces.items():
        c, lab = COLORS.get(kind), LABELS.get(kind, kind)
        if what == "position":
            ax.plot(tr.t_s, tr.p_WE[:, i], color=c, label=lab, lw=1.0)
        elif what == "error":
            x_d = tr.internals.get("X_d")
            if x_d is not None:
                ax.plot(tr.t_s, 1e3 * (tr.p_WE[:, i] - x_d[:, i]), color=c, label=lab, lw=1.0)
        elif what == "force":
            ax.plot(tr.t_s, contact_force_n(tr, normal, side), color=c, label=lab, lw=1.0)
        elif what == "torque":
            ax.plot(tr.t_s, tr.tau_applied_nm[:, joint], color=c, label=lab, lw=0.8)
    if what == "position":
        ax.plot(first.t_s, first.surface_pos_m, "k--", lw=0.8, label="surface $x_e$")
        ax.set_ylabel(f"tool {axis_name} [m]")
        ax.set_title("Position tracking")
    elif what == "error":
        ax.set_ylabel(f"{axis_name} - $X_d$ [mm]")
        ax.set_title("Position error (to $X_d$, inside the surface by the reference depth)")
    elif what == "force":
        ax.axhline(desired_force_n, color="k", ls="--", lw=0.8, label="$F_d$")
        ax.set_ylabel("contact force [N]")
        ax.set_title("Force tracking")
    elif what == "torque":
        ax.set_ylabel(f"$\\tau_{joint + 1}$ [N.m]")
        ax.set_title(f"Torque of joint {joint + 1}")
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def plot_scenario(out_dir: Path, scenario: str, traces: Mapping[str, Trace], *, normal: Sequence[float],
                  side: int, desired_force_n: float) -> list[Path]:
    """Write `<scenario>_{position,error,force,torques,overview}.png`; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []

    def panel(ax: Axes, what: str, joint: int = 0) -> None:
        _panel(ax, what, traces, normal, side, desired_force_n, joint)

    for what in ("position", "error", "force"):
        fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
        panel(ax, what)
        fig.suptitle(scenario)
        fig.tight_layout()
        p = out_dir / f"{scenario}_{what}.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), dpi=110, sharex=True)
    for j, ax in enumerate(axes):
        panel(ax, "torque", joint=j)
    fig.suptitle(f"{scenario}: joint torques (applied, after the drives' quantization and limit)")
    fig.tight_layout()
    p = out_dir / f"{scenario}_torques.png"
    fig.savefig(p)
    plt.close(fig)
    paths.append(p)
    fig, axes = plt.subplots(3, 2, figsize=(13, 10), dpi=100)
    panel(axes[0, 0], "position")
    panel(axes[0, 1], "error")
    panel(axes[1, 0], "force")
    for j, ax in zip(range(3), (axes[1, 1], axes[2, 0], axes[2, 1]), strict=True):
        panel(ax, "torque", joint=j)
    fig.suptitle(scenario)
    fig.tight_layout()
    p = out_dir / f"{scenario}_overview.png"
    fig.savefig(p)
    plt.close(fig)
    paths.append(p)
    return paths
