"""What the control loop drives: the `Hardware` protocol, in the shape of ros2_control's
hardware interface.

    start() -> feedback of cycle 0     bring the hardware up (boot, configure, enable)
    read(deadline_ns) -> feedback      this cycle's feedback, or None when it is not
                        or None        complete by `deadline_ns` (monotonic)
    write(command)                     the cycle's command, per-mille on the wire (6,)
    stop(reason)                       None: the run ended, torque off; else a safe stop
    missing() -> str                   what an incomplete feedback lacks (for the message)

Three implementations: the CANopen master over a bus set (`hil.control.canopen_hw`), the
in-process FMU plant (`hil.sim.plant_hw`) and a recording (`hil.analysis.replay`). The
loop (`hil.control.loop.ControlLoop`) and the control step do not know which one runs.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from hil.sensors import DriveFeedback


class Hardware(Protocol):
    def start(self) -> DriveFeedback: ...

    def read(self, deadline_ns: int) -> DriveFeedback | None: ...

    def write(self, command_wire: np.ndarray) -> None: ...

    def stop(self, reason: str | None) -> None: ...

    def missing(self) -> str: ...
