"""`hil export`: MCAP -> candump / ASC / BLF read back by python-can with every frame equal;
candump -> MCAP import, and a cut-off or corrupted candump log names the bad line."""

from __future__ import annotations

import argparse
from pathlib import Path

import can
import pytest
from recording_samples import T0_WALL, sample_frames

from hil.apps import export as ex
from hil.errors import ConfigError, FrameError
from hil.recording import Recorder, open_recording


def frame_equal(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id
            and a.is_remote_frame == b.is_remote_frame and a.is_error_frame == b.is_error_frame
            and a.is_fd == b.is_fd and a.bitrate_switch == b.bitrate_switch
            and a.error_state_indicator == b.error_state_indicator and a.dlc == b.dlc
            and bytes(a.data) == bytes(b.data))



def _record(path: Path) -> list[tuple[str, str, can.Message, int]]:
    """Frames on two buses, both directions; wall times 1.5 ms apart with sub-us parts."""
    frames = sample_frames()
    rows = []
    with Recorder(path) as rec:
        for i, m in enumerate(frames * 3):
            bus = "can0" if i % 3 else "can1"
            direction = "rx" if i % 2 else "tx"
            wall = T0_WALL + i * 1_500_000 + 123  # the 123 ns are below every format's resolution
            rec.frame(rec.frame_channel(bus, direction, "controller"), m, i, wall)
            rows.append((bus, direction, m, wall))
    return rows


def _read(path: Path) -> list[can.Message]:
    return list(can.LogReader(str(path)))


def _check(rows: list[tuple[str, str, can.Message, int]], got: list[can.Message], *, fmt: str,
           numbers: dict[str, int]) -> None:
    assert len(got) == len(rows)
    t_first = got[0].timestamp
    for (bus, direction, m, wall), g in zip(rows, got, strict=True):
        if m.is_error_frame:  # candump / ASC keep only the fact of an error frame
            assert g.is_error_frame
        elif m.is_remote_frame and fmt == "candump":
            # python-can's CanutilsLogWriter writes '<id>#R' without the DLC digit
            assert (g.is_remote_frame, g.arbitration_id, g.dlc, g.data) == (True, m.arbitration_id, 0, b"")
        else:
            assert frame_equal(g, m), (m, g)
            assert g.is_rx == (direction == "rx")
        if fmt == "asc":  # ASCReader gives times relative to the first frame
            assert abs((g.timestamp - t_first) - (wall - rows[0][3]) / 1e9) < 2e-6
        else:
            assert abs(g.timestamp - wall / 1e9) < 2e-6
        if not m.is_error_frame or fmt == "blf":
            assert g.channel == (bus if fmt == "candump" else numbers[bus])


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_export_round_trip_every_frame_equal(tmp_path: Path, suffix: str) -> None:
    src = tmp_path / "run.mcap"
    rows = _record(src)
    out = ex.export_frames(src, tmp_path / f"out{suffix}")
    assert out.frames == len(rows)
    _check(rows, _read(out.path), fmt=out.fmt, numbers=out.channel_numbers)
    assert out.channel_numbers == ({} if suffix == ".log" else {"can0": 0, "can1": 1})


@pytest.mark.parametrize("suffix", [*ex.frame_formats(), ".log.gz", ".asc.gz"])
def test_export_every_python_can_format(tmp_path: Path, suffix: str) -> None:
    """Every suffix can.Logger writes: read back by can.LogReader with every field the
    format keeps equal (ex.LIMITS says what it does not); a writer that is not installed
    (.mf4 without asammdf) is a ConfigError, not a traceback."""
    src = tmp_path / "run.mcap"
    rows = _record(src)
    dst = tmp_path / f"out{suffix}"
    if suffix == ".mf4":
        try:
            import asammdf  # noqa: F401
        except ImportError:
            with pytest.raises(ConfigError) as err:
                ex.export_frames(src, dst)
            assert str(err.value) == ex.MF4_NEEDS and "`pip install asammdf`" in ex.MF4_NEEDS
            assert not dst.exists()
            return
    out = ex.export_frames(src, dst)
    base = suffix.removesuffix(".gz")
    want = [r for r in rows if ex._writable(base, r[2])]
    assert out.frames == len(want) and out.skipped == len(rows) - len(want)
    assert (out.skipped > 0) == (base == ".trc") and bool(out.limits) == (base in ex.LIMITS)
    if base == ".txt":
        assert len(dst.read_text().splitlines()) == len(rows)
        return
    got = _read(dst)
    assert len(got) == len(want)
    for (bus, direction, m, wall), g in zip(want, got, strict=True):
        assert g.is_error_frame == m.is_error_frame
        if m.is_error_frame:
            continue
        assert (g.arbitration_id, g.is_extended_id, g.is_remote_frame) == (
            m.arbitration_id, m.is_extended_id, m.is_remote_frame)
        if not m.is_remote_frame:
            assert (g.dlc, bytes(g.data)) == (m.dlc, bytes(m.data))
        if base not in (".csv", ".db"):
            assert (g.is_fd, g.bitrate_switch, g.error_state_indicator) == (
                m.is_fd, m.bitrate_switch, m.error_state_indicator)
        if base != ".asc":
            assert abs(g.timestamp - wall / 1e9) < 2e-6
        if base not in (".csv", ".db"):
            assert g.is_rx == (direction == "rx")
            # python-can's TRC writer stores channel n as n + 1 (TRC counts from 1)
            assert g.channel == (bus if base == ".log" else out.channel_numbers[bus] + (base == ".trc"))


