"""The controller's [safety] limits: unit checks at their boundaries and lock-step runs across them.

Unit part: `SafetyLimits.check` against an independent statement of each limit (strictly
"exceeds" = no stop at equality), at, just below and just above every limit, per joint and
sign, and the message it returns naming the limit, the joint and the values.

Bus part: `hil run --transport virtual` (ControllerNode + PlantNode on python-can's virtual
bus, lock-step) of plane_4_1 with one limit set just below what the run reaches. The cycle
of the stop is predicted from the in-process closed loop (bit-exact with the HIL) by an
independent computation of the measured quantity; the test checks the stop and its reason,
that no command of the violating cycle went out, that every drive is torque-off within 3
SYNC groups (docs/reliability.md's goal for a limit checked every cycle) and the
`safe_stop` event in the controller's MCAP. A non-finite command is one more stop.
"""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.analysis.wirelog import control_view, wire_cycles
from hil.control.safety import SafetyLimits
from hil.fieldbus.cia402 import CW_QUICK_STOP, State, state_from_statusword
from hil.fieldbus.layout import load_layout
from hil.recording.reader import open_recording
from hil.scenario import SafetyConfig, load_scenario
from hil.sensors import Measurement, SensorSuite
from hil.sim.closed_loop import Trace

SCENARIO = "plane_4_1"
DURATION_S = 0.3
PERIOD_S = 0.001
GRACE_SYNC_GROUPS = 3  # docs/reliability.md: off within the limit + 3 SYNC groups

# --- unit: the limits at their boundaries -------------------------------------------------

P = 0.25  # a period that is a power of two: rate = delta / P is exact in binary floats


def _meas(q: Any = 0.0, dq: Any = 0.0, f: Any = (0.0, 0.0, 0.0)) -> Measurement:
    return Measurement(0, np.broadcast_to(np.asarray(q, float), (6,)).copy(),
                       np.broadcast_to(np.asarray(dq, float), (6,)).copy(),
                       np.array([*f, 0.0, 0.0, 0.0], float), np.zeros(6))


LO = (-1.0, -2.0, -1.5, -1.0, -1.0, -1.0)
HI = (1.0, 2.0, 0.5, 1.0, 1.0, 1.0)
DQ = (1.0, 2.0, 4.0, 1.0, 1.0, 1.0)


def _all(**kw: Any) -> SafetyLimits:
    base: dict[str, Any] = dict(max_contact_force_n=10.0, q_lower_rad=LO, q_upper_rad=HI,
                                max_dq_rad_s=DQ, max_torque_rate_nm_s=8.0)
    base.update(kw)
    return SafetyLimits(**base)


def _vec(j: int, v: float, base: float = 0.0) -> np.ndarray:
    x = np.full(6, base)
    x[j] = v
    return x


def test_nothing_violated_is_no_stop_and_off_limits_check_nothing() -> None:
    lim = _all()
    u = np.ones(6)
    assert lim.check(5, _meas(), u, u, P, np.zeros(6)) is None
    assert lim.check(5, _meas(), u, None, P, None) is None
    off = SafetyLimits()  # every limit off: nothing stops, however large
    huge = _meas(q=1e6, dq=1e6, f=(1e6, 1e6, 1e6))
    assert off.check(3, huge, np.full(6, 1e9), np.zeros(6), P, np.zeros(6)) is None
    # The "is None" of check must agree with _explain on a clean cycle (it formats the stop).
    assert lim._explain(5, _meas(), u, np.ones(6) * 0.5, P, np.zeros(6)) is None
    assert SafetyLimits()._explain(5, huge, np.full(6, 1e9), np.zeros(6), P, np.zeros(6)) is None
    # Every limit exactly reached, none exceeded: no message either (check and _explain agree
    # on "exceeds" at the boundary).
    at_lim = _all(q_lower_rad=LO, q_upper_rad=(*HI[:2], 2.0 * P * DQ[2] + 1e-6, *HI[3:]))
    at = _meas(q=_vec(2, 2.0 * P * DQ[2] + 1e-6), dq=_vec(4, -DQ[4]), f=(6.0, 0.0, 8.0))
    assert at_lim._explain(1, at, _vec(1, 8.0 * P), np.zeros(6), P, np.zeros(6)) is None
    assert at_lim._explain(1, _meas(q=LO), np.zeros(6), None, P, None) is None


