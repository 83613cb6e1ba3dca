"""Arguments and wiring shared by `hil plant`, `hil control`, `hil run` and `hil demo`.

Both processes of a run are started with the same scenario, overrides, layout and transport
arguments, so they agree on scaling, timing and buses by construction; `hil run` passes its
own arguments through to both.

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
from pathlib import Path

import can

from hil.errors import ConfigError
from hil.fieldbus.layout import Layout, load_layout
from hil.fieldbus.profile import EDS_PATH
from hil.model import ArmModel, load_arm
from hil.options import RunOptions
from hil.recording.provenance import attachment_from_file, collect_provenance
from hil.recording.recorder import Recorder
from hil.scenario import Scenario, load_scenario, parse_overrides
from hil.sensors import SensorSuite
from hil.transport.buses import TRANSPORTS, ZENOH_TRANSPORTS, TransportConfig, parse_channel_map
from hil.transport.faults import FaultPlan

log = logging.getLogger(__name__)

DEFAULT_LAYOUT = "canfd_1bus"
DEFAULT_TCP_ENDPOINT = "tcp/127.0.0.1:7447"
# The shipped watchdog defaults (hil.options.RunOptions), named for tools/reliability.py.
HEARTBEAT_MS = RunOptions.heartbeat_ms
CONSUMER_HEARTBEAT_MS = RunOptions.consumer_heartbeat_ms
FEEDBACK_TIMEOUT_S = RunOptions.feedback_timeout_s
GIL_SWITCH_INTERVAL_S = 50e-6


def add_run_arguments(p: argparse.ArgumentParser, *, per_process: bool = True) -> None:
    """Scenario, layout and transport flags (the run options are `hil.options`'); a
    process (`per_process`) also gets `--record`."""
    p.add_argument("scenario", help="scenario name (hil/scenarios/*.toml) or path to a TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set scenario.duration_s=2 (repeatable)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds (= --set scenario.duration_s=S; default: the scenario's)")
    p.add_argument("--layout", default=DEFAULT_LAYOUT,
                   help=f"bus layout name (hil/data/layouts) or TOML path (default {DEFAULT_LAYOUT})")
    p.add_argument("--transport", choices=TRANSPORTS, default="zenoh",
                   help="what carries the CAN frames (default zenoh on loopback)")
    p.add_argument("--endpoint", default=None,
                   help="Zenoh endpoint: the plant listens, the controller connects (loopback; "
                        f"`hil run`: a unix socket in a private run directory, else {DEFAULT_TCP_ENDPOINT})")
    p.add_argument("--zenoh-config", default=None, help="your own Zenoh json5 config (routers, TLS)")
    p.add_argument("--key-prefix", default=None,
                   help="Zenoh key prefix of the buses (default hil/can; `hil run`: hil/can/run<pid>)")
    p.add_argument("--zenoh-transport", choices=ZENOH_TRANSPORTS, default=None,
                   help="Zenoh unicast transport: 'lowlatency' (default without --zenoh-config: "
                        "put() writes to the socket itself, 1.2x faster lock-step here) or "
                        "'universal' (Zenoh's default: batching pipeline, QoS priorities); with "
                        "--zenoh-config the file decides unless this is given")
    p.add_argument("--channels", default=None,
                   help="socketcan: layout bus -> interface, e.g. can0=vcan0,can1=vcan1 (default vcanN)")
    p.add_argument("--bus-config", default=None,
                   help="transport 'config': TOML with [buses.<name>] python-can settings per bus")
    if per_process:
        p.add_argument("--record", type=Path, default=None, help="write this process's MCAP here")
    p.add_argument("--faults", type=Path, default=None,
                   help="fault plan TOML: one [faults] table whose [[faults.rule]] entries say "
                        "process = plant / controller / both (docs/faults.md); replaces the "
                        "scenario's [faults]")
    add_live_argument(p)
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")


LIVE_PORT = 8765  # Foxglove's default WebSocket port


def add_live_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--live", type=int, nargs="?", const=LIVE_PORT, default=None, metavar="PORT",
                   help=f"live view: serve the recording's channels over the Foxglove WebSocket "
                        f"protocol on 127.0.0.1:PORT (default {LIVE_PORT}; open "
                        f"ws://127.0.0.1:PORT in Foxglove); hil run / demo: the controller's on "
                        f"PORT, the plant's on PORT+1. Served by the recorder's writer process, "
                        f"off the control path; needs recording on")


def check_live_port(port: int) -> None:
    """Refuse a --live port that cannot be served (out of range, already taken)."""
    import socket

    if not 0 < port < 65536:
        raise ConfigError(f"--live {port}: a TCP port is 1..65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise ConfigError(f"--live {port}: cannot serve on 127.0.0.1:{port} ({exc}); "
                              "choose another port") from exc


def tune_interpreter() -> None:
    """Hand the GIL over quickly: a frame arrives on a transport thread (Zenoh callback,
    bus reader) and the loop thread waits for the GIL; with CPython's default 5 ms switch
    interval that wait dominated the round trip."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(processName)s %(name)s %(levelname)s: %(message)s")


