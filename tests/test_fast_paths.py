"""The per-cycle fast paths give exactly what the plain code gave: sensor arithmetic with cached
arrays (bit for bit against the straightforward numpy expressions), ZenohBus's integer frame
checks (same verdicts as python-can's checked Message), the batch receive of BusSet, and
the recorder's writer process (every record written, counters reported back)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hil.model import load_arm
from hil.recording import Recorder, open_recording
from hil.scenario import load_scenario
from hil.sensors import INT16_MAX, INT32_MAX, SensorSuite
from hil.transport import zenoh_bus as zb
from hil.transport.busset import BusSet
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint


def test_sensor_fast_path_is_bit_identical_to_plain_numpy() -> None:
    sc = load_scenario("plane_4_1")
    s = SensorSuite.from_config(sc.sensors, load_arm())
    cpr = np.asarray(s.encoder.counts_per_rad)
    # Joint torque per 1000 per-mille: the drive's (motor's) rated torque x the signed gear.
    rated = np.asarray(s.torque.rated_nm) * np.asarray([d.gear_ratio for d in load_arm().drives])
    lim = np.asarray(s.torque.max_permille, dtype=np.float64)
    std, bias, cpu = (np.asarray(x) for x in (s.ft.noise_std, s.ft.bias, s.ft.counts_per_unit))
    r = np.random.default_rng(3)
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    for _ in range(3000):
        scale = 10.0 ** r.uniform(-3, 2)
        q, dq, w = r.normal(size=6) * scale, r.normal(size=6) * scale * 50, r.normal(size=6) * scale * 300
        u = r.normal(size=6) * scale * 100
        fb = s.encode_feedback(q, dq, np.zeros(6, np.int64), w, rng_a)
        assert np.array_equal(fb.position_counts, np.rint(q * cpr).astype(np.int64))
        assert np.array_equal(fb.velocity_counts_s,
                              np.clip(np.rint(dq * cpr), -INT32_MAX, INT32_MAX).astype(np.int64))
        noise = rng_b.standard_normal(6) * std
        assert np.array_equal(fb.ft_counts, np.clip(np.rint((w + bias + noise) * cpu),
                                                     -INT16_MAX, INT16_MAX).astype(np.int64))
        cmd = s.encode_command(u)
        assert np.array_equal(cmd, np.clip(np.rint(u / rated * 1000.0), -lim, lim).astype(np.int64))
        assert s.decode_command(cmd).tobytes() == (cmd.astype(np.float64) * rated / 1000.0).tobytes()
        m = s.measurement(0, fb)
        assert m.q_rad.tobytes() == (fb.position_counts.astype(np.float64) / cpr).tobytes()
        assert m.wrench_S.tobytes() == (fb.ft_counts.astype(np.float64) / cpu).tobytes()


@pytest.mark.parametrize("kwargs", [
    {"arbitration_id": 0x7FF, "is_extended_id": False, "data": bytes(8)},
    {"arbitration_id": 0x800, "is_extended_id": False, "data": b""},
    {"arbitration_id": 0x1FFFFFFF, "is_extended_id": True, "data": b"\x01"},
    {"arbitration_id": 0x20000000, "is_extended_id": True, "data": b""},
    {"arbitration_id": 1, "is_extended_id": False, "data": bytes(9)},
    {"arbitration_id": 1, "is_extended_id": False, "is_fd": True, "data": bytes(64)},
    {"arbitration_id": 1, "is_extended_id": False, "is_fd": True, "data": bytes(65)},
    {"arbitration_id": 1, "is_extended_id": False, "is_remote_frame": True, "dlc": 4},
    {"arbitration_id": 1, "is_extended_id": False, "is_remote_frame": True, "is_fd": True},
    {"arbitration_id": 1, "is_extended_id": False, "is_remote_frame": True, "is_error_frame": True},
    {"arbitration_id": 1, "is_extended_id": False, "bitrate_switch": True, "data": b"\x00"},
    {"arbitration_id": 1, "is_extended_id": False, "error_state_indicator": True, "data": b"\x00"},
    {"arbitration_id": 1, "is_extended_id": False, "dlc": 3, "data": b"\x00"},
])
def test_integer_frame_check_agrees_with_python_can(kwargs: dict[str, object]) -> None:
    msg = can.Message(**kwargs)  # type: ignore[arg-type]
    try:
        can.Message(**kwargs, check=True)  # type: ignore[arg-type]
        expected = None
    except ValueError as exc:
        expected = str(exc)
    flags = zb.message_flags(msg)
    assert zb.frame_problem(msg.arbitration_id, flags, msg.dlc,
                            0 if msg.is_remote_frame else len(msg.data)) == expected


@pytest.mark.zenoh
def test_busset_batch_receive_keeps_order_and_records_every_frame(tmp_path: Path) -> None:
    port = free_tcp_port()
    a = zb.ZenohBus("fp", listen=[tcp_endpoint(port)], fd=True)
    b = zb.ZenohBus("fp", connect=[tcp_endpoint(port)], fd=True)
    rec = Recorder(tmp_path / "rx.mcap")
    bs = BusSet({"can0": b}, recorder=rec, process="controller")
    try:
        assert a.wait_for_peer(5) and b.wait_for_peer(5)
        sent = [can.Message(arbitration_id=0x180 + i, is_extended_id=False, is_fd=True, data=bytes([i]) * 12)
                for i in range(8)]
        a.send_batch(sent)
        got: list[tuple[str, can.Message]] = []
        deadline = time.monotonic() + 5
        while len(got) < 8 and time.monotonic() < deadline:
            item = bs.recv(1.0)
            if item is not None:
                got.append(item)
        assert [name for name, _ in got] == ["can0"] * 8
        assert [(m.arbitration_id, bytes(m.data)) for _, m in got] == [(m.arbitration_id, bytes(m.data)) for m in sent]
        assert bs.received == 8 and bs.recv(0.05) is None
    finally:
        bs.close()
        a.shutdown()
        rec.close()
    frames = list(open_recording(tmp_path / "rx.mcap", strict=True).iter_frames(direction="rx"))
    assert [f.msg.arbitration_id for f in frames] == [0x180 + i for i in range(8)]
    assert all(f.hw_ns is not None for f in frames)  # the Zenoh arrival stamp, as per-frame recv gave


def test_recorder_process_writes_every_record_and_reports_counts(tmp_path: Path) -> None:
    path = tmp_path / "many.mcap"
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(range(8)))
    n = 5000
    with Recorder(path) as rec:
        ch = rec.frame_channel("can0", "tx", "plant")
        for i in range(n):
            assert rec.frame(ch, msg, i, 1_700_000_000_000_000_000 + i)
        rec.event("note", "tail record", process="plant")
    assert rec.enqueued == n + 1 and rec.dropped == 0 and rec.written == n + 1
    r = open_recording(path, strict=True)
    assert [f.mono_ns for f in r.iter_frames()] == list(range(n))
    assert all(bytes(f.msg.data) == bytes(range(8)) for f in r.iter_frames())
    st = r.recorder_stats()[-1]
    assert (st.enqueued, st.written, st.dropped) == (n + 1, n + 1, 0)


def test_recorder_batches_across_the_ring_end_and_long_frames_keep_every_frame_in_order(
        tmp_path: Path) -> None:
    """`Recorder.frames` packs a batch that fits in one pass and falls back to the checked
    path per frame at the ring's end (wrap) and after a frame over 64 bytes: the recording
    holds every frame, in order, either way. The over-long one (no CAN frame; it used to
    kill the writer process, and the recording with it) becomes an event holding its data."""
    path = tmp_path / "ring.mcap"
    rng = np.random.default_rng(3)
    sent: list[tuple[int, bytes]] = []
    longs: list[str] = []
    # A 64 KiB ring shipped every millisecond: a batch of 8 frames a millisecond wraps it
    # every ~0.2 s (the writer would have to fall that far behind to drop one).
    with Recorder(path, ring_bytes=64 * 1024, ship_interval_ms=1) as rec:
        ch = rec.frame_channel("can0", "rx", "controller")
        for i in range(1000):
            time.sleep(0.001)
            batch = [can.Message(arbitration_id=0x181 + j, is_extended_id=False, is_fd=True,
                                 data=rng.bytes(12)) for j in range(8)]
            long_ = None
            if i % 200 == 7:  # a malformed, over-long frame in the middle of a batch
                long_ = can.Message(arbitration_id=0x7F0, is_extended_id=False, data=rng.bytes(100),
                                    check=False)
                batch.insert(3, long_)
            accepted = rec.frames(ch, batch, i, 1_700_000_000_000_000_000 + i)
            assert accepted == len(batch) - (long_ is not None), "a frame was dropped"
            sent += [(m.arbitration_id, bytes(m.data)) for m in batch if m is not long_]
            if long_ is not None:
                longs.append(bytes(long_.data).hex())
    assert rec.dropped == 0 and len(longs) == 5
    r = open_recording(path, strict=True)
    got = [(f.msg.arbitration_id, bytes(f.msg.data)) for f in r.iter_frames()]
    assert got == sent and len(sent) == 1000 * 8
    events = [e for e in r.events() if e.kind == "malformed_frame"]
    assert [e.message.rsplit("data ", 1)[1] for e in events] == longs


def _fd_drive(reference: bool) -> Any:
    from hil.fieldbus.drive import DriveConfig, EmulatedDrive

    d = EmulatedDrive(DriveConfig(node_id=3, fd_slot=2, fd_slots=6))
    if reference:
        d._fd_id = None  # the FD command frame through the general dispatch
    d.start()
    return d


def test_the_fd_command_branch_does_what_the_dispatch_does() -> None:
    """The drive's early branch for the FD command frame (every SYNC) against the general
    dispatch, over NMT states, lengths, flags and other ids: same EMCY frames, same latched
    slot, same RPDO timeout counter."""
    from hil.fieldbus import pdo

    rng = np.random.default_rng(11)
    fast, ref = _fd_drive(False), _fd_drive(True)
    assert fast._fd_id == pdo.FD_COMMAND_ID and ref._fd_id is None
    nmt = [pdo.encode_nmt(c, 0) for c in (pdo.NMT_START, pdo.NMT_STOP, pdo.NMT_PRE_OPERATIONAL)]
    taken = 0
    for _ in range(2000):
        r = rng.random()
        if r < 0.05:
            msg = nmt[int(rng.integers(0, 3))]
        else:
            length = int(rng.choice([24, 24, 24, 20, 32, 8]))
            msg = can.Message(arbitration_id=int(rng.choice([pdo.FD_COMMAND_ID, pdo.FD_COMMAND_ID, 0x111])),
                              data=rng.bytes(length), is_fd=True,
                              is_extended_id=bool(rng.random() < 0.05),
                              is_remote_frame=bool(rng.random() < 0.02), check=False)
        out_f, out_r = fast.on_frame(msg), ref.on_frame(msg)
        assert [(m.arbitration_id, bytes(m.data)) for m in out_f] == \
            [(m.arbitration_id, bytes(m.data)) for m in out_r]
        state_f = (fast._pending_cw, fast._pending_torque, fast._syncs_without_rpdo, fast.nmt_state)
        assert state_f == (ref._pending_cw, ref._pending_torque, ref._syncs_without_rpdo, ref.nmt_state)
        taken += msg.arbitration_id == pdo.FD_COMMAND_ID and fast.nmt_state == pdo.HB_OPERATIONAL
    assert taken > 200


def test_the_state_machine_shortcuts_are_the_tables_answers() -> None:
    """ENABLE OPERATION in OPERATION ENABLED and `cycle()` there return early: the table
    gives the same (no transition, state kept) for every controlword they take."""
    from hil.fieldbus.cia402 import (
        _STATE_BITS,
        SW_CST_FOLLOWS_TARGET,
        SW_REMOTE,
        SW_VOLTAGE_ENABLED,
        Cia402StateMachine,
        Command,
        State,
        decode_controlword,
    )

    for cw in range(0x10000):
        if cw & 0x8F == 0x0F:
            for prev in (0, 0x80, 0x0F, 0xFFFF):
                assert decode_controlword(cw, prev) == Command.ENABLE_OPERATION
    sm = Cia402StateMachine(state=State.OPERATION_ENABLED)
    for cw in (0x0F, 0x1F, 0x7F0F, 0xFF0F):
        assert sm.apply_controlword(cw) is None and sm.state == State.OPERATION_ENABLED
        assert sm.last_cw == cw & 0xFFFF and sm.cycle() is None
    assert sm.apply_controlword(0x02) == 11 and sm.state == State.QUICK_STOP_ACTIVE
    # The statusword table: state bits, remote, voltage enabled where the standard says,
    # CST "follows the target" in OPERATION ENABLED only.
    for st in State:
        sw = Cia402StateMachine(state=st).statusword()
        assert sw & 0x6F == _STATE_BITS[st] & 0x6F and sw & SW_REMOTE
        assert bool(sw & SW_VOLTAGE_ENABLED) == (st not in (
            State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.FAULT))
        assert bool(sw & SW_CST_FOLLOWS_TARGET) == (st == State.OPERATION_ENABLED)
