"""Analysis of a recording: timing jitter, bus load, control metrics, plots, an HTML page, replay.

Library code behind `hil report` and `hil replay` (the programs are in `hil/apps/`). Every
function works from one process's MCAP file, normally the controller's, because a
recording from real hardware has no plant process; a plant file beside it only adds its
own timing. Nothing here imports `controller/`: the replay takes any object with
`update(Measurement) -> tau_nm` (`hil.sim.closed_loop.ControllerLike`).

    info = run_info(rec)                      # scenario, layout, period, controller kind
    timing = controller_timing(cycles, info.period_ns)
    loads = bus_loads(rec, info.layout, window_ns)
    report = build_report("run.mcap")         # everything above + control metrics
    write_report(report, out_dir)             # PNGs + report.html + report.json
"""

from hil.analysis.busload import BusLoadStats, bus_loads
from hil.analysis.context import RunInfo, run_info
from hil.analysis.stats import Distribution, distribution
from hil.analysis.timing import ControllerTiming, PlantTiming, controller_timing, plant_timing

__all__ = [
    "BusLoadStats", "ControllerTiming", "Distribution", "PlantTiming", "RunInfo", "bus_loads",
    "controller_timing", "distribution", "plant_timing", "run_info",
]
