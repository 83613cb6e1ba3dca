"""Benchmark: instructions per cycle of the cyclic code paths, counted by valgrind.

Wall time on this shared 2-vCPU VM varies 2-3x between runs and even within one, so a 10-20 %
speed-up of the Python around the floor cannot be seen in seconds. Instruction counts can:
valgrind executes the program on a synthetic CPU and counts every instruction, the same
count for the same program and inputs whatever else the machine does. Each workload runs in
a child Python under `valgrind --tool=callgrind --collect-atstart=no`: the cycles run
inside `hil_bench_region`, a small C function compiled here with gcc that switches
counting on (callgrind's client request `CALLGRIND_TOGGLE_COLLECT`), calls the workload back
through ctypes N times and switches it off again, so only they are counted (start-up, imports and set-up differ from run to run by ~1 % of a
whole run, far more than a cheap workload's cycles). The same region with an empty
callback gives the ctypes call overhead, subtracted.

Workloads (all deterministic, seeded):
- `bare_kinematics`: the bare Pinocchio part of a controller cycle (bench_controller's
  baseline), the floor of the control law;
- `iftc_update`: the IFTC controller's `update()` (3-D task, plane 4.1 gains); `ic_update`,
  `avic_update` the same for IC and AVIC, `iftc_update_6d` IFTC on the 6-D task (from q5 = 45 deg);
- `fmu_step`: one 1 ms doStep of the arm FMU through `ArmFmu`;
- `closed_loop`: one cycle of the in-process closed loop (sensor encode / decode, IFTC,
  command encode / decode, FMU step): what the HIL adds on top of it is transport and
  the drives;
- `zenoh_codec`: a lock-step cycle's frames through hil.transport.zenoh_codec without
  Zenoh: the FD command frame packed, eight feedback frames packed as one sample and
  decoded back to python-can messages;
- `plant_cycle` / `controller_cycle`: each process's share of a whole lock-step cycle, the
  real PlantNode and ControllerNode joined by bench/node_pair.py's in-process loopback
  (no transport codec: that is the row above).
Instructions are not time (a cache miss costs more than an add), so compare a workload with
itself before and after a change, or with the baseline row, not across machines.

    python bench/bench_instructions.py [--quick]        # or: hil bench instructions
"""

from __future__ import annotations

