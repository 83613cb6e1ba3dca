"""One control step, the only place in `hil` where a control law runs: wire feedback in,
wire command out.

    meas = sensors.measurement(k * period_ns, feedback)   # integers -> SI
    (velocity from position)                              # layouts without a velocity PDO
    u = controller.update(meas)                           # the law, N.m
    finite + shape check, then the [safety] limits        # SafetyStop on a violation
    cmd = sensors.encode_command(u)                       # 0x6071 per-mille, clamped at 0x6072

The CANopen master, the in-process closed loop and the replay of a recording all run it
through `hil.control.loop.ControlLoop`, so the three cannot drift apart: a lock-step HIL
run, `hil sim` and `hil replay --check` compute the same commands bit for bit from the
same feedback. The step keeps the little state a cycle needs from the previous one (the
previous position for the velocity difference and the plausibility check, the previous
torque for the rate limit); `reset()` forgets it. After missed real-time cycles (no step
for them: cycle k follows cycle k - g) the difference, the rate limit and the plausibility
check use the elapsed g periods, not one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.control.safety import SafetyLimits
from hil.errors import SafetyStop
from hil.fieldbus.layout import Layout
from hil.sensors import DriveFeedback, Measurement, SensorSuite
from hil.types import ControllerLike


def velocity_from_position(layout: Layout) -> bool:
    """The controller differentiates positions when some bus of the layout carries no
    velocity (no velocity TPDO; a CAN FD packed frame always has it)."""
    return not all(b.velocity_tpdo or b.fd_packed for b in layout.buses)


@dataclass(frozen=True, slots=True)
class StepOutput:
    """What one control step produced: the measurement the law saw, its output and the
    command on the wire."""

    meas: Measurement
    u_nm: np.ndarray  # (6,) float64, the law's output
    cmd_wire: np.ndarray  # (6,) int64 per-mille (0x6071), what the drives get


class ControlStep:
    """feedback -> Measurement -> `controller.update` -> checks -> encoded command.

    `velocity_from_position`: the layout carries no velocity PDO; the velocity is the
    backward difference of the decoded positions (zero in cycle 0). `safety`: the limits to
    check each cycle (None: none, as in the simulator and the replay). `label` prefixes the
    messages ("cycle", "replay cycle").
    """

    def __init__(self, controller: ControllerLike, sensors: SensorSuite, period_ns: int, *,
                 velocity_from_position: bool = False, safety: SafetyLimits | None = None,
                 label: str = "cycle") -> None:
        self.controller = controller
        self.sensors = sensors
        self.period_ns = period_ns
        self.period_s = period_ns * 1e-9
        self.velocity_from_position = velocity_from_position
        self.safety = safety
        self.label = label
        self._q_prev: np.ndarray | None = None
        self._u_prev: np.ndarray | None = None
        self._k_prev = 0

    def reset(self) -> None:
        """Forget the previous cycle (a new run)."""
        self._q_prev = None
        self._u_prev = None
        self._k_prev = 0

    def __call__(self, k: int, fb: DriveFeedback) -> StepOutput:
        meas = self.sensors.measurement(k * self.period_ns, fb)
        q_prev = self._q_prev
        g = k - self._k_prev  # periods since the previous step: 1 unless cycles were missed
        dt_s = self.period_s if g <= 1 else g * self.period_s
        if self.velocity_from_position:
            dq = np.zeros(6) if q_prev is None else (meas.q_rad - q_prev) / dt_s
            meas = Measurement(meas.t_ns, meas.q_rad, dq, meas.wrench_S, meas.tau_prev_nm)
        u = np.asarray(self.controller.update(meas), dtype=np.float64)
        if u.shape != (6,) or not np.isfinite(u).all():
            raise SafetyStop(f"{self.label} {k} (t = {meas.t_ns * 1e-9:.4f} s): the controller "
                             f"returned a non-finite or misshaped torque: {u}")
        self._q_prev = meas.q_rad
        self._k_prev = k
        if self.safety is not None:
            violation = self.safety.check(k, meas, u, self._u_prev, dt_s, q_prev)
            if violation is not None:
                raise SafetyStop(violation)
        self._u_prev = u
        return StepOutput(meas, u, self.sensors.encode_command(u))
