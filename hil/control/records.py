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
from hil.recording.schemas import ControllerCycle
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
        self._task_flat = np.zeros(0)
        self._task_1d = False
        # The joint state (q, dq, commanded torque) and the wrench as packed float64 buffers
        # (`Recorder.vec_packed`): no JointState / Wrench objects and tuples per cycle.
        # Declared at the first cycle: a node built only for its set-up records no cycle.
        self._js_topic: int | None = None
        self._w_topic = 0
        self._js_buf = np.zeros(18)

    def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None:
        rec = self.rec
        meas = out.meas
        wall = time.time_ns()
        mono = time.monotonic_ns()
        rec.controller_cycle(cycle, wall_ns=wall)
        if self._js_topic is None:
            self._js_topic = rec.joint_state_topic("/controller/joint_state", JOINT_NAMES)
            self._w_topic = rec.wrench_topic("/controller/wrench_measured", "sensor")
        js = self._js_buf
        js[0:6] = meas.q_rad
        js[6:12] = meas.dq_rad_s
        js[12:18] = out.u_nm
        rec.vec_packed(self._js_topic, mono, wall, js)
        rec.vec_packed(self._w_topic, mono, wall, np.ascontiguousarray(meas.wrench_S, dtype=np.float64))
        if self.record_internals:
            ints = self.controller.internals()
            keys = tuple(ints)
            if keys != self._task_keys:
                self._task_keys = keys
                self._task_layout = tuple((key, int(np.size(v))) for key, v in ints.items())
                self._task_flat = np.zeros(sum(n for _, n in self._task_layout))
                self._task_1d = all(np.ndim(v) == 1 for v in ints.values())
            # One float64 buffer, copied into the recorder's ring; the writer process splits
            # it into the TaskState. 1-D entries (the laws' own) go in by one concatenate.
            flat = self._task_flat
            if self._task_1d:
                np.concatenate(tuple(ints.values()), out=flat)
            else:
                flat[:] = np.concatenate([np.ravel(v) for v in ints.values()])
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
