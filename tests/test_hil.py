"""The two-process HIL against the in-process closed loop: bit for bit, per transport.

`hil run` in lock-step mode must reproduce `hil.sim.closed_loop` exactly: the same torque
commands (0x6071 per-mille) and the same joint positions (0x6064 counts) on the wire, cycle
for cycle, read back from the controller's and the plant's MCAP recordings, for both plant
timings (plant.timing = at_sync, the default, and after_step). The virtual
transport runs both nodes as threads of this process; Zenoh runs them as two processes on
loopback. (socketcan/vcan: tests/test_vcan_hil.py, inside the VM.)
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.analysis.wirelog import control_view, wire_cycles
from hil.apps import run as run_app
from hil.apps._simulate import run_one
from hil.fieldbus.layout import load_layout
from hil.model import load_arm
from hil.recording.reader import open_recording
from hil.scenario import load_scenario
from hil.sensors import SensorSuite
from hil.sim.closed_loop import Trace

pytestmark = pytest.mark.fmu

DURATION_S = 0.3
SCENARIO = "plane_4_1"


TIMINGS = ("at_sync", "after_step")


def _timing_set(timing: str) -> tuple[str, str]:
    return ("plant.timing", f'"{timing}"')


@pytest.fixture(scope="module")
def references(arm_fmu_path: Path) -> dict[str, Trace]:
    """The in-process closed loop's run for each plant timing."""
    out: dict[str, Trace] = {}
    for timing in TIMINGS:
        sc = load_scenario(SCENARIO, [("scenario.duration_s", str(DURATION_S)), _timing_set(timing)])
        assert sc.plant.timing == timing
        out[timing] = run_one(sc, "iftc")
    # One period of delay changes the run: the two references differ (a test of the switch).
    assert np.any(out["at_sync"].tau_cmd_wire != out["after_step"].tau_cmd_wire)
    return out


@pytest.fixture(scope="module")
def reference(references: dict[str, Trace]) -> Trace:
    return references["at_sync"]  # the drives' timing (what `_run` passes unless told)


def _run(out: Path, *argv: str) -> run_app.RunOutcome:
    """`hil run` of the scenario; at_sync unless argv names a plant timing (plane_4_1 ships
    with after_step, its paper result's timing; these tests cover the drives' timing)."""
    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    timing = () if any(a.startswith("plant.timing=") for a in argv) else ("--set", 'plant.timing="at_sync"')
    args = p.parse_args([SCENARIO, "--set", f"scenario.duration_s={DURATION_S}", "--out", str(out),
                         *timing, *argv])
    return run_app.execute(args)


def _assert_same_as_reference(out: Path, ref: Trace, layout: str = "canfd_1bus") -> None:
    sc = load_scenario(SCENARIO, [("scenario.duration_s", str(DURATION_S))])
    counts = SensorSuite.from_config(sc.sensors, load_arm()).encoder.encode_position(ref.q_rad)
    for process in ("controller", "plant"):
        cv = control_view(wire_cycles(open_recording(out / f"{process}.mcap"), load_layout(layout), process))
        assert cv.n_cycles == ref.tau_cmd_wire.shape[0], process
        diff = np.nonzero(np.any(cv.cmd_torque_permille != ref.tau_cmd_wire, axis=1))[0]
        assert diff.size == 0, f"{process}: first differing command at cycle {diff[:1]}"
        np.testing.assert_array_equal(cv.position_counts, counts, err_msg=process)
        assert np.any(cv.cmd_torque_permille != 0)  # a real run, not zeros on both sides


@pytest.mark.parametrize("timing", TIMINGS)
def test_lockstep_virtual_is_bit_exact(references: dict[str, Trace], timing: str, tmp_path: Path) -> None:
    reference = references[timing]
    key, value = _timing_set(timing)
    argv = ("--transport", "virtual", "--set", f"{key}={value}")
    outcome = _run(tmp_path, *argv)
    assert outcome.returncode == 0, outcome.message
    assert outcome.summary["cycles"] == reference.tau_cmd_wire.shape[0]
    _assert_same_as_reference(tmp_path, reference)


