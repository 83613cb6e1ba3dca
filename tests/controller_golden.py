"""Golden outputs of the control laws, for the bit-exactness test of `tests/test_controller_golden.py`.

`tests/data/controller_golden.npz` holds two recorded measurement streams (the decoded wire
of an in-process closed loop with the FMU plant and IFTC: plane 4.1 with the 3-D task from
q = 0, and with the 6-D task from q5 = 45 deg) and, for every law variant in `VARIANTS`,
the torques that law returned when replayed over its stream, plus a SHA-256 digest of
every `internals()` entry of every cycle. They were generated from the laws as they stood
before the speed-up of issue 16 (commit 75744fd), with

    PYTHONPATH=$PWD python tests/controller_golden.py --write

The optimised laws must reproduce them bit for bit: the same floating-point operations in
the same order. Regenerate only for an intended change of the laws' arithmetic, and say so.
The bits also depend on the numeric platform (OpenBLAS picks its kernels by CPU, and numpy
takes `power` from a vector math library on AVX-512 CPUs), so the file records `platform()`
of the machine that wrote it; on another platform the test compares to 1e-9 instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import sys
from pathlib import Path

import numpy as np

from hil.model import ArmModel
from hil.sensors import Measurement

GOLDEN = Path(__file__).resolve().parent / "data" / "controller_golden.npz"
N_CYCLES = 400
STREAMS = {  # stream name -> scenario overrides of plane_4_1
    "3d": ["controller.task=3d"],
    "6d": ["controller.task=6d", f"start.q_rad=[0, 0, 0, 0, {math.pi / 4!r}, 0]"],
}
# variant name -> (law, stream, ControllerConfig replacements)
VARIANTS: dict[str, tuple[str, str, dict[str, object]]] = {
    "iftc_3d": ("iftc", "3d", {}),
    "ic_3d": ("ic", "3d", {}),
    "avic_3d": ("avic", "3d", {}),
    "iftc_6d": ("iftc", "6d", {}),
    "ic_6d": ("ic", "6d", {}),
    "avic_6d": ("avic", "6d", {}),
    "iftc_3d_eq24": ("iftc", "3d", {"accel_estimate": "eq24"}),
    "iftc_3d_vel1": ("iftc", "3d", {"accel_estimate": "vel1"}),
    "iftc_3d_pure_tde": ("iftc", "3d", {"contact_terms": False}),
    "iftc_3d_no_sat": ("iftc", "3d", {"use_sat": False}),
    "iftc_3d_no_null": ("iftc", "3d", {"nullspace_damping_1_s": 0.0}),
    "iftc_3d_mbar": ("iftc", "3d", {"mbar_diag_kgm2": (9.0, 10.0, 0.6, 0.1, 0.09, 0.1)}),
    "iftc_6d_eq24_a05": ("iftc", "6d", {"accel_estimate": "eq24", "alpha1": 0.5}),
    "avic_6d_pure_tde": ("avic", "6d", {"contact_terms": False, "sigma": 0.02}),
}


def platform() -> str:
    """numpy / Pinocchio versions and the CPU features numpy dispatches on."""
    import pinocchio as pin

    feats = getattr(np._core._multiarray_umath, "__cpu_features__", {})  # type: ignore[attr-defined]
    return (f"numpy {np.__version__}, pinocchio {pin.__version__}, cpu "
            + " ".join(sorted(k for k, v in feats.items() if v)))


def scenario_config(stream: str) -> object:
    from hil.scenario import load_scenario, parse_overrides

    return load_scenario("plane_4_1", parse_overrides(STREAMS[stream]))


def record_stream(stream: str, arm: ArmModel) -> dict[str, np.ndarray]:
    """The measurements IFTC saw in a closed loop with the FMU plant (N_CYCLES cycles)."""
    from controller import make_controller
    from hil.plant.factory import make_plant
    from hil.sensors import SensorSuite
    from hil.sim.closed_loop import run_closed_loop

    sc = scenario_config(stream)
    ctrl = make_controller("iftc", sc.controller, arm, sc.scenario.period_s)  # type: ignore[attr-defined]
    seen: list[Measurement] = []

    class Recorder:
        def update(self, m: Measurement) -> np.ndarray:
            seen.append(Measurement(m.t_ns, m.q_rad.copy(), m.dq_rad_s.copy(), m.wrench_S.copy(),
                                    m.tau_prev_nm.copy()))
            return ctrl.update(m)

        def internals(self) -> dict[str, np.ndarray]:
            return dict(ctrl.internals())

    sensors = SensorSuite.from_config(sc.sensors, arm)  # type: ignore[attr-defined]
    plant = make_plant(sc, arm, "fmu")  # type: ignore[arg-type]
    run_closed_loop(plant, Recorder(), sensors, sc.environment, sc.scenario.period_s,  # type: ignore[arg-type, attr-defined]
                    N_CYCLES, internals_keys=())
    return {
        "t_ns": np.array([m.t_ns for m in seen], dtype=np.int64),
        "q": np.stack([m.q_rad for m in seen]), "dq": np.stack([m.dq_rad_s for m in seen]),
        "w": np.stack([m.wrench_S for m in seen]), "tau_prev": np.stack([m.tau_prev_nm for m in seen]),
    }


def replay(variant: str, streams: dict[str, dict[str, np.ndarray]], arm: ArmModel) -> tuple[np.ndarray, dict[str, str]]:
    """Run a fresh law of `variant` over its stream: (torques (n, 6), {internal: sha256 hex})."""
    from controller import make_controller

    kind, stream, repl = VARIANTS[variant]
    sc = scenario_config(stream)
    cfg = dataclasses.replace(sc.controller, **repl)  # type: ignore[attr-defined]
    ctrl = make_controller(kind, cfg, arm, sc.scenario.period_s)  # type: ignore[attr-defined]
    s = streams[stream]
    n = len(s["t_ns"])
    taus = np.empty((n, 6))
    digests: dict[str, hashlib._Hash] = {}
    for k in range(n):
        # Fresh arrays per cycle, as the decoder hands over.
        m = Measurement(int(s["t_ns"][k]), s["q"][k].copy(), s["dq"][k].copy(), s["w"][k].copy(),
                        s["tau_prev"][k].copy())
        taus[k] = ctrl.update(m)
        for key, val in ctrl.internals().items():
            a = np.ascontiguousarray(np.asarray(val, dtype=np.float64))
            digests.setdefault(key, hashlib.sha256()).update(repr(a.shape).encode() + a.tobytes())
    return taus, {k: d.hexdigest() for k, d in sorted(digests.items())}


def golden_platform() -> str:
    with np.load(GOLDEN) as z:
        return str(z["platform"])


def load_golden() -> tuple[dict[str, dict[str, np.ndarray]], dict[str, np.ndarray], dict[str, dict[str, str]]]:
    with np.load(GOLDEN) as z:
        streams = {st: {f: z[f"stream_{st}_{f}"] for f in ("t_ns", "q", "dq", "w", "tau_prev")} for st in STREAMS}
        taus = {v: z[f"tau_{v}"] for v in VARIANTS}
        digests: dict[str, dict[str, str]] = {}
        for v in VARIANTS:
            keys, vals = z[f"intkeys_{v}"], z[f"intsha_{v}"]
            digests[v] = {str(k): str(h) for k, h in zip(keys, vals, strict=True)}
    return streams, taus, digests


def write() -> None:
    from hil.model import load_arm

    arm = load_arm()
    streams = {st: record_stream(st, arm) for st in STREAMS}
    out: dict[str, np.ndarray] = {}
    for st, s in streams.items():
        for f, a in s.items():
            out[f"stream_{st}_{f}"] = a
    for v in VARIANTS:
        taus, dig = replay(v, streams, arm)
        out[f"tau_{v}"] = taus
        out[f"intkeys_{v}"] = np.array(list(dig))
        out[f"intsha_{v}"] = np.array(list(dig.values()))
    out["platform"] = np.array(platform())
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(GOLDEN, **out)  # type: ignore[arg-type]


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help=f"regenerate {GOLDEN.name} from the current laws")
    if not ap.parse_args().write:
        ap.print_help()
        sys.exit(2)
    write()