def scenario_of(args: argparse.Namespace, duration_s: float | None = None) -> Scenario:
    """The scenario with its `--set` overrides; `duration_s` (a `--duration` flag) last."""
    overrides = parse_overrides(args.overrides)
    if duration_s is not None:
        if not (duration_s > 0 and math.isfinite(duration_s)):
            raise ConfigError(f"--duration {duration_s:g}: must be a finite number of seconds > 0")
        overrides.append(("scenario.duration_s", repr(float(duration_s))))
    return load_scenario(args.scenario, overrides)


def layout_of(args: argparse.Namespace, sc: Scenario) -> Layout:
    """The layout, checked at the scenario's period (a layout file states the period it was
    designed for; what matters is whether its frames fit the period actually run)."""
    layout = load_layout(args.layout, check=False)
    layout.check(round(sc.scenario.period_s * 1e9))
    return layout


def transport_of(args: argparse.Namespace) -> TransportConfig:
    # A transport flag for another transport would be accepted and then do nothing: refuse it.
    unused = [flag for flag, value, kinds in (
        ("--channels", args.channels, ("socketcan",)), ("--bus-config", args.bus_config, ("config",)),
        ("--zenoh-config", args.zenoh_config, ("zenoh",)),
        ("--zenoh-transport", args.zenoh_transport, ("zenoh",)), ("--endpoint", args.endpoint, ("zenoh",)),
        ("--key-prefix", args.key_prefix, ("zenoh",))) if value is not None and args.transport not in kinds]
    if unused:
        raise ConfigError(f"{', '.join(unused)}: not for --transport {args.transport}")
    zt = args.zenoh_transport
    return TransportConfig(kind=args.transport, zenoh_endpoint=args.endpoint or DEFAULT_TCP_ENDPOINT,
                           zenoh_config=args.zenoh_config, key_prefix=args.key_prefix or "hil/can",
                           zenoh_lowlatency=None if zt is None else zt == "lowlatency",
                           socketcan_channels=parse_channel_map(args.channels),
                           bus_config=args.bus_config)


def sensors_of(sc: Scenario, arm: ArmModel) -> SensorSuite:
    if sc.sensors.encoder.ideal or sc.sensors.torque.ideal or sc.sensors.ft.ideal:
        raise ConfigError("ideal sensor models carry float bit patterns and cannot go on a real "
                          "CAN frame; set sensors.*.ideal = false for a HIL run (use `hil sim` for ideal)")
    return SensorSuite.from_config(sc.sensors, arm)


def hold_pm_qos(latency_us: int | None) -> None:
    """--cpu-dma-latency-us: refused cleanly (exit 2) when the device cannot be written."""
    if latency_us is None:
        return
    from hil.control.process_rt import hold_cpu_dma_latency

    step = hold_cpu_dma_latency(latency_us)
    if step.status != "applied":
        raise ConfigError(f"--cpu-dma-latency-us {latency_us}: {step.status}: {step.message}")


def pin_cpu(cpu: int | None) -> None:
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as exc:
            raise ConfigError(f"--cpu {cpu}: cannot pin this process ({exc})") from exc