def test_a_clean_cycle_never_formats_a_message(monkeypatch: pytest.MonkeyPatch) -> None:
    """The per-cycle fast path: only a cycle that violates a limit goes through `_explain`
    (it is numpy and builds strings). Limits switched off do not count as violated."""
    def boom(*_a: object, **_k: object) -> str:
        raise AssertionError("_explain called on a clean cycle")

    monkeypatch.setattr(SafetyLimits, "_explain", boom)
    u_prev = np.zeros(6)
    big = _meas(q=0.5, dq=0.5, f=(500.0, 0.0, 0.0))
    assert _all(max_contact_force_n=0.0).check(1, big, np.zeros(6), u_prev, P, np.full(6, 0.5)) is None
    fast = np.full(6, 100.0)  # a torque step of 400 N.m/s, rate limit off
    assert _all(max_torque_rate_nm_s=0.0).check(1, _meas(), fast, u_prev, P, np.zeros(6)) is None
    assert _all(q_lower_rad=(), q_upper_rad=()).check(1, _meas(q=9.0), np.zeros(6), u_prev, P) is None
    assert _all(max_dq_rad_s=()).check(1, _meas(dq=9.0, q=0.4), np.zeros(6), u_prev, P, np.zeros(6)) is None
    # Every limit exactly reached, none exceeded: a clean cycle too.
    lim = _all(q_lower_rad=LO, q_upper_rad=(*HI[:2], 2.0 * P * DQ[2] + 1e-6, *HI[3:]))
    at = _meas(q=_vec(2, 2.0 * P * DQ[2] + 1e-6), dq=_vec(4, -DQ[4]), f=(6.0, 0.0, 8.0))
    assert lim.check(1, at, _vec(1, 8.0 * P), u_prev, P, np.zeros(6)) is None
    assert lim.check(1, _meas(q=LO), np.zeros(6), None, P) is None


def test_a_limit_switched_off_never_claims_the_stop() -> None:
    """Another limit's stop is not reported as the (off) force or rate limit."""
    u_prev = np.zeros(6)
    fast = np.full(6, 100.0)
    msg = _all(max_contact_force_n=0.0).check(1, _meas(q=_vec(0, 1.5), f=(500.0, 0, 0)), fast, u_prev, P)
    assert msg is not None and "joint 1 at 1.5000 rad" in msg
    msg = _all(max_torque_rate_nm_s=0.0).check(1, _meas(dq=_vec(5, 1.5)), fast, u_prev, P)
    assert msg is not None and "joint 6 velocity" in msg


@pytest.mark.parametrize("f", [(10.0, 0.0, 0.0), (0.0, -10.0, 0.0), (6.0, 0.0, 8.0)])
def test_contact_force_exactly_at_the_limit_is_allowed(f: tuple[float, float, float]) -> None:
    assert math.sqrt(sum(x * x for x in f)) == 10.0
    assert _all().check(0, _meas(f=f), np.zeros(6), None, P) is None


@pytest.mark.parametrize("f", [(10.001, 0.0, 0.0), (0.0, 0.0, -10.001), (6.0, 0.0, 8.001)])
def test_contact_force_above_the_limit_stops_naming_it(f: tuple[float, float, float]) -> None:
    msg = _all().check(7, _meas(f=f), np.zeros(6), None, P)
    norm = math.sqrt(sum(x * x for x in f))
    assert msg == (f"cycle 7: contact force {norm:.1f} N exceeds safety.max_contact_force_n = 10 N")


