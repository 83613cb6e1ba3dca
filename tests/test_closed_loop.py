"""The canonical cycle (docs/contracts.md §3) with a scripted plant: order of calls, integer wire,
torque actual = the torque applied over the last step, clamping, both plant timings
(after_step: u_k acts over [t_k, t_k+1]; at_sync: one period later), bit-for-bit determinism."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pytest

from hil.errors import SafetyStop
from hil.model import ArmModel
from hil.scenario import EnvironmentConfig, SensorConfig, TorqueConfig
from hil.sensors import Measurement, SensorSuite
from hil.sim.closed_loop import environment_at, run_closed_loop


@dataclass(frozen=True)
class _Out:
    t_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    wrench_S: np.ndarray
    wrench_W: np.ndarray
    p_WE: np.ndarray
    penetration_m: float


class _ToyPlant:
    """A decoupled double integrator per joint with a spring 'contact' on joint 2."""

    def __init__(self) -> None:
        self.q = np.zeros(6)
        self.dq = np.zeros(6)
        self.t = 0.0
        self.log: list[tuple[str, object]] = []

    def set_environment(self, surface_pos_m: float, surface_vel_m_s: float, stiffness_n_m: float,
                        damping_n_s_m: float) -> None:
        self.log.append(("env", (surface_pos_m, stiffness_n_m)))

    def outputs(self) -> _Out:
        w = np.array([0.0, -3.0 * self.q[1], 0.0, 0.0, 0.0, 0.0])
        return _Out(self.t, self.q.copy(), self.dq.copy(), w, w, np.zeros(3), float(self.q[1]))

    def step(self, tau_nm: np.ndarray, dt_s: float) -> _Out:
        self.log.append(("step", tau_nm.copy()))
        self.dq += dt_s * tau_nm
        self.q += dt_s * self.dq
        self.t += dt_s
        return self.outputs()


class _Scripted:
    def __init__(self, taus: list[np.ndarray]) -> None:
        self.taus = taus
        self.seen: list[Measurement] = []

    def update(self, m: Measurement) -> np.ndarray:
        self.seen.append(m)
        return self.taus[len(self.seen) - 1]

    def internals(self) -> Mapping[str, np.ndarray]:
        return {"X": np.zeros(3)}


def _env() -> EnvironmentConfig:
    return EnvironmentConfig(stiffness_n_m=(1000.0, 3000.0), stiffness_switch_s=(0.0015,))


def test_cycle_order_wire_and_torque_actual(arm: ArmModel) -> None:
    # Joint-side drives: 1000 per-mille is the URDF effort limit exactly (round numbers).
    sensors = SensorSuite.from_config(SensorConfig(torque=TorqueConfig(side="joint")), arm)
    taus = [np.array([10.0, 500.0, -0.149, 0.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0, 0.0, 0.0, 99.0]),
            np.zeros(6)]
    plant, ctrl = _ToyPlant(), _Scripted(taus)
    tr = run_closed_loop(plant, ctrl, sensors, _env(), 1e-3, 3, internals_keys=("X",), timing="after_step")
    # env at t0 before outputs(), then per cycle env before step
    kinds = [k for k, _ in plant.log]
    assert kinds == ["env", "env", "step", "env", "step", "env", "step"]
    assert [v[1] for k, v in plant.log if k == "env"] == [1000.0, 1000.0, 1000.0, 3000.0]  # type: ignore[index]
    # applied = per-mille quantized and clamped at the URDF effort limit (400 N.m on joint 2)
    np.testing.assert_allclose(tr.tau_applied_nm[0], [9.9, 400.0, -0.2, 0.0, 0.0, 0.0])  # -0.149/200 -> -1 per-mille
    np.testing.assert_array_equal(tr.tau_cmd_wire[0], [33, 1000, -1, 0, 0, 0])
    np.testing.assert_array_equal(tr.saturated[0], [False, True, False, False, False, False])
    np.testing.assert_allclose(tr.tau_applied_nm[1][5], 50.0)  # wrist clamp at 50 N.m
    # torque actual seen by the controller: zero first, then the previous command, decoded
    np.testing.assert_array_equal(ctrl.seen[0].tau_prev_nm, np.zeros(6))
    np.testing.assert_allclose(ctrl.seen[1].tau_prev_nm, tr.tau_applied_nm[0])
    np.testing.assert_allclose(ctrl.seen[2].tau_prev_nm, tr.tau_applied_nm[1])
    assert [m.t_ns for m in ctrl.seen] == [0, 1_000_000, 2_000_000]
    # the controller saw decoded encoder values, not the plant's floats
    enc = sensors.encoder
    np.testing.assert_array_equal(ctrl.seen[2].q_rad, enc.decode_position(enc.encode_position(tr.q_rad[2])))


def test_at_sync_applies_each_command_one_period_later(arm: ArmModel) -> None:
    """at_sync: the command computed from SYNC k's sample is latched at SYNC k+1 and acts over
    [t_k+1, t_k+2]; the step over [t_0, t_1] runs with zero torque (the enable sequence's), and
    the torque actual at SYNC k is the torque applied over the step that ended at t_k."""
    sensors = SensorSuite.from_config(SensorConfig(torque=TorqueConfig(side="joint")), arm)
    taus = [np.array([10.0, 500.0, -0.149, 0.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0, 0.0, 0.0, 99.0]),
            np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(6)]
    plant, ctrl = _ToyPlant(), _Scripted(taus)
    tr = run_closed_loop(plant, ctrl, sensors, _env(), 1e-3, 4, internals_keys=(), timing="at_sync")
    steps = [v for k, v in plant.log if k == "step"]
    assert len(steps) == 4
    np.testing.assert_array_equal(steps[0], np.zeros(6))
    # the wire still carries u_k at cycle k, quantized and clamped as before
    np.testing.assert_array_equal(tr.tau_cmd_wire[0], [33, 1000, -1, 0, 0, 0])
    for k in range(1, 4):
        np.testing.assert_array_equal(steps[k], sensors.decode_command(tr.tau_cmd_wire[k - 1]))
        np.testing.assert_array_equal(tr.tau_applied_nm[k], steps[k])
    np.testing.assert_array_equal(tr.tau_applied_nm[0], np.zeros(6))
    # torque actual: zero at SYNC 0 and 1, then the command of two cycles before
    np.testing.assert_array_equal(ctrl.seen[0].tau_prev_nm, np.zeros(6))
    np.testing.assert_array_equal(ctrl.seen[1].tau_prev_nm, np.zeros(6))
    np.testing.assert_allclose(ctrl.seen[2].tau_prev_nm, tr.tau_applied_nm[1])
    np.testing.assert_allclose(ctrl.seen[3].tau_prev_nm, tr.tau_applied_nm[2])
    # the plant state sampled at SYNC 1 is the zero-torque step's: the arm has not moved
    np.testing.assert_array_equal(tr.q_rad[1], np.zeros(6))
    assert np.any(tr.q_rad[2] != 0.0)


def test_unknown_timing_is_refused(arm: ArmModel) -> None:
    from hil.errors import ConfigError

    sensors = SensorSuite.ideal_for(arm)
    with pytest.raises(ConfigError, match="at_sync"):
        run_closed_loop(_ToyPlant(), _Scripted([np.zeros(6)]), sensors, _env(), 1e-3, 1, timing="before")


@pytest.mark.parametrize("timing", ["at_sync", "after_step"])
def test_bit_for_bit_reproducible(arm: ArmModel, timing: str) -> None:
    sensors = SensorSuite.from_config(SensorConfig(), arm)
    rng = np.random.default_rng(0)
    taus = [rng.normal(0, 20, 6) for _ in range(50)]
    a = run_closed_loop(_ToyPlant(), _Scripted(taus), sensors, _env(), 1e-3, 50, internals_keys=(), timing=timing)
    b = run_closed_loop(_ToyPlant(), _Scripted(taus), sensors, _env(), 1e-3, 50, internals_keys=(), timing=timing)
    np.testing.assert_array_equal(a.wrench_S_meas, b.wrench_S_meas)
    np.testing.assert_array_equal(a.tau_cmd_wire, b.tau_cmd_wire)
    np.testing.assert_array_equal(a.q_rad, b.q_rad)


def test_nonfinite_command_is_a_safety_stop(arm: ArmModel) -> None:
    sensors = SensorSuite.ideal_for(arm)
    with pytest.raises(SafetyStop, match="non-finite"):
        run_closed_loop(_ToyPlant(), _Scripted([np.full(6, np.nan)]), sensors, _env(), 1e-3, 1)


def test_environment_at_follows_schedule() -> None:
    env = EnvironmentConfig(surface_rate_m_s=0.01, stiffness_n_m=(1.0, 2.0), stiffness_switch_s=(1.0,))
    e = environment_at(env, 1.5)
    assert e.surface_pos_m == pytest.approx(-0.115) and e.stiffness_n_m == 2.0 and e.damping_n_s_m == 2.0
