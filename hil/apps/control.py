"""`hil control`: the controller process. Configures the drives over SDO, enables them, runs
the chosen control law at a fixed period (lock-step or real time) over the buses.

Exit code 0 on a completed run, 3 on a safe stop (watchdog, drive fault, limit, a signal),
2 on a configuration error, 1 on any other error; the arm is commanded torque-off in
every case, and every bus, session and recording opened is released on every path.

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from collections.abc import Callable

import can

from hil.apps._common import (
    add_run_arguments,
    fault_plan_of,
    hold_pm_qos,
    layout_of,
    load_arms,
    lock_senders,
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
from hil.control.pacing import RtConfig
from hil.control.process_rt import apply_process_rt
from hil.errors import ConfigError, HilError, SafetyStop
from hil.options import RunOptions, add_option_flags
from hil.procstats import RssSampler
from hil.transport.buses import open_layout_buses
from hil.transport.busset import BusSet


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--controller", default="iftc", choices=("iftc", "ic", "avic"),
                        help="control law (default iftc)")
    add_option_flags(parser, "control")
    parser.add_argument("--summary-json", default=None, help="write the run summary as JSON here")


def _progress(done: int, total: int) -> None:
    # One line per step: `hil run` reads the last one from our log to draw its progress bar.
    print(f"progress {done}/{total}", file=sys.stderr, flush=True)


def _on_stop_signal(signum: int, _frame: object) -> None:
    # `hil run` stops us with SIGTERM when the plant fails (and SIGINT / SIGHUP come from a
    # terminal): raise once, so the loop's handler commands the safe stop (torque off,
    # then NMT stop); later signals must not interrupt that clean-up.
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    raise SafetyStop(f"terminated by {signal.Signals(signum).name} (supervisor stop)")


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


# long function: the controller process's wiring and its summary, one sequence to read top-down.
def run(args: argparse.Namespace) -> int:
    """Exit codes (README "Exit codes"): 0 completed, 1 error while running, 2
    configuration refused, 3 safe stop. Whatever was opened is released on every path."""
    from controller import make_controller

    setup_logging(args.verbose)
    opts = RunOptions.from_args(args)  # the validator: exit 2 with the flag named
    tune_interpreter()
    pin_cpu(opts.cpu)
    hold_pm_qos(opts.cpu_dma_latency_us)
    sc = scenario_of(args, args.duration)
    layout = layout_of(args, sc)
    plan = fault_plan_of(args.faults, sc)
    arm, ctrl_arm = load_arms(sc)
    sensors = sensors_of(sc, arm)
    controller = make_controller(args.controller, sc.controller, ctrl_arm, sc.scenario.period_s)
    # for_rate_hz: the spin margin shrinks with short periods (200 us is refused at 0.2 ms).
    rt = RtConfig.for_rate_hz(1.0 / sc.scenario.period_s,
                              cpu_affinity=(opts.cpu,) if opts.cpu is not None else None,
                              sched_fifo_priority=opts.fifo_priority, mlockall=opts.mlockall)
    rc = 0
    rec = None
    raw: dict[str, can.BusABC] = {}
    release: Callable[[], None] = lambda: None  # noqa: E731
    buses: BusSet | None = None
    for s in STOP_SIGNALS:
        signal.signal(s, _on_stop_signal)
    try:
        rec = open_recorder(args.record, sc, layout, args, "controller", cpu=opts.cpu,
                            live_port=args.live)
        raw, release = open_layout_buses(layout, transport_of(args), "controller")
        if opts.mode == "realtime":
            # After the transport's threads exist: SCHED_FIFO and timer slack apply to this (the
            # loop) thread and are inherited by threads created later. Zenoh's runtime threads
            # running SCHED_FIFO at the loop's priority on its CPU starved each other for tens of ms.
            report = apply_process_rt(rt)
            print(report.summary(), file=sys.stderr)
        buses = BusSet(wrap_faults(lock_senders(raw, args.transport, "controller", rec), plan,
                                   "controller", rec), recorder=rec, process="controller")
        node = ControllerNode(sc, layout, buses, controller, sensors, options=opts, recorder=rec,
                              rt=rt, progress=_progress,
                              safety=SafetyLimits.from_config(sc.safety, ctrl_arm,
                                                              watchdog_cycles=opts.watchdog_cycles))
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
    except ConfigError as exc:
        print(f"hil control: error: {exc}", file=sys.stderr)
        rc = 2
    except HilError as exc:
        print(f"hil control: error: {exc}", file=sys.stderr)
        rc = 1
    finally:
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)  # the clean-up below runs to its end
        if buses is not None:
            buses.close()
        else:
            for b in raw.values():
                b.shutdown()
        release()
        if rec is not None:
            rec.close()
    return rc
