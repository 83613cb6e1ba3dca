"""`hil export` refuses every flag its mode does not use (exit 2, a one-line message
naming the flag and why, no output file), run through the CLI's main() as a user would.

Modes: import (--from-candump), a ROS 2 bag (--to *.mcap), a python-can frame format
(--to *.log/.asc/.blf/...). The table's accepted rows check that each mode still takes the
flags it does use, so a refusal cannot pass by refusing everything."""

from __future__ import annotations

from pathlib import Path

import pytest
from recording_samples import T0_WALL, sample_frames

from hil.cli import main
from hil.recording import Recorder

CANDUMP = ("(1700000000.000100) can0 080#\n"
           "(1700000000.000200) can0 181#0102030405060708 R\n"
           "(1700000000.000300) can1 601#R4 T\n")

# (name, argv after `hil export`, flags the message must name); {src} a recording,
# {log} a candump log, {out} the output file (must not be written).
REFUSED = [
    ("import --bus", ["--from-candump", "{log}", "--to", "{out}.mcap", "--bus", "can9"], ["--bus"]),
    ("import --direction", ["--from-candump", "{log}", "--to", "{out}.mcap", "--direction", "rx"],
     ["--direction"]),
    ("import --clock", ["--from-candump", "{log}", "--to", "{out}.mcap", "--clock", "hw"], ["--clock"]),
    ("import --clock wall", ["--from-candump", "{log}", "--to", "{out}.mcap", "--clock", "wall"],
     ["--clock"]),
    ("import --strict", ["--from-candump", "{log}", "--to", "{out}.mcap", "--strict"], ["--strict"]),
    ("import, the issue's four", ["--from-candump", "{log}", "--to", "{out}.mcap", "--bus", "can9",
                                  "--direction", "rx", "--clock", "hw", "--strict"],
     ["--bus", "--direction", "--clock", "--strict"]),
    ("import to a frame format", ["--from-candump", "{log}", "--to", "{out}.log"], ["--to"]),
    ("import and a recording", ["{src}", "--from-candump", "{log}", "--to", "{out}.mcap"],
     ["--from-candump"]),
    ("ros2 --bus", ["{src}", "--to", "{out}.mcap", "--bus", "can0"], ["--bus"]),
    ("ros2 --direction", ["{src}", "--to", "{out}.mcap", "--direction", "tx"], ["--direction"]),
    ("ros2 --process", ["{src}", "--to", "{out}.mcap", "--process", "controller"], ["--process"]),
    ("ros2 --clock mono", ["{src}", "--to", "{out}.mcap", "--clock", "mono"], ["--clock"]),
    ("ros2 --clock hw", ["{src}", "--to", "{out}.mcap", "--clock", "hw"], ["--clock"]),
    ("ros2 --skip-bad-lines", ["{src}", "--to", "{out}.mcap", "--skip-bad-lines"], ["--skip-bad-lines"]),
    ("candump --skip-bad-lines", ["{src}", "--to", "{out}.log", "--skip-bad-lines"], ["--skip-bad-lines"]),
    ("asc --skip-bad-lines", ["{src}", "--to", "{out}.asc", "--skip-bad-lines"], ["--skip-bad-lines"]),
    ("blf --skip-bad-lines", ["{src}", "--to", "{out}.blf", "--skip-bad-lines"], ["--skip-bad-lines"]),
    ("trc --skip-bad-lines", ["{src}", "--to", "{out}.trc", "--skip-bad-lines"], ["--skip-bad-lines"]),
    ("csv --skip-bad-lines", ["{src}", "--to", "{out}.csv", "--skip-bad-lines"], ["--skip-bad-lines"]),
    ("no source", ["--to", "{out}.log"], ["--from-candump"]),
]

ACCEPTED = [
    ("import, its flags", ["--from-candump", "{log}", "--to", "{out}.mcap", "--process", "bench",
                           "--skip-bad-lines"]),
    ("ros2, its flags", ["{src}", "--to", "{out}.mcap", "--strict", "--clock", "wall"]),
    ("candump, its flags", ["{src}", "--to", "{out}.log", "--bus", "can0", "--direction", "rx",
                            "--process", "controller", "--clock", "mono", "--strict"]),
    ("blf, its flags", ["{src}", "--to", "{out}.blf", "--bus", "can0", "--clock", "wall"]),
]


@pytest.fixture
def files(tmp_path: Path) -> dict[str, str]:
    src = tmp_path / "run.mcap"
    with Recorder(src) as rec:
        for i, m in enumerate(sample_frames()):
            rec.frame(rec.frame_channel("can0", "rx" if i % 2 else "tx", "controller"), m, i,
                      T0_WALL + i * 1000)
    log = tmp_path / "c.log"
    log.write_text(CANDUMP)
    return {"src": str(src), "log": str(log), "out": str(tmp_path / "out")}


