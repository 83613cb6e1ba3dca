"""`hil run <scenario>`: start the plant and controller processes, supervise, stop, report.

The program around the supervisor of hil/apps/_supervisor.py (shared with `hil demo`):
it logs, runs one supervised run and prints its summary, or the failure naming the
process, with the run's exit code. The supervisor's names stay importable from here
(`execute`, `add_arguments`, ...) for scripts that drive `hil run` in-process.
"""

from __future__ import annotations

import argparse
import sys

from hil.apps._common import setup_logging
from hil.apps._supervisor import (
    NODE_FIFO_PRIORITY,
    RunOutcome,
    add_arguments,
    execute,
    fifo_allowed,
    live_ports,
    options_of,
    print_summary,
)
from hil.errors import ConfigError

__all__ = ["NODE_FIFO_PRIORITY", "RunOutcome", "add_arguments", "execute", "fifo_allowed",
           "live_ports", "options_of", "print_summary", "run"]


def run(args: argparse.Namespace) -> int:
    setup_logging(args.verbose)
    if args.quiet and args.progress:
        raise ConfigError("-q/--quiet and --progress: choose one")
    outcome = execute(args, show_progress=(sys.stderr.isatty() or args.progress) and not args.quiet)
    if outcome.returncode != 0:
        print(f"hil run: {outcome.message}", file=sys.stderr)
        return outcome.returncode
    print("hil run: completed")
    print_summary(outcome)
    return 0
