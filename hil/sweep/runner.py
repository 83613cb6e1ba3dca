"""One sweep run, as a worker executes it: the in-process closed loop or the HIL run.

`execute_run(task, fmu)` never raises for a run's own failure: a refused configuration, a
safety stop, a crashed process all come back as a result with status "failed" and the
error text, so one bad point cannot stop a sweep. The closed loop is what `hil sim` runs
(the same plant, controller, sensors and `hil.sim.closed_loop.run_closed_loop`, metrics by
`hil.apps._simulate.metrics_of`), so a sweep's row equals a lone run's metrics bit for bit. With
`task.hil` the run is `hil run`'s two processes in lock-step over Zenoh (`hil.apps._supervisor.
execute`) on a Unix socket of its own in a fresh temporary folder and a key prefix of its
own, unpinned (parallel runs must not pile onto one CPU); its metrics come from the
controller's recording, as `hil report` computes them.

The FMU: a worker uses its own cached build when its SHA-256 equals the client's, else a
copy in its temporary folder, else it asks the client's published copy through Dask
(`FmuRef.dataset`) and checks the checksum before writing it; a mismatch is a failed run.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import math
import os
import shutil
import socket
import tempfile
import time
import traceback
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis.metrics import RunMetrics, contact_force_n
from hil.errors import ConfigError, HilError
from hil.sim.closed_loop import Trace
from hil.sweep.spec import RunTask

STATUS_OK, STATUS_DIVERGED, STATUS_FAILED = "ok", "diverged", "failed"


@dataclass(frozen=True)
class FmuRef:
    """The client's FMU: its checksum, its path on the client's machine, and the Dask
    dataset name under which the client published its bytes (None when serial)."""

    sha256: str
    client_path: str
    dataset: str | None = None


_resolved: dict[str, Path] = {}


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def client_fmu_ref(dataset: str | None = None) -> FmuRef:
    from plant_fmu.build import ensure_built

    path = ensure_built()
    return FmuRef(sha256=sha256_file(path), client_path=str(path), dataset=dataset)


def resolve_fmu(ref: FmuRef) -> Path:
    """A local FMU file whose SHA-256 is `ref.sha256` (see the module docstring)."""
    if ref.sha256 in _resolved:
        return _resolved[ref.sha256]
    from plant_fmu.build import fmu_path

    cache = Path(tempfile.gettempdir()) / "hil-sweep-fmu" / f"{ref.sha256[:32]}.fmu"
    for cand in (fmu_path(), Path(ref.client_path), cache):
        if cand.is_file() and sha256_file(cand) == ref.sha256:
            _resolved[ref.sha256] = cand
            return cand
    if ref.dataset is None:
        raise ConfigError(f"no FMU with SHA-256 {ref.sha256[:16]} on this machine: run `hil build-fmu`")
    from distributed import get_client

    data = get_client().get_dataset(ref.dataset).result()
    got = hashlib.sha256(data).hexdigest()
    if got != ref.sha256:
        raise HilError(f"the FMU sent by the client has SHA-256 {got[:16]}, expected {ref.sha256[:16]}: "
                       "refusing it (rebuild with `hil build-fmu` on the client)")
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, cache)
    _resolved[ref.sha256] = cache
    return cache


def warm_worker() -> str:
    """Import what a run needs (client.run on every worker: benchmarks keep imports out of
    the timed part)."""
    import controller  # noqa: F401
    import hil.apps._simulate  # noqa: F401
    from hil.model import load_arm

    load_arm()
    return "ok"


def _never(v: float | None) -> float:
    return math.inf if v is None else float(v)


def flat_metrics(m: RunMetrics, peak_force_n: float) -> dict[str, float]:
    """Every number of `hil sim`'s table as one flat row (per-segment values get _<i>)."""
    row: dict[str, float] = {
        "desired_force_n": m.desired_force_n, "band_n": m.band_n,
        "force_rms_error_n": m.force_rms_error_n, "force_peak_error_n": m.force_peak_error_n,
        "steady_force_error_n": m.steady_force_error_n, "max_overshoot_mm": m.max_overshoot_mm,
        "saturation_time_s": m.saturation_time_s,
        "diverged_at_s": math.nan if m.diverged_at_s is None else m.diverged_at_s,
        "peak_force_n": peak_force_n,
        "n_segments": float(len(m.segments)),
        # The slowest segment's settling: inf when any segment never settles.
        "settle_force_s": max((_never(s.settle_force_s) for s in m.segments), default=math.nan),
        "settle_pen_s": max((_never(s.settle_pen_s) for s in m.segments), default=math.nan),
        "peak_tau_max_nm": max(m.peak_tau_nm),
    }
    for i, s in enumerate(m.segments):
        row[f"settle_force_s_{i}"] = _never(s.settle_force_s)
        row[f"settle_pen_s_{i}"] = _never(s.settle_pen_s)
        row[f"steady_force_n_{i}"] = s.steady_force_n
        row[f"overshoot_mm_{i}"] = s.overshoot_mm
    for i, v in enumerate(m.peak_tau_nm, 1):
        row[f"peak_tau_{i}_nm"] = v
    for i, v in enumerate(m.rms_tau_nm, 1):
        row[f"rms_tau_{i}_nm"] = v
    return row