def _argv(argv: list[str], files: dict[str, str]) -> list[str]:
    return ["export", *(a.format(**files) for a in argv)]


@pytest.mark.parametrize(("argv", "flags"), [(a, f) for _, a, f in REFUSED],
                         ids=[n for n, _, _ in REFUSED])
def test_export_refuses_a_flag_its_mode_does_not_use(
        argv: list[str], flags: list[str], files: dict[str, str], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(_argv(argv, files)) == 2
    err = capsys.readouterr().err
    assert err.startswith("hil export: error: hil export") and err.count("\n") == 1, err
    for flag in flags:
        assert flag in err, (flag, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.log", "run.mcap"]  # nothing written


@pytest.mark.parametrize("argv", [a for _, a in ACCEPTED], ids=[n for n, _ in ACCEPTED])
def test_export_takes_the_flags_its_mode_uses(argv: list[str], files: dict[str, str],
                                              tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(_argv(argv, files)) == 0, capsys.readouterr().err
    assert any(p.name.startswith("out.") for p in tmp_path.iterdir())


# `hil run`: a transport flag for another transport, or two flags that pick the same thing,
# exit 2 before anything starts (the run's folder is not created).
RUN_REFUSED = [
    ("virtual --zenoh-tcp", ["--transport", "virtual", "--zenoh-tcp"], ["--zenoh-tcp"]),
    ("virtual --endpoint", ["--transport", "virtual", "--endpoint", "tcp/127.0.0.1:9999"], ["--endpoint"]),
    ("virtual --key-prefix", ["--transport", "virtual", "--key-prefix", "foo/bar"], ["--key-prefix"]),
    ("virtual --zenoh-config", ["--transport", "virtual", "--zenoh-config", "x.json5"], ["--zenoh-config"]),
    ("socketcan --key-prefix", ["--transport", "socketcan", "--key-prefix", "foo"], ["--key-prefix"]),
    ("socketcan --endpoint", ["--transport", "socketcan", "--endpoint", "tcp/127.0.0.1:9999"], ["--endpoint"]),
    ("socketcan --zenoh-tcp", ["--transport", "socketcan", "--zenoh-tcp"], ["--zenoh-tcp"]),
    ("zenoh --zenoh-tcp --endpoint", ["--zenoh-tcp", "--endpoint", "tcp/127.0.0.1:9999"], ["--zenoh-tcp", "--endpoint"]),
    ("zenoh --channels", ["--channels", "can0=vcan0"], ["--channels"]),
    ("--record", ["--record", "x.mcap"], ["--record"]),
    ("--cpu", ["--cpu", "0"], ["--cpu"]),
]


@pytest.mark.parametrize(("argv", "flags"), [(a, f) for _, a, f in RUN_REFUSED],
                         ids=[n for n, _, _ in RUN_REFUSED])
def test_run_refuses_a_flag_it_would_ignore(argv: list[str], flags: list[str], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["run", "plane_4_1", "--set", "scenario.duration_s=0.1", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert "ConfigError" in err and "Traceback" not in err, err
    for flag in flags:
        assert flag in err, (flag, err)
    assert not out.exists()  # nothing started, nothing written


def test_run_without_recording_says_so(tmp_path: Path, arm_fmu_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    """`--no-record` prints no folder as "recordings" (it would name old files, if any);
    `--duration` sets the simulated time, `-q` silences the progress."""
    del arm_fmu_path
    out = tmp_path / "run"
    assert main(["run", "plane_4_1", "--transport", "virtual", "--duration", "0.05",
                 "--out", str(out), "--no-record", "-q"]) == 0
    captured = capsys.readouterr()
    text = captured.out
    assert captured.err == ""  # -q: no progress
    assert "  cycles" in text and text.split("  cycles", 1)[1].split()[0] == "50"  # --duration took effect
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("recordings"))
    assert line.split(None, 1)[1] == "none (--no-record)", line
    assert not list(out.glob("*.mcap"))


@pytest.mark.parametrize("command", ["run", "control", "plant", "scan"])
@pytest.mark.parametrize("transport", ["virtual", "socketcan"])
def test_a_transport_flag_is_refused_only_when_given(command: str, transport: str) -> None:
    """The refusal of another transport's flags must not trip on a command's own defaults
    (`hil scan --transport socketcan` on a real bus is the first thing a user runs)."""
    import argparse
    import importlib

    from hil.apps._common import transport_of
    from hil.cli import COMMANDS
    from hil.errors import ConfigError

    parser = argparse.ArgumentParser()
    importlib.import_module(COMMANDS[command][0]).add_arguments(parser)
    args = parser.parse_args(["plane_4_1", "--transport", transport])
    assert transport_of(args).kind == transport
    given = parser.parse_args(["plane_4_1", "--transport", transport, "--key-prefix", "x/y"])
    with pytest.raises(ConfigError, match="--key-prefix: not for --transport"):
        transport_of(given)
