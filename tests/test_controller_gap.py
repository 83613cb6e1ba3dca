"""Missed cycles seen by the control law: a measurement whose time jumps by g > 1 periods.

The law has no interface for it: `ImpedanceController.update` sees the gap in t_ns. The
outer loop must integrate X_c over the g - 1 missed periods with its last X_c'' before the
step, and the inner loop's acceleration estimate must not difference unequally spaced
samples ("vel1" over g L right after the gap, "pos2" / "eq24" again once enough samples
at the period are in). The expected values are derived here from the formulas, not from
the controller's own code paths.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller import make_controller
from controller.impedance import ImpedanceController
from hil.model import ArmModel
from hil.scenario import ControllerConfig
from hil.sensors import Measurement

L = 1e-3
L_NS = 1_000_000
Q0 = np.array([0.3, -0.4, 0.5, 0.2, math.pi / 4, -0.3])


def _sample(i: int, k: int) -> Measurement:
    """The i-th sample of a smooth, moving, in-contact stream, stamped at cycle k."""
    s = 0.01 * i
    q = Q0 + np.array([0.02, -0.01, 0.015, 0.01, -0.02, 0.005]) * math.sin(3 * s) + 1e-3 * i
    dq = np.array([0.06, -0.03, 0.045, 0.03, -0.06, 0.015]) * math.cos(3 * s) + 0.1 * math.sin(i)
    w = np.array([1.0, -12.0 - i, 2.0, 0.1, -0.2, 0.05])
    tau = np.array([1.0, 20.0, 5.0, 0.5, 0.3, 0.1]) + 0.01 * i
    return Measurement(k * L_NS, q, dq, w, tau)


def _controller(arm: ArmModel, kind: str = "iftc", **kw: object) -> ImpedanceController:
    cfg = dataclasses.replace(ControllerConfig(), **kw)  # type: ignore[arg-type]
    return make_controller(kind, cfg, arm, L)


def _capture_step(c: ImpedanceController) -> list[tuple[list[float], list[float]]]:
    """X_c, X_c' as the outer loop's step sees them, every update."""
    seen: list[tuple[list[float], list[float]]] = []
    step = c.outer.step

    def spy(f: object, t_s: float) -> list[float]:
        seen.append((list(c.outer._x_c), list(c.outer._xd_c)))
        return step(f, t_s)  # type: ignore[arg-type]

    c.outer.step = spy  # type: ignore[method-assign, assignment]
    return seen


@pytest.mark.parametrize("g", [2, 5])
def test_gap_integrates_outer_loop_and_uses_vel1_over_the_gap(arm: ArmModel, g: int) -> None:
    c = _controller(arm)
    seen = _capture_step(c)
    n0 = 6
    for i in range(n0):  # cycles 0..5 at the period
        c.update(_sample(i, i))
    # The outer loop's state after the last update: integrate it g - 1 more periods with
    # the last X_c'' (semi-implicit Euler, as the outer loop's docstring states).
    x, xd, xdd = np.array(c.outer._x_c), np.array(c.outer._xd_c), np.array(c.outer._xdd_c)
    for _ in range(g - 1):
        xd = xd + L * xdd
        x = x + L * xd
    dq_prev = _sample(n0 - 1, n0 - 1).dq_rad_s
    k_gap = n0 - 1 + g  # cycles n0 .. n0 + g - 2 missed
    m_gap = _sample(n0, k_gap)
    c.update(m_gap)
    np.testing.assert_allclose(seen[-1][0], x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(seen[-1][1], xd, rtol=0, atol=1e-15)
    # vel1 over the real spacing g L (not pos2 across unequal spacing, not over L).
    np.testing.assert_allclose(c.inner.qdd_est, (m_gap.dq_rad_s - dq_prev) / (g * L), rtol=1e-12)
    # Next sample, one period later: one sample at the period in the history -> vel1 over L.
    m1 = _sample(n0 + 1, k_gap + 1)
    c.update(m1)
    np.testing.assert_allclose(c.inner.qdd_est, (m1.dq_rad_s - m_gap.dq_rad_s) / L, rtol=1e-12)
    # Two samples at the period: pos2 again, (q_k - 2 q_k-1 + q_k-2) / L^2.
    m2 = _sample(n0 + 2, k_gap + 2)
    c.update(m2)
    expect = (m2.q_rad - 2 * m1.q_rad + m_gap.q_rad) / (L * L)
    np.testing.assert_allclose(c.inner.qdd_est, expect, rtol=1e-9)


def test_gap_outer_loop_matches_a_controller_told_by_hand(arm: ArmModel) -> None:
    """A second controller fed the same samples, whose outer loop is advanced over the gap
    by hand and whose samples carry no gap, gives the same X_c at the step after the gap."""
    g = 3
    a, b = _controller(arm, "avic"), _controller(arm, "avic")
    seen_a, seen_b = _capture_step(a), _capture_step(b)
    for i in range(4):
        a.update(_sample(i, i))
        b.update(_sample(i, i))
    for _ in range(g - 1):
        b.outer.advance()
    a.update(_sample(4, 3 + g))
    b.update(_sample(4, 4))  # no gap in b's time stamps: only the hand-made advance
    assert seen_a[-1] == seen_b[-1]


def test_eq24_waits_for_three_spaced_samples_after_a_gap(arm: ArmModel) -> None:
    c = _controller(arm, accel_estimate="eq24")
    for i in range(5):
        c.update(_sample(i, i))
    ms = [_sample(5, 8)] + [_sample(5 + j, 8 + j) for j in range(1, 4)]
    c.update(ms[0])  # gap of 4: vel1 over 4 L
    np.testing.assert_allclose(c.inner.qdd_est, (ms[0].dq_rad_s - _sample(4, 4).dq_rad_s) / (4 * L),
                               rtol=1e-12)
    for j in (1, 2):  # one, then two samples at the period: still vel1 over L
        c.update(ms[j])
        np.testing.assert_allclose(c.inner.qdd_est, (ms[j].dq_rad_s - ms[j - 1].dq_rad_s) / L, rtol=1e-12)
    c.update(ms[3])  # three: eq24 over the history (q_k-1 - 2 q_k-2 + q_k-3) / L^2
    expect = (ms[2].q_rad - 2 * ms[1].q_rad + ms[0].q_rad) / (L * L)
    np.testing.assert_allclose(c.inner.qdd_est, expect, rtol=1e-9)


def test_no_gap_is_unchanged(arm: ArmModel) -> None:
    """Without a gap nothing of the above runs: pos2 from the third sample on."""
    c = _controller(arm)
    ms = [_sample(i, i) for i in range(3)]
    for m in ms:
        c.update(m)
    expect = (ms[2].q_rad - 2 * ms[1].q_rad + ms[0].q_rad) / (L * L)
    np.testing.assert_allclose(c.inner.qdd_est, expect, rtol=1e-9)
