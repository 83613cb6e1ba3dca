"""Every schema a recording carries is one Foxglove's own parser accepts, and every message
is valid against its own schema.

The parser is the real one: mcap-support's `parseJsonSchema` as shipped in the
@foxglove/studio-base npm bundle, run in node by tools/foxglove_schema_check.js; the
official @foxglove/schemas are the control set (all accepted), and the schema faults
Foxglove refuses are checked to be refused (so the check can fail). tools/run installs
both packages into $venv/share/hil-foxglove; in CI (CI=true) their absence is a failure.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.reader import make_reader
from recording_samples import T0_WALL, sample_frames

from hil.recording import Recorder
from hil.recording import schemas as S

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "foxglove_schema_check.js"
FOXGLOVE_DIR = Path(os.environ.get("HIL_FOXGLOVE_DIR", Path(sys.prefix) / "share" / "hil-foxglove"))


def _need_parser() -> None:
    ok = shutil.which("node") and (FOXGLOVE_DIR / "studio-base" / "parser-bundle.js").is_file()
    if not ok:
        msg = (f"Foxglove's parser is not installed in {FOXGLOVE_DIR} (or node is missing): "
               "`tools/run test` installs it (ensure_foxglove_parser)")
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)


def foxglove_parse(cases: list[dict[str, Any]] | None = None, *, official: bool = False
                   ) -> dict[str, dict[str, Any]]:
    """name -> {ok, error, datatypes, messages} from Foxglove's parseJsonSchema."""
    _need_parser()
    payload = {"official": True} if official else {"cases": cases}
    out = subprocess.run(["node", str(SCRIPT), str(FOXGLOVE_DIR)], input=json.dumps(payload),
                         capture_output=True, text=True, timeout=120, check=True)
    return {r["name"]: r for r in json.loads(out.stdout)}


def test_official_foxglove_schemas_are_accepted() -> None:
    """The control set: Foxglove's parser takes every official JSON schema."""
    got = foxglove_parse(official=True)
    assert len(got) >= 40
    assert {k: r["error"] for k, r in got.items() if not r["ok"]} == {}
    joints = got["foxglove.JointStates"]["datatypes"]
    assert joints["foxglove.JointStates.joints"] == ["name", "position", "velocity", "acceleration", "effort"]


def test_the_parser_refuses_what_foxglove_refuses() -> None:
    """The faults the recordings had: each one is refused, so this check can fail."""
    def obj(props: dict[str, Any]) -> dict[str, Any]:
        return {"type": "object", "properties": props}

    got = foxglove_parse([
        {"name": "enum_without_type", "schema": obj({"d": {"enum": ["rx", "tx"]}})},
        {"name": "nullable", "schema": obj({"t": {"type": ["integer", "null"]}})},
        {"name": "object_without_properties",
         "schema": obj({"i": {"type": "object", "additionalProperties": {"type": "number"}}})},
        {"name": "log_with_enum", "schema": obj({"level": {"title": "foxglove.LogLevel",
                                                           "enum": [0, 1, 2]}})},
        {"name": "fine", "schema": obj({"d": {"type": "string", "enum": ["rx", "tx"]}})},
    ])
    assert {k: r["ok"] for k, r in got.items()} == {
        "enum_without_type": False, "nullable": False, "object_without_properties": False,
        "log_with_enum": False, "fine": True}
    assert "Unsupported type" in got["nullable"]["error"]


def test_vendored_well_known_schemas_are_verbatim() -> None:
    _need_parser()
    src = FOXGLOVE_DIR / "schemas" / "dist" / "jsonschema" / "index.js"
    names = [S.FOXGLOVE_LOG, S.FOXGLOVE_JOINT_STATES, S.FOXGLOVE_FRAME_TRANSFORM, S.FOXGLOVE_SCENE_UPDATE]
    js = ("const s = require(process.argv[1]); const out = {};"
          "for (const v of Object.values(s)) out[v.title] = v;"
          "process.stdout.write(JSON.stringify(out));")
    official = json.loads(subprocess.run(["node", "-e", js, str(src)], capture_output=True, text=True,
                                         timeout=60, check=True).stdout)
    for name in names:
        assert S.SCHEMAS[name] == official[name], name


def test_every_schema_of_ours_is_accepted() -> None:
    cases = [{"name": k, "schema": v} for k, v in S.SCHEMAS.items()]
    cases.append({"name": "task_state_with_internals",
                  "schema": S.task_state_schema((("tde", 6), ("e", 3)))})
    got = foxglove_parse(cases)
    assert {k: r["error"] for k, r in got.items() if not r["ok"]} == {}
    assert got["task_state_with_internals"]["datatypes"]["task_state_with_internals.internals"] == ["tde", "e"]
    for sch in [*S.SCHEMAS.values(), S.task_state_schema((("tde", 6),))]:
        jsonschema.Draft202012Validator.check_schema(sch)


