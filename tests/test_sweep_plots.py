"""`hil sweep`'s plots: a small grid study and a Latin-hypercube study run serially for 0.1 s
each, their PNGs and index.html; a study whose runs all failed has no section; a value that
never settled stays visible (a red x on a scatter, a grey cell labelled in black on a heat
map)."""

from __future__ import annotations

import math
import re
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.sweep.engine import EngineOptions, run_plan
from hil.sweep.plots import BAD_COLOR, heat_figure, scatter_parts, write_plots
from hil.sweep.spec import plan_sweep, spec_from_dict


@pytest.fixture(autouse=True)
def _bounded() -> Iterator[None]:
    def expire(signum: int, frame: Any) -> None:
        raise TimeoutError("test took more than 120 s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(120)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


STUDIES = [
    {"name": "grid", "parameters": {"plant.payload_mass_kg": {"values": [0.0, 3.0]},
                                    "controller.mbar_scale": {"values": [0.5, 1.0]}}},
    {"name": "lhs", "sample": {"method": "lhs", "num": 4, "seed": 1},
     "set": {"environment.stiffness_switch_s": []},
     "parameters": {"plant.payload_mass_kg": {"sample": [0.0, 3.0]},
                    "environment.stiffness_n_m": {"sample": [500.0, 20000.0], "scale": "log"}}},
    # alpha1 > 1 is refused by the scenario loader: every run of this study fails.
    {"name": "allbad", "parameters": {"controller.alpha1": {"values": [1.5, 1.6]}}},
]


@pytest.mark.fmu
def test_grid_and_lhs_plots_and_index(tmp_path: Path) -> None:
    plan = plan_sweep(spec_from_dict({
        "sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"], "set": {"scenario.duration_s": 0.1}},
        "study": STUDIES}))
    out = run_plan(plan, tmp_path, EngineOptions(engine="serial"), progress=False)
    by_study = {st: [r["status"] for r in out.rows if r["study"] == st] for st in ("grid", "lhs", "allbad")}
    assert by_study["allbad"] == ["failed", "failed"]
    assert len(by_study["grid"]) == 4 and len(by_study["lhs"]) == 4
    assert "failed" not in by_study["grid"] + by_study["lhs"]
    index, pngs = write_plots(list(out.rows), plan, tmp_path)
    assert index == tmp_path / "index.html" and index.is_file()
    names = {p.name for p in pngs}
    assert all(p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert {n.split("_")[0] for n in names} == {"grid", "lhs"}  # nothing for the failed study
    assert len(names) == 12  # 6 metrics x 2 studies; no one-parameter study, no overview
    text = index.read_text()
    linked = set(re.findall(r"<img src='plots/([^']+)'", text))
    assert linked == names  # every PNG linked, no link without its PNG
    assert "<h2>study grid" in text and "<h2>study lhs" in text
    assert "<h2>study allbad" not in text and "allbad / plane_4_1 (2 failed)" in text


def _rows(study: str, keys: tuple[str, str], pts: list[tuple[float, float, float]]) -> list[dict[str, Any]]:
    return [{"study": study, "scenario": "plane_4_1", "controller": "iftc", "seed": None,
             "status": "ok", keys[0]: x, keys[1]: y, "settle_force_s": v} for x, y, v in pts]


def test_scatter_marks_points_that_never_settled() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    assert [m.tolist() for m in scatter_parts(np.array([1.0, math.inf, math.nan]))] == [
        [True, False, False], [False, True, False], [False, False, True]]
    spec = spec_from_dict({"sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"]}, "study": STUDIES})
    lhs = next(s for s in spec.studies if s.name == "lhs")
    keys = ("plant.payload_mass_kg", "environment.stiffness_n_m")
    rows = _rows("lhs", keys, [(0.5, 800.0, 0.2), (1.5, 3000.0, math.inf), (2.5, 9000.0, 0.4)])
    fig, drew = heat_figure(lhs, "plane_4_1", keys, rows, "settle_force_s", "settling", False)
    try:
        assert drew
        ax = fig.axes[0]
        red = [c for c in ax.collections if len(c.get_offsets()) and
               np.allclose(c.get_edgecolor()[0], to_rgba("red"))]
        assert len(red) == 1 and red[0].get_offsets().tolist() == [[1.5, 3000.0]]
        coloured = [c for c in ax.collections if c not in red]
        assert len(coloured) == 1 and len(coloured[0].get_offsets()) == 2  # the finite ones
        assert "never settled (1)" in [t.get_text() for t in ax.get_legend().get_texts()]
    finally:
        plt.close(fig)


def test_heat_map_cell_that_never_settled_is_grey_and_labelled_dark() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    spec = spec_from_dict({"sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"]}, "study": STUDIES})
    grid = next(s for s in spec.studies if s.name == "grid")
    keys = ("plant.payload_mass_kg", "controller.mbar_scale")
    rows = _rows("grid", keys, [(0.0, 0.5, 0.2), (3.0, 0.5, math.inf), (0.0, 1.0, 0.3), (3.0, 1.0, 0.4)])
    fig, drew = heat_figure(grid, "plane_4_1", keys, rows, "settle_force_s", "settling", False)
    try:
        assert drew
        ax = fig.axes[0]
        [im] = ax.get_images()
        assert im.get_cmap().get_bad() == pytest.approx(to_rgba(BAD_COLOR))
        assert to_rgba(BAD_COLOR)[3] == 1.0  # opaque, not the white background
        never = [t for t in ax.texts if t.get_text() == "never"]
        assert len(never) == 1 and never[0].get_position() == (1, 0)
        assert to_rgba(never[0].get_color()) == to_rgba("k")
        # The RGBA drawn for that cell is the grey, not transparent.
        rgba = im.to_rgba(im.get_array())
        assert tuple(rgba[0, 1]) == pytest.approx(to_rgba(BAD_COLOR))
    finally:
        plt.close(fig)