import argparse
import gc
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
for _p in (str(REPO), str(REPO / "bench")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from hil.benchreport import BenchReport, BenchRow  # noqa: E402

_COLLECTED = re.compile(r"Collected\s*:\s*(\d+)")
_REGION_C = """
#include <valgrind/callgrind.h>
typedef void (*hil_cycle_fn)(void);
void hil_bench_region(hil_cycle_fn fn, long n) {
    CALLGRIND_TOGGLE_COLLECT;
    for (long i = 0; i < n; i++) fn();
    CALLGRIND_TOGGLE_COLLECT;
}
/* For workloads that switch counting on and off themselves (one process's share of a cycle). */
void hil_bench_toggle(void) { CALLGRIND_TOGGLE_COLLECT; }
void hil_bench_calls(hil_cycle_fn fn, long n) {
    for (long i = 0; i < n; i++) fn();
}
"""


# -- workloads: each builds its state, then returns a function doing one cycle ----------
def _bare_kinematics() -> Callable[[], None]:
    from bench_controller import bare_kinematics_cycle

    return bare_kinematics_cycle()


def _law_update(kind: str, task: str) -> Callable[[], None]:
    """One `update()` of a control law on bench_controller's measurement stream (plane 4.1 gains)."""
    import itertools
    import math

    import numpy as np
    from bench_controller import _measurements

    from controller import make_controller
    from hil.model import load_arm
    from hil.scenario import load_scenario, parse_overrides

    sc = load_scenario("plane_4_1", parse_overrides([f"controller.task={task}"]))
    ctrl = make_controller(kind, sc.controller, load_arm(), sc.scenario.period_s)
    q0 = np.zeros(6) if task == "3d" else np.array([0, 0, 0, 0, math.pi / 4, 0])
    # bench_controller's measurement stream, made before the region: only update() is counted.
    ms = itertools.cycle(_measurements(2000, q0))

    def cycle() -> None:
        ctrl.update(next(ms))

    return cycle


def _iftc_update() -> Callable[[], None]:
    return _law_update("iftc", "3d")


def _fmu_step() -> Callable[[], None]:
    import numpy as np
    from bench_fmu import LIGHT_CONTACT_ENV, LIGHT_CONTACT_PARAMS, LIGHT_CONTACT_TAU_NM

    from hil.plant.fmu import ArmFmu
    from plant_fmu.build import ensure_built

    fmu = ArmFmu(ensure_built(), parameters=LIGHT_CONTACT_PARAMS)
    fmu.set_environment(*LIGHT_CONTACT_ENV)
    tau = np.array(LIGHT_CONTACT_TAU_NM)

    def cycle() -> None:
        fmu.step(tau, 1e-3)

    return cycle


def _closed_loop() -> Callable[[], None]:
    import numpy as np

    from controller import make_controller
    from hil.model import load_arm
    from hil.plant.factory import make_plant
    from hil.scenario import load_scenario
    from hil.sensors import SensorSuite
    from hil.sim.closed_loop import environment_at

    sc = load_scenario("plane_4_1")
    arm = load_arm()
    ctrl = make_controller("iftc", sc.controller, arm, sc.scenario.period_s)
    sensors = SensorSuite.from_config(sc.sensors, arm)
    plant = make_plant(sc, arm, "fmu")
    rng = sensors.new_rng()
    period_s, period_ns = sc.scenario.period_s, round(sc.scenario.period_s * 1e9)
    y = plant.outputs()  # type: ignore[attr-defined]
    state = {"k": 0, "y": y, "tq": sensors.zero_torque_wire()}

    def cycle() -> None:
        # The steps of hil.sim.closed_loop.run_closed_loop's cycle, in its order.
        k = state["k"]
        ek = environment_at(sc.environment, k * period_s)
        plant.set_environment(ek.surface_pos_m, ek.surface_vel_m_s, ek.stiffness_n_m,  # type: ignore[attr-defined]
                              ek.damping_n_s_m)
        yk = state["y"]
        wire = sensors.encode_feedback(np.asarray(yk.q_rad), np.asarray(yk.dq_rad_s),
                                       state["tq"], np.asarray(yk.wrench_S), rng)
        meas = sensors.measurement(k * period_ns, wire)
        u = ctrl.update(meas)
        cmd = sensors.encode_command(u)
        state["y"] = plant.step(sensors.decode_command(cmd), period_s)  # type: ignore[attr-defined]
        state["tq"] = cmd
        state["k"] = k + 1

    return cycle


def _zenoh_codec() -> Callable[[], None]:
    """A lock-step cycle's frames through ZenohBus's codec, without Zenoh: the FD command
    frame packed, the eight feedback frames packed as one sample and decoded back to
    python-can messages, as `ZenohBus.send_batch` / `_decode_sample` do
    (`hil.transport.zenoh_codec.SampleCodec`: one struct call per sample)."""
    import can

    from hil.transport.zenoh_codec import SampleCodec

    cmd = can.Message(arbitration_id=0x080, is_extended_id=False, is_fd=True, data=bytes(48))
    feedback = [can.Message(arbitration_id=0x180 + j, is_extended_id=False, is_fd=True, data=bytes(12))
                for j in range(1, 7)]
    feedback += [can.Message(arbitration_id=0x1A0 + j, is_extended_id=False, data=bytes(8)) for j in range(2)]
    codec = SampleCodec()
    seq = [0]

    def cycle() -> None:
        s = seq[0]
        codec.encode([cmd], 1, s, 0)
        codec.decode(codec.encode(feedback, 2, s + 1, 0))
        seq[0] = s + len(feedback) + 1

    return cycle


# -- whole cycles of the two processes: the real nodes over bench/node_pair.py's loopback --------
# These count only their own process's share: the cycle switches counting on and off itself
# (`toggle`, callgrind's client request through ctypes), and its toggles' own cost, measured by
# `toggle_pair`, is subtracted.
def _pair(toggle: Callable[[], None], share: str) -> tuple[Callable[[], None], Callable[[], None]]:
    """(warm-up cycle, counted cycle) of one process's share of a whole lock-step cycle."""
    from node_pair import NodePair

    pair = NodePair(PAIR_OVERRIDES)
    if share == "plant":
        def cycle() -> None:
            pair.on_plant = (toggle, toggle)  # counted: the plant serving the controller's frames
            pair.controller_cycle()
    else:
        def cycle() -> None:
            toggle()
            pair.on_plant = (toggle, toggle)  # not counted: the plant's share inside the send
            pair.controller_cycle()
            toggle()

    def warm_up() -> None:
        pair.on_plant = None
        pair.controller_cycle()

    return warm_up, cycle


def _toggle_pair(toggle: Callable[[], None]) -> tuple[Callable[[], None], Callable[[], None]]:
    def cycle() -> None:
        toggle()
        toggle()

    return (lambda: None), cycle


# This benchmark's counts before issue #16's changes (git 75744fd, 2026-12-18, plant timing
# after_step, the only one then): instruction counts repeat within ~0.2 % between runs, so a
# recorded count is a fair baseline for the same workload on the same code path.
BEFORE_16_NAME = "before #16 (75744fd)"
BEFORE_16: dict[str, float] = {"plant_cycle": 1_563_802.0, "controller_cycle": 1_023_449.0,
                               "iftc_update": 299_600.0, "zenoh_codec": 239_900.0}
PAIR_OVERRIDES: tuple[tuple[str, str], ...] = ()
# name -> (factory given the toggle, toggle pairs per cycle to subtract)
PAIR_WORKLOADS: dict[str, tuple[Callable[[Callable[[], None]], tuple[Callable[[], None], Callable[[], None]]],
                                 int]] = {
    "plant_cycle": (lambda tg: _pair(tg, "plant"), 1),
    "controller_cycle": (lambda tg: _pair(tg, "controller"), 2),
}


WORKLOADS: dict[str, Callable[[], Callable[[], None]]] = {
    "bare_kinematics": _bare_kinematics,
    "iftc_update": _iftc_update,
    "ic_update": lambda: _law_update("ic", "3d"),
    "avic_update": lambda: _law_update("avic", "3d"),
    "iftc_update_6d": lambda: _law_update("iftc", "6d"),
    "fmu_step": _fmu_step,
    "closed_loop": _closed_loop,
    "zenoh_codec": _zenoh_codec,
}


def _region_lib(folder: Path) -> Path:
    """Compile the region function (once per run, into `folder`)."""
    lib = folder / "libhil_bench_region.so"
    if not lib.exists():
        src = folder / "hil_bench_region.c"
        src.write_text(_REGION_C)
        p = subprocess.run(["gcc", "-O0", "-shared", "-fPIC", "-o", str(lib), str(src)],
                           capture_output=True, text=True, timeout=120)
        if p.returncode != 0:
            raise RuntimeError(f"gcc could not build the region helper: {p.stderr.strip()} (it needs "
                               "valgrind/callgrind.h, which Debian's valgrind package installs)")
    return lib


def _child(name: str, cycles: int, lib: str) -> None:
    """Run inside valgrind: set up, warm up, then `cycles` cycles inside the counted region."""
    import ctypes

    dll = ctypes.CDLL(lib)
    fn_t = ctypes.CFUNCTYPE(None)
    if name in PAIR_WORKLOADS or name == "toggle_pair":
        toggle = dll.hil_bench_toggle
        toggle.argtypes = ()
        warm_up, cycle = _toggle_pair(toggle) if name == "toggle_pair" else PAIR_WORKLOADS[name][0](toggle)
        region = dll.hil_bench_calls
    else:
        cycle = (lambda: None) if name == "empty" else WORKLOADS[name]()
        warm_up = cycle
        region = dll.hil_bench_region
    for _ in range(20):
        warm_up()
    if name in PAIR_WORKLOADS:
        # Both processes run their loops with the cyclic collector paused (hil.control.
        # gc_pause, the default): no gen-0 pass may land in a counted cycle here either.
        # (Before 2026-12-24 it ran enabled, so the whole-cycle counts held a pass every
        # ~700 net allocations, attributed to whichever side was running.)
        gc.collect()
        gc.freeze()
        gc.disable()
    region.argtypes = (fn_t, ctypes.c_long)
    cb = fn_t(cycle)
    region(cb, cycles)


def count(name: str, cycles: int, lib: Path) -> int:
    """Instructions inside the region of one child run of `name` with `cycles` cycles."""
    cmd = ["valgrind", "--tool=callgrind", "--collect-atstart=no", "--callgrind-out-file=/dev/null", sys.executable, str(Path(__file__).resolve()),
           "--child", name, str(cycles), str(lib)]
    # A fixed hash seed: set and dict layouts, and so the instruction count, repeat run to run.
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, cwd=REPO, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"valgrind run of {name} ({cycles} cycles) exited {p.returncode}: "
                           f"{p.stderr.strip()[-600:]}")
    m = _COLLECTED.findall(p.stderr)
    if not m:
        raise RuntimeError(f"valgrind run of {name}: no 'Collected' line in its output: {p.stderr[-600:]}")
    return int(m[-1])


