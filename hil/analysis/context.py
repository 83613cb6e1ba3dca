"""What a recording says about its run: process, scenario, layout, period, controller kind.

Everything comes from the recording's metadata (`hil.apps._common.open_recorder` writes
"scenario" with the Scenario as JSON and "run" with process, layout, transport, overrides,
period), so a report or replay needs no other file. The scenario is rebuilt through
`hil.scenario.scenario_from_dict`, which re-derives the fields the loader computes and
re-checks every value, and takes further `--set` overrides (a replay with changed gains).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError, RecordingError
from hil.fieldbus.layout import Layout, load_layout
from hil.recording.reader import Recording
from hil.scenario import Scenario, scenario_from_dict

# Fields of ControllerConfig the scenario loader derives (hil.scenario._DERIVED): the JSON
# of a built Scenario carries them, a scenario dict must not.
_DERIVED_CONTROLLER = ("f_d_w", "ref_offset_m", "ref_rate_m_s", "ref_amp_m", "ref_omega_rad_s")


@dataclass(frozen=True)
class RunInfo:
    process: str  # "controller", "plant", or "" when the metadata does not say
    scenario: Scenario | None
    scenario_name: str
    layout: Layout | None
    layout_name: str
    transport: str
    period_ns: int | None
    controller: str | None  # the control law kind, if the recording names it
    mode: str | None  # "lockstep" | "realtime", if the recording says
    overrides: tuple[str, ...]


def scenario_dict(scenario_json: str) -> dict[str, Any]:
    """The scenario JSON of a recording as a dict `scenario_from_dict` accepts."""
    try:
        data = json.loads(scenario_json)
    except json.JSONDecodeError as exc:
        raise RecordingError(f"recording metadata 'scenario.json' is not JSON: {exc}") from exc
    ctrl = data.get("controller")
    if isinstance(ctrl, dict):
        for key in _DERIVED_CONTROLLER:
            ctrl.pop(key, None)
    return data


def scenario_of(metadata: Mapping[str, Mapping[str, str]],
                overrides: Sequence[tuple[str, str]] = ()) -> Scenario | None:
    """The recorded scenario (None if the recording has none), with extra overrides applied."""
    md = metadata.get("scenario", {})
    if "json" not in md:
        if overrides:
            raise ConfigError("the recording has no scenario metadata to apply --set overrides to")
        return None
    return scenario_from_dict(scenario_dict(md["json"]), overrides)


def run_info(rec: Recording, overrides: Sequence[tuple[str, str]] = ()) -> RunInfo:
    run = rec.metadata.get("run", {})
    scenario = scenario_of(rec.metadata, overrides)
    layout_name = run.get("layout", "")
    layout: Layout | None = None
    if layout_name:
        try:
            layout = load_layout(layout_name, check=False)
        except ConfigError:
            layout = None  # a layout file this checkout does not ship: report without it
    period: int | None = None
    if run.get("period_ns"):
        period = int(run["period_ns"])
    elif scenario is not None:
        period = round(scenario.scenario.period_s * 1e9)
    elif layout is not None:
        period = layout.period_ns
    try:
        ov = tuple(json.loads(run.get("overrides", "[]")))
    except json.JSONDecodeError:
        ov = ()
    return RunInfo(
        process=run.get("process", ""),
        scenario=scenario,
        scenario_name=rec.metadata.get("scenario", {}).get("name", ""),
        layout=layout,
        layout_name=layout_name,
        transport=run.get("transport", ""),
        period_ns=period,
        controller=run.get("controller") or None,
        mode=run.get("mode") or None,
        overrides=ov,
    )
