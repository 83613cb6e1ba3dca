"""`hil scan`: run first on a real bus. Lists the CANopen nodes that answer, and for a
scenario and layout prints what `hil control` would accept, change or refuse, before
anything moves (read-only: no NMT command, no SYNC, no SDO write; see hil.fieldbus.scan).

Exit code 0 when `hil control` would accept every device, 1 when it would refuse one, 2 on
a configuration error. Works over every transport `hil control` has: python-can
interfaces (`--transport config --bus-config`, socketcan, virtual) and Zenoh against
`hil plant`.
"""

from __future__ import annotations

import argparse

from hil.apps._common import (
    DEFAULT_LAYOUT,
    DEFAULT_TCP_ENDPOINT,
    layout_of,
    load_arms,
    scenario_of,
    sensors_of,
    setup_logging,
    transport_of,
)
from hil.errors import ConfigError
from hil.fieldbus.checks import joint_scaling
from hil.fieldbus.profile import EDS_PATH
from hil.fieldbus.scan import ScanReport, format_report, scan_bus
from hil.options import RunOptions, add_option_flags
from hil.transport.batch import wait_for_peer
from hil.transport.buses import TRANSPORTS, ZENOH_TRANSPORTS, open_layout_buses


def add_arguments(parser: argparse.ArgumentParser) -> None:
    p = parser
    p.add_argument("scenario", help="scenario name (hil/scenarios/*.toml) or path to a TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, as for hil control (repeatable)")
    p.add_argument("--layout", default=DEFAULT_LAYOUT,
                   help=f"bus layout name or TOML path (default {DEFAULT_LAYOUT})")
    p.add_argument("--transport", choices=TRANSPORTS, default="zenoh",
                   help="what carries the CAN frames (default zenoh: against hil plant)")
    p.add_argument("--endpoint", default=None,
                   help=f"Zenoh endpoint of hil plant (default {DEFAULT_TCP_ENDPOINT})")
    p.add_argument("--zenoh-config", default=None, help="your own Zenoh json5 config")
    p.add_argument("--key-prefix", default=None, help="Zenoh key prefix of the buses (default hil/can)")
    p.add_argument("--zenoh-transport", choices=ZENOH_TRANSPORTS, default=None,
                   help="Zenoh unicast transport, as for hil control")
    p.add_argument("--channels", default=None,
                   help="socketcan: layout bus -> interface, e.g. can0=can0,can1=can1")
    p.add_argument("--bus-config", default=None,
                   help="transport 'config': TOML with [buses.<name>] python-can settings per bus")
    # --heartbeat-ms, --consumer-heartbeat-ms, --sdo-timeout: defined once, as for hil control
    # (hil/options.py; scan's own --sdo-timeout default is options.SCAN_DEFAULTS, said why there).
    add_option_flags(p, "scan")
    p.add_argument("--listen", type=float, default=0.3,
                   help="how long to listen for boot-up / heartbeat frames per bus, s (default 0.3)")
    p.add_argument("--probe", default=None, metavar="IDS",
                   help="also ask these node ids for 0x1000 / 0x1018 on every bus, e.g. 1-127 or "
                        "8,9 (each silent id costs --sdo-timeout; default: only the layout's and "
                        "those heard)")
    p.add_argument("--peer-timeout", type=float, default=10.0,
                   help="Zenoh: how long to wait for hil plant's buses, s (default 10)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")


def run(args: argparse.Namespace) -> int:
    setup_logging(args.verbose)
    opts = RunOptions.from_args(args)  # the one validator of the shared flags
    for flag, value in (("--listen", args.listen), ("--peer-timeout", args.peer_timeout)):
        if not value > 0:
            raise ConfigError(f"{flag} {value:g}: must be > 0 s")
    probe = _probe_ids(args.probe)
    sc = scenario_of(args)
    layout = layout_of(args, sc)
    arm, _ = load_arms(sc)
    sensors = sensors_of(sc, arm)
    consumer_ms = opts.consumer_heartbeat_ms if opts.heartbeat_ms > 0 else 0
    raw, release = open_layout_buses(layout, transport_of(args), "controller")
    report = ScanReport([], [])
    try:
        for b in layout.buses:
            bus = raw[b.name]
            wait_for_peer(bus, args.peer_timeout)  # Zenoh: the plant's buses matched
            scaling = {nid: joint_scaling(sensors, j) for j, nid in zip(b.joints, b.node_ids, strict=True)}
            nodes, ft = scan_bus(bus, b, scaling, consumer_ms=consumer_ms,
                                 sdo_timeout_s=opts.sdo_timeout_s, listen_s=args.listen,
                                 eds_path=EDS_PATH, probe=probe)
            report.nodes += nodes
            report.ft += ft
    finally:
        for bus in raw.values():
            bus.shutdown()
        release()
    print(f"hil scan: layout {layout.name}, scenario {sc.scenario.name}, transport {args.transport}")
    print(format_report(report))
    return 1 if report.refused else 0


def _probe_ids(text: str | None) -> tuple[int, ...]:
    """`--probe 1-127` or `--probe 8,9,20-22` -> node ids (1..127)."""
    if not text:
        return ()
    ids: set[int] = set()
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            ids.update(range(int(lo, 0), int(hi or lo, 0) + 1))
    except ValueError:
        raise ConfigError(f"--probe {text!r}: give node ids like 1-127 or 8,9,20-22") from None
    if not ids or min(ids) < 1 or max(ids) > 127:
        raise ConfigError(f"--probe {text!r}: node ids are 1..127")
    return tuple(sorted(ids))
