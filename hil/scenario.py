"""Typed scenarios: the paper's Section 4 runs as TOML files, and the controller's config schema.

A scenario fixes everything a closed-loop run depends on: the environment (surface
position over time, its normal and the side the material is on, stiffness schedule,
damping), the start pose, the desired force and reference depth, the controller gains
(`ControllerConfig`, defined in `hil/types.py` so that `controller/` imports the schema
without this loader; re-exported here), the sensor and
drive models, and the plant/model mismatch. Every field carries its unit in its name.
`load_scenario(path, overrides)` reads a TOML file, applies `--set a.b=v` overrides
(values parsed as TOML, so lists and strings work) and checks every key and type: an
unknown key, a wrong type or an impossible value raises `ConfigError` naming the field
and the fix. Shipped scenarios live in `hil/scenarios/*.toml` (`shipped_scenarios()`).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hil.config import bounds, build, read_toml
from hil.errors import ConfigError
from hil.transport.faults import FaultPlan
from hil.types import CONTROLLER_KINDS, ControllerConfig, check_len

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

# Bounds on a run's length (a typo like duration_s = 1e12 must not start a run that cannot
# end, nor allocate per-cycle arrays that do not fit in memory; period_s = 1e-300 is no period).
MIN_PERIOD_S = 1e-5
MAX_DURATION_S = 3600.0
MAX_CYCLES = 2_000_000


@dataclass(frozen=True)
class ScenarioInfo:
    name: str = "unnamed"
    description: str = ""
    duration_s: float = 8.0
    period_s: float = 0.001

    def __post_init__(self) -> None:
        if not (self.period_s > 0.0 and self.duration_s > 0.0):
            raise ConfigError("scenario.period_s and scenario.duration_s must be > 0")
        if not self.period_s >= MIN_PERIOD_S:
            raise ConfigError(f"scenario.period_s = {self.period_s:g}: must be >= {MIN_PERIOD_S:g} s "
                              "(the bound MIN_PERIOD_S; a CAN cycle cannot be shorter)")
        if not self.duration_s <= MAX_DURATION_S:
            raise ConfigError(f"scenario.duration_s = {self.duration_s:g}: must be <= "
                              f"{MAX_DURATION_S:g} s (the bound MAX_DURATION_S); split longer runs")
        if self.duration_s < self.period_s:
            raise ConfigError("scenario.duration_s must be at least one period_s")
        n = round(self.duration_s / self.period_s)
        if n > MAX_CYCLES:
            raise ConfigError(f"scenario.duration_s / period_s = {n} cycles: more than the bound "
                              f"MAX_CYCLES = {MAX_CYCLES}; shorten the run or lengthen the period")


@dataclass(frozen=True)
class StartConfig:
    q_rad: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    dq_rad_s: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        check_len("start.q_rad", self.q_rad, 6)
        check_len("start.dq_rad_s", self.dq_rad_s, 6)


@dataclass(frozen=True)
class EnvironmentConfig:
    """x_e(t) = surface_pos_m + surface_rate_m_s t + surface_amp_m sin(surface_omega_rad_s t)."""

    normal: tuple[float, ...] = (0.0, 1.0, 0.0)  # unit, world
    material_side: int = -1  # material fills {p: side (n.p - x_e) > 0}; -1 = below y = x_e
    surface_pos_m: float = -0.130
    surface_rate_m_s: float = 0.0
    surface_amp_m: float = 0.0
    surface_omega_rad_s: float = 0.0
    damping_n_s_m: float = 2.0
    # Piecewise-constant K_e: stiffness_n_m[i] holds from stiffness_switch_s[i-1] (exclusive).
    stiffness_n_m: tuple[float, ...] = (1000.0,)
    stiffness_switch_s: tuple[float, ...] = ()
    no_pull: bool = True  # clamp F >= 0: a surface cannot pull (docs/design.md, control correction 7)

    def __post_init__(self) -> None:
        check_len("environment.normal", self.normal, 3)
        if abs(math.sqrt(sum(v * v for v in self.normal)) - 1.0) > 1e-9:
            raise ConfigError(f"environment.normal = {self.normal}: must be a unit vector")
        if self.material_side not in (-1, 1):
            raise ConfigError(f"environment.material_side = {self.material_side}: must be +1 or -1")
        if len(self.stiffness_n_m) != len(self.stiffness_switch_s) + 1:
            raise ConfigError(
                "environment.stiffness_n_m needs exactly one more entry than stiffness_switch_s "
                f"(got {len(self.stiffness_n_m)} and {len(self.stiffness_switch_s)})")
        if any(k < 0.0 for k in self.stiffness_n_m) or self.damping_n_s_m < 0.0:
            raise ConfigError("environment.stiffness_n_m and damping_n_s_m must be >= 0")
        if list(self.stiffness_switch_s) != sorted(self.stiffness_switch_s):
            raise ConfigError("environment.stiffness_switch_s must be increasing")

    def surface(self, t_s: float) -> tuple[float, float]:
        """x_e(t) [m] and its rate [m/s]."""
        w = self.surface_omega_rad_s
        pos = self.surface_pos_m + self.surface_rate_m_s * t_s + self.surface_amp_m * math.sin(w * t_s)
        vel = self.surface_rate_m_s + self.surface_amp_m * w * math.cos(w * t_s)
        return pos, vel

    def stiffness(self, t_s: float) -> float:
        """K_e(t): the paper's 4.1 switches at 2 < t, so a switch time belongs to the earlier value."""
        i = 0
        while i < len(self.stiffness_switch_s) and t_s > self.stiffness_switch_s[i] + 1e-12:
            i += 1
        return self.stiffness_n_m[i]


