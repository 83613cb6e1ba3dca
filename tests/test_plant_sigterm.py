"""The plant's SIGTERM (the supervisor's stop) says why it stopped and leaves a finished MCAP.

The handler used to raise `HilTimeoutError`, an OSError: raised inside a SocketCAN send, it
was caught by python-can's own OSError handling and came out as "Failed to transmit: None"
(seen in a VM run after the controller had given up). It raises `Terminated` now.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from can.interfaces.socketcan.socketcan import SocketcanBus

from hil.apps.plant import on_sigterm
from hil.errors import HilTimeoutError, Terminated
from hil.recording.reader import open_recording
from hil.transport.zenoh_bus import ZenohBus
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint


class _Socket:
    """Stands in for the CAN socket: the signal arrives while send() is in the kernel."""

    def __init__(self, raise_: object) -> None:
        self.raise_ = raise_

    def send(self, data: bytes) -> int:
        del data
        if callable(self.raise_):
            self.raise_(signal.SIGTERM, None)
        raise AssertionError("unreachable")


class _Bus:
    channel = "vcan0"

    def __init__(self, sock: _Socket) -> None:
        self.socket = sock


def _send_once(sock: _Socket) -> None:
    SocketcanBus._send_once(_Bus(sock), b"\x00" * 16)  # type: ignore[arg-type]


def test_sigterm_inside_a_socketcan_send_keeps_its_reason() -> None:
    previous = signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(Terminated, match="plant stopped by SIGTERM"):
            _send_once(_Socket(on_sigterm))
        # Later SIGTERMs are ignored so the clean-up (MCAP close) is not cut short.
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, previous)

    def old_handler(_sig: int, _frame: object) -> None:
        raise HilTimeoutError("plant stopped by SIGTERM (supervisor)")

    # What the old exception became: python-can wraps every OSError of the socket.
    with pytest.raises(can.CanOperationError, match="Failed to transmit: None"):
        _send_once(_Socket(old_handler))


@pytest.mark.fmu
def test_sigterm_of_a_waiting_plant_exits_1_with_the_reason_and_a_finished_mcap(
        tmp_path: Path, arm_fmu_path: Path) -> None:
    del arm_fmu_path  # built by the fixture
    endpoint = tcp_endpoint(free_tcp_port())
    prefix = f"hil/can/sigterm{time.monotonic_ns()}"
    mcap = tmp_path / "plant.mcap"
    plant = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "plant", "plane_4_1", "--transport", "zenoh",
         "--endpoint", endpoint, "--key-prefix", prefix, "--idle-timeout", "120",
         "--record", str(mcap)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        # The drives' boot-up frames prove the plant is in its loop, handler installed.
        with ZenohBus("can0", connect=endpoint, key_prefix=prefix, fd=True) as bus:
            seen: set[int] = set()
            deadline = time.monotonic() + 120
            while len(seen) < 6 and time.monotonic() < deadline and plant.poll() is None:
                msg = bus.recv(0.5)
                if msg is not None and 0x701 <= msg.arbitration_id <= 0x706:
                    seen.add(msg.arbitration_id)
            assert len(seen) == 6, f"no boot-up from the plant (saw {sorted(seen)})"
        plant.send_signal(signal.SIGTERM)
        out, _ = plant.communicate(timeout=60)
    finally:
        if plant.poll() is None:
            plant.kill()
            plant.wait()
    text = out.decode(errors="replace")
    assert plant.returncode == 1, text
    assert "hil plant: error: plant stopped by SIGTERM (supervisor)" in text
    assert "Failed to transmit" not in text
    rec = open_recording(mcap, strict=True)
    assert rec.finished
    errors = [e for e in rec.events() if e.kind == "plant_error"]
    assert [e.message for e in errors] == ["plant stopped by SIGTERM (supervisor)"]


def test_sigterm_while_the_drive_serves_an_sdo_request_is_not_swallowed() -> None:
    """canopen's SDO server catches any Exception of a request and only logs it: the stop
    must pass through it (Terminated is a BaseException)."""
    from hil.fieldbus import pdo
    from hil.fieldbus.drive import DriveConfig, EmulatedDrive

    drive = EmulatedDrive(DriveConfig(node_id=1))
    drive.start()
    previous = signal.getsignal(signal.SIGTERM)
    # An SDO upload of 0x6041 (statusword) runs the drive's read callback: the signal lands there.
    drive._node._read_callbacks.insert(0, lambda **kw: on_sigterm(signal.SIGTERM, None))
    try:
        with pytest.raises(Terminated):
            drive.on_frame(can.Message(arbitration_id=pdo.SDO_RX_BASE + 1, is_extended_id=False,
                                       data=bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0])))
    finally:
        signal.signal(signal.SIGTERM, previous)
