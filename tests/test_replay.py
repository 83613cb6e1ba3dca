"""`hil replay`: closed-loop regression check and frame playback, on a recorded Zenoh run.

The check must say "identical" for a recording of this version, and for a tampered
recording (one torque command frame, or one force reading the controller received,
changed) it must name the tampered cycle exactly, known by construction; a changed gain
must be a diff. Playback onto a python-can virtual bus must deliver the selected frames
equal and in order.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hil.analysis.replay import IdFilter, compare_commands, format_diff, parse_ids
from hil.errors import ConfigError

TAMPER_CYCLE = 150
TAMPER_JOINT = 2  # 0-based: joint 3


def test_parse_ids() -> None:
    f = parse_ids("0x181, 0x182,0x200-0x20f,1793")
    assert f.ranges == ((0x181, 0x181), (0x182, 0x182), (0x200, 0x20F), (1793, 1793))
    assert 0x205 in f and 0x181 in f and 0x183 not in f and 0x701 in f
    assert 0x7FF in IdFilter()
    for bad in ("0x181-0x180", "zz", "0x2000_0000"):
        with pytest.raises(ConfigError):
            parse_ids(bad)


def test_compare_commands_diff() -> None:
    rec = np.zeros((10, 6), np.int64)
    rep = rec.copy()
    rep[4, 1] = 7
    rep[6, 1] = -3
    rep[6, 5] = 2
    d = compare_commands(rec, rep)
    assert not d.identical
    assert d.first_cycle == 4 and d.first_joints == (1,) and d.cycles_differ == 2
    assert d.joints_ever == (1, 5) and d.max_abs_permille == (0, 7, 0, 0, 0, 2)
    text = format_diff(d, period_s=0.001)
    assert "first divergent cycle 4 (t = 0.004 s): joint 2" in text
    assert "recorded +0, replayed +7 per-mille (+7)" in text
    assert compare_commands(rec, rec.copy(), rec * 1.0, rec * 1.0).identical


@pytest.fixture(scope="module")
def zenoh_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 0.3 s lock-step IFTC run over Zenoh, both processes recording (hil run)."""
    from hil.apps import run as run_app

    out = tmp_path_factory.mktemp("replay_zenoh")
    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    outcome = run_app.execute(p.parse_args([
        "plane_4_1", "--set", "scenario.duration_s=0.3", "--set", "sensors.ft.counts_per_n=50",
        "--out", str(out), "--timeout", "90"]))
    assert outcome.returncode == 0, outcome.message
    return out


def _replay(argv: list[str]) -> int:
    from hil.apps import replay as replay_app

    p = argparse.ArgumentParser()
    replay_app.add_arguments(p)
    return replay_app.run(p.parse_args(argv))