def check_recording(path: Path) -> dict[str, int]:
    """Every channel of `path`: Foxglove's parser accepts its schema and post-processes its
    messages (up to 50 each), and jsonschema validates every message. topic -> messages."""
    per_topic: dict[str, list[dict[str, Any]]] = defaultdict(list)
    schemas: dict[str, dict[str, Any]] = {}
    counts: dict[str, int] = defaultdict(int)
    validators: dict[str, Any] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            assert channel.message_encoding == "json"
            d = json.loads(message.data)
            if channel.topic not in validators:
                schemas[channel.topic] = json.loads(schema.data)
                validators[channel.topic] = jsonschema.Draft202012Validator(schemas[channel.topic])
            errors = [e.message for e in validators[channel.topic].iter_errors(d)]
            assert not errors, f"{path.name} {channel.topic} message {counts[channel.topic]}: {errors[:3]}"
            counts[channel.topic] += 1
            if len(per_topic[channel.topic]) < 50:
                per_topic[channel.topic].append(d)
    got = foxglove_parse([{"name": t, "schema": schemas[t], "messages": per_topic[t]} for t in schemas])
    assert {t: r["error"] for t, r in got.items() if not r["ok"]} == {}
    assert all(got[t]["messages"] == len(per_topic[t]) for t in schemas)
    return dict(counts)


def test_every_channel_of_a_recording_with_every_record_kind(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    with Recorder(path) as rec:
        ch = rec.frame_channel("can0", "rx", "controller")
        for i, m in enumerate(sample_frames()):
            rec.frame(ch, m, 1000 + i, T0_WALL + i, hw_ns=None if i % 2 else T0_WALL + i - 5)
        rec.controller_cycle(S.ControllerCycle(0, 100, 110, 40, None, False, 0, 3, 0), T0_WALL)
        rec.controller_cycle(S.ControllerCycle(1, 200, 210, 40, 250, False, 0, 0, 0), T0_WALL + 1)
        rec.plant_cycle(S.PlantCycle(-1, 105, 0), T0_WALL)  # before the drives are enabled
        rec.plant_cycle(S.PlantCycle(0, 205, 9000), T0_WALL + 1)
        rec.joint_state(S.JointState(1, T0_WALL, ("j1", "j2"), (0.1, 0.2), (0.0, -1.5), (3.0, 4.0)),
                        topic="/plant/joint_state")
        rec.wrench(S.Wrench(1, T0_WALL, "world", (1.0, 2.0, -3.5, 0.1, 0.2, 0.3)), topic="/plant/wrench_true")
        rec.frame_transform("/plant/tf", 1, T0_WALL, "world", "tool", (0.5, -0.13, 0.2), (0.0, 0.0, 0.0, 1.0))
        rec.generic("/plant/surface", S.FOXGLOVE_SCENE_UPDATE, S.surface_scene_update(
            T0_WALL, (0.0, 1.0, 0.0), -1, -0.13, (0.5, -0.13, 0.2), 5000.0, 10.0), T0_WALL)
        rec.task_state(S.TaskState(1, T0_WALL, 0, (0.0,) * 6, (0.0,) * 6, (0.0,) * 6, (0.0,) * 6,
                                   {"tde": (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)}))
        rec.event("safe_stop", "watchdog", level="error", process="controller")
    counts = check_recording(path)
    assert set(counts) == {"/can/can0/rx/controller", "/controller/cycle", "/plant/cycle",
                           "/plant/joint_state", "/plant/joint_states", "/plant/wrench_true",
                           "/plant/tf", "/plant/surface", "/controller/task_state", "/events", "/log",
                           "/recorder/stats"}
    from hil.recording import open_recording
    r = open_recording(path)
    assert [f.hw_ns for f in r.iter_frames()][:2] == [T0_WALL - 5, None]
    assert [c.feedback_complete_ns for c in r.controller_cycles()] == [None, 250]
    with open(path, "rb") as f:
        (_, _, mjs), = make_reader(f).iter_messages(topics=["/plant/joint_states"])
    assert json.loads(mjs.data)["joints"][1] == {"name": "j2", "position": 0.2, "velocity": -1.5, "effort": 4.0}


def test_a_message_against_its_schema_can_fail() -> None:
    """The message check is a real one: a frame with hw_ns null (the old encoding) or a
    plant cycle below -1 is refused."""
    frame = json.loads(S.encode_frame(S.frame_prefix("b", "rx", "p"), 1, False, False, False, False,
                                      False, False, 0, b"", 1, 2, None))
    assert "hw_ns" not in frame
    jsonschema.validate(frame, S.SCHEMAS[S.CAN_FRAME])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**frame, "hw_ns": None}, S.SCHEMAS[S.CAN_FRAME])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"cycle": -2, "sync_arrival_ns": 0, "fmu_step_ns": 0}, S.SCHEMAS[S.PLANT_CYCLE])


@pytest.mark.slow
@pytest.mark.fmu
def test_every_channel_of_a_hil_run_controller_and_plant(tmp_path: Path, arm_fmu_path: Path) -> None:
    """The two recordings of a real run (the demo's, shortened): both pass, with the
    well-known channels present."""
    from hil.apps import run as run_app

    _need_parser()
    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    args = p.parse_args(["plane_4_1", "--set", "scenario.duration_s=0.3", "--out", str(tmp_path)])
    assert run_app.execute(args).returncode == 0
    ctrl = check_recording(tmp_path / "controller.mcap")
    plant = check_recording(tmp_path / "plant.mcap")
    assert {"/controller/joint_states", "/controller/wrench_measured", "/controller/task_state",
            "/controller/cycle"} <= set(ctrl)
    assert {"/plant/joint_states", "/plant/wrench_true", "/plant/tf", "/plant/surface",
            "/plant/cycle"} <= set(plant)
    assert plant["/plant/tf"] == plant["/plant/joint_state"] >= 290
    assert 3 <= plant["/plant/surface"] <= 5  # every 100 cycles
