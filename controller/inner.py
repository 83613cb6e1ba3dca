"""Inner loop: finite-time task-space tracking with time-delay estimation (eqs. 19-22).

    tau = Mbar qdd_ref + H_hat + J^T F_e                                    (19)
    qdd_ref = J* (u - Jdot qdot) [+ (I - J* J) v]                           (8)
    u = Xc'' - K_p Sat(Sig(e)^a1) - K_b Sat(Sig(e')^a2),  e = X - X_c      (20, with Xc'')
    H_hat = tau_{t-L} - (J^T F_e)_{t-L} - Mbar qdd_{t-L}                    (21, 22)

Corrections from docs/design.md, Control: eq. 20 takes the second derivative of X_c; both contact
terms of eqs. 19 and 22 are kept (eq. 23 drops one and double-counts the force), or both
dropped (`contact_terms = False`, pure TDE). J* = J^T (J J^T)^-1 is applied through one
`numpy.linalg.solve`, never a pseudo-inverse. The 3-D position task adds null-space joint
damping v = -k dq (eq. 7-8 with v != 0), because at q = 0 the wrist is singular and
its null-space motion is otherwise undamped. The 6-D task adds orientation: X_c's
rotational part is a rotation vector theta_c relative to the start attitude R_d, and the
error is log3(R (exp3(theta_c) R_d)^T), world-aligned like the Jacobian.
Kinematics (FK, frame Jacobian LOCAL_WORLD_ALIGNED, Jdot qdot as the frame's classical
acceleration at zero qdd) come from Pinocchio on the controller's own model, which may
differ from the plant's (payload mismatch is a scenario parameter).

qdd_{t-L} estimates: "pos2" (q_k - 2 q_{k-1} + q_{k-2})/L^2, the default (stable to
Mbar/M ~ 2); "eq24" the paper's (q_{k-1} - 2 q_{k-2} + q_{k-3})/L^2 (an extra sample of
delay, stable only for Mbar/M below ~0.8); "vel1" (dq_k - dq_{k-1})/L from the drives'
velocity. Until a history is available the estimate falls back to "vel1", and on the very
first sample H_hat is the model's gravity torque (plus the contact term for pure TDE).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from hil.model import ArmModel
from hil.scenario import ControllerConfig

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class TaskKinematics:
    """FK, 6x6 frame Jacobian (world-aligned at the tool point) and Jdot qdot, per sample."""

    def __init__(self, arm: ArmModel) -> None:
        self.model = arm.model
        self.data = arm.model.createData()
        self.fid = arm.tool_frame_id
        self.zero = np.zeros(arm.model.nv)
        self.p = np.zeros(3)
        self.R = np.eye(3)
        self.J = np.zeros((6, 6))
        self.jdqd = np.zeros(6)

    def compute(self, q: np.ndarray, dq: np.ndarray) -> None:
        model, data = self.model, self.data
        # One kinematic pass with qdd = 0: placements, velocities and the bias acceleration.
        pin.forwardKinematics(model, data, q, dq, self.zero)
        pin.computeJointJacobians(model, data)  # reuses data.oMi of the pass above
        oMf = pin.updateFramePlacement(model, data, self.fid)
        self.p = oMf.translation
        self.R = oMf.rotation
        self.J = pin.getFrameJacobian(model, data, self.fid, _LWA)
        self.jdqd = pin.getFrameClassicalAcceleration(model, data, self.fid, _LWA).vector


class FiniteTimeTdeInnerLoop:
    """Turns X_c, X_c', X_c'' and a measurement into a joint torque command."""

    def __init__(self, cfg: ControllerConfig, arm: ArmModel, period_s: float, alpha1: float) -> None:
        self.arm = arm
        self.period_s = float(period_s)
        self.task6 = cfg.task == "6d"
        self.m = 6 if self.task6 else 3
        self.k_p = np.array(cfg.k_p[: self.m], dtype=np.float64)
        self.k_b = np.array(cfg.k_b[: self.m], dtype=np.float64)
        self.alpha1 = float(alpha1)
        self.alpha2 = 2.0 * self.alpha1 / (self.alpha1 + 1.0)
        self.use_sat = cfg.use_sat
        self.accel_estimate = cfg.accel_estimate
        self.contact_terms = cfg.contact_terms
        self.k_null = 0.0 if self.task6 else float(cfg.nullspace_damping_1_s)
        self.mbar_cfg = cfg.mbar_diag_kgm2
        self.mbar_scale = cfg.mbar_scale
        self.mbar = np.ones(6)
        self.kin = TaskKinematics(arm)
        self.R_d = np.eye(3)
        # Explicit state: histories for the TDE and for the acceleration estimate.
        self.q_hist = [np.zeros(6), np.zeros(6), np.zeros(6)]  # q_{k-1}, q_{k-2}, q_{k-3} (rotated)
        self.dq_prev = np.zeros(6)
        self.n_samples = 0
        self.jtf_prev = np.zeros(6)
        self.qdd_est = np.zeros(6)
        self.h_hat = np.zeros(6)
        self.xd = np.zeros(6)
        self.z = np.zeros(2 * self.m)  # [e, e_dot]
        self.fb = np.zeros(2 * self.m)
        self.alphas = np.array([self.alpha1] * self.m + [self.alpha2] * self.m)
        self.gains = np.concatenate([self.k_p, self.k_b])
        self.inv_l2 = 1.0 / (self.period_s * self.period_s)
        self.u = np.zeros(self.m)
        self.qdd_ref = np.zeros(6)
        self.jtf = np.zeros(6)
        self.tau = np.zeros(6)
        self.f_w = np.zeros(6)

    @property
    def e(self) -> np.ndarray:
        return self.z[: self.m]

    @property
    def ed(self) -> np.ndarray:
        return self.z[self.m:]

    def x_task(self) -> np.ndarray:
        """X in outer-loop coordinates: tool point and log3(R R_d^T) (for recording)."""
        return np.concatenate([self.kin.p, pin.log3(self.kin.R @ self.R_d.T)])

    def start(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """First sample: fix Mbar and R_d, return X(0) in outer-loop coordinates (6,)."""
        model, data = self.arm.model, self.arm.model.createData()
        if self.mbar_cfg:
            self.mbar = np.array(self.mbar_cfg, dtype=np.float64)
        else:
            self.mbar = self.mbar_scale * np.diag(pin.crba(model, data, q)).copy()
        self.kin.compute(q, dq)
        self.R_d = self.kin.R.copy()
        self.p0 = self.kin.p.copy()
        return np.concatenate([self.kin.p, np.zeros(3)])

    def _accel_estimate(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        h, out = self.q_hist, self.qdd_est
        n = self.n_samples
        if self.accel_estimate == "pos2" and n >= 2:
            np.subtract(q, h[0], out=out)
            out -= h[0]
            out += h[1]
            out *= self.inv_l2
        elif self.accel_estimate == "eq24" and n >= 3:
            np.subtract(h[0], h[1], out=out)
            out -= h[1]
            out += h[2]
            out *= self.inv_l2
        else:
            np.subtract(dq, self.dq_prev, out=out)
            out *= 1.0 / self.period_s
        return out

    def sense(self, q: np.ndarray, dq: np.ndarray, wrench_S: np.ndarray) -> np.ndarray:
        """Kinematics of the sample; returns the measured F_e in world (the outer loop's input)."""
        kin = self.kin
        kin.compute(q, dq)
        # Measured F_e: sensor frame (= tool frame) -> world, about the tool point; one matmul
        # rotates force and moment together.
        self.f_w = (kin.R @ wrench_S.reshape(2, 3).T).T.ravel()
        return self.f_w

    def command(self, q: np.ndarray, dq: np.ndarray, tau_prev: np.ndarray,
                x_c: np.ndarray, xd_c: np.ndarray, xdd_c: np.ndarray) -> np.ndarray:
        """Torque for the sample `sense` saw, tracking X_c (eqs. 19-22)."""
        kin = self.kin
        J = kin.J
        m = self.m
        self.jtf = J.T @ self.f_w
        xdot = J @ dq
        self.xd = xdot
        # z = [e, e_dot]; one pass of Sig / Sat over both with per-entry exponent and gain.
        z = self.z
        np.subtract(kin.p, x_c[:3], out=z[:3])
        if self.task6:
            R_c = pin.exp3(x_c[3:]) @ self.R_d
            z[3:6] = pin.log3(kin.R @ R_c.T)
        np.subtract(xdot[:m], xd_c[:m], out=z[m:])
        fb = self.fb
        np.abs(z, out=fb)
        np.power(fb, self.alphas, out=fb)
        np.copysign(fb, z, out=fb)
        if self.use_sat:
            np.minimum(fb, 1.0, out=fb)
            np.maximum(fb, -1.0, out=fb)
        fb *= self.gains
        u = self.u
        np.subtract(xdd_c[:m], fb[:m], out=u)
        u -= fb[m:]
        Jt = J[:m]
        rhs = u - kin.jdqd[:m]
        if self.k_null:
            # qdd = J* (rhs - J v) + v = J* rhs + (I - J* J) v, v = -k dq.
            v = dq * -self.k_null
            rhs -= Jt @ v
            qdd_ref = Jt.T @ np.linalg.solve(Jt @ Jt.T, rhs)
            qdd_ref += v
        else:
            qdd_ref = Jt.T @ np.linalg.solve(Jt @ Jt.T, rhs)
        self.qdd_ref = qdd_ref
        # Time-delay estimate of H (eqs. 21-22).
        h_hat = self.h_hat
        if self.n_samples == 0:
            self.qdd_est[:] = 0.0
            h_hat[:] = pin.computeGeneralizedGravity(self.arm.model, kin.data, q)
            if not self.contact_terms:
                h_hat += self.jtf
        else:
            qdd_est = self._accel_estimate(q, dq)
            np.multiply(self.mbar, qdd_est, out=h_hat)
            np.subtract(tau_prev, h_hat, out=h_hat)
            if self.contact_terms:
                h_hat -= self.jtf_prev
        tau = self.mbar * qdd_ref
        tau += h_hat
        if self.contact_terms:
            tau += self.jtf
        self.tau = tau
        # Shift histories (q_{k-3} <- q_{k-2} <- q_{k-1} <- q_k).
        hist = self.q_hist
        hist[2], hist[1], hist[0] = hist[1], hist[0], hist[2]
        hist[0][:] = q
        self.dq_prev[:] = dq
        self.jtf_prev = self.jtf
        self.n_samples += 1
        return tau
