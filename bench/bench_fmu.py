"""Benchmark: one 1 ms doStep of the arm FMU (10 RK4 sub-steps) vs the same plant in Python.

Measures, in one run and process: the per-cycle cost (set 6 torques, doStep 1 ms, get all
outputs) through `hil.plant.fmu.ArmFmu`'s ctypes fast path and through fmpy's high-level
`FMU2Slave` calls, the resulting real-time factor, and `hil.plant.pyplant.PyArmPlant` (Pinocchio
from Python, identical physics) as the baseline. The issue's goal: >= 20x real time.
Run: `python bench/bench_fmu.py [--quick]` or `hil bench fmu`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hil.benchreport import BenchReport, BenchRow, LatencyStats  # noqa: E402
from hil.plant.fmu import OUTPUT_NAMES, ArmFmu  # noqa: E402
from hil.plant.pyplant import PyArmPlant  # noqa: E402

DT_S = 1e-3
GOAL_RTF = 20.0
# The benchmark case (bench_floor and bench_instructions step the same one): a hanging arm
# in light contact, so every RK4 stage evaluates the contact branch.
LIGHT_CONTACT_PARAMS = {"env_material_side": -1}
LIGHT_CONTACT_ENV = (-0.14, 0.0, 1000.0, 2.0)  # surface m, its rate m/s, K_e N/m, B_e N.s/m
LIGHT_CONTACT_TAU_NM = (0.0, 185.0, 60.0, 0.0, 0.0, 0.0)


def _time_steps(step: object, n: int, tau: np.ndarray) -> LatencyStats:
    fn = step  # callable(tau) -> None
    samples = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(tau)  # type: ignore[operator]
        samples[i] = clock() - t0
    return LatencyStats.from_ns(samples)


def run(quick: bool = False) -> BenchReport:
    from plant_fmu.build import ensure_built

    path = ensure_built()
    n_fmu = 1000 if quick else 10000
    n_py = 100 if quick else 1000
    warm = 50
    params = LIGHT_CONTACT_PARAMS
    tau = np.array(LIGHT_CONTACT_TAU_NM)

    with ArmFmu(path, parameters=params) as fast:
        fast.set_environment(*LIGHT_CONTACT_ENV)
        for _ in range(warm):
            fast.step(tau, DT_S)
        st_fast = _time_steps(lambda u: fast.step(u, DT_S), n_fmu, tau)

    # fmpy's high-level calls on a second instance (the per-call Python wrappers and lists).
    with ArmFmu(path, parameters=params, instance_name="hl") as hl:
        hl.set_environment(*LIGHT_CONTACT_ENV)
        fmu = hl._fmu
        vr_tau = [hl._vars[f"tau_{i}"].valueReference for i in range(1, 7)]
        vr_out = [hl._vars[n].valueReference for n in OUTPUT_NAMES]
        t = [0.0]

        def hl_step(u: np.ndarray) -> None:
            fmu.setReal(vr_tau, list(u))
            fmu.doStep(currentCommunicationPoint=t[0], communicationStepSize=DT_S)
            t[0] += DT_S
            fmu.getReal(vr_out)

        for _ in range(warm):
            hl_step(tau)
        st_hl = _time_steps(hl_step, n_fmu, tau)

    py = PyArmPlant(parameters=params)
    py.set_environment(*LIGHT_CONTACT_ENV)
    for _ in range(5):
        py.step(tau, DT_S)
    st_py = _time_steps(lambda u: py.step(u, DT_S), n_py, tau)

    rtf_fast = DT_S * 1e6 / st_fast.median_us
    rtf_hl = DT_S * 1e6 / st_hl.median_us
    rtf_py = DT_S * 1e6 / st_py.median_us
    rows = (
        BenchRow("doStep 1 ms (10 RK4 sub-steps), ArmFmu ctypes path, median", st_fast.median_us, "us",
                 baseline=st_py.median_us, baseline_name="PyArmPlant (Pinocchio from Python)"),
        BenchRow("same, p99", st_fast.p99_us, "us", baseline=st_py.p99_us,
                 baseline_name="PyArmPlant p99"),
        BenchRow("doStep 1 ms via fmpy high-level FMU2Slave, median", st_hl.median_us, "us",
                 baseline=st_py.median_us, baseline_name="PyArmPlant (Pinocchio from Python)"),
        BenchRow("real-time factor, ArmFmu path", rtf_fast, "x real time", baseline=rtf_py,
                 baseline_name="PyArmPlant", goal=f">= {GOAL_RTF:g} x real time",
                 met=rtf_fast >= GOAL_RTF),
        BenchRow("real-time factor, fmpy high-level", rtf_hl, "x real time", baseline=rtf_py,
                 baseline_name="PyArmPlant", goal=f">= {GOAL_RTF:g} x real time",
                 met=rtf_hl >= GOAL_RTF),
    )
    notes = (
        f"{n_fmu} FMU cycles, {n_py} Python cycles{' (quick mode)' if quick else ''}; "
        "cycle = set 6 torques + doStep(1 ms) + get 49 outputs (+ PlantOutputs for ArmFmu).",
        "ratio column = baseline / value: how many times faster than Pinocchio-from-Python "
        "(for the real-time-factor rows it is < 1 because larger is better there).",
        "fmpy high-level overhead = high-level median - ArmFmu median = "
        f"{st_hl.median_us - st_fast.median_us:.1f} us per cycle.",
    )
    return BenchReport(title="FMU: arm + contact plant, 1 ms doStep", rows=rows, notes=notes)


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv).to_markdown())
