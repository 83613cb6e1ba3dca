"""`hil export`: recorded frames to any log format python-can writes, a recording as a ROS 2
bag, or a candump log into MCAP.

Frame export goes through python-can's `can.Logger`, which picks the writer by the file
suffix: every format it writes works (.log candump -L, .asc, .blf, .trc, .csv, .db SQLite,
.txt, .mf4 when asammdf is installed, plugins, and `.<fmt>.gz` for the text ones), and
other CAN tools read the result. Frames are written in application wall-clock order (or
`--clock mono|hw`). Formats that store a channel name (candump, .txt, .db) keep the bus
name; the others have channel numbers, so buses are numbered in sorted name order
(printed, and 0-based as python-can reads them back). A `.mcap` destination is a ROS 2
bag (hil/recording/ros2.py).

Import parses each line of a candump -L log, checks it strictly (an odd number of hex
digits, a cut-off last line or a malformed field is an error naming the line), lets
python-can's CanutilsLogReader turn it into a Message, and writes a finished MCAP with the
recorder's schemas. It keeps its own line check instead of `can.LogReader` because
python-can's reader quietly misreads such lines (an odd hex digit dropped, a cut-off last
frame read as a shorter one, a bad line skipped without a word): an import is evidence,
so a damaged log must be named, not half-read. On a bad line the readable part before it
is still written, then the error is raised.
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import logging
import re
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import can
from can.io.canutils import CanutilsLogReader
from can.io.logger import MESSAGE_WRITERS
from mcap.writer import CompressionType, IndexType, Writer

from hil.errors import ConfigError, FrameError, RecordingError
from hil.recording import schemas as S
from hil.recording.provenance import package_versions
from hil.recording.reader import FrameRecord, ReadReport, open_recording

log = logging.getLogger(__name__)

# Formats whose channel is a name (the bus); the others get channel numbers.
NAMED_CHANNEL = {".log", ".txt", ".db"}
ROS2_SUFFIX = ".mcap"
# What a format cannot carry (python-can's writers of 4.6), said at export so a user knows;
# TRC's writer drops FD, remote and error frames with only a log line: they are counted.
LIMITS = {
    ".trc": "classical data frames only: CAN FD, remote and error frames are left out; "
            "channel n is stored as n + 1 (TRC counts from 1)",
    ".csv": "no CAN FD flags (is_fd, BRS, ESI) and no channel",
    ".db": "no CAN FD flags (is_fd, BRS, ESI)",
    ".txt": "python-can's Printer text (for reading, python-can reads no .txt back)",
}


MF4_NEEDS = ("export: .mf4 needs the asammdf package, which is not installed: `pip install asammdf` "
             "(python-can's optional extra, also `pip install 'python-can[mf4]'`)")


def _writable(suffix: str, m: can.Message) -> bool:
    return suffix != ".trc" or not (m.is_fd or m.is_remote_frame or m.is_error_frame)


def frame_formats() -> list[str]:
    """The suffixes python-can's can.Logger writes (its own, plugins included)."""
    return sorted(MESSAGE_WRITERS)


def _format_of(dst: Path) -> str:
    """The python-can suffix of `dst` (.asc, ...; `x.log.gz` -> .log), or a ConfigError."""
    suffixes = [s.lower() for s in dst.suffixes]
    suffix = suffixes[-2] if len(suffixes) >= 2 and suffixes[-1] == ".gz" else dst.suffix.lower()
    if suffix not in MESSAGE_WRITERS:
        raise ConfigError(f"export: unknown output format {dst.suffix!r} of {dst}: python-can writes "
                          f"{', '.join(frame_formats())} (and .<fmt>.gz of the text ones); "
                          f"{ROS2_SUFFIX} writes a ROS 2 bag")
    return suffix


@dataclass(frozen=True)
class ExportResult:
    path: Path
    fmt: str
    frames: int
    channel_numbers: dict[str, int]  # bus -> channel number (numbered formats), empty for named ones
    source: ReadReport
    skipped: int = 0  # frames the format cannot carry (LIMITS)
    limits: str = ""


