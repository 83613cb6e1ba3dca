"""Heartbeats like real drives: each emulated drive's producer heartbeat has its own phase,
so no cycle carries every node's heartbeat, and the measured per-cycle bus time of a run
(`hil report`'s "max load") stays within the period on every shipped layout (issue 18)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from hil.fieldbus.layout import load_layout, shipped_layouts
from hil.model import load_arm
from hil.plant.node import drive_configs
from hil.scenario import load_scenario
from hil.sensors import SensorSuite

HB_MS = 100  # the plant's producer heartbeat (0x1017)
MASTER_HB_MS = 50  # hil control --heartbeat-ms default
HB_FRAME_NS = 65_000  # 1-byte classical frame at 1 Mbit/s, worst-case stuffing


def _max_cycle_ns(layout_name: str, phases: dict[int, int]) -> float:
    """Worst per-cycle bus time over 1 s of cycles: the cyclic frames plus the heartbeats
    (drives at their phase, the master at phase 0) whose send time falls in the cycle."""
    lay = load_layout(layout_name)
    period_ms = lay.period_ns / 1e6
    worst = 0.0
    for b in lay.buses:
        for k in range(round(1000 / period_ms)):
            t0, t1 = k * period_ms, (k + 1) * period_ms
            n = sum(1 for nid in b.node_ids for m in range(11)
                    if t0 <= phases[nid] + m * HB_MS < t1)
            n += sum(1 for m in range(21) if t0 <= m * MASTER_HB_MS < t1)
            worst = max(worst, b.cycle_time_ns() + n * HB_FRAME_NS)
    return worst / lay.period_ns


@pytest.mark.parametrize("name", shipped_layouts())
def test_each_drive_gets_its_own_heartbeat_phase_and_no_cycle_overflows(name: str) -> None:
    lay = load_layout(name)
    sc = load_scenario("plane_4_1")
    cfgs = drive_configs(lay, SensorSuite.from_config(sc.sensors, load_arm()), heartbeat_ms=HB_MS)
    phases = {c.node_id: c.heartbeat_phase_ms for c in cfgs.values()}
    assert len(set(phases.values())) == 6 and all(0 <= p < HB_MS for p in phases.values())
    assert _max_cycle_ns(name, phases) <= 1.0
    if name == "canfd_1bus":
        # The old shared grid: six drive heartbeats + the master's in one cycle (126.72 %).
        assert _max_cycle_ns(name, dict.fromkeys(phases, 0)) == pytest.approx(1.2672)


@pytest.mark.fmu
@pytest.mark.parametrize("name", shipped_layouts())
def test_hil_report_max_load_within_the_period(name: str, tmp_path: Path,
                                               arm_fmu_path: Path) -> None:
    """A lock-step run over the virtual transport, then `hil report`'s bus table."""
    from hil.analysis.report import build_report
    from hil.apps import run as run_app

    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    period = f"{load_layout(name).period_ns / 1e9:g}"  # classical_3bus_vel: 2 ms
    args = p.parse_args(["plane_4_1", "--set", "scenario.duration_s=0.4", "--set",
                         f"scenario.period_s={period}", "--layout", name,
                         "--transport", "virtual", "--out", str(tmp_path)])
    outcome = run_app.execute(args)
    assert outcome.returncode == 0, outcome.message
    rep = build_report(tmp_path / "controller.mcap")
    assert len(rep.buses) == len(load_layout(name).buses)
    for bl in rep.buses:
        assert bl.load_max is not None and bl.load_max <= 1.0, (bl.bus, bl.load_max)
        assert bl.frames_per_cycle_max > bl.frames_per_cycle_min  # heartbeats were on the bus
