"""Fast Python runtime of the arm FMU: `ArmFmu`, and the `PlantOutputs` record both plants return.

`ArmFmu` opens any FMI 2.0 Co-Simulation FMU that follows the project's variable naming
(docs/fmu.md, contracts section 1) through fmpy's low-level `FMU2Slave`, checks that every
variable the project needs is there, and resolves the value references once. The per-step
path then calls the FMU's C functions directly with preallocated ctypes arrays (one setReal,
one doStep, one getReal), which costs a few microseconds instead of fmpy's ~9 us per cycle.
Every fmi2Error becomes `hil.errors.FmuError` carrying the FMU's own log message.
"""

from __future__ import annotations

import contextlib
import ctypes
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from hil.errors import FmuError

N_JOINTS = 6


@dataclass(frozen=True)
class PlantOutputs:
    """The plant's outputs after a step; wrenches are F_e, the tool ON the environment."""

    t_s: float
    q_rad: np.ndarray  # (6,)
    dq_rad_s: np.ndarray  # (6,)
    ddq_rad_s2: np.ndarray  # (6,)
    tau_applied_nm: np.ndarray  # (6,)
    wrench_W: np.ndarray  # (6,) fx fy fz mx my mz, world frame, about the tool point
    wrench_S: np.ndarray  # (6,) same, sensor (tool) frame
    p_WE: np.ndarray  # (3,)
    quat_WE: np.ndarray  # (4,) w x y z
    v_WE: np.ndarray  # (3,)
    penetration_m: float
    energy_kinetic_j: float
    energy_potential_j: float


def _names6(prefix: str) -> list[str]:
    return [f"{prefix}_{i}" for i in range(1, N_JOINTS + 1)]


INPUT_TAU = _names6("tau")
INPUT_ENV = ["env_surface_pos", "env_surface_vel", "env_stiffness", "env_damping"]
# Output order of the one getReal per step; PlantOutputs slices this buffer.
OUTPUT_NAMES: list[str] = [
    *_names6("q"), *_names6("dq"), *_names6("ddq"), *_names6("tau_applied"),
    "f_W_x", "f_W_y", "f_W_z", "m_W_x", "m_W_y", "m_W_z",
    "f_S_x", "f_S_y", "f_S_z", "m_S_x", "m_S_y", "m_S_z",
    "p_WE_x", "p_WE_y", "p_WE_z", "quat_WE_w", "quat_WE_x", "quat_WE_y", "quat_WE_z",
    "v_WE_x", "v_WE_y", "v_WE_z", "penetration", "energy_kinetic", "energy_potential",
]
PARAMETER_NAMES: list[str] = [
    "env_normal_x", "env_normal_y", "env_normal_z", "env_material_side", "env_no_pull",
    *_names6("friction_viscous"), *_names6("friction_coulomb"),
    "friction_coulomb_vel_eps", "payload_mass", "gravity", "h_internal", "integrator",
    *_names6("q0"), *_names6("dq0"),
]
REQUIRED_VARIABLES: tuple[str, ...] = (*INPUT_TAU, *INPUT_ENV, *PARAMETER_NAMES, *OUTPUT_NAMES)

_FMI2_OK, _FMI2_WARNING = 0, 1
_STATUS = ["OK", "Warning", "Discard", "Error", "Fatal", "Pending"]


_OUTPUT_FIELDS = ("t_s", "q_rad", "dq_rad_s", "ddq_rad_s2", "tau_applied_nm", "wrench_W", "wrench_S",
                  "p_WE", "quat_WE", "v_WE", "penetration_m", "energy_kinetic_j", "energy_potential_j")
if tuple(f.name for f in fields(PlantOutputs)) != _OUTPUT_FIELDS:
    raise FmuError("hil.plant.fmu: outputs_from_buffer fills PlantOutputs field by field; update _OUTPUT_FIELDS "
                   "and outputs_from_buffer to the dataclass's new field list")
_new_record = object.__new__
_c_double = ctypes.c_double


def outputs_from_buffer(t_s: float, y: np.ndarray) -> PlantOutputs:
    """Build `PlantOutputs` from one vector in `OUTPUT_NAMES` order.

    It runs every cycle, so it is lean (1.7 us instead of 4.7 us): one copy of the buffer, whose
    slices become the fields (the record owns its data; the next step does not change it), and the
    fields go straight into the record's __dict__, because a frozen dataclass's __init__ sets each
    of its 13 fields through object.__setattr__ (2 us). Same record, still frozen for its users.
    """
    c = y.copy()
    out = _new_record(PlantOutputs)
    d = out.__dict__
    d["t_s"] = t_s
    d["q_rad"] = c[0:6]
    d["dq_rad_s"] = c[6:12]
    d["ddq_rad_s2"] = c[12:18]
    d["tau_applied_nm"] = c[18:24]
    d["wrench_W"] = c[24:30]
    d["wrench_S"] = c[30:36]
    d["p_WE"] = c[36:39]
    d["quat_WE"] = c[39:43]
    d["v_WE"] = c[43:46]
    d["penetration_m"], d["energy_kinetic_j"], d["energy_potential_j"] = c[46:49].tolist()
    return out


