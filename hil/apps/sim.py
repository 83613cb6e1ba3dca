"""`hil sim`: run scenarios x controllers in the in-process closed loop; metrics and plots.

The composition root of the simulation: it loads each scenario (TOML, with `--set`
overrides), builds the plant (the FMU through `hil.plant.fmu.ArmFmu`, the reference; or the
pure-Python `hil.plant.pyplant.PyArmPlant` with `--plant py`), the sensor models and, for each
controller kind, the controller on its own arm model (payload mismatch is a scenario
field), and runs `hil.sim.closed_loop.run_closed_loop` (one run: `hil.apps._simulate.run_one`,
shared with `hil demo` and `hil sweep`). It writes `metrics.md`, `metrics.csv`
and per-scenario PNGs (`<scenario>_{position,error,force,torques,overview}.png`) into the
output directory (default `out/sim/`), with a progress bar on stderr.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from hil.analysis.metrics import RunMetrics, csv_text, markdown_table
from hil.apps._common import setup_logging
from hil.apps._simulate import metrics_of, run_one
from hil.errors import ConfigError
from hil.model import load_arm
from hil.scenario import CONTROLLER_KINDS, load_scenario, parse_overrides, shipped_scenarios
from hil.types import Trace


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenarios", nargs="*",
                        help=f"scenario names or TOML files (default: all shipped: {', '.join(shipped_scenarios())})")
    parser.add_argument("--controllers", default=None,
                        help="comma-separated subset of ic,avic,iftc (default: the scenario's run.controllers)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a scenario field, e.g. --set controller.alpha1=0.8 (repeatable)")
    parser.add_argument("--out", type=Path, default=Path("out/sim"), help="output directory (default out/sim)")
    parser.add_argument("--plant", choices=("fmu", "py"), default="fmu",
                        help="fmu: the built FMU through fmpy (reference); py: the pure-Python plant")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds of every scenario (= --set scenario.duration_s=S; "
                             "default: each scenario's own)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")


def run(args: argparse.Namespace) -> int:
    setup_logging(args.verbose)
    overrides = parse_overrides(args.overrides)
    if args.duration is not None:
        if not (args.duration > 0 and math.isfinite(args.duration)):
            raise ConfigError(f"--duration {args.duration:g}: must be a finite number of seconds > 0")
        overrides = [*overrides, ("scenario.duration_s", str(args.duration))]
    names: Sequence[str] = args.scenarios or shipped_scenarios()
    scenarios = [load_scenario(n, overrides) for n in names]
    arm = load_arm()
    rows: list[RunMetrics] = []
    plot_paths: list[Path] = []
    for sc in scenarios:
        kinds = list(sc.run.controllers) if args.controllers is None else [k.strip() for k in args.controllers.split(",")]
        bad = [k for k in kinds if k not in CONTROLLER_KINDS]
        if bad:
            raise ConfigError(f"--controllers {args.controllers!r}: unknown {bad}; choose from {list(CONTROLLER_KINDS)}")
        traces: dict[str, Trace] = {}
        for kind in kinds:
            tr = run_one(sc, kind, plant_kind=args.plant, arm=arm, progress=not args.quiet)
            traces[kind] = tr
            rows.append(metrics_of(sc, kind, tr))
        if not args.no_plots:
            from hil.analysis.sim_plots import plot_scenario

            plot_paths += plot_scenario(args.out, sc.scenario.name, traces, normal=sc.environment.normal,
                                        side=sc.environment.material_side, desired_force_n=sc.task.desired_force_n,
                                        events_s=sc.events_s())
    args.out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows)
    task = {sc.scenario.name: sc.controller.task for sc in scenarios}
    header = (f"# hil sim metrics\n\nplant: {args.plant}; tasks: {task}; overrides: {args.overrides or 'none'}\n"
              f"force band: +-{rows[0].band_n:.3g} N around F_d; settling per segment (start, then after each "
              "stiffness switch); 'never' = not within the band at the segment's end.\n\n")
    (args.out / "metrics.md").write_text(header + table + "\n")
    (args.out / "metrics.csv").write_text(csv_text(rows))
    print(table)
    print(f"wrote {args.out / 'metrics.md'}, {args.out / 'metrics.csv'} and {len(plot_paths)} PNGs", file=sys.stderr)
    return 0