def per_cycle(name: str, cycles: int, lib: Path, overhead: float = 0.0) -> float:
    """Instructions per cycle of `name`, minus the region's per-call `overhead`."""
    return count(name, cycles, lib) / cycles - overhead


def run(quick: bool = False) -> BenchReport:
    if shutil.which("valgrind") is None:
        raise RuntimeError("valgrind is not installed: apt-get install valgrind (Debian's package)")
    cycles = 50 if quick else 300
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_instructions_") as tmp:
        lib = _region_lib(Path(tmp))
        overhead = per_cycle("empty", cycles, lib)
        ipc = {name: per_cycle(name, cycles, lib, overhead) for name in WORKLOADS}
        again = per_cycle("zenoh_codec", cycles, lib, overhead)
        toggles = per_cycle("toggle_pair", cycles, lib)
        for name, (_, n_pairs) in PAIR_WORKLOADS.items():
            ipc[name] = per_cycle(name, cycles, lib, n_pairs * toggles)
    base = ipc["bare_kinematics"]
    rows = (
        BenchRow("bare Pinocchio kinematics + solve", ipc["bare_kinematics"], "instructions/cycle"),
        BenchRow("IFTC update (3-D task)", ipc["iftc_update"], "instructions/cycle",
                 baseline=base, baseline_name="bare kinematics", goal="<= 2x bare kinematics (issue 16)",
                 met=ipc["iftc_update"] <= 2.0 * base),
        BenchRow("IC update (3-D task)", ipc["ic_update"], "instructions/cycle",
                 baseline=base, baseline_name="bare kinematics"),
        BenchRow("AVIC update (3-D task)", ipc["avic_update"], "instructions/cycle",
                 baseline=base, baseline_name="bare kinematics"),
        BenchRow("IFTC update (6-D task)", ipc["iftc_update_6d"], "instructions/cycle",
                 baseline=base, baseline_name="bare kinematics"),
        BenchRow("FMU doStep 1 ms (ArmFmu)", ipc["fmu_step"], "instructions/cycle"),
        BenchRow("in-process closed-loop cycle (sensors, IFTC, FMU)", ipc["closed_loop"], "instructions/cycle",
                 baseline=ipc["fmu_step"] + ipc["iftc_update"], baseline_name="FMU step + IFTC update"),
        BenchRow("Zenoh codec of a lock-step cycle (1 command + 8 feedback frames)", ipc["zenoh_codec"],
                 "instructions/cycle", baseline=BEFORE_16["zenoh_codec"], baseline_name=BEFORE_16_NAME),
        BenchRow("plant node, whole cycle (receive, latch, encode + send feedback, FMU step, record)",
                 ipc["plant_cycle"], "instructions/cycle", baseline=BEFORE_16["plant_cycle"],
                 baseline_name=BEFORE_16_NAME, goal="<= half of before",
                 met=ipc["plant_cycle"] <= 0.5 * BEFORE_16["plant_cycle"]),
        BenchRow("controller node, whole cycle (receive, decode, IFTC, safety, encode, send, record)",
                 ipc["controller_cycle"], "instructions/cycle", baseline=BEFORE_16["controller_cycle"],
                 baseline_name=BEFORE_16_NAME, goal="<= half of before",
                 met=ipc["controller_cycle"] <= 0.5 * BEFORE_16["controller_cycle"]),
        BenchRow("controller node cycle without the law (its overhead around IFTC update)",
                 ipc["controller_cycle"] - ipc["iftc_update"], "instructions/cycle",
                 baseline=BEFORE_16["controller_cycle"] - BEFORE_16["iftc_update"], baseline_name=BEFORE_16_NAME),
    )
    notes = (
        f"valgrind {subprocess.run(['valgrind', '--version'], capture_output=True, text=True).stdout.strip()}, "
        f"callgrind counting only inside the region: {cycles} cycles per workload after 20 warm-up "
        f"cycles, minus the region's own cost per call ({overhead:.0f} instructions, an empty callback)",
        f"whole cycles: the real PlantNode and ControllerNode (IFTC, plane 4.1, canfd_1bus, both recording "
        f"to MCAP) over an in-process loopback bus in one thread (bench/node_pair.py), each process's "
        f"share counted apart (counting switched around the plant's share; {toggles:.0f} instructions per "
        f"switch pair subtracted), the collector paused as in the nodes; the before column is this "
        f"benchmark's count at {BEFORE_16_NAME}, taken before 2026-12-24 with the collector running and the "
        f"plant served frame by frame (docs/performance.md, 2026-12-24, counts both trees with this one)",
        f"repeatability: the codec workload run twice gave {ipc['zenoh_codec']:.0f} and {again:.0f} "
        f"instructions per cycle",
        "ratio column = baseline / value; counts repeat exactly within a run and within ~0.2 % between "
        "runs of the same code, which makes them usable for before/after comparisons on this VM (its "
        "wall times vary 2-3x)",
        f"benchmark wall time {time.perf_counter() - t0:.0f} s" + (" (quick mode)" if quick else ""),
    )
    return BenchReport("Instructions per cycle (valgrind)", rows, notes)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--child", nargs=3, metavar=("WORKLOAD", "CYCLES", "LIB"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        _child(a.child[0], int(a.child[1]), a.child[2])
    else:
        print(run(a.quick).to_markdown())
