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
The differences need equally spaced samples: after a gap of g periods (missed cycles,
`gap`) the history restarts, the estimate is "vel1" over g L, and "pos2" / "eq24" come
back once two / three samples at the period are in again.

Cost: the cycle is dominated by call overhead, not arithmetic (a numpy call on a 6-vector
costs as much as ~25 Python bytecodes). So element-wise steps run as scalar Python float
arithmetic on lists, which IEEE-754 makes bit-identical to numpy's element-wise ops; what
is not element-wise stays on numpy/BLAS exactly as before (the matrix products, Sig's
`power`, which numpy may take from a vector math library, and the LAPACK solve, called
through its gufunc without `numpy.linalg.solve`'s Python wrapper). Each Pinocchio quantity
is computed once per sample. tests/test_controller_golden.py holds the result to the bits
of the numpy form this replaced.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from operator import add, mul, sub

import numpy as np
import pinocchio as pin
from numpy.linalg import _umath_linalg

from hil.model import ArmModel
from hil.types import ControllerConfig

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# numpy.linalg.solve(a, b) for one right-hand side is this gufunc plus ~30k instructions of
# argument checks; the gufunc is the same LAPACK dgesv call. A singular matrix gives NaN
# here (not LinAlgError): `_solve` then asks numpy.linalg.solve, which raises.
_SOLVE1 = _umath_linalg.solve1
# numpy.dot makes the same BLAS call as `@` (bit-identical results) without the matmul
# gufunc's iterator set-up, ~6k instructions less per product of these sizes.
_dot = np.dot


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    x = _SOLVE1(a, b, signature="dd->d")
    s = sum(x.tolist())
    if s - s != 0.0:  # inf or NaN somewhere
        x = np.linalg.solve(a, b)  # raises LinAlgError if singular; NaN in, NaN out otherwise
    return x


def _floats(v: Sequence[float] | np.ndarray) -> Sequence[float]:
    return v.tolist() if isinstance(v, np.ndarray) else v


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
        model, data, fid = self.model, self.data, self.fid
        # One kinematic pass with qdd = 0: placements, velocities and the bias acceleration.
        pin.forwardKinematics(model, data, q, dq, self.zero)
        pin.computeJointJacobians(model, data)  # reuses data.oMi of the pass above
        oMf = pin.updateFramePlacement(model, data, fid)
        self.p = oMf.translation
        self.R = oMf.rotation
        self.J = pin.getFrameJacobian(model, data, fid, _LWA)
        self.jdqd = pin.getFrameClassicalAcceleration(model, data, fid, _LWA).vector


class FiniteTimeTdeInnerLoop:
    """Turns X_c, X_c', X_c'' and a measurement into a joint torque command."""

    def __init__(self, cfg: ControllerConfig, arm: ArmModel, period_s: float, alpha1: float) -> None:
        self.arm = arm
        self.period_s = float(period_s)
        self.task6 = cfg.task == "6d"
        self.m = m = 6 if self.task6 else 3
        self.k_p = np.array(cfg.k_p[:m], dtype=np.float64)
        self.k_b = np.array(cfg.k_b[:m], dtype=np.float64)
        self.alpha1 = float(alpha1)
        self.alpha2 = 2.0 * self.alpha1 / (self.alpha1 + 1.0)
        self.use_sat = cfg.use_sat
        self.accel_estimate = cfg.accel_estimate
        self.contact_terms = cfg.contact_terms
        self.k_null = 0.0 if self.task6 else float(cfg.nullspace_damping_1_s)
        self.mbar_cfg = cfg.mbar_diag_kgm2
        self.mbar_scale = cfg.mbar_scale
        self._mbar = [1.0] * 6
        self.kin = TaskKinematics(arm)
        self.R_d = np.eye(3)
        self.alphas = np.array([self.alpha1] * m + [self.alpha2] * m)
        self._gains = [float(v) for v in cfg.k_p[:m]] + [float(v) for v in cfg.k_b[:m]]
        self.inv_l2 = 1.0 / (self.period_s * self.period_s)
        self.fb = np.zeros(2 * m)  # |[e, e_dot]| ** alphas, numpy's power in place
        # Explicit state, as lists of floats: histories for the TDE and the acceleration estimate.
        z6 = [0.0] * 6
        self._q_hist = [z6, z6, z6]  # q_{k-1}, q_{k-2}, q_{k-3}
        self._dq_prev = z6
        self._jtf_prev = z6
        self.n_samples = 0
        self._spaced = 0  # samples in the history at the period before this one (0 after a gap)
        self._gap = 1  # periods between the previous sample and this one
        # This sample's quantities (lists; array copies through the properties below).
        self._z = [0.0] * (2 * m)  # [e, e_dot]
        self._u = [0.0] * m
        self._qdd_ref = z6
        self._qdd_est = z6
        self._h_hat = z6
        self._jtf = z6
        self._tau = z6
        self.xd = np.zeros(6)
        self.f_w = np.zeros(6)

    # Array copies of the state (recording, tests); the cycle works on the lists.
    mbar = property(lambda self: np.array(self._mbar))
    e = property(lambda self: np.array(self._z[: self.m]))
    ed = property(lambda self: np.array(self._z[self.m:]))
    u = property(lambda self: np.array(self._u))
    qdd_ref = property(lambda self: np.array(self._qdd_ref))
    qdd_est = property(lambda self: np.array(self._qdd_est))
    h_hat = property(lambda self: np.array(self._h_hat))
    jtf = property(lambda self: np.array(self._jtf))
    tau = property(lambda self: np.array(self._tau))

    @property
    def q_hist(self) -> list[np.ndarray]:
        return [np.array(h) for h in self._q_hist]

    @q_hist.setter
    def q_hist(self, hist: Sequence[np.ndarray]) -> None:
        self._q_hist = [np.asarray(h, dtype=np.float64).tolist() for h in hist]

    @property
    def dq_prev(self) -> np.ndarray:
        return np.array(self._dq_prev)

    @dq_prev.setter
    def dq_prev(self, v: np.ndarray) -> None:
        self._dq_prev = np.asarray(v, dtype=np.float64).tolist()

    @property
    def jtf_prev(self) -> np.ndarray:
        return np.array(self._jtf_prev)

    @jtf_prev.setter
    def jtf_prev(self, v: np.ndarray) -> None:
        self._jtf_prev = np.asarray(v, dtype=np.float64).tolist()

    def x_task(self) -> np.ndarray:
        """X in outer-loop coordinates: tool point and log3(R R_d^T) (for recording)."""
        return np.concatenate([self.kin.p, pin.log3(self.kin.R @ self.R_d.T)])

    def start(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """First sample: fix Mbar and R_d, return X(0) in outer-loop coordinates (6,)."""
        model, data = self.arm.model, self.arm.model.createData()
        if self.mbar_cfg:
            self._mbar = [float(v) for v in self.mbar_cfg]
        else:
            self._mbar = (self.mbar_scale * np.diag(pin.crba(model, data, q))).tolist()
        self.kin.compute(q, dq)
        self.R_d = self.kin.R.copy()
        self.p0 = self.kin.p.copy()
        return np.concatenate([self.kin.p, np.zeros(3)])

    def gap(self, g: int) -> None:
        """The next sample comes `g` > 1 periods after the previous one (missed cycles)."""
        self._gap = g
        self._spaced = 0

    def _accel_estimate(self, q: list[float], dq: list[float]) -> list[float]:
        h = self._q_hist
        n = self._spaced
        if self.accel_estimate == "pos2" and n >= 2:
            s = self.inv_l2
            return [(a - b - b + c) * s for a, b, c in zip(q, h[0], h[1])]
        if self.accel_estimate == "eq24" and n >= 3:
            s = self.inv_l2
            return [(a - b - b + c) * s for a, b, c in zip(h[0], h[1], h[2])]
        s = 1.0 / self.period_s if self._gap == 1 else 1.0 / (self._gap * self.period_s)
        return [(a - b) * s for a, b in zip(dq, self._dq_prev)]

    def sense(self, q: np.ndarray, dq: np.ndarray, wrench_S: np.ndarray) -> np.ndarray:
        """Kinematics of the sample; returns the measured F_e in world (the outer loop's input)."""
        kin = self.kin
        kin.compute(q, dq)
        # Measured F_e: sensor frame (= tool frame) -> world, about the tool point; one matmul
        # rotates force and moment together.
        self.f_w = _dot(kin.R, wrench_S.reshape(2, 3).T).T.ravel()
        return self.f_w

    def command(self, q: np.ndarray, dq: np.ndarray, tau_prev: np.ndarray,
                x_c: Sequence[float] | np.ndarray, xd_c: Sequence[float] | np.ndarray,
                xdd_c: Sequence[float] | np.ndarray) -> np.ndarray:
        """Torque for the sample `sense` saw, tracking X_c (eqs. 19-22)."""
        return self._command(q, dq, tau_prev, _floats(x_c), _floats(xd_c), _floats(xdd_c))

    def _command(self, q: np.ndarray, dq: np.ndarray, tau_prev: np.ndarray,
                 x_c: Sequence[float], xd_c: Sequence[float], xdd_c: Sequence[float]) -> np.ndarray:
        """`command` with X_c, X_c', X_c'' as lists (the outer loop's own state).

        `map(sub, a, b)` is a - b element-wise without a Python frame per entry; maps and
        zips stop at the shorter argument, which cuts 6-vectors to the task's m entries.
        The three parts: the task-space feedback u (eq. 20), the joint acceleration it asks
        for (eq. 19), and the time-delay estimate of H (eqs. 21-22)."""
        jtf = _dot(self.kin.J.T, self.f_w).tolist()
        u = self._task_accel(dq, x_c, xd_c, xdd_c)
        qdd_ref = self._reference_accel(dq, u)
        ql, dql = q.tolist(), dq.tolist()
        h_hat = self._estimate_h(q, ql, dql, tau_prev, jtf)
        tau = list(map(add, map(mul, self._mbar, qdd_ref), h_hat))  # Mbar qdd_ref + H_hat [+ J^T F_e]
        if self.contact_terms:
            tau = list(map(add, tau, jtf))
        self._tau = tau
        # Shift histories (q_{k-3} <- q_{k-2} <- q_{k-1} <- q_k).
        hist = self._q_hist
        self._q_hist = [ql, hist[0], hist[1]]
        self._dq_prev = dql
        self._jtf = jtf
        self._jtf_prev = jtf
        self.n_samples += 1
        self._spaced += 1
        self._gap = 1
        return np.array(tau)

    def _task_accel(self, dq: np.ndarray, x_c: Sequence[float], xd_c: Sequence[float],
                    xdd_c: Sequence[float]) -> list[float]:
        """u = Xc'' - K_p Sat(Sig(e)) - K_b Sat(Sig(e')), e = X - X_c (eq. 20)."""
        kin = self.kin
        m = self.m
        xdot = _dot(kin.J, dq)
        self.xd = xdot
        # z = [e, e_dot]; one pass of Sig / Sat over both with per-entry exponent and gain.
        p0, p1, p2 = kin.p.tolist()
        z = [p0 - x_c[0], p1 - x_c[1], p2 - x_c[2]]
        if self.task6:
            R_c = _dot(pin.exp3(np.array(x_c[3:])), self.R_d)
            z += pin.log3(_dot(kin.R, R_c.T)).tolist()
        z += map(sub, xdot.tolist()[:m], xd_c)
        self._z = z
        fb = self.fb
        np.abs(z, out=fb)
        np.power(fb, self.alphas, out=fb)
        sig = map(math.copysign, fb.tolist(), z)
        if self.use_sat:
            g = [(1.0 if f > 1.0 else (-1.0 if f < -1.0 else f)) * k for f, k in zip(sig, self._gains)]
        else:
            g = list(map(mul, sig, self._gains))
        u = list(map(sub, map(sub, xdd_c, g[:m]), g[m:]))  # Xc'' - K_p Sat(Sig(e)) - K_b Sat(Sig(e'))
        self._u = u
        return u

    def _reference_accel(self, dq: np.ndarray, u: list[float]) -> list[float]:
        """qdd_ref: the least-norm joint acceleration with J qdd + J' dq = u (eq. 19), plus
        the null-space damping of the 3-D task."""
        kin = self.kin
        jd = kin.jdqd.tolist()
        Jt = kin.J[:self.m]
        A = _dot(Jt, Jt.T)
        if self.k_null:
            # qdd = J* (rhs - J v) + v = J* rhs + (I - J* J) v, v = -k dq.
            v = dq * -self.k_null
            rhs = np.array(list(map(sub, map(sub, u, jd), _dot(Jt, v).tolist())))
            qdd_ref = list(map(add, _dot(Jt.T, _solve(A, rhs)).tolist(), v.tolist()))
        else:
            rhs = np.array(list(map(sub, u, jd)))
            qdd_ref = _dot(Jt.T, _solve(A, rhs)).tolist()
        self._qdd_ref = qdd_ref
        return qdd_ref

    def _estimate_h(self, q: np.ndarray, ql: list[float], dql: list[float], tau_prev: np.ndarray,
                    jtf: list[float]) -> list[float]:
        """Time-delay estimate of H (eqs. 21-22): gravity at the first sample, then
        tau_{t-L} - Mbar qdd_{t-L} [- (J^T F_e)_{t-L}]."""
        if self.n_samples == 0:
            self._qdd_est = [0.0] * 6
            h_hat = pin.computeGeneralizedGravity(self.arm.model, self.kin.data, q).tolist()
            if not self.contact_terms:
                h_hat = list(map(add, h_hat, jtf))
        else:
            qdd_est = self._accel_estimate(ql, dql)
            self._qdd_est = qdd_est
            h_hat = list(map(sub, tau_prev.tolist(), map(mul, self._mbar, qdd_est)))
            if self.contact_terms:
                h_hat = list(map(sub, h_hat, self._jtf_prev))
        self._h_hat = h_hat
        return h_hat
