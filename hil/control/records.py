"""What the controller process keeps of each cycle: the MCAP record (`McapCycles`: cycle
timing, the measured joint state with the commanded torque, the measured wrench, the
control law's internals) and an in-memory wire log for in-process callers (`WireLog`).
Both are `hil.control.loop.CycleRecorder`s.
"""

from __future__ import annotations

import time

import numpy as np

from hil.control.step import StepOutput
from hil.recording.recorder import Recorder
from hil.recording.schemas import ControllerCycle, JointState, Wrench
from hil.sensors import DriveFeedback
from hil.types import ControllerLike

JOINT_NAMES = tuple(f"joint_{i + 1}" for i in range(6))


class McapCycles:
    """Each cycle into the controller's recording (topics /controller/*)."""

    def __init__(self, recorder: Recorder, controller: ControllerLike, *,
                 record_internals: bool = True) -> None:
        self.rec = recorder
        self.controller = controller
        self.record_internals = record_internals
        self._task_keys: tuple[str, ...] = ()
        self._task_layout: tuple[tuple[str, int], ...] = ()

    def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None:
        rec = self.rec
        meas, u = out.meas, out.u_nm
        wall = time.time_ns()
        mono = time.monotonic_ns()
        rec.controller_cycle(cycle, wall_ns=wall)
        rec.joint_state(JointState(mono, wall, JOINT_NAMES, tuple(meas.q_rad.tolist()),
                                   tuple(meas.dq_rad_s.tolist()), tuple(u.tolist())),
                        topic="/controller/joint_state")
        rec.wrench(Wrench(mono, wall, "sensor", tuple(meas.wrench_S.tolist())),
                   topic="/controller/wrench_measured")
        if self.record_internals:
            ints = self.controller.internals()
            keys = tuple(ints)
            if keys != self._task_keys:
                self._task_keys = keys
                self._task_layout = tuple((key, int(np.size(v))) for key, v in ints.items())
            # One float64 buffer, copied into the recorder's ring; the writer process splits
            # it into the TaskState.
            flat = np.concatenate([np.ravel(v) for v in ints.values()]).astype(np.float64, copy=False)
            rec.task_state_packed("/controller/task_state", mono, wall, k, self._task_layout, flat)

    def record_missed(self, k: int, cycle: ControllerCycle) -> None:
        """A missed cycle: its /controller/cycle record alone (feedback_complete_ns null);
        no joint state, wrench or internals (there was no step). The master's
        `missed_cycle` event names what was missing."""
        self.rec.controller_cycle(cycle, wall_ns=time.time_ns())


class WireLog:
    """Commands and positions on the wire per cycle, for in-process callers (tests). Off by
    default in the node: a long run would grow RSS by ~100 B a cycle (the recording already
    holds every frame)."""

    def __init__(self, n_cycles: int) -> None:
        self.cmd = np.zeros((n_cycles, 6), np.int64)
        self.q_counts = np.zeros((n_cycles, 6), np.int64)
        self.n = 0

    def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None:
        self.cmd[k] = out.cmd_wire
        self.q_counts[k] = fb.position_counts
        self.n = k + 1

    def record_missed(self, k: int, cycle: ControllerCycle) -> None:
        """The held command went out again; the positions are the last ones known."""
        if k > 0:
            self.cmd[k] = self.cmd[k - 1]
            self.q_counts[k] = self.q_counts[k - 1]
        self.n = k + 1
