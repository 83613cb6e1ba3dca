"""Control metrics of a run from the controller's own recording (no plant file needed).

`hil.analysis.metrics.compute_metrics` works on a closed-loop `Trace`; this module builds one from
the signals the controller recorded every cycle (`hil.control.node`): the decoded
joint state with the commanded torque (`/controller/joint_state`, effort = the control
law's output), the measured wrench (`/controller/wrench_measured`) and the task state
(`/controller/task_state`: X, X_c, X_d, F_d and the internals, among them the measured
wrench in world axes F_e_W). Contact force and penetration are therefore the ones the
controller saw: the F/T sensor's (quantized, noisy, biased) and the tool point X against
the scenario's surface x_e(t). That is all a recording from real hardware has; the
simulated truth lives only in the plant's file. Applied torque = the command after the
drive's per-mille quantization and 0x6072 clamp (`SensorSuite`), saturation from the same.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from hil.analysis.metrics import RunMetrics, compute_metrics
from hil.errors import RecordingError
from hil.recording import schemas as S
from hil.recording.reader import Recording
from hil.scenario import Scenario
from hil.sensors import SensorSuite
from hil.types import Trace

TOPIC_JOINT_STATE = "/controller/joint_state"
TOPIC_WRENCH = "/controller/wrench_measured"
TOPIC_TASK_STATE = "/controller/task_state"


@dataclass(frozen=True)
class ControlSignals:
    """Per control cycle (row k = cycle[k]), as recorded by the controller."""

    cycle: np.ndarray  # (N,)
    q_rad: np.ndarray  # (N, 6)
    dq_rad_s: np.ndarray
    tau_request_nm: np.ndarray  # (N, 6) the control law's output
    wrench_S: np.ndarray  # (N, 6) measured, sensor frame
    X: np.ndarray  # (N, 6) task pose (NaN where not recorded)
    X_c: np.ndarray
    X_d: np.ndarray
    F_d: np.ndarray
    internals: Mapping[str, np.ndarray]

    @property
    def n(self) -> int:
        return int(self.cycle.shape[0])


def _vec6(v: list[float]) -> list[float]:
    return (list(v) + [float("nan")] * 6)[:6]


def read_control_signals(rec: Recording) -> ControlSignals:
    """Joint state, wrench and task state of every recorded cycle, joined by cycle."""
    by_mono: dict[int, dict[str, object]] = {}
    tasks: list[tuple[int, int]] = []
    for m in rec.iter_messages([TOPIC_JOINT_STATE, TOPIC_WRENCH, TOPIC_TASK_STATE]):
        d = m.data
        slot = by_mono.setdefault(int(d["mono_ns"]), {})
        if m.topic == TOPIC_JOINT_STATE:
            slot["js"] = d
        elif m.topic == TOPIC_WRENCH:
            f, t = d["force"], d["torque"]
            slot["w"] = [f["x"], f["y"], f["z"], t["x"], t["y"], t["z"]]
        else:
            slot["ts"] = d
            tasks.append((int(d["cycle"]), int(d["mono_ns"])))
    if not by_mono:
        raise RecordingError(f"{rec.path}: no {TOPIC_JOINT_STATE} records: not a controller "
                             "recording (or it was cut before the first control cycle)")
    if tasks:
        order = sorted(tasks)
        keys = [mono for _c, mono in order if "js" in by_mono[mono]]
        cycles = [c for c, mono in order if "js" in by_mono[mono]]
    else:
        # Internals not recorded: joint states are written once per computed cycle, in
        # order; missed cycles (feedback_complete_ns null) have none.
        keys = sorted(k for k, v in by_mono.items() if "js" in v)
        stepped = [c.cycle for c in rec.controller_cycles() if c.feedback_complete_ns is not None]
        cycles = stepped if len(stepped) == len(keys) else list(range(len(keys)))
    nan6 = [float("nan")] * 6
    rows = [by_mono[k] for k in keys]

    def js(field: str) -> np.ndarray:
        return np.array([_vec6(r["js"][field]) for r in rows], dtype=np.float64)  # type: ignore[index]

    def ts(field: str) -> np.ndarray:
        return np.array([_vec6(r["ts"][field]) if "ts" in r else nan6 for r in rows],  # type: ignore[index]
                        dtype=np.float64)

    internals: dict[str, np.ndarray] = {}
    first_ts = next((r["ts"] for r in rows if "ts" in r), None)
    if isinstance(first_ts, dict):
        for name, v in first_ts.get("internals", {}).items():
            width = len(v)
            internals[name] = np.array(
                [(list(r["ts"]["internals"].get(name, [])) + [float("nan")] * width)[:width]  # type: ignore[index]
                 if "ts" in r else [float("nan")] * width for r in rows], dtype=np.float64)
    return ControlSignals(
        cycle=np.asarray(cycles, dtype=np.int64), q_rad=js("position"), dq_rad_s=js("velocity"),
        tau_request_nm=js("effort"),
        wrench_S=np.array([r.get("w", nan6) for r in rows], dtype=np.float64),
        X=ts("X"), X_c=ts("X_c"), X_d=ts("X_d"), F_d=ts("F_d"), internals=internals)


def trace_from_signals(sig: ControlSignals, sc: Scenario, sensors: SensorSuite) -> Trace:
    """A `hil.sim.closed_loop.Trace` of the controller's view of the run (see module docstring)."""
    if "F_e_W" not in sig.internals:
        raise RecordingError("the recording has no F_e_W controller internal (measured wrench in "
                             "world axes): record with internals on to get control metrics")
    period_s = sc.scenario.period_s
    t = sig.cycle * period_s
    env = sc.environment
    n = np.asarray(env.normal, dtype=np.float64)
    xe = np.array([env.surface(float(tk))[0] for tk in t])
    ke = np.array([env.stiffness(float(tk)) for tk in t])
    p = sig.X[:, :3]
    pen = env.material_side * (p @ n - xe)
    wire = np.array([sensors.encode_command(u) for u in sig.tau_request_nm], dtype=np.int64).reshape(-1, 6)
    tau_applied = sensors.decode_command(wire) if wire.size else np.zeros((0, 6))
    sat = np.array([sensors.torque.saturated(u) for u in sig.tau_request_nm], dtype=bool).reshape(-1, 6)
    diverged = None
    bad = ~np.all(np.isfinite(sig.q_rad), axis=1)
    if bad.any():
        diverged = float(t[int(np.argmax(bad))])
    return Trace(
        t_s=t, q_rad=sig.q_rad, dq_rad_s=sig.dq_rad_s, p_WE=p, wrench_W=sig.internals["F_e_W"][:, :6],
        wrench_S_meas=sig.wrench_S, penetration_m=pen, surface_pos_m=xe, stiffness_n_m=ke,
        tau_request_nm=sig.tau_request_nm, tau_applied_nm=tau_applied, tau_cmd_wire=wire,
        saturated=sat, compute_ns=np.zeros(sig.n, np.int64), internals=dict(sig.internals),
        period_s=period_s, diverged_at_s=diverged)


