"""`hil report` and hil.analysis: statistics, timing, bus load, control metrics, truncation.

Fast tests check the pieces against closed-form answers (percentiles of 1..1000, a
synthetic schedule, frames built from a layout whose bus time the layout module
computes). The slow test records a 0.3 s Zenoh run and reports on the controller's file
alone, as for real hardware, then on a truncated copy.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import can
import numpy as np
import pytest

from hil.analysis.busload import bus_load
from hil.analysis.stats import distribution
from hil.analysis.timing import controller_timing, is_feedback_id, plant_timing
from hil.fieldbus.layout import load_layout
from hil.recording.reader import FrameRecord
from hil.recording.schemas import ControllerCycle, PlantCycle

PERIOD_NS = 1_000_000


def test_distribution_closed_form() -> None:
    d = distribution("x", np.arange(1, 1001) * 1000)  # 1..1000 us in ns
    assert d.n == 1000
    assert d.median == pytest.approx(500.5)
    assert d.p99 == pytest.approx(1 + 0.99 * 999)  # numpy linear interpolation
    assert d.p999 == pytest.approx(1 + 0.999 * 999)
    assert d.max == 1000.0 and d.min == 1.0


def _cycles(sched: list[int], woke: list[int], fb: list[int | None],
            idx: list[int] | None = None) -> list[ControllerCycle]:
    idx = idx or list(range(len(sched)))
    return [ControllerCycle(k, s, w, 100_000 + k, f, False, 0, 0 if f else 1, 0)
            for k, s, w, f in zip(idx, sched, woke, fb, strict=True)]


def test_controller_timing_realtime_grid_and_gaps() -> None:
    t0 = 10**12
    sched = [t0 + k * PERIOD_NS for k in range(6)]
    woke = [s + 2_000 * k for k, s in enumerate(sched)]  # 0, 2, 4, ... us late
    fb: list[int | None] = [w + 300_000 for w in woke]
    fb[3] = None
    ct = controller_timing(_cycles(sched, woke, fb, [0, 1, 2, 3, 7, 8]), PERIOD_NS)
    assert ct.mode == "realtime"
    assert ct.wake_error.max == pytest.approx(10.0)  # us
    assert ct.gaps == ((3, 3),)  # cycles 4, 5, 6 missing
    # Intervals only between consecutive indices: (0,1), (1,2), (2,3), (7,8), each 2 us long.
    assert ct.interval_error.n == 4 and ct.interval_error.median == pytest.approx(2.0)
    assert ct.missing_feedback_cycles == 1 and ct.missing_frames == 1
    assert ct.latency.n == 4 and ct.latency.median == pytest.approx(300.0)  # cycle 0 excluded


def test_controller_timing_lockstep_inferred() -> None:
    woke = [10**9 + k * 1_234_567 + (k * 7919) % 1000 for k in range(50)]
    sched = [w - 500 for w in woke]
    fb: list[int | None] = [w + 1 for w in woke]
    ct = controller_timing(_cycles(sched, woke, fb), PERIOD_NS)
    assert ct.mode == "lockstep"
    assert ct.wake_error.n == 0  # no schedule in lock-step: nothing to err against
    assert ct.interval_error.n == 49 and ct.latency.n == 49


def test_plant_turnaround_is_the_last_feedback_frame_before_the_next_sync() -> None:
    # SYNCs taken up at 0..4000 us; cycle 0 is the enable sequence (no FMU step). Feedback
    # sent 50 us (cycle 0), 300/310 us (cycle 1), 450 us (cycle 2), none (3), 200 us (4) later.
    syncs = [0, 1_000_000, 2_000_000, 3_000_000, 4_000_000]
    cycles = [PlantCycle(k, t, 0 if k == 0 else 100_000) for k, t in enumerate(syncs)]
    tx = [50_000, 1_310_000, 1_300_000, 2_450_000, 4_200_000]  # unsorted on purpose
    pt = plant_timing(cycles, tx)
    # Only control cycles count; the one without feedback has no turnaround; the last has no
    # upper bound.
    np.testing.assert_array_equal(pt.turnaround_ns, [310_000, 450_000])
    assert pt.turnaround.n == 2 and pt.turnaround.median == pytest.approx(380.0)
    assert plant_timing(cycles).turnaround.n == 0  # no frames given: nothing claimed
    assert [is_feedback_id(i) for i in (0x181, 0x25, 0x4FF, 0x081, 0x581, 0x701)] == \
        [True, True, True, False, False, False]


def _frames_of_layout(layout_name: str, n_cycles: int) -> tuple[list[list[FrameRecord]], object]:
    layout = load_layout(layout_name)
    per_bus = []
    for b in layout.buses:
        out = []
        t = 5 * 10**9
        for _ in range(n_cycles):
            for spec in b.cycle_frames():
                msg = can.Message(arbitration_id=spec.can_id, data=bytes(spec.length), is_fd=spec.fd,
                                  bitrate_switch=spec.brs, is_extended_id=spec.extended)
                direction = "rx" if spec.name.startswith(("TPDO", "FD_TPDO", "FT_A", "FT_B")) else "tx"
                out.append(FrameRecord(msg, b.name, direction, "controller", t, t, None, t))
                t += 1000
            t += PERIOD_NS
        per_bus.append(out)
    return per_bus, layout


@pytest.mark.parametrize("layout_name", ["canfd_1bus", "classical_3bus", "classical_3bus_vel"])
def test_bus_load_from_frames_equals_layout(layout_name: str) -> None:
    per_bus, layout = _frames_of_layout(layout_name, 20)
    for frames, b in zip(per_bus, layout.buses, strict=True):  # type: ignore[attr-defined]
        st = bus_load(frames, b.name, b, PERIOD_NS)
        assert st.cycles == 18  # first and last (cut) groups dropped without a window
        assert st.frames_per_cycle_median == len(b.cycle_frames())
        assert st.time_per_cycle_median_ns == pytest.approx(b.cycle_time_ns())
        assert st.load_median == pytest.approx(b.cycle_time_ns() / PERIOD_NS)
    loads = {bl.bus: bl.time_ns for bl in layout.loads()}  # type: ignore[attr-defined]
    if layout_name == "canfd_1bus":
        assert loads["can0"] == pytest.approx(812_200.0)  # the layout file's stated figure


def test_bus_load_counts_an_echo_once() -> None:
    per_bus, layout = _frames_of_layout("canfd_1bus", 5)
    frames = per_bus[0]
    echoed = frames + [FrameRecord(f.msg, f.bus, "rx", f.process, f.mono_ns + 1, f.wall_ns, None, f.log_time_ns)
                       for f in frames if f.direction == "tx"]
    b = layout.buses[0]  # type: ignore[attr-defined]
    st = bus_load(echoed, b.name, b, PERIOD_NS)
    assert st.frames_per_cycle_max == len(b.cycle_frames())


# ------------------------------------------------------------------------ with a run

DURATION_S = 0.3


def record_zenoh_run(out: Path, extra: list[str] | None = None) -> Path:
    from hil.apps import run as run_app

    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    args = p.parse_args(["plane_4_1", "--set", f"scenario.duration_s={DURATION_S}",
                         "--set", "sensors.ft.counts_per_n=50", "--out", str(out),
                         "--timeout", "90", *(extra or [])])
    outcome = run_app.execute(args)
    assert outcome.returncode == 0, outcome.message
    return out


@pytest.fixture(scope="module")
def zenoh_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_zenoh_run(tmp_path_factory.mktemp("run_zenoh"))


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_report_controller_only(zenoh_run: Path, tmp_path: Path) -> None:
    from hil.analysis.report import build_report, text_summary, write_report

    src = tmp_path / "controller.mcap"  # alone: no plant.mcap beside it, as from hardware
    shutil.copy(zenoh_run / "controller.mcap", src)
    rep = build_report(src)
    n = round(DURATION_S / 1e-3)
    assert rep.read.complete and rep.plant is None
    assert rep.controller is not None and rep.controller.n_cycles == n
    assert rep.controller.mode == "lockstep" and rep.controller.gaps == ()
    assert rep.controller.latency.n == n - 1 and rep.controller.latency.median > 0
    (bl,) = rep.buses
    layout = load_layout("canfd_1bus")
    assert bl.bus == "can0"
    assert bl.frames_per_cycle_median == len(layout.buses[0].cycle_frames()) == 10
    assert bl.time_per_cycle_median_ns == pytest.approx(layout.loads()[0].time_ns)
    assert bl.load_median == pytest.approx(0.8122)
    assert bl.cycles == n - 1  # SYNCs of cycles 1..n-1 start inside the control window
    assert rep.metrics is not None and len(rep.metrics.segments) == 1
    assert rep.metrics.desired_force_n == 10.0
    # The metrics against the in-process closed loop (bit-exact with this HIL run), computed
    # here with numpy from its controller internals: F = side n . F_e_W, error F - F_d.
    from controller import make_controller
    from hil.model import load_arm
    from hil.plant.factory import make_plant
    from hil.scenario import load_scenario
    from hil.sensors import SensorSuite
    from hil.sim.closed_loop import run_closed_loop

    sc = load_scenario("plane_4_1", [("scenario.duration_s", str(DURATION_S)),
                                     ("sensors.ft.counts_per_n", "50")])
    arm = load_arm()
    plant = make_plant(sc, arm, "fmu")
    try:
        ref = run_closed_loop(plant, make_controller("iftc", sc.controller, arm, sc.scenario.period_s),  # type: ignore[arg-type]
                              SensorSuite.from_config(sc.sensors, arm), sc.environment, sc.scenario.period_s,
                              sc.n_steps, internals_keys=("F_e_W",), timing=sc.plant.timing)
    finally:
        plant.close()  # type: ignore[attr-defined]
    f = sc.environment.material_side * ref.internals["F_e_W"][:, :3] @ np.asarray(sc.environment.normal)
    err = f - sc.task.desired_force_n
    assert err.size == n
    assert rep.metrics.force_rms_error_n == pytest.approx(float(np.sqrt(np.mean(err ** 2))), rel=1e-12)
    assert rep.metrics.force_peak_error_n == pytest.approx(float(np.max(np.abs(err))), rel=1e-12)
    assert rep.metrics.steady_force_error_n == pytest.approx(float(np.mean(err[-(n // 10):])), rel=1e-9)
    assert rep.metrics.force_peak_error_n > 5.0  # the 20.5 N start against F_d = 10 N: not zeros
    text = text_summary(rep)
    assert "812.2" in text and "81.2 %" in text
    # From hardware there is no truth: one column, labelled measured, definition stated.
    assert rep.metrics_true is None and "measured (controller)" in text and "true (plant)" not in text
    assert "moving average" in rep.metrics.settling_definition and "F/T sensor" in rep.metrics.force_signal
    files = write_report(rep, tmp_path / "rep")
    names = {f.name for f in files}
    assert {"report.html", "report.json", "timing_hist.png", "bus_time.png", "control.png"} <= names
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "timing_hist.png" in html and "812.2" in html


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_report_finds_plant_beside_controller(zenoh_run: Path) -> None:
    from hil.analysis.report import build_report, text_summary

    rep = build_report(zenoh_run / "controller.mcap")
    assert rep.plant is not None and rep.plant.n_cycles >= round(DURATION_S / 1e-3)
    assert rep.plant.fmu_step.median > 0
    # The plant's turnaround holds its FMU step and is part of the controller's round trip.
    assert rep.plant.turnaround.n >= round(DURATION_S / 1e-3) - 1
    assert rep.plant.fmu_step.median < rep.plant.turnaround.median
    assert rep.controller is not None
    assert rep.plant.turnaround.median < rep.controller.latency.median
    text = text_summary(rep)
    assert "round trip split (medians)" in text
    # The plant file holds the truth: both columns, each labelled with its signal.
    assert rep.metrics is not None and rep.metrics_true is not None
    assert "measured (controller)" in text and "true (plant)" in text and "/plant/tf" in rep.metrics_note
    assert rep.metrics_true.force_signal.startswith("true")
    assert rep.metrics_true.force_rms_error_n == pytest.approx(rep.metrics.force_rms_error_n, rel=0.05)
    assert rep.metrics_true.force_rms_error_n != rep.metrics.force_rms_error_n


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_report_truncated_names_the_break(zenoh_run: Path, tmp_path: Path) -> None:
    from hil.analysis.report import build_report, text_summary
    from hil.apps import report as report_app

    data = (zenoh_run / "controller.mcap").read_bytes()
    cut = tmp_path / "controller.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    rep = build_report(cut)
    assert not rep.read.complete
    assert rep.read.readable_until is not None and 0 < rep.read.readable_until < len(data) * 0.6
    text = text_summary(rep)
    assert "TRUNCATED" in text and f"readable up to byte {rep.read.readable_until}" in text
    assert rep.controller is not None and 0 < rep.controller.n_cycles < round(DURATION_S / 1e-3)
    # The CLI works on it too and exits 0 with what is readable.
    p = argparse.ArgumentParser()
    report_app.add_arguments(p)
    assert report_app.run(p.parse_args([str(cut), "--out", str(tmp_path / "rep"), "-q", "--no-plots"])) == 0
    assert "Truncated" in (tmp_path / "rep" / "report.html").read_text()


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_report_of_a_finished_file_with_a_damaged_chunk_names_it_and_covers_the_rest(
        zenoh_run: Path, tmp_path: Path) -> None:
    from recording_samples import damage_a_chunk

    from hil.analysis.report import build_report, text_summary

    data, _pos = damage_a_chunk(zenoh_run / "controller.mcap", 1 / 3)  # footer and summary intact
    bad = tmp_path / "controller.mcap"
    bad.write_bytes(data)
    rep = build_report(bad, find_plant=False)
    assert rep.read.finished and not rep.read.complete and len(rep.read.damage) == 1
    assert rep.notes[0].startswith("recording is incomplete") and "damaged record at byte" in rep.notes[0]
    assert "TRUNCATED" in text_summary(rep)
    good = build_report(zenoh_run / "controller.mcap", find_plant=False)
    assert good.controller is not None and rep.controller is not None
    assert 0 < rep.controller.n_cycles < good.controller.n_cycles
