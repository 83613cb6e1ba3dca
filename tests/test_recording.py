"""Recorder + reader: schemas validate, standard readers open the file, truncation and
corruption are reported at the right byte offset, overflow is counted and recorded."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import can
import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from recording_samples import T0_WALL, damage_a_chunk, sample_frames

from hil.errors import ConfigError, TruncatedRecordingError
from hil.recording import (
    ControllerCycle,
    JointState,
    PlantCycle,
    Recorder,
    TaskState,
    Wrench,
    collect_provenance,
    open_recording,
    recover,
)
from hil.recording import schemas as S


def write_full(path: Path) -> list[can.Message]:
    frames = sample_frames()
    with Recorder(path, metadata={"scenario": {"name": "4.1"}, **collect_provenance()},
                  attachments=[("arm.dbc", "text/x-dbc", b"VERSION \"1\"\n")]) as rec:
        rx = rec.frame_channel("can0", "rx", "controller")
        tx = rec.frame_channel("can1", "tx", "controller")
        for i, m in enumerate(frames):
            rec.frame(rx if i % 2 == 0 else tx, m, 1000 + i, T0_WALL + i * 1000,
                      hw_ns=T0_WALL + i * 1000 - 5 if i == 1 else None)
        rec.controller_cycle(ControllerCycle(7, 100, 110, 40, 150, False, 0, 1, 2), wall_ns=T0_WALL)
        rec.plant_cycle(PlantCycle(7, 105, 9000), wall_ns=T0_WALL)
        rec.joint_state(JointState(1, T0_WALL, ("j1", "j2"), (0.1, 0.2), (0.0, -1.5), (3.0, 4.0)))
        rec.wrench(Wrench(1, T0_WALL, "sensor", (1.0, 2.0, -3.5, 0.1, 0.2, 0.3)))
        rec.task_state(TaskState(1, T0_WALL, 7, (0.0,) * 6, (0.1,) * 6, (0.2,) * 6, (0.0, 0.0, 10.0, 0, 0, 0),
                                 {"tde": (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)}))
        rec.event("safe_stop", "watchdog", level="error", process="controller")
    return frames


def frame_equal(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id
            and a.is_remote_frame == b.is_remote_frame and a.is_error_frame == b.is_error_frame
            and a.is_fd == b.is_fd and a.bitrate_switch == b.bitrate_switch
            and a.error_state_indicator == b.error_state_indicator and a.dlc == b.dlc
            and bytes(a.data) == bytes(b.data))


def test_every_record_validates_against_its_schema_and_mcap_reader_opens_it(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_full(path)
    n = 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            n += 1
        # 7 frames + ctrl + plant + joints (+ their foxglove.JointStates copy) + wrench + task
        # + event + foxglove log + final stats
        assert n == 16 == summary.statistics.message_count
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        assert md["scenario"] == {"name": "4.1"} and "revision" in md["git"]
        assert md["versions"]["mcap"]
        att = list(reader.iter_attachments())
        assert [(a.name, a.data) for a in att] == [("arm.dbc", b"VERSION \"1\"\n")]
    # The schemas themselves are valid JSON Schema.
    for sch in S.SCHEMAS.values():
        jsonschema.Draft202012Validator.check_schema(sch)


def test_typed_iteration_gives_back_what_was_recorded(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    frames = write_full(path)
    rec = open_recording(path, strict=True)
    assert rec.report.complete and rec.report.messages_recovered == 16
    got = list(rec.iter_frames())
    assert len(got) == len(frames)
    for i, (fr, m) in enumerate(zip(got, frames, strict=True)):
        assert frame_equal(fr.msg, m)
        assert fr.mono_ns == 1000 + i and fr.wall_ns == T0_WALL + i * 1000 == fr.log_time_ns
        assert fr.bus == ("can0" if i % 2 == 0 else "can1") and fr.msg.channel == fr.bus
        assert fr.direction == ("rx" if i % 2 == 0 else "tx") and fr.msg.is_rx == (i % 2 == 0)
        assert fr.hw_ns == (T0_WALL + 995 if i == 1 else None)
    assert [f.msg.arbitration_id for f in rec.iter_frames(bus="can1", direction="tx")] == [0x181, 0x601, 0x333]
    assert list(rec.controller_cycles()) == [ControllerCycle(7, 100, 110, 40, 150, False, 0, 1, 2)]
    assert list(rec.plant_cycles()) == [PlantCycle(7, 105, 9000)]
    (js,) = rec.iter_records(S.JOINT_STATE)
    assert js == JointState(1, T0_WALL, ("j1", "j2"), (0.1, 0.2), (0.0, -1.5), (3.0, 4.0))
    (w,) = rec.iter_records(S.WRENCH)
    assert w.wrench == (1.0, 2.0, -3.5, 0.1, 0.2, 0.3)
    (ts,) = rec.iter_records(S.TASK_STATE)
    assert ts.internals == {"tde": (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)} and ts.F_d[2] == 10.0
    (ev,) = rec.events()
    assert (ev.kind, ev.level, ev.message) == ("safe_stop", "error", "watchdog")
    st = rec.recorder_stats()[-1]
    assert (st.enqueued, st.written, st.dropped) == (13, 13, 0)  # 7 frames + 6 records; the event also goes to /log
    assert set(rec.topics()) >= {"/can/can0/rx/controller", "/can/can1/tx/controller", "/log"}


def test_packed_task_state_reads_back_as_the_task_state(tmp_path: Path) -> None:
    """The controller ships its internals as one float64 buffer; the file holds the same
    TaskState as the tuple form, and a layout that disagrees with the buffer is an error."""
    import numpy as np

    from hil.recording.writer_process import unpack_task_state

    vecs = {"X": np.arange(6.0), "e": np.array([1.5, -2.0, 3.25]), "F_d": np.full(6, 10.0),
            "Mbar": np.eye(2), "X_c": np.zeros(6), "X_d": -np.ones(6)}
    layout = tuple((k, v.size) for k, v in vecs.items())
    buf = np.concatenate([v.ravel() for v in vecs.values()]).tobytes()
    path = tmp_path / "packed.mcap"
    with Recorder(path) as rec:
        assert rec.task_state_packed("/controller/task_state", 5, T0_WALL, 42, layout, buf)
    (ts,) = open_recording(path).iter_records(S.TASK_STATE)
    assert (ts.mono_ns, ts.wall_ns, ts.cycle) == (5, T0_WALL, 42)
    assert tuple(vecs["X"]) == ts.X and ts.F_d == (10.0,) * 6 and ts.X_d == (-1.0,) * 6
    assert ts.internals == {"e": (1.5, -2.0, 3.25), "Mbar": (1.0, 0.0, 0.0, 1.0)}
    with pytest.raises(ValueError, match="cycle 42: layout wants 32 values, buffer holds 31"):
        unpack_task_state(5, T0_WALL, 42, (*layout, ("extra", 1)), buf)


def test_encode_frame_matches_json_dumps() -> None:
    m = sample_frames()[4]
    fast = S.encode_frame(S.frame_prefix("b", "rx", "p"), m.arbitration_id, m.is_extended_id, m.is_fd,
                          m.bitrate_switch, m.error_state_indicator, m.is_error_frame,
                          m.is_remote_frame, m.dlc, m.data, 5, 6, 7)
    assert json.loads(fast) == {"bus": "b", "direction": "rx", "process": "p", "can_id": 0x222,
                                "is_extended": False, "is_fd": True, "brs": True, "esi": True,
                                "is_error": False, "is_remote": False, "dlc": 64,
                                "data": list(range(64)), "mono_ns": 5, "wall_ns": 6, "hw_ns": 7}


def test_queue_overflow_is_counted_and_recorded(tmp_path: Path) -> None:
    path = tmp_path / "ovf.mcap"
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01")
    rec = Recorder(path, queue_max=10)
    ch = rec.frame_channel("can0", "rx", "controller")
    # The writer process is stopped while 5000 records go in: at most queue_max are in
    # flight, so most must be refused (whatever the machine's speed).
    os.kill(rec._proc.pid, signal.SIGSTOP)
    try:
        accepted = sum(rec.frame(ch, msg, i, T0_WALL + i) for i in range(5000))
    finally:
        os.kill(rec._proc.pid, signal.SIGCONT)
    rec.close()
    assert accepted <= 10 + 1
    assert rec.dropped == 5000 - accepted > 0
    r = open_recording(path, strict=True)
    assert len(list(r.iter_frames())) == accepted
    ovf = [e for e in r.events() if e.kind == "queue_overflow"]
    assert sum(e.count for e in ovf) == rec.dropped
    assert r.recorder_stats()[-1].dropped == rec.dropped


def test_queue_high_water_is_the_real_backlog(tmp_path: Path) -> None:
    """The recorded in-flight high-water mark is the largest backlog, not what was enqueued
    in all (it used to track the total)."""
    path = tmp_path / "hw.mcap"
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(8))
    with Recorder(path, ship_interval_ms=5) as rec:
        ch = rec.frame_channel("can0", "rx", "controller")
        rec.frame(ch, msg, 0, T0_WALL)
        deadline = time.monotonic() + 30
        while rec.written < 1 and time.monotonic() < deadline:  # the writer process is up
            time.sleep(0.01)
        # Two bursts of 1000 with the writer drained in between: the backlog never
        # exceeds one burst (+ the first record), though 2001 were enqueued in all.
        for burst in range(2):
            for j in range(1000):
                i = 1 + 1000 * burst + j
                rec.frame(ch, msg, i, T0_WALL + i)
            while rec.written < 1 + 1000 * (burst + 1) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert rec.written == 1 + 1000 * (burst + 1)
    stats = open_recording(path, strict=True).recorder_stats()
    assert stats[-1].enqueued == 2001 and stats[-1].written == 2001
    assert 1 <= stats[-1].queue_high_water <= 1001


def test_ring_wraps_many_times_and_every_record_comes_back_exact(tmp_path: Path) -> None:
    """A 64 KiB ring shipped every 2 ms wraps dozens of times; frames of every length, remote
    frames, hw times, cycles, joint states and packed task states interleave and read back
    exactly and in order."""
    path = tmp_path / "ring.mcap"
    layout = (("X", 6), ("X_c", 6), ("X_d", 6), ("F_d", 6), ("s", 3))
    n = 3000
    with Recorder(path, ring_bytes=65536, ship_interval_ms=2, hot_ship_records=100_000) as rec:
        ch = rec.frame_channel("can0", "tx", "controller")
        for k in range(n):
            dlc = [0, 1, 8, 12, 64][k % 5]
            fd = dlc > 8
            msg = can.Message(arbitration_id=0x100 + k % 0x600, is_extended_id=False, is_fd=fd,
                              data=bytes((k + i) & 0xFF for i in range(dlc)),
                              is_remote_frame=(k % 7 == 0 and not fd), dlc=dlc)
            assert rec.frame(ch, msg, k, T0_WALL + k, hw_ns=None if k % 2 else 10 * k)
            if k % 10 == 0:
                assert rec.controller_cycle(S.ControllerCycle(k, k, k + 1, 5, None if k % 20 else k + 9,
                                                              k % 3 == 0, k // 3, 0, 1), wall_ns=T0_WALL + k)
                assert rec.joint_state(S.JointState(k, T0_WALL + k, tuple("abcdef"),
                                                    tuple(float(k + i) for i in range(6)),
                                                    tuple(-0.5 * i for i in range(6)),
                                                    tuple(1e-300 * i for i in range(6))), topic="/j")
                buf = np.arange(27, dtype=np.float64) + k / 3
                assert rec.task_state_packed("/t", k, T0_WALL + k, k, layout, buf)
            if k % 50 == 0:
                time.sleep(0.003)  # let the timer ship: the ring's write position wraps
    r = open_recording(path, strict=True)
    frames = list(r.iter_frames())
    assert len(frames) == n and rec.dropped == 0
    for k, f in enumerate(frames):
        dlc = [0, 1, 8, 12, 64][k % 5]
        assert f.mono_ns == k and f.wall_ns == T0_WALL + k
        assert f.hw_ns == (None if k % 2 else 10 * k)
        assert f.msg.arbitration_id == 0x100 + k % 0x600 and f.msg.dlc == dlc
        if not f.msg.is_remote_frame:
            assert bytes(f.msg.data) == bytes((k + i) & 0xFF for i in range(dlc))
    cycles = list(r.controller_cycles())
    assert [c.cycle for c in cycles] == list(range(0, n, 10))
    assert cycles[0].feedback_complete_ns == 9 and cycles[2].feedback_complete_ns == 29
    assert cycles[1].feedback_complete_ns is None
    assert cycles[3].overrun and not cycles[1].overrun and cycles[3].overrun_count == 10
    joints = list(r.iter_records(S.JOINT_STATE))
    assert joints[-1].position == tuple(float(n - 10 + i) for i in range(6))
    assert joints[-1].effort[5] == 5e-300
    tasks = list(r.iter_records(S.TASK_STATE))
    assert len(tasks) == n // 10
    assert tasks[-1].X_c == tuple(float(v) for v in np.arange(6, 12) + (n - 10) / 3)
    assert tasks[-1].internals == {"s": tuple(float(v) for v in np.arange(24, 27) + (n - 10) / 3)}


def test_full_ring_drops_and_counts_and_keeps_what_it_took(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, is_fd=True, data=bytes(64))
    with Recorder(path, ring_bytes=65536, ship_interval_ms=1000, hot_ship_records=100_000) as rec:
        ch = rec.frame_channel("can0", "rx", "plant")
        accepted = sum(rec.frame(ch, msg, i, T0_WALL + i) for i in range(2000))  # ~210 KB
    assert 0 < accepted < 2000 and rec.dropped == 2000 - accepted
    r = open_recording(path, strict=True)
    assert [f.mono_ns for f in r.iter_frames()] == list(range(accepted))
    assert r.recorder_stats()[-1].dropped == rec.dropped


def test_bad_options_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="chunk_size"):
        Recorder(tmp_path / "x.mcap", chunk_size=10)
    with Recorder(tmp_path / "y.mcap") as rec, pytest.raises(ConfigError, match="direction"):
        rec.frame_channel("can0", "up", "p")


def _many(path: Path, n: int, chunk_size: int = 4096) -> None:
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(8))
    with Recorder(path, chunk_size=chunk_size, queue_max=n + 10) as rec:
        ch = rec.frame_channel("can0", "rx", "controller")
        for i in range(n):
            rec.frame(ch, msg, i, T0_WALL + i)


def test_truncated_file_names_the_offset_and_keeps_the_readable_part(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _many(full, 3000)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(TruncatedRecordingError, match=r"byte \d+") as ei:
        open_recording(cut, strict=True)
    offset = ei.value.readable_until  # type: ignore[attr-defined]
    assert 0 < offset <= len(data) // 2
    rec = open_recording(cut)
    assert not rec.finished and rec.report.readable_until == offset
    frames = list(rec.iter_frames())
    # Every frame of every complete chunk, in order, nothing invented.
    assert 0 < len(frames) == rec.report.messages_recovered < 3000
    assert [f.mono_ns for f in frames] == list(range(len(frames)))
    # The cut lies inside the first record the scanner could not read.
    assert "past the end of the file" in rec.report.damage[0].reason
    fixed = tmp_path / "fixed.mcap"
    recover(cut, fixed)
    again = open_recording(fixed, strict=True)
    assert again.finished and [f.mono_ns for f in again.iter_frames()] == list(range(len(frames)))
    with open(fixed, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == len(frames)


def test_corrupted_chunk_is_skipped_and_named(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _many(full, 3000)
    rec = open_recording(full, verify=True)
    assert rec.report.complete
    # Corrupt one byte in the middle of one chunk's compressed data (aimed through the chunk
    # index: a byte at a fixed file offset may land in a MessageIndex nobody reads).
    data, pos = damage_a_chunk(full, 1 / 3)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data)
    with pytest.raises(TruncatedRecordingError, match="damaged record at byte"):
        open_recording(bad, strict=True, verify=True)
    r = open_recording(bad, verify=True)
    (dmg,) = r.report.damage
    assert dmg.offset < pos and ("crc" in dmg.reason.lower() or "lz4" in dmg.reason.lower()
                                 or "Error" in dmg.reason)
    got = [f.mono_ns for f in r.iter_frames()]
    lost = 3000 - len(got)
    assert 0 < lost < 400  # one 4 KiB chunk of ~100 B records
    assert got == sorted(got) and set(got) <= set(range(3000))


def test_not_an_mcap_file(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    from hil.errors import RecordingError
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_recording(p)
    assert not os.path.exists(tmp_path / "nothing")


def test_writer_process_gives_way_to_the_loops(tmp_path: Path) -> None:
    """The writer runs SCHED_IDLE at nice 10 (any loop or transport thread preempts it);
    both can be turned off, and a nice outside 0..19 is refused."""
    import time

    with Recorder(tmp_path / "w.mcap") as rec:
        pid = rec._proc.pid
        deadline = time.monotonic() + 10.0  # applied when the writer reads the header
        while os.sched_getscheduler(pid) != os.SCHED_IDLE and time.monotonic() < deadline:
            time.sleep(0.01)
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        assert os.getpriority(os.PRIO_PROCESS, pid) == 10
    with Recorder(tmp_path / "n.mcap", writer_idle=False, writer_nice=0) as rec:
        time.sleep(0.3)
        assert os.sched_getscheduler(rec._proc.pid) == os.SCHED_OTHER
    with pytest.raises(ConfigError, match="writer_nice"):
        Recorder(tmp_path / "bad.mcap", writer_nice=25)


def _mcap_messages(path: Path, topics: list[str] | None = None) -> list[tuple[str, int, int, int, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.channel_id, m.sequence, m.log_time, m.publish_time, bytes(m.data))
                for _s, c, m in make_reader(f).iter_messages(topics=topics, log_time_order=False)]


def _ours(path: Path, topics: list[str] | None = None, verify: bool = False) -> list[tuple[str, int, int, int, int, bytes]]:
    rec = open_recording(path, verify=verify)
    return [(c.topic, m.channel_id, m.sequence, m.log_time, m.publish_time, bytes(m.data))
            for c, m in rec.iter_raw(topics)]


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_own_chunk_parser_reads_exactly_what_mcap_reads(tmp_path: Path, compression: str) -> None:
    """The reader's own chunk parser against mcap's reader: same messages, same order, with
    and without a topic filter (which skips chunks), on the indexed and the scanning path."""
    from mcap.writer import CompressionType, Writer

    path = tmp_path / f"{compression}.mcap"
    rng = np.random.default_rng(3)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=2048, compression=CompressionType[compression.upper()])
        w.start("x", "test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        ids = [w.register_channel(f"/t{i}", "json", sid) for i in range(4)]
        for k in range(3000):
            # Channel 3 only in the second half: early chunks hold none of it and are skipped.
            ch = ids[int(rng.integers(0, 3 if k < 1500 else 4))]
            w.add_message(ch, log_time=10 * k, publish_time=10 * k + 1, sequence=k,
                          data=json.dumps({"k": k, "pad": "x" * int(rng.integers(0, 80))}).encode())
        w.finish()
    everything = _mcap_messages(path)
    assert len(everything) == 3000
    assert _ours(path) == everything
    assert _ours(path, verify=True) == everything  # scanning path, CRCs checked
    for topics in (["/t3"], ["/t0", "/t2"], []):
        assert _ours(path, topics) == _mcap_messages(path, topics) == [m for m in everything if m[0] in topics]
        assert _ours(path, topics, verify=True) == [m for m in everything if m[0] in topics]


def test_a_chunk_whose_records_run_past_its_end_is_reported_not_read(tmp_path: Path) -> None:
    """Framing of the file intact, a record length inside a chunk garbled: the scan names
    the chunk, keeps the others, and invents nothing."""
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1024, compression=CompressionType.NONE, enable_crcs=False)
        w.start("x", "test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        ch = w.register_channel("/t", "json", sid)
        for k in range(400):
            w.add_message(ch, log_time=k, publish_time=k, sequence=k, data=b'{"k": %d}' % k)
        w.finish()
    data = bytearray(path.read_bytes())
    # Uncompressed chunks hold the records verbatim: the 200th message's length field.
    needle = b'{"k": 200}'
    pos = data.index(needle) - 22 - 8  # 22-byte message header, then the record's u64 length
    assert data[pos - 1] == 0x05
    data[pos:pos + 8] = (10**6).to_bytes(8, "little")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    r = open_recording(bad, verify=True)
    (dmg,) = r.report.damage
    assert "past the chunk's end" in dmg.reason
    got = [json.loads(m.data)["k"] for _c, m in r.iter_raw()]
    assert 200 not in got and 0 < len(got) < 400 and got == sorted(got)


def test_damaged_chunk_of_a_finished_file_is_skipped_when_read_and_reported(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Opening a finished file checks nothing (a full read); the damage shows when the
    iterator reaches it: the rest of the file is still read, the report says what broke."""
    full = tmp_path / "full.mcap"
    _many(full, 3000)
    data, pos = damage_a_chunk(full, 1 / 3)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data)
    rec = open_recording(bad)
    assert rec.finished and rec.report.complete  # not known yet
    with caplog.at_level("WARNING", logger="hil.recording.reader"):
        got = [f.mono_ns for f in rec.iter_frames()]
    assert not rec.report.complete
    (dmg,) = rec.report.damage
    assert dmg.offset < pos and "damaged chunk at byte" in caplog.text
    # Exactly what the scanning path recovers: every other chunk, in order; the count of
    # what was lost comes from the chunk's message index.
    scanned = open_recording(bad, verify=True)
    assert got == [f.mono_ns for f in scanned.iter_frames()]
    assert 0 < 3000 - len(got) < 400 and got == sorted(got)
    # (messages: the frames and the recorder's own stats record)
    assert rec.report.messages_recovered == scanned.report.messages_recovered >= len(got)
    assert rec.report.chunks_recovered == scanned.report.chunks_recovered
    # Later passes read the same, without a second warning.
    caplog.clear()
    assert [f.mono_ns for f in rec.iter_frames()] == got and not caplog.text
    # strict refuses it at once: the damage is looked for when the file is opened.
    with pytest.raises(TruncatedRecordingError, match="damaged record at byte"):
        open_recording(bad, strict=True)


