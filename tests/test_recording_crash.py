"""Crash safety: SIGKILL a recording process mid-run (shipped settings: 64 KiB / 250 ms chunks,
20 ms ship interval); every record is recovered, in order, with no gaps, up to at most the
ship interval before the kill (docs/recording.md), and `recover` makes a finished file of it."""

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
    # The shipped settings: 64 KiB chunks, 250 ms flush interval, 20 ms ship interval.
    rec = Recorder(sys.argv[1], metadata={"scenario": {"name": "crash-test"}})
    print("writer", rec._proc.pid, flush=True)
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
    print("running", seq, flush=True)
    while True:                                 # killed somewhere in here
        # 5 frames a millisecond, each stamped with the monotonic time it was recorded: a
        # 64 KiB chunk takes longer than the 250 ms flush interval to fill, so losing the
        # unfinished chunk would lose up to 250 ms; the ship interval bounds it at 20 ms.
        for _ in range(5):
            rec.frame(ch, msg, time.monotonic_ns(), 1_700_000_000_000_000_000 + seq)
            seq += 1
        time.sleep(0.001)
""")

SHIP_INTERVAL_MS = 20  # RecorderConfig.ship_interval_ms, docs/recording.md
# How late the ship timer may run on a loaded machine (a thread woken by a timer under
# load 10+ on 2 cores): the bound stays far below the 250 ms an unfinished chunk could hold.
SHIP_LATENESS_MS = 80


def _wait_gone(pid: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.01)
    return False


def test_shipped_settings_are_the_documented_ones() -> None:
    from hil.recording.recorder import RecorderConfig

    cfg = RecorderConfig()
    assert (cfg.chunk_size, cfg.flush_interval_ms, cfg.ship_interval_ms) == (64 * 1024, 250, SHIP_INTERVAL_MS)


def test_sigkill_mid_recording_loses_at_most_the_unshipped_records(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            text=True, env=env)
    durable = writer_pid = running_from = 0
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("writer"):
                writer_pid = int(line.split()[1])
            if line.startswith("durable"):
                durable = int(line.split()[1])
            if line.startswith("running"):
                running_from = int(line.split()[1])
                break
        assert durable == 6000 == running_from, "child did not reach the running phase"
        time.sleep(0.6)  # longer than the flush interval: several chunks, then kill mid-run
        t_kill_ns = time.monotonic_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    # The writer process outlives its parent: it sees the end of its input and ends the chunk.
    assert writer_pid and _wait_gone(writer_pid, 20.0), "the writer did not finish"

    # The standard indexed reader cannot use the file: no footer, no summary.
    with pytest.raises(TruncatedRecordingError, match="byte"):
        open_recording(path, strict=True)
    rec = open_recording(path)
    assert not rec.finished
    frames = list(rec.iter_frames())
    seqs = [f.wall_ns - 1_700_000_000_000_000_000 for f in frames]
    # Everything known durable before the kill is there, in order, nothing missing between.
    assert seqs == list(range(len(seqs)))
    assert len(seqs) > durable
    assert rec.metadata["scenario"] == {"name": "crash-test"}
    # The loss is bounded by the ship interval, not by the unfinished chunk: the last record
    # kept was recorded at most 20 ms (+ the timer's lateness) before the kill.
    last_ns = frames[-1].mono_ns
    assert last_ns < t_kill_ns
    lost_ms = (t_kill_ns - last_ns) / 1e6
    assert lost_ms <= SHIP_INTERVAL_MS + SHIP_LATENESS_MS, f"lost the last {lost_ms:.1f} ms of records"
    # ...and records of the running phase made it to disk (how many depends on the machine).
    assert len(seqs) > running_from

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