def test_contact_force_off_ignores_any_force() -> None:
    lim = _all(max_contact_force_n=0.0)
    assert lim.check(0, _meas(f=(500.0, 0.0, 0.0)), np.zeros(6), None, P) is None
    assert lim._explain(0, _meas(f=(500.0, 0.0, 0.0)), np.zeros(6), None, P, None) is None


@pytest.mark.parametrize("j", range(6))
def test_joint_limits_inclusive_at_both_ends(j: int) -> None:
    lim = _all()
    for v in (LO[j], HI[j]):
        assert lim.check(0, _meas(q=_vec(j, v)), np.zeros(6), None, P) is None
    lo = lim.check(1, _meas(q=_vec(j, LO[j] - 1e-9)), np.zeros(6), None, P)
    hi = lim.check(2, _meas(q=_vec(j, HI[j] + 1e-9)), np.zeros(6), None, P)
    assert lo == (f"cycle 1: joint {j + 1} at {LO[j] - 1e-9:.4f} rad is outside its limits "
                  f"[{LO[j]:.4f}, {HI[j]:.4f}] rad")
    assert hi is not None and hi.startswith(f"cycle 2: joint {j + 1} at {HI[j] + 1e-9:.4f} rad")


def test_joint_limits_off_ignores_any_position() -> None:
    lim = _all(q_lower_rad=(), q_upper_rad=())
    assert lim.check(0, _meas(q=50.0), np.zeros(6), None, P) is None


@pytest.mark.parametrize("j", range(6))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_joint_velocity_at_and_above_the_limit(j: int, sign: float) -> None:
    lim = _all()
    assert lim.check(0, _meas(dq=_vec(j, sign * DQ[j])), np.zeros(6), None, P) is None
    v = sign * (DQ[j] + 1e-9)
    msg = lim.check(4, _meas(dq=_vec(j, v)), np.zeros(6), None, P)
    assert msg == f"cycle 4: joint {j + 1} velocity {v:.3f} rad/s exceeds {DQ[j]:g} rad/s"


@pytest.mark.parametrize("j", range(6))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_torque_rate_at_and_above_the_limit(j: int, sign: float) -> None:
    lim = _all()
    u_prev = np.full(6, 3.0)
    at = u_prev + _vec(j, sign * 8.0 * P)  # |delta| / P == 8 N.m/s exactly
    assert lim.check(0, _meas(), at, u_prev, P) is None
    over = u_prev + _vec(j, sign * 2.0 * 8.0 * P)
    msg = lim.check(9, _meas(), over, u_prev, P)
    assert msg == f"cycle 9: joint {j + 1} torque rate 16 N.m/s exceeds safety.max_torque_rate_nm_s = 8"
    assert lim.check(9, _meas(), over, None, P) is None  # no previous command: nothing to compare
    assert _all(max_torque_rate_nm_s=0.0).check(9, _meas(), over, u_prev, P) is None


@pytest.mark.parametrize("j", range(6))
def test_position_plausibility_at_and_above_twice_the_velocity_limit(j: int) -> None:
    lim = _all(q_lower_rad=(), q_upper_rad=())  # the jumps here leave the joint limits
    allowed = 2.0 * P * DQ[j] + 1e-6
    q_prev = np.zeros(6)
    assert lim.check(0, _meas(q=_vec(j, allowed)), np.zeros(6), None, P, q_prev) is None
    jump = allowed + 1e-4
    msg = lim.check(3, _meas(q=_vec(j, -jump)), np.zeros(6), None, P, q_prev)
    assert msg == (f"cycle 3: joint {j + 1} position jumped {jump:.4f} rad in one period "
                   f"(plausible <= {allowed:.4f} rad): corrupt or spoofed position feedback")
    # Without the previous position (cycle 0) or without velocity limits: no plausibility check.
    assert lim.check(3, _meas(q=_vec(j, -jump)), np.zeros(6), None, P, None) is None
    assert _all(max_dq_rad_s=()).check(3, _meas(q=_vec(j, 0.2)), np.zeros(6), None, P, q_prev) is None


