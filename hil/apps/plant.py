"""`hil plant`: the plant process. Emulated CiA 402 drives and F/T sensor around the arm FMU.

It contains no controller: it answers SYNCs with TPDOs and sensor frames until the master
stops it (NMT stop) or SYNCs stop. Exit code 0 on a clean stop, 1 on a fault, timeout or
signal, 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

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
from hil.errors import ConfigError, HilError, Terminated
from hil.options import RunOptions, add_option_flags
from hil.plant.factory import make_fmu_plant
from hil.plant.node import PlantNode
from hil.procstats import RssSampler
from hil.transport.buses import open_layout_buses
from hil.transport.busset import BusSet

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    add_option_flags(parser, "plant")
    parser.add_argument("--summary-json", default=None, help="write the plant's run summary as JSON here")


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def on_sigterm(signum: int, _frame: object) -> NoReturn:
    """The supervisor's stop: raise once (later signals must not interrupt the clean-up)."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    raise Terminated(f"plant stopped by {signal.Signals(signum).name} (supervisor)")


# long function: the plant process's wiring, its release on every path and its summary, top-down.
def run(args: argparse.Namespace) -> int:
    """Exit codes: 0 clean stop (NMT stop by the master), 1 fault, timeout or signal, 2
    configuration refused. Whatever was opened is released on every path."""
    setup_logging(args.verbose)
    opts = RunOptions.from_args(args)  # the validator: exit 2 with the flag named
    tune_interpreter()
    pin_cpu(opts.cpu)
    hold_pm_qos(opts.cpu_dma_latency_us)
    sc = scenario_of(args, args.duration)
    layout = layout_of(args, sc)
    plan = fault_plan_of(args.faults, sc)
    arm, _ = load_arms(sc)
    sensors = sensors_of(sc, arm)
    rc = 0
    plant: Any = None
    rec = None
    raw: dict[str, can.BusABC] = {}
    release: Callable[[], None] = lambda: None  # noqa: E731
    buses: BusSet | None = None
    for s in STOP_SIGNALS:
        signal.signal(s, on_sigterm)
    try:
        plant = make_fmu_plant(sc, arm, opts.fmu)
        fmu_path = getattr(plant, "path", None)
        rec = open_recorder(args.record, sc, layout, args, "plant", fmu_path, cpu=opts.cpu,
                            live_port=args.live)
        raw, release = open_layout_buses(layout, transport_of(args), "plant")
        buses = BusSet(wrap_faults(lock_senders(raw, args.transport, "plant", rec), plan, "plant", rec),
                       recorder=rec, process="plant")
        node = PlantNode(sc, layout, buses, plant, sensors, recorder=rec,
                         rpdo_timeout_syncs=opts.rpdo_timeout_syncs,
                         sync_timeout_ms=opts.sync_timeout_ms,
                         bus_timing=opts.bus_timing == "model", gc_mode=opts.gc)
        rss = RssSampler(interval_s=0.5).start()
        try:
            result = node.run(idle_timeout_s=opts.idle_timeout_s)
        finally:
            rss.stop()
        mem = rss.steady_growth()
        print(f"plant: {result.cycles} cycles, {result.syncs} SYNCs, t = {result.t_s:.3f} s; "
              f"{result.reason}; {mem.summary()}", file=sys.stderr)
        if args.summary_json:
            Path(args.summary_json).write_text(json.dumps({
                "plant_cycles": result.cycles, "plant_peak_rss_mib": round(mem.peak_rss_kib / 1024, 1),
                "plant_rss_growth_kib_min": round(mem.growth_kib_per_min, 1),
                "plant_rss_change_kib": mem.end_rss_kib - mem.start_rss_kib,
                "plant_rss_window_s": round(mem.duration_s, 1),
                **{f"plant_{k}": v for k, v in node.gc.summary().items()}}))
    except ConfigError as exc:
        print(f"hil plant: error: {exc}", file=sys.stderr)
        rc = 2
    except (HilError, Terminated) as exc:
        if rec is not None:
            rec.event("plant_error", str(exc), level="error", process="plant")
        print(f"hil plant: error: {exc}", file=sys.stderr)
        rc = 1
    finally:
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        if buses is not None:
            buses.close()
        else:
            for b in raw.values():
                b.shutdown()
        release()
        if plant is not None:
            plant.close()
        if rec is not None:
            rec.close()
    return rc
