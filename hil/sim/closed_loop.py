"""The in-process closed loop: controller and plant stepped at one fixed control period.

This is the reference every HIL transport must reproduce bit for bit (contracts.md §3).
The plant (`hil.plant.fmu.ArmFmu`, or anything with its API) and the controller (anything with
`update(Measurement) -> tau_nm`) are injected; this module imports neither `controller/`
nor `plant_fmu/`. One cycle k, at t_k = k * period_ns:

    plant.set_environment(env(t_k))            # surface x_e, its rate, K_e, B_e at t_k
    wire = sensors.encode_feedback(y_k, torque_actual_wire, rng)   # drive / sensor side
    meas = sensors.measurement(t_k, wire)      # controller side: integers -> SI
    u = controller.update(meas)                # N.m
    cmd_wire = sensors.encode_command(u)       # 0x6071 per-mille, clamped at 0x6072
    tau = sensors.decode_command(cmd_wire)     # what the drive applies over [t_k, t_k+1]
    y_{k+1} = plant.step(tau, period_s)
    torque_actual_wire = cmd_wire              # 0x6077 reported at SYNC k+1

Before the loop the environment at t_0 is set and y_0 = plant.outputs(); the torque actual
of cycle 0 is zero per-mille (the drives were idle). The F/T noise generator is
`sensors.new_rng()`, drawn once per cycle.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hil.errors import ConfigError, SafetyStop
from hil.scenario import EnvironmentConfig
from hil.sensors import Measurement, SensorSuite


class PlantLike(Protocol):
    """The part of contracts.md §2 the loop uses (ArmFmu and PyArmPlant both have it)."""

    def set_environment(self, surface_pos_m: float, surface_vel_m_s: float,
                        stiffness_n_m: float, damping_n_s_m: float) -> None: ...

    def step(self, tau_nm: np.ndarray, dt_s: float) -> object: ...

    def outputs(self) -> object: ...


class ControllerLike(Protocol):
    def update(self, m: Measurement) -> np.ndarray: ...

    def internals(self) -> Mapping[str, np.ndarray]: ...


@dataclass(frozen=True)
class EnvironmentSample:
    surface_pos_m: float
    surface_vel_m_s: float
    stiffness_n_m: float
    damping_n_s_m: float


def environment_at(env: EnvironmentConfig, t_s: float) -> EnvironmentSample:
    pos, vel = env.surface(t_s)
    return EnvironmentSample(pos, vel, env.stiffness(t_s), env.damping_n_s_m)


@dataclass(frozen=True)
class Trace:
    """Everything one run records, sample k at t_s[k] (before the command of cycle k)."""

    t_s: np.ndarray  # (N,)
    q_rad: np.ndarray  # (N, 6) true plant state
    dq_rad_s: np.ndarray  # (N, 6)
    p_WE: np.ndarray  # (N, 3) true tool point
    wrench_W: np.ndarray  # (N, 6) true F_e, world
    wrench_S_meas: np.ndarray  # (N, 6) decoded F/T measurement, sensor frame
    penetration_m: np.ndarray  # (N,)
    surface_pos_m: np.ndarray  # (N,)
    stiffness_n_m: np.ndarray  # (N,)
    tau_request_nm: np.ndarray  # (N, 6) controller output
    tau_applied_nm: np.ndarray  # (N, 6) decoded drive command (quantized, clamped)
    tau_cmd_wire: np.ndarray  # (N, 6) int64 per-mille on the wire (or float bits if ideal)
    saturated: np.ndarray  # (N, 6) bool, clamped at 0x6072
    compute_ns: np.ndarray  # (N,) controller.update wall time (diagnostic, not part of the state)
    internals: Mapping[str, np.ndarray]  # (N, ...) recorded controller internals
    period_s: float
    diverged_at_s: float | None  # first time the run left the sane range, None if it never did


def _get(y: object, name: str) -> np.ndarray:
    return np.asarray(getattr(y, name))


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
) -> Trace:
    """Run `n_steps` cycles of contracts.md §3. A run whose joints leave |q| < max_abs_q_rad or
    go non-finite stops there (the rest of the trace is NaN, `diverged_at_s` says when)."""
    if n_steps <= 0:
        raise ConfigError(f"n_steps = {n_steps}: must be > 0")
    period_ns = round(period_s * 1e9)
    if period_ns <= 0:
        raise ConfigError(f"period_s = {period_s}: must be at least 1 ns")
    n = n_steps
    rec = {name: np.full((n, w), np.nan) for name, w in (
        ("q", 6), ("dq", 6), ("p", 3), ("wW", 6), ("wS", 6), ("tr", 6), ("ta", 6))}
    scalars = {name: np.full(n, np.nan) for name in ("t", "pen", "xe", "ke")}
    cmd_wire = np.zeros((n, 6), dtype=np.int64)
    sat = np.zeros((n, 6), dtype=bool)
    compute_ns = np.zeros(n, dtype=np.int64)
    ints: dict[str, list[np.ndarray]] = {k: [] for k in internals_keys}
    rng = sensors.new_rng()
    e0 = environment_at(env, 0.0)
    plant.set_environment(e0.surface_pos_m, e0.surface_vel_m_s, e0.stiffness_n_m, e0.damping_n_s_m)
    y = plant.outputs()
    torque_actual_wire = sensors.zero_torque_wire()
    diverged_at: float | None = None
    for k in range(n):
        t_ns = k * period_ns
        t_s = t_ns * 1e-9
        ek = environment_at(env, t_s)
        plant.set_environment(ek.surface_pos_m, ek.surface_vel_m_s, ek.stiffness_n_m, ek.damping_n_s_m)
        q, dq, w_s = _get(y, "q_rad"), _get(y, "dq_rad_s"), _get(y, "wrench_S")
        if not (np.all(np.isfinite(q)) and np.all(np.abs(q) < max_abs_q_rad)):
            diverged_at = t_s
            if stop_on_divergence:
                break
        wire = sensors.encode_feedback(q, dq, torque_actual_wire, w_s, rng)
        meas = sensors.measurement(t_ns, wire)
        c0 = time.perf_counter_ns()
        u = np.asarray(controller.update(meas), dtype=np.float64)
        compute_ns[k] = time.perf_counter_ns() - c0
        if u.shape != (6,) or not np.all(np.isfinite(u)):
            raise SafetyStop(f"controller returned a non-finite or misshaped torque at t = {t_s:.4f} s: {u}")
        wire_cmd = sensors.encode_command(u)
        tau = sensors.decode_command(wire_cmd)
        # Record sample k.
        scalars["t"][k] = t_s
        scalars["pen"][k] = float(_get(y, "penetration_m"))
        scalars["xe"][k] = ek.surface_pos_m
        scalars["ke"][k] = ek.stiffness_n_m
        rec["q"][k], rec["dq"][k], rec["p"][k] = q, dq, _get(y, "p_WE")
        rec["wW"][k], rec["wS"][k] = _get(y, "wrench_W"), meas.wrench_S
        rec["tr"][k], rec["ta"][k] = u, tau
        cmd_wire[k] = wire_cmd
        sat[k] = sensors.torque.saturated(u)
        if internals_keys:
            internals = controller.internals()
            for key in internals_keys:
                ints[key].append(np.asarray(internals[key], dtype=np.float64).copy())
        y = plant.step(tau, period_s)
        torque_actual_wire = wire_cmd
        if progress is not None:
            progress(k + 1)
    n_done = len(ints[internals_keys[0]]) if internals_keys else n
    internals_arr: dict[str, np.ndarray] = {}
    for key, rows in ints.items():
        arr = np.full((n, *rows[0].shape), np.nan) if rows else np.full((n, 1), np.nan)
        if rows:
            arr[:n_done] = np.stack(rows)
        internals_arr[key] = arr
    return Trace(
        t_s=np.arange(n) * (period_ns * 1e-9), q_rad=rec["q"], dq_rad_s=rec["dq"], p_WE=rec["p"],
        wrench_W=rec["wW"], wrench_S_meas=rec["wS"], penetration_m=scalars["pen"],
        surface_pos_m=scalars["xe"], stiffness_n_m=scalars["ke"], tau_request_nm=rec["tr"],
        tau_applied_nm=rec["ta"], tau_cmd_wire=cmd_wire, saturated=sat, compute_ns=compute_ns,
        internals=internals_arr, period_s=period_s, diverged_at_s=diverged_at,
    )
