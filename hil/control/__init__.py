"""The controller's runtime: one control step (`step`, with the `safety` limits) run by one
loop (`loop`, lock-step or real-time pacing) over a `hardware` interface; the CANopen
master is that hardware in the controller process (`canopen_hw`, assembled by `node`).
Real time: `pacing` (absolute deadlines), `process_rt` (SCHED_FIFO, affinity, PM QoS),
`gc_pause`. The control laws themselves live in the top-level `controller` package.
"""
