"""The arm FMU against Pinocchio in Python and closed-form physics (issue 2, "What it must show").

Every reference here is computed independently of the FMU: `pinocchio.aba` on
`hil.model.load_arm()` for the dynamics, the paper's eq. 34 re-derived from the tool pose for
the contact, J^T F_e through the frame Jacobian (not through an external force) for the
contact's effect on the joints.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from hil.errors import FmuError
from hil.model import ArmModel, load_arm
from hil.plant.fmu import ArmFmu

pytestmark = pytest.mark.fmu

N = 6


class RawFmu:
    """fmpy's FMU2Slave with name -> value reference, re-initialised by fmi2Reset."""

    def __init__(self, path: Path) -> None:
        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.dir = tempfile.mkdtemp(prefix="rawfmu_")
        extract(str(path), self.dir)
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.dir,
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="raw")
        self.fmu.instantiate()
        self.first = True

    def init(self, reals: dict[str, float], ints: dict[str, int] | None = None,
             bools: dict[str, bool] | None = None) -> None:
        if not self.first:
            self.fmu.reset()
        self.first = False
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        if reals:
            self.fmu.setReal([self.vr[k] for k in reals], list(reals.values()))
        if ints:
            self.fmu.setInteger([self.vr[k] for k in ints], list(ints.values()))
        if bools:
            self.fmu.setBoolean([self.vr[k] for k in bools], list(bools.values()))
        self.fmu.exitInitializationMode()

    def get(self, names: list[str]) -> np.ndarray:
        return np.array(self.fmu.getReal([self.vr[n] for n in names]))

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()
        shutil.rmtree(self.dir, ignore_errors=True)


def names(prefix: str) -> list[str]:
    return [f"{prefix}_{i}" for i in range(1, N + 1)]


def state_reals(q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> dict[str, float]:
    d: dict[str, float] = {}
    d.update(zip(names("q0"), q.tolist(), strict=True))
    d.update(zip(names("dq0"), v.tolist(), strict=True))
    d.update(zip(names("tau"), tau.tolist(), strict=True))
    return d


@pytest.fixture(scope="module")
def raw(arm_fmu_path: Path) -> Iterator[RawFmu]:
    r = RawFmu(arm_fmu_path)
    yield r
    r.close()


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b)) / max(float(np.linalg.norm(b)), 1e-12)


# ------------------------------------------------------------------------------ dynamics


def test_ddq_matches_pinocchio_aba_on_random_states(raw: RawFmu, arm: ArmModel) -> None:
    rng = np.random.default_rng(7)
    data = arm.new_data()
    worst = 0.0
    for _ in range(120):
        q = rng.uniform(-np.pi, np.pi, N)
        v = rng.uniform(-2.0, 2.0, N)
        tau = rng.uniform(-80.0, 80.0, N)
        raw.init(state_reals(q, v, tau))
        ddq = raw.get(names("ddq"))
        ref = pin.aba(arm.model, data, q, v, tau)
        worst = max(worst, rel_err(ddq, ref))
        np.testing.assert_array_equal(raw.get(names("tau_applied")), tau)
    assert worst < 1e-9, worst


def test_ddq_with_friction_and_payload(raw: RawFmu) -> None:
    """Friction subtracts b v + c tanh(v/eps); the payload is a point mass at the tool point."""
    arm_p = load_arm(payload_mass_kg=2.5)
    data = arm_p.new_data()
    rng = np.random.default_rng(8)
    b = np.array([5.8, 9.5, 4.0, 0.41, 0.43, 0.22])
    c = np.array([24.7, 13.6, 7.1, 0.85, 0.67, 0.30])
    eps = 0.05
    for _ in range(30):
        q = rng.uniform(-np.pi, np.pi, N)
        v = rng.uniform(-0.2, 0.2, N)  # inside and outside the tanh smoothing band
        tau = rng.uniform(-80.0, 80.0, N)
        reals = state_reals(q, v, tau)
        reals.update(zip(names("friction_viscous"), b.tolist(), strict=True))
        reals.update(zip(names("friction_coulomb"), c.tolist(), strict=True))
        reals["friction_coulomb_vel_eps"] = eps
        reals["payload_mass"] = 2.5
        raw.init(reals)
        tau_app = tau - b * v - c * np.tanh(v / eps)
        np.testing.assert_allclose(raw.get(names("tau_applied")), tau_app, rtol=1e-13, atol=1e-12)
        ref = pin.aba(arm_p.model, data, q, v, tau_app)
        assert rel_err(raw.get(names("ddq")), ref) < 1e-9


