"""The arm model, loaded from the project's one URDF file.

`hil/models/puma560_paper.urdf` is the single source of truth for the paper's Table 1 arm
(Corke's puma560 reading, see docs/design.md, Control). Pinocchio parses the kinematics, inertias,
joint limits and friction; this module adds what URDF has no standard field for but the
file still carries in its `<transmission>` elements: the gear ratio and motor inertia of
each joint, from which the reflected armature Jm G^2 enters `model.armature`. The
controller builds its kinematic model here and the FMU build generates its compiled model
from the same `ArmModel`, so no number of the arm is written twice.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from hil.errors import ModelError

URDF_PATH = Path(__file__).resolve().parent / "models" / "puma560_paper.urdf"
TOOL_FRAME = "tool"
N_JOINTS = 6


@dataclass(frozen=True)
class JointDrive:
    """One joint's actuation data as the URDF states it."""

    joint: str
    gear_ratio: float  # motor revolutions per joint revolution (sign = direction)
    motor_inertia_kgm2: float  # rotor inertia, motor side
    armature_kgm2: float  # reflected inertia Jm G^2, joint side
    effort_limit_nm: float  # peak joint torque
    velocity_limit_rad_s: float
    lower_rad: float
    upper_rad: float
    viscous_nm_s_rad: float  # joint-side viscous friction
    coulomb_nm: float  # joint-side Coulomb friction


@dataclass(frozen=True)
class ArmModel:
    """A Pinocchio model of the arm with armature set, plus the tool frame id."""

    model: pin.Model
    tool_frame_id: int
    drives: tuple[JointDrive, ...]
    urdf_path: Path
    payload_mass_kg: float

    def new_data(self) -> pin.Data:
        return self.model.createData()


def _read_transmissions(urdf_path: Path) -> dict[str, tuple[float, float]]:
    """Gear ratio and motor inertia per joint name, from `<transmission>` elements."""
    root = ET.parse(urdf_path).getroot()
    out: dict[str, tuple[float, float]] = {}
    for trans in root.iter("transmission"):
        joint = trans.find("joint")
        actuator = trans.find("actuator")
        if joint is None or actuator is None:
            raise ModelError(f"{urdf_path}: transmission {trans.get('name')!r} lacks joint/actuator")
        ratio = actuator.findtext("mechanicalReduction")
        inertia = actuator.findtext("motorInertia")
        if ratio is None or inertia is None:
            raise ModelError(
                f"{urdf_path}: transmission {trans.get('name')!r} needs <mechanicalReduction> "
                "and <motorInertia> inside <actuator>"
            )
        out[str(joint.get("name"))] = (float(ratio), float(inertia))
    return out


def load_arm(urdf_path: Path | str = URDF_PATH, payload_mass_kg: float = 0.0) -> ArmModel:
    """Load the arm; `payload_mass_kg` adds a point mass at the tool point (link 6)."""
    path = Path(urdf_path)
    if not path.is_file():
        raise ModelError(f"arm model file not found: {path} (the default is {URDF_PATH})")
    if payload_mass_kg < 0.0 or not np.isfinite(payload_mass_kg):
        raise ModelError(f"payload_mass_kg must be finite and >= 0, got {payload_mass_kg}")
    try:
        model = pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as exc:
        raise ModelError(f"{path}: Pinocchio could not parse it: {exc}") from exc
    if model.nq != N_JOINTS or model.nv != N_JOINTS:
        raise ModelError(f"{path}: expected {N_JOINTS} revolute joints, got nq={model.nq}")
    if not model.existFrame(TOOL_FRAME):
        raise ModelError(f"{path}: no frame named {TOOL_FRAME!r}")
    trans = _read_transmissions(path)
    drives = []
    armature = np.zeros(N_JOINTS)
    for i in range(N_JOINTS):
        name = model.names[i + 1]
        if name not in trans:
            raise ModelError(f"{path}: joint {name!r} has no <transmission>")
        ratio, jm = trans[name]
        armature[i] = jm * ratio * ratio
        drives.append(
            JointDrive(
                joint=name,
                gear_ratio=ratio,
                motor_inertia_kgm2=jm,
                armature_kgm2=float(armature[i]),
                effort_limit_nm=float(model.effortLimit[i]),
                velocity_limit_rad_s=float(model.velocityLimit[i]),
                lower_rad=float(model.lowerPositionLimit[i]),
                upper_rad=float(model.upperPositionLimit[i]),
                viscous_nm_s_rad=float(model.damping[i]),
                coulomb_nm=float(model.friction[i]),
            )
        )
    model.armature = armature
    tool_id = model.getFrameId(TOOL_FRAME)
    if payload_mass_kg > 0.0:
        frame = model.frames[tool_id]
        payload = pin.Inertia.FromSphere(payload_mass_kg, 0.0)
        # The tool frame is fixed on the last joint: move the point mass into that joint's frame.
        model.appendBodyToJoint(frame.parentJoint, payload, frame.placement)
    return ArmModel(
        model=model,
        tool_frame_id=tool_id,
        drives=tuple(drives),
        urdf_path=path,
        payload_mass_kg=payload_mass_kg,
    )
