"""Record types of a recording: JSON Schemas, fast encoders and decoders, shared by writer and reader.

Every channel of a recording carries one record type with a JSON Schema (schema encoding
`jsonschema`, message encoding `json`), so Foxglove plots any field directly (e.g.
`/can/can0/rx/controller.data[2]`, `/controller/cycle.compute_ns`). JSON keeps the file
readable by every standard MCAP tool without a code generator; msgpack/CBOR would save
~30 % of bytes but Foxglove needs a schema language for them.

Foxglove's JSON-schema parser (mcap-support's `parseJsonSchema`) accepts only a subset of
JSON Schema: every property needs one `type` (no `["integer", "null"]`, no bare `enum`),
every object needs `properties`, and enumerations are `oneOf` of numeric `const`s. So an
optional value is left out of the message instead of being `null` (`hw_ns`,
`feedback_complete_ns`), and the task state's internals get a schema per topic that names
them. tests/test_foxglove_schemas.py runs that parser (the shipped one, in node) on every
schema and on every channel of real recordings. Where Foxglove has a well-known schema it
is used verbatim (hil/data/foxglove/, copied from @foxglove/schemas): `foxglove.Log`
(events), `foxglove.JointStates`, `foxglove.FrameTransform` (world -> tool),
`foxglove.SceneUpdate` (the contact surface).

A CAN frame is encoded 10k+ times per second, so its encoder is a bytes %-template
(`encode_frame`, ~1 us) instead of `json.dumps` on a dict (~5 us). Frame payload bytes
are a JSON *integer array* (`"data":[1,2,255]`): Foxglove can plot `data[0]`, a reader
needs no base64, and with a per-length precompiled template it costs the same as
base64. bus / direction / process are constant per channel; their JSON is prepared once
per channel (`frame_prefix`).

Large integers: `mono_ns` / `wall_ns` exceed 2**53, so JavaScript tools (Foxglove) see
them rounded to ~256 ns; the Python reader reads them exactly. MCAP log times are exact.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from functools import cache
from pathlib import Path
from typing import Any

# ----------------------------------------------------------------------------- schemas

_INT = {"type": "integer"}
_NUM = {"type": "number"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}
_NUM_ARRAY = {"type": "array", "items": _NUM}
_STAMPS = {
    "mono_ns": {**_INT, "description": "application time, CLOCK_MONOTONIC, ns"},
    "wall_ns": {**_INT, "description": "application time, CLOCK_REALTIME (Unix epoch), ns"},
}


def _object(title: str, description: str, props: Mapping[str, Any],
            required: Sequence[str] | None = None) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": dict(props),
        "required": list(props) if required is None else list(required),
        "additionalProperties": False,
    }


def _foxglove(name: str) -> dict[str, Any]:
    """An official Foxglove schema, verbatim (hil/data/foxglove/, from @foxglove/schemas)."""
    path = Path(__file__).resolve().parent.parent / "data" / "foxglove" / f"{name}.json"
    schema: dict[str, Any] = json.loads(path.read_text())
    return schema


CAN_FRAME = "hil.CanFrame"
CONTROLLER_CYCLE = "hil.ControllerCycle"
PLANT_CYCLE = "hil.PlantCycle"
JOINT_STATE = "hil.JointState"
WRENCH = "hil.Wrench"
TASK_STATE = "hil.TaskState"
EVENT = "hil.Event"
RECORDER_STATS = "hil.RecorderStats"
FOXGLOVE_LOG = "foxglove.Log"
FOXGLOVE_JOINT_STATES = "foxglove.JointStates"
FOXGLOVE_FRAME_TRANSFORM = "foxglove.FrameTransform"
FOXGLOVE_SCENE_UPDATE = "foxglove.SceneUpdate"

SCHEMAS: dict[str, dict[str, Any]] = {
    CAN_FRAME: _object(CAN_FRAME, "One CAN / CAN FD frame as seen by one process on one bus", {
        "bus": _STR,
        "direction": {**_STR, "enum": ["rx", "tx"]},
        "process": _STR,
        "can_id": {**_INT, "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_extended": _BOOL,
        "is_fd": _BOOL,
        "brs": {**_BOOL, "description": "CAN FD bit-rate switch"},
        "esi": {**_BOOL, "description": "CAN FD error state indicator"},
        "is_error": _BOOL,
        "is_remote": _BOOL,
        "dlc": {**_INT, "minimum": 0, "maximum": 64,
                "description": "python-can dlc: data length in bytes (for FD the length, not the code)"},
        "data": {"type": "array", "items": {**_INT, "minimum": 0, "maximum": 255}, "maxItems": 64},
        **_STAMPS,
        "hw_ns": {**_INT, "description": "kernel or hardware receive timestamp, ns; "
                  "absent if the transport has none"},
    }, required=["bus", "direction", "process", "can_id", "is_extended", "is_fd", "brs", "esi",
                 "is_error", "is_remote", "dlc", "data", "mono_ns", "wall_ns"]),
    CONTROLLER_CYCLE: _object(CONTROLLER_CYCLE, "One controller cycle's timing", {
        "cycle": {**_INT, "minimum": 0},
        "scheduled_wake_ns": _INT,
        "actual_wake_ns": _INT,
        "compute_ns": _INT,
        "feedback_complete_ns": {**_INT, "description": "time all feedback of this cycle had "
                                 "arrived; absent if it never did"},
        "overrun": _BOOL,
        "overrun_count": {**_INT, "minimum": 0},
        "missing_frames": {**_INT, "minimum": 0},
        "late_frames": {**_INT, "minimum": 0},
    }, required=["cycle", "scheduled_wake_ns", "actual_wake_ns", "compute_ns", "overrun",
                 "overrun_count", "missing_frames", "late_frames"]),
    PLANT_CYCLE: _object(PLANT_CYCLE, "One plant (FMU) cycle's timing", {
        "cycle": {**_INT, "minimum": -1, "description": "-1: a SYNC answered before the drives "
                  "were enabled (the FMU not stepped)"},
        "sync_arrival_ns": _INT,
        "fmu_step_ns": _INT,
    }),
    JOINT_STATE: _object(JOINT_STATE, "Joint positions (rad), velocities (rad/s), torques (N m); "
                         "field names as ROS sensor_msgs/JointState", {
                             **_STAMPS,
                             "name": {"type": "array", "items": _STR},
                             "position": _NUM_ARRAY,
                             "velocity": _NUM_ARRAY,
                             "effort": _NUM_ARRAY,
                         }),
    WRENCH: _object(WRENCH, "Force (N) and torque (N m) in frame_id; shape of ROS geometry_msgs/Wrench", {
        **_STAMPS,
        "frame_id": _STR,
        "force": _object("Vector3", "force, N", {"x": _NUM, "y": _NUM, "z": _NUM}),
        "torque": _object("Vector3", "torque, N m", {"x": _NUM, "y": _NUM, "z": _NUM}),
    }),
    TASK_STATE: _object(TASK_STATE, "Task-space state of the controller: X, X_c, X_d, F_d and "
                        "named internals (e.g. the TDE estimate)", {
                            **_STAMPS,
                            "cycle": {**_INT, "minimum": 0},
                            "X": _NUM_ARRAY,
                            "X_c": _NUM_ARRAY,
                            "X_d": _NUM_ARRAY,
                            "F_d": _NUM_ARRAY,
                            "internals": _object("internals", "named controller internals "
                                                 "(this topic's names: see the schema of the topic)", {}),
                        }),
    EVENT: _object(EVENT, "Something that happened: fault, safe stop, queue overflow, ...", {
        **_STAMPS,
        "kind": _STR,
        "level": {**_STR, "enum": ["debug", "info", "warning", "error", "fatal"]},
        "process": _STR,
        "message": _STR,
        "count": {**_INT, "minimum": 0},
    }),
    RECORDER_STATS: _object(RECORDER_STATS, "Recorder counters (cumulative since start)", {
        **_STAMPS,
        "enqueued": {**_INT, "minimum": 0},
        "written": {**_INT, "minimum": 0},
        "dropped": {**_INT, "minimum": 0, "description": "records lost to queue overflow"},
        "queue_high_water": {**_INT, "minimum": 0},
        "queue_max": {**_INT, "minimum": 1},
        "bytes_written": {**_INT, "minimum": 0},
        "flushes": {**_INT, "minimum": 0},
    }),
    # Foxglove's well-known schemas, verbatim: events are mirrored on /log so Foxglove's Log
    # panel shows them; joint states on <topic>s; the plant's tool pose and contact surface.
    FOXGLOVE_LOG: _foxglove(FOXGLOVE_LOG),
    FOXGLOVE_JOINT_STATES: _foxglove(FOXGLOVE_JOINT_STATES),
    FOXGLOVE_FRAME_TRANSFORM: _foxglove(FOXGLOVE_FRAME_TRANSFORM),
    FOXGLOVE_SCENE_UPDATE: _foxglove(FOXGLOVE_SCENE_UPDATE),
}

FOXGLOVE_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def task_state_schema(internals: Sequence[tuple[str, int]]) -> dict[str, Any]:
    """hil.TaskState with its internals named (Foxglove needs an object's properties)."""
    base = dict(SCHEMAS[TASK_STATE])
    props = dict(base["properties"])
    props["internals"] = _object("internals", "named controller internals, float vectors",
                                 {name: {**_NUM_ARRAY, "minItems": n, "maxItems": n}
                                  for name, n in internals})
    base["properties"] = props
    return base


@cache
def schema_bytes(name: str, internals: tuple[tuple[str, int], ...] | None = None) -> bytes:
    """The schema's JSON; for hil.TaskState `internals` names the topic's internal vectors."""
    schema = task_state_schema(internals) if internals is not None else SCHEMAS[name]
    return json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()


def joint_states_topic(joint_state_topic: str) -> str:
    """Where the foxglove.JointStates copy of a hil.JointState topic goes (/x/joint_state ->
    /x/joint_states): one entry per joint, so Foxglove filters by name
    (`/plant/joint_states.joints[:]{name=="j2"}.position`)."""
    return joint_state_topic + "s"


# ------------------------------------------------------------------- topics and records

def frame_topic(bus: str, direction: str, process: str) -> str:
    return f"/can/{bus}/{direction}/{process}"


TOPIC_CONTROLLER_CYCLE = "/controller/cycle"
TOPIC_PLANT_CYCLE = "/plant/cycle"
TOPIC_EVENTS = "/events"
TOPIC_LOG = "/log"
TOPIC_STATS = "/recorder/stats"


@dataclass(frozen=True, slots=True)
class ControllerCycle:
    """Timing of one controller cycle (all times CLOCK_MONOTONIC ns)."""

    cycle: int
    scheduled_wake_ns: int
    actual_wake_ns: int
    compute_ns: int
    feedback_complete_ns: int | None
    overrun: bool
    overrun_count: int
    missing_frames: int = 0
    late_frames: int = 0


@dataclass(frozen=True, slots=True)
class PlantCycle:
    """Timing of one plant cycle: SYNC arrival (CLOCK_MONOTONIC ns) and FMU step duration."""

    cycle: int
    sync_arrival_ns: int
    fmu_step_ns: int


@dataclass(frozen=True, slots=True)
class JointState:
    mono_ns: int
    wall_ns: int
    name: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Wrench:
    mono_ns: int
    wall_ns: int
    frame_id: str
    wrench: tuple[float, float, float, float, float, float]  # (fx, fy, fz, mx, my, mz)


@dataclass(frozen=True, slots=True)
class TaskState:
    mono_ns: int
    wall_ns: int
    cycle: int
    X: tuple[float, ...]
    X_c: tuple[float, ...]
    X_d: tuple[float, ...]
    F_d: tuple[float, ...]
    internals: Mapping[str, tuple[float, ...]] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Event:
    mono_ns: int
    wall_ns: int
    kind: str  # "fault", "safe_stop", "queue_overflow", ...
    level: str  # debug / info / warning / error / fatal
    process: str
    message: str
    count: int = 1


@dataclass(frozen=True, slots=True)
class RecorderStats:
    mono_ns: int
    wall_ns: int
    enqueued: int
    written: int
    dropped: int
    queue_high_water: int
    queue_max: int
    bytes_written: int
    flushes: int


# ------------------------------------------------------------------------------ encoders

_DUMPS = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def encode_json(obj: Mapping[str, Any]) -> bytes:
    """Compact JSON; NaN/inf are refused (JSON has none), so a NaN cannot slip in silently."""
    return _DUMPS(obj).encode()


def frame_prefix(bus: str, direction: str, process: str) -> bytes:
    """The constant head of every frame record of one channel."""
    return encode_json({"bus": bus, "direction": direction, "process": process})[:-1] + b","


_B = (b"false", b"true")
# The six flags as one JSON fragment per combination, indexed by `frame_flag_bits`.
FRAME_FLAGS = tuple(
    b'"is_extended":%s,"is_fd":%s,"brs":%s,"esi":%s,"is_error":%s,"is_remote":%s,'
    % tuple(_B[(k >> j) & 1] for j in range(6))
    for k in range(64)
)
# One template per payload length 0..64: a single %-format call fills the whole record.
FRAME_TEMPLATES = tuple(
    b'%s"can_id":%d,%s"dlc":%d,"data":[' + b",".join([b"%d"] * n)
    + b'],"mono_ns":%d,"wall_ns":%d%s}'
    for n in range(65)
)


def hw_field(hw_ns: int | None) -> bytes:
    """The optional `"hw_ns"` member (absent when the transport gives no timestamp)."""
    return b"" if hw_ns is None else b',"hw_ns":%d' % hw_ns


def frame_flag_bits(is_extended: bool, is_fd: bool, brs: bool, esi: bool, is_error: bool,
                    is_remote: bool) -> int:
    return is_extended | is_fd << 1 | brs << 2 | esi << 3 | is_error << 4 | is_remote << 5


def encode_frame(prefix: bytes, can_id: int, is_extended: bool, is_fd: bool, brs: bool, esi: bool,
                 is_error: bool, is_remote: bool, dlc: int, data: bytes | bytearray,
                 mono_ns: int, wall_ns: int, hw_ns: int | None) -> bytes:
    """One hil.CanFrame record (the recorder inlines the same expression)."""
    flags = FRAME_FLAGS[frame_flag_bits(is_extended, is_fd, brs, esi, is_error, is_remote)]
    return FRAME_TEMPLATES[len(data)] % (prefix, can_id, flags, dlc, *data, mono_ns, wall_ns,
                                         hw_field(hw_ns))


def encode_dataclass(obj: Any) -> bytes:
    """The dataclass as JSON; a None member is left out (the schemas make those optional)."""
    return encode_json({k: v for k, v in asdict(obj).items() if v is not None})


def _stamp(wall_ns: int) -> dict[str, int]:
    sec, nsec = divmod(wall_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def encode_foxglove_joint_states(js: JointState) -> bytes:
    return encode_json({"timestamp": _stamp(js.wall_ns), "joints": [
        {"name": n, "position": p, "velocity": v, "effort": e}
        for n, p, v, e in zip(js.name, js.position, js.velocity, js.effort, strict=True)]})


def encode_frame_transform(wall_ns: int, parent: str, child: str, translation: Sequence[float],
                           rotation_xyzw: Sequence[float]) -> bytes:
    x, y, z = translation
    qx, qy, qz, qw = rotation_xyzw
    return encode_json({"timestamp": _stamp(wall_ns), "parent_frame_id": parent,
                        "child_frame_id": child, "translation": {"x": x, "y": y, "z": z},
                        "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}})


def _quat_z_to(n: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) turning +z onto the unit vector n."""
    nx, ny, nz = n
    if nz < -1.0 + 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    # half-way vector between z and n: q = (z x n, 1 + z.n), normalised
    x, y, z, w = -ny, nx, 0.0, 1.0 + nz
    s = (x * x + y * y + z * z + w * w) ** 0.5
    return (x / s, y / s, z / s, w / s)


def surface_scene_update(wall_ns: int, normal: Sequence[float], side: float, surface_pos_m: float,
                         near_m: Sequence[float], stiffness_n_m: float, damping_n_s_m: float,
                         *, size_m: float = 0.4, thickness_m: float = 0.01) -> dict[str, Any]:
    """foxglove.SceneUpdate with the contact surface as a thin cube in "world": its face on
    the plane n.p = surface_pos_m, the cube on the material side, centred under `near_m`
    (the tool position) so it is in view whatever the scenario."""
    n = [float(v) for v in normal]
    along = sum(a * b for a, b in zip(n, near_m, strict=True))
    centre = [p - a * along + a * (surface_pos_m + side * thickness_m / 2) for p, a in zip(near_m, n, strict=True)]
    qx, qy, qz, qw = _quat_z_to(n)
    zero = {"sec": 0, "nsec": 0}
    entity = {
        "timestamp": _stamp(wall_ns), "frame_id": "world", "id": "contact_surface",
        "lifetime": zero, "frame_locked": False,
        "metadata": [{"key": "stiffness_n_m", "value": f"{stiffness_n_m:g}"},
                     {"key": "damping_n_s_m", "value": f"{damping_n_s_m:g}"},
                     {"key": "surface_pos_m", "value": f"{surface_pos_m:.6g}"}],
        "arrows": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "texts": [],
        "models": [],
        "cubes": [{"pose": {"position": dict(zip("xyz", centre, strict=True)),
                            "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}},
                   "size": {"x": size_m, "y": size_m, "z": thickness_m},
                   "color": {"r": 0.45, "g": 0.55, "b": 0.7, "a": 0.6}}],
    }
    return {"deletions": [], "entities": [entity]}


def encode_joint_state(js: JointState) -> bytes:
    return encode_json({"mono_ns": js.mono_ns, "wall_ns": js.wall_ns, "name": list(js.name),
                        "position": list(js.position), "velocity": list(js.velocity),
                        "effort": list(js.effort)})


def encode_wrench(w: Wrench) -> bytes:
    f = w.wrench
    return encode_json({"mono_ns": w.mono_ns, "wall_ns": w.wall_ns, "frame_id": w.frame_id,
                        "force": {"x": f[0], "y": f[1], "z": f[2]},
                        "torque": {"x": f[3], "y": f[4], "z": f[5]}})


def encode_task_state(t: TaskState) -> bytes:
    return encode_json({"mono_ns": t.mono_ns, "wall_ns": t.wall_ns, "cycle": t.cycle,
                        "X": list(t.X), "X_c": list(t.X_c), "X_d": list(t.X_d), "F_d": list(t.F_d),
                        "internals": {k: list(v) for k, v in t.internals.items()}})


def encode_foxglove_log(ev: Event) -> bytes:
    return encode_json({"timestamp": _stamp(ev.wall_ns), "level": FOXGLOVE_LEVEL[ev.level],
                        "message": f"{ev.kind}: {ev.message}" + (f" (x{ev.count})" if ev.count != 1 else ""),
                        "name": ev.process, "file": "", "line": 0})


# ------------------------------------------------------------------------------ decoders

def _from_dict(cls: Any, d: Mapping[str, Any]) -> Any:
    return cls(**{f.name: d[f.name] for f in fields(cls) if f.name in d})


def decode_record(schema_name: str, d: Mapping[str, Any]) -> Any:
    """A JSON object of schema `schema_name` as its dataclass (frames are handled by the reader)."""
    if schema_name == CONTROLLER_CYCLE:
        return _from_dict(ControllerCycle, {"feedback_complete_ns": None, **d})
    if schema_name == PLANT_CYCLE:
        return _from_dict(PlantCycle, d)
    if schema_name == JOINT_STATE:
        return JointState(d["mono_ns"], d["wall_ns"], tuple(d["name"]), tuple(d["position"]),
                          tuple(d["velocity"]), tuple(d["effort"]))
    if schema_name == WRENCH:
        f, t = d["force"], d["torque"]
        return Wrench(d["mono_ns"], d["wall_ns"], d["frame_id"],
                      (f["x"], f["y"], f["z"], t["x"], t["y"], t["z"]))
    if schema_name == TASK_STATE:
        return TaskState(d["mono_ns"], d["wall_ns"], d["cycle"], tuple(d["X"]), tuple(d["X_c"]),
                         tuple(d["X_d"]), tuple(d["F_d"]),
                         {k: tuple(v) for k, v in d["internals"].items()})
    if schema_name == EVENT:
        return _from_dict(Event, d)
    if schema_name == RECORDER_STATS:
        return _from_dict(RecorderStats, d)
    return dict(d)
