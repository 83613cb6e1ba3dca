"""PyArmPlant (the Python reference plant) against the compiled FMU, and its own input checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.plant.fmu import ArmFmu
from hil.plant.pyplant import PyArmPlant, substeps


def test_substeps_tolerates_float_ratio() -> None:
    assert substeps(1e-3, 1e-4) == 10
    assert substeps(1e-3, 3e-4) == 4
    assert substeps(1e-5, 1e-4) == 1


@pytest.mark.parametrize(("params", "match"), [
    ({"h_internal": 0.0}, "h_internal"),
    ({"env_material_side": 0}, "env_material_side"),
    ({"payload_mass": -1.0}, "payload_mass"),
    ({"nope": 1.0}, "unknown plant parameter"),
])
def test_bad_parameters(params: dict[str, float], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        PyArmPlant(parameters=params)


def test_bad_step_inputs() -> None:
    p = PyArmPlant()
    with pytest.raises(ConfigError, match="finite"):
        p.step(np.array([0, 0, np.nan, 0, 0, 0.0]), 1e-3)
    with pytest.raises(ConfigError, match="dt_s"):
        p.step(np.zeros(6), 0.0)
    with pytest.raises(ConfigError, match="K_e"):
        p.set_environment(0.0, 0.0, -5.0, 0.0)


@pytest.mark.fmu
@pytest.mark.parametrize("integrator", [0, 1])
def test_same_trajectory_as_fmu_with_contact_friction_payload(arm_fmu_path: Path, integrator: int) -> None:
    params: dict[str, float | int | bool] = {
        "env_material_side": -1, "payload_mass": 1.5, "integrator": integrator,
        **{f"friction_viscous_{i}": 0.5 for i in range(1, 7)},
        **{f"friction_coulomb_{i}": 1.0 for i in range(1, 7)},
        "friction_coulomb_vel_eps": 0.01,
    }
    q0 = np.array([0.0, -0.05, 0.05, 0.0, 0.7, 0.0])  # tool 15.5 mm into the material
    rng = np.random.default_rng(3)
    with ArmFmu(arm_fmu_path, parameters=params, q0_rad=q0) as f:
        p = PyArmPlant(parameters=params, q0_rad=q0)
        for plant in (f, p):
            plant.set_environment(-0.135, 0.0, 3000.0, 20.0)
        taus = rng.uniform(-30, 30, (150, 6)) + np.array([0, 190, 60, 0, 0, 0])
        max_force = 0.0
        for tau in taus:
            yf = f.step(tau, 1e-3)
            yp = p.step(tau, 1e-3)
            np.testing.assert_allclose(yf.wrench_W, yp.wrench_W, rtol=1e-6, atol=1e-6)
            max_force = max(max_force, float(np.abs(yf.wrench_W).max()))
        assert yp.t_s == pytest.approx(yf.t_s)
        np.testing.assert_allclose(yf.q_rad, yp.q_rad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(yf.dq_rad_s, yp.dq_rad_s, rtol=0, atol=1e-7)
        np.testing.assert_allclose(yf.wrench_W, yp.wrench_W, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(yf.wrench_S, yp.wrench_S, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(yf.quat_WE, yp.quat_WE, atol=1e-9)
        np.testing.assert_allclose(yf.energy_kinetic_j, yp.energy_kinetic_j, rtol=1e-7)
        np.testing.assert_allclose(yf.tau_applied_nm, yp.tau_applied_nm, rtol=1e-7, atol=1e-7)
        assert max_force > 5.0  # the run really was in contact
