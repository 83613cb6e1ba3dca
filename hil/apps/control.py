"""`hil control`: the controller process. Configures the drives over SDO, enables them, runs
the chosen control law at a fixed period (lock-step or real time) over the buses.

Exit code 0 on a completed run, 3 on a safe stop (watchdog, drive fault, limit), 1 on any
other error; the arm is commanded torque-off in every case.

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys

from hil.apps._common import (
    add_run_arguments,
    hold_pm_qos,
    layout_of,
    load_arms,
    open_recorder,
    pin_cpu,
    scenario_of,
    sensors_of,
    setup_logging,
    transport_of,
    tune_interpreter,
    wrap_faults,
)
from hil.control.node import ControllerNode, SafetyLimits, result_summary
from hil.control.rt import RtConfig, apply_process_rt
from hil.errors import ConfigError, HilError, SafetyStop
from hil.procstats import RssSampler
from hil.transport.buses import open_layout_buses
from hil.transport.busset import BusSet


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--controller", default="iftc", choices=("iftc", "ic", "avic"),
                        help="control law (default iftc)")
    parser.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"),
                        help="lockstep: next cycle when feedback is in (deterministic); "
                             "realtime: absolute deadlines at the scenario period")
    parser.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                        help="real-time mode: SCHED_FIFO priority (needs root / CAP_SYS_NICE)")
    parser.add_argument("--mlockall", action="store_true", help="lock memory (no page faults mid-run)")
    parser.add_argument("--feedback-timeout", type=float, default=5.0,
                        help="lock-step: give up when a cycle's feedback takes longer, s")
    parser.add_argument("--watchdog-cycles", type=int, default=None,
                        help="real-time: safe stop after this many cycles of missing feedback "
                             "(default: the scenario's safety.watchdog_cycles, 3)")
    parser.add_argument("--heartbeat-ms", type=int, default=50,
                        help="the master's CANopen heartbeat period (node 0x7F), ms (0: none)")
    parser.add_argument("--consumer-heartbeat-ms", type=int, default=500,
                        help="written to every drive's 0x1016: it faults (EMCY 0x8130) when the "
                             "master's heartbeat is missing this long, ms (0: not written)")
    parser.add_argument("--sdo-timeout", type=float, default=2.0,
                        help="SDO answer timeout during set-up, s (default 2; real drives answer in ms, "
                             "an emulated plant on a loaded or emulated machine can take longer)")
    parser.add_argument("--boot-timeout", type=float, default=30.0,
                        help="how long to wait for every drive's boot-up and then for OPERATION "
                             "ENABLED, s (default 30; drives whose firmware boots slowly, or an "
                             "emulated plant that starts slowly, need more)")
    parser.add_argument("--summary-json", default=None, help="write the run summary as JSON here")


def _progress(done: int, total: int) -> None:
    # One line per step: `hil run` reads the last one from our log to draw its progress bar.
    print(f"progress {done}/{total}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from controller import make_controller

    setup_logging(args.verbose)
    for flag, value in (("--boot-timeout", args.boot_timeout), ("--sdo-timeout", args.sdo_timeout),
                        ("--feedback-timeout", args.feedback_timeout)):
        if not value > 0:
            raise ConfigError(f"{flag} {value:g}: must be > 0 s")
    tune_interpreter()
    pin_cpu(args.cpu)
    hold_pm_qos(args.cpu_dma_latency_us)
    sc = scenario_of(args)
    layout = layout_of(args, sc)
    arm, ctrl_arm = load_arms(sc)
    sensors = sensors_of(sc, arm)
    controller = make_controller(args.controller, sc.controller, ctrl_arm, sc.scenario.period_s)
    rt = RtConfig(period_ns=round(sc.scenario.period_s * 1e9),
                  cpu_affinity=(args.cpu,) if args.cpu is not None else None,
                  sched_fifo_priority=args.fifo if args.mode == "realtime" else None,
                  mlockall=args.mlockall)
    rec = open_recorder(args.record, sc, layout, args, "controller")
    raw, release = open_layout_buses(layout, transport_of(args), "controller")
    if args.mode == "realtime":
        # After the transport's threads exist: SCHED_FIFO and timer slack apply to this (the
        # loop) thread and are inherited by threads created later. Zenoh's runtime threads
        # running SCHED_FIFO at the loop's priority on its CPU starved each other for tens of ms.
        report = apply_process_rt(rt)
        print(report.summary(), file=sys.stderr)
    buses = BusSet(wrap_faults(raw, args.faults, "controller", rec), recorder=rec, process="controller")
    safety_cfg = sc.safety
    if args.watchdog_cycles is not None:
        safety_cfg = dataclasses.replace(safety_cfg, watchdog_cycles=args.watchdog_cycles)
    rc = 0

    def _on_term(_sig: int, _frame: object) -> None:
        # `hil run` stops us with SIGTERM when the plant fails: raise once, so the loop's
        # handler commands the safe stop; later SIGTERMs must not interrupt that clean-up.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise SafetyStop("terminated by SIGTERM (supervisor stop)")

    signal.signal(signal.SIGTERM, _on_term)
    try:
        node = ControllerNode(sc, layout, buses, controller, sensors, recorder=rec, mode=args.mode,
                              rt=rt, feedback_timeout_s=args.feedback_timeout,
                              watchdog_cycles=safety_cfg.watchdog_cycles, progress=_progress,
                              safety=SafetyLimits.from_config(safety_cfg, ctrl_arm),
                              heartbeat_ms=args.heartbeat_ms,
                              consumer_heartbeat_ms=args.consumer_heartbeat_ms if args.heartbeat_ms > 0 else 0,
                              sdo_timeout_s=args.sdo_timeout, boot_timeout_s=args.boot_timeout,
                              gc_mode=args.gc)
        rss = RssSampler(interval_s=0.5).start()
        outcome, reason = "completed", ""
        try:
            result = node.run(sc.n_steps)
        except SafetyStop as exc:
            outcome, reason, rc = "safe_stop", str(exc), 3
        except HilError as exc:
            outcome, reason, rc = "error", f"{type(exc).__name__}: {exc}", 1
        finally:
            rss.stop()
        mem = rss.steady_growth()
        base = dict(result_summary(result)) if outcome == "completed" else dict(node.partial_summary())
        summary = dict(base, outcome=outcome, reason=reason, controller=args.controller,
                       scenario=sc.scenario.name, layout=layout.name, transport=args.transport,
                       anomalies=dict(node.anomalies),
                       **node.gc.summary(),
                       controller_peak_rss_mib=round(mem.peak_rss_kib / 1024, 1),
                       controller_rss_growth_kib_min=round(mem.growth_kib_per_min, 1),
                       # The slope of a short run extrapolates its warm-up: say over what
                       # window, and by how much in all, RSS actually changed.
                       controller_rss_change_kib=mem.end_rss_kib - mem.start_rss_kib,
                       controller_rss_window_s=round(mem.duration_s, 1))
        if outcome == "completed":
            print("control: " + ", ".join(f"{k}={v}" for k, v in summary.items()), file=sys.stderr)
        elif outcome == "safe_stop":
            print(f"hil control: SAFE STOP: {reason}", file=sys.stderr)
        else:
            print(f"hil control: error: {reason}", file=sys.stderr)
        if args.summary_json:
            with open(args.summary_json, "w") as f:
                json.dump(summary, f, indent=1)
    except SafetyStop as exc:
        print(f"hil control: SAFE STOP: {exc}", file=sys.stderr)
        rc = 3
    except HilError as exc:
        print(f"hil control: error: {exc}", file=sys.stderr)
        rc = 1
    finally:
        buses.close()
        release()
        if rec is not None:
            rec.close()
    return rc