@pytest.mark.parametrize(("kw", "words"), [
    ({"chunk_size": 1000}, "chunk_size=1000: must be >= 1024 bytes"),
    ({"queue_max": 0}, "queue_max=0: must be >= 1"),
    ({"compression": "gzip"}, "compression='gzip': choose from"),
    ({"writer_nice": 20}, "writer_nice=20: must be 0..19"),
    ({"hot_ship_records": 0}, "hot_ship_records=0: must be >= 1"),
    ({"ship_interval_ms": 0}, "ship_interval_ms=0: must be >= 1"),
    ({"ring_bytes": 1024}, "ring_bytes=1024: must be >= 65536 bytes"),
])
def test_recorder_config_refuses_bad_values(kw: dict[str, object], words: str) -> None:
    from hil.errors import ConfigError
    from hil.recording.recorder import RecorderConfig

    with pytest.raises(ConfigError, match=words):
        RecorderConfig(**kw)  # type: ignore[arg-type]


def test_provenance_records_versions_git_host_and_the_fmu_hash(tmp_path: Path) -> None:
    import hashlib

    from hil.recording.provenance import (
        attachment_from_file,
        collect_provenance,
        git_info,
        package_versions,
    )

    fmu = tmp_path / "x.fmu"
    fmu.write_bytes(b"\x00fmu" * 1000)
    md = collect_provenance(packages=("numpy", "no-such-package-xyz"), repo_dir=tmp_path, fmu_path=fmu)
    assert md["versions"]["numpy"] == np.__version__
    assert md["versions"]["no-such-package-xyz"] == "not installed"
    assert md["git"] == {"revision": "unknown", "dirty": "unknown"}  # not a checkout
    assert md["fmu"] == {"path": str(fmu), "sha256": hashlib.sha256(fmu.read_bytes()).hexdigest()}
    assert md["host"]["cpus"] == str(os.cpu_count())
    here = git_info(Path(__file__).resolve().parents[1])
    assert len(here["revision"]) == 40 and here["dirty"] in ("yes", "no")
    assert "python" in package_versions(())
    name, media, data = attachment_from_file(fmu)
    assert (name, media, data) == ("x.fmu", "application/zip", fmu.read_bytes())  # an FMU is a zip
    (tmp_path / "blob.xyz").write_bytes(b"1")
    assert attachment_from_file(tmp_path / "blob.xyz")[1] == "application/octet-stream"
    assert attachment_from_file(fmu, "text/plain")[1] == "text/plain"