def _clock_s(fr: FrameRecord, clock: str) -> float:
    if clock == "wall":
        return fr.wall_ns / 1e9
    if clock == "mono":
        return fr.mono_ns / 1e9
    if fr.hw_ns is None:
        raise ConfigError(f"--clock hw: frame 0x{fr.msg.arbitration_id:X} on {fr.bus} at wall "
                          f"{fr.wall_ns} ns has no kernel/hardware timestamp; use --clock wall")
    return fr.hw_ns / 1e9


def export_frames(src: str | Path, dst: str | Path, *, buses: Iterable[str] | None = None,
                  direction: str | None = None, process: str | None = None,
                  clock: str = "wall", strict: bool = False) -> ExportResult:
    """Write the chosen recorded frames of `src` (MCAP) to `dst`, in the format python-can's
    can.Logger writes for its suffix."""
    dst = Path(dst)
    suffix = _format_of(dst)
    fmt = "candump" if suffix == ".log" else suffix.lstrip(".")
    if clock not in ("wall", "mono", "hw"):
        raise ConfigError(f"export: --clock {clock!r}: choose wall, mono or hw")
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise ConfigError(MF4_NEEDS)
    rec = open_recording(src, strict=strict)
    if not rec.report.complete:
        log.warning("%s", rec.report.describe())
    bus_set = set(buses) if buses else None
    frames = [fr for fr in rec.iter_frames(direction=direction, process=process)
              if bus_set is None or fr.bus in bus_set]
    frames.sort(key=lambda fr: _clock_s(fr, clock))  # stable: equal times keep file order
    n_all = len(frames)
    frames = [fr for fr in frames if _writable(suffix, fr.msg)]
    named = suffix in NAMED_CHANNEL
    numbers = {} if named else {b: i for i, b in enumerate(sorted({f.bus for f in frames}))}
    try:
        writer = can.Logger(dst)
    except (ImportError, NotImplementedError, ValueError) as exc:  # e.g. .mf4 without asammdf
        if suffix == ".mf4" and "asammdf" in str(exc):
            raise ConfigError(MF4_NEEDS) from exc
        raise ConfigError(f"export: python-can cannot write {suffix} here: {exc}") from exc
    try:
        for fr in frames:
            m = fr.msg
            out = can.Message(timestamp=_clock_s(fr, clock), arbitration_id=m.arbitration_id,
                              is_extended_id=m.is_extended_id, is_remote_frame=m.is_remote_frame,
                              is_error_frame=m.is_error_frame, is_fd=m.is_fd,
                              bitrate_switch=m.bitrate_switch, error_state_indicator=m.error_state_indicator,
                              dlc=m.dlc, data=m.data, is_rx=m.is_rx,
                              channel=fr.bus if named else numbers[fr.bus], check=False)
            writer.on_message_received(out)
    finally:
        writer.stop()
    return ExportResult(dst, fmt, len(frames), numbers, rec.report, n_all - len(frames),
                        LIMITS.get(suffix, ""))


# ------------------------------------------------------------------------------ import

_CANDUMP_LINE = re.compile(
    r"^\((?P<sec>\d+)(?:\.(?P<frac>\d{1,9}))?\)\s+(?P<chan>\S+)\s+"
    r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#"
    r"(?P<payload>[Rr]\d{0,2}|#[0-9A-Fa-f](?:[0-9A-Fa-f]{2}){0,64}|(?:[0-9A-Fa-f]{2}){0,8})"
    r"(?:\s+(?P<dir>[RrTt]))?$")


@dataclass(frozen=True)
class ImportResult:
    path: Path
    frames: int
    lines: int
    error: str | None  # the first bad line, if the import stopped or skipped


def _parse_candump_line(line: str, lineno: int, src: Path) -> tuple[can.Message, str, int]:
    text = line.strip()
    m = _CANDUMP_LINE.match(text)
    if m is None:
        raise FrameError(f"{src}:{lineno}: not a candump -L frame line: {text[:80]!r} "
                         "(expected '(sec.usec) <bus> <id>#<hex data>[ R|T]')")
    msg = next(iter(CanutilsLogReader(io.StringIO(text + "\n"))))
    frac = (m.group("frac") or "").ljust(9, "0")
    # The bus from the line itself: python-can drops the channel of error frames.
    return msg, m.group("chan"), int(m.group("sec")) * 1_000_000_000 + int(frac)


