"""Run options (hil/options.py): one typed frozen config, its flags defined once and shared
by `hil run`, `hil control`, `hil plant`, `hil demo` and `hil scan`, one validator, and no
flag that is accepted and then ignored."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from hil.apps import control as control_app
from hil.apps import demo as demo_app
from hil.apps import plant as plant_app
from hil.apps import run as run_app
from hil.apps import scan as scan_app
from hil.errors import ConfigError
from hil.options import FLAGS, SCAN_DEFAULTS, RunOptions


def _parser(app: object) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    app.add_arguments(p)  # type: ignore[attr-defined]
    return p


def _option_actions(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in p._actions if a.dest in FLAGS}


def test_every_field_has_one_flag_and_the_apps_share_it() -> None:
    assert set(FLAGS) == {f.name for f in dataclasses.fields(RunOptions)}
    parsers = {name: _parser(app) for name, app in
               (("run", run_app), ("control", control_app), ("plant", plant_app), ("demo", demo_app),
                ("scan", scan_app))}
    seen: dict[str, tuple[object, str | None]] = {}
    for name, p in parsers.items():
        for dest, action in _option_actions(p).items():
            # Same flag, default and help wherever the option appears (hil scan's
            # SCAN_DEFAULTS aside: its own default, the same help up to "(default ...)").
            assert action.option_strings == [FLAGS[dest].flag], (name, dest)
            key = (action.default, action.help)
            if name == "scan" and dest in SCAN_DEFAULTS:
                assert action.default == SCAN_DEFAULTS[dest], dest
                assert action.help == f"{FLAGS[dest].help} (default {SCAN_DEFAULTS[dest]})", dest
                continue
            seen.setdefault(dest, key)
            assert seen[dest] == key, (name, dest)
    control = set(_option_actions(parsers["control"]))
    plant = set(_option_actions(parsers["plant"]))
    assert {"mode", "feedback_timeout_s", "watchdog_cycles", "fifo_priority"} <= control - plant
    assert {"bus_timing", "idle_timeout_s", "fmu"} <= plant - control
    assert set(_option_actions(parsers["run"])) == set(FLAGS) - {"cpu"}  # hil run places with --cpus
    assert set(_option_actions(parsers["scan"])) == {"heartbeat_ms", "consumer_heartbeat_ms", "sdo_timeout_s"}
    assert set(SCAN_DEFAULTS) <= set(_option_actions(parsers["scan"]))


def test_no_app_defines_an_option_flag_of_its_own() -> None:
    """Every app's flag spelled like a run option is the shared one (dest = the field),
    not a second definition with another dest, default or help (`hil run`'s hidden
    `refused_*` flags, which only refuse a per-process flag with what to use, aside)."""
    flags = {spec.flag: name for name, spec in FLAGS.items()}
    for app in (run_app, control_app, plant_app, demo_app, scan_app):
        for action in _parser(app)._actions:
            for opt in action.option_strings:
                if opt in flags and not action.dest.startswith("refused_"):
                    assert action.dest == flags[opt], (app.__name__, opt, action.dest)


def test_one_validator_names_the_flag() -> None:
    with pytest.raises(ConfigError, match="--boot-timeout 0: must be > 0 s"):
        RunOptions(boot_timeout_s=0)
    with pytest.raises(ConfigError, match="--watchdog-cycles 0"):
        RunOptions(mode="realtime", watchdog_cycles=0)
    with pytest.raises(ConfigError, match="--fifo 120"):
        RunOptions(mode="realtime", fifo_priority=120)


@pytest.mark.parametrize("field, value", [("fifo_priority", 50), ("mlockall", True), ("watchdog_cycles", 5)])
def test_real_time_options_in_lock_step_are_refused_not_ignored(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match="applies to --mode realtime only"):
        RunOptions(**{field: value})  # type: ignore[arg-type]
    RunOptions(mode="realtime", **{field: value})  # type: ignore[arg-type]


@pytest.mark.parametrize("flag, use", [("--record", "--out"), ("--cpu", "--cpus")])
def test_hil_run_refuses_per_process_flags_with_what_to_use(flag: str, use: str) -> None:
    args = _parser(run_app).parse_args(["plane_4_1", flag, "1" if flag == "--cpu" else "x.mcap"])
    with pytest.raises(ConfigError, match=use):
        run_app.options_of(args)


def test_virtual_transport_refuses_process_placement(tmp_path: object) -> None:
    args = _parser(run_app).parse_args(["plane_4_1", "--transport", "virtual", "--mode", "realtime",
                                        "--fifo", "50", "--no-record", "--out", str(tmp_path)])
    outcome = run_app.execute(args)
    assert outcome.returncode == 2 and "--fifo" in outcome.message and "virtual" in outcome.message


def test_hil_run_hands_each_process_its_options() -> None:
    opts = RunOptions(mode="realtime", watchdog_cycles=7, heartbeat_ms=20, bus_timing="model",
                      idle_timeout_s=3.0, gc="default")
    ctrl, plant = opts.to_argv("control"), opts.to_argv("plant")
    assert ctrl == ["--mode", "realtime", "--watchdog-cycles", "7", "--heartbeat-ms", "20", "--gc", "default"]
    assert plant == ["--bus-timing", "model", "--idle-timeout", "3.0", "--gc", "default"]
    # What a process parses back is what the supervisor had.
    back_c = RunOptions.from_args(_parser(control_app).parse_args(["plane_4_1", *ctrl]))
    back_p = RunOptions.from_args(_parser(plant_app).parse_args(["plane_4_1", *plant]))
    assert (back_c.mode, back_c.watchdog_cycles, back_c.heartbeat_ms, back_c.gc) == ("realtime", 7, 20, "default")
    assert (back_p.bus_timing, back_p.idle_timeout_s, back_p.gc) == ("model", 3.0, "default")


@pytest.mark.parametrize("argv, flag", [(["--transport", "zenoh", "--channels", "can0=vcan0"], "--channels"),
                                        (["--transport", "virtual", "--zenoh-transport", "universal"],
                                         "--zenoh-transport")])
def test_a_transport_flag_for_another_transport_is_refused(argv: list[str], flag: str) -> None:
    from hil.apps._common import transport_of

    args = _parser(control_app).parse_args(["plane_4_1", *argv])
    with pytest.raises(ConfigError, match=f"{flag}: not for --transport"):
        transport_of(args)
