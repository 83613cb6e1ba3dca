"""The few types every layer of `hil` shares: what a plant and a controller look like to the
loops (`PlantLike`, `ControllerLike`), what one in-process run records (`Trace`), and the
order statistics of measured durations (`LatencyStats`). A small leaf module on purpose:
it imports only numpy and `hil.sensors`, so the control loop, the simulator, the analysis
and the benchmarks can all use it without importing each other.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hil.sensors import Measurement


class PlantLike(Protocol):
    """The plant API the loops use (`hil.plant.fmu.ArmFmu` and `hil.plant.pyplant.PyArmPlant`
    both have it); docs/architecture.md, "The plant"."""

    def set_environment(self, surface_pos_m: float, surface_vel_m_s: float,
                        stiffness_n_m: float, damping_n_s_m: float) -> None: ...

    def step(self, tau_nm: np.ndarray, dt_s: float) -> object: ...

    def outputs(self) -> object: ...


class ControllerLike(Protocol):
    """A control law: `update(Measurement) -> tau_nm` (6,), and its internals for the record."""

    def update(self, m: Measurement) -> np.ndarray: ...

    def internals(self) -> Mapping[str, np.ndarray]: ...


@dataclass(frozen=True)
class Trace:
    """Everything one in-process run records, sample k at t_s[k] (before the command of cycle k)."""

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
    compute_ns: np.ndarray  # (N,) control step wall time (diagnostic, not part of the state)
    internals: Mapping[str, np.ndarray]  # (N, ...) recorded controller internals
    period_s: float
    diverged_at_s: float | None  # when the run left the sane range, None if it never did


@dataclass(frozen=True)
class LatencyStats:
    """Order statistics of a sample of durations, in microseconds."""

    n: int
    median_us: float
    p99_us: float
    p999_us: float
    max_us: float
    mean_us: float

    @classmethod
    def from_ns(cls, samples_ns: np.ndarray | list[int]) -> LatencyStats:
        a = np.asarray(samples_ns, dtype=np.float64) / 1e3
        if a.size == 0:
            raise ValueError("LatencyStats needs at least one sample")
        return cls(
            n=int(a.size),
            median_us=float(np.median(a)),
            p99_us=float(np.percentile(a, 99)),
            p999_us=float(np.percentile(a, 99.9)),
            max_us=float(a.max()),
            mean_us=float(a.mean()),
        )
