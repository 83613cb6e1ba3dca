"""`hil replay run.mcap`: closed-loop regression check (`--check`) or frame playback (`--onto`).

--check: rebuild the run's scenario from the recording's metadata (plus `--set`
overrides), build the controller (the recording's "run" metadata names it; older
recordings need `--controller`), feed it the recorded feedback of every control cycle
and compare its torque commands with the recorded ones. Identical: exit 0. Different:
a readable diff (first divergent cycle, joints, magnitudes, how many cycles) and exit 1.
A user tests a controller change against a recording from real hardware this way.

--onto CHANNEL: send the recorded frames of the chosen IDs / buses / direction onto a
python-can bus (`--interface virtual|socketcan|zenoh|...`, or python-can's configuration)
at the recorded pace (`--speed`) or `--stepped`, like canplayer; bounded by the
recording's end, `--max-frames` and `--max-seconds`.

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.analysis.context import run_info
from hil.analysis.control import read_control_signals
from hil.analysis.replay import (
    compare_commands,
    format_diff,
    missed_cycles,
    parse_ids,
    play_frames,
    replay_commands,
    select_frames,
    velocity_from_position,
)
from hil.errors import ConfigError, RecordingError
from hil.fieldbus.layout import load_layout
from hil.progress import Progress
from hil.recording.reader import open_recording
from hil.scenario import CONTROLLER_KINDS, parse_overrides
from hil.transport.batch import wait_for_peer
from hil.transport.bus import BusSpec, open_bus


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="MCAP recording (the controller's for --check)")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true",
                      help="replay the recorded feedback through the controller and compare commands")
    mode.add_argument("--onto", metavar="CHANNEL",
                      help="play recorded frames onto this bus channel (e.g. vcan0)")
    g = parser.add_argument_group("--check")
    g.add_argument("--controller", choices=CONTROLLER_KINDS, default=None,
                   help="control law (default: the one the recording names; required if it names none)")
    g.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="change the recorded scenario, e.g. --set controller.k_p=600 (repeatable)")
    g.add_argument("--layout", default=None, help="bus layout (default: the recording's)")
    g.add_argument("--json", type=Path, default=None, help="write the comparison as JSON here")
    p = parser.add_argument_group("--onto")
    p.add_argument("--interface", default=None,
                   help="python-can interface: virtual, socketcan, zenoh, pcan, ... "
                        "(default: python-can's configuration, CAN_INTERFACE)")
    p.add_argument("--ids", default=None, help="IDs to play, e.g. 0x181,0x182 or 0x180-0x1ff (default all)")
    p.add_argument("--bus", action="append", default=None, help="recorded bus to take frames from (repeatable)")
    p.add_argument("--direction", choices=("rx", "tx", "both"), default="both",
                   help="recorded direction to play (default both)")
    p.add_argument("--process", default=None, help="only frames recorded by this process")
    p.add_argument("--speed", type=float, default=1.0, help="x recorded pace (default 1.0)")
    p.add_argument("--stepped", action="store_true", help="as fast as possible, no pauses")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--max-seconds", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--fd", action="store_true", default=None,
                   help="open the bus as CAN FD (default: when any selected frame is FD)")
    p.add_argument("--bitrate", type=int, default=None, help="nominal bit rate of the target bus, bit/s")
    p.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data-phase bit rate, bit/s")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh target: listen on this loopback endpoint (repeatable)")
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh target: connect to this loopback endpoint (repeatable)")
    p.add_argument("--wait-peer", type=float, default=5.0,
                   help="zenoh: wait up to this many seconds for a subscriber before playing")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")


def _progress(args: argparse.Namespace, what: str) -> Callable[[int, int], None]:
    """hil.progress: a bar in a terminal, a line per 25 % in a log."""
    bar = Progress(f"hil replay: {what}s", 0, unit=what)

    def say(done: int, total: int) -> None:
        bar.update_to(done, total)
        if done >= total:
            bar.close()
    return say


# long function: the replay check, one sequence (open, rebuild, replay, compare, a gap named).
def run_check(args: argparse.Namespace) -> int:
    from controller import make_controller
    from hil.analysis.wirelog import control_view, wire_cycles
    from hil.apps._common import load_arms
    from hil.sensors import SensorSuite

    rec = open_recording(args.recording, verify=True)  # damage known before the warning below
    if not rec.report.complete:
        print(f"hil replay: warning: {rec.report.describe()}; checking the readable part",
              file=sys.stderr)
    info = run_info(rec, parse_overrides(args.overrides))
    sc = info.scenario
    if sc is None:
        raise RecordingError(f"{args.recording}: no scenario metadata: cannot rebuild the controller")
    kind = args.controller or info.controller
    if kind is None:
        raise ConfigError(f"{args.recording} does not name its controller (run metadata has no "
                          f"'controller'): pass --controller {{{','.join(CONTROLLER_KINDS)}}}")
    layout = load_layout(args.layout, check=False) if args.layout else info.layout
    if layout is None:
        raise ConfigError(f"layout {info.layout_name!r} of the recording is unknown here: pass --layout")
    if info.process and info.process != "controller":
        print(f"hil replay: note: this is the {info.process}'s recording; frames as it saw them",
              file=sys.stderr)
    if info.controller and args.controller and args.controller != info.controller:
        print(f"hil replay: replaying with {args.controller}, recorded with {info.controller}",
              file=sys.stderr)
    t0 = time.perf_counter()
    view = control_view(wire_cycles(rec, layout, info.process or None))
    arm, ctrl_arm = load_arms(sc)
    sensors = SensorSuite.from_config(sc.sensors, arm)
    ctrl = make_controller(kind, sc.controller, ctrl_arm, sc.scenario.period_s)
    period_ns = round(sc.scenario.period_s * 1e9)
    missed = missed_cycles(rec, view)
    wire, tau = replay_commands(view, sensors, ctrl, period_ns,
                                differentiate_position=velocity_from_position(layout),
                                progress=None if args.quiet else _progress(args, "cycle"),
                                missed=missed)
    rec_nm = None
    gap: tuple[int, int] | None = None  # (last cycle before, first cycle after) a damaged gap
    try:
        sig = read_control_signals(rec)
        cyc = np.asarray(sig.cycle, dtype=np.int64)
        # Missed cycles have no step, so no float output: they are not a gap.
        stepped = np.array([k for k in range(view.n_cycles) if k not in missed], dtype=np.int64)
        steps = np.diff(cyc) if sig.n > 1 else np.zeros(0)
        jumps = np.nonzero(steps != 1)[0]
        jumps = np.array([i for i in jumps if not all(int(k) in missed for k in range(cyc[i] + 1, cyc[i + 1]))],
                         dtype=np.int64)
        if jumps.size and not rec.report.complete:
            i = int(jumps[0])
            gap = (int(cyc[i]), int(cyc[i + 1]))
        # The float outputs line up with the wire commands only if every stepped cycle was
        # recorded; a missed cycle's row is the held output on both sides.
        if gap is None and sig.n >= stepped.size and np.array_equal(cyc[:stepped.size], stepped):
            rec_nm = tau.copy()
            rec_nm[stepped] = sig.tau_request_nm[:stepped.size]
    except RecordingError:
        rec_nm = None
    if gap is not None:
        # Cycles lost to damage: after the gap the replayed controller lacks their feedback
        # and would "diverge"; compare what precedes it and name the gap as a gap.
        n_ok = gap[0] + 1
        diff = compare_commands(view.cmd_torque_permille[:n_ok], wire[:n_ok])
        print(format_diff(diff, period_s=sc.scenario.period_s))
        print(f"replay check: GAP: cycles {gap[0] + 1}..{gap[1] - 1} are missing from the recording "
              f"({rec.report.describe()}); only the {n_ok} cycles before the gap were compared")
        return 1
    diff = compare_commands(view.cmd_torque_permille, wire, rec_nm, tau if rec_nm is not None else None)
    text = format_diff(diff, period_s=sc.scenario.period_s)
    print(text)
    print(f"  controller {kind}, scenario {sc.scenario.name}, layout {layout.name}, "
          f"overrides {' '.join(args.overrides) or '-'}; {view.n_cycles} cycles replayed in "
          f"{time.perf_counter() - t0:.2f} s")
    if args.json is not None:
        from dataclasses import asdict
        args.json.write_text(json.dumps({**asdict(diff), "identical": diff.identical,
                                         "controller": kind, "overrides": args.overrides}, indent=1))
    return 0 if diff.identical else 1


def run_play(args: argparse.Namespace) -> int:
    rec = open_recording(args.recording, verify=True)  # damage known before the warning below
    if not rec.report.complete:
        print(f"hil replay: warning: {rec.report.describe()}; playing the readable part", file=sys.stderr)
    frames = select_frames(rec, parse_ids(args.ids), buses=args.bus,
                           direction=None if args.direction == "both" else args.direction,
                           process=args.process)
    if not frames:
        raise ConfigError(f"{args.recording}: no recorded frames match --ids {args.ids or 'all'}, "
                          f"--bus {args.bus or 'all'}, --direction {args.direction}")
    fd = args.fd if args.fd is not None else any(f.msg.is_fd for f in frames)
    spec = BusSpec(interface=args.interface, channel=args.onto, bitrate=args.bitrate, fd=fd or None,
                   data_bitrate=args.data_bitrate,
                   zenoh_listen=tuple(args.zenoh_listen) if args.zenoh_listen else None,
                   zenoh_connect=tuple(args.zenoh_connect) if args.zenoh_connect else None)
    bus = open_bus(spec, where="--onto")
    try:
        if args.wait_peer > 0:
            wait_for_peer(bus, args.wait_peer)
        res = play_frames(frames, bus, speed=args.speed, stepped=args.stepped,
                          max_frames=args.max_frames, max_s=args.max_seconds,
                          progress=None if args.quiet else _progress(args, "frame"))
    finally:
        bus.shutdown()
    print(f"played {res.sent} frames onto {args.interface or 'configured'}:{args.onto} in {res.wall_s:.3f} s "
          f"(recorded span {res.recorded_span_s:.3f} s, "
          + ("stepped" if args.stepped else f"speed {args.speed:g}, max lag {res.max_lag_us:.0f} us")
          + f"); stopped by {res.stopped_by}"
          + (f"; {res.skipped_error_frames} error frames skipped" if res.skipped_error_frames else ""))
    return 0


def run(args: argparse.Namespace) -> int:
    return run_check(args) if args.check else run_play(args)
