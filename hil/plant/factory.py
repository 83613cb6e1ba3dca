"""Building the plant a scenario asks for: the arm FMU (the reference; the project's build,
or a given FMU file) or the pure-Python plant, with the scenario's parameters and start
state. Used by `hil sim`, `hil plant` and `hil run`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.model import ArmModel
from hil.scenario import Scenario, plant_parameters


def make_plant(sc: Scenario, arm: ArmModel, kind: str) -> object:
    """kind "fmu": the project's FMU (built if needed); "py": `hil.plant.pyplant.PyArmPlant`."""
    params = plant_parameters(sc, [d.viscous_nm_s_rad for d in arm.drives], [d.coulomb_nm for d in arm.drives])
    q0, dq0 = np.array(sc.start.q_rad), np.array(sc.start.dq_rad_s)
    if kind == "fmu":
        from hil.plant.fmu import ArmFmu
        from plant_fmu.build import ensure_built

        return ArmFmu(ensure_built(), parameters=params, q0_rad=q0, dq0_rad_s=dq0)
    from hil.plant.pyplant import PyArmPlant

    return PyArmPlant(parameters=params, q0_rad=q0, dq0_rad_s=dq0)


def make_fmu_plant(sc: Scenario, arm: ArmModel, fmu_path: Path | None) -> Any:
    """The FMU at `fmu_path`, or the project's (built if needed) when None."""
    if fmu_path is None:
        return make_plant(sc, arm, "fmu")
    from hil.plant.fmu import ArmFmu

    params = plant_parameters(sc, [d.viscous_nm_s_rad for d in arm.drives], [d.coulomb_nm for d in arm.drives])
    return ArmFmu(fmu_path, parameters=params, q0_rad=np.array(sc.start.q_rad),
                  dq0_rad_s=np.array(sc.start.dq_rad_s))
