"""`hil report run.mcap`: jitter, overruns, bus load, control metrics, PNG plots and an HTML page.

Works on one process's recording from any transport; a controller recording alone (real
hardware: no plant process) is enough. A `plant.mcap` beside `controller.mcap` adds the
plant's timing. A truncated file is reported up to where it breaks. The short table goes
to stdout, progress to stderr; the plots, report.json and report.html to `--out`
(default `<recording>_report/` beside the file). See docs/analysis.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.apps._report import report_recording


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="MCAP recording (controller.mcap, or any process's)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the PNGs, report.json and report.html "
                             "(default <recording stem>_report beside the recording)")
    parser.add_argument("--plant", type=Path, default=None,
                        help="the plant's recording (default: plant.mcap beside controller.mcap, if any)")
    parser.add_argument("--no-plant", action="store_true", help="ignore a plant.mcap beside the file")
    parser.add_argument("--controller", default=None,
                        help="control law name for the tables, if the recording does not say")
    parser.add_argument("--no-plots", action="store_true", help="tables, JSON and HTML only")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    report_recording(args.recording, args.out, plant=args.plant, find_plant=not args.no_plant,
                     controller=args.controller, plots=not args.no_plots, quiet=args.quiet)
    return 0
