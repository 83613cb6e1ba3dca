"""`hil demo`: the README's main job. Scenario 4.1 (plane, stiffness switching) with IFTC,
plant and controller as two processes over Zenoh on loopback, lock-step, recorded to MCAP.

After the run it checks the HIL against the in-process closed loop (the same scenario and
seeds must give the same wire values, bit for bit), prints the control metrics and writes
the paper-style plots and the recording's report. Everything lands in `--out`
(default out/demo).

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from hil.apps._common import add_live_argument, setup_logging
from hil.apps._supervisor import add_arguments as add_run_arguments
from hil.apps._supervisor import execute, print_summary
from hil.errors import HilError
from hil.options import RunOptions, add_option_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="plane_4_1", help="scenario (default plane_4_1)")
    parser.add_argument("--controller", default="iftc", choices=("iftc", "ic", "avic"),
                        help="control law (default iftc)")
    parser.add_argument("--duration", type=float, default=None,
                        help="simulated seconds (default: the scenario's, 8 s for plane_4_1)")
    parser.add_argument("--transport", default="zenoh", choices=("zenoh", "virtual", "socketcan"),
                        help="default zenoh on loopback")
    parser.add_argument("--layout", default="canfd_1bus",
                        help="bus layout name (hil/data/layouts) or TOML path (default canfd_1bus)")
    parser.add_argument("--out", type=Path, default=Path("out/demo"),
                        help="output directory: recordings, plots, report (default out/demo)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario field, e.g. --set controller.k_p=600 (repeatable)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level (the run's too)")
    add_option_flags(parser, "run")
    add_live_argument(parser)


def _run_args(args: argparse.Namespace) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_run_arguments(p)
    argv = [args.scenario, "--controller", args.controller, "--transport", args.transport,
            "--layout", args.layout, "--out", str(args.out)] + ([] if args.quiet else ["--progress"])
    for o in args.overrides:
        argv += ["--set", o]
    if args.verbose:
        argv.append("-v")
    argv += RunOptions.from_args(args).to_argv("run")
    if args.duration is not None:
        argv += ["--set", f"scenario.duration_s={args.duration}"]
    if args.live is not None:
        argv += ["--live", str(args.live)]
    return p.parse_args(argv)


# long function: the demo's steps in the order the README describes.
def run(args: argparse.Namespace) -> int:
    from hil.analysis.metrics import markdown_table
    from hil.analysis.sim_plots import plot_scenario
    from hil.analysis.wirelog import control_view, wire_cycles
    from hil.apps._simulate import metrics_of, run_one
    from hil.fieldbus.layout import load_layout
    from hil.model import load_arm
    from hil.recording.reader import open_recording
    from hil.scenario import load_scenario, parse_overrides
    from hil.sensors import SensorSuite

    setup_logging(args.verbose)
    rargs = _run_args(args)
    sc = load_scenario(rargs.scenario, parse_overrides(rargs.overrides))
    print(f"hil demo: {sc.scenario.name} ({sc.scenario.duration_s:g} s at {sc.scenario.period_s * 1e3:g} ms), "
          f"{args.controller.upper()}, plant and controller processes over {args.transport}, "
          f"layout {args.layout}, {rargs.mode}", file=sys.stderr)
    outcome = execute(rargs, show_progress=not args.quiet)
    if outcome.returncode != 0:
        print(f"hil demo: the HIL run failed: {outcome.message}", file=sys.stderr)
        return outcome.returncode
    print("\n## HIL run", flush=True)
    print_summary(outcome)

    print("\nreference: the same scenario in the in-process closed loop ...", file=sys.stderr)
    t0 = time.perf_counter()
    trace = run_one(sc, args.controller, progress=not args.quiet)
    ref_s = time.perf_counter() - t0
    layout = load_layout(args.layout, check=False)
    try:
        cv = control_view(wire_cycles(open_recording(outcome.out_dir / "controller.mcap"), layout,
                                      "controller"))
    except HilError as exc:
        print(f"hil demo: cannot read the recording back: {exc}", file=sys.stderr)
        return 1
    sensors = SensorSuite.from_config(sc.sensors, load_arm())
    n = min(cv.n_cycles, trace.tau_cmd_wire.shape[0])
    same_cmd = cv.n_cycles == trace.tau_cmd_wire.shape[0] and np.array_equal(cv.cmd_torque_permille,
                                                                             trace.tau_cmd_wire)
    same_q = np.array_equal(cv.position_counts[:n], sensors.encoder.encode_position(trace.q_rad[:n]))
    print("\n## Determinism: HIL (two processes, bus) vs in-process closed loop")
    print(f"  cycles compared           {n}")
    print(f"  torque commands (0x6071)  {'identical, bit for bit' if same_cmd else 'DIFFER'}")
    print(f"  joint positions (0x6064)  {'identical, bit for bit' if same_q else 'DIFFER'}")
    print(f"  closed loop wall time     {ref_s:.2f} s")

    row = metrics_of(sc, args.controller, trace)
    print("\n## Control metrics of the in-process closed loop (" + sc.scenario.name + ", "
          + args.controller.upper() + "): the TRUE contact force, the band max(2 % F_d, 0.1 N)\n"
          "(the report below gives the HIL run's metrics twice: on the MEASURED F/T force, "
          "filtered, with a noise-aware band, and on the plant's truth)\n")
    print(markdown_table([row]))
    pngs = plot_scenario(outcome.out_dir, sc.scenario.name, {args.controller: trace},
                         normal=sc.environment.normal, side=sc.environment.material_side,
                         desired_force_n=sc.task.desired_force_n, events_s=sc.events_s())
    report_note = ""
    try:
        from hil.apps._report import report_recording
    except ImportError:
        report_note = ""
    else:
        report_recording(outcome.out_dir / "controller.mcap", outcome.out_dir / "report", quiet=args.quiet)
        report_note = f"; report: {outcome.out_dir / 'report'}"
    print(f"\nwrote {len(pngs)} plot(s) and the MCAP recordings to {outcome.out_dir}{report_note}")
    return 0 if (same_cmd and same_q) else 1
