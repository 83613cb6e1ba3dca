"""Closed-form checks of the controller: Sig/Sat, the outer loop against its analytic step
response, AVIC's stability bound, J / J* / Jdot qdot against finite differences, and TDE
with an exact acceleration history reproducing the computed-torque command."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest

from controller import make_controller, sat, sig
from controller.inner import FiniteTimeTdeInnerLoop, TaskKinematics
from controller.outer import ImpedanceOuterLoop
from hil.errors import ConfigError
from hil.model import ArmModel
from hil.scenario import ControllerConfig
from hil.sensors import Measurement

Q45 = np.array([0.3, -0.4, 0.5, 0.2, math.pi / 4, -0.3])  # well away from singularities


def test_sig_closed_form() -> None:
    x = np.array([-4.0, -0.25, 0.0, 0.25, 4.0])
    np.testing.assert_allclose(sig(x, 0.5), [-2.0, -0.5, 0.0, 0.5, 2.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(sig(x, 1.0), x)
    assert sig(np.array([0.0]), 0.7)[0] == 0.0  # sgn(0) = 0


def test_sat_closed_form() -> None:
    x = np.array([-3.0, -1.0, -0.4, 0.0, 0.9, 1.0, 7.0])
    np.testing.assert_array_equal(sat(x), [-1.0, -1.0, -0.4, 0.0, 0.9, 1.0, 1.0])


def test_alpha2_relation() -> None:
    assert ControllerConfig(alpha1=0.5).alpha2 == pytest.approx(2 / 3)
    assert ControllerConfig(alpha1=0.7).alpha2 == pytest.approx(1.4 / 1.7)


def _outer(kind: str, period_s: float, **kw: object) -> ImpedanceOuterLoop:
    cfg = dataclasses.replace(ControllerConfig(), ref_offset_m=0.0, **kw)  # type: ignore[arg-type]
    o = ImpedanceOuterLoop(kind, cfg, period_s)  # type: ignore[arg-type]
    o.reset([0.0] * 6)
    return o


def test_outer_force_step_matches_analytic_k0() -> None:
    """IFTC force axis, K_d = 0: M x'' + B x' = F_d - F_e, x(0)=x'(0)=0 ->
    x(t) = F/B (t - M/B (1 - exp(-B t / M)))."""
    L = 1e-5
    o = _outer("iftc", L)
    f_e = np.zeros(6)  # free space: the whole F_d is the force error
    f = o.f_d[1]  # -10 N (into the material, world -y)
    m, b = 1.0, 30.0
    n = 20000  # 0.2 s
    for k in range(n):
        o.step(f_e, k * L)
        o.advance()
    t = n * L
    exact = f / b * (t - m / b * (1 - math.exp(-b * t / m)))
    assert o.x_c[1] == pytest.approx(exact, rel=2e-4)
    assert o.xd_c[1] == pytest.approx(f / b * (1 - math.exp(-b * t / m)), rel=2e-4)
    np.testing.assert_allclose(o.x_c[[0, 2]], 0.0, atol=1e-15)  # position axes unaffected


def test_outer_ic_step_matches_analytic_second_order() -> None:
    """IC, eq. 14: M x'' + B x' + K x = -F, a constant F step: underdamped-or-not closed form."""
    L = 1e-5
    o = _outer("ic", L)
    F = 5.0
    f_e = np.array([0.0, F, 0.0, 0.0, 0.0, 0.0])
    m, b, k = 1.0, 30.0, 10.0  # overdamped: roots r1, r2 real
    r1 = (-b + math.sqrt(b * b - 4 * m * k)) / (2 * m)
    r2 = (-b - math.sqrt(b * b - 4 * m * k)) / (2 * m)
    x_inf = -F / k
    n = 100000  # 1 s
    for i in range(n):
        o.step(f_e, i * L)
        o.advance()
    t = n * L
    # x = x_inf (1 + (r2 e^{r1 t} - r1 e^{r2 t}) / (r1 - r2))
    exact = x_inf * (1 + (r2 * math.exp(r1 * t) - r1 * math.exp(r2 * t)) / (r1 - r2))
    assert o.x_c[1] == pytest.approx(exact, rel=1e-4)