def test_export_filters_bus_direction_and_process(tmp_path: Path) -> None:
    src = tmp_path / "run.mcap"
    rows = _record(src)
    out = ex.export_frames(src, tmp_path / "x.log", buses=["can0"], direction="rx")
    want = [r for r in rows if r[0] == "can0" and r[1] == "rx"]
    _check(want, _read(out.path), fmt="candump", numbers={})
    assert ex.export_frames(src, tmp_path / "y.log", process="plant").frames == 0


def test_candump_import_then_export_is_byte_identical(tmp_path: Path) -> None:
    src = tmp_path / "run.mcap"
    _record(src)
    log1 = ex.export_frames(src, tmp_path / "a.log").path
    res = ex.import_candump(log1, tmp_path / "b.mcap")
    rec = open_recording(res.path, strict=True)
    assert res.frames == 21 and res.error is None
    assert {c.topic for c in rec.frame_channels()} == {
        f"/can/{b}/{d}/candump" for b in ("can0", "can1") for d in ("rx", "tx")}
    log2 = ex.export_frames(res.path, tmp_path / "c.log").path
    assert log2.read_text() == log1.read_text()
    # Exact integer-ns times from the text, not via float.
    first = next(rec.iter_frames())
    assert first.wall_ns == (T0_WALL + 123) // 1000 * 1000


GOOD = "(1700000000.000100) can0 181#0102030405060708 R\n(1700000000.000200) can0 12345678##1 R\n"


def test_candump_cut_off_last_line_names_it_and_keeps_the_rest(tmp_path: Path) -> None:
    log = tmp_path / "cut.log"
    log.write_text(GOOD + "(1700000000.000300) can0 181#01020")  # cut mid-frame
    with pytest.raises(FrameError, match=r"cut\.log:3: last line has no newline") as ei:
        ex.import_candump(log, tmp_path / "cut.mcap")
    assert "the 2 frames before it were written" in str(ei.value)
    got = list(open_recording(tmp_path / "cut.mcap", strict=True).iter_frames())
    assert [f.msg.arbitration_id for f in got] == [0x181, 0x12345678]
    assert got[1].msg.is_fd and got[1].msg.bitrate_switch and got[1].msg.data == b""


def test_candump_corrupted_line_names_it(tmp_path: Path) -> None:
    log = tmp_path / "bad.log"
    log.write_text(GOOD + "(1700000000.000300) can0 181#0102X3 R\n" + GOOD)
    with pytest.raises(FrameError, match=r"bad\.log:3: not a candump -L frame line"):
        ex.import_candump(log, tmp_path / "bad.mcap")
    assert len(list(open_recording(tmp_path / "bad.mcap").iter_frames())) == 2
    res = ex.import_candump(log, tmp_path / "skip.mcap", on_error="skip")
    assert res.frames == 4 and res.error is not None and ":3:" in res.error
    log.write_bytes(GOOD.encode() + b"(1700000000.000300) can0 181#01\xff\n")
    with pytest.raises(FrameError, match=r"bad\.log:3: byte \d+ is not ASCII"):
        ex.import_candump(log, tmp_path / "bin.mcap")


def test_cli_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "run.mcap"
    _record(src)
    p = argparse.ArgumentParser()
    ex.add_arguments(p)
    assert ex.run(p.parse_args([str(src), "--to", str(tmp_path / "o.blf"), "--bus", "can1"])) == 0
    assert "wrote 7 frames" in capsys.readouterr().out
    assert ex.run(p.parse_args([str(src), "--to", str(tmp_path / "o.log")])) == 0
    capsys.readouterr()
    assert ex.run(p.parse_args(["--from-candump", str(tmp_path / "o.log"), "--to",
                                str(tmp_path / "o.mcap"), "--process", "bench"])) == 0
    assert "imported 21 frames" in capsys.readouterr().out
    assert len(list(open_recording(tmp_path / "o.mcap").iter_frames(process="bench"))) == 21
