"""Shared pytest fixtures: the arm model and the built arm FMU.

`arm_fmu_path` builds the FMU on demand (`plant_fmu.build.ensure_built`, cached by the hash
of its inputs), so the suite also runs on a clean checkout; CI builds it once before pytest.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from hil.model import ArmModel

# Imports are inside the fixtures: pinocchio takes seconds to import inside the vcan VM,
# and most vcan tests never need it.


@pytest.fixture(scope="session")
def arm_fmu_path() -> Path:
    from plant_fmu.build import ensure_built

    return ensure_built()


@pytest.fixture(scope="session")
def arm() -> ArmModel:
    from hil.model import load_arm

    return load_arm()
