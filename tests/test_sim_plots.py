"""Paper-style figures: one panel per law, the transient zooms, e = X - X_c."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from test_metrics import _trace

from hil.analysis.sim_plots import _windows, plot_scenario, position_error_mm


def test_figures_per_law_and_zooms(tmp_path: Path) -> None:
    t = np.arange(3000) * 1e-3
    traces = {}
    for k, kind in enumerate(("iftc", "ic", "avic")):
        tr = _trace(t, 10 + np.exp(-t / 0.1), np.zeros(t.size), np.zeros((t.size, 6)),
                    np.zeros((t.size, 6), bool))
        x = np.zeros((t.size, 6))
        x[:, 1] = -0.13 + 1e-4 * k
        x_c = x.copy()
        x_c[:, 1] -= 2e-4  # e = +0.2 mm along y
        traces[kind] = dataclasses.replace(tr, internals={"X": x, "X_c": x_c})
    e = position_error_mm(traces["ic"], (0, 1, 0))
    assert e is not None and np.allclose(e, 0.2)
    paths = plot_scenario(tmp_path, "s", traces, normal=(0, 1, 0), side=-1, desired_force_n=10.0,
                          events_s=(0.0, 2.0))
    assert [p.name for p in paths] == [f"s_{w}.png" for w in
                                       ("position", "error", "force", "torques", "overview", "zoom")]
    assert all(p.stat().st_size > 10_000 for p in paths)
    assert _windows(3.0, (0.0, 2.0)) == [(0.0, 0.6, "start, 0-0.6 s"), (1.95, 2.6, "step at 2 s")]
