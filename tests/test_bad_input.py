"""A bad-input corpus: bad scenarios, layouts, fault plans, flags and damaged recordings.

Every case goes through the `hil` entry point (`hil.cli.main`, in this process so the
corpus stays fast) and must come back with exit code 2, one line naming the field, the
flag or the byte offset, no traceback, and nothing started or written: `subprocess.Popen`
is replaced by a trap for the whole test, and the output folder must stay absent.
"""

from __future__ import annotations

import struct
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from hil import cli
from hil.fieldbus.layout import LAYOUT_DIR
from hil.scenario import SCENARIO_DIR

SCENARIO_TEXT = (SCENARIO_DIR / "plane_4_1.toml").read_text()
LAYOUT_TEXT = (LAYOUT_DIR / "canfd_1bus.toml").read_text()
RULE = '[faults]\n[[faults.rule]]\nkind = "drop"\nprocess = "plant"\n'

Files = dict[str, bytes | str]


def _write(d: Path, files: Files) -> None:
    for name, content in files.items():
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)


# (id, files to write into tmp, argv after `hil` ({d}: the tmp folder), text the message names)
CASES: list[tuple[str, Files, list[str], str]] = [
    # --- scenarios ---------------------------------------------------------------------
    ("scenario not UTF-8", {"s.toml": b'[scenario]\nname = "caf\xe9"\n'},
     ["run", "{d}/s.toml"], "not UTF-8 text (byte offset 22"),
    ("scenario invalid TOML", {"s.toml": "[scenario\nname = 1\n"}, ["run", "{d}/s.toml"], "not valid TOML"),
    ("scenario unknown table", {"s.toml": SCENARIO_TEXT + "\n[bogus]\nx = 1\n"},
     ["run", "{d}/s.toml"], "unknown key 'bogus'"),
    ("period_s=1e-300", {}, ["run", "plane_4_1", "--set", "scenario.period_s=1e-300"], "MIN_PERIOD_S"),
    ("duration_s=1e12", {}, ["run", "plane_4_1", "--set", "scenario.duration_s=1e12"], "MAX_DURATION_S"),
    ("too many cycles", {}, ["run", "plane_4_1", "--set", "scenario.duration_s=3000"], "MAX_CYCLES"),
    ("duration_s=nan", {}, ["run", "plane_4_1", "--set", "scenario.duration_s=nan"],
     "scenario.duration_s must be finite"),
    ("period_s=inf", {}, ["run", "plane_4_1", "--set", "scenario.period_s=inf"],
     "scenario.period_s must be finite"),
    ("sensors.ft.seed=-1", {}, ["run", "plane_4_1", "--set", "sensors.ft.seed=-1"], "sensors.ft.seed = -1"),
    ("unknown scenario key", {}, ["run", "plane_4_1", "--set", "scenario.bogus=1"], "scenario.bogus"),
    ("wrong type", {}, ["run", "plane_4_1", "--set", "controller.alpha1=fast"], "controller.alpha1"),
    ("material_side=3", {}, ["run", "plane_4_1", "--set", "environment.material_side=3"], "material_side"),
    ("watchdog_cycles=0", {}, ["run", "plane_4_1", "--set", "safety.watchdog_cycles=0"],
     "safety.watchdog_cycles"),
    ("no such scenario", {}, ["run", "plane_9_9"], "no shipped scenario of that name"),
    ("malformed --set", {}, ["run", "plane_4_1", "--set", "alpha1"], "section.key=value"),
    ("ideal sensors on a bus", {}, ["run", "plane_4_1", "--set", "sensors.ft.ideal=true"], "ideal"),
    ("scenario fault rule without process",
     {"s.toml": SCENARIO_TEXT + '\n[faults]\n[[faults.rule]]\nkind = "drop"\n'},
     ["run", "{d}/s.toml"], "faults.rule[0].process: missing"),
    ("scenario fault rule bad kind",
     {"s.toml": SCENARIO_TEXT + '\n[faults]\n[[faults.rule]]\nkind = "explode"\n'},
     ["run", "{d}/s.toml"], "faults.rule[0].kind"),
    # --- layouts ---------------------------------------------------------------------------
    ("unknown --layout", {}, ["run", "plane_4_1", "--layout", "no_such_layout"], "no_such_layout"),
    ("garbage --layout", {}, ["run", "plane_4_1", "--layout", "../../etc/passwd"], "not found"),
    ("layout not UTF-8", {"l.toml": b"name = \"\xff\"\n"}, ["run", "plane_4_1", "--layout", "{d}/l.toml"],
     "byte offset 8"),
    ("layout invalid TOML", {"l.toml": "name = \n"}, ["run", "plane_4_1", "--layout", "{d}/l.toml"],
     "not valid TOML"),
    ("layout unknown key", {"l.toml": LAYOUT_TEXT.replace("fd = true", "fd = true\nbogus = 1")},
     ["run", "plane_4_1", "--layout", "{d}/l.toml"], "bus[0].bogus"),
    ("layout without period", {"l.toml": LAYOUT_TEXT.replace("period_us = 1000\n", "")},
     ["run", "plane_4_1", "--layout", "{d}/l.toml"], "period_us: missing"),
    ("layout period 0", {"l.toml": LAYOUT_TEXT.replace("period_us = 1000", "period_us = 0")},
     ["run", "plane_4_1", "--layout", "{d}/l.toml"], "period_us = 0"),
    ("layout wrong type", {"l.toml": LAYOUT_TEXT.replace("fd = true", 'fd = "yes"')},
     ["run", "plane_4_1", "--layout", "{d}/l.toml"], "bus[0].fd must be true or false"),
    ("bus over 100 %", {}, ["run", "plane_4_1", "--layout", "classical_3bus_vel"], "load"),
    ("node id clash", {"l.toml": (LAYOUT_DIR / "classical_3bus.toml").read_text().replace(
        "node_ids = [3, 4]", "node_ids = [2, 4]")}, ["run", "plane_4_1", "--layout", "{d}/l.toml"], "node 2"),
    # --- fault plans -----------------------------------------------------------------------
    ("old per-process tables", {"f.toml": '[plant]\n[[plant.rule]]\nkind = "drop"\n'},
     ["run", "plane_4_1", "--faults", "{d}/f.toml"], "unknown table or key 'plant'"),
    ("misspelled [fault] table", {"f.toml": '[fault]\nseed = 1\n'},
     ["run", "plane_4_1", "--faults", "{d}/f.toml"], "unknown table or key 'fault'"),
    ("plan invalid TOML", {"f.toml": "[faults\n"}, ["run", "plane_4_1", "--faults", "{d}/f.toml"],
     "not valid TOML"),
    ("plan not UTF-8", {"f.toml": b"[faults]\n# \xc3\x28\n"}, ["run", "plane_4_1", "--faults", "{d}/f.toml"],
     "byte offset 11"),
    ("plan missing file", {}, ["run", "plane_4_1", "--faults", "{d}/none.toml"], "no such file"),
    ("plan misspelled key", {"f.toml": RULE + "brust = 3\n"}, ["run", "plane_4_1", "--faults", "{d}/f.toml"],
     "faults.rule[0].brust"),
    ("plan key of another kind", {"f.toml": RULE.replace("drop", "corrupt") + "burst = 3\n"},
     ["run", "plane_4_1", "--faults", "{d}/f.toml"], "faults.rule[0].burst"),
    ("start_s = inf", {"f.toml": RULE + "start_s = inf\n"}, ["run", "plane_4_1", "--faults", "{d}/f.toml"],
     "faults.rule[0].start_s must be finite"),
    ("duration_s = nan", {"f.toml": RULE + "duration_s = nan\n"},
     ["run", "plane_4_1", "--faults", "{d}/f.toml"], "faults.rule[0].duration_s must be finite"),
    ("negative window", {"f.toml": RULE + "start_s = -1.0\n"}, ["run", "plane_4_1", "--faults", "{d}/f.toml"],
     "faults.rule[0].start_s = -1.0"),
    ("rate 1.5", {"f.toml": RULE + "rate = 1.5\n"}, ["run", "plane_4_1", "--faults", "{d}/f.toml"],
     "faults.rule[0].rate = 1.5"),
    ("rate -0.1", {"f.toml": RULE + "rate = -0.1\n"}, ["run", "plane_4_1", "--faults", "{d}/f.toml"],
     "faults.rule[0].rate = -0.1"),
    ("rule without process", {"f.toml": '[faults]\n[[faults.rule]]\nkind = "drop"\n'},
     ["run", "plane_4_1", "--faults", "{d}/f.toml"], "faults.rule[0].process: missing"),
    ("unknown process", {"f.toml": RULE.replace('"plant"', '"pump"')},
     ["run", "plane_4_1", "--faults", "{d}/f.toml"], "faults.rule[0].process"),
    ("negative start_cycle", {"f.toml": RULE + "start_cycle = -3\n"},
     ["run", "plane_4_1", "--faults", "{d}/f.toml"], "faults.rule[0].start_cycle = -3"),
    # --- flags -----------------------------------------------------------------------------
    ("endpoint port not a number", {}, ["run", "plane_4_1", "--endpoint", "tcp/127.0.0.1:notaport"],
     "port 'notaport'"),
    ("endpoint without protocol", {}, ["run", "plane_4_1", "--endpoint", "127.0.0.1:7447"],
     "must look like tcp/127.0.0.1:<port>"),
    ("remote endpoint", {}, ["run", "plane_4_1", "--endpoint", "tcp/10.1.2.3:7447"], "not on loopback"),
    ("--cpus out of range", {}, ["run", "plane_4_1", "--cpus", "99,99"], "--cpus '99,99'"),
    ("--feedback-timeout 0", {}, ["run", "plane_4_1", "--feedback-timeout", "0"], "--feedback-timeout 0"),
    ("--idle-timeout -1", {}, ["run", "plane_4_1", "--idle-timeout", "-1"], "--idle-timeout -1"),
    ("--timeout nan", {}, ["run", "plane_4_1", "--timeout", "nan"], "--timeout nan"),
    ("--zenoh-config missing", {}, ["run", "plane_4_1", "--zenoh-config", "{d}/none.json5",
                                    "--endpoint", "tcp/127.0.0.1:7447"], "--zenoh-config"),
    ("--zenoh-config without --endpoint", {"z.json5": "{}"}, ["run", "plane_4_1", "--zenoh-config",
                                                               "{d}/z.json5"], "needs --endpoint"),
    ("consumer heartbeat <= period", {}, ["run", "plane_4_1", "--heartbeat-ms", "20",
                                          "--consumer-heartbeat-ms", "10"], "--consumer-heartbeat-ms 10"),
    ("--heartbeat-ms -1", {}, ["run", "plane_4_1", "--heartbeat-ms", "-1"], "--heartbeat-ms -1"),
    ("unknown transport", {}, ["run", "plane_4_1", "--transport", "pigeon"], "invalid choice: 'pigeon'"),
    ("unknown command", {}, ["rnu", "plane_4_1"], "unknown command 'rnu'"),
    ("control: --sdo-timeout 0", {}, ["control", "plane_4_1", "--sdo-timeout", "0"], "--sdo-timeout 0"),
    ("plant: --idle-timeout 0", {}, ["plant", "plane_4_1", "--idle-timeout", "0"], "--idle-timeout 0"),
    ("plant: bad scenario", {}, ["plant", "plane_4_1", "--set", "sensors.ft.seed=-1"], "sensors.ft.seed"),
    ("control: bad fault plan", {"f.toml": RULE + "rate = 2\n"},
     ["control", "plane_4_1", "--faults", "{d}/f.toml"], "faults.rule[0].rate"),
    # --- recordings (no MCAP needed) -------------------------------------------------------
    ("report: not an MCAP", {"r.mcap": b"not an mcap file at all"}, ["report", "{d}/r.mcap"],
     "bad magic at byte 0"),
    ("report: missing file", {}, ["report", "{d}/none.mcap"], "does not exist"),
    ("report: a run folder", {"run/controller.mcap": b"x"}, ["report", "{d}/run"],
     "run is a folder; pass one of its files: "),
    ("export: not an MCAP", {"r.mcap": b"\x00" * 64}, ["export", "{d}/r.mcap", "--to", "{d}/x.log"],
     "bad magic at byte 0"),
]