def _peak_force(trace: Trace, task: RunTask) -> float:
    env = task.scenario.environment
    f = contact_force_n(trace, env.normal, env.material_side)
    f = f[np.isfinite(f)]
    return float(np.max(f)) if f.size else math.nan


def trace_npz(trace: Trace) -> bytes:
    arrays: dict[str, np.ndarray] = {}
    for f in fields(Trace):
        v = getattr(trace, f.name)
        if isinstance(v, np.ndarray):
            arrays[f.name] = v
    for k, v in trace.internals.items():
        arrays[f"internals_{k}"] = np.asarray(v)
    arrays["period_s"] = np.array(trace.period_s)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def closed_loop_trace(task: RunTask, fmu_path: Path | None) -> Trace:
    """The run `hil sim` makes for this scenario and controller (hil.apps._simulate.run_one), with
    the FMU file given instead of the project's build folder."""
    from controller import make_controller
    from hil.model import load_arm
    from hil.scenario import plant_parameters
    from hil.sensors import SensorSuite
    from hil.sim.closed_loop import run_closed_loop

    sc = task.scenario
    arm = load_arm()
    ctrl_arm = load_arm(payload_mass_kg=sc.controller_model.payload_mass_kg)
    controller = make_controller(task.controller, sc.controller, ctrl_arm, sc.scenario.period_s)
    sensors = SensorSuite.from_config(sc.sensors, arm)
    params = plant_parameters(sc, [d.viscous_nm_s_rad for d in arm.drives], [d.coulomb_nm for d in arm.drives])
    q0, dq0 = np.array(sc.start.q_rad), np.array(sc.start.dq_rad_s)
    plant: Any
    if task.plant == "fmu":
        from hil.plant.fmu import ArmFmu

        assert fmu_path is not None
        plant = ArmFmu(fmu_path, parameters=params, q0_rad=q0, dq0_rad_s=dq0)
    else:
        from hil.plant.pyplant import PyArmPlant

        plant = PyArmPlant(parameters=params, q0_rad=q0, dq0_rad_s=dq0)
    try:
        return run_closed_loop(plant, controller, sensors, sc.environment, sc.scenario.period_s,
                               sc.n_steps, timing=sc.plant.timing)
    finally:
        plant.close()


# A HIL run of a sweep without a fault plan supervises the master's heartbeat at this
# consumer time instead of hil run's 90 ms: the sweep's runs share the machine's CPUs
# (n workers, four processes each, lock-step), and a run descheduled for 90 ms is not a lost
# master (CI, 2026-12-24: two parallel runs on 2 CPUs tripped EMCY 0x8130 after 107 ms). A
# dead controller still stops its drives within a second; a fault plan keeps hil run's 90 ms,
# so a heartbeat fault behaves in a sweep as in hil run.
SWEEP_CONSUMER_HEARTBEAT_MS = 1000


