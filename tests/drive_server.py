"""Test helper: emulated drives served on a python-can virtual bus from a thread.

The plant side of the master tests without the FMU: frames go to the drives, each SYNC
latches and samples them with made-up joint states (position 1000 * node id + SYNC count).
Shared by `test_canopen_master` and `test_drive_scaling`; not a test module itself.
"""

from __future__ import annotations

import threading
import time

import can

from hil.fieldbus.drive import DriveHost, EmulatedDrive, JointSample


class DriveServer:
    """The plant side in a thread: frames to the drives, SYNC -> latch + sample."""

    def __init__(self, channel: str, drives: list[EmulatedDrive]) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.host = DriveHost(drives)
        self.applied: dict[int, int] = {}
        self.syncs = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        for m in self.host.start():
            self.bus.send(m)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for m in self.host.tick(time.monotonic_ns()):
                self.bus.send(m)
            msg = self.bus.recv(0.005)
            if msg is None:
                continue
            for m in self.host.on_frame(msg):
                self.bus.send(m)
            if self.host.is_sync(msg):
                self.syncs += 1
                for d in self.host.drives:
                    self.applied[d.node_id] = d.latch()
                    sample = JointSample(
                        position_counts=1000 * d.node_id + self.syncs,
                        velocity_counts_s=-7 * d.node_id,
                    )
                    for m in d.sample(sample):
                        self.bus.send(m)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()