# long function: a line parser with one message per malformed field.
def import_candump(src: str | Path, dst: str | Path, *, process: str = "candump",
                   on_error: str = "stop") -> ImportResult:
    """Write every frame of the candump -L log `src` into a finished MCAP `dst`.

    `on_error="stop"` (default): at the first bad line, finish `dst` with the frames before
    it and raise FrameError naming the line. `"skip"`: skip bad lines, report the first.
    """
    src, dst = Path(src), Path(dst)
    if on_error not in ("stop", "skip"):
        raise ConfigError(f"import_candump on_error={on_error!r}: choose 'stop' or 'skip'")
    if not src.is_file():
        raise RecordingError(f"candump log {src} does not exist")
    raw = src.read_bytes()
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        lineno = raw[: exc.start].count(b"\n") + 1
        if on_error == "stop":
            text = raw[: raw.rfind(b"\n", 0, exc.start) + 1].decode("ascii")
            first_error: str | None = f"{src}:{lineno}: byte {exc.start} is not ASCII (corrupted file)"
        else:
            text = raw.decode("ascii", errors="replace")
            first_error = None
    else:
        first_error = None
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    elif lines and first_error is None:
        # A log written by candump ends with a newline: a last line without one was cut off.
        first_error = (f"{src}:{len(lines)}: last line has no newline, the file was cut off: "
                       f"{lines[-1][:80]!r}")
        lines.pop()
    frames = 0
    schema_id = 0
    channels: dict[tuple[str, str], tuple[int, bytes]] = {}
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4, index_types=IndexType.ALL)
        w.start(library="hil-iftc export --from-candump")
        w.add_metadata("import", {"source": str(src), "format": "candump -L",
                                  "clock": "candump timestamps used as wall and mono time",
                                  "imported_at_ns": str(time.time_ns())})
        w.add_metadata("versions", package_versions())
        schema_id = w.register_schema(S.CAN_FRAME, "jsonschema", S.schema_bytes(S.CAN_FRAME))
        for lineno, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                msg, bus, t_ns = _parse_candump_line(line, lineno, src)
            except (FrameError, ValueError, StopIteration) as exc:
                err = str(exc) if isinstance(exc, FrameError) else f"{src}:{lineno}: {exc}"
                if first_error is None or (on_error == "stop" and "cut off" in first_error):
                    first_error = err
                if on_error == "stop":
                    break
                continue
            direction = "rx" if msg.is_rx else "tx"
            key = (bus, direction)
            if key not in channels:
                cid = w.register_channel(S.frame_topic(bus, direction, process), "json", schema_id,
                                         {"bus": bus, "direction": direction, "process": process})
                channels[key] = (cid, S.frame_prefix(bus, direction, process))
            cid, prefix = channels[key]
            data = b"" if msg.is_remote_frame else bytes(msg.data)
            w.add_message(cid, t_ns, S.encode_frame(
                prefix, msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                msg.error_state_indicator, msg.is_error_frame, msg.is_remote_frame, msg.dlc, data,
                t_ns, t_ns, None), t_ns)
            frames += 1
        w.finish()
    result = ImportResult(dst, frames, len(lines), first_error)
    if first_error is not None and on_error == "stop":
        raise FrameError(f"{first_error}; the {frames} frames before it were written to {dst}")
    return result


# --------------------------------------------------------------------------------- CLI

# What each mode takes; any other flag given is refused (exit 2), not silently ignored.
# flag -> why a mode does not use it.
NOT_USED: dict[str, dict[str, str]] = {
    "import": {
        "--bus": "an import takes every bus of the log (filter when exporting it)",
        "--direction": "an import takes each line's own direction (R/T)",
        "--clock": "an import writes the candump timestamp as wall and mono time",
        "--strict": "it applies to reading a recording; an import stops at the first bad line "
                    "unless --skip-bad-lines",
    },
    "ros2": {
        "--bus": "a ROS 2 bag takes every bus",
        "--direction": "a ROS 2 bag takes both directions",
        "--process": "a ROS 2 bag takes the frames of every process",
        "--clock": "a ROS 2 bag is stamped with the application wall clock (only --clock wall)",
        "--skip-bad-lines": "it applies to --from-candump only",
    },
    "frames": {
        "--skip-bad-lines": "it applies to --from-candump only",
    },
}


