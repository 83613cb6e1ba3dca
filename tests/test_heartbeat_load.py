"""Heartbeats like real drives: each emulated drive's producer heartbeat has its own phase,
so no cycle carries every node's heartbeat, and the measured bus time a real bus at the
period would need in a run's worst cycle (`hil report`'s "max load", over the nominal
period) stays within the period on every shipped layout; on the old shared grid it does not
(issue 18)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from hil.analysis.busload import BusLoadStats
from hil.fieldbus.layout import load_layout, shipped_layouts
from hil.model import load_arm
from hil.options import RunOptions
from hil.plant.node import drive_configs
from hil.scenario import load_scenario
from hil.sensors import SensorSuite

HB_MS = 100  # the plant's producer heartbeat (0x1017)
MASTER_HB_MS = RunOptions.heartbeat_ms  # hil control --heartbeat-ms default (10 ms)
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
            n += sum(1 for m in range(1000 // MASTER_HB_MS + 1) if t0 <= m * MASTER_HB_MS < t1)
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


def _report_of_run(name: str, out: Path) -> tuple[BusLoadStats, ...]:
    """A 0.4 s lock-step run over the virtual transport, then `hil report`'s bus table."""
    from hil.analysis.report import build_report
    from hil.apps import run as run_app

    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    period = f"{load_layout(name).period_ns / 1e9:g}"  # classical_3bus_vel: 2 ms
    # The heartbeats' bus time is measured here, not their supervision: the drives consume
    # the master's at 1000 ms, as a sweep's runs do (CI, 2026-12-24: this threaded one-process
    # run stalled 107 ms inside the loaded test process and tripped the shipped 90 ms).
    args = p.parse_args(["plane_4_1", "--set", "scenario.duration_s=0.4", "--set",
                         f"scenario.period_s={period}", "--layout", name,
                         "--transport", "virtual", "--consumer-heartbeat-ms", "1000", "--out", str(out)])
    outcome = run_app.execute(args)
    assert outcome.returncode == 0, outcome.message
    rep = build_report(out / "controller.mcap")
    assert len(rep.buses) == len(load_layout(name).buses)
    return rep.buses


@pytest.mark.fmu
@pytest.mark.parametrize("name", shipped_layouts())
def test_hil_report_max_load_within_the_period(name: str, tmp_path: Path,
                                               arm_fmu_path: Path) -> None:
    """The worst cycle's bus time against the nominal period (not the lock-step cycle's wall
    length, 2.4-3.5 ms here, over which even the old shared grid read ~81 %)."""
    for bl in _report_of_run(name, tmp_path):
        per = bl.period_ns
        assert bl.time_per_period_max_ns is not None and bl.load_max is not None
        assert bl.load_max == pytest.approx(bl.time_per_period_max_ns / per)
        assert bl.time_per_period_max_ns / per <= 1.0, (bl.bus, bl.time_per_period_max_ns)
        assert bl.frames_per_cycle_max > bl.frames_per_cycle_min  # heartbeats were on the bus
        # At least one heartbeat beside the cyclic frames in the worst period.
        assert bl.layout_cycle_time_ns is not None
        assert bl.time_per_period_max_ns >= bl.layout_cycle_time_ns + HB_FRAME_NS


@pytest.mark.fmu
def test_hil_report_max_load_exceeds_the_period_on_the_old_shared_grid(
        tmp_path: Path, arm_fmu_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every drive's heartbeat at phase 0 (the grid before issue 18): the check above fails."""
    import hil.plant.node as plant_node

    monkeypatch.setattr(plant_node, "heartbeat_phase_ms", lambda j, n, hb: 0)
    (bl,) = _report_of_run("canfd_1bus", tmp_path)
    assert bl.time_per_period_max_ns is not None and bl.load_max is not None
    # 812.2 us cyclic + six drive heartbeats in one window (+ the master's, when it coincides)
    assert bl.time_per_period_max_ns >= 812_200 + 6 * HB_FRAME_NS
    assert bl.load_max > 1.0, bl.load_max
