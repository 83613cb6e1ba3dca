"""The three controllers of the paper's comparison: IC, AVIC and IFTC.

Each is an outer loop (`controller/outer.py`: IC = eq. 14, AVIC = adaptive variable
impedance, IFTC = eq. 14 on the force error with K_d = 0 along force axes) in front of
the same finite-time + time-delay-estimation inner loop (`controller/inner.py`), as
docs/design.md, Control prescribes for a like-for-like comparison. A cycle is: kinematics of the
measured q, X_c'' from the outer loop with the measured (world-rotated) force, the inner
loop's torque, then the outer loop integrates X_c to the next sample.

Missed cycles (a real-time cycle whose feedback never completed: no update for it) show
in the measurement's own time: t_ns jumps by g > 1 periods. The outer loop then integrates
X_c over the g - 1 missed periods with its last X_c'' before the step, and the inner loop
estimates the acceleration over the real spacing (`FiniteTimeTdeInnerLoop.gap`). Without
gaps the cycle is unchanged to the bit.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from controller.api import Measurement
from controller.inner import FiniteTimeTdeInnerLoop
from controller.outer import ImpedanceOuterLoop, OuterKind
from hil.errors import ConfigError
from hil.model import ArmModel
from hil.types import CONTROLLER_KINDS, ControllerConfig


class ImpedanceController:
    """Outer impedance loop + finite-time TDE inner loop; `kind` picks the outer law."""

    def __init__(self, kind: OuterKind, cfg: ControllerConfig, arm: ArmModel, period_s: float) -> None:
        if not period_s > 0.0:
            raise ConfigError(f"controller period_s = {period_s}: must be > 0")
        self.kind = kind
        self.cfg = cfg
        self.period_s = float(period_s)
        self.period_ns = round(self.period_s * 1e9)
        self._t_prev_ns: int | None = None
        self.outer = ImpedanceOuterLoop(kind, cfg, period_s)
        self.inner = FiniteTimeTdeInnerLoop(cfg, arm, period_s, cfg.alpha1)
        m = self.inner.m
        sizes = (6, 6, 6, 6, 6, m, m, m, 6, 6, 6, 6, 6)
        self._flat = np.zeros(sum(sizes))
        ends = np.cumsum(sizes).tolist()
        self._views = [self._flat[e - n:e] for n, e in zip(sizes, ends, strict=True)]

    def update(self, m: Measurement) -> np.ndarray:
        inner, outer = self.inner, self.outer
        t_s = m.t_ns * 1e-9
        if not outer.initialized:
            outer.reset(inner.start(m.q_rad, m.dq_rad_s))
        elif self._t_prev_ns is not None:
            g = round((m.t_ns - self._t_prev_ns) / self.period_ns)
            if g > 1:  # g - 1 cycles missed since the last update
                for _ in range(g - 1):
                    outer.advance()
                inner.gap(g)
        self._t_prev_ns = m.t_ns
        f_w = inner.sense(m.q_rad, m.dq_rad_s, m.wrench_S)
        xdd_c = outer.step(f_w.tolist(), t_s)
        tau = inner._command(m.q_rad, m.dq_rad_s, m.tau_prev_nm, outer._x_c, outer._xd_c, xdd_c)
        outer.advance()
        return tau

    def internals(self) -> Mapping[str, np.ndarray]:
        """Views of the current internals, valid until the next `update` (copy to keep them):
        the HIL records every cycle and packs them into one buffer itself."""
        o, i = self.outer, self.inner
        # The laws keep their state in lists: copied into one preallocated array whose views
        # (made once, in __init__) are the entries.
        self._flat[:] = [*o._x_c, *o._xd_c, *o._xdd_c, *o._x_d, *o._f_d, *i._z, *i._u, *i._h_hat,
                         *i._qdd_est, *i._mbar, *o._phi, *i._tau]
        v = self._views
        return {
            "X": i.x_task(), "Xdot": i.xd,
            "X_c": v[0], "X_c_dot": v[1], "X_c_dd": v[2],
            "X_d": v[3], "F_d": v[4], "F_e_W": i.f_w,
            "e": v[5], "e_dot": v[6], "u": v[7],
            "H_hat": v[8], "qdd_est": v[9], "Mbar": v[10],
            "phi": v[11], "tau": v[12],
        }


def make_controller(kind: str, cfg: ControllerConfig, arm: ArmModel, period_s: float) -> ImpedanceController:
    """Build one of the paper's controllers: kind in {"iftc", "ic", "avic"}."""
    if kind not in CONTROLLER_KINDS:
        raise ConfigError(f"controller kind {kind!r}: choose from {list(CONTROLLER_KINDS)}")
    k: OuterKind = "ic" if kind == "ic" else ("avic" if kind == "avic" else "iftc")
    return ImpedanceController(k, cfg, arm, period_s)
