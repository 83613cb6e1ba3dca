"""Hardware-in-the-loop co-simulation of a 6-joint arm under force control: the plant (an
FMU, or a Python reference) and the controller run as two processes that talk CANopen /
CiA 402 over a CAN bus (SocketCAN, python-can's virtual bus, or Zenoh), and every run
reproduces the in-process closed loop bit for bit in lock-step. The subpackages:
`control/` the controller's runtime (the one control step, its safety limits, the
hardware protocol, the loop and its real-time pacing), `plant/` the plant runtimes and the
plant node, `sim/` the in-process closed loop, `fieldbus/` the CANopen protocol layer
(CiA 402 profile, PDOs, the master's set-up, the emulated drive, layouts), `transport/`
the buses (python-can, Zenoh, fault injection, the batch interface), `recording/` MCAP
recording and reading, `analysis/` reports, metrics, plots and replay, `sweep/` many runs
from one spec on Dask, and `apps/` the programs behind the `hil` command (`cli.py`). Shared
leaves: `types` (what the layers exchange), `errors`, `model` (the arm), `sensors`,
`scenario` and `config` (typed TOML loading), `options` (run options). The control laws
live in the top-level `controller` package; docs/architecture.md draws the whole.
"""
