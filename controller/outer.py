"""Outer loop: the impedance model that turns the measured contact force into X_c (eq. 14).

Per world task axis i (x y z, then rotation-vector axes), integrated at the control
period L with semi-implicit Euler (velocity first, then position):

- IC, eq. 14 as written (pure impedance, cannot track a force):
  M_d (Xc'' - Xd'') + B_d (Xc' - Xd') + K_d (Xc - Xd) = -F_e
- IFTC force axes (docs/design.md, control correction 3: the force error, and K_d = 0 along force axes):
  M_d (Xc'' - Xd'') + B_d (Xc' - Xd') = -(F_e - F_d)
  With `k_d_on_force_axes` the force-tracking laws keep k_d_n_m there too,
  M_d (Xc'' - Xd'') + B_d (Xc' - Xd') + K_d (Xc - Xd) = -(F_e - F_d), whose steady force
  error against a wall of stiffness K_e is F_d K_d / (K_e + K_d).
- AVIC force axes (adaptive variable impedance, Jung, Hsia and Bonitz 2004 / Duan et al.
  2018 in the working form of docs/design.md, Control): zero stiffness and an adaptive term,
  M_d (Xc'' - Xd'') + B_d (Xc' - Xd') = (F_d - F_e) + B_d Phi,
  Phi_{k+1} = Phi_k + sigma (F_d - F_e)_k / B_d.
  The product B_d Phi is kept (never divided by a velocity). Against a spring wall
  with an ideal inner loop the characteristic polynomial is
  M_d s^3 + B_d s^2 + K_e s + (sigma/L) K_e, stable iff sigma/L < B_d/M_d for any K_e.
Non-force axes of IFTC and AVIC use the IC law. X_c starts at the measured X(0) with zero
velocity (bumpless), not at X_d(0): the difference decays through the impedance.

The state is kept in Python lists and updated with scalar float arithmetic: on 6-vectors a
numpy call costs far more than the arithmetic it does, and IEEE-754 +, -, *, / give the
same bits in Python as element-wise in numpy, so this is the same law to the last bit as
the numpy form it replaced (tests/test_controller_golden.py). The array attributes
(`x_c`, `xd_c`, ...) are copies, for recording and tests.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import repeat
from operator import add, mul, sub
from typing import Literal

import numpy as np

from hil.types import ControllerConfig

OuterKind = Literal["ic", "iftc", "avic"]


class ImpedanceOuterLoop:
    """Discrete impedance model; `step(F_e_W, t_s)` returns X_c'' and advances X_c, X_c'."""

    def __init__(self, kind: OuterKind, cfg: ControllerConfig, period_s: float) -> None:
        self.kind = kind
        self.period_s = float(period_s)
        self.force_axes = np.array(cfg.force_axes, dtype=bool)
        self.use_force_error = kind in ("iftc", "avic")
        self.force_idx = [i for i in range(6) if cfg.force_axes[i]]
        self._m_d = [float(v) for v in cfg.m_d_kg]
        self._b_d = [float(v) for v in cfg.b_d_ns_m]
        k_d = [float(v) for v in cfg.k_d_n_m]
        if self.use_force_error and not cfg.k_d_on_force_axes:
            for i in self.force_idx:
                k_d[i] = 0.0
        self._k_d = k_d
        # F_d enters only along force axes of the force-tracking laws.
        self._f_d = [float(cfg.f_d_w[i]) if (cfg.force_axes[i] and self.use_force_error) else 0.0
                     for i in range(6)]
        self.sigma = float(cfg.sigma) if kind == "avic" else 0.0
        self.ref = (cfg.ref_offset_m, cfg.ref_rate_m_s, cfg.ref_amp_m, cfg.ref_omega_rad_s)
        z = [0.0] * 6
        self._x_c, self._xd_c, self._xdd_c, self._phi = list(z), list(z), list(z), list(z)
        self._x_d0, self._x_d, self._xd_d, self._xdd_d = list(z), list(z), list(z), list(z)
        self._fe = list(z)
        self.initialized = False

    # Copies of the state as arrays (recording, tests); the cycle works on the lists.
    m_d = property(lambda self: np.array(self._m_d))
    b_d = property(lambda self: np.array(self._b_d))
    k_d = property(lambda self: np.array(self._k_d))
    f_d = property(lambda self: np.array(self._f_d))
    x_c = property(lambda self: np.array(self._x_c))
    xd_c = property(lambda self: np.array(self._xd_c))
    xdd_c = property(lambda self: np.array(self._xdd_c))
    phi = property(lambda self: np.array(self._phi))
    x_d = property(lambda self: np.array(self._x_d))
    xd_d = property(lambda self: np.array(self._xd_d))
    xdd_d = property(lambda self: np.array(self._xdd_d))
    force_error = property(lambda self: np.array(self._fe))

    def reset(self, x0: Sequence[float] | np.ndarray) -> None:
        """Start at X(0) at rest; non-force axes of X_d hold X(0)."""
        x = [float(v) for v in x0]
        self._x_c = list(x)
        self._xd_c = [0.0] * 6
        self._phi = [0.0] * 6
        self._x_d0 = list(x)
        self._x_d = list(x)
        self._xd_d = [0.0] * 6
        self._xdd_d = [0.0] * 6
        self.initialized = True

    def reference(self, t_s: float) -> None:
        """X_d, X_d', X_d'' at t: X(0) on position axes, the surface-following law on force axes."""
        off, rate, amp, w = self.ref
        s, c = math.sin(w * t_s), math.cos(w * t_s)
        pos, vel, acc = off + rate * t_s + amp * s, rate + amp * w * c, -amp * w * w * s
        x_d, xd_d, xdd_d = self._x_d, self._xd_d, self._xdd_d
        for i in self.force_idx:
            x_d[i], xd_d[i], xdd_d[i] = pos, vel, acc

    def step(self, f_e_w: Sequence[float] | np.ndarray, t_s: float) -> list[float]:
        """X_c'' for the measured F_e (world, 6 entries) at t; `advance` then integrates it."""
        if isinstance(f_e_w, np.ndarray):
            f_e_w = f_e_w.tolist()
        self.reference(t_s)
        # Xc'' = ((B_d (Phi - Xc' + Xd') - (F_e - F_d)) - K_d (Xc - Xd)) / M_d + Xd''
        # (F_d = 0 off force axes), each product and sum in the order of the numpy form.
        # (map(sub, a, b) is a - b element-wise without a Python frame per entry.)
        fe = list(map(sub, self._f_d, f_e_w))
        acc = [((p - v + vd) * b + e - (x - xd) * k) / md + ad
               for p, v, vd, b, e, x, xd, k, md, ad in zip(
                   self._phi, self._xd_c, self._xd_d, self._b_d, fe, self._x_c, self._x_d, self._k_d,
                   self._m_d, self._xdd_d)]
        self._fe = fe
        self._xdd_c = acc
        if self.sigma:
            phi, sigma, b_d = self._phi, self.sigma, self._b_d
            for i in self.force_idx:
                phi[i] += sigma * fe[i] / b_d[i]
        return acc

    def advance(self) -> None:
        """Integrate X_c over one period with the X_c'' of the last `step` (semi-implicit Euler)."""
        L = repeat(self.period_s)
        xd_c = list(map(add, self._xd_c, map(mul, L, self._xdd_c)))  # Xc' + L Xc''
        self._xd_c = xd_c
        self._x_c = list(map(add, self._x_c, map(mul, L, xd_c)))  # Xc + L Xc'(new)