def test_first_violated_limit_wins_and_a_limit_at_equality_does_not_claim_the_stop() -> None:
    """Order: plausibility, force, joint limits, velocity, torque rate. A value exactly at
    an earlier limit is not a violation: the message is the later limit's."""
    lim = _all()
    u_prev = np.zeros(6)
    over_rate = _vec(1, 4.0)  # 16 N.m/s
    at_everything = _meas(q=_vec(2, HI[2]), dq=_vec(2, DQ[2]), f=(10.0, 0.0, 0.0))
    q_prev = _vec(2, HI[2] - (2.0 * P * DQ[2] + 1e-6))  # a jump exactly at plausible
    msg = lim.check(1, at_everything, over_rate, u_prev, P, q_prev)
    assert msg is not None and "torque rate" in msg and "joint 2" in msg
    msg = lim.check(1, _meas(q=_vec(2, HI[2]), dq=_vec(3, 5.0), f=(10.0, 0, 0)), over_rate, u_prev, P)
    assert msg is not None and "joint 4 velocity" in msg
    msg = lim.check(1, _meas(q=_vec(4, 1.5), dq=_vec(3, 5.0), f=(10.0, 0, 0)), over_rate, u_prev, P)
    assert msg is not None and "joint 5 at" in msg
    msg = lim.check(1, _meas(q=_vec(4, 1.5), f=(11.0, 0, 0)), over_rate, u_prev, P)
    assert msg is not None and "contact force 11.0 N" in msg
    msg = lim.check(1, _meas(q=_vec(4, 1.5), f=(11.0, 0, 0)), over_rate, u_prev, P, _vec(4, 0.0))
    assert msg is not None and "joint 5 position jumped" in msg


def test_several_joints_over_the_limit_name_the_first() -> None:
    lim = _all()
    assert "joint 2 at" in str(lim.check(0, _meas(q=(0, 3.0, 0, 0, 5.0, 0)), np.zeros(6), None, P))
    assert "joint 4 velocity" in str(lim.check(0, _meas(dq=(0, 0, 0, 3.0, 0, 9.0)), np.zeros(6), None, P))
    u = np.array([0.0, 0.0, 1.0, 0.0, 9.0, 0.0])  # joint 5's rate is the largest: it is named
    assert "joint 5 torque rate 36" in str(lim.check(0, _meas(), u, np.zeros(6), P))


def test_a_joint_exactly_at_its_limit_is_not_the_one_named() -> None:
    """An earlier joint at its limit, a later one over it: the message names the later one."""
    lim = _all(q_lower_rad=(), q_upper_rad=())
    q_prev = np.zeros(6)
    at0 = 2.0 * P * DQ[0] + 1e-6
    msg = lim.check(1, _meas(q=(at0, 0, 0, 2.5, 0, 0)), np.zeros(6), None, P, q_prev)
    assert msg is not None and "joint 4 position jumped" in msg, msg
    msg = _all().check(1, _meas(dq=(DQ[0], -DQ[1], 0, 0, 1.5, 0)), np.zeros(6), None, P)
    assert msg is not None and "joint 5 velocity" in msg, msg
    msg = _all().check(1, _meas(q=(HI[0], LO[1], 0, 0, 0, 1.5)), np.zeros(6), None, P)
    assert msg is not None and "joint 6 at" in msg, msg
    u_prev = np.zeros(6)
    msg = _all().check(1, _meas(), np.array([8.0 * P, 0, 4.0, 0, 0, 0]), u_prev, P)
    assert msg is not None and "joint 3 torque rate" in msg, msg