def test_gravity_torque_at_zero_holds_the_arm(arm_fmu_path: Path, arm: ArmModel) -> None:
    data = arm.new_data()
    g0 = pin.computeGeneralizedGravity(arm.model, data, np.zeros(N))
    # Joint 2 carries link 2 (17.4 kg, c.o.m. 0.7162 m out along x) and everything beyond it.
    assert 180.0 < g0[1] < 200.0 and abs(g0[0]) < 1e-12
    with ArmFmu(arm_fmu_path) as f:
        y = f.outputs()
        # With no torque the arm falls: ddq = -M^-1 g.
        M = pin.crba(arm.model, data, np.zeros(N))
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(y.ddq_rad_s2, -np.linalg.solve(M, g0), rtol=1e-9, atol=1e-12)
        for _ in range(1000):
            y = f.step(g0, 1e-3)
        assert np.abs(y.ddq_rad_s2).max() < 1e-9
        assert np.abs(y.q_rad).max() < 1e-9 and np.abs(y.dq_rad_s).max() < 1e-9
        np.testing.assert_allclose(y.p_WE, [1.1003, -0.1505, 0.645], atol=1e-9)
        np.testing.assert_allclose(y.quat_WE, [1, 0, 0, 0], atol=1e-9)


def test_free_fall_from_rest(arm_fmu_path: Path, arm: ArmModel) -> None:
    """Short times: q = a0 t^2/2 (+ O(t^3)); longer: energy is exchanged, not created."""
    data = arm.new_data()
    a0 = pin.aba(arm.model, data, np.zeros(N), np.zeros(N), np.zeros(N))
    with ArmFmu(arm_fmu_path) as f:
        e0 = f.outputs().energy_potential_j
        y = f.step(np.zeros(N), 1e-3)
        np.testing.assert_allclose(y.q_rad, 0.5 * a0 * 1e-6, rtol=1e-3, atol=1e-12)
        np.testing.assert_allclose(y.dq_rad_s, a0 * 1e-3, rtol=1e-3, atol=1e-12)
        for _ in range(299):
            y = f.step(np.zeros(N), 1e-3)
        # Joint 2 falls (negative, the arm points along +x), the tool point drops.
        assert y.q_rad[1] < -0.3 and y.p_WE[2] < 0.645 - 0.1
        assert y.energy_kinetic_j > 10.0
        total = y.energy_kinetic_j + y.energy_potential_j
        assert abs(total - e0) < 1e-8 * abs(e0)


@pytest.mark.slow
def test_energy_drift_rk4_below_1e6_over_10s(arm_fmu_path: Path) -> None:
    q0 = np.array([0.3, -0.5, 0.4, 0.2, 0.6, 0.1])
    dq0 = np.array([0.5, -0.5, 0.8, 1.0, -1.0, 1.0])
    with ArmFmu(arm_fmu_path, q0_rad=q0, dq0_rad_s=dq0) as f:
        y = f.outputs()
        e0 = y.energy_kinetic_j + y.energy_potential_j
        drift = 0.0
        for _ in range(10_000):
            y = f.step(np.zeros(N), 1e-3)
            drift = max(drift, abs(y.energy_kinetic_j + y.energy_potential_j - e0))
        assert y.t_s == pytest.approx(10.0)
    assert drift / abs(e0) < 1e-6, drift / abs(e0)


