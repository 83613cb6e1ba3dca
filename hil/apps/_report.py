"""One recording's report as `hil report` makes it, shared with `hil demo` (which reports
its run's recording): build it (`hil.analysis.report.build_report`), write the PNGs,
report.json and report.html, print the short table and where the page is. A helper of
hil/apps (its name starts with `_`), so no app imports another.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from hil.analysis.report import build_report, text_summary, write_report


def report_recording(recording: Path, out: Path | None = None, *, plant: Path | None = None,
                     find_plant: bool = True, controller: str | None = None, plots: bool = True,
                     quiet: bool = False) -> Path:
    """Report `recording` into `out` (default `<stem>_report` beside it); the HTML page."""
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        if not quiet:
            print(f"hil report: {msg} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)

    rep = build_report(recording, plant_path=plant, find_plant=find_plant,
                       controller=controller, progress=progress)
    out = out or recording.with_name(f"{recording.stem}_report")
    files = write_report(rep, out, plots=plots, progress=progress)
    print(text_summary(rep))
    page = next(p for p in files if p.suffix == ".html")
    print(f"\nreport: {page} ({len(files)} files, {time.perf_counter() - t0:.1f} s)")
    return page