def _spec_violated(lim: SafetyLimits, meas: Measurement, u: np.ndarray, u_prev: np.ndarray | None,
                   period_s: float, q_prev: np.ndarray | None) -> str | None:
    """The limits as docs state them, written out per element (not the node's code)."""
    q, dq, f = meas.q_rad, meas.dq_rad_s, meas.wrench_S
    n = len(lim.max_dq_rad_s)
    if q_prev is not None and n:
        for j in range(6):
            if abs(q[j] - q_prev[j]) > 2.0 * period_s * lim.max_dq_rad_s[j] + 1e-6:
                return "jump"
    if lim.max_contact_force_n > 0 and math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2) > lim.max_contact_force_n:
        return "force"
    for j in range(len(lim.q_lower_rad)):
        if not lim.q_lower_rad[j] <= q[j] <= lim.q_upper_rad[j]:
            return "joint"
    for j in range(n):
        if abs(dq[j]) > lim.max_dq_rad_s[j]:
            return "velocity"
    if lim.max_torque_rate_nm_s > 0 and u_prev is not None:
        for j in range(6):
            if abs(u[j] - u_prev[j]) / period_s > lim.max_torque_rate_nm_s:
                return "rate"
    return None


WORDS = {"jump": "position jumped", "force": "contact force", "joint": "outside its limits",
         "velocity": "velocity", "rate": "torque rate"}


def test_check_agrees_with_the_stated_limits_on_random_cycles() -> None:
    """5000 random cycles near every limit (seeded): stop iff the spec says so, and the
    message names the limit the spec finds first."""
    rng = np.random.default_rng(22)
    lim = _all()
    kinds: dict[str | None, int] = {}
    for i in range(5000):
        s = rng.uniform(0.9, 1.1, 5)  # per limit: inside, or up to 10 % over
        q = rng.uniform(-1, 1, 6) * np.asarray(HI) * s[0]
        dq = rng.uniform(-1, 1, 6) * np.asarray(DQ) * s[1]
        f = rng.normal(0, 10.0 * s[2] / 2.0, 3)
        u_prev = rng.normal(0, 1, 6)
        u = u_prev + rng.uniform(-1, 1, 6) * 8.0 * P * s[3]
        q_prev = q - rng.uniform(-1, 1, 6) * (2 * P * np.asarray(DQ)) * s[4] if i % 2 else None
        m = _meas(q=q, dq=dq, f=f)
        want = _spec_violated(lim, m, u, u_prev, P, q_prev)
        got = lim.check(i, m, u, u_prev, P, q_prev)
        kinds[want] = kinds.get(want, 0) + 1
        if want is None:
            assert got is None, (i, got)
        else:
            assert got is not None and got.startswith(f"cycle {i}: ") and WORDS[want] in got, (i, want, got)
    assert min(kinds.get(k, 0) for k in (None, *WORDS)) >= 50, kinds  # every branch exercised


def test_from_config_maps_the_scenario(arm: Any) -> None:
    lim = SafetyLimits.from_config(SafetyConfig(max_contact_force_n=50.0, max_joint_velocity_rad_s=0.5,
                                                max_torque_rate_nm_s=100.0, watchdog_cycles=7), arm)
    assert lim.max_dq_rad_s == (0.5,) * 6 and lim.watchdog_cycles == 7
    assert lim.q_lower_rad == tuple(d.lower_rad for d in arm.drives)
    assert lim.q_upper_rad == tuple(d.upper_rad for d in arm.drives)
    assert lim.max_contact_force_n == 50.0 and lim.max_torque_rate_nm_s == 100.0
    dflt = SafetyLimits.from_config(SafetyConfig(joint_limits=False), arm)
    assert dflt.q_lower_rad == () == dflt.q_upper_rad
    assert dflt.max_dq_rad_s == tuple(d.velocity_limit_rad_s for d in arm.drives)


# --- bus: lock-step runs across each limit ------------------------------------------------

@pytest.fixture(scope="module")
def reference(arm_fmu_path: Path) -> tuple[Trace, SensorSuite]:
    from hil.apps._simulate import run_one
    from hil.model import load_arm

    sc = load_scenario(SCENARIO, [("scenario.duration_s", str(DURATION_S))])
    return run_one(sc, "iftc"), SensorSuite.from_config(sc.sensors, load_arm())


