"""`hil simulate-fmu`: run the arm FMU alone through a few canned cases and print a table.

Cases: `free-fall` (no torque from q = 0), `hold` (tau = g(q0) from Pinocchio: the arm must
stay put), `energy` (free swing, no friction/contact: total energy drift), `contact` (the
paper's start pose pressed on a K_e = 1000 N/m surface at y = -0.130, material below). Each
prints final position, tool point, contact force and energy drift; `--plot` writes a PNG.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.plant.fmu import ArmFmu, PlantOutputs

CASES = ("free-fall", "hold", "energy", "contact")


@dataclass(frozen=True)
class CaseResult:
    name: str
    t_s: np.ndarray
    q_rad: np.ndarray  # (n, 6)
    p_WE: np.ndarray  # (n, 3)
    f_W: np.ndarray  # (n, 3)
    energy_j: np.ndarray  # (n,)


def run_case(fmu_path: Path, name: str, duration_s: float, dt_s: float = 1e-3) -> CaseResult:
    import pinocchio as pin

    from hil.model import load_arm

    arm = load_arm()
    data = arm.new_data()
    params: dict[str, float | int | bool] = {}
    q0 = np.zeros(6)
    dq0 = np.zeros(6)
    env = (0.0, 0.0, 0.0, 0.0)
    tau = np.zeros(6)
    if name == "hold":
        tau = pin.computeGeneralizedGravity(arm.model, data, q0)
    elif name == "energy":
        q0 = np.array([0.3, -0.5, 0.4, 0.2, 0.6, 0.1])
        dq0 = np.array([0.5, -0.5, 0.8, 1.0, -1.0, 1.0])
    elif name == "contact":
        params = {"env_material_side": -1}
        env = (-0.130, 0.0, 1000.0, 2.0)
        J = pin.computeFrameJacobian(arm.model, data, q0, arm.tool_frame_id,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        # gravity + 25 N pushed into the surface (-y): settles 25 mm deep where K_e dx = 25 N.
        tau = pin.computeGeneralizedGravity(arm.model, data, q0) + J.T @ np.array([0, -25.0, 0, 0, 0, 0])
    elif name != "free-fall":
        raise ValueError(f"unknown case {name!r}; choose from {CASES}")
    n = round(duration_s / dt_s)
    rows: list[PlantOutputs] = []
    with ArmFmu(fmu_path, parameters=params, q0_rad=q0, dq0_rad_s=dq0) as f:
        f.set_environment(*env)
        rows.append(f.outputs())
        for _ in range(n):
            rows.append(f.step(tau, dt_s))
    return CaseResult(
        name=name,
        t_s=np.array([r.t_s for r in rows]),
        q_rad=np.array([r.q_rad for r in rows]),
        p_WE=np.array([r.p_WE for r in rows]),
        f_W=np.array([r.wrench_W[:3] for r in rows]),
        energy_j=np.array([r.energy_kinetic_j + r.energy_potential_j for r in rows]),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cases", nargs="*", default=list(CASES), help=f"cases (default all: {', '.join(CASES)})")
    parser.add_argument("--duration", type=float, default=1.0, help="simulated seconds per case (default 1)")
    parser.add_argument("--fmu", type=Path, default=None, help="FMU file (default: build/ensure the project's)")
    parser.add_argument("--plot", type=Path, default=None, help="write a PNG with q_2, tool y and F_y")


def run(args: argparse.Namespace) -> int:
    from plant_fmu.build import ensure_built

    fmu = args.fmu or ensure_built(progress=lambda m: print(f"[build-fmu] {m}", file=sys.stderr))
    results = [run_case(fmu, c, args.duration) for c in args.cases]
    print(f"{'case':<10} {'t_s':>6} {'q2_rad':>10} {'q3_rad':>10} {'tool_y_m':>10} {'tool_z_m':>10} "
          f"{'F_y_N':>9} {'E_drift_rel':>12}")
    for r in results:
        drift = float(np.max(np.abs(r.energy_j - r.energy_j[0])) / abs(r.energy_j[0]))
        print(f"{r.name:<10} {r.t_s[-1]:6.3f} {r.q_rad[-1, 1]:10.5f} {r.q_rad[-1, 2]:10.5f} "
              f"{r.p_WE[-1, 1]:10.5f} {r.p_WE[-1, 2]:10.5f} {r.f_W[-1, 1]:9.3f} {drift:12.3e}")
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
        for r in results:
            axes[0].plot(r.t_s, r.q_rad[:, 1], label=r.name)
            axes[1].plot(r.t_s, r.p_WE[:, 1], label=r.name)
            axes[2].plot(r.t_s, r.f_W[:, 1], label=r.name)
        axes[0].set_ylabel("q_2 [rad]")
        axes[1].set_ylabel("tool y [m]")
        axes[2].set_ylabel("F_e,y [N]")
        axes[2].set_xlabel("t [s]")
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=100)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0
