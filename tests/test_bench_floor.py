"""The floor benchmark's bound arithmetic (bench/bench_floor.py), and one quick real run.

The bound decides whether issue 4's lock-step goal is reachable at all on a machine, so its
arithmetic is tested on its own; the quick run checks the measuring part ends by itself and
yields sane, positive parts whose sum is the floor it reports.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))

import bench_floor as bf


def test_ceiling_is_one_period_over_the_sum_of_the_parts() -> None:
    f = bf.Floor(rtt_median_us=164.0, fmu_median_us=156.0, kin_median_us=45.0)
    assert f.floor_us == pytest.approx(365.0)
    assert f.ceiling_x == pytest.approx(1000.0 / 365.0)
    # 3x needs the three parts within 333 us.
    assert bf.Floor(100.0, 150.0, 83.0).ceiling_x == pytest.approx(1000.0 / 333.0)
    assert bf.Floor(100.0, 150.0, 84.0).ceiling_x < bf.GOAL_X < bf.Floor(100.0, 150.0, 83.0).ceiling_x


def test_overrun_bound_counts_round_trips_that_leave_no_room_for_the_fastest_step() -> None:
    rtt = np.array([100.0, 700.0, 799.0, 801.0, 2000.0])
    # Budget 1000 - 150 - 50 = 800 us: 801 and 2000 overrun whatever the rest costs.
    assert bf.overrun_lower_bound(rtt, 150.0, 50.0) == pytest.approx(2 / 5)
    assert bf.overrun_lower_bound(rtt, 0.0, 0.0) == pytest.approx(1 / 5)
    assert np.isnan(bf.overrun_lower_bound(np.array([]), 1.0, 1.0))


@pytest.mark.slow
@pytest.mark.zenoh
def test_quick_run_reports_positive_parts_and_their_sum(arm_fmu_path: Path) -> None:
    del arm_fmu_path
    rep = bf.run(quick=True)

    def row(prefix: str) -> bf.BenchRow:
        (found,) = [r for r in rep.rows if r.name.startswith(prefix)]
        return found

    parts = [row("bare Zenoh round trip").value, row("FMU doStep").value, row("bare Pinocchio").value]
    assert all(p > 0 for p in parts)
    floor = row("floor of a lock-step cycle").value
    assert floor == pytest.approx(sum(parts))
    ceiling = row("ceiling of lock-step speed")
    assert ceiling.value == pytest.approx(1000.0 / floor)
    assert ceiling.met == (ceiling.value >= bf.GOAL_X)
    assert "tcp/127.0.0.1" in " ".join(rep.notes)
