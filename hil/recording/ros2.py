"""A recording as a ROS 2 bag: MCAP profile "ros2", CDR-encoded `ros2msg` channels.

`ros2 bag` (rosbag2's MCAP storage), PlotJuggler's joint handling and ROS tools need ROS 2
message types, not JSON. `export_ros2` rewrites a recording with mcap-ros2-support's
writer (which serialises CDR from the message definitions below):

- every `hil.JointState` topic -> `sensor_msgs/msg/JointState` (names filled, one per joint);
- every `hil.Wrench` topic -> `geometry_msgs/msg/WrenchStamped` (header.frame_id = the frame);
- CAN frames -> `can_msgs/msg/Frame` (ros2_socketcan's classical frame, 8 data bytes) on
  the frame's topic, CAN FD frames -> `ros2_socketcan_msgs/msg/FdFrame` on `<topic>/fd`
  (a topic has one type; FD payloads do not fit `uint8[8]`); header.frame_id = the bus;
- events -> `rcl_interfaces/msg/Log` on `/rosout` (level DEBUG 10 ... FATAL 50).

Header stamps are the application wall clock (what the recording's log times are); the
message log times are kept. The definitions are the upstream .msg texts with their
dependencies appended, as rosbag2 stores them.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.recording import schemas as S
from hil.recording.reader import ReadReport, open_recording

_SEP = "\n" + "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
CAN_FRAME = "can_msgs/msg/Frame"
CAN_FD_FRAME = "ros2_socketcan_msgs/msg/FdFrame"
LOG = "rcl_interfaces/msg/Log"

MSGDEFS = {
    JOINT_STATE: "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                 "float64[] effort" + _SEP + _HEADER + _SEP + _TIME,
    WRENCH_STAMPED: "std_msgs/Header header\ngeometry_msgs/Wrench wrench" + _SEP + _HEADER + _SEP
                    + _TIME + _SEP + "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\n"
                    "geometry_msgs/Vector3 torque" + _SEP + _VECTOR3,
    CAN_FRAME: "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\n"
               "uint8 dlc\nuint8[8] data" + _SEP + _HEADER + _SEP + _TIME,
    CAN_FD_FRAME: "std_msgs/Header header\nuint32 id\nbool is_extended\nbool is_error\nuint8 len\n"
                  "uint8[] data" + _SEP + _HEADER + _SEP + _TIME,
    LOG: "byte DEBUG=10\nbyte INFO=20\nbyte WARN=30\nbyte ERROR=40\nbyte FATAL=50\n"
         "builtin_interfaces/Time stamp\nuint8 level\nstring name\nstring msg\nstring file\n"
         "string function\nuint32 line" + _SEP + _TIME,
}
ROS_LEVEL = {"debug": 10, "info": 20, "warning": 30, "error": 40, "fatal": 50}


@dataclass(frozen=True)
class Ros2ExportResult:
    path: Path
    messages: dict[str, int] = field(default_factory=dict)  # topic -> count
    source: ReadReport | None = None


def _stamp(wall_ns: int) -> dict[str, int]:
    sec, nsec = divmod(wall_ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nsec}


def _header(wall_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": _stamp(wall_ns), "frame_id": frame_id}


def export_ros2(src: str | os.PathLike[str], dst: str | os.PathLike[str], *, strict: bool = False,
                topics: Iterable[str] | None = None) -> Ros2ExportResult:
    """Write the joint states, wrenches, CAN frames and events of `src` to `dst` as ROS 2."""
    from mcap_ros2.writer import Writer as Ros2Writer

    rec = open_recording(src, strict=strict)
    wanted = set(topics) if topics is not None else None
    counts: dict[str, int] = {}
    dst = Path(dst)
    with open(dst, "wb") as f:
        w = Ros2Writer(f)
        schemas = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        w.add_metadata("hil_export", {"source": str(src), "profile": "ros2",
                                      "stamps": "header.stamp = application wall clock"})
        for md_name, md in rec.metadata.items():
            w.add_metadata(md_name, dict(md))

        def put(topic: str, kind: str, msg: dict[str, Any], t_ns: int) -> None:
            w.write_message(topic, schemas[kind], msg, log_time=t_ns, publish_time=t_ns,
                            sequence=counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1

        for rm in rec.iter_messages(sorted(wanted) if wanted is not None else None):
            d = rm.data
            if rm.schema_name == S.JOINT_STATE:
                put(rm.topic, JOINT_STATE, {"header": _header(d["wall_ns"], ""), "name": d["name"],
                                            "position": d["position"], "velocity": d["velocity"],
                                            "effort": d["effort"]}, rm.log_time_ns)
            elif rm.schema_name == S.WRENCH:
                put(rm.topic, WRENCH_STAMPED, {"header": _header(d["wall_ns"], d["frame_id"]),
                                               "wrench": {"force": d["force"], "torque": d["torque"]}},
                    rm.log_time_ns)
            elif rm.schema_name == S.CAN_FRAME:
                data = list(d["data"])
                if d["is_fd"]:
                    put(rm.topic + "/fd", CAN_FD_FRAME, {
                        "header": _header(d["wall_ns"], d["bus"]), "id": d["can_id"],
                        "is_extended": d["is_extended"], "is_error": d["is_error"],
                        "len": len(data), "data": data}, rm.log_time_ns)
                else:
                    put(rm.topic, CAN_FRAME, {
                        "header": _header(d["wall_ns"], d["bus"]), "id": d["can_id"],
                        "is_rtr": d["is_remote"], "is_extended": d["is_extended"],
                        "is_error": d["is_error"], "dlc": d["dlc"],
                        "data": (data + [0] * 8)[:8]}, rm.log_time_ns)
            elif rm.schema_name == S.EVENT:
                put("/rosout", LOG, {"stamp": _stamp(d["wall_ns"]), "level": ROS_LEVEL[d["level"]],
                                     "name": d["process"], "msg": f"{d['kind']}: {d['message']}"
                                     + (f" (x{d['count']})" if d.get("count", 1) != 1 else ""),
                                     "file": "", "function": "", "line": 0}, rm.log_time_ns)
        w.finish()
    return Ros2ExportResult(dst, counts, rec.report)
