"""`PyArmPlant`: the FMU's physics in Python + Pinocchio, with `ArmFmu`'s API.

The reference against which the compiled FMU is checked and the baseline of the FMU
benchmark. Same model (`hil.model.load_arm`, armature and payload included), same contact
law (the paper's eq. 34 along the surface normal, optional no-pull clamp), same friction
(viscous + tanh-smoothed Coulomb), same fixed-step integrators (RK4 or semi-implicit Euler)
with ceil(dt / h_internal) equal sub-steps and inputs held over a step. It takes the same
parameter names as the FMU (docs/fmu.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import TracebackType

import numpy as np
import pinocchio as pin

from hil.errors import ConfigError
from hil.model import load_arm
from hil.plant.fmu import N_JOINTS, PlantOutputs

DEFAULT_PARAMETERS: dict[str, float | int | bool] = {
    "env_normal_x": 0.0, "env_normal_y": 1.0, "env_normal_z": 0.0,
    "env_material_side": 1, "env_no_pull": True,
    **{f"friction_viscous_{i}": 0.0 for i in range(1, 7)},
    **{f"friction_coulomb_{i}": 0.0 for i in range(1, 7)},
    "friction_coulomb_vel_eps": 1e-3, "payload_mass": 0.0, "gravity": 9.81,
    "h_internal": 1e-4, "integrator": 0,
    **{f"q0_{i}": 0.0 for i in range(1, 7)},
    **{f"dq0_{i}": 0.0 for i in range(1, 7)},
}


def substeps(dt_s: float, h_s: float) -> int:
    """ceil(dt/h) with a relative tolerance, exactly as the FMU computes it."""
    ratio = dt_s / h_s
    return max(1, math.ceil(ratio - 1e-9 * ratio))


class PyArmPlant:
    """The arm + contact plant integrated in Python (slow, for reference and benchmarks)."""

    def __init__(self, *, parameters: Mapping[str, float | int | bool] | None = None,
                 q0_rad: np.ndarray | None = None, dq0_rad_s: np.ndarray | None = None,
                 start_time_s: float = 0.0, instance_name: str = "pyarm") -> None:
        p = dict(DEFAULT_PARAMETERS)
        for k, v in (parameters or {}).items():
            if k not in p:
                raise ConfigError(f"unknown plant parameter {k!r}; known: {', '.join(p)}")
            p[k] = v
        for k, v in p.items():
            if not math.isfinite(float(v)):
                raise ConfigError(f"plant parameter {k} = {v} must be finite")
        if float(p["h_internal"]) <= 0.0:
            raise ConfigError(f"h_internal = {p['h_internal']} must be > 0")
        if float(p["payload_mass"]) < 0.0:
            raise ConfigError(f"payload_mass = {p['payload_mass']} must be >= 0")
        if float(p["friction_coulomb_vel_eps"]) <= 0.0:
            raise ConfigError("friction_coulomb_vel_eps must be > 0")
        if int(p["env_material_side"]) not in (1, -1):
            raise ConfigError(f"env_material_side = {p['env_material_side']} must be +1 or -1")
        if int(p["integrator"]) not in (0, 1):
            raise ConfigError(f"integrator = {p['integrator']} must be 0 (RK4) or 1 (semi-implicit Euler)")
        n = np.array([p["env_normal_x"], p["env_normal_y"], p["env_normal_z"]], dtype=float)
        if np.linalg.norm(n) <= 1e-9:
            raise ConfigError("env_normal_(x,y,z) has no direction: give a unit vector")
        self.name = instance_name
        self.params = p
        self._n = n / np.linalg.norm(n)
        self._side = float(int(p["env_material_side"]))
        self._no_pull = bool(p["env_no_pull"])
        self._fv = np.array([p[f"friction_viscous_{i}"] for i in range(1, 7)], dtype=float)
        self._fc = np.array([p[f"friction_coulomb_{i}"] for i in range(1, 7)], dtype=float)
        if (self._fv < 0).any() or (self._fc < 0).any():
            raise ConfigError("friction coefficients must be >= 0")
        self._eps = float(p["friction_coulomb_vel_eps"])
        self._h = float(p["h_internal"])
        self._integrator = int(p["integrator"])
        self.arm = load_arm(payload_mass_kg=float(p["payload_mass"]))
        self.model = self.arm.model
        self.model.gravity.linear = np.array([0.0, 0.0, -float(p["gravity"])])
        self.data = self.model.createData()
        tool = self.model.frames[self.arm.tool_frame_id]
        self._joint = tool.parentJoint
        self._tool = tool.placement
        self._fext = [pin.Force.Zero() for _ in range(self.model.njoints)]
        self.q = np.array([p[f"q0_{i}"] for i in range(1, 7)], dtype=float)
        self.v = np.array([p[f"dq0_{i}"] for i in range(1, 7)], dtype=float)
        if q0_rad is not None:
            self.q = np.asarray(q0_rad, dtype=float).copy()
        if dq0_rad_s is not None:
            self.v = np.asarray(dq0_rad_s, dtype=float).copy()
        self._tau = np.zeros(N_JOINTS)
        self._env = np.zeros(4)  # x_e, v_e, K_e, B_e
        self._t_s = float(start_time_s)

    @property
    def t_s(self) -> float:
        return self._t_s

    def set_environment(self, surface_pos_m: float, surface_vel_m_s: float,
                        stiffness_n_m: float, damping_n_s_m: float) -> None:
        env = np.array([surface_pos_m, surface_vel_m_s, stiffness_n_m, damping_n_s_m], dtype=float)
        if not np.isfinite(env).all() or env[2] < 0 or env[3] < 0:
            raise ConfigError(f"environment {env.tolist()} must be finite with K_e, B_e >= 0")
        self._env = env

    def _evaluate(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, q, v)
        oMj = d.oMi[self._joint]
        r = self._tool.translation
        R = oMj.rotation
        p_WE = oMj.translation + R @ r
        vj = d.v[self._joint]
        v_WE = R @ (vj.linear + np.cross(vj.angular, r))
        x_e, v_e, k_e, b_e = self._env
        dx = self._side * (float(self._n @ p_WE) - x_e)
        force = 0.0
        if dx > 0.0:
            dxdot = self._side * (float(self._n @ v_WE) - v_e)
            force = k_e * dx + b_e * dxdot
            if self._no_pull and force < 0.0:
                force = 0.0
        f_W = self._side * force * self._n
        f_local = -(R.T @ f_W)
        self._fext[self._joint] = pin.Force(f_local, np.cross(r, f_local))
        tau_app = self._tau - self._fv * v - self._fc * np.tanh(v / self._eps)
        a = pin.aba(m, d, q, v, tau_app, self._fext)
        return np.array(a), {"p_WE": p_WE, "v_WE": v_WE, "f_W": f_W, "R_W": R,
                             "dx": np.array(dx), "tau_app": tau_app}

    def _substep(self, h: float) -> None:
        q, v = self.q, self.v
        if self._integrator == 0:
            a1, _ = self._evaluate(q, v)
            q2, v2 = q + 0.5 * h * v, v + 0.5 * h * a1
            a2, _ = self._evaluate(q2, v2)
            q3, v3 = q + 0.5 * h * v2, v + 0.5 * h * a2
            a3, _ = self._evaluate(q3, v3)
            q4, v4 = q + h * v3, v + h * a3
            a4, _ = self._evaluate(q4, v4)
            self.q = q + (h / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4)
            self.v = v + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        else:
            a1, _ = self._evaluate(q, v)
            self.v = v + h * a1
            self.q = q + h * self.v

    def step(self, tau_nm: np.ndarray, dt_s: float) -> PlantOutputs:
        tau = np.asarray(tau_nm, dtype=float)
        if tau.shape != (N_JOINTS,) or not np.isfinite(tau).all():
            raise ConfigError(f"tau_nm must be 6 finite values, got {tau!r}")
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ConfigError(f"dt_s = {dt_s} must be finite and > 0")
        self._tau = tau.copy()
        n = substeps(dt_s, self._h)
        h = dt_s / n
        for _ in range(n):
            self._substep(h)
        self._t_s += dt_s
        return self.outputs()

    def outputs(self) -> PlantOutputs:
        a, c = self._evaluate(self.q, self.v)
        R_WS = c["R_W"] @ self._tool.rotation
        f_S = R_WS.T @ c["f_W"]
        quat = pin.Quaternion(R_WS).coeffs()  # x y z w
        wxyz = np.array([quat[3], quat[0], quat[1], quat[2]])
        if wxyz[0] < 0:
            wxyz = -wxyz
        ek = pin.computeKineticEnergy(self.model, self.data, self.q, self.v)
        ep = pin.computePotentialEnergy(self.model, self.data, self.q)
        return PlantOutputs(
            t_s=self._t_s, q_rad=self.q.copy(), dq_rad_s=self.v.copy(), ddq_rad_s2=a,
            tau_applied_nm=c["tau_app"], wrench_W=np.concatenate([c["f_W"], np.zeros(3)]),
            wrench_S=np.concatenate([f_S, np.zeros(3)]), p_WE=c["p_WE"], quat_WE=wxyz,
            v_WE=c["v_WE"], penetration_m=float(c["dx"]), energy_kinetic_j=float(ek),
            energy_potential_j=float(ep),
        )

    def close(self) -> None:
        """Nothing to release; present for API parity with `ArmFmu`."""

    def __enter__(self) -> PyArmPlant:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
