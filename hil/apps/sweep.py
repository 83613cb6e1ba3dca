"""`hil sweep spec.toml`: many runs from one spec on Dask; a Parquet/CSV table, plots, resume.

Reads and expands the spec (`hil.sweep.spec`: a bad key or value stops here, exit 2),
skips the runs whose results are already in the output folder, runs the rest on the chosen
engine (`hil.sweep.engine`: an embedded LocalCluster on 127.0.0.1 by default,
`--scheduler tcp://HOST:8786` for an existing cluster, `--serial` in this process), and
writes `results.parquet`, `results.csv`, `sweep.json`, `summary.md` (seed medians), and the plots with `index.html`
(`hil.sweep.plots`). A failed run is a row with status "failed" and its error; it never
stops the sweep, and the exit code is 0 once the sweep has run (1 with `--strict` when a
run failed).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

from hil.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", type=Path, help="sweep spec TOML (docs/sweeps.md; examples in hil/data/sweeps/)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default out/sweeps/<spec name>); results there are reused")
    eng = parser.add_mutually_exclusive_group()
    eng.add_argument("--serial", action="store_true", help="run in this process, one after the other (debugging)")
    eng.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                     help="run on an existing Dask cluster (dask scheduler + dask worker)")
    parser.add_argument("--workers", type=int, default=None,
                        help="embedded LocalCluster: worker processes (default: one per core)")
    parser.add_argument("--dashboard", action="store_true",
                        help="embedded LocalCluster: serve Dask's dashboard on 127.0.0.1 (port printed)")
    parser.add_argument("--hil", action="store_true",
                        help="each run is the two-process lock-step run over Zenoh (hil run), not the "
                             "in-process closed loop")
    parser.add_argument("--fresh", action="store_true", help="run everything again, ignoring stored results")
    parser.add_argument("--dry-run", action="store_true", help="list what would run and stop")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs and index.html")
    parser.add_argument("-q", "--quiet", "--no-progress", dest="quiet", action="store_true",
                        help="no progress display on stderr (--no-progress: the same)")
    parser.add_argument("--strict", action="store_true", help="exit 1 when any run failed")


def _terminate(signum: int, frame: FrameType | None) -> None:
    # SIGTERM (a supervisor, `kill`) ends the sweep like Ctrl-C: the embedded cluster is
    # closed on the way out and every finished run is already stored.
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
    from hil.sweep.engine import EngineOptions, describe_plan, first_failures, run_plan
    from hil.sweep.spec import load_spec, plan_sweep

    if args.workers is not None and (args.serial or args.scheduler):
        raise ConfigError("--workers sizes the embedded LocalCluster: drop it with --serial / --scheduler")
    if args.dashboard and (args.serial or args.scheduler):
        raise ConfigError("--dashboard is the embedded LocalCluster's: your cluster's scheduler serves its own")
    spec = load_spec(args.spec).with_hil(args.hil)
    plan = plan_sweep(spec)
    engine = "serial" if args.serial else ("scheduler" if args.scheduler else "local")
    opts = EngineOptions(engine=engine, scheduler=args.scheduler, n_workers=args.workers,
                         dashboard=args.dashboard)
    for line in describe_plan(plan):
        print(line, file=sys.stderr)
    if args.dry_run:
        for r in plan.runs:
            print(f"{r.key or '-':<20}  {r.study}  {r.scenario}  {r.controller}  seed={r.seed}  "
                  f"faults={r.faults}  {dict(r.params)}{'  ' + r.error if r.error else ''}")
        return 0
    out = args.out or Path("out") / "sweeps" / spec.name
    outcome = run_plan(plan, out, opts, fresh=args.fresh, progress=not args.quiet)
    ran = (f"{outcome.n_ran} run(s) on {outcome.engine} in {outcome.wall_s:.1f} s" if outcome.n_ran
           else "nothing to run")
    again = (f" ({outcome.n_rerun_keep} re-run for keep={spec.keep}: their stored results lacked it)"
             if outcome.n_rerun_keep else "")
    print(f"hil sweep: {ran}{again}; {outcome.n_skipped} already done; {outcome.n_failed} of "
          f"{outcome.n_planned} rows failed")
    for line in first_failures(outcome.rows):
        print(f"  failed: {line}")
    from hil.sweep.summary import summary_markdown

    (out / "summary.md").write_text(summary_markdown(outcome.rows, plan) + "\n")
    print(f"wrote {outcome.parquet}, {outcome.csv} and {out / 'summary.md'}")
    if not args.no_plots:
        from hil.sweep.plots import write_plots

        index, pngs = write_plots(list(outcome.rows), plan, out)
        print(f"wrote {len(pngs)} plot(s) and {index}")
    return 1 if (args.strict and outcome.n_failed) else 0
