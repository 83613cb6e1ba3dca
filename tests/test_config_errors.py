"""Bad configuration stops a run before anything starts, with one message naming the field.

Each case goes through `hil run` (the user's entry point) and must come back with exit
code 2, a message that names the offending field or file and says what to do, and no
recording written (nothing started).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from hil.apps import run as run_app
from hil.fieldbus.layout import LAYOUT_DIR


def _outcome(tmp_path: Path, *argv: str) -> run_app.RunOutcome:
    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    args = p.parse_args(["plane_4_1", "--transport", "virtual", "--out", str(tmp_path / "out"), *argv])
    return run_app.execute(args)


def _clashing_layout(tmp_path: Path) -> Path:
    text = (LAYOUT_DIR / "classical_3bus.toml").read_text().replace("node_ids = [3, 4]", "node_ids = [2, 4]")
    path = tmp_path / "clash.toml"
    path.write_text(text)
    return path


def _fmu_without_variables(tmp_path: Path) -> Path:
    path = tmp_path / "empty.fmu"
    md = ('<?xml version="1.0" encoding="UTF-8"?>\n'
          '<fmiModelDescription fmiVersion="2.0" modelName="empty" guid="{00000000-0000-0000-0000-000000000000}">'
          '<CoSimulation modelIdentifier="empty"/><ModelVariables>'
          '<ScalarVariable name="x" valueReference="0" causality="output" variability="continuous">'
          '<Real/></ScalarVariable></ModelVariables><ModelStructure><Outputs><Unknown index="1"/></Outputs>'
          '</ModelStructure></fmiModelDescription>')
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("modelDescription.xml", md)
    return path


CASES = [
    ("unknown key", ("--set", "scenario.bogus=1"), "scenario.bogus"),
    ("wrong type", ("--set", "scenario.duration_s=abc"), "duration_s"),
    ("negative period", ("--set", "scenario.period_s=-0.001"), "period_s"),
    ("bus over 100 %", ("--layout", "classical_3bus_vel"), "load"),
    ("missing FMU", ("--fmu", "/nonexistent/arm.fmu"), "build-fmu"),
    ("bad safety value", ("--set", "safety.max_contact_force_n=-5"), "safety.max_contact_force_n"),
    ("ideal sensors on a bus", ("--set", "sensors.ft.ideal=true"), "ideal"),
]


@pytest.mark.parametrize(("what", "argv", "needle"), CASES, ids=[c[0] for c in CASES])
def test_bad_config_is_refused_before_start(tmp_path: Path, what: str, argv: tuple[str, ...],
                                            needle: str) -> None:
    outcome = _outcome(tmp_path, *argv)
    assert outcome.returncode == 2, (what, outcome.message)
    assert needle in outcome.message, (what, outcome.message)
    assert not list((tmp_path / "out").glob("*.mcap")), "a refused run must not start recording"


def test_node_id_clash_is_refused(tmp_path: Path) -> None:
    outcome = _outcome(tmp_path, "--layout", str(_clashing_layout(tmp_path)))
    assert outcome.returncode == 2
    assert "node 2" in outcome.message


@pytest.mark.fmu
def test_fmu_with_the_wrong_variables_is_refused(tmp_path: Path) -> None:
    outcome = _outcome(tmp_path, "--fmu", str(_fmu_without_variables(tmp_path)))
    assert outcome.returncode == 2
    assert "required variable" in outcome.message and "tau_1" in outcome.message


def test_cli_exit_code_and_one_line_message(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "plane_4_1", "--transport", "virtual",
                        "--set", "environment.material_side=3", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "material_side" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("flag", ["--boot-timeout", "--sdo-timeout", "--feedback-timeout"])
def test_controller_timeouts_must_be_positive(flag: str) -> None:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "control", "plane_4_1", "--transport", "virtual",
                        flag, "0"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert f"{flag} 0: must be > 0 s" in r.stderr and "Traceback" not in r.stderr