def _given(args: argparse.Namespace, mode: str) -> list[str]:
    """The flags of `args` given on the command line that `mode` does not use."""
    clock_used = args.clock is None or (mode == "ros2" and args.clock == "wall")
    given = {"--bus": bool(args.bus), "--direction": args.direction is not None,
             "--process": args.process is not None, "--clock": not clock_used,
             "--strict": bool(args.strict), "--skip-bad-lines": bool(args.skip_bad_lines)}
    return [f for f in NOT_USED[mode] if given[f]]


def _refuse_unused(args: argparse.Namespace, mode: str, what: str) -> None:
    refused = _given(args, mode)
    if refused:
        why = "; ".join(f"{f}: {NOT_USED[mode][f]}" for f in refused)
        raise ConfigError(f"hil export {what}: {', '.join(refused)} not used here ({why})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", nargs="?", type=Path, help="MCAP recording to export")
    parser.add_argument("--to", type=Path, required=True, metavar="FILE",
                        help="output file, format by suffix: " + ", ".join(frame_formats())
                        + " (python-can's can.Logger; .log = candump -L; .mf4 needs `pip install asammdf`), "
                        "or .mcap for a ROS 2 bag "
                        "(sensor_msgs/JointState, geometry_msgs/WrenchStamped, can_msgs/Frame, "
                        "rcl_interfaces/Log); with --from-candump the .mcap to write")
    parser.add_argument("--from-candump", type=Path, metavar="LOG", help="import this candump -L log instead")
    parser.add_argument("--bus", action="append",
                        help="only this bus (repeatable; default all; frame formats only)")
    parser.add_argument("--direction", choices=["rx", "tx"],
                        help="only frames received / sent (frame formats only)")
    parser.add_argument("--process", help="only frames seen by this process (frame formats); "
                        "process name to record under (import, default 'candump')")
    parser.add_argument("--clock", choices=["wall", "mono", "hw"], default=None,
                        help="timestamp to write (default wall; frame formats only, a ROS 2 bag "
                        "is always wall)")
    parser.add_argument("--strict", action="store_true",
                        help="refuse a truncated recording instead of exporting its readable part "
                        "(export only)")
    parser.add_argument("--skip-bad-lines", action="store_true",
                        help="import: skip malformed lines instead of stopping at the first")


def run(args: argparse.Namespace) -> int:
    if args.from_candump is not None:
        if args.recording is not None:
            raise ConfigError("hil export: give either a recording or --from-candump, not both")
        _refuse_unused(args, "import", "--from-candump")
        if args.to.suffix.lower() != ROS2_SUFFIX:
            raise ConfigError(f"hil export --from-candump: --to {args.to}: an import writes MCAP, "
                              f"give a {ROS2_SUFFIX} file")
        res = import_candump(args.from_candump, args.to, process=args.process or "candump",
                             on_error="skip" if args.skip_bad_lines else "stop")
        print(f"imported {res.frames} frames from {args.from_candump} into {res.path}")
        if res.error:
            print(f"warning: skipped bad lines, first: {res.error}", file=sys.stderr)
        return 0
    if args.recording is None:
        raise ConfigError("hil export: give a recording to export, or --from-candump LOG")
    if args.to.suffix.lower() == ROS2_SUFFIX:
        from hil.recording.ros2 import export_ros2

        _refuse_unused(args, "ros2", f"--to {args.to} (ROS 2 bag)")
        r2 = export_ros2(args.recording, args.to, strict=args.strict)
        if r2.source is not None and not r2.source.complete:
            print(f"warning: {r2.source.describe()}", file=sys.stderr)
        total = sum(r2.messages.values())
        print(f"wrote {total} messages on {len(r2.messages)} topics to {r2.path} (ROS 2, profile ros2)")
        return 0
    _refuse_unused(args, "frames", f"--to {args.to}")
    out = export_frames(args.recording, args.to, buses=args.bus, direction=args.direction,
                        process=args.process, clock=args.clock or "wall", strict=args.strict)
    if not out.source.complete:
        print(f"warning: {out.source.describe()}", file=sys.stderr)
    numbers = "".join(f", {b} = channel {n}" for b, n in out.channel_numbers.items())
    print(f"wrote {out.frames} frames to {out.path} ({out.fmt}{numbers})")
    if out.limits:
        skipped = f"; {out.skipped} frames left out" if out.skipped else ""
        print(f"note: {out.fmt} keeps {out.limits}{skipped}", file=sys.stderr)
    return 0
