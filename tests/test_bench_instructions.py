"""The instruction-count benchmark (bench/bench_instructions.py): counts inside the region
only, the same count for the same run, proportional to the cycles counted.

What makes the benchmark worth having on this noisy VM is that its numbers repeat (exactly
in the runs seen, within 0.2 % between benchmark runs), where wall time varies 2-3x; this
checks that on a small workload (three valgrind runs of the frame codec, ~25 s each).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))

import bench_instructions as bi


@pytest.mark.slow
def test_counts_repeat_and_scale_with_the_cycles(tmp_path: Path) -> None:
    lib = bi._region_lib(tmp_path)
    a = bi.count("zenoh_codec", 20, lib)
    b = bi.count("zenoh_codec", 20, lib)
    c = bi.count("zenoh_codec", 40, lib)
    assert a > 0 and b == pytest.approx(a, rel=1e-3)
    # Twice the cycles, twice the count (within the region's constant entry cost).
    assert c == pytest.approx(2 * a, rel=0.01)


def test_every_workload_is_named_in_the_report() -> None:
    # A workload added to WORKLOADS but left out of the rows would be run and never shown.
    src = Path(bi.__file__).read_text()
    for name in bi.WORKLOADS:
        assert f'ipc["{name}"]' in src, name
