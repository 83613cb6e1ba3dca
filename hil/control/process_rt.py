"""Process real-time set-up of a loop's thread: CPU affinity, SCHED_FIFO, mlockall, timer
slack and a PM QoS CPU latency (`apply_process_rt`, from an `RtConfig`). Each step reports
whether it was applied, or what to do when it was not permitted; `required` turns a step
that could not be applied into an `RtSetupError`.
"""

from __future__ import annotations

import ctypes
import errno
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from hil.control.pacing import RtConfig, RtSetupError, libc

log = logging.getLogger(__name__)

# Linux ABI constants (glibc headers): <sys/mman.h>, <linux/prctl.h>.
_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30

# ---------------------------------------------------------------------------------------
# Process real-time setup


StepStatus = Literal["applied", "not requested", "not permitted", "failed"]


@dataclass(frozen=True)
class RtStep:
    name: str  # "timer slack", "cpu affinity", "mlockall", "SCHED_FIFO"
    status: StepStatus
    message: str  # what was done, or why not and what to do about it


@dataclass(frozen=True)
class RtSetupReport:
    steps: tuple[RtStep, ...]
    rt_throttle: str  # the kernel's real-time throttling setting, for the record

    @property
    def ok(self) -> bool:
        """Every requested step was applied."""
        return all(s.status in ("applied", "not requested") for s in self.steps)

    def step(self, name: str) -> RtStep:
        for s in self.steps:
            if s.name == name:
                return s
        raise KeyError(name)

    def summary(self) -> str:
        return "; ".join(f"{s.name}: {s.status} ({s.message})" for s in self.steps
                         if s.status != "not requested") or "no real-time settings requested"


def _rt_throttle_setting() -> str:
    try:
        runtime = Path("/proc/sys/kernel/sched_rt_runtime_us").read_text().strip()
        period = Path("/proc/sys/kernel/sched_rt_period_us").read_text().strip()
    except OSError:
        return "unknown"
    if runtime == "-1":
        return "RT throttling off (sched_rt_runtime_us=-1)"
    return f"RT tasks may use {runtime} us of every {period} us (sched_rt_runtime_us)"


def get_timer_slack_ns() -> int:
    """Timer slack of the calling thread, ns."""
    return int(libc().prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))


def _apply_timer_slack(cfg: RtConfig) -> RtStep:
    name = "timer slack"
    if cfg.timer_slack_ns is None:
        return RtStep(name, "not requested", "kept the kernel default (50 us unless inherited)")
    lib = libc()
    if lib.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(cfg.timer_slack_ns), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        return RtStep(name, "failed", f"prctl(PR_SET_TIMERSLACK, {cfg.timer_slack_ns}) failed: "
                                      f"{os.strerror(err)}")
    got = get_timer_slack_ns()
    return RtStep(name, "applied", f"{got} ns for the calling thread (threads it creates inherit it)")


def _apply_affinity(cfg: RtConfig) -> RtStep:
    name = "cpu affinity"
    if cfg.cpu_affinity is None:
        return RtStep(name, "not requested", "runs on any CPU the scheduler picks")
    try:
        os.sched_setaffinity(0, set(cfg.cpu_affinity))
    except PermissionError as exc:
        return RtStep(name, "not permitted", f"sched_setaffinity({cfg.cpu_affinity}): {exc}; "
                                             f"run as root or grant CAP_SYS_NICE")
    except OSError as exc:
        have = sorted(os.sched_getaffinity(0))
        return RtStep(name, "failed", f"sched_setaffinity({cfg.cpu_affinity}): {exc}; this "
                                      f"process may use CPUs {have} (cgroup/cpuset), pick from those")
    return RtStep(name, "applied", f"calling thread pinned to CPUs {sorted(os.sched_getaffinity(0))}")


def _apply_mlockall(cfg: RtConfig) -> RtStep:
    name = "mlockall"
    if not cfg.mlockall:
        return RtStep(name, "not requested", "pages may be swapped out / faulted in mid-cycle")
    if libc().mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        if err in (errno.EPERM, errno.ENOMEM):
            return RtStep(name, "not permitted",
                          f"mlockall(MCL_CURRENT|MCL_FUTURE): {os.strerror(err)}; needs root or "
                          f"CAP_IPC_LOCK, or a memlock limit above the process size ('ulimit -l "
                          f"unlimited', or '<user> - memlock unlimited' in /etc/security/limits.conf)")
        return RtStep(name, "failed", f"mlockall: {os.strerror(err)}")
    return RtStep(name, "applied", "current and future pages locked in RAM (RSS includes every "
                                   "mapped page, thread stacks too)")


