"""Scenario tests on the FMU (the reference plant): IFTC stable in 4.1 / 4.2 / 4.3 with its
steady force within 1 % of F_d; IC's steady force is the K_d K_e / (K_d + K_e) offset, not
F_d; AVIC converges with sigma inside its bound and fails outside it; the 6-D task works.

These are the paper's claims, made for its Simulink study's ideal zero-delay timing, so they run
with plant.timing = "after_step" (the shipped scenarios default to at_sync, one period of delay
as on real drives; docs/results.md has both)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from controller import make_controller
from hil.analysis.metrics import contact_force_n
from hil.model import ArmModel, load_arm
from hil.plant.fmu import ArmFmu
from hil.scenario import Scenario, load_scenario, parse_overrides, plant_parameters
from hil.sensors import SensorSuite
from hil.sim.closed_loop import Trace, run_closed_loop

pytestmark = [pytest.mark.slow, pytest.mark.fmu]


def _run(fmu: Path, arm: ArmModel, sc: Scenario, kind: str) -> tuple[Trace, np.ndarray]:
    params = plant_parameters(sc, [d.viscous_nm_s_rad for d in arm.drives], [d.coulomb_nm for d in arm.drives])
    ctrl = make_controller(kind, sc.controller, load_arm(payload_mass_kg=sc.controller_model.payload_mass_kg),
                           sc.scenario.period_s)
    with ArmFmu(fmu, parameters=params, q0_rad=np.array(sc.start.q_rad)) as plant:
        tr = run_closed_loop(plant, ctrl, SensorSuite.from_config(sc.sensors, arm), sc.environment,
                             sc.scenario.period_s, sc.n_steps, timing="after_step")
    assert tr.diverged_at_s is None
    return tr, contact_force_n(tr, sc.environment.normal, sc.environment.material_side)


def _mean_before(tr: Trace, f: np.ndarray, t_end: float, window_s: float = 0.3) -> float:
    sel = (tr.t_s > t_end - window_s) & (tr.t_s <= t_end - 1e-9)
    return float(np.mean(f[sel]))


def test_iftc_plane_tracks_fd_after_every_stiffness_switch(arm_fmu_path: Path, arm: ArmModel) -> None:
    sc = load_scenario("plane_4_1")
    tr, f = _run(arm_fmu_path, arm, sc, "iftc")
    for t_end in (2.0, 4.0, 6.0, 8.0):
        assert _mean_before(tr, f, t_end) == pytest.approx(10.0, rel=0.01)
    assert np.max(np.abs(f[tr.t_s > 7.5] - 10.0)) < 0.5


@pytest.mark.parametrize(("name", "duration_s"), [("slope_4_2", 3.0), ("sinusoid_4_3", 4.0)])
def test_iftc_moving_surfaces_track_fd(arm_fmu_path: Path, arm: ArmModel, name: str, duration_s: float) -> None:
    sc = load_scenario(name, parse_overrides([f"scenario.duration_s={duration_s}"]))
    tr, f = _run(arm_fmu_path, arm, sc, "iftc")
    assert _mean_before(tr, f, duration_s, 0.5) == pytest.approx(10.0, rel=0.01)
    assert np.max(np.abs(f[tr.t_s > duration_s - 0.5] - 10.0)) < 0.5


def test_ic_steady_force_is_the_impedance_offset_not_fd(arm_fmu_path: Path, arm: ArmModel) -> None:
    sc = load_scenario("plane_4_1", parse_overrides(["scenario.duration_s=2.0"]))
    tr, f = _run(arm_fmu_path, arm, sc, "ic")
    k_d, k_e, depth = 10.0, 1000.0, 0.010
    expected = k_d * k_e / (k_d + k_e) * depth  # 0.099 N: X_d is 10 mm inside the surface
    assert _mean_before(tr, f, 2.0) == pytest.approx(expected, rel=0.10)
    assert _mean_before(tr, f, 2.0) < 0.02 * sc.task.desired_force_n


def test_avic_converges_inside_sigma_bound_and_fails_outside(arm_fmu_path: Path, arm: ArmModel) -> None:
    # bound: sigma / L < B_d / M_d, i.e. sigma < 0.03 at L = 1 ms, B_d = 30, M_d = 1
    bound = 1e-3 * 30.0 / 1.0
    good = load_scenario("plane_4_1", parse_overrides(["scenario.duration_s=2.0", "controller.sigma=0.01"]))
    assert good.controller.sigma < bound
    tr, f = _run(arm_fmu_path, arm, good, "avic")
    assert _mean_before(tr, f, 2.0, 0.5) == pytest.approx(10.0, rel=0.01)
    bad = load_scenario("plane_4_1", parse_overrides(["scenario.duration_s=2.0", "controller.sigma=0.06"]))
    assert bad.controller.sigma > bound
    tr, f = _run(arm_fmu_path, arm, bad, "avic")
    tail = f[tr.t_s > 1.5]
    assert math.sqrt(float(np.mean((tail - 10.0) ** 2))) > 3.0  # it bounces off and never settles


def test_iftc_6d_task_from_q5_45deg(arm_fmu_path: Path, arm: ArmModel) -> None:
    sc = load_scenario("plane_4_1", parse_overrides([
        "scenario.duration_s=1.5", "controller.task=6d", f"start.q_rad=[0,0,0,0,{math.pi / 4},0]"]))
    tr, f = _run(arm_fmu_path, arm, sc, "iftc")
    assert _mean_before(tr, f, 1.5) == pytest.approx(10.0, rel=0.01)
    # attitude held: the 6-D error's rotational part stays small
    assert np.max(np.abs(tr.internals["e"][-300:, 3:])) < 1e-3


def test_results_md_settling_ordering_and_steady_errors(arm_fmu_path: Path) -> None:
    """docs/results.md, 4.2 slope, with the table's timing (`hil sim --set
    plant.timing=after_step`; 4.2 ships with at_sync): IFTC settles in 0.25 s, AVIC in 0.40 s,
    IC's penetration in 1.55 s and IC's force never (IFTC < AVIC < IC); IFTC's steady force
    error is below 0.002 N; IC's steady force is the impedance offset K_d K_e / (K_d + K_e)
    x 10 mm, so its error is that minus F_d. Tolerances: +-0.03 s / +-0.04 s / +-0.03 s on the
    settling times (a change of the loop moves them by ms; at_sync gives IC 1.48 s, outside),
    the stated 0.002 N for IFTC."""
    from hil.apps._simulate import metrics_of, run_one

    sc = load_scenario("slope_4_2", parse_overrides(["plant.timing=after_step"]))
    m = {kind: metrics_of(sc, kind, run_one(sc, kind)) for kind in ("iftc", "avic", "ic")}
    (iftc,), (avic,), (ic,) = m["iftc"].segments, m["avic"].segments, m["ic"].segments
    assert iftc.settle_force_s == pytest.approx(0.25, abs=0.03)
    assert avic.settle_force_s == pytest.approx(0.40, abs=0.04)
    assert ic.settle_force_s is None  # "never": IC does not track force
    assert ic.settle_pen_s == pytest.approx(1.55, abs=0.03)
    assert iftc.settle_force_s is not None and avic.settle_force_s is not None
    assert ic.settle_pen_s is not None and iftc.settle_pen_s is not None and avic.settle_pen_s is not None
    assert iftc.settle_force_s < avic.settle_force_s < ic.settle_pen_s
    assert iftc.settle_pen_s < avic.settle_pen_s
    assert abs(m["iftc"].steady_force_error_n) < 0.002
    assert abs(m["avic"].steady_force_error_n) < 0.005
    k_d, k_e, depth = sc.controller.k_d_n_m[1], sc.environment.stiffness(5.0), 0.010
    offset = k_d * k_e / (k_d + k_e) * depth  # 0.099 N
    assert m["ic"].steady_force_error_n == pytest.approx(offset - sc.task.desired_force_n, abs=0.005)
    # "least force oscillation": RMS force error IFTC < AVIC << IC.
    assert m["iftc"].force_rms_error_n < m["avic"].force_rms_error_n < 0.5 * m["ic"].force_rms_error_n
