"""The `hil` command: one entry point, one subcommand per job.

This module and `hil/apps/` are the composition root of the project: the only places in
`hil/` that import `controller` or `plant_fmu`. The CLI imports a subcommand's module only when that
subcommand runs, so `hil --help` stays fast and a broken optional piece cannot stop the
others. Each subcommand module provides `add_arguments(parser)` and `run(args) -> int`.
Wiring is explicit: a new subcommand is one line in `COMMANDS`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from hil.errors import HilError

FAST_EXIT = ("plant", "control")

# name -> (module, one-line help). Kept explicit on purpose: no scanning of packages.
COMMANDS: dict[str, tuple[str, str]] = {
    "build-fmu": ("plant_fmu.build", "build the arm + contact FMU (cached by a hash of its sources)"),
    "simulate-fmu": ("plant_fmu.simulate_cli", "simulate the FMU alone (free fall, resting, energy)"),
    "sim": ("hil.apps.sim", "run scenarios x controllers in the in-process closed loop"),
    "plant": ("hil.apps.plant", "plant process: emulated CiA 402 drives + F/T sensor around the FMU"),
    "scan": ("hil.apps.scan", "list the CANopen nodes on the buses and what hil control would "
             "accept, change or refuse (read-only, run first on a real bus)"),
    "control": ("hil.apps.control", "controller process: fixed-period read -> update -> write"),
    "sweep": ("hil.apps.sweep", "many runs from one spec on Dask: Parquet/CSV table, plots, resumable"),
    "run": ("hil.apps.run", "start plant + controller for a scenario and supervise them"),
    "demo": ("hil.apps.demo", "the README's main job: scenario 4.1, IFTC, over Zenoh on loopback"),
    "report": ("hil.apps.report", "jitter, bus-load and control report of an MCAP recording"),
    "replay": ("hil.apps.replay", "replay a recording: --check against the controller, or --onto a bus"),
    "export": ("hil.apps.export", "export a recording to any python-can log format or a ROS 2 bag, or import a candump log"),
    "bench": ("hil.bench", "run every benchmark and write docs/performance.md"),
}


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="HIL co-simulation of robot force control over CAN / Zenoh (see README.md).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    if not args_in or args_in[0] in {"-h", "--help"} or args_in[0] not in COMMANDS:
        parser = _build_parser()
        if args_in and args_in[0] not in {"-h", "--help"}:
            parser.print_usage(sys.stderr)
            print(f"hil: unknown command {args_in[0]!r}; choose from {', '.join(COMMANDS)}",
                  file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    name = args_in[0]
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(module_name)
    sub_parser = argparse.ArgumentParser(prog=f"hil {name}", description=help_text)
    module.add_arguments(sub_parser)
    args = sub_parser.parse_args(args_in[1:])
    try:
        rc = int(module.run(args))
    except HilError as exc:
        print(f"hil {name}: error: {exc}", file=sys.stderr)
        rc = 2
    except KeyboardInterrupt:
        print(f"hil {name}: interrupted", file=sys.stderr)
        rc = 130
    if name in FAST_EXIT and argv is None:
        # The node processes of `hil run` have closed their buses, session and recording:
        # skip the interpreter's teardown (0.7 s here, Zenoh's runtime threads), so the
        # supervisor returns soon after a child's death.
        sys.stdout.flush()
        sys.stderr.flush()
        logging.shutdown()
        os._exit(rc)
    return rc


if __name__ == "__main__":
    sys.exit(main())
