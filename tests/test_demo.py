"""Smoke test of the README's main job: `hil demo` as a user runs it, a subprocess.

Two processes over Zenoh on loopback, then the in-process reference and the comparison;
the demo must say both wire sequences are identical bit for bit and leave its plots, both
MCAP recordings and the HTML report where it says.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hil.recording.reader import open_recording

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_demo_runs_and_reproduces_the_closed_loop(tmp_path: Path, arm_fmu_path: Path) -> None:
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--duration", "0.3", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    text = r.stdout + r.stderr
    assert "over zenoh" in text
    assert "torque commands (0x6071)  identical, bit for bit" in text
    assert "joint positions (0x6064)  identical, bit for bit" in text
    assert "Traceback" not in text
    assert len(list(out.glob("plane_4_1_*.png"))) == 6  # position, error, force, torques, overview, zoom
    # Which metrics are which: the closed loop's on the true force, the report's on both.
    assert "the TRUE contact force" in text
    assert "measured (controller)" in text and "true (plant)" in text
    assert (out / "report" / "report.html").is_file()
    for name in ("controller.mcap", "plant.mcap"):
        rec = open_recording(out / name, strict=True)
        assert rec.finished  # a complete file: summary section and indexes written
        assert any(True for _ in rec.iter_frames())
