"""The controller node: the CANopen master (`hil.control.canopen_hw.CanopenMaster`), the
control step (`hil.control.step.ControlStep`, with the scenario's safety limits) and the
MCAP record, run by the one control loop (`hil.control.loop.ControlLoop`) in lock-step
or real time.

The law it runs is injected (anything with `update(Measurement) -> tau_nm` and
`internals()`), so this module never imports `controller/`. Lock-step sends u_k as soon
as it is computed and records the cycle while the plant steps, then waits for the
feedback (up to the feedback timeout): a run is deterministic and as fast as the machine
allows. Real time sends u_k on the next period's tick with the SYNC, paced on absolute
deadlines: a cycle whose feedback is still incomplete at the next deadline is missed (no
step, the command held, SYNC goes on every period), and the arm is stopped after the
watchdog's number of consecutive missed cycles. Any error ends in a
safe stop: quick stop controlword and zero torque to every drive, then the error is raised.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from hil.control.canopen_hw import MASTER_NODE_ID, CanopenMaster
from hil.control.gc_pause import GcPause
from hil.control.loop import ControlLoop, CycleRecorder, LockStep, Mode, Pacing, RealTime
from hil.control.pacing import RtConfig
from hil.control.records import JOINT_NAMES, McapCycles, WireLog
from hil.control.safety import SafetyLimits
from hil.control.step import ControlStep
from hil.fieldbus.layout import Layout
from hil.fieldbus.master import DriveInfo
from hil.fieldbus.profile import EDS_PATH
from hil.options import RunOptions
from hil.recording.recorder import Recorder
from hil.scenario import Scenario
from hil.sensors import SensorSuite
from hil.transport.busset import BusSet
from hil.types import ControllerLike

__all__ = ["JOINT_NAMES", "MASTER_NODE_ID", "ControlResult", "ControllerNode", "Mode", "SafetyLimits",
           "result_summary"]


@dataclass(frozen=True)
class ControlResult:
    cycles: int  # control cycles computed
    period_s: float
    mode: Mode
    wall_s: float  # wall time of the control cycles
    overruns: int = 0  # real-time mode: cycles whose work ended after the next deadline
    missing_feedback_cycles: int = 0  # cycles whose feedback came after its due time (used, late)
    jitter_p99_us: float | None = None
    missed_cycles: int = 0  # real time: cycles whose feedback was incomplete at the next deadline
    tau_cmd_wire: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.int64))
    q_counts: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.int64))

    @property
    def speed_x_real_time(self) -> float:
        """Simulated seconds per wall-clock second."""
        return 0.0 if self.wall_s <= 0 else self.cycles * self.period_s / self.wall_s


# The HIL's in-process callers (tests, `hil run --transport virtual`) run without the
# master's heartbeat unless they ask for it; the CLI's defaults are RunOptions'.
IN_PROCESS_OPTIONS = RunOptions(heartbeat_ms=0, consumer_heartbeat_ms=0)


class ControllerNode:
    """The controller process's node: `run(n)` boots, configures and enables the drives,
    runs `n` control cycles and ends torque-off (finish or safe stop)."""

    def __init__(self, scenario: Scenario, layout: Layout, buses: BusSet,
                 controller: ControllerLike, sensors: SensorSuite, *,
                 options: RunOptions = IN_PROCESS_OPTIONS, recorder: Recorder | None = None,
                 rt: RtConfig | None = None, safety: SafetyLimits | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 record_internals: bool = True, keep_wire_log: bool = False) -> None:
        self.scenario = scenario
        self.options = options
        self.recorder = recorder
        self.period_s = scenario.scenario.period_s
        self.period_ns = round(self.period_s * 1e9)
        wd = scenario.safety.watchdog_cycles if options.watchdog_cycles is None else options.watchdog_cycles
        # Without limits from the caller only the watchdog is armed (in-process tests).
        self.safety = safety or SafetyLimits(watchdog_cycles=wd)
        watchdog = self.safety.watchdog_cycles
        realtime = options.mode == "realtime"
        self.hw = CanopenMaster(
            layout, buses, sensors, recorder=recorder, feedback_timeout_s=options.feedback_timeout_s,
            boot_timeout_s=options.boot_timeout_s, sdo_timeout_s=options.sdo_timeout_s,
            heartbeat_ms=options.heartbeat_ms,
            consumer_heartbeat_ms=options.consumer_heartbeat_ms if options.heartbeat_ms > 0 else 0,
            eds_path=EDS_PATH,
            # Real time: a silent peer's reply is waited for up to the watchdog (the read's own
            # deadline is one period; the watchdog counts from the cycle's tick).
            silent_wait_ns=(watchdog - 1) * self.period_ns if realtime else 0,
            silent_text=f"{watchdog} cycles (watchdog)", silent_grace_ns=self.period_ns)
        self.step = ControlStep(controller, sensors, self.period_ns,
                                velocity_from_position=self.hw.velocity_from_position,
                                safety=self.safety)
        # The loop runs at the scenario's period whatever period a given RtConfig states.
        rt = RtConfig(period_ns=self.period_ns) if rt is None else replace(rt, period_ns=self.period_ns)
        pacing: Pacing = (RealTime(rt, self.safety.watchdog_cycles) if options.mode == "realtime"
                          else LockStep(self.period_ns, options.feedback_timeout_s))
        self.recorders: list[CycleRecorder] = []
        if recorder is not None:
            self.recorders.append(McapCycles(recorder, controller, record_internals=record_internals))
        self.keep_wire_log = keep_wire_log
        # The cyclic GC is paused over the control loop (hil.control.gc_pause.GcPause): its
        # passes were 0.1-35 ms stalls inside cycles. Reference counting still frees the loop's objects.
        self.gc = GcPause(enabled=options.gc == "pause")
        self.loop = ControlLoop(self.hw, self.step, pacing, recorders=self.recorders, gc=self.gc,
                                progress=progress)

    @property
    def mode(self) -> Mode:
        return self.loop.pacing.mode

    @property
    def anomalies(self) -> dict[str, int]:
        return self.hw.anomalies

    @property
    def drive_infos(self) -> Mapping[int, DriveInfo]:
        return self.hw.drive_infos

    def configure(self) -> None:
        """The SDO set-up alone (tests of the scaling checks)."""
        self.hw.configure()

    def partial_summary(self) -> Mapping[str, object]:
        """What a run that ended early had done (for the summary of a safe stop)."""
        return self.loop.partial_summary()

    def run(self, n_cycles: int) -> ControlResult:
        log_ = WireLog(n_cycles) if self.keep_wire_log else None
        self.loop.recorders = tuple(self.recorders) + ((log_,) if log_ is not None else ())
        r = self.loop.run(n_cycles)
        n = log_.n if log_ is not None else 0
        return ControlResult(
            cycles=r.cycles, period_s=self.period_s, mode=r.mode, wall_s=r.wall_s,
            overruns=r.overruns, missing_feedback_cycles=r.late_cycles,
            jitter_p99_us=r.jitter_p99_us, missed_cycles=r.missed_cycles,
            tau_cmd_wire=log_.cmd[:n] if log_ is not None else np.zeros((0, 6), np.int64),
            q_counts=log_.q_counts[:n] if log_ is not None else np.zeros((0, 6), np.int64))


def result_summary(r: ControlResult) -> Mapping[str, object]:
    return {"cycles": r.cycles, "mode": r.mode, "wall_s": round(r.wall_s, 3),
            "speed_x_real_time": round(r.speed_x_real_time, 3),
            "overruns": r.overruns, "missing_feedback_cycles": r.missing_feedback_cycles,
            "missed_cycles": r.missed_cycles, "jitter_p99_us": r.jitter_p99_us}