def open_recorder(path: Path | None, sc: Scenario, layout: Layout, args: argparse.Namespace,
                  process: str, fmu_path: Path | None = None, cpu: int | None = None,
                  live_port: int | None = None) -> Recorder | None:
    """This process's recorder (None without a path); `live_port`: also serve its channels
    live (Foxglove WebSocket on 127.0.0.1)."""
    if path is None:
        if live_port is not None:
            raise ConfigError(f"--live {live_port}: the live view serves the recording's channels; "
                              "give --record FILE (hil run: drop --no-record)")
        return None
    if live_port is not None:
        check_live_port(live_port)
    path.parent.mkdir(parents=True, exist_ok=True)
    md = collect_provenance(fmu_path=fmu_path)
    sc_dict = dataclasses.asdict(sc)
    sc_dict["faults"] = sc.faults.to_mapping()  # in its TOML form, so it loads back
    md["scenario"] = {"name": sc.scenario.name, "json": json.dumps(sc_dict)}
    md["run"] = {"process": process, "layout": layout.name, "transport": args.transport,
                 "controller": str(getattr(args, "controller", "")), "mode": str(getattr(args, "mode", "")),
                 "overrides": json.dumps(args.overrides), "period_ns": str(round(sc.scenario.period_s * 1e9))}
    attachments = [attachment_from_file(EDS_PATH, "text/plain")]
    dbc = EDS_PATH.parent / f"{layout.name}.dbc"
    if dbc.is_file():
        attachments.append(attachment_from_file(dbc, "text/plain"))
    # The writer process goes to another CPU than the pinned loop (`cpu`). On its loop's CPU
    # it cut the real-time round trip's tail (it stalls the process it shares a CPU with:
    # this kernel does not preempt system calls; docs/performance.md), but at SCHED_IDLE
    # beside a SCHED_FIFO controller it fell behind and dropped records (a 115 s soak; a 30 s
    # soak in CI lacked 2 frames in the controller's file): nothing may be lost.
    n_cpu = os.cpu_count() or 1
    writer_cpu = (cpu + 1) % n_cpu if cpu is not None and n_cpu > 1 else None
    return Recorder(path, metadata=md, attachments=attachments, cpu=writer_cpu, live_port=live_port)


def fault_plan_of(path: Path | None, sc: Scenario) -> FaultPlan:
    """The run's fault plan: the `--faults` file, else the scenario's `[faults]` table.
    Every rule must say whose buses it is injected on (`process`)."""
    from hil.transport.faults import FaultPlan

    plan = FaultPlan.from_file(path) if path is not None else sc.faults
    where = f"--faults {path}: faults" if path is not None else "scenario faults"
    plan.require_processes(where)
    return plan


def wrap_faults(raw: dict[str, can.BusABC], plan: FaultPlan, process: str,
                rec: Recorder | None) -> dict[str, can.BusABC]:
    """Wrap this process's buses in FaultyBus when the plan has rules for it; every
    injected fault becomes an MCAP event."""
    if not plan.for_process(process):
        return raw
    from hil.transport.faults import FaultEvent, FaultyBus

    def on_event(e: FaultEvent) -> None:
        if rec is not None:
            rec.event("fault_injected", e.message(), level="warning", process=process)

    log.info("fault plan: %d rule(s) on the %s's buses", sum(
        r.injected_by(process) for r in plan.rules), process)
    return {name: FaultyBus(b, plan, on_event=on_event, name=name, process=process)
            for name, b in raw.items()}


def lock_senders(raw: dict[str, can.BusABC], kind: str, process: str,
                 rec: Recorder | None) -> dict[str, can.BusABC]:
    """Zenoh: each bus accepts frames from the run's peer only (hil.transport.senderlock);
    a stranger's frame is refused, recorded as a `stranger_frames` event and stops the run."""
    if kind != "zenoh":
        return raw
    from hil.transport.senderlock import SenderLock

    def on_stranger(sender_id: int, msg: can.Message) -> None:
        if rec is not None:
            rec.event("stranger_frames", f"{process}: frame 0x{msg.arbitration_id:X} from sender "
                      f"{sender_id:016x}, not the run's peer: refused, run stopped",
                      level="error", process=process)

    return {name: SenderLock(b, name=name, on_stranger=on_stranger) for name, b in raw.items()}


def load_arms(sc: Scenario) -> tuple[ArmModel, ArmModel]:
    """The plant's arm and the controller's model of it (which may carry another payload)."""
    return load_arm(), load_arm(payload_mass_kg=sc.controller_model.payload_mass_kg)
