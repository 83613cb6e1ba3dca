"""Wire log of a recording that holds frames but no complete control cycle.

A run stopped during set-up (a bus-off before the first SYNC, say) leaves heartbeats and
SDO traffic but no cycle; the wire log must read it as zero cycles, not fail: the reliability
harness and `hil report` read such recordings.
"""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest

from hil.analysis.wirelog import control_view, wire_cycles
from hil.errors import RecordingError
from hil.fieldbus.layout import load_layout
from hil.recording import Recorder
from hil.recording.reader import open_recording


def test_a_recording_without_sync_has_zero_cycles(tmp_path: Path) -> None:
    path = tmp_path / "setup_only.mcap"
    layout = load_layout("classical_3bus")
    with Recorder(path) as rec:
        for bus in ("can0", "can1", "can2"):
            ch = rec.frame_channel(bus, "rx", "controller")
            heartbeat = can.Message(arbitration_id=0x701, data=b"\x7f", is_extended_id=False)
            rec.frame(ch, heartbeat, time.monotonic_ns(), time.time_ns())
    wc = wire_cycles(open_recording(path), layout, "controller")
    assert wc.n_groups == 0 and wc.position_counts.shape == (0, 6)
    # No cycle to align: the control view says so (an error naming why), never a reshape error.
    with pytest.raises(RecordingError, match="OPERATION ENABLED"):
        control_view(wc)