def test_joint_side_torque_runs_bit_exact_and_moves_the_arm_as_motor_side(
        references: dict[str, Trace], tmp_path: Path) -> None:
    """The default drives are geared (sensors.torque.side = "motor": 0x6071 per-mille of the
    motor's torque, joint torque = signed gear x motor torque). Joint-side drives instead:
    the HIL still matches the in-process loop bit for bit, and the arm moves as with the
    geared drives (within 1e-4 rad; the rated torques differ by the rounding to whole mN.m,
    and the sign of each command follows the gear: the motor turns the other way where the
    gear is negative). Plant timing after_step: the sign comparison is of the zero-delay loop
    (with one period of delay the two runs drift apart where the TDE rings)."""
    reference = references["after_step"]
    timing = _timing_set("after_step")
    side = ("sensors.torque.side", '"joint"')
    sc = load_scenario(SCENARIO, [("scenario.duration_s", str(DURATION_S)), side, timing])
    ref_joint = run_one(sc, "iftc")
    np.testing.assert_allclose(ref_joint.q_rad, reference.q_rad, atol=1e-4)
    gear_sign = np.sign([d.gear_ratio for d in load_arm().drives]).astype(np.int64)
    strong = np.abs(ref_joint.tau_cmd_wire) > 50  # per-mille; the TDE amplifies small differences
    assert strong.sum() > 100
    same_sign = np.sign(reference.tau_cmd_wire[strong]) == (np.sign(ref_joint.tau_cmd_wire) * gear_sign)[strong]
    assert same_sign.all()
    outcome = _run(tmp_path, "--transport", "virtual", "--set", f"{side[0]}={side[1]}",
                   "--set", f"{timing[0]}={timing[1]}")
    assert outcome.returncode == 0, outcome.message
    for process in ("controller", "plant"):
        cv = control_view(wire_cycles(open_recording(tmp_path / f"{process}.mcap"),
                                      load_layout("canfd_1bus"), process))
        np.testing.assert_array_equal(cv.cmd_torque_permille, ref_joint.tau_cmd_wire, err_msg=process)


@pytest.mark.zenoh
@pytest.mark.slow
def test_lockstep_zenoh_after_step_is_bit_exact(references: dict[str, Trace], tmp_path: Path) -> None:
    key, value = _timing_set("after_step")
    outcome = _run(tmp_path, "--transport", "zenoh", "--set", f"{key}={value}")
    assert outcome.returncode == 0, outcome.message
    _assert_same_as_reference(tmp_path, references["after_step"])


@pytest.mark.zenoh
@pytest.mark.slow
def test_lockstep_zenoh_two_processes_is_bit_exact(reference: Trace, tmp_path: Path) -> None:
    outcome = _run(tmp_path, "--transport", "zenoh")
    assert outcome.returncode == 0, outcome.message
    assert outcome.summary["transport"] == "zenoh"
    _assert_same_as_reference(tmp_path, reference)
    # Both processes report flat memory and their peaks.
    assert float(outcome.summary["controller_peak_rss_mib"]) > 0  # type: ignore[arg-type]
    assert float(outcome.summary["plant_peak_rss_mib"]) > 0  # type: ignore[arg-type]
    for who in ("controller", "plant"):  # the slope comes with its window and total change
        assert float(outcome.summary[f"{who}_rss_window_s"]) > 0  # type: ignore[arg-type]
        assert isinstance(outcome.summary[f"{who}_rss_change_kib"], int)
    # The cyclic collector stayed out of both loops and the loops left no cyclic garbage.
    for prefix in ("", "plant_"):
        assert outcome.summary[f"{prefix}gc_mode"] == "pause"
        assert outcome.summary[f"{prefix}gc_collections_in_loop"] == 0
        assert outcome.summary[f"{prefix}gc_frozen_objects"] > 0  # type: ignore[operator]
        assert outcome.summary[f"{prefix}gc_garbage_after_loop"] == 0


@pytest.mark.zenoh
@pytest.mark.slow
def test_three_bus_layout_same_over_virtual_and_zenoh(tmp_path: Path, arm_fmu_path: Path) -> None:
    """classical_3bus (no velocity TPDO: the controller differentiates positions) is
    deterministic across transports too."""
    a = _run(tmp_path / "v", "--transport", "virtual", "--layout", "classical_3bus")
    b = _run(tmp_path / "z", "--transport", "zenoh", "--layout", "classical_3bus")
    assert a.returncode == 0 and b.returncode == 0, (a.message, b.message)
    lay = load_layout("classical_3bus")
    cva = control_view(wire_cycles(open_recording(tmp_path / "v" / "controller.mcap"), lay, "controller"))
    cvb = control_view(wire_cycles(open_recording(tmp_path / "z" / "controller.mcap"), lay, "controller"))
    assert cva.n_cycles == cvb.n_cycles > 0
    np.testing.assert_array_equal(cva.cmd_torque_permille, cvb.cmd_torque_permille)
    np.testing.assert_array_equal(cva.position_counts, cvb.position_counts)


