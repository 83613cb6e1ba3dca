"""The controller's per-cycle safety limits (the scenario's `[safety]` table).

`SafetyLimits.check` runs in every control cycle of every controller runtime that commands
hardware (the CANopen master; `hil.control.step.ControlStep` calls it): contact force,
joint position limits, joint velocity limits, torque rate, and an encoder plausibility
check (a joint cannot jump further in one period than twice its velocity limit allows);
`period_s` is the time since the previous checked cycle (several periods after missed cycles).
It returns the first violated limit as a message (the caller stops the arm), or None. The
fast path compares Python floats; only a failing cycle builds the message with numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.model import ArmModel
from hil.scenario import SafetyConfig
from hil.sensors import Measurement


@dataclass(frozen=True)
class SafetyLimits:
    """Per-cycle checks of the controller process; see `hil.scenario.SafetyConfig`."""

    max_contact_force_n: float = 0.0  # 0 = off
    q_lower_rad: tuple[float, ...] = ()  # () = off
    q_upper_rad: tuple[float, ...] = ()
    max_dq_rad_s: tuple[float, ...] = ()  # () = off
    max_torque_rate_nm_s: float = 0.0  # 0 = off
    watchdog_cycles: int = SafetyConfig.watchdog_cycles  # the scenario's default, stated there

    @classmethod
    def from_config(cls, cfg: SafetyConfig, arm: ArmModel, *,
                    watchdog_cycles: int | None = None) -> SafetyLimits:
        """The scenario's limits; `watchdog_cycles` (the run option) overrides the scenario's."""
        dq = (cfg.max_joint_velocity_rad_s,) * 6 if cfg.max_joint_velocity_rad_s > 0 else \
            tuple(d.velocity_limit_rad_s for d in arm.drives)
        return cls(
            max_contact_force_n=cfg.max_contact_force_n,
            q_lower_rad=tuple(d.lower_rad for d in arm.drives) if cfg.joint_limits else (),
            q_upper_rad=tuple(d.upper_rad for d in arm.drives) if cfg.joint_limits else (),
            max_dq_rad_s=dq, max_torque_rate_nm_s=cfg.max_torque_rate_nm_s,
            watchdog_cycles=cfg.watchdog_cycles if watchdog_cycles is None else watchdog_cycles)

    def __post_init__(self) -> None:
        # Arrays once, not per cycle: this check runs in every control cycle.
        object.__setattr__(self, "_lo", np.asarray(self.q_lower_rad, dtype=np.float64))
        object.__setattr__(self, "_hi", np.asarray(self.q_upper_rad, dtype=np.float64))
        object.__setattr__(self, "_dq", np.asarray(self.max_dq_rad_s, dtype=np.float64))
        object.__setattr__(self, "_lo_l", [float(x) for x in self.q_lower_rad])
        object.__setattr__(self, "_hi_l", [float(x) for x in self.q_upper_rad])
        object.__setattr__(self, "_dq_l", [float(x) for x in self.max_dq_rad_s])

    def check(self, k: int, meas: Measurement, u: np.ndarray, u_prev: np.ndarray | None,
              period_s: float, q_prev: np.ndarray | None = None) -> str | None:
        """The first violated limit as a message naming it, or None.

        With `q_prev`, an encoder plausibility check too: a joint cannot move more than twice
        its velocity limit allows in one period (a corrupt or spoofed position frame).
        `period_s` is the time since the cycle of `u_prev` and `q_prev`: g periods when the
        g - 1 cycles in between were missed."""
        # Every cycle passes this on Python floats (six joints: cheaper than a dozen numpy
        # calls); only a cycle that fails one test goes through `_explain` for the message.
        lo: list[float] = self._lo_l  # type: ignore[attr-defined]
        hi: list[float] = self._hi_l  # type: ignore[attr-defined]
        dq_max: list[float] = self._dq_l  # type: ignore[attr-defined]
        q = meas.q_rad.tolist()
        if q_prev is not None and dq_max:
            scale = 2.0 * period_s
            for a, b, m in zip(q, q_prev.tolist(), dq_max, strict=True):
                if abs(a - b) > scale * m + 1e-6:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if self.max_contact_force_n > 0:
            fx, fy, fz = meas.wrench_S[:3].tolist()
            if math.sqrt(fx * fx + fy * fy + fz * fz) > self.max_contact_force_n:
                return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if lo:
            for a, low, high in zip(q, lo, hi, strict=True):
                if a < low or a > high:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if dq_max:
            for d, m in zip(meas.dq_rad_s.tolist(), dq_max, strict=True):
                if abs(d) > m:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if self.max_torque_rate_nm_s > 0 and u_prev is not None:
            lim = self.max_torque_rate_nm_s
            for a, b in zip(u.tolist(), u_prev.tolist(), strict=True):
                if abs(a - b) / period_s > lim:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        return None

    def _explain(self, k: int, meas: Measurement, u: np.ndarray, u_prev: np.ndarray | None,
                 period_s: float, q_prev: np.ndarray | None) -> str | None:
        """`check`'s message for the first violated limit (numpy, as the limits are stated)."""
        lo: np.ndarray = self._lo  # type: ignore[attr-defined]
        hi: np.ndarray = self._hi  # type: ignore[attr-defined]
        dq_max: np.ndarray = self._dq  # type: ignore[attr-defined]
        q = meas.q_rad
        if q_prev is not None and dq_max.size:
            step = np.abs(q - q_prev)
            allowed = 2.0 * period_s * dq_max + 1e-6
            if (step > allowed).any():
                j = int(np.argmax(step > allowed))
                return (f"cycle {k}: joint {j + 1} position jumped {step[j]:.4f} rad in one period "
                        f"(plausible <= {allowed[j]:.4f} rad): corrupt or spoofed position feedback")
        if self.max_contact_force_n > 0:
            fx, fy, fz = float(meas.wrench_S[0]), float(meas.wrench_S[1]), float(meas.wrench_S[2])
            f = math.sqrt(fx * fx + fy * fy + fz * fz)
            if f > self.max_contact_force_n:
                return (f"cycle {k}: contact force {f:.1f} N exceeds safety.max_contact_force_n = "
                        f"{self.max_contact_force_n:g} N")
        if lo.size and ((q < lo).any() or (q > hi).any()):
            j = int(np.argmax((q < lo) | (q > hi)))
            return (f"cycle {k}: joint {j + 1} at {q[j]:.4f} rad is outside its limits "
                    f"[{lo[j]:.4f}, {hi[j]:.4f}] rad")
        if dq_max.size and (np.abs(meas.dq_rad_s) > dq_max).any():
            j = int(np.argmax(np.abs(meas.dq_rad_s) > dq_max))
            return (f"cycle {k}: joint {j + 1} velocity {meas.dq_rad_s[j]:.3f} rad/s exceeds "
                    f"{dq_max[j]:g} rad/s")
        if self.max_torque_rate_nm_s > 0 and u_prev is not None:
            rate = np.abs(u - u_prev) / period_s
            j = int(np.argmax(rate))
            if rate[j] > self.max_torque_rate_nm_s:
                return (f"cycle {k}: joint {j + 1} torque rate {rate[j]:.0f} N.m/s exceeds "
                        f"safety.max_torque_rate_nm_s = {self.max_torque_rate_nm_s:g}")
        return None
