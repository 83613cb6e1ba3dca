"""`hil export run.mcap --to run.ros2.mcap`: a ROS 2 bag (profile ros2, CDR ros2msg
channels) read back with mcap-ros2-support's decoder equals the source recording."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from recording_samples import T0_WALL, sample_frames

from hil.apps import export as ex
from hil.errors import ConfigError
from hil.recording import Recorder, open_recording
from hil.recording import schemas as S

NAMES = ("j1", "j2", "j3", "j4", "j5", "j6")


def _record(path: Path) -> None:
    with Recorder(path) as rec:
        ch = rec.frame_channel("can0", "rx", "controller")
        for i, m in enumerate(sample_frames()):
            rec.frame(ch, m, i, T0_WALL + i * 1000)
        for k in range(5):
            t = T0_WALL + k * 1_000_000
            q = tuple(0.1 * k + j for j in range(6))
            rec.joint_state(S.JointState(k, t, NAMES, q, tuple(-v for v in q), (1.5,) * 6),
                            topic="/controller/joint_state")
            rec.wrench(S.Wrench(k, t, "sensor", (1.0, 2.0, -10.0 - k, 0.1, 0.2, 0.3)),
                       topic="/controller/wrench_measured")
        rec.event("safe_stop", "watchdog", level="error", process="controller")


def test_ros2_export_reads_back_equal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src, dst = tmp_path / "run.mcap", tmp_path / "run.ros2.mcap"
    _record(src)
    p = argparse.ArgumentParser()
    ex.add_arguments(p)
    assert ex.run(p.parse_args([str(src), "--to", str(dst)])) == 0
    assert "profile ros2" in capsys.readouterr().out
    with open(dst, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        got: dict[str, list[tuple[str, int, Any]]] = {}
        for schema, channel, message, ros in reader.iter_decoded_messages():
            assert schema is not None and channel.message_encoding == "cdr"
            got.setdefault(channel.topic, []).append((schema.name, message.log_time, ros))
    source = open_recording(src, strict=True)
    joints = list(source.iter_records(S.JOINT_STATE))
    js = got["/controller/joint_state"]
    assert [g[0] for g in js] == ["sensor_msgs/msg/JointState"] * 5
    for (_, log_ns, r), j in zip(js, joints, strict=True):
        assert list(r.name) == list(j.name) == list(NAMES)  # names filled
        assert (tuple(r.position), tuple(r.velocity), tuple(r.effort)) == (j.position, j.velocity, j.effort)
        assert r.header.stamp.sec * 1_000_000_000 + r.header.stamp.nanosec == j.wall_ns == log_ns
    wr = got["/controller/wrench_measured"]
    for (name, _, r), w in zip(wr, source.iter_records(S.WRENCH), strict=True):
        assert name == "geometry_msgs/msg/WrenchStamped" and r.header.frame_id == "sensor"
        f, t = r.wrench.force, r.wrench.torque
        assert (f.x, f.y, f.z, t.x, t.y, t.z) == w.wrench
    frames = list(source.iter_frames())
    classical = [fr for fr in frames if not fr.msg.is_fd]
    fd = [fr for fr in frames if fr.msg.is_fd]
    cl = got["/can/can0/rx/controller"]
    assert len(cl) == len(classical) and {g[0] for g in cl} == {"can_msgs/msg/Frame"}
    for (_, _, r), fr in zip(cl, classical, strict=True):
        m = fr.msg
        assert (r.id, r.is_extended, r.is_rtr, r.is_error, r.dlc) == (
            m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.dlc)
        assert bytes(r.data)[:len(m.data)] == bytes(m.data) and r.header.frame_id == "can0"
    fdm = got["/can/can0/rx/controller/fd"]
    assert [bytes(g[2].data) for g in fdm] == [bytes(fr.msg.data) for fr in fd] and len(fd) == 2
    (log,) = got["/rosout"]
    assert log[0] == "rcl_interfaces/msg/Log" and log[2].level == 40
    assert log[2].msg == "safe_stop: watchdog" and log[2].name == "controller"


def test_ros2_export_refuses_frame_only_options(tmp_path: Path) -> None:
    src = tmp_path / "run.mcap"
    _record(src)
    p = argparse.ArgumentParser()
    ex.add_arguments(p)
    with pytest.raises(ConfigError, match=r"--bus not used here \(--bus: a ROS 2 bag takes every bus"):
        ex.run(p.parse_args([str(src), "--to", str(tmp_path / "x.mcap"), "--bus", "can0"]))
