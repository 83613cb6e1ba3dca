"""The in-process plant as `hil.control.hardware.Hardware`: the FMU (or any `PlantLike`)
behind the drives' and the sensor's encoders, without a bus.

`read()` is what the drives and the F/T sensor do on SYNC k: set the environment at t_k
(surface x_e, its rate, K_e, B_e), take the plant's outputs y_k and encode them to the
wire integers (position and velocity counts, the torque actual latched at the previous
SYNC, F/T counts with the seeded noise, one draw of `sensors.new_rng()` per cycle).
`write(cmd)` is the drive side of the command: decode the per-mille to the torque the
drive applies (quantized, clamped at 0x6072) and step the plant one period with it; the
command becomes the next sample's torque actual (0x6077). That is plant timing
"after_step" (the paper's zero delay); with "at_sync" (the default, as CiA 402 drives with
synchronous PDOs) the command written after sample k is latched at SYNC k+1: `write`
steps the plant with the command latched at SYNC k (zero at SYNC 0, the enable sequence's)
and keeps the new one for the next step, and the torque actual is the latched one
(hil.sim.closed_loop's docstring). The sample and the step are
two methods (`_sample`, `_step`) so the order a plant node uses on SYNC can be chosen here
as in the plant process. A state that leaves |q| < `max_abs_q_rad` or goes non-finite is
noted in `diverged_at_s` and, with `stop_on_divergence`, ends the run (`PlantDiverged`).
"""

from __future__ import annotations

import numpy as np

from hil.errors import ConfigError
from hil.plant.environment import EnvironmentSample, environment_at
from hil.scenario import PLANT_TIMINGS, EnvironmentConfig
from hil.sensors import DriveFeedback, SensorSuite
from hil.types import PlantLike


class PlantDiverged(Exception):
    """The plant's state left the sane range at `t_s` (ends an in-process run)."""

    def __init__(self, t_s: float) -> None:
        super().__init__(f"the plant's joints left the sane range at t = {t_s:.4f} s")
        self.t_s = t_s


def _get(y: object, name: str) -> np.ndarray:
    return np.asarray(getattr(y, name))


class InProcessPlant:
    """`plant` as hardware: a sample per `read`, a plant step per `write`."""

    def __init__(self, plant: PlantLike, sensors: SensorSuite, env: EnvironmentConfig,
                 period_ns: int, *, stop_on_divergence: bool = True,
                 max_abs_q_rad: float = 2.0 * np.pi, timing: str = "at_sync") -> None:
        if timing not in PLANT_TIMINGS:
            raise ConfigError(f"plant timing {timing!r}: choose one of {list(PLANT_TIMINGS)}")
        self.at_sync = timing == "at_sync"
        self.plant = plant
        self.sensors = sensors
        self.env = env
        self.period_ns = period_ns
        self.period_s = period_ns * 1e-9
        self.stop_on_divergence = stop_on_divergence
        self.max_abs_q_rad = max_abs_q_rad
        self.diverged_at_s: float | None = None
        self._rng = sensors.new_rng()
        self._k = 0
        self._y: object = None
        self._torque_actual = sensors.zero_torque_wire()
        self._latched = sensors.zero_torque_wire()  # at_sync: the command latched at this SYNC
        self.applied_wire = sensors.zero_torque_wire()  # applied over the last step
        # The truth behind the last sample, for a trace (the plant's state moves on in write).
        self.sampled_y: object = None
        self.sampled_env = environment_at(env, 0.0)
        self.applied_nm = np.zeros(6)

    def _set_environment(self, e: EnvironmentSample) -> None:
        self.plant.set_environment(e.surface_pos_m, e.surface_vel_m_s, e.stiffness_n_m, e.damping_n_s_m)

    def start(self) -> DriveFeedback:
        self._rng = self.sensors.new_rng()
        self._set_environment(environment_at(self.env, 0.0))
        self._y = self.plant.outputs()
        self._torque_actual = self.sensors.zero_torque_wire()  # the drives were idle
        self._latched = self.sensors.zero_torque_wire()  # zero torque in the enable sequence
        self._k = 0
        self.diverged_at_s = None
        return self._sample()

    def read(self, deadline_ns: int) -> DriveFeedback | None:
        self._k += 1
        return self._sample()

    def write(self, command_wire: np.ndarray) -> None:
        self._step(command_wire)

    def stop(self, reason: str | None) -> None:
        return None  # nothing to switch off in-process

    def missing(self) -> str:
        return "in-process plant: always complete"

    def _sample(self) -> DriveFeedback:
        t_s = self._k * self.period_ns * 1e-9
        ek = environment_at(self.env, t_s)
        self._set_environment(ek)
        y = self._y
        q, dq, w_s = _get(y, "q_rad"), _get(y, "dq_rad_s"), _get(y, "wrench_S")
        if not (np.all(np.isfinite(q)) and np.all(np.abs(q) < self.max_abs_q_rad)):
            self.diverged_at_s = t_s
            if self.stop_on_divergence:
                raise PlantDiverged(t_s)
        self.sampled_y, self.sampled_env = y, ek
        return self.sensors.encode_feedback(q, dq, self._torque_actual, w_s, self._rng)

    def _step(self, command_wire: np.ndarray) -> None:
        # The plant timing's one switch (module docstring).
        applied = self._latched if self.at_sync else command_wire
        tau = self.sensors.decode_command(applied)
        self.applied_nm = tau  # what the drives applied over the last step, for a trace
        self._y = self.plant.step(tau, self.period_s)
        self._torque_actual = applied  # 0x6077 reported at the next SYNC
        if self.at_sync:
            self._latched = np.array(command_wire, dtype=np.int64, copy=True)