def _hil(out: Path, *sets: str) -> Any:
    from hil.apps import run as run_app

    p = argparse.ArgumentParser()
    run_app.add_arguments(p)
    argv = [SCENARIO, "--set", f"scenario.duration_s={DURATION_S}", "--out", str(out),
            "--transport", "virtual", "--idle-timeout", "5.0"]
    for s in sets:
        argv += ["--set", s]
    return run_app.execute(p.parse_args(argv))


def _first(mask: Any) -> int:
    idx = np.nonzero(mask)[0]
    assert idx.size, "the run never crosses the limit: the test would prove nothing"
    return int(idx[0])


def _assert_stopped_at(out: Path, outcome: Any, k: int, reason: str, ref: Trace) -> None:
    """Stopped at cycle k with `reason`; commands u_0..u_{k-1} as the reference, u_k never
    sent, every drive torque-off within 3 SYNC groups; the safe_stop event recorded."""
    assert outcome.returncode != 0, "the run completed: the limit did not stop it"
    assert f"SafetyStop: {reason}" in outcome.message, outcome.message
    ctrl = open_recording(out / "controller.mcap")
    stops = [e for e in ctrl.events() if e.kind == "safe_stop"]
    assert len(stops) == 1 and stops[0].message == f"SafetyStop: {reason}", stops
    assert stops[0].level == "error" and stops[0].process == "controller"
    lay = load_layout("canfd_1bus")
    wc = wire_cycles(open_recording(out / "plant.mcap"), lay, "plant")
    cv = control_view(wc)
    assert cv.cmd_torque_permille.shape[0] == k, "commands sent with ENABLE OPERATION"
    np.testing.assert_array_equal(cv.cmd_torque_permille, ref.tau_cmd_wire[:k])
    g_stop = cv.first_group + k  # feedback of cycle k
    # The next command the plant latched is the quick stop with zero torque.
    assert np.all(wc.cmd_controlword[g_stop + 1] == CW_QUICK_STOP)
    assert not np.any(wc.cmd_torque_permille[g_stop + 1])
    off = [g for g in range(g_stop, wc.n_groups)
           if wc.feedback_complete[g] and not np.any(wc.torque_actual_permille[g])
           and all(state_from_statusword(int(s)) != State.OPERATION_ENABLED for s in wc.statusword[g])]
    assert off, "no SYNC group with every drive torque-off after the stop"
    assert off[0] - g_stop <= GRACE_SYNC_GROUPS, (off[0], g_stop)
    # Torque was on before the stop (a stop of an idle arm would prove nothing).
    assert np.any(wc.torque_actual_permille[g_stop])


@pytest.mark.fmu
def test_contact_force_limit_stops_the_hil(reference: tuple[Trace, SensorSuite], tmp_path: Path) -> None:
    ref, _ = reference
    f = np.linalg.norm(ref.wrench_S_meas[:, :3], axis=1)
    limit = round(float(np.max(f)) - 0.005, 3)  # just below the peak the run reaches
    k = _first(f > limit)
    assert k > 0
    outcome = _hil(tmp_path, f"safety.max_contact_force_n={limit}")
    reason = f"cycle {k}: contact force {f[k]:.1f} N exceeds safety.max_contact_force_n = {limit:g} N"
    _assert_stopped_at(tmp_path, outcome, k, reason, ref)


@pytest.mark.fmu
def test_joint_velocity_limit_stops_the_hil(reference: tuple[Trace, SensorSuite], tmp_path: Path) -> None:
    ref, sensors = reference
    dq = sensors.encoder.decode_velocity(sensors.encoder.encode_velocity(ref.dq_rad_s))
    limit = round(0.9 * float(np.max(np.abs(dq))), 4)
    over = np.abs(dq) > limit
    k = _first(over.any(axis=1))
    j = int(np.argmax(over[k]))
    assert k > 10  # mid-run, with torque on
    outcome = _hil(tmp_path, f"safety.max_joint_velocity_rad_s={limit}")
    reason = f"cycle {k}: joint {j + 1} velocity {dq[k, j]:.3f} rad/s exceeds {limit:g} rad/s"
    _assert_stopped_at(tmp_path, outcome, k, reason, ref)


