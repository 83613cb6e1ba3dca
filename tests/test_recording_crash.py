"""Crash safety: SIGKILL a recording process mid-run; every record up to the last complete
chunk is recovered, in order, with no gaps, and `recover` makes a finished file of it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hil.errors import TruncatedRecordingError
from hil.recording import open_recording, recover

CHILD = textwrap.dedent("""
    import sys, time, can
    from hil.recording import Recorder
    rec = Recorder(sys.argv[1], chunk_size=8192, flush_interval_ms=50, queue_max=1_000_000,
                   metadata={"scenario": {"name": "crash-test"}})
    ch = rec.frame_channel("can0", "tx", "controller")
    msg = can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(range(4)))
    seq = 0
    for burst in range(3):                      # known-durable phase
        for _ in range(2000):
            rec.frame(ch, msg, seq, 1_700_000_000_000_000_000 + seq)
            seq += 1
        while rec.durable < seq:                # drained and a chunk finished after it
            time.sleep(0.005)
        print("durable", seq, flush=True)
    print("running", flush=True)
    while True:                                 # killed somewhere in here
        for _ in range(20):
            rec.frame(ch, msg, seq, 1_700_000_000_000_000_000 + seq)
            seq += 1
        time.sleep(0.001)
""")


def test_sigkill_mid_recording_loses_at_most_the_last_chunk(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            text=True, env=env)
    durable = 0
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("durable"):
                durable = int(line.split()[1])
            if line.startswith("running"):
                break
        assert durable == 6000, "child did not reach the running phase"
        time.sleep(0.35)  # let it write several more chunks, then kill mid-run
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL

    # The standard indexed reader cannot use the file: no footer, no summary.
    with pytest.raises(TruncatedRecordingError, match="byte"):
        open_recording(path, strict=True)
    rec = open_recording(path)
    assert not rec.finished
    seqs = [f.mono_ns for f in rec.iter_frames()]
    # Everything known durable before the kill is there, in order, nothing missing between.
    assert len(seqs) >= durable
    assert seqs == list(range(len(seqs)))
    assert rec.metadata["scenario"] == {"name": "crash-test"}
    # And the last ~0.35 s of writing made it too, apart from the unfinished chunk.
    assert len(seqs) > durable

    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n_frames = summary.statistics.channel_message_counts[
            next(c.id for c in summary.channels.values() if c.topic == "/can/can0/tx/controller")]
        assert n_frames == len(seqs)
        assert {m.name for m in reader.iter_metadata()} >= {"scenario", "recovered"}