def measured_force_sigma_n(sc: Scenario) -> float:
    """The F/T sensor's force noise std as the scenario configures it, with its quantisation
    (resolution / sqrt(12)) added in quadrature; 0 for an ideal sensor."""
    ft = sc.sensors.ft
    if ft.ideal:
        return 0.0
    return float(np.hypot(ft.noise_force_n, (1.0 / ft.counts_per_n) / np.sqrt(12.0)))


def control_metrics(trace: Trace, sc: Scenario, controller: str, *, measured: bool = True) -> RunMetrics:
    """`hil.analysis.metrics.compute_metrics` with the scenario's events, F_d, normal and side.
    `measured`: the trace's force is the F/T sensor's (a controller recording): settling on
    the filtered force with a noise-aware band (hil.analysis.metrics)."""
    if trace.t_s.size < 2:
        raise RecordingError(f"only {trace.t_s.size} control cycle(s) recorded: too few for metrics")
    # A truncated run keeps the segments that started before it broke off.
    events = [e for e in sc.events_s() if e < float(trace.t_s[-1])]
    sigma = measured_force_sigma_n(sc) if measured else 0.0
    label = ("measured: F/T sensor force in world axes (F_e_W), tool point X (encoders)" if measured
             else "true: the plant's contact force and tool point (plant.mcap)")
    return compute_metrics(trace, scenario=sc.scenario.name, controller=controller, events_s=events,
                           desired_force_n=sc.task.desired_force_n, normal=sc.environment.normal,
                           side=sc.environment.material_side, force_noise_n=sigma,
                           force_signal=label)


def true_trace(trace: Trace, plant: Recording, sc: Scenario) -> tuple[Trace, str] | None:
    """`trace` (the controller's view) with the plant's true contact wrench and, if the plant
    recorded it (/plant/tf), its true tool point, row k = the plant's k-th enabled cycle
    (the state it fed back at controller cycle k), and the topics used. None if the plant
    file has no truth."""
    import dataclasses

    wrenches = [m.data for m in plant.iter_messages(["/plant/wrench_true"])]
    if len(wrenches) < trace.t_s.size:
        return None
    n = trace.t_s.size
    w = np.array([[d["force"]["x"], d["force"]["y"], d["force"]["z"], d["torque"]["x"],
                   d["torque"]["y"], d["torque"]["z"]] for d in wrenches[:n]], dtype=np.float64)
    p = trace.p_WE
    used = "contact force (/plant/wrench_true); tool point measured (no /plant/tf)"
    tf = [m.data["translation"] for m in plant.iter_messages(["/plant/tf"])]
    if len(tf) >= n:
        p = np.array([[v["x"], v["y"], v["z"]] for v in tf[:n]], dtype=np.float64)
        used = "contact force (/plant/wrench_true) and tool point (/plant/tf)"
    env = sc.environment
    pen = env.material_side * (p @ np.asarray(env.normal, dtype=np.float64) - trace.surface_pos_m)
    return dataclasses.replace(trace, wrench_W=w, p_WE=p, penetration_m=pen), used


def events_summary(rec: Recording) -> list[S.Event]:
    return list(rec.events())