@dataclass(frozen=True)
class TaskConfig:
    desired_force_n: float = 10.0  # |F_d| pressing into the material along the normal
    # X_d along the normal: this far inside the (moving) surface; IC's force follows from it.
    ref_depth_m: float = 0.010

    def __post_init__(self) -> None:
        if self.desired_force_n < 0.0:
            raise ConfigError("task.desired_force_n must be >= 0 (it is a magnitude along the normal)")


PLANT_TIMINGS = ("at_sync", "after_step")


@dataclass(frozen=True)
class PlantConfig:
    """Plant-side parameters (the truth); the controller's model is separate (model mismatch)."""

    payload_mass_kg: float = 0.0
    friction_scale: float = 0.0  # x the URDF joint friction (viscous + Coulomb); 0 = none
    gravity_m_s2: float = 9.81
    h_internal_s: float = 1e-4
    integrator: int = 0  # 0 RK4, 1 semi-implicit Euler
    # When the emulated drives answer a SYNC (hil.sim.closed_loop, "Plant timing"):
    # "at_sync"    as a CiA 402 drive with synchronous PDOs: the state sampled at SYNC k goes out
    #              at once, then the physics runs over [t_k, t_k+1] with the torque latched at
    #              SYNC k (one period from measurement to applied torque);
    # "after_step" the ideal zero-delay timing of the paper's Simulink study: the physics runs
    #              first and the state after it answers the SYNC.
    timing: Literal["at_sync", "after_step"] = "at_sync"

    def __post_init__(self) -> None:
        if self.timing not in PLANT_TIMINGS:
            raise ConfigError(f"plant.timing = {self.timing!r}: choose one of {list(PLANT_TIMINGS)}")
        if self.payload_mass_kg < 0.0 or self.friction_scale < 0.0:
            raise ConfigError("plant.payload_mass_kg and plant.friction_scale must be >= 0")
        if not self.h_internal_s > 0.0:
            raise ConfigError("plant.h_internal_s must be > 0")
        if self.integrator not in (0, 1):
            raise ConfigError("plant.integrator must be 0 (RK4) or 1 (semi-implicit Euler)")