def test_bus_timing_model_delays_feedback_by_the_bus_time(reference: Trace, tmp_path: Path) -> None:
    """--bus-timing model: the plant releases each reply when the layout's bus would have
    delivered it, so every cycle's SYNC -> feedback latency is at least the bus time of one
    cycle (812.2 us on canfd_1bus at 1/5 Mbit/s, the F/T request included); the results stay
    bit for bit the same."""
    from hil.analysis.timing import controller_timing

    outcome = _run(tmp_path, "--transport", "virtual", "--bus-timing", "model")
    assert outcome.returncode == 0, outcome.message
    _assert_same_as_reference(tmp_path, reference)
    bus_ns = load_layout("canfd_1bus").buses[0].cycle_time_ns()
    assert bus_ns == pytest.approx(812_200)  # the figure the docstring quotes
    t = controller_timing(open_recording(tmp_path / "controller.mcap").controller_cycles(), 1_000_000)
    assert t.latency_ns.size == reference.tau_cmd_wire.shape[0] - 1
    assert t.latency_ns.min() >= bus_ns, (t.latency_ns.min(), bus_ns)


def test_run_with_missing_fmu_fails_with_a_clear_message(tmp_path: Path) -> None:
    outcome = _run(tmp_path, "--transport", "virtual", "--fmu", str(tmp_path / "nope.fmu"))
    assert outcome.returncode != 0
    assert "nope.fmu" in outcome.message and "build-fmu" in outcome.message


def test_cli_refuses_a_bad_override_before_starting(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", SCENARIO, "--set", "scenario.period_s=-1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "period_s" in r.stderr
    assert not (tmp_path / "controller.mcap").exists()


def test_sync_stream_ft_sensor_runs_end_to_end_and_measures_the_contact_force(
        reference: Trace, tmp_path: Path) -> None:
    """The second F/T model, `sync_stream` (the sensor sends both frames at every SYNC,
    unasked), in a lock-step run over the virtual transport: canfd_1bus with only the model
    changed. The controller sends no request frame; the sensor samples at SYNC as the polled
    one does, so the run is the closed loop's bit for bit, and the force the controller
    measured is the contact force (plane_4_1 starts 20.5 mm into a 1000 N/m plane)."""
    from hil.analysis.control import read_control_signals
    from hil.fieldbus.layout import LAYOUT_DIR

    text = (LAYOUT_DIR / "canfd_1bus.toml").read_text()
    assert 'model = "ati_netft"' in text
    lay_file = tmp_path / "canfd_1bus_stream.toml"
    lay_file.write_text(text.replace('model = "ati_netft"', 'model = "sync_stream"'))
    lay = load_layout(lay_file)
    ft = lay.buses[0].ft_sensor
    assert ft is not None and ft.model == "sync_stream" and not ft.polled
    outcome = _run(tmp_path / "run", "--transport", "virtual", "--layout", str(lay_file))
    assert outcome.returncode == 0, outcome.message
    assert outcome.summary["cycles"] == reference.tau_cmd_wire.shape[0]
    _assert_same_as_reference(tmp_path / "run", reference, layout=str(lay_file))
    rec = open_recording(tmp_path / "run" / "controller.mcap")
    # No request frame on the wire; both answer frames in every cycle.
    ids = [fr.msg.arbitration_id for fr in rec.iter_frames(bus="can0")]
    assert ft.base_id not in ids
    cv = control_view(wire_cycles(rec, lay, "controller"))
    assert cv.feedback_complete.all()
    # The force the controller measured: the contact force of every cycle, not zeros.
    w = read_control_signals(open_recording(tmp_path / "run" / "controller.mcap")).wrench_S
    assert w.shape[0] == reference.tau_cmd_wire.shape[0]
    np.testing.assert_array_equal(w[:, :3], reference.wrench_S_meas[:, :3])
    contact = np.linalg.norm(reference.wrench_W[:, :3], axis=1)
    assert contact.min() > 1.0  # in contact from cycle 0 (N)
    assert np.all(np.linalg.norm(w[:, :3], axis=1) > 1.0)
    np.testing.assert_allclose(np.linalg.norm(w[:, :3], axis=1), contact, atol=1.0)