class ArmFmu:
    """One instance of the arm FMU, stepped from Python with a lean per-step path."""

    # long function: loads the FMU and binds its ctypes fast path in one place (the order matters).
    def __init__(self, fmu_path: Path, *, parameters: Mapping[str, float | int | bool] | None = None,
                 q0_rad: np.ndarray | None = None, dq0_rad_s: np.ndarray | None = None,
                 start_time_s: float = 0.0, instance_name: str = "arm") -> None:
        from fmpy import calloc, extract, free, read_model_description
        from fmpy.fmi2 import (
            FMU2Slave,
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )

        self._path = Path(fmu_path)
        if not self._path.is_file():
            raise FmuError(f"FMU not found: {self._path} (build it with `hil build-fmu`)")
        self._messages: list[str] = []
        self._fmu: Any = None
        self._unzip_dir: str | None = None
        try:
            md = read_model_description(str(self._path))
        except Exception as exc:  # fmpy raises plain Exceptions for a broken archive
            raise FmuError(f"{self._path}: cannot read modelDescription.xml: {exc}") from exc
        if md.coSimulation is None:
            raise FmuError(f"{self._path}: not a Co-Simulation FMU")
        by_name = {v.name: v for v in md.modelVariables}
        missing = [n for n in REQUIRED_VARIABLES if n not in by_name]
        if missing:
            raise FmuError(f"{self._path}: FMU lacks {len(missing)} required variable(s): "
                           f"{', '.join(missing)} (see docs/fmu.md for the naming)")
        self._vars = by_name

        self._unzip_dir = tempfile.mkdtemp(prefix="armfmu_")
        extract(str(self._path), self._unzip_dir)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._unzip_dir,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance_name)
        self._fmu = fmu

        # Our own logger collects the FMU's messages so an FmuError can quote them. The arm FMU
        # sends each message pre-formatted (its '%' doubled, no varargs), which ctypes can read.
        def _logger(_env: Any, _name: bytes, status: int, _cat: bytes, message: bytes) -> None:
            text = message.decode("utf-8", "replace").replace("%%", "%")
            self._messages.append(f"[{_STATUS[status] if 0 <= status < 6 else status}] {text}")
            del self._messages[:-20]

        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(_logger)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        # The per-step calls use fresh function pointers without argtypes (`dll[name]` is not
        # fmpy's cached, argtypes-checked one), every argument pre-wrapped in its exact C type
        # (void*, size_t, double, int): that skips ctypes' per-argument conversion, ~0.3 us per
        # call, 1 us of the cycle. Arguments must stay wrapped: ctypes cannot check them here.
        dll = fmu.dll
        self._c_set_real = dll["fmi2SetReal"]
        self._c_get_real = dll["fmi2GetReal"]
        self._c_do_step = dll["fmi2DoStep"]
        for fn in (self._c_set_real, self._c_get_real, self._c_do_step):
            fn.restype = ctypes.c_int
        try:
            fmu.instantiate(callbacks=self._callbacks, loggingOn=False)
        except Exception as exc:
            self._cleanup()
            raise FmuError(f"{self._path}: fmi2Instantiate failed: {exc} {self._last_messages()}") from exc
        self._comp = ctypes.c_void_p(fmu.component)

        def vr_array(names: list[str]) -> Any:
            return (ctypes.c_uint * len(names))(*(by_name[n].valueReference for n in names))

        self._vr_tau = vr_array(INPUT_TAU)
        self._vr_env = vr_array(INPUT_ENV)
        self._vr_out = vr_array(OUTPUT_NAMES)
        self._buf_tau = (ctypes.c_double * N_JOINTS)()
        self._buf_env = (ctypes.c_double * len(INPUT_ENV))()
        self._buf_out = (ctypes.c_double * len(OUTPUT_NAMES))()
        # numpy views on the ctypes buffers: filling/reading them costs no per-element calls.
        self._np_tau = np.ctypeslib.as_array(self._buf_tau)
        self._np_out = np.ctypeslib.as_array(self._buf_out)
        self._n_tau = ctypes.c_size_t(N_JOINTS)
        self._n_env = ctypes.c_size_t(len(INPUT_ENV))
        self._n_out = ctypes.c_size_t(len(OUTPUT_NAMES))
        self._fmi_true = ctypes.c_int(1)  # noSetFMUStatePriorToCurrentPoint

        params: dict[str, float | int | bool] = dict(parameters or {})
        if q0_rad is not None:
            params.update(zip(_names6("q0"), np.asarray(q0_rad, dtype=float).tolist(), strict=True))
        if dq0_rad_s is not None:
            params.update(zip(_names6("dq0"), np.asarray(dq0_rad_s, dtype=float).tolist(), strict=True))
        self._t_s = float(start_time_s)
        try:
            self._call(lambda: fmu.setupExperiment(startTime=self._t_s), "fmi2SetupExperiment")
            self._call(fmu.enterInitializationMode, "fmi2EnterInitializationMode")
            for name, value in params.items():
                self._set_parameter(name, value)
            self._call(fmu.exitInitializationMode, "fmi2ExitInitializationMode")
            self._fetch()
        except BaseException:
            self.close()
            raise

    # -- helpers -------------------------------------------------------------------------------
    def _last_messages(self) -> str:
        return ("; FMU log: " + " | ".join(self._messages[-3:])) if self._messages else ""

    def _call(self, fn: Any, what: str) -> None:
        try:
            fn()
        except Exception as exc:  # fmpy raises FMICallException (an Exception) on fmi2Error
            raise FmuError(f"{what} failed{self._last_messages()}") from exc

    def _set_parameter(self, name: str, value: float | int | bool) -> None:
        var = self._vars.get(name)
        if var is None:
            raise FmuError(f"unknown FMU parameter {name!r}; known: {', '.join(PARAMETER_NAMES)}")
        vr = [var.valueReference]
        if var.type == "Real":
            self._call(lambda: self._fmu.setReal(vr, [float(value)]), f"setting {name}={value}")
        elif var.type == "Integer":
            if isinstance(value, float) and not value.is_integer():
                raise FmuError(f"parameter {name} is an Integer, got {value}")
            self._call(lambda: self._fmu.setInteger(vr, [int(value)]), f"setting {name}={value}")
        elif var.type == "Boolean":
            self._call(lambda: self._fmu.setBoolean(vr, [bool(value)]), f"setting {name}={value}")
        else:
            raise FmuError(f"parameter {name} has unsupported type {var.type}")

    def _check(self, status: int, what: str) -> None:
        if status > _FMI2_WARNING:
            raise FmuError(f"{what} returned fmi2{_STATUS[status] if status < 6 else status}"
                           f"{self._last_messages()}")

    def _fetch(self) -> None:
        self._check(self._c_get_real(self._comp, self._vr_out, self._n_out, self._buf_out), "fmi2GetReal")

    # -- public API ----------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self._t_s

    @property
    def path(self) -> Path:
        return self._path

    def set_environment(self, surface_pos_m: float, surface_vel_m_s: float,
                        stiffness_n_m: float, damping_n_s_m: float) -> None:
        b = self._buf_env
        b[0], b[1], b[2], b[3] = surface_pos_m, surface_vel_m_s, stiffness_n_m, damping_n_s_m
        self._check(self._c_set_real(self._comp, self._vr_env, self._n_env, b), "set_environment (fmi2SetReal)")

    def step(self, tau_nm: np.ndarray, dt_s: float) -> PlantOutputs:
        """Apply `tau_nm` (held) over [t, t + dt_s] and return the outputs at t + dt_s."""
        # The per-cycle path: three C calls, and the error text is only built on an error.
        self._np_tau[:] = tau_nm
        comp = self._comp
        status = self._c_set_real(comp, self._vr_tau, self._n_tau, self._buf_tau)
        if status > _FMI2_WARNING:
            self._check(status, "step: fmi2SetReal(tau)")
        status = self._c_do_step(comp, _c_double(self._t_s), _c_double(dt_s), self._fmi_true)
        if status > _FMI2_WARNING:
            self._check(status, f"step: fmi2DoStep(t={self._t_s})")
        self._t_s += dt_s
        status = self._c_get_real(comp, self._vr_out, self._n_out, self._buf_out)
        if status > _FMI2_WARNING:
            self._check(status, "fmi2GetReal")
        return outputs_from_buffer(self._t_s, self._np_out)

    def outputs(self) -> PlantOutputs:
        self._fetch()
        return outputs_from_buffer(self._t_s, self._np_out)

    def get_state(self) -> Any:
        """Opaque snapshot of the FMU (fmi2GetFMUstate); restore with `set_state`."""
        state = self._fmu.getFMUstate()
        return (state, self._t_s)

    def set_state(self, snapshot: Any) -> None:
        state, t_s = snapshot
        self._call(lambda: self._fmu.setFMUstate(state), "fmi2SetFMUstate")
        self._t_s = t_s

    def close(self) -> None:
        if self._fmu is not None:
            fmu, self._fmu = self._fmu, None
            # terminate after an error may fail; freeing must still happen
            with contextlib.suppress(Exception):
                fmu.terminate()
            with contextlib.suppress(Exception):
                fmu.freeInstance()
        self._cleanup()

    def _cleanup(self) -> None:
        if self._unzip_dir is not None:
            shutil.rmtree(self._unzip_dir, ignore_errors=True)
            self._unzip_dir = None

    def __enter__(self) -> ArmFmu:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()
