"""One in-process closed-loop run as `hil sim` makes it, shared by the programs that need
the same run (`hil sim`, `hil demo`'s reference, `hil sweep`'s workers, the tests and
benchmarks): `run_one` builds the controller on its own arm model (the scenario's payload
mismatch), the sensor models and a fresh plant, and runs `hil.sim.closed_loop.run_closed_loop`;
`metrics_of` turns its trace into the metrics row of the tables. A helper of hil/apps (its
name starts with `_`), so no app imports another.
"""

from __future__ import annotations

from hil.analysis.metrics import RunMetrics, compute_metrics
from hil.model import ArmModel, load_arm
from hil.plant.factory import make_plant
from hil.progress import Progress
from hil.scenario import Scenario
from hil.sensors import SensorSuite
from hil.sim.closed_loop import run_closed_loop
from hil.types import Trace


def run_one(sc: Scenario, kind: str, *, plant_kind: str = "fmu", arm: ArmModel | None = None,
            progress: bool = False) -> Trace:
    """One scenario with one controller, on a fresh plant."""
    from controller import make_controller

    arm = arm or load_arm()
    ctrl_arm = load_arm(payload_mass_kg=sc.controller_model.payload_mass_kg)
    controller = make_controller(kind, sc.controller, ctrl_arm, sc.scenario.period_s)
    sensors = SensorSuite.from_config(sc.sensors, arm)
    plant = make_plant(sc, arm, plant_kind)
    bar = Progress(f"{sc.scenario.name} / {kind}", sc.n_steps, unit="steps") if progress else None
    try:
        return run_closed_loop(plant, controller, sensors, sc.environment, sc.scenario.period_s,  # type: ignore[arg-type]
                               sc.n_steps, progress=bar, timing=sc.plant.timing)
    finally:
        if bar is not None:
            bar.close()
        plant.close()  # type: ignore[attr-defined]


def metrics_of(sc: Scenario, kind: str, trace: Trace) -> RunMetrics:
    return compute_metrics(trace, scenario=sc.scenario.name, controller=kind, events_s=sc.events_s(),
                           desired_force_n=sc.task.desired_force_n, normal=sc.environment.normal,
                           side=sc.environment.material_side)
