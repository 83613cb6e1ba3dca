"""`hil report run.mcap`: jitter, overruns, bus load, control metrics, PNG plots and an HTML page.

Works on one process's recording from any transport; a controller recording alone (real
hardware: no plant process) is enough. A `plant.mcap` beside `controller.mcap` adds the
plant's timing. A truncated file is reported up to where it breaks. The short table goes
to stdout, progress to stderr; the plots, report.json and report.html to `--out`
(default `<recording>_report/` beside the file). See docs/analysis.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hil.analysis.report import build_report, text_summary, write_report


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
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"hil report: {msg} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)

    rep = build_report(args.recording, plant_path=args.plant, find_plant=not args.no_plant,
                       controller=args.controller, progress=progress)
    out = args.out or args.recording.with_name(f"{args.recording.stem}_report")
    files = write_report(rep, out, plots=not args.no_plots, progress=progress)
    print(text_summary(rep))
    page = next(p for p in files if p.suffix == ".html")
    print(f"\nreport: {page} ({len(files)} files, {time.perf_counter() - t0:.1f} s)")
    return 0