@dataclass(frozen=True)
class ControllerModelConfig:
    payload_mass_kg: float = 0.0  # the payload the controller's model believes in

    def __post_init__(self) -> None:
        if self.payload_mass_kg < 0.0:
            raise ConfigError("controller_model.payload_mass_kg must be >= 0")


@dataclass(frozen=True)
class EncoderConfig:
    ideal: bool = False
    counts_per_rev: int = 131072  # 17 bit
    side: Literal["motor", "joint"] = "motor"  # motor side multiplies resolution by |gear ratio|

    def __post_init__(self) -> None:
        if self.counts_per_rev <= 0:
            raise ConfigError("sensors.encoder.counts_per_rev must be > 0")


@dataclass(frozen=True)
class TorqueConfig:
    """CiA 402 torque: INT16 per-mille of rated torque (0x6076), clamped at 0x6072."""

    ideal: bool = False
    # N.m per joint, the drive's 0x6076; [] = the URDF effort limit (joint side) or the
    # effort limit / |gear ratio| (motor side)
    rated_nm: tuple[float, ...] = ()
    max_permille: tuple[int, ...] = ()  # [] = 1000 (max torque = rated)
    # joint: the drive's torque is the joint's; motor: the motor's, joint torque = gear
    # ratio (URDF, sign kept) x motor torque, as on a real geared drive
    side: Literal["joint", "motor"] = "motor"

    def __post_init__(self) -> None:
        if self.rated_nm:
            check_len("sensors.torque.rated_nm", self.rated_nm, 6)
            if any(v <= 0.0 for v in self.rated_nm):
                raise ConfigError("sensors.torque.rated_nm entries must be > 0")
        if self.max_permille:
            check_len("sensors.torque.max_permille", self.max_permille, 6)
            if any(not 0 < v <= 32767 for v in self.max_permille):
                raise ConfigError("sensors.torque.max_permille entries must be in 1..32767 (INT16)")


@dataclass(frozen=True)
class FtConfig:
    """A 6-axis F/T sensor with int16 counts (ATI-style counts per N / per N.m)."""

    ideal: bool = False
    counts_per_n: float = 50.0  # 0.02 N resolution, +-655 N range (= the layouts' ATI ft_sensor scaling)
    counts_per_nm: float = 1000.0  # 1 mN.m resolution, +-32.7 N.m range
    noise_force_n: float = 0.05  # Gaussian std per force axis
    noise_torque_nm: float = 0.002
    bias: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # N, N.m, added before quantization
    seed: int = field(default=1, metadata=bounds(ge=0, le=2**63 - 1, why="a seed of numpy's generator"))

    def __post_init__(self) -> None:
        check_len("sensors.ft.bias", self.bias, 6)
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"sensors.ft.seed = {self.seed}: must be in 0..2**63-1 (numpy's generator)")
        if not (self.counts_per_n > 0.0 and self.counts_per_nm > 0.0):
            raise ConfigError("sensors.ft.counts_per_n and counts_per_nm must be > 0")
        if self.noise_force_n < 0.0 or self.noise_torque_nm < 0.0:
            raise ConfigError("sensors.ft noise std must be >= 0")


@dataclass(frozen=True)
class SensorConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    torque: TorqueConfig = field(default_factory=TorqueConfig)
    ft: FtConfig = field(default_factory=FtConfig)


@dataclass(frozen=True)
class RunConfig:
    controllers: tuple[str, ...] = CONTROLLER_KINDS

    def __post_init__(self) -> None:
        bad = [c for c in self.controllers if c not in CONTROLLER_KINDS]
        if bad or not self.controllers:
            raise ConfigError(f"run.controllers = {list(self.controllers)}: choose from {list(CONTROLLER_KINDS)}")


