"""Controller compute time per cycle (median, p99) for IC, AVIC and IFTC, 3-D and 6-D tasks.

Each law runs `update()` on a stream of measurements near the start pose (in contact,
10 N, small noise on q, dq and the wrench, as the decoded wire would give), timed one call
at a time with perf_counter_ns after a warm-up. Baseline measured in the same run: the
bare Pinocchio part of a cycle (forwardKinematics + joint Jacobians + frame Jacobian +
classical acceleration + one 3x3 solve), i.e. what no Python controller can beat.
Goals: IFTC < 40 us median, so 1 kHz spends < 5 % of its period computing (issue 3); IFTC
update at most 2x the bare kinematics baseline, same run (issue 16; the table's last column).
Wall time here is noisy (a shared 2-vCPU VM): bench_instructions counts the same laws'
instructions exactly.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from controller import make_controller
from hil.benchreport import BenchReport, BenchRow, LatencyStats
from hil.model import load_arm
from hil.scenario import load_scenario, parse_overrides
from hil.sensors import Measurement


def _measurements(n: int, q0: np.ndarray, seed: int = 0) -> list[Measurement]:
    rng = np.random.default_rng(seed)
    w = np.array([0.0, -10.0, 0.0, 0.0, 0.0, 0.0])
    tau = np.array([0.0, 186.0, 0.5, 0.0, 0.0, 0.0])
    return [Measurement(k * 1_000_000, q0 + 1e-5 * rng.standard_normal(6), 1e-3 * rng.standard_normal(6),
                        w + 0.05 * rng.standard_normal(6), tau) for k in range(n)]


def _time_controller(kind: str, task: str, n: int) -> LatencyStats:
    q0 = np.zeros(6) if task == "3d" else np.array([0, 0, 0, 0, math.pi / 4, 0])
    sc = load_scenario("plane_4_1", parse_overrides([f"controller.task={task}"]))
    ctrl = make_controller(kind, sc.controller, load_arm(), sc.scenario.period_s)
    ms = _measurements(n + 500, q0)
    for m in ms[:500]:
        ctrl.update(m)
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i, m in enumerate(ms[500:]):
        t0 = clock()
        ctrl.update(m)
        out[i] = clock() - t0
    return LatencyStats.from_ns(out)


def _time_baseline(n: int) -> LatencyStats:
    return LatencyStats.from_ns(_time_baseline_ns(n))


def bare_kinematics_cycle() -> Callable[[], None]:
    """One call = the bare Pinocchio part of a controller cycle (FK, joint Jacobians, frame
    placement and Jacobian, classical acceleration, one 3x3 solve); bench_floor and
    bench_instructions use it too."""
    arm = load_arm()
    model, data, fid = arm.model, arm.model.createData(), arm.tool_frame_id
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    q, dq, z = np.zeros(6), 1e-3 * np.ones(6), np.zeros(6)
    rhs = np.ones(3)

    def cycle() -> None:
        pin.forwardKinematics(model, data, q, dq, z)
        pin.computeJointJacobians(model, data)
        pin.updateFramePlacement(model, data, fid)
        J = pin.getFrameJacobian(model, data, fid, lwa)[:3]
        pin.getFrameClassicalAcceleration(model, data, fid, lwa)
        J.T @ np.linalg.solve(J @ J.T, rhs)

    return cycle


def _time_baseline_ns(n: int) -> np.ndarray:
    """Per-call wall time [ns] of `bare_kinematics_cycle` after 500 warm-up calls."""
    cycle = bare_kinematics_cycle()
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n + 500):
        t0 = clock()
        cycle()
        if i >= 500:
            out[i - 500] = clock() - t0
    return out


def run(quick: bool) -> BenchReport:
    n = 2000 if quick else 20000
    base = _time_baseline(n)
    rows = []
    lines = ["| law | task | median [us] | p99 [us] | p99.9 [us] | max [us] | share of 1 ms at median "
             "| median / bare kinematics median |",
             "|---|---|---|---|---|---|---|---|"]
    for task in ("3d", "6d"):
        for kind in ("ic", "avic", "iftc"):
            st = _time_controller(kind, task, n)
            lines.append(f"| {kind} | {task} | {st.median_us:.1f} | {st.p99_us:.1f} | {st.p999_us:.1f} | "
                         f"{st.max_us:.0f} | {st.median_us / 10:.1f} % | {st.median_us / base.median_us:.2f}x |")
            goal = kind == "iftc"
            rows.append(BenchRow(name=f"{kind.upper()} update, {task} task, median", value=st.median_us, unit="us",
                                 baseline=base.median_us, baseline_name="Pinocchio FK+J+Jdot qdot+solve",
                                 goal="< 40 us" if goal else "", met=(st.median_us < 40.0) if goal else None))
            rows.append(BenchRow(name=f"{kind.upper()} update, {task} task, p99", value=st.p99_us, unit="us"))
            if goal:
                rows.append(BenchRow(name=f"IFTC update / bare kinematics, {task} task, medians", unit="x",
                                     value=st.median_us / base.median_us, goal="<= 2x (issue 16)",
                                     met=st.median_us <= 2.0 * base.median_us))
    return BenchReport(
        title="Controller compute time per cycle",
        rows=tuple(rows),
        tables=("\n".join(lines),),
        notes=(f"{n} timed update() calls per law after 500 warm-up calls; 1 ms period; "
               f"baseline (bare Pinocchio kinematics + one solve) median {base.median_us:.1f} us, "
               f"p99 {base.p99_us:.1f} us.",
               "The machine is a shared 2-vCPU VM: p99 and max include preemption by other processes."),
    )


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv).to_markdown())