def hil_argv(task: RunTask, fmu_path: Path, work: Path) -> list[str]:
    """`hil run`'s arguments for one sweep task (its scenario and fault plan written to `work`)."""
    from hil.transport.zenoh_config import unix_endpoint

    scen = work / "scenario.toml"
    scen.write_text(task.scenario_toml)
    argv = [str(scen)]
    for k, v in task.overrides:
        argv += ["--set", f"{k}={v}"]
    argv += ["--controller", task.controller, "--transport", "zenoh",
             "--endpoint", unix_endpoint(work / "zenoh.sock"), "--key-prefix", f"hil/can/sweep{task.key}",
             "--out", str(work / "run"), "--cpus", "none", "--fmu", str(fmu_path)]
    if task.fault_plan_toml:
        plan = work / "faults.toml"
        plan.write_text(task.fault_plan_toml)
        argv += ["--faults", str(plan)]
    else:
        argv += ["--consumer-heartbeat-ms", str(SWEEP_CONSUMER_HEARTBEAT_MS)]
    if task.hil_timeout_s:
        argv += ["--timeout", str(task.hil_timeout_s)]
    return argv


def _hil_trace(task: RunTask, fmu_path: Path, work: Path) -> tuple[Trace, dict[str, bytes]]:
    from hil.analysis.control import read_control_signals, trace_from_signals
    from hil.apps import _supervisor
    from hil.model import load_arm
    from hil.recording.reader import open_recording
    from hil.sensors import SensorSuite

    argv = hil_argv(task, fmu_path, work)
    p = argparse.ArgumentParser()
    _supervisor.add_arguments(p)
    outcome = _supervisor.execute(p.parse_args(argv))
    if outcome.returncode != 0:
        raise HilError(f"hil run exit {outcome.returncode}: {outcome.message.strip()}")
    rec = open_recording(outcome.out_dir / "controller.mcap")
    sensors = SensorSuite.from_config(task.scenario.sensors, load_arm())
    trace = trace_from_signals(read_control_signals(rec), task.scenario, sensors)
    kept: dict[str, bytes] = {}
    if task.keep == "mcap":
        for name in ("controller.mcap", "plant.mcap"):
            f = outcome.out_dir / name
            if f.is_file():
                kept[name] = f.read_bytes()
    return trace, kept


def execute_run(task: RunTask, fmu: FmuRef | None) -> dict[str, Any]:
    """Run one task; a result dict (key, status, error, wall_s, cpu_s, worker, metrics, artifacts)."""
    t0, c0 = time.perf_counter(), time.process_time()
    result: dict[str, Any] = {"key": task.key, "status": STATUS_FAILED, "error": "", "metrics": {},
                              "artifacts": {}, "worker": f"{socket.gethostname()}:{os.getpid()}"}
    work: Path | None = None
    try:
        with warnings.catch_warnings():
            # A diverged run's NaN tail makes numpy warn in the metrics; its status says so.
            warnings.simplefilter("ignore", RuntimeWarning)
            fmu_path = resolve_fmu(fmu) if (fmu is not None and (task.plant == "fmu" or task.hil)) else None
            metrics: RunMetrics
            if task.hil:
                assert fmu_path is not None
                work = Path(tempfile.mkdtemp(prefix="hil-sweep-"))
                trace, kept = _hil_trace(task, fmu_path, work)
                from hil.analysis.control import control_metrics

                metrics = control_metrics(trace, task.scenario, task.controller)
            else:
                trace = closed_loop_trace(task, fmu_path)
                kept = {}
                from hil.apps._simulate import metrics_of

                metrics = metrics_of(task.scenario, task.controller, trace)
            result["metrics"] = flat_metrics(metrics, _peak_force(trace, task))
        if task.keep == "traces":
            kept["trace.npz"] = trace_npz(trace)
        result["artifacts"] = kept
        result["status"] = STATUS_DIVERGED if metrics.diverged_at_s is not None else STATUS_OK
    except Exception as exc:
        msg = f"{type(exc).__name__}: {exc}".strip()
        if not isinstance(exc, HilError):
            # Not one of the project's own errors: keep where it came from.
            frames = traceback.extract_tb(exc.__traceback__)[-3:]
            msg += " (at " + " < ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}"
                                        for f in reversed(frames)) + ")"
        result["error"] = msg[:2000]
    finally:
        if work is not None:
            shutil.rmtree(work, ignore_errors=True)
    result["wall_s"] = time.perf_counter() - t0
    # CPU time of the whole worker process over the run (its Dask threads included): on a
    # shared machine the wall time says how busy the machine was, this says what the run cost
    # (for a HIL run, the worker's part only: its two processes are not counted).
    result["cpu_s"] = time.process_time() - c0
    return result