def _apply_sched_fifo(cfg: RtConfig) -> RtStep:
    name = "SCHED_FIFO"
    prio = cfg.sched_fifo_priority
    if prio is None:
        return RtStep(name, "not requested", "normal time-sharing scheduling (SCHED_OTHER)")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= prio <= hi:
        return RtStep(name, "failed", f"priority {prio} outside this kernel's {lo}..{hi}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError as exc:
        return RtStep(name, "not permitted",
                      f"sched_setscheduler(SCHED_FIFO, {prio}): {exc}; run as root, or grant "
                      f"CAP_SYS_NICE (setcap cap_sys_nice+ep on the python binary), or allow it "
                      f"in /etc/security/limits.conf ('<user> - rtprio {prio}') and log in again")
    except OSError as exc:
        return RtStep(name, "failed", f"sched_setscheduler(SCHED_FIFO, {prio}): {exc}")
    return RtStep(name, "applied", f"priority {prio} for the calling thread "
                                   f"(threads it creates inherit it)")


# The open /dev/cpu_dma_latency file: the kernel keeps the request while it stays open.
_PM_QOS_FD: list[int] = []
PM_QOS_PATH = Path("/dev/cpu_dma_latency")


def hold_cpu_dma_latency(latency_us: int, path: Path = PM_QOS_PATH) -> RtStep:
    """PM QoS request: no CPU idle state with an exit latency above `latency_us` for as long
    as this process lives. On this VM kind an idle vCPU halts, and waking a halted vCPU for a
    frame from the other one cost ~100 us of each cross-CPU hand-over; at 0 the idle loop
    polls (measured by bench/bench_hil.py). System-wide: it holds for every process."""
    name = "cpu_dma_latency"
    try:
        fd = os.open(path, os.O_WRONLY)
    except PermissionError as exc:
        return RtStep(name, "not permitted", f"open({path}): {exc}; run as root, or let this user "
                                             f"write it (a udev rule giving the group write access)")
    except OSError as exc:
        return RtStep(name, "failed", f"open({path}): {exc}; this kernel has no PM QoS device "
                                      f"(CONFIG_PM); keep the default idle states")
    try:
        os.write(fd, int(latency_us).to_bytes(4, "little", signed=True))
    except OSError as exc:
        os.close(fd)
        return RtStep(name, "failed", f"write({path}, {latency_us}): {exc}")
    for old in _PM_QOS_FD:  # a new request replaces this process's previous one
        os.close(old)
    _PM_QOS_FD[:] = [fd]
    return RtStep(name, "applied", f"{latency_us} us held while this process runs "
                                   f"(idle CPUs {'poll' if latency_us == 0 else 'stay in shallow states'})")


def release_cpu_dma_latency() -> None:
    """Drop this process's PM QoS request (closing the device ends it)."""
    for fd in _PM_QOS_FD:
        os.close(fd)
    _PM_QOS_FD.clear()


def _apply_pm_qos(cfg: RtConfig) -> RtStep:
    if cfg.cpu_dma_latency_us is None:
        return RtStep("cpu_dma_latency", "not requested", "CPU idle states as the kernel chooses")
    return hold_cpu_dma_latency(cfg.cpu_dma_latency_us)


def apply_process_rt(cfg: RtConfig) -> RtSetupReport:
    """Apply the real-time settings `cfg` asks for to the calling thread / process.

    Call it from the thread that will run the loop, before starting helper threads:
    affinity, SCHED_FIFO and timer slack are per thread (new threads inherit them),
    mlockall is per process. A setting that is not permitted is reported with what to do,
    and logged; it raises `RtSetupError` only when `cfg.required` is true.
    """
    # mlockall before SCHED_FIFO: faulting every page in can take a while, better not as RT.
    steps = (_apply_timer_slack(cfg), _apply_affinity(cfg), _apply_mlockall(cfg),
             _apply_pm_qos(cfg), _apply_sched_fifo(cfg))
    report = RtSetupReport(steps=steps, rt_throttle=_rt_throttle_setting())
    for s in steps:
        if s.status == "applied":
            log.info("real-time setup: %s: %s", s.name, s.message)
        elif s.status != "not requested":
            log.warning("real-time setup: %s %s: %s", s.name, s.status, s.message)
    if cfg.required and not report.ok:
        bad = [s for s in steps if s.status not in ("applied", "not requested")]
        raise RtSetupError("required real-time settings not applied: " +
                           "; ".join(f"{s.name} {s.status}: {s.message}" for s in bad))
    return report
