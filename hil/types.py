"""The few types every layer of `hil` shares, and the only part of `hil` besides the arm
model that `controller/` imports: what the controller gets each cycle (`Measurement`), its
configuration schema (`ControllerConfig`, `CONTROLLER_KINDS`; the scenario loader
`hil.scenario` fills it from TOML), what a plant and a controller look like to the loops
(`PlantLike`, `ControllerLike`), what one in-process run records (`Trace`), and the order
statistics of measured durations (`LatencyStats`). A small leaf module on purpose: it
imports only numpy and `hil.errors` (itself stdlib-only), so the control laws, the control
loop, the simulator, the analysis and the benchmarks can all use it without importing each
other, and `import controller` loads neither python-can, Zenoh nor the scenario loader.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from hil.errors import ConfigError

CONTROLLER_KINDS = ("ic", "avic", "iftc")

# Fields of ControllerConfig the loader computes; a TOML file sets them through [task]/[environment].
_DERIVED = {"derived": "set [task] desired_force_n / ref_depth_m and [environment] surface_* instead"}


def _six(value: float) -> tuple[float, ...]:
    return (value,) * 6


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and options of the paper's controllers (all three laws read this one schema).

    Outer loop (eq. 14, per task axis; rotational axes use the same numbers):
    `m_d_kg` M_d, `b_d_ns_m` B_d, `k_d_n_m` K_d. Inner loop (eqs. 19-22): `k_p` K_p
    [m^(1-a1)/s^2], `k_b` K_b [(m/s)^(1-a2)/s], `alpha1` (alpha2 = 2 a1/(a1+1)).
    """

    task: Literal["3d", "6d"] = "3d"
    m_d_kg: tuple[float, ...] = _six(1.0)
    b_d_ns_m: tuple[float, ...] = _six(30.0)
    k_d_n_m: tuple[float, ...] = _six(10.0)
    k_p: tuple[float, ...] = _six(500.0)
    k_b: tuple[float, ...] = _six(20.0)
    # 0.5 limit-cycles at 1 ms (docs/design.md, Control); 0.7 is quiet.
    alpha1: float = 0.7
    use_sat: bool = True  # eq. 16 Sat() around both Sig terms
    # "pos2": (q_k - 2q_{k-1} + q_{k-2})/L^2 (default, stable to Mbar/M ~ 2);
    # "eq24": the paper's (q_{k-1} - 2q_{k-2} + q_{k-3})/L^2 (stable only below ~0.8);
    # "vel1": (dq_k - dq_{k-1})/L from the drives' velocity.
    accel_estimate: Literal["pos2", "eq24", "vel1"] = "pos2"
    # Constant diagonal M-bar: explicit diagonal [kg m^2], or scale * diag M(q) at the first sample.
    mbar_diag_kgm2: tuple[float, ...] = ()
    mbar_scale: float = 0.5
    # Both contact terms of eqs. 19 + 22 (+J^T F_e now, -(J^T F_e)_{t-L}); False = pure TDE.
    contact_terms: bool = True
    # Null-space joint damping of the 3-D task, qdd_null = -k dq [1/s].
    nullspace_damping_1_s: float = 20.0
    # World task axes (x y z rx ry rz) under force control: K_d = 0 and the force error drives X_c.
    force_axes: tuple[bool, ...] = (False, True, False, False, False, False)
    # K_d along force axes for the force-tracking laws (IFTC, AVIC). False: they take K_d = 0
    # there whatever k_d_n_m says (the force error alone drives X_c: zero steady force error);
    # IC always uses k_d_n_m on every axis. True: IFTC and AVIC use k_d_n_m there too, which
    # leaves the steady force error F_d K_d / (K_e + K_d) against a wall of stiffness K_e.
    # A per-axis list k_d_n_m with a non-zero entry on a force axis must say which (the loader
    # refuses it otherwise); so must a scalar other than the paper's 10 N/m (the scalar 10,
    # as the shipped scenarios give it, needs nothing).
    k_d_on_force_axes: bool = False
    # AVIC adaptation rate [1]: stable iff sigma / L < B_d / M_d (with an ideal inner loop).
    sigma: float = 0.01
    # Derived by the scenario loader from [task] and [environment] (not settable in [controller]):
    f_d_w: tuple[float, ...] = field(default=(0.0, -10.0, 0.0, 0.0, 0.0, 0.0),
                                     metadata=_DERIVED)  # desired F_e, world [N, N.m]
    # X_d along each force axis: offset + rate t + amp sin(omega t); other axes hold X(0).
    ref_offset_m: float = field(default=-0.140, metadata=_DERIVED)
    ref_rate_m_s: float = field(default=0.0, metadata=_DERIVED)
    ref_amp_m: float = field(default=0.0, metadata=_DERIVED)
    ref_omega_rad_s: float = field(default=0.0, metadata=_DERIVED)

    def __post_init__(self) -> None:
        for name in ("m_d_kg", "b_d_ns_m", "k_d_n_m", "k_p", "k_b", "f_d_w"):
            check_len(f"controller.{name}", getattr(self, name), 6)
        check_len("controller.force_axes", self.force_axes, 6)
        for name in ("m_d_kg", "b_d_ns_m", "k_p", "k_b"):
            if any(not (v > 0.0 and math.isfinite(v)) for v in getattr(self, name)):
                raise ConfigError(f"controller.{name} = {getattr(self, name)}: every entry must be > 0")
        if any(not (v >= 0.0 and math.isfinite(v)) for v in self.k_d_n_m):
            raise ConfigError(f"controller.k_d_n_m = {self.k_d_n_m}: every entry must be >= 0")
        if not 0.0 < self.alpha1 <= 1.0:
            raise ConfigError(f"controller.alpha1 = {self.alpha1}: must be in (0, 1] (the paper: 0 < alpha1 < 1)")
        if self.mbar_diag_kgm2:
            check_len("controller.mbar_diag_kgm2", self.mbar_diag_kgm2, 6)
            if any(v <= 0.0 for v in self.mbar_diag_kgm2):
                raise ConfigError("controller.mbar_diag_kgm2: entries must be > 0 (or [] for mbar_scale)")
        if not self.mbar_scale > 0.0:
            raise ConfigError(f"controller.mbar_scale = {self.mbar_scale}: must be > 0 (0.5 is the default)")
        if self.nullspace_damping_1_s < 0.0:
            raise ConfigError("controller.nullspace_damping_1_s must be >= 0")
        if self.sigma < 0.0:
            raise ConfigError(f"controller.sigma = {self.sigma}: must be >= 0 (negative is always unstable)")

    @property
    def alpha2(self) -> float:
        return 2.0 * self.alpha1 / (self.alpha1 + 1.0)


def check_len(name: str, value: Sequence[Any], n: int) -> None:
    """Refuse a field `name` that has not exactly `n` entries (`ConfigError`)."""
    if len(value) != n:
        raise ConfigError(f"{name} has {len(value)} entries, needs {n}")


@dataclass(frozen=True)
class Measurement:
    """What the controller gets each cycle (docs/contracts.md §4; `controller.Measurement` is this class).

    Defined here, in the leaf module `controller/` may import, so that the closed loop and
    the controller process build it without importing `controller/`, and the controller gets
    it without importing the sensor models; `SensorSuite.measurement` (hil/sensors.py) fills it.
    """

    t_ns: int
    q_rad: np.ndarray  # (6,) as the drives report (decoded counts)
    dq_rad_s: np.ndarray  # (6,)
    wrench_S: np.ndarray  # (6,) measured F_e (tool on environment), sensor frame, decoded
    tau_prev_nm: np.ndarray  # (6,) torque the drives applied last cycle (decoded per-mille)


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
