"""No torque from strangers: a third process on the run's Zenoh key is refused.

`hil run` over TCP loopback (the endpoint a stranger on the host can reach; the default
unix socket in a 0700 directory is closed to other users), and a stranger that connects,
finds the key and publishes CAN FD command frames at +1000 per-mille. The plant must apply
none of them (its recording holds every frame it received: none of the stranger's), record
a `stranger_frames` event, and the run must stop (not complete) with a clear message.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
import zenoh

from hil.fieldbus import pdo
from hil.recording.reader import open_recording
from hil.transport.zenoh_bus import ZenohBus
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint, zenoh_config

pytestmark = [pytest.mark.zenoh, pytest.mark.fmu]
ROOT = Path(__file__).resolve().parent.parent
MARK = bytes([0xE8, 0x03])  # +1000 per-mille, little-endian


def _stranger_frame() -> can.Message:
    # The FD packed command: a controlword + target torque per slot; every torque +1000.
    return pdo.encode_fd_command([(0x0F, 1000)] * 6)


def test_a_strangers_frames_are_refused_and_stop_the_run(tmp_path: Path) -> None:
    ep = tcp_endpoint(free_tcp_port())
    prefix = f"hil/can/stranger{time.monotonic_ns()}"
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "plane_4_1", "--out", str(out),
                             "--set", "scenario.duration_s=4", "--endpoint", ep, "--key-prefix", prefix,
                             "--cpus", "none"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sent = 0
    try:
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end:
            assert proc.poll() is None, proc.communicate()
            log = out / "controller.log"
            if log.is_file() and "progress " in log.read_text():
                break
            time.sleep(0.05)
        session = zenoh.open(zenoh_config(connect=[ep]))
        bus = ZenohBus(channel="can0", session=session, key_prefix=prefix, fd=True)
        try:
            time.sleep(0.3)  # the route to the plant
            for _ in range(20):
                if proc.poll() is not None:
                    break
                bus.send(_stranger_frame())
                sent += 1
                time.sleep(0.01)
        finally:
            bus.shutdown()
            session.close()
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert sent > 0
    assert proc.returncode != 0 and "completed" not in err, err
    prec = open_recording(out / "plant.mcap")
    applied = [f for f in prec.iter_frames(process="plant") if f.direction == "rx"
               and f.msg.arbitration_id == pdo.FD_COMMAND_ID and bytes(f.msg.data[2:4]) == MARK]
    assert applied == [], f"{len(applied)} stranger frames reached the drives"
    events = [e for e in prec.events() if e.kind == "stranger_frames"]
    assert events and "refused" in events[0].message, [e.kind for e in prec.events()]
    assert "second sender" in (out / "plant.log").read_text()
