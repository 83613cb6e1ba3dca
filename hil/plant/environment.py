"""The contact environment at a time: the surface's position and rate, its stiffness and
damping, sampled from the scenario's `EnvironmentConfig` (`environment_at`). The plant
process sets it on the FMU at every SYNC, the in-process plant at every cycle.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.scenario import EnvironmentConfig


@dataclass(frozen=True)
class EnvironmentSample:
    surface_pos_m: float
    surface_vel_m_s: float
    stiffness_n_m: float
    damping_n_s_m: float


def environment_at(env: EnvironmentConfig, t_s: float) -> EnvironmentSample:
    pos, vel = env.surface(t_s)
    return EnvironmentSample(pos, vel, env.stiffness(t_s), env.damping_n_s_m)
