"""The instant responder of bench/bench_responder.py answers like the drives: the controller
sets up and runs against it, every cycle's feedback is the table's row for that cycle (ids,
values, F/T sample counter), and nothing is stale, missing or unexpected. Its timing is the
benchmark's business, not this test's."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))

pytestmark = pytest.mark.fmu


def test_instant_responder_answers_every_sync_with_its_table(arm_fmu_path: Path) -> None:
    import bench_responder as br

    from controller import make_controller
    from hil.control.node import ControllerNode
    from hil.fieldbus.layout import load_layout
    from hil.model import load_arm
    from hil.options import RunOptions
    from hil.scenario import load_scenario
    from hil.sensors import SensorSuite
    from hil.transport.buses import TransportConfig, open_layout_buses
    from hil.transport.busset import BusSet

    period_s = 1e-3
    table = br.feedback_table(period_s, half=60)
    n_table = table["position"].shape[0]
    assert n_table == 120
    layout = load_layout(br.LAYOUT)
    tc = TransportConfig(kind="virtual", virtual_prefix=f"resp{id(table)}")
    praw, prel = open_layout_buses(layout, tc, "plant")
    craw, crel = open_layout_buses(layout, tc, "controller")
    pbuses, cbuses = BusSet(praw), BusSet(craw)
    node = br.make_responder(pbuses, period_s, table)
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            node.run(idle_timeout_s=20.0)
        except BaseException as exc:  # reported by the test
            errors.append(exc)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    sc = load_scenario(br.SCENARIO, [("scenario.period_s", repr(period_s))])
    arm = load_arm()
    # In-process threads share the GIL with the test: generous watchdogs, this test checks
    # answers, not timing (the shipped 90 ms defaults are for two processes).
    opts = RunOptions(feedback_timeout_s=5.0, heartbeat_ms=50, consumer_heartbeat_ms=5000)
    ctrl = ControllerNode(sc, layout, cbuses, make_controller("iftc", sc.controller, arm, period_s),
                          SensorSuite.from_config(sc.sensors, arm), options=opts, keep_wire_log=True)
    n = 200  # longer than the table: it repeats (backward half first)
    try:
        result = ctrl.run(n)
        th.join(timeout=20)
    finally:
        pbuses.close()
        cbuses.close()
        prel()
        crel()
    assert not errors, errors
    assert not th.is_alive()
    assert result.cycles == n
    # Cycles 1.. are the table's rows, in order, wrapping; cycle 0 is the enable sequence's.
    rows = np.arange(1, n) % n_table
    np.testing.assert_array_equal(result.q_counts[1:], table["position"][rows])
    assert node.answered >= n  # every SYNC from cycle 1 on, plus the finish cycle
    # The F/T counter advanced per SYNC and every frame was one the master expects.
    assert ctrl.anomalies == {}, ctrl.anomalies
    assert node.unexpected_frames == 0
    # The positions repeat without a jump (forward, then backward).
    assert np.abs(np.diff(table["position"], axis=0)).max() <= np.abs(np.diff(table["position"][:60], axis=0)).max()