def test_recorder_counters_channel_checks_and_rare_records(tmp_path: Path) -> None:
    from hil.errors import ConfigError

    path = tmp_path / "c.mcap"
    with Recorder(path, ship_interval_ms=5) as rec:
        with pytest.raises(ConfigError, match="direction='up': must be 'rx' or 'tx'"):
            rec.frame_channel("can0", "up", "controller")
        for bad in ("", "a/b", "a b"):
            with pytest.raises(ConfigError, match="must be non-empty, without '/' or spaces"):
                rec.frame_channel(bad, "rx", "controller")
        ch = rec.frame_channel("can0", "rx", "controller")
        assert rec.frame_channel("can0", "rx", "controller") is ch  # idempotent
        msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01")
        for i in range(50):
            assert rec.frame(ch, msg, i, T0_WALL + i)
        rec.event("note", "a rare record among the frames", level="info", process="controller")
        deadline = time.monotonic() + 30  # the writer drains it (a bound on a hang)
        while rec.written < 51 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rec.written >= 51 and rec.queue_len == rec.enqueued - rec.written
        assert rec.error is None and rec.flushes >= 0 and 0 <= rec.durable <= rec.written
    r = open_recording(path, strict=True)
    assert len(list(r.iter_frames())) == 50
    assert [e.message for e in r.events() if e.kind == "note"] == ["a rare record among the frames"]