@dataclass(frozen=True)
class SafetyConfig:
    """What the controller process checks every cycle; a violation is a safe stop (quick
    stop of every drive, recorded reason, exit code 3). 0 switches a numeric check off."""

    max_contact_force_n: float = 200.0  # |F_e| from the F/T sensor, N
    joint_limits: bool = True  # stop when a joint leaves its URDF position limits
    max_joint_velocity_rad_s: float = 0.0  # |dq| per joint; 0 = the URDF velocity limit
    max_torque_rate_nm_s: float = 0.0  # |tau_k - tau_k-1| / period per joint; 0 = off
    watchdog_cycles: int = 3  # real-time mode: cycles without complete feedback before the stop

    def __post_init__(self) -> None:
        for name in ("max_contact_force_n", "max_joint_velocity_rad_s", "max_torque_rate_nm_s"):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ConfigError(f"safety.{name} = {v}: must be finite and >= 0 (0 = off)")
        if self.watchdog_cycles < 1:
            raise ConfigError(f"safety.watchdog_cycles = {self.watchdog_cycles}: must be >= 1")


@dataclass(frozen=True)
class Scenario:
    scenario: ScenarioInfo = field(default_factory=ScenarioInfo)
    start: StartConfig = field(default_factory=StartConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    controller_model: ControllerModelConfig = field(default_factory=ControllerModelConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    run: RunConfig = field(default_factory=RunConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    # The run's fault plan (docs/faults.md); `hil run --faults FILE` replaces it.
    faults: FaultPlan = field(default_factory=FaultPlan,
                              metadata={"loader": FaultPlan.from_mapping})

    @property
    def n_steps(self) -> int:
        return round(self.scenario.duration_s / self.scenario.period_s)

    def events_s(self) -> tuple[float, ...]:
        """Times after which force settling is measured: the start and every stiffness switch."""
        return (0.0, *self.environment.stiffness_switch_s)




def _build(cls: Any, data: Mapping[str, Any], path: str) -> Any:
    obj = build(cls, data, path)
    if cls is Scenario:
        ctrl = data.get("controller", {})
        _check_k_d_on_force_axes(obj.controller, ctrl if isinstance(ctrl, Mapping) else {}, "controller")
    return obj


_AXES = ("x", "y", "z", "rx", "ry", "rz")
PAPER_K_D_N_M = 10.0  # the paper's K_d, every axis (Section 4)


def _check_k_d_on_force_axes(cfg: ControllerConfig, data: Mapping[str, Any], path: str) -> None:
    """Refuse a K_d on a force axis unless `k_d_on_force_axes` says what it means.

    IFTC and AVIC drop K_d along force axes by default (see ControllerConfig); a value set
    there would otherwise be silently ignored by them (issue 20). A per-axis list with a
    non-zero force-axis entry, and a scalar other than the paper's K_d = 10 N/m (which the
    shipped scenarios give and docs/results.md describes as dropped there), must say which."""
    raw = data.get("k_d_n_m")
    if "k_d_on_force_axes" in data or raw is None:
        return
    scalar = not isinstance(raw, list | tuple)
    if scalar and cfg.k_d_n_m[0] == PAPER_K_D_N_M:
        return
    hit = [i for i in range(6) if cfg.force_axes[i] and cfg.k_d_n_m[i] != 0.0]
    if hit:
        i = hit[0]
        pre = f"{path}." if path else ""
        what = f"{pre}k_d_n_m = {cfg.k_d_n_m[i]} (one value for every axis)" if scalar \
            else f"{pre}k_d_n_m[{i}] = {cfg.k_d_n_m[i]}"
        raise ConfigError(
            f"{what} is along force axis {_AXES[i]}: IC uses it, but IFTC "
            f"and AVIC take K_d = 0 there by default (the force error alone drives X_c). Set "
            f"{pre}k_d_on_force_axes = true to make them use it too (steady force error "
            f"F_d K_d / (K_e + K_d)), or = false to keep it for IC only, or write 0 there."
        )


def _set_dotted(data: dict[str, Any], dotted: str, raw: str) -> None:
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word: take it as a string (e.g. task=6d)
    parts = dotted.split(".")
    node = data
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {dotted}: {p!r} is a value, not a table")
        node = nxt
    node[parts[-1]] = value


def parse_overrides(items: Sequence[str]) -> list[tuple[str, str]]:
    out = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: write it as section.key=value, e.g. controller.alpha1=0.8")
        out.append((key.strip(), value.strip()))
    return out


def _derive(sc: Scenario) -> Scenario:
    env, task = sc.environment, sc.task
    into = [env.material_side * n for n in env.normal]  # direction into the material
    f_d = tuple([task.desired_force_n * v for v in into] + [0.0, 0.0, 0.0])
    cc = dataclasses.replace(
        sc.controller,
        f_d_w=f_d,
        ref_offset_m=env.surface_pos_m + env.material_side * task.ref_depth_m,
        ref_rate_m_s=env.surface_rate_m_s,
        ref_amp_m=env.surface_amp_m,
        ref_omega_rad_s=env.surface_omega_rad_s,
    )
    axes = [i for i, a in enumerate(cc.force_axes) if a]
    if sum(abs(v) > 1e-12 for v in env.normal) != 1 or not axes:
        raise ConfigError("environment.normal must be a world axis and controller.force_axes must "
                          "select it (the reference X_d is built per world axis)")
    return dataclasses.replace(sc, controller=cc)


def scenario_from_dict(data: Mapping[str, Any], overrides: Sequence[tuple[str, str]] = ()) -> Scenario:
    merged: dict[str, Any] = _deepcopy(data)
    for key, value in overrides:
        _set_dotted(merged, key, value)
    sc = _build(Scenario, merged, "")
    return _derive(sc)


def _deepcopy(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deepcopy(v) if isinstance(v, Mapping) else v for k, v in d.items()}


def load_scenario(path_or_name: str | Path, overrides: Sequence[tuple[str, str]] = ()) -> Scenario:
    """Load a scenario by file path or by shipped name (`plane_4_1`, `slope_4_2`, `sinusoid_4_3`)."""
    path = Path(path_or_name)
    if not path.is_file():
        candidate = SCENARIO_DIR / f"{path_or_name}.toml"
        if not candidate.is_file():
            raise ConfigError(f"scenario {path_or_name!r}: no such file and no shipped scenario of that "
                              f"name; shipped: {shipped_scenarios()}")
        path = candidate
    data = read_toml(path, "scenario")
    try:
        return scenario_from_dict(data, overrides)
    except ConfigError as exc:
        raise ConfigError(f"{path.name}: {exc}") from exc


def shipped_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


__all__ = [
    "CONTROLLER_KINDS", "ControllerConfig", "ControllerModelConfig", "EncoderConfig",
    "EnvironmentConfig", "FtConfig", "PlantConfig", "RunConfig", "Scenario", "ScenarioInfo",
    "SensorConfig", "StartConfig", "TaskConfig", "TorqueConfig", "load_scenario",
    "parse_overrides", "plant_parameters", "scenario_from_dict", "shipped_scenarios",
]


def plant_parameters(sc: Scenario, viscous_nm_s_rad: Sequence[float],
                     coulomb_nm: Sequence[float]) -> dict[str, float | int | bool]:
    """FMU parameters (docs/contracts.md §1) of a scenario; friction = friction_scale x the URDF's."""
    env, pl = sc.environment, sc.plant
    params: dict[str, float | int | bool] = {
        "env_normal_x": env.normal[0], "env_normal_y": env.normal[1], "env_normal_z": env.normal[2],
        "env_material_side": env.material_side, "env_no_pull": env.no_pull,
        "payload_mass": pl.payload_mass_kg, "gravity": pl.gravity_m_s2,
        "h_internal": pl.h_internal_s, "integrator": pl.integrator,
    }
    for i in range(6):
        params[f"friction_viscous_{i + 1}"] = pl.friction_scale * float(viscous_nm_s_rad[i])
        params[f"friction_coulomb_{i + 1}"] = pl.friction_scale * float(coulomb_nm[i])
        params[f"q0_{i + 1}"] = sc.start.q_rad[i]
        params[f"dq0_{i + 1}"] = sc.start.dq_rad_s[i]
    return params