def _tamper(src: Path, dst: Path, group: int, joint: int, delta: int,
            drop_run_keys: tuple[str, ...] = ()) -> tuple[int, int]:
    """Copy `src` with the torque of `joint` in the `group`-th FD command frame changed
    (group -1: none) and `drop_run_keys` removed from the "run" metadata."""
    from hil.fieldbus import pdo

    seen = 0
    old_new = (0, 0)
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(out, compression=CompressionType.LZ4)
        w.start()
        for m in reader.iter_metadata():
            md = dict(m.metadata)
            if m.name == "run":
                for key in drop_run_keys:
                    md.pop(key, None)
            w.add_metadata(m.name, md)
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], dict(c.metadata))
                for cid, c in summary.channels.items()}
        for _s, ch, msg in reader.iter_messages(log_time_order=False):
            data = msg.data
            if ch.topic == "/can/can0/tx/controller":
                d = json.loads(data)
                if d["can_id"] == pdo.FD_COMMAND_ID:
                    if seen == group:
                        raw = bytearray(d["data"])
                        cw, tq = pdo.FD_SLOT.unpack_from(raw, 4 * joint)
                        pdo.FD_SLOT.pack_into(raw, 4 * joint, cw, tq + delta)
                        d["data"] = list(raw)
                        data = json.dumps(d).encode()
                        old_new = (tq, tq + delta)
                    seen += 1
            w.add_message(cids[ch.id], msg.log_time, data, msg.publish_time, msg.sequence)
        w.finish()
    return old_new


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_check_identical(zenoh_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = zenoh_run / "controller.mcap"
    assert _replay([str(rec), "--check", "--controller", "iftc", "-q"]) == 0
    out = capsys.readouterr().out
    assert f"identical: {round(0.3 / 1e-3)} cycles" in out and "bit-identical" in out


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_check_controller_kind_from_metadata_or_option(zenoh_run: Path, tmp_path: Path) -> None:
    from hil.recording import open_recording

    rec = zenoh_run / "controller.mcap"
    assert open_recording(rec).metadata["run"]["controller"] == "iftc"
    assert _replay([str(rec), "--check", "-q"]) == 0  # the kind from the recording
    # A recording that does not name its controller (older ones) needs --controller.
    old = tmp_path / "old.mcap"
    _tamper(rec, old, -1, 0, 0, drop_run_keys=("controller",))
    with pytest.raises(ConfigError, match="--controller"):
        _replay([str(old), "--check", "-q"])
    assert _replay([str(old), "--check", "-q", "--controller", "iftc"]) == 0
    # Replaying with another law than the recorded one is a diff, not an error.
    assert _replay([str(rec), "--check", "-q", "--controller", "ic"]) == 1


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_check_tampered_frame(zenoh_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.analysis.context import run_info
    from hil.analysis.wirelog import control_view, wire_cycles
    from hil.recording import open_recording

    src = zenoh_run / "controller.mcap"
    r = open_recording(src)
    view = control_view(wire_cycles(r, run_info(r).layout, "controller"))  # type: ignore[arg-type]
    dst = tmp_path / "tampered.mcap"
    # u_k travels in the command frame of group first_group + k + 1 (hil.analysis.wirelog).
    old, new = _tamper(src, dst, view.first_group + TAMPER_CYCLE + 1, TAMPER_JOINT, 25)
    json_out = tmp_path / "diff.json"
    assert _replay([str(dst), "--check", "--controller", "iftc", "-q", "--json", str(json_out)]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out
    assert f"first divergent cycle {TAMPER_CYCLE} (t = 0.150 s): joint {TAMPER_JOINT + 1}" in out
    # The recording says `new` (tampered), the controller produces the original `old`.
    assert f"recorded {new:+d}, replayed {old:+d} per-mille (-25)" in out
    assert "1 of 300 cycles differ on the wire" in out
    d = json.loads(json_out.read_text())
    assert d["first_cycle"] == TAMPER_CYCLE and d["cycles_differ"] == 1 and d["identical"] is False
    assert d["first_cycle_nm"] is None  # the float outputs were not touched


def _tamper_force(src: Path, dst: Path, bus: str, group: int, ft_b_id: int,
                  delta_counts: int) -> tuple[int, int]:
    """Copy `src` with Fz of the F/T answer the controller received in group `group` (the
    first base+6 frame after that group's SYNC, the CAN FD command frame) changed by
    `delta_counts`; returns (old, new) Fz counts. Groups are counted from the command
    frames as sent, in time order, without the analysis code under test."""
    from hil.fieldbus import pdo

    with open(src, "rb") as f:
        syncs = sorted(json.loads(m.data)["mono_ns"] for _s, ch, m in make_reader(f).iter_messages()
                       if ch.topic == f"/can/{bus}/tx/controller" and json.loads(m.data)["can_id"] == pdo.FD_COMMAND_ID)
    t_from, t_to = syncs[group], syncs[group + 1]
    old_new: tuple[int, int] | None = None
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(out, compression=CompressionType.LZ4)
        w.start()
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], dict(c.metadata))
                for cid, c in summary.channels.items()}
        for _s, ch, msg in reader.iter_messages(log_time_order=True):
            data = msg.data
            if ch.topic == f"/can/{bus}/rx/controller" and old_new is None:
                d = json.loads(data)
                if d["can_id"] == ft_b_id and t_from < d["mono_ns"] < t_to:
                    raw = bytearray(d["data"])
                    fz = int.from_bytes(raw[0:2], "big", signed=True)  # ATI layout: Fz first, big-endian
                    raw[0:2] = (fz + delta_counts).to_bytes(2, "big", signed=True)
                    d["data"] = list(raw)
                    data = json.dumps(d).encode()
                    old_new = (fz, fz + delta_counts)
            w.add_message(cids[ch.id], msg.log_time, data, msg.publish_time, msg.sequence)
        w.finish()
    assert old_new is not None, f"no F/T answer between the SYNCs of groups {group} and {group + 1}"
    return old_new


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_check_tampered_feedback_names_its_cycle(zenoh_run: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The recorded commands are left as they were; one force reading the controller got is
    changed by 20 N. Command k depends on feedback 0..k only, so the replayed commands must
    equal the recorded ones before the tampered cycle and differ at it: the first divergent
    cycle is the tampered one, known by construction."""
    from hil.analysis.context import run_info
    from hil.analysis.wirelog import control_view, wire_cycles
    from hil.recording import open_recording

    src = zenoh_run / "controller.mcap"
    r = open_recording(src)
    layout = run_info(r).layout
    assert layout is not None
    ft_bus = layout.ft_bus()
    assert ft_bus is not None and ft_bus.fd_packed and ft_bus.ft_sensor is not None
    ft = ft_bus.ft_sensor
    # Feedback k is group first_group + k (hil.analysis.wirelog), the convention the
    # tampered-command test above pins on the command side.
    k0 = control_view(wire_cycles(r, layout, "controller")).first_group
    old, new = _tamper_force(src, tmp_path / "force.mcap", ft_bus.name, k0 + TAMPER_CYCLE,
                             ft.frame_ids[1], 20 * ft.counts_per_force)
    assert new - old == 1000  # sensors.ft.counts_per_n = 50 in the run
    json_out = tmp_path / "diff.json"
    assert _replay([str(tmp_path / "force.mcap"), "--check", "--controller", "iftc", "-q",
                    "--json", str(json_out)]) == 1
    out = capsys.readouterr().out
    assert f"first divergent cycle {TAMPER_CYCLE} (t = 0.150 s)" in out
    d = json.loads(json_out.read_text())
    assert d["first_cycle"] == TAMPER_CYCLE and d["first_cycle_nm"] == TAMPER_CYCLE
    # The untampered recording replays identically: the divergence is the tampering's.
    assert _replay([str(src), "--check", "--controller", "iftc", "-q"]) == 0


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_check_changed_gain(zenoh_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Which cycle a changed gain first shows in is a property of the law, not of the input;
    # computing it here would rerun the CLI's own code (the exact cycle is pinned by the
    # tampered-feedback test above). What must hold: a changed gain is a diff, never
    # "identical", and the recording itself replays identically.
    src = zenoh_run / "controller.mcap"
    json_out = tmp_path / "diff.json"
    assert _replay([str(src), "--check", "--controller", "iftc", "--set", "controller.k_p=650", "-q",
                    "--json", str(json_out)]) == 1
    assert "DIFFERENT" in capsys.readouterr().out
    d = json.loads(json_out.read_text())
    assert d["identical"] is False and d["first_cycle"] is not None and d["cycles_differ"] >= 1


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_play_to_virtual_bus(zenoh_run: Path) -> None:
    from hil.recording import open_recording

    src = zenoh_run / "controller.mcap"
    expected = sorted((f for f in open_recording(src).iter_frames()
                       if f.msg.arbitration_id in (0x181, 0x182) or 0x20 <= f.msg.arbitration_id <= 0x2F),
                      key=lambda f: f.mono_ns)
    assert len(expected) > 300
    channel = f"replay_test_{id(expected)}"
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        assert _replay([str(src), "--onto", channel, "--interface", "virtual", "--ids", "0x181,0x182,0x20-0x2f",
                        "--stepped", "-q"]) == 0
        got = []
        while (m := rx.recv(0.2)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        assert (g.arbitration_id, bytes(g.data), g.is_fd, g.bitrate_switch, g.is_extended_id) == \
            (e.msg.arbitration_id, bytes(e.msg.data), e.msg.is_fd, e.msg.bitrate_switch, e.msg.is_extended_id)


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.fmu
def test_play_paced_keeps_recorded_timing(zenoh_run: Path) -> None:
    from hil.analysis.replay import play_frames, select_frames
    from hil.recording import open_recording

    frames = select_frames(open_recording(zenoh_run / "controller.mcap"), parse_ids("0x181"))[:60]
    channel = f"replay_paced_{id(frames)}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        res = play_frames(frames, tx, speed=2.0, max_s=10.0)
        got = [rx.recv(0.5) for _ in range(len(frames))]
    finally:
        tx.shutdown()
        rx.shutdown()
    assert res.sent == 60 and res.stopped_by == "end"
    span = (frames[-1].mono_ns - frames[0].mono_ns) * 1e-9
    assert res.recorded_span_s == pytest.approx(span)
    # At speed 2 the playback takes at least half the recorded span (sleeps are never early;
    # how close it comes is timing, measured in bench/, not asserted here).
    assert res.wall_s >= span / 2
    assert all(g is not None for g in got)
    assert [bytes(g.data) for g in got] == [bytes(f.msg.data) for f in frames]  # type: ignore[union-attr]
    assert np.all(np.diff([g.timestamp for g in got]) >= 0)  # type: ignore[union-attr]  # in order