def test_semi_implicit_euler_option_runs_and_is_first_order(arm_fmu_path: Path) -> None:
    """Euler's error vs RK4 shrinks ~10x for a 10x smaller internal step."""
    q0 = np.array([0.3, -0.5, 0.4, 0.2, 0.6, 0.1])
    errs = []
    with ArmFmu(arm_fmu_path, q0_rad=q0, parameters={"h_internal": 1e-5}) as ref:
        for _ in range(100):
            yr = ref.step(np.zeros(N), 1e-3)
    for h in (1e-4, 1e-5):
        with ArmFmu(arm_fmu_path, q0_rad=q0, parameters={"integrator": 1, "h_internal": h}) as f:
            for _ in range(100):
                y = f.step(np.zeros(N), 1e-3)
        errs.append(np.abs(y.q_rad - yr.q_rad).max())
    assert 5.0 < errs[0] / errs[1] < 20.0, errs


# ------------------------------------------------------------------------------ contact


def eq34(p: np.ndarray, vel: np.ndarray, n: np.ndarray, side: int, x_e: float, v_e: float,
         k_e: float, b_e: float, no_pull: bool) -> tuple[np.ndarray, float]:
    """The paper's eq. 34, written out again for the test: F_e (tool on environment), dx."""
    dx = side * (n @ p - x_e)
    if dx <= 0:
        return np.zeros(3), dx
    force = k_e * dx + b_e * side * (n @ vel - v_e)
    if no_pull:
        force = max(force, 0.0)
    return side * force * n, dx


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("no_pull", [True, False])
def test_contact_force_matches_eq34(raw: RawFmu, arm: ArmModel, side: int, no_pull: bool) -> None:
    rng = np.random.default_rng(100 + side + 2 * no_pull)
    n_raw = np.array([0.3, 1.0, -0.2])
    n = n_raw / np.linalg.norm(n_raw)
    data = arm.new_data()
    seen = {"in": 0, "out": 0, "clamped": 0, "pulling": 0}
    for _ in range(40):
        q = rng.uniform(-1.5, 1.5, N)
        v = rng.uniform(-1.0, 1.0, N)
        tau = rng.uniform(-50.0, 50.0, N)
        pin.forwardKinematics(arm.model, data, q, v)
        pin.updateFramePlacements(arm.model, data)
        p = data.oMf[arm.tool_frame_id].translation.copy()
        vel = pin.getFrameVelocity(arm.model, data, arm.tool_frame_id,
                                   pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).linear.copy()
        dx_target = rng.uniform(-0.01, 0.03)
        x_e = float(n @ p - side * dx_target)
        v_e = float(rng.uniform(-0.5, 0.5))
        k_e, b_e = 3000.0, float(rng.uniform(0.0, 400.0))
        reals = state_reals(q, v, tau)
        reals.update(env_normal_x=n_raw[0], env_normal_y=n_raw[1], env_normal_z=n_raw[2],
                     env_surface_pos=x_e, env_surface_vel=v_e, env_stiffness=k_e, env_damping=b_e)
        raw.init(reals, ints={"env_material_side": side}, bools={"env_no_pull": no_pull})
        f_ref, dx = eq34(p, vel, n, side, x_e, v_e, k_e, b_e, no_pull)
        f_W = raw.get(["f_W_x", "f_W_y", "f_W_z"])
        np.testing.assert_allclose(f_W, f_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(raw.get(["penetration"])[0], dx, atol=1e-12)
        np.testing.assert_allclose(raw.get(["m_W_x", "m_W_y", "m_W_z"]), 0.0, atol=0)
        R = data.oMf[arm.tool_frame_id].rotation
        np.testing.assert_allclose(raw.get(["f_S_x", "f_S_y", "f_S_z"]), R.T @ f_ref, rtol=1e-9, atol=1e-9)
        # The joints feel -J^T F_e: computed through the Jacobian, not through an external force.
        J = pin.computeFrameJacobian(arm.model, data, q, arm.tool_frame_id,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        ref = pin.aba(arm.model, data, q, v, tau - J.T @ f_ref)
        assert rel_err(raw.get(names("ddq")), ref) < 1e-9
        undamped = k_e * dx + b_e * side * (n @ vel - v_e)
        seen["in" if dx > 0 else "out"] += 1
        if dx > 0 and undamped < 0:
            seen["clamped" if no_pull else "pulling"] += 1
            if no_pull:
                assert np.all(f_W == 0.0)
            else:
                assert side * (n @ f_W) < 0  # a pulling surface, as asked
    assert seen["in"] > 10 and seen["out"] > 3, seen


def test_resting_on_surface_in_equilibrium(arm_fmu_path: Path, arm: ArmModel) -> None:
    """The paper's start: material fills y < -0.130, tool at y = -0.1505 -> 20.5 N at K_e = 1000.

    Holding with tau = g(q0) + J^T F_e keeps the arm still, the sensor reads the pressing force.
    """
    data = arm.new_data()
    q0 = np.zeros(N)
    g0 = pin.computeGeneralizedGravity(arm.model, data, q0)
    J = pin.computeFrameJacobian(arm.model, data, q0, arm.tool_frame_id,
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    f_e = np.array([0.0, -20.5, 0.0, 0.0, 0.0, 0.0])
    tau = g0 + J.T @ f_e
    with ArmFmu(arm_fmu_path, parameters={"env_material_side": -1}) as f:
        f.set_environment(-0.130, 0.0, 1000.0, 2.0)
        y = f.outputs()
        np.testing.assert_allclose(y.penetration_m, 0.0205, atol=1e-12)
        np.testing.assert_allclose(y.wrench_W, f_e, atol=1e-9)
        np.testing.assert_allclose(y.wrench_S, f_e, atol=1e-9)  # R = I at q0
        for _ in range(500):
            y = f.step(tau, 1e-3)
        assert np.abs(y.q_rad).max() < 1e-9
        np.testing.assert_allclose(y.wrench_W, f_e, atol=1e-6)
        # Pushing harder (+5 N along -y at the tool) starts to press the tool in.
        tau_more = g0 + J.T @ np.array([0.0, -25.5, 0.0, 0.0, 0.0, 0.0])
        for _ in range(50):
            y = f.step(tau_more, 1e-3)
        assert y.v_WE[1] < 0.0 and y.penetration_m > 0.0205


def test_pushing_harder_settles_at_the_eq34_spring_balance(arm_fmu_path: Path, arm: ArmModel) -> None:
    """Holding tau = g(q) + J(q)^T F - D dq with F = 25.5 N into the surface: at rest, eq. 34
    gives K_e dx = 25.5 N, so dx = 25.5 mm, 5 mm deeper than the 20.5 mm start. (The joint
    damping D and B_e = 150 N.s/m only end the transient: both vanish at rest. With the
    paper's B_e = 2 the surface rings for tens of seconds.)"""
    data = arm.new_data()
    k_e, b_e, x_e = 1000.0, 150.0, -0.130
    push = np.array([0.0, -25.5, 0.0, 0.0, 0.0, 0.0])
    with ArmFmu(arm_fmu_path, parameters={"env_material_side": -1}) as f:
        f.set_environment(x_e, 0.0, k_e, b_e)
        y = f.outputs()
        y0_m = float(y.p_WE[1])
        np.testing.assert_allclose(y.penetration_m, 0.0205, atol=1e-12)
        for _ in range(2500):
            q = y.q_rad
            g = pin.computeGeneralizedGravity(arm.model, data, q)
            J = pin.computeFrameJacobian(arm.model, data, q, arm.tool_frame_id,
                                         pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            y = f.step(g + J.T @ push - 2.0 * y.dq_rad_s, 1e-3)
        assert abs(y.v_WE[1]) < 1e-5  # at rest along the normal
        # Eq. 34 from the tool pose (material below x_e, normal +y): dx = -(p_y - x_e).
        dx = -(float(y.p_WE[1]) - x_e)
        assert dx == pytest.approx(25.5 / k_e, abs=1e-6)
        assert y.penetration_m == pytest.approx(dx, abs=1e-12)
        assert float(y.p_WE[1]) - y0_m == pytest.approx(-0.005, abs=1e-6)  # 5 mm deeper
        f_y = -(k_e * dx + b_e * -float(y.v_WE[1]))  # the spring-damper force, world y
        np.testing.assert_allclose(y.wrench_W, [0.0, f_y, 0.0, 0.0, 0.0, 0.0], atol=1e-9)
        assert f_y == pytest.approx(-25.5, abs=2e-3)


# ------------------------------------------------------------------------------ bad input


def test_nan_torque_is_refused_and_state_untouched(arm_fmu_path: Path) -> None:
    with ArmFmu(arm_fmu_path) as f, ArmFmu(arm_fmu_path) as ref:
        f.step(np.ones(N), 1e-3)
        ref.step(np.ones(N), 1e-3)
        before = f.outputs()
        bad = np.ones(N)
        bad[2] = np.nan
        with pytest.raises(FmuError, match=r"tau_3 = nan rejected: must be finite"):
            f.step(bad, 1e-3)
        bad[2] = np.inf
        with pytest.raises(FmuError, match=r"tau_3 = inf"):
            f.step(bad, 1e-3)
        after = f.outputs()
        np.testing.assert_array_equal(after.q_rad, before.q_rad)
        np.testing.assert_array_equal(after.tau_applied_nm, before.tau_applied_nm)
        # ...and the instance carries on exactly as one that never saw the bad value.
        np.testing.assert_array_equal(f.step(np.ones(N), 1e-3).q_rad, ref.step(np.ones(N), 1e-3).q_rad)


@pytest.mark.parametrize(("env", "match"), [
    ((np.nan, 0.0, 1000.0, 2.0), "env_surface_pos = nan"),
    ((0.0, np.inf, 1000.0, 2.0), "env_surface_vel = inf"),
    ((0.0, 0.0, -1.0, 2.0), "env_stiffness = -1 rejected: must be >= 0"),
    ((0.0, 0.0, 1000.0, -np.inf), "env_damping = -inf"),
])
def test_bad_environment_is_refused(arm_fmu_path: Path, env: tuple[float, ...], match: str) -> None:
    with ArmFmu(arm_fmu_path) as f:
        with pytest.raises(FmuError, match=match):
            f.set_environment(*env)
        assert np.isfinite(f.step(np.zeros(N), 1e-3).q_rad).all()


@pytest.mark.parametrize("dt", [0.0, -1e-3, np.nan, np.inf])
def test_non_positive_step_is_refused(arm_fmu_path: Path, dt: float) -> None:
    with ArmFmu(arm_fmu_path) as f:
        q = f.outputs().q_rad
        with pytest.raises(FmuError, match="communicationStepSize"):
            f.step(np.zeros(N), dt)
        np.testing.assert_array_equal(f.outputs().q_rad, q)


@pytest.mark.parametrize(("params", "match"), [
    ({"h_internal": 0.0}, "h_internal = 0 rejected: must be > 0"),
    ({"h_internal": -1e-4}, "h_internal"),
    ({"payload_mass": -1.0}, "payload_mass = -1 rejected"),
    ({"env_material_side": 2}, "env_material_side = 2 rejected"),
    ({"integrator": 5}, "integrator = 5 rejected"),
    ({"friction_coulomb_vel_eps": 0.0}, "friction_coulomb_vel_eps"),
    ({"env_normal_x": 0.0, "env_normal_y": 0.0, "env_normal_z": 0.0}, "has no direction"),
    ({"q0_1": np.nan}, "q0_1 = nan rejected"),
])
def test_bad_parameter_is_refused(arm_fmu_path: Path, params: dict[str, Any], match: str) -> None:
    with pytest.raises(FmuError, match=match):
        ArmFmu(arm_fmu_path, parameters=params)


def test_diverging_state_is_refused_not_nan(arm_fmu_path: Path) -> None:
    """A contact far too stiff for h_internal blows up: the step fails and the state is restored."""
    with ArmFmu(arm_fmu_path, parameters={"env_material_side": -1, "h_internal": 1e-3}) as f:
        f.set_environment(-0.130, 0.0, 1e12, 0.0)
        last = f.outputs()  # the state before the step that fails
        n_ok = 0
        with pytest.raises(FmuError, match=r"NaN/inf|state restored"):
            for _ in range(200):
                last = f.step(np.zeros(N), 1e-3)
                n_ok += 1
        after = f.outputs()
        assert np.isfinite(after.q_rad).all()
        # Restored: exactly the state the failing step started from (not the initial one).
        assert after.t_s == last.t_s == pytest.approx(n_ok * 1e-3)
        for name in ("q_rad", "dq_rad_s", "p_WE", "wrench_W"):
            np.testing.assert_array_equal(getattr(after, name), getattr(last, name), err_msg=name)
        # ...and the FMU's own state agrees: stepping on from it repeats the failure the same way.
        with pytest.raises(FmuError, match=r"NaN/inf|state restored"):
            f.step(np.zeros(N), 1e-3)
        np.testing.assert_array_equal(f.outputs().q_rad, last.q_rad)


def test_outputs_and_fixed_parameters_cannot_be_set(raw: RawFmu) -> None:
    raw.init({})
    with pytest.raises(Exception, match="fmi2SetReal"):
        raw.fmu.setReal([raw.vr["q_1"]], [1.0])
    with pytest.raises(Exception, match="fmi2SetReal"):
        raw.fmu.setReal([raw.vr["gravity"]], [1.0])
    assert raw.get(["q_1"])[0] == 0.0


def test_missing_fmu_and_missing_variables(tmp_path: Path, arm_fmu_path: Path) -> None:
    with pytest.raises(FmuError, match="FMU not found"):
        ArmFmu(tmp_path / "nope.fmu")
    # An FMU without the project's variables (fmpy's own test model would do; we strip ours).
    import zipfile

    stripped = tmp_path / "stripped.fmu"
    with zipfile.ZipFile(arm_fmu_path) as zin, zipfile.ZipFile(stripped, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                text = text.replace('name="env_damping"', 'name="env_damping_renamed"')
                text = text.replace('name="q_3"', 'name="q_three"')
                data = text.encode()
            zout.writestr(item, data)
    with pytest.raises(FmuError, match=r"lacks 2 required variable\(s\): env_damping, q_3"):
        ArmFmu(stripped)


# ------------------------------------------------------------------------------ FMI plumbing


def test_fmu_state_get_set_round_trip(arm_fmu_path: Path) -> None:
    with ArmFmu(arm_fmu_path, q0_rad=np.full(N, 0.2)) as f:
        f.step(np.zeros(N), 1e-3)
        snap = f.get_state()
        a = [f.step(np.full(N, 3.0), 1e-3).q_rad for _ in range(20)]
        f.set_state(snap)
        b = [f.step(np.full(N, 3.0), 1e-3).q_rad for _ in range(20)]
        np.testing.assert_array_equal(np.array(a), np.array(b))


def test_variable_communication_step_matches_substeps(arm_fmu_path: Path) -> None:
    """One 2 ms doStep = 20 sub-steps of 0.1 ms = two 1 ms doSteps (inputs held)."""
    with ArmFmu(arm_fmu_path) as f, ArmFmu(arm_fmu_path) as g:
        y1 = f.step(np.full(N, 2.0), 2e-3)
        g.step(np.full(N, 2.0), 1e-3)
        y2 = g.step(np.full(N, 2.0), 1e-3)
        np.testing.assert_allclose(y1.q_rad, y2.q_rad, rtol=0, atol=1e-15)
        assert y1.t_s == pytest.approx(2e-3)


def test_fmpy_validate_and_simulate(arm_fmu_path: Path) -> None:
    from fmpy import simulate_fmu
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(arm_fmu_path)) == []
    md = read_model_description(str(arm_fmu_path))
    for v in md.modelVariables:
        assert v.description, v.name
        if v.type == "Real":
            assert v.unit, v.name
    res = simulate_fmu(str(arm_fmu_path), stop_time=0.2, step_size=1e-3, output_interval=1e-3,
                       output=["q_2", "energy_kinetic", "energy_potential"])
    assert len(res) == 201
    assert res["q_2"][-1] < -0.02  # joint 2 falls under gravity
    total = res["energy_kinetic"] + res["energy_potential"]
    assert np.ptp(total) < 1e-8 * abs(total[0])
