"""Pure control laws of the paper: IFTC (impedance + finite-time TDE), and the baselines IC and AVIC.

Depends on `hil/` only for the arm model (`hil.model`), the shared types (`hil.types`: the
config schema `ControllerConfig` and `Measurement`) and the error it raises (`hil.errors`).
`make_controller(kind, cfg, arm, period_s)` returns an object with `update(Measurement) ->
tau_nm` and `internals()`; see `controller/api.py` (docs/contracts.md §4).
"""

from controller.api import Controller, Measurement
from controller.impedance import ImpedanceController, make_controller
from controller.laws import sat, sig

__all__ = ["Controller", "ImpedanceController", "Measurement", "make_controller", "sat", "sig"]
