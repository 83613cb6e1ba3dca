"""Real time for the controller, re-exported from the three modules it was split into:
`hil.control.pacing` (the fixed-period loop on absolute deadlines, `RtConfig`),
`hil.control.process_rt` (affinity, SCHED_FIFO, mlockall, timer slack, PM QoS) and
`hil.control.gc_pause` (the cyclic GC kept out of a loop). Existing imports of
`hil.control.rt` keep working; new code imports the module it needs.
"""

from __future__ import annotations

from hil.control.gc_pause import DEFAULT_GC_GUARD_OBJECTS, GC_MODES, GcMode, GcPause
from hil.control.pacing import (
    DEFAULT_SPIN_MARGIN_NS,
    CycleTiming,
    FixedPeriodLoop,
    LoopStats,
    LoopSummary,
    OverrunPolicy,
    RtConfig,
    RtSetupError,
    SleepMethod,
    make_sleep_until,
)
from hil.control.process_rt import (
    _PM_QOS_FD,
    PM_QOS_PATH,
    RtSetupReport,
    RtStep,
    StepStatus,
    apply_process_rt,
    get_timer_slack_ns,
    hold_cpu_dma_latency,
    release_cpu_dma_latency,
)

__all__ = [
    "DEFAULT_GC_GUARD_OBJECTS", "DEFAULT_SPIN_MARGIN_NS", "GC_MODES", "PM_QOS_PATH", "_PM_QOS_FD",
    "CycleTiming", "FixedPeriodLoop", "GcMode", "GcPause", "LoopStats", "LoopSummary",
    "OverrunPolicy", "RtConfig", "RtSetupError", "RtSetupReport", "RtStep", "SleepMethod",
    "StepStatus", "apply_process_rt", "get_timer_slack_ns", "hold_cpu_dma_latency",
    "make_sleep_until", "release_cpu_dma_latency",
]