def test_recorder_options_and_paths_are_refused_naming_them(tmp_path: Path) -> None:
    from hil.errors import RecordingError
    from hil.recording.recorder import RecorderConfig

    with pytest.raises(ConfigError, match=r"live_port=70000: must be 1\.\.65535"):
        RecorderConfig(live_port=70000)
    with pytest.raises(ConfigError, match=r"Recorder: unknown option in \['chunk_bytes'\]"):
        Recorder(tmp_path / "x.mcap", chunk_bytes=4096)
    bad = tmp_path / "no-such-dir" / "r.mcap"
    with pytest.raises(RecordingError, match=f"cannot create recording {bad}"):
        Recorder(bad)


def test_malformed_records_fail_in_the_caller_naming_the_topic(tmp_path: Path) -> None:
    """A record of the wrong shape raises at the call (the writer process would only see
    it later, far from its cause); the recording stays good."""
    msg = can.Message(arbitration_id=1, is_extended_id=False)
    with Recorder(tmp_path / "m.mcap") as rec:
        ch = rec.frame_channel("can0", "rx", "controller")
        with pytest.raises(ConfigError, match=r"frames\(\): 2 frames but 1 hw times"):
            rec.frames(ch, [msg, msg], 0, T0_WALL, [5])
        with pytest.raises(ConfigError, match="joint state on /js: 2 names, 2 positions, 1 velocities"):
            rec.joint_state(JointState(0, T0_WALL, ("a", "b"), (0.0, 1.0), (0.0,), (0.0, 0.0)), topic="/js")
        with pytest.raises(ConfigError, match="wrench on /w: 5 values, a wrench has 6"):
            rec.wrench(Wrench(0, T0_WALL, "s", (0.0,) * 5), topic="/w")  # type: ignore[arg-type]
        with pytest.raises(ConfigError, match="frame transform on /tf: translation needs 3 values"):
            rec.frame_transform("/tf", 0, T0_WALL, "world", "tool", (0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        layout = (("X", 6), ("X_c", 6), ("X_d", 6), ("F_d", 6))
        with pytest.raises(ConfigError, match="packed task state on /ts: 16 bytes, the layout wants 192"):
            rec.task_state_packed("/ts", 0, T0_WALL, 0, layout, np.zeros(2))
        with pytest.raises(ConfigError, match=r"generic record on /g: unknown schema 'hil\.Nope'"):
            rec.generic("/g", "hil.Nope", {}, T0_WALL)
        assert rec.frame(ch, msg, 1, T0_WALL)
    r = open_recording(tmp_path / "m.mcap", strict=True)
    assert [f.mono_ns for f in r.iter_frames()] == [1]


def test_a_record_marshal_cannot_encode_goes_through_pickle(tmp_path: Path) -> None:
    # numpy float64 is a float, and supports the buffer protocol: marshal writes it as bytes
    # without complaint. A task state's values often are numpy scalars; they must arrive
    # as their values (and the writer must not fail on them).
    path = tmp_path / "p.mcap"
    v6 = tuple(np.float64(i) for i in range(6))
    with Recorder(path) as rec:
        assert rec.task_state(TaskState(1, T0_WALL, 7, v6, v6, v6, v6, {"k": (np.float64(2.5),)}))
    r = open_recording(path, strict=True)
    (ts,) = list(r.iter_records(S.TASK_STATE))
    assert ts.cycle == 7 and tuple(ts.X) == tuple(range(6)) and dict(ts.internals) == {"k": (2.5,)}


def test_a_dead_writer_is_reported_and_records_are_dropped_not_blocking(tmp_path: Path) -> None:
    from hil.errors import RecordingError

    path = tmp_path / "dead.mcap"
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(8))
    rec = Recorder(path, ship_interval_ms=5)
    ch = rec.frame_channel("can0", "rx", "controller")
    os.kill(rec._proc.pid, signal.SIGKILL)
    rec._proc.wait()
    deadline = time.monotonic() + 30  # the next ship finds the pipe broken (a bound on a hang)
    while rec.error is None and time.monotonic() < deadline:
        rec.frame(ch, msg, 0, T0_WALL)
        time.sleep(0.01)
    assert isinstance(rec.error, RecordingError) and "is gone" in str(rec.error)
    before = rec.dropped
    assert rec.frame(ch, msg, 1, T0_WALL) is False  # refused at once, counted
    assert rec.event("e", "after the failure") is False and rec.dropped == before + 2
    with pytest.raises(RecordingError, match=f"recording {path} failed: .*recover the readable part"):
        rec.close()
    rec.close()  # closing again does not raise twice
