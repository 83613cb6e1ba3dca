"""Every flag of every `hil` subcommand has help text, and the flags the CLI shares mean
the same everywhere (`--out` a directory or file to write, `-q` no progress, `--to` a file)."""

from __future__ import annotations

import argparse
import importlib

import pytest

from hil.cli import COMMANDS


def _parser(name: str) -> argparse.ArgumentParser:
    module = importlib.import_module(COMMANDS[name][0])
    p = argparse.ArgumentParser(prog=f"hil {name}")
    module.add_arguments(p)
    return p


def _actions(p: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in p._actions if not isinstance(a, argparse._HelpAction)]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_option_has_help(name: str) -> None:
    # A hidden flag (help=SUPPRESS) is one refused with a message (hil run --record / --cpu).
    missing = [a.option_strings[0] if a.option_strings else a.dest for a in _actions(_parser(name))
               if not a.help]
    assert missing == [], f"hil {name}: options without help text: {missing}"
    assert "usage: hil" in _parser(name).format_help()  # formats (a stray % would raise here)


def test_shared_flags_mean_the_same() -> None:
    """`--to` is an output file (export) and nowhere a bus; `-q` is `--quiet` wherever it
    exists; `--duration` is seconds of simulated time."""
    seen: dict[str, dict[str, argparse.Action]] = {}
    for name in COMMANDS:
        for a in _actions(_parser(name)):
            for opt in a.option_strings:
                seen.setdefault(opt, {})[name] = a
    assert set(seen["--to"]) == {"export"}
    assert all(a.dest == "quiet" for a in seen.get("-q", {}).values())
    assert {"sim", "demo", "report", "replay", "sweep", "run"} <= set(seen["-q"])
    assert {"sim", "demo", "run", "control", "plant"} <= set(seen["--duration"])
    assert {"sim", "demo", "run", "control", "plant", "scan"} <= set(seen["-v"])
    assert all(a.dest == "verbose" for a in seen["-v"].values())
    assert all(a.dest == "duration" for a in seen["--duration"].values())
    assert {"sim", "demo", "report", "run"} <= set(seen["--out"])
    assert {"run", "control", "plant", "demo"} <= set(seen["--live"])


def test_the_walk_can_fail() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--x")
    assert [a.dest for a in _actions(p) if not a.help] == ["x"]


def test_progress_in_a_log_is_lines_without_redraws() -> None:
    import io

    from hil.progress import Progress

    log = io.StringIO()
    with Progress("sim / iftc", 1000, unit="steps", stream=log) as bar:
        for k in range(0, 1001, 10):
            bar(k)
    text = log.getvalue()
    assert "\r" not in text
    assert text.splitlines() == [f"sim / iftc: {k}/1000 steps ({p} %), " + line.rsplit(", ", 1)[1]
                                 for k, p, line in zip((0, 250, 500, 750, 1000), (0, 25, 50, 75, 100),
                                                       text.splitlines(), strict=True)]


def test_progress_in_a_terminal_is_a_tqdm_bar() -> None:
    import io

    from hil.progress import Progress

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    with Progress("run", 100, stream=out) as bar:
        bar(100)
    assert "100/100" in out.getvalue() and "run" in out.getvalue()


def test_sweep_progress_is_the_shared_display(capsys: pytest.CaptureFixture[str]) -> None:
    """`hil sweep` reports through `hil.progress` (a line per 10 % in a log), with its
    failed / already-done counts beside the run count."""
    from hil.sweep.engine import Progress as SweepProgress

    bar = SweepProgress(4, skipped=2)
    for status in ("ok", "failed", "ok", "ok"):
        bar.update({"status": status})
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert lines and all("\r" not in ln for ln in lines)
    assert lines[-1].startswith("sweep: 4/4 runs (100 %)"), lines
    assert lines[-1].endswith("1 failed, 2 already done"), lines