def _avic_against_wall(sigma: float, k_e: float, L: float = 1e-3, t_end: float = 6.0,
                       bilateral: bool = False) -> np.ndarray:
    """AVIC outer loop with an ideal inner loop (X = X_c) against a spring wall at y = 0
    (bilateral: the linear system the bound is derived for; else a surface that cannot pull)."""
    o = _outer("avic", L, sigma=sigma, f_d_w=(0.0, -10.0, 0.0, 0.0, 0.0, 0.0))
    ys = []
    for k in range(round(t_end / L)):
        # Material below y = 0: F_e = -K_e * penetration along y.
        pen = -o.x_c[1] if bilateral else max(0.0, -o.x_c[1])
        f_e = np.array([0.0, -k_e * pen, 0.0, 0.0, 0.0, 0.0])
        o.step(f_e, k * L)
        o.advance()
        ys.append(k_e * pen)
        if not math.isfinite(o.x_c[1]) or abs(o.x_c[1]) > 10:
            break
    return np.array(ys)


@pytest.mark.parametrize("k_e", [1000.0, 7000.0])
def test_avic_converges_inside_sigma_bound(k_e: float) -> None:
    # bound: sigma / L < B_d / M_d  ->  sigma < 0.03 at L = 1 ms
    f = _avic_against_wall(sigma=0.02, k_e=k_e)
    assert abs(np.mean(f[-500:]) - 10.0) < 0.01


@pytest.mark.parametrize("k_e", [1000.0, 7000.0])
def test_avic_diverges_outside_sigma_bound(k_e: float) -> None:
    # Linear wall: the oscillation grows without bound (or overflows the 10 m guard).
    f = _avic_against_wall(sigma=0.045, k_e=k_e, bilateral=True)
    assert len(f) < 6000 or np.max(np.abs(f[-1000:] - 10)) > 100 * np.max(np.abs(f[1000:2000] - 10))
    # A real (unilateral) surface: it bounces off and never settles at F_d.
    f = _avic_against_wall(sigma=0.045, k_e=k_e)
    assert np.sqrt(np.mean((f[-1000:] - 10.0) ** 2)) > 1.0


def test_avic_sigma_bound_is_sharp() -> None:
    """Just inside sigma = L B_d / M_d converges (slowly), just outside grows."""
    inside = _avic_against_wall(sigma=0.027, k_e=3000.0, bilateral=True, t_end=20.0)
    outside = _avic_against_wall(sigma=0.033, k_e=3000.0, bilateral=True, t_end=20.0)
    assert np.max(np.abs(inside[-1000:] - 10)) < np.max(np.abs(inside[:1000] - 10))
    assert len(outside) < 20000 or np.max(np.abs(outside[-1000:] - 10)) > np.max(np.abs(outside[:1000] - 10))


def test_fk_jacobian_and_jdot_qdot_against_finite_differences(arm: ArmModel) -> None:
    kin = TaskKinematics(arm)
    q, dq = Q45.copy(), np.array([0.2, -0.1, 0.3, 0.4, -0.2, 0.5])
    kin.compute(q, dq)
    J, p, jdqd = kin.J.copy(), kin.p.copy(), kin.jdqd.copy()
    h = 1e-6
    J_fd = np.zeros((3, 6))
    for i in range(6):
        dqi = np.zeros(6)
        dqi[i] = h
        kin.compute(q + dqi, dq)
        pp = kin.p.copy()
        kin.compute(q - dqi, dq)
        J_fd[:, i] = (pp - kin.p) / (2 * h)
    np.testing.assert_allclose(J[:3], J_fd, atol=1e-8)
    # Jdot qdot = d/dt (J(q(t)) qdot) at fixed qdot along q(t) = q + t qdot.
    kin.compute(q + h * dq, dq)
    Jp = kin.J.copy()
    kin.compute(q - h * dq, dq)
    Jm = kin.J.copy()
    np.testing.assert_allclose(jdqd, (Jp - Jm) / (2 * h) @ dq, atol=1e-7)
    # Back at q after the perturbed passes: the same placement bit for bit (no state kept
    # between passes), and it is the tool frame's placement by pinocchio's own FK.
    kin.compute(q, dq)
    np.testing.assert_array_equal(kin.p, p)
    data = arm.model.createData()
    pin.framesForwardKinematics(arm.model, data, q)
    np.testing.assert_allclose(p, data.oMf[arm.tool_frame_id].translation, rtol=0, atol=1e-12)
    assert np.linalg.norm(p) > 0.1  # a real placement, not the origin


def _inner(arm: ArmModel, task: str, **kw: object) -> FiniteTimeTdeInnerLoop:
    cfg = dataclasses.replace(ControllerConfig(task=task), **kw)  # type: ignore[arg-type]
    return FiniteTimeTdeInnerLoop(cfg, arm, 1e-3, cfg.alpha1)


