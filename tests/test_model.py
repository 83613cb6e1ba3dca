"""The arm model from the one URDF: start pose and mass matrix (issue 2, "one source of truth")."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from hil.model import ArmModel


def test_fk_at_zero_is_paper_start_pose(arm: ArmModel) -> None:
    data = arm.new_data()
    pin.framesForwardKinematics(arm.model, data, np.zeros(6))
    oMt = data.oMf[arm.tool_frame_id]
    np.testing.assert_allclose(oMt.translation, [1.1003, -0.1505, 0.645], atol=1e-12)
    np.testing.assert_allclose(oMt.rotation, np.eye(3), atol=1e-12)


def test_mass_matrix_spd_over_random_configurations(arm: ArmModel) -> None:
    rng = np.random.default_rng(2)
    data = arm.new_data()
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, 6)
        M = pin.crba(arm.model, data, q)
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        np.testing.assert_allclose(M, M.T, atol=0)
        eig = np.linalg.eigvalsh(M)
        # Armature keeps the smallest eigenvalue near the wrist rotors' 0.17 kg m^2.
        assert eig.min() > 0.1, eig
    # The diagonal at q0 quoted in docs/design.md, Control (armature included).
    M0 = pin.crba(arm.model, data, np.zeros(6))
    np.testing.assert_allclose(np.diag(M0)[:3], [18.8, 19.6, 1.23], rtol=0.02)
