"""The in-process closed loop: controller and plant stepped at one fixed control period.

This is the reference every HIL transport must reproduce bit for bit
(docs/architecture.md, "One frame's trip"). It is the one control loop
(`hil.control.loop.ControlLoop`, lock-step pacing) over the in-process plant
(`hil.sim.plant_hw.InProcessPlant`) with the one control step
(`hil.control.step.ControlStep`, no safety limits), recording a `Trace`. The plant
(`hil.plant.fmu.ArmFmu`, or anything with its API) and the controller (anything with
`update(Measurement) -> tau_nm`) are injected; this module imports neither `controller/`
nor `plant_fmu/`. One cycle k, at t_k = k * period_ns:

    plant.set_environment(env(t_k))            # surface x_e, its rate, K_e, B_e at t_k
    wire = sensors.encode_feedback(y_k, torque_actual_wire, rng)   # drive / sensor side
    meas = sensors.measurement(t_k, wire)      # controller side: integers -> SI
    u = controller.update(meas)                # N.m
    cmd_wire = sensors.encode_command(u)       # 0x6071 per-mille, clamped at 0x6072
    tau = sensors.decode_command(cmd_wire)     # what the drive applies over [t_k, t_k+1]
    then the plant timing (`timing`, the scenario's `plant.timing`; hil.sim.plant_hw):
    after_step (the paper's ideal, zero delay: u_k acts at once)
        y_{k+1} = plant.step(tau, period_s)
        torque_actual_wire = cmd_wire          # 0x6077 reported at SYNC k+1
    at_sync (a CiA 402 drive with synchronous PDOs: u_k is latched at SYNC k+1, one period late)
        y_{k+1} = plant.step(decode(latched_wire), period_s)   # latched at SYNC k
        torque_actual_wire = latched_wire
        latched_wire = cmd_wire                # the RPDO the drives latch at SYNC k+1

Before the loop the environment at t_0 is set and y_0 = plant.outputs(); the torque actual
of cycle 0 is zero per-mille (the drives were idle), and so (at_sync) is the torque latched
at SYNC 0 (the controller sends zero torque during the enable sequence). The F/T noise
generator is `sensors.new_rng()`, drawn once per cycle. `Trace.tau_applied_nm[k]` is the
torque applied over [t_k, t_k+1] in either timing.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence

import numpy as np

from hil.control.gc_pause import GcPause
from hil.control.loop import ControlLoop, LockStep
from hil.control.step import ControlStep, StepOutput
from hil.errors import ConfigError
from hil.plant.environment import EnvironmentSample, environment_at
from hil.recording.schemas import ControllerCycle
from hil.scenario import EnvironmentConfig
from hil.sensors import DriveFeedback, SensorSuite
from hil.sim.plant_hw import InProcessPlant, PlantDiverged, _get
from hil.types import ControllerLike, PlantLike, Trace

__all__ = ["ControllerLike", "EnvironmentSample", "PlantLike", "Trace", "TraceRecorder",
           "environment_at", "run_closed_loop"]


class TraceRecorder:
    """Each cycle of an in-process run into the arrays of a `Trace` (NaN where not reached)."""

    def __init__(self, n: int, hw: InProcessPlant, controller: ControllerLike,
                 sensors: SensorSuite, internals_keys: Sequence[str]) -> None:
        self.hw, self.controller, self.sensors = hw, controller, sensors
        self.internals_keys = tuple(internals_keys)
        self.rec = {name: np.full((n, w), np.nan) for name, w in (
            ("q", 6), ("dq", 6), ("p", 3), ("wW", 6), ("wS", 6), ("tr", 6), ("ta", 6))}
        self.scalars = {name: np.full(n, np.nan) for name in ("t", "pen", "xe", "ke")}
        self.cmd_wire = np.zeros((n, 6), dtype=np.int64)
        self.sat = np.zeros((n, 6), dtype=bool)
        self.compute_ns = np.zeros(n, dtype=np.int64)
        self.ints: dict[str, list[np.ndarray]] = {k: [] for k in internals_keys}
        self.n_done = 0

    def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None:
        y, ek, rec, scalars = self.hw.sampled_y, self.hw.sampled_env, self.rec, self.scalars
        scalars["t"][k] = out.meas.t_ns * 1e-9
        scalars["pen"][k] = float(_get(y, "penetration_m"))
        scalars["xe"][k] = ek.surface_pos_m
        scalars["ke"][k] = ek.stiffness_n_m
        rec["q"][k], rec["dq"][k], rec["p"][k] = _get(y, "q_rad"), _get(y, "dq_rad_s"), _get(y, "p_WE")
        rec["wW"][k], rec["wS"][k] = _get(y, "wrench_W"), out.meas.wrench_S
        # Lock-step wrote (and the plant applied) this cycle's command before the record.
        rec["tr"][k], rec["ta"][k] = out.u_nm, self.hw.applied_nm
        self.cmd_wire[k] = out.cmd_wire
        self.sat[k] = self.sensors.torque.saturated(out.u_nm)
        self.compute_ns[k] = cycle.compute_ns
        if self.internals_keys:
            internals = self.controller.internals()
            for key in self.internals_keys:
                self.ints[key].append(np.asarray(internals[key], dtype=np.float64).copy())
        self.n_done = k + 1

    def record_missed(self, k: int, cycle: ControllerCycle) -> None:
        """The in-process plant never misses a cycle; were one missed, its row stays NaN."""
        self.n_done = k + 1

    def trace(self, n: int, period_ns: int, period_s: float, diverged_at: float | None) -> Trace:
        internals_arr: dict[str, np.ndarray] = {}
        for key, rows in self.ints.items():
            arr = np.full((n, *rows[0].shape), np.nan) if rows else np.full((n, 1), np.nan)
            if rows:
                arr[:len(rows)] = np.stack(rows)
            internals_arr[key] = arr
        rec, sc = self.rec, self.scalars
        return Trace(
            t_s=np.arange(n) * (period_ns * 1e-9), q_rad=rec["q"], dq_rad_s=rec["dq"], p_WE=rec["p"],
            wrench_W=rec["wW"], wrench_S_meas=rec["wS"], penetration_m=sc["pen"],
            surface_pos_m=sc["xe"], stiffness_n_m=sc["ke"], tau_request_nm=rec["tr"],
            tau_applied_nm=rec["ta"], tau_cmd_wire=self.cmd_wire, saturated=self.sat,
            compute_ns=self.compute_ns, internals=internals_arr, period_s=period_s,
            diverged_at_s=diverged_at,
        )


def run_closed_loop(
    plant: PlantLike,
    controller: ControllerLike,
    sensors: SensorSuite,
    env: EnvironmentConfig,
    period_s: float,
    n_steps: int,
    *,
    internals_keys: Sequence[str] = ("X", "X_c", "X_d", "F_d", "e"),
    progress: Callable[[int], None] | None = None,
    stop_on_divergence: bool = True,
    max_abs_q_rad: float = 2.0 * np.pi,
    timing: str = "at_sync",
) -> Trace:
    """Run `n_steps` cycles (module docstring) with the plant `timing` ("at_sync" or
    "after_step"). A run whose joints leave |q| < max_abs_q_rad or go non-finite stops
    there (the rest of the trace is NaN, `diverged_at_s` says when)."""
    if n_steps <= 0:
        raise ConfigError(f"n_steps = {n_steps}: must be > 0")
    period_ns = round(period_s * 1e9)
    if period_ns <= 0:
        raise ConfigError(f"period_s = {period_s}: must be at least 1 ns")
    hw = InProcessPlant(plant, sensors, env, period_ns, stop_on_divergence=stop_on_divergence,
                        max_abs_q_rad=max_abs_q_rad, timing=timing)
    recorder = TraceRecorder(n_steps, hw, controller, sensors, internals_keys)
    loop = ControlLoop(hw, ControlStep(controller, sensors, period_ns), LockStep(period_ns),
                       recorders=(recorder,), gc=GcPause(enabled=False),
                       progress=None if progress is None else (lambda done, _n: progress(done)),
                       progress_every=1)
    with contextlib.suppress(PlantDiverged):  # the trace says when (diverged_at_s); the rest stays NaN
        loop.run(n_steps)
    return recorder.trace(n_steps, period_ns, period_s, hw.diverged_at_s)