@pytest.mark.parametrize("task", ["3d", "6d"])
def test_jstar_solve_realizes_task_acceleration(arm: ArmModel, task: str) -> None:
    """J qdd_ref + Jdot qdot = u (J* = J^T (J J^T)^-1 is a right inverse), and for 3-D the
    remainder is the null-space projection of -k dq, equal to (I - pinv(J) J) v."""
    inner = _inner(arm, task)
    q, dq = Q45.copy(), np.array([0.1, 0.2, -0.1, 0.3, 0.2, -0.2])
    x0 = inner.start(q, dq)
    inner.sense(q, dq, np.zeros(6))
    x_c = x0 + np.array([0.003, -0.002, 0.001, 0.01, -0.02, 0.005])
    inner.command(q, dq, np.zeros(6), x_c, np.zeros(6), np.zeros(6))
    m = 6 if task == "6d" else 3
    J = inner.kin.J[:m]
    np.testing.assert_allclose(J @ inner.qdd_ref + inner.kin.jdqd[:m], inner.u, atol=1e-9)
    if task == "3d":
        v = -inner.k_null * dq
        null = (np.eye(6) - np.linalg.pinv(J) @ J) @ v
        rng_part = np.linalg.pinv(J) @ (inner.u - inner.kin.jdqd[:3])
        np.testing.assert_allclose(inner.qdd_ref, rng_part + null, atol=1e-9)