@pytest.mark.fmu
def test_torque_rate_limit_stops_the_hil(reference: tuple[Trace, SensorSuite], tmp_path: Path) -> None:
    ref, _ = reference
    rate = np.abs(np.diff(ref.tau_request_nm, axis=0)) / PERIOD_S  # rate[i]: cycle i + 1
    limit = float(np.floor(np.max(rate) - 1.0))
    k = _first((rate > limit).any(axis=1)) + 1
    j = int(np.argmax(rate[k - 1]))
    outcome = _hil(tmp_path, f"safety.max_torque_rate_nm_s={limit:g}")
    reason = (f"cycle {k}: joint {j + 1} torque rate {rate[k - 1, j]:.0f} N.m/s exceeds "
              f"safety.max_torque_rate_nm_s = {limit:g}")
    _assert_stopped_at(tmp_path, outcome, k, reason, ref)


@pytest.mark.fmu
def test_joint_position_limit_stops_the_hil(reference: tuple[Trace, SensorSuite], tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The URDF limits are far from this run: the controller's upper limit of joint 1 is set
    at half of the travel the run reaches (the plant is unchanged)."""
    ref, sensors = reference
    q = sensors.encoder.decode_position(sensors.encoder.encode_position(ref.q_rad))
    upper1 = round(0.5 * float(np.max(q[:, 0])), 5)
    k = _first(q[:, 0] > upper1)
    assert k > 10
    orig: Callable[..., SafetyLimits] = SafetyLimits.from_config.__func__  # type: ignore[attr-defined]

    def narrowed(cls: type[SafetyLimits], cfg: SafetyConfig, arm: Any, **kw: Any) -> SafetyLimits:
        lim = orig(cls, cfg, arm, **kw)
        assert lim.q_upper_rad, "joint limits are on by default"
        return replace(lim, q_upper_rad=(upper1, *lim.q_upper_rad[1:]))

    monkeypatch.setattr(SafetyLimits, "from_config", classmethod(narrowed))
    outcome = _hil(tmp_path)
    lo = sensors_arm().drives[0].lower_rad
    reason = (f"cycle {k}: joint 1 at {q[k, 0]:.4f} rad is outside its limits "
              f"[{lo:.4f}, {upper1:.4f}] rad")
    _assert_stopped_at(tmp_path, outcome, k, reason, ref)


def sensors_arm() -> Any:
    from hil.model import load_arm

    return load_arm()


class _NanAfter:
    """Wraps the real controller; from cycle `k` on its command has a NaN in joint 3."""

    def __init__(self, inner: Any, k: int) -> None:
        self.inner, self.k, self.n = inner, k, 0

    def update(self, m: Measurement) -> np.ndarray:
        u = np.array(self.inner.update(m), dtype=np.float64)
        if self.n >= self.k:
            u[2] = np.nan
        self.n += 1
        return u

    def internals(self) -> Any:
        return self.inner.internals()


@pytest.mark.fmu
def test_non_finite_command_stops_the_hil(reference: tuple[Trace, SensorSuite], tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    import controller

    ref, _ = reference
    k = 40
    real = controller.make_controller
    monkeypatch.setattr(controller, "make_controller", lambda *a, **kw: _NanAfter(real(*a, **kw), k))
    outcome = _hil(tmp_path)
    stop = re.escape(f"SafetyStop: cycle {k} (t = {k * PERIOD_S:.4f} s): the controller returned a "
                     "non-finite or misshaped torque: [")
    assert re.search(stop + r".*nan", outcome.message, re.S), outcome.message
    # The rest as for the limits (the reason includes numpy's print of the vector).
    reason = outcome.message.split("SafetyStop: ", 1)[1].strip()
    _assert_stopped_at(tmp_path, outcome, k, reason, ref)


def test_closed_loop_stops_on_a_non_finite_command(arm: Any) -> None:
    """The in-process loop refuses a NaN torque too (the only [safety] check it applies today)."""
    from controller import make_controller
    from hil.errors import SafetyStop
    from hil.plant.factory import make_plant
    from hil.sim.closed_loop import run_closed_loop

    sc = load_scenario(SCENARIO, [("scenario.duration_s", "0.02")])
    ctrl = _NanAfter(make_controller("iftc", sc.controller, arm, sc.scenario.period_s), 5)
    plant = make_plant(sc, arm, "python")
    with pytest.raises(SafetyStop, match=r"^cycle 5 \(t = 0\.0050 s\): the controller returned a "
                                         r"non-finite or misshaped torque: \[.*nan"):
        run_closed_loop(plant, ctrl, SensorSuite.from_config(sc.sensors, arm), sc.environment,  # type: ignore[arg-type]
                        sc.scenario.period_s, sc.n_steps)
    assert ctrl.n == 6  # stopped at the cycle the NaN came, not later


# --- the shared control step (hil.control.step.ControlStep, used by the node) -------------

class _Scripted:
    """A law whose output is the given row per cycle."""

    def __init__(self, rows: np.ndarray) -> None:
        self.rows, self.k = rows, 0

    def update(self, m: Measurement) -> np.ndarray:
        u = self.rows[self.k]
        self.k += 1
        return u

    def internals(self) -> dict[str, np.ndarray]:
        return {}


def _fb(sensors: SensorSuite, q: np.ndarray) -> Any:
    from hil.sensors import DriveFeedback

    return DriveFeedback(sensors.encoder.encode_position(q), np.zeros(6, np.int64), np.zeros(6, np.int64),
                         np.zeros(6, np.int64))


def test_control_step_checks_the_limits_with_the_previous_cycle(arm: Any) -> None:
    """ControlStep hands the limits the previous command and position: a torque ramp stops
    at the cycle its rate first exceeds the limit, a position jump at the cycle it happens;
    `reset` forgets the previous cycle (a new run starts without a rate reference)."""
    from hil.control.step import ControlStep
    from hil.errors import SafetyStop

    sc = load_scenario(SCENARIO)
    sensors = SensorSuite.from_config(sc.sensors, arm)
    period_ns = 1_000_000
    lim = SafetyLimits(max_dq_rad_s=(3.0,) * 6, max_torque_rate_nm_s=10_000.0)
    # 5 N.m steps (5000 N.m/s) for 6 cycles, then a 20 N.m step (20000 N.m/s) at cycle 6.
    rows = np.zeros((10, 6))
    rows[:, 1] = np.concatenate([np.arange(6) * 5.0, [45.0, 50.0, 55.0, 60.0]])
    step = ControlStep(_Scripted(rows), sensors, period_ns, safety=lim)
    q = np.zeros(6)
    for k in range(6):
        out = step(k, _fb(sensors, q))
        np.testing.assert_array_equal(out.u_nm, rows[k])
    with pytest.raises(SafetyStop, match=r"^cycle 6: joint 2 torque rate 20000 N\.m/s exceeds"):
        step(6, _fb(sensors, q))
    step.reset()  # a new run: no previous command, so no rate to check in its first cycle
    step.controller = _Scripted(np.full((3, 6), 500.0))
    step(0, _fb(sensors, q))
    jump = np.zeros(6)
    jump[3] = 0.01  # 10 mrad in 1 ms > 2 x 3 rad/s x 1 ms
    with pytest.raises(SafetyStop, match=r"^cycle 1: joint 4 position jumped"):
        step(1, _fb(sensors, jump))
    # Without limits (the simulator's and the replay's step) nothing is checked.
    free = ControlStep(_Scripted(rows), sensors, period_ns)
    for k in range(10):
        free(k, _fb(sensors, q))
