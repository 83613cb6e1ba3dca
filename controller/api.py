"""The controller API of docs/contracts.md §4: one measurement in, one torque command out.

`Measurement` is what the controller process decodes from the wire each cycle; a
`Controller` is pure (no I/O, no clocks, no sleeping): all its state is explicit in the
object and advances only through `update`. `internals()` is for recording and plots: it returns
views valid until the next `update` (a caller that keeps them copies them). `Measurement` is defined in `hil/types.py` (so hil never imports
controller, and controller loads no sensor model) and re-exported here.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np

from hil.types import Measurement


class Controller(Protocol):
    def update(self, m: Measurement) -> np.ndarray: ...

    def internals(self) -> Mapping[str, np.ndarray]: ...


__all__ = ["Controller", "Measurement"]