def test_tde_with_exact_history_reproduces_computed_torque(arm: ArmModel) -> None:
    """If tau_{t-L} = M a + h + J^T F_e and the estimated qdd_{t-L} = a = qdd_ref (steady
    operation, same state), TDE gives exactly the computed-torque command
    M qdd_ref + h(q, dq) + J^T F_e, whatever the constant Mbar."""
    model, data = arm.model, arm.model.createData()
    q, dq = Q45.copy(), np.array([0.1, -0.2, 0.15, 0.1, -0.1, 0.2])
    w_s = np.array([1.0, -8.0, 0.5, 0.02, -0.01, 0.03])
    L = 1e-3
    inner = _inner(arm, "6d")
    x0 = inner.start(q, dq)
    x_c = x0 + np.array([0.002, -0.001, 0.0015, 0.01, 0.0, -0.01])
    xd_c, xdd_c = np.array([0.01, 0, 0, 0, 0.02, 0]), np.array([0.1, -0.2, 0, 0, 0, 0.3])

    def set_history(a: np.ndarray, jtf: np.ndarray) -> None:
        d1 = dq * L
        inner.q_hist = [q - d1, q - 2 * d1 + a * L * L, np.zeros(6)]
        inner.dq_prev = dq - a * L
        inner.jtf_prev = jtf.copy()
        inner.n_samples = 5

    inner.sense(q, dq, w_s)
    jtf = inner.kin.J.T @ inner.f_w
    set_history(np.zeros(6), jtf)
    inner.command(q, dq, np.zeros(6), x_c, xd_c, xdd_c)
    a = inner.qdd_ref.copy()  # independent of the history
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    h = pin.nonLinearEffects(model, data, q, dq)
    tau_prev = M @ a + h + jtf
    set_history(a, jtf)
    inner.sense(q, dq, w_s)
    tau = inner.command(q, dq, tau_prev, x_c, xd_c, xdd_c)
    np.testing.assert_allclose(inner.qdd_est, a, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(tau, M @ a + h + jtf, rtol=1e-6, atol=1e-6)
    # And the Mbar used is half the diagonal of M(q) at the first sample (the default).
    np.testing.assert_allclose(inner.mbar, 0.5 * np.diag(M))


def test_make_controller_kinds_and_purity(arm: ArmModel) -> None:
    cfg = ControllerConfig()
    m0 = Measurement(0, np.zeros(6), np.zeros(6), np.array([0, -10.0, 0, 0, 0, 0]), np.zeros(6))
    outs = {}
    for kind in ("ic", "avic", "iftc"):
        a, b = make_controller(kind, cfg, arm, 1e-3), make_controller(kind, cfg, arm, 1e-3)
        ta, tb = a.update(m0), b.update(m0)
        np.testing.assert_array_equal(ta, tb)  # deterministic, no hidden clock
        outs[kind] = ta
        assert set(a.internals()) >= {"X", "X_c", "X_c_dd", "F_d", "e", "H_hat"}
    assert np.isfinite(list(outs.values())).all()
    with pytest.raises(ConfigError, match="choose from"):
        make_controller("pid", cfg, arm, 1e-3)


def _iftc_against_wall(k_e: float, L: float = 1e-3, t_end: float = 4.0, **kw: object) -> float:
    """IFTC outer loop with an ideal inner loop (X = X_c) against a spring wall at y = 0 (X_d at
    the wall): the mean force magnitude over the last 0.5 s."""
    o = _outer("iftc", L, f_d_w=(0.0, -10.0, 0.0, 0.0, 0.0, 0.0), **kw)
    fs = []
    for k in range(round(t_end / L)):
        f = k_e * max(0.0, -o.x_c[1])
        o.step(np.array([0.0, -f, 0.0, 0.0, 0.0, 0.0]), k * L)
        o.advance()
        fs.append(f)
    return float(np.mean(fs[-500:]))


def test_iftc_k_d_on_force_axes_honoured_with_its_steady_error() -> None:
    """Default: K_d = 0 along the force axis, F_e -> F_d. With k_d_on_force_axes the K_d of
    k_d_n_m acts there and the steady force is F_d K_e / (K_e + K_d) (X_d at the wall)."""
    k_e, f_d = 1000.0, 10.0
    assert _iftc_against_wall(k_e, k_d_n_m=(10.0, 500.0, 10.0, 10.0, 10.0, 10.0)) == pytest.approx(f_d, abs=1e-6)
    k_d = 500.0
    got = _iftc_against_wall(k_e, k_d_n_m=(10.0, k_d, 10.0, 10.0, 10.0, 10.0), k_d_on_force_axes=True)
    assert got == pytest.approx(f_d * k_e / (k_e + k_d), abs=1e-4)
    o = _outer("iftc", 1e-3, k_d_on_force_axes=True)
    assert o.k_d[1] == 10.0 and _outer("iftc", 1e-3).k_d[1] == 0.0 and _outer("ic", 1e-3).k_d[1] == 10.0


def test_per_axis_k_d_on_a_force_axis_must_be_declared() -> None:
    from hil.scenario import load_scenario, parse_overrides

    per_axis = "controller.k_d_n_m=[10.0, 25.0, 10.0, 10.0, 10.0, 10.0]"
    assert load_scenario("plane_4_1").controller.k_d_n_m == (10.0,) * 6  # the scalar form loads
    with pytest.raises(ConfigError, match=r"controller\.k_d_n_m\[1\] = 25.0 is along force axis y.*"
                                          r"controller\.k_d_on_force_axes = true"):
        load_scenario("plane_4_1", parse_overrides([per_axis]))
    for flag in ("true", "false"):
        sc = load_scenario("plane_4_1", parse_overrides([per_axis, f"controller.k_d_on_force_axes={flag}"]))
        assert sc.controller.k_d_n_m[1] == 25.0 and sc.controller.k_d_on_force_axes is (flag == "true")
    # Zero along the force axis needs no declaration.
    load_scenario("plane_4_1", parse_overrides(["controller.k_d_n_m=[10.0, 0.0, 10.0, 10.0, 10.0, 10.0]"]))
    # A scalar other than the paper's 10 N/m acts on the force axis for IC only: it must say so too.
    with pytest.raises(ConfigError, match=r"controller\.k_d_n_m = 50.0 \(one value for every axis\) is "
                                          r"along force axis y.*controller\.k_d_on_force_axes = true"):
        load_scenario("plane_4_1", parse_overrides(["controller.k_d_n_m=50"]))
    sc = load_scenario("plane_4_1", parse_overrides(["controller.k_d_n_m=50", "controller.k_d_on_force_axes=false"]))
    assert sc.controller.k_d_n_m == (50.0,) * 6 and sc.controller.k_d_on_force_axes is False
    assert load_scenario("plane_4_1", parse_overrides(["controller.k_d_n_m=10"])).controller.k_d_n_m == (10.0,) * 6


@pytest.mark.parametrize("kind", ["ic", "avic", "iftc"])
@pytest.mark.parametrize("q", [np.zeros(6), Q45])
def test_first_sample_at_rest_h_hat_is_the_model_gravity_torque(arm: ArmModel, kind: str,
                                                                q: np.ndarray) -> None:
    """No history yet (cycle 0, at rest, no contact): the TDE estimate H_hat is g(q), the
    model's gravity torque, here by pinocchio's RNEA with zero velocity and acceleration."""
    c = make_controller(kind, ControllerConfig(), arm, 1e-3)
    c.update(Measurement(0, q.copy(), np.zeros(6), np.zeros(6), np.zeros(6)))
    zero = np.zeros(6)
    g = pin.rnea(arm.model, arm.model.createData(), q, zero, zero)
    assert np.max(np.abs(g)) > 10  # gravity loads the arm: the comparison is not of zeros
    np.testing.assert_allclose(c.internals()["H_hat"], g, rtol=1e-12, atol=1e-9)
