"""Outer loop: the impedance model that turns the measured contact force into X_c (eq. 14).

Per world task axis i (x y z, then rotation-vector axes), integrated at the control
period L with semi-implicit Euler (velocity first, then position):

- IC, eq. 14 as written (pure impedance, cannot track a force):
  M_d (Xc'' - Xd'') + B_d (Xc' - Xd') + K_d (Xc - Xd) = -F_e
- IFTC force axes (docs/design.md, control correction 3: the force error, and K_d = 0 along force axes):
  M_d (Xc'' - Xd'') + B_d (Xc' - Xd') = -(F_e - F_d)
- AVIC force axes (adaptive variable impedance, Jung, Hsia and Bonitz 2004 / Duan et al.
  2018 in the working form of docs/design.md, Control): zero stiffness and an adaptive term,
  M_d (Xc'' - Xd'') + B_d (Xc' - Xd') = (F_d - F_e) + B_d Phi,
  Phi_{k+1} = Phi_k + sigma (F_d - F_e)_k / B_d.
  The product B_d Phi is kept (never divided by a velocity). Against a spring wall
  with an ideal inner loop the characteristic polynomial is
  M_d s^3 + B_d s^2 + K_e s + (sigma/L) K_e, stable iff sigma/L < B_d/M_d for any K_e.
Non-force axes of IFTC and AVIC use the IC law. X_c starts at the measured X(0) with zero
velocity (bumpless), not at X_d(0): the difference decays through the impedance.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from hil.scenario import ControllerConfig

OuterKind = Literal["ic", "iftc", "avic"]


class ImpedanceOuterLoop:
    """Discrete impedance model; `step(F_e_W, t_s)` returns X_c'' and advances X_c, X_c'."""

    def __init__(self, kind: OuterKind, cfg: ControllerConfig, period_s: float) -> None:
        self.kind = kind
        self.period_s = float(period_s)
        self.m_d = np.array(cfg.m_d_kg, dtype=np.float64)
        self.b_d = np.array(cfg.b_d_ns_m, dtype=np.float64)
        self.force_axes = np.array(cfg.force_axes, dtype=bool)
        k_d = np.array(cfg.k_d_n_m, dtype=np.float64)
        self.use_force_error = kind in ("iftc", "avic")
        if self.use_force_error:
            k_d[self.force_axes] = 0.0
        self.k_d = k_d
        # F_d enters only along force axes of the force-tracking laws.
        self.f_d = np.where(self.force_axes & self.use_force_error, np.array(cfg.f_d_w), 0.0)
        self.sigma = float(cfg.sigma) if kind == "avic" else 0.0
        self.ref = (cfg.ref_offset_m, cfg.ref_rate_m_s, cfg.ref_amp_m, cfg.ref_omega_rad_s)
        self.x_c = np.zeros(6)
        self.xd_c = np.zeros(6)
        self.xdd_c = np.zeros(6)
        self.phi = np.zeros(6)
        self.x_d0 = np.zeros(6)
        self.x_d = np.zeros(6)
        self.xd_d = np.zeros(6)
        self.xdd_d = np.zeros(6)
        self.force_error = np.zeros(6)
        self.tmp = np.zeros(6)
        self.force_idx = [i for i in range(6) if cfg.force_axes[i]]
        self.initialized = False

    def reset(self, x0: np.ndarray) -> None:
        """Start at X(0) at rest; non-force axes of X_d hold X(0)."""
        self.x_c[:] = x0
        self.xd_c[:] = 0.0
        self.phi[:] = 0.0
        self.x_d0[:] = x0
        self.x_d[:] = x0
        self.xd_d[:] = 0.0
        self.xdd_d[:] = 0.0
        self.initialized = True

    def reference(self, t_s: float) -> None:
        """X_d, X_d', X_d'' at t: X(0) on position axes, the surface-following law on force axes."""
        off, rate, amp, w = self.ref
        s, c = math.sin(w * t_s), math.cos(w * t_s)
        pos, vel, acc = off + rate * t_s + amp * s, rate + amp * w * c, -amp * w * w * s
        for i in self.force_idx:
            self.x_d[i], self.xd_d[i], self.xdd_d[i] = pos, vel, acc

    def step(self, f_e_w: np.ndarray, t_s: float) -> np.ndarray:
        self.reference(t_s)
        # rhs = -(F_e - F_d) + B_d Phi - B_d (Xc' - Xd') - K_d (Xc - Xd)   (F_d = 0 off force axes)
        fe, tmp, acc = self.force_error, self.tmp, self.xdd_c
        np.subtract(self.f_d, f_e_w, out=fe)
        np.subtract(self.phi, self.xd_c, out=tmp)
        tmp += self.xd_d
        tmp *= self.b_d
        tmp += fe
        np.subtract(self.x_c, self.x_d, out=acc)
        acc *= self.k_d
        np.subtract(tmp, acc, out=acc)
        acc /= self.m_d
        acc += self.xdd_d
        if self.sigma:
            for i in self.force_idx:
                self.phi[i] += self.sigma * fe[i] / self.b_d[i]
        return acc

    def advance(self) -> None:
        """Integrate X_c over one period with the X_c'' of the last `step` (semi-implicit Euler)."""
        self.xd_c += self.period_s * self.xdd_c
        self.x_c += self.period_s * self.xd_c