@pytest.fixture()
def no_processes(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    started: list[list[str]] = []

    def trap(argv: list[str], *a: object, **k: object) -> None:
        started.append(list(argv))
        raise AssertionError(f"a process was started: {argv}")

    monkeypatch.setattr(subprocess, "Popen", trap)
    return started


def _main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse
        rc = int(exc.code or 0)
    out, err = capsys.readouterr()
    return rc, out + err


def _check(rc: int, text: str, needle: str, what: str) -> None:
    assert rc == 2, (what, rc, text)
    assert "Traceback" not in text, (what, text)
    lines = [ln for ln in text.splitlines() if needle in ln]
    assert lines, (what, needle, text)
    # One line: the message is not spread over a paragraph or a stack.
    errors = [ln for ln in text.splitlines() if "error" in ln.lower() or needle in ln]
    assert len(errors) <= 2, (what, text)


@pytest.mark.parametrize(("what", "files", "argv", "needle"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused(tmp_path: Path, what: str, files: Files, argv: list[str], needle: str,
                              capsys: pytest.CaptureFixture[str], no_processes: list[list[str]]) -> None:
    _write(tmp_path, files)
    out = tmp_path / "out"
    full = [a.replace("{d}", str(tmp_path)) for a in argv]
    if full[0] == "run":
        full += ["--out", str(out)]
    rc, text = _main(full, capsys)
    _check(rc, text, needle, what)
    assert not no_processes, what
    assert not out.exists(), f"{what}: a refused run wrote {list(out.iterdir())}"


def test_the_corpus_is_large_enough() -> None:
    assert len(CASES) >= 40


# --- damaged recordings: made from one short run --------------------------------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import argparse

    from hil.apps import run as run_app

    d = tmp_path_factory.mktemp("rec")
    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    # Generous watchdogs: this run only makes a file to damage (a loaded machine must not trip it).
    args = p.parse_args(["plane_4_1", "--transport", "virtual", "--set", "scenario.duration_s=0.1",
                         "--out", str(d), "--consumer-heartbeat-ms", "1000", "--feedback-timeout", "5"])
    assert run_app.execute(args).returncode == 0
    return d / "controller.mcap"


def _damage_header(src: bytes) -> bytes:
    b = bytearray(src)
    op, _ln = struct.unpack_from("<BQ", b, 8)
    assert op == 0x01  # the Header record follows the magic
    b[17:21] = b"\xff\xff\xff\x7f"  # its profile string's length: far past the record
    return bytes(b)


DAMAGED: list[tuple[str, Callable[[bytes], bytes], list[str], str]] = [
    ("report: corrupt Header", _damage_header, ["report", "{f}", "--no-plots"], "Header record at byte 8"),
    ("export: corrupt Header", _damage_header, ["export", "{f}", "--to", "{d}/x.log"],
     "Header record at byte 8"),
    ("replay: corrupt Header", _damage_header, ["replay", "{f}", "--check"], "Header record at byte 8"),
    ("report: bad magic", lambda b: b"XXXX" + b[4:], ["report", "{f}", "--no-plots"], "bad magic at byte 0"),
    ("export: empty file", lambda b: b"", ["export", "{f}", "--to", "{d}/x.log"], "bad magic at byte 0"),
]


@pytest.mark.parametrize(("what", "damage", "argv", "needle"), DAMAGED, ids=[c[0] for c in DAMAGED])
def test_damaged_recordings_are_refused(recording: Path, tmp_path: Path, what: str,
                                        damage: Callable[[bytes], bytes], argv: list[str], needle: str,
                                        capsys: pytest.CaptureFixture[str],
                                        no_processes: list[list[str]]) -> None:
    f = tmp_path / "bad.mcap"
    f.write_bytes(damage(recording.read_bytes()))
    full = [a.replace("{f}", str(f)).replace("{d}", str(tmp_path)) for a in argv]
    rc, text = _main(full, capsys)
    _check(rc, text, needle, what)
    assert not (tmp_path / "x.log").exists() and not (tmp_path / "bad_report").exists(), what


def test_a_file_cut_before_its_trailing_magic_is_unfinished(recording: Path, tmp_path: Path) -> None:
    from hil.recording.reader import open_recording

    f = tmp_path / "cut.mcap"
    f.write_bytes(recording.read_bytes()[:-1])
    rec = open_recording(f)
    assert not rec.report.finished
    assert "unfinished" in rec.report.describe() and "trailing magic" in rec.report.describe()
    whole = open_recording(recording)
    assert whole.report.finished and whole.report.complete
