"""Sensor and drive models: integer wire values, resolution, clamping, seeded noise, ideal mode."""

from __future__ import annotations

import math

import numpy as np

from hil.model import ArmModel
from hil.scenario import EncoderConfig, FtConfig, SensorConfig, TorqueConfig
from hil.sensors import EncoderModel, FtSensorModel, SensorSuite, TorqueModel


def test_encoder_motor_side_resolution_and_round_trip(arm: ArmModel) -> None:
    g = tuple(d.gear_ratio for d in arm.drives)
    enc = EncoderModel.build(2**17, g, motor_side=True)
    np.testing.assert_allclose(enc.resolution_rad, 2 * math.pi / (2**17 * np.abs(g)))
    q = np.array([0.1, -0.2, 0.3, 1.0, -1.5, 3.0])
    c = enc.encode_position(q)
    assert c.dtype == np.int64
    # joint 1: G = -62.6111 -> counts have the opposite sign of q
    assert c[0] == round(0.1 * 2**17 * g[0] / (2 * math.pi)) and c[0] < 0
    assert np.all(np.abs(enc.decode_position(c) - q) <= 0.5 * enc.resolution_rad + 1e-15)
    joint = EncoderModel.build(4096, g, motor_side=False)
    np.testing.assert_allclose(joint.resolution_rad, 2 * math.pi / 4096)
    v = np.array([1e-4, 0.5, -2.0, 0.0, 3.0, -0.7])
    assert np.all(np.abs(joint.decode_velocity(joint.encode_velocity(v)) - v) <= 0.5 * joint.resolution_rad)


def test_ideal_modes_are_bit_exact(arm: ArmModel) -> None:
    s = SensorSuite.ideal_for(arm)
    rng = s.new_rng()
    x = np.array([0.1234567891234, -1e-9, 3.0, -2.5, 1e3, -7.77])
    fb = s.encode_feedback(x, -x, s.encode_command(x * 100), x / 3, rng)
    for arr in (fb.position_counts, fb.velocity_counts_s, fb.torque_actual_permille, fb.ft_counts):
        assert arr.dtype == np.int64  # still integers on the wire
    d = s.decode_feedback(fb)
    np.testing.assert_array_equal(d.q_rad, x)
    np.testing.assert_array_equal(d.dq_rad_s, -x)
    np.testing.assert_array_equal(d.tau_actual_nm, x * 100)  # no clamp in the ideal drive
    np.testing.assert_array_equal(d.wrench_S, x / 3)


def test_torque_per_mille_quantization_and_clamp() -> None:
    t = TorqueModel(rated_nm=(300.0, 400.0, 200.0, 50.0, 50.0, 50.0), max_permille=(1000, 1000, 500, 1000, 1000, 1000))
    u = np.array([0.149, 1000.0, 150.0, -0.0251, -60.0, 0.02499])
    pm = t.encode(u)
    np.testing.assert_array_equal(pm, [0, 1000, 500, -1, -1000, 0])
    np.testing.assert_allclose(t.decode(pm), [0.0, 400.0, 100.0, -0.05, -50.0, 0.0])
    np.testing.assert_array_equal(t.saturated(u), [False, True, True, False, True, False])
    np.testing.assert_allclose(t.max_nm, [300, 400, 100, 50, 50, 50])


def test_default_torque_limits_come_from_the_urdf(arm: ArmModel) -> None:
    """Motor side (the default): 0x6076 = effort limit / |gear| in whole mN.m; joint side:
    the effort limit itself."""
    from hil.scenario import TorqueConfig

    s = SensorSuite.from_config(SensorConfig(), arm)
    assert s.torque.rated_nm == tuple(round(d.effort_limit_nm / abs(d.gear_ratio) * 1000) / 1000
                                      for d in arm.drives)
    assert s.torque.gear == tuple(d.gear_ratio for d in arm.drives)
    assert s.torque.max_permille == (1000,) * 6
    j = SensorSuite.from_config(SensorConfig(torque=TorqueConfig(side="joint")), arm)
    np.testing.assert_array_equal(j.torque.rated_nm, [d.effort_limit_nm for d in arm.drives])
    assert j.torque.gear == ()


def test_motor_side_torque_goes_through_the_signed_gear(arm: ArmModel) -> None:
    """A real geared drive: 0x6071 is per-mille of the motor's rated torque, the joint gets
    gear ratio x motor torque (sign kept), and 1000 per-mille is still the effort limit."""
    from hil.scenario import TorqueConfig

    joint = SensorSuite.from_config(SensorConfig(torque=TorqueConfig(side="joint")), arm).torque
    motor = SensorSuite.from_config(SensorConfig(torque=TorqueConfig(side="motor")), arm).torque
    gear = np.array([d.gear_ratio for d in arm.drives])
    # 0x6076 holds whole mN.m: the model's rated torque is what the drive states.
    np.testing.assert_array_equal(motor.rated_nm,
                                  np.round(np.asarray(joint.rated_nm) / np.abs(gear) * 1000) / 1000)
    np.testing.assert_allclose(motor.max_nm, joint.max_nm, rtol=1e-3)
    tau = np.array([10.0, -20.0, 5.0, 1.0, -1.0, 2.0])
    pm = motor.encode(tau)
    # Joint 1 and 3 have negative gears: the motor turns the other way.
    np.testing.assert_array_equal(np.sign(pm), np.sign(tau) * np.sign(gear))
    np.testing.assert_allclose(np.abs(pm), np.abs(joint.encode(tau)), atol=1)
    step_nm = np.asarray(motor.rated_nm) * np.abs(gear) / 1000.0  # one per-mille at the joint
    assert np.all(np.abs(motor.decode(pm) - tau) <= step_nm / 2 + 1e-12)
    # The motor's torque the drive applies, times the gear, is the joint torque decoded.
    np.testing.assert_allclose(pm / 1000.0 * np.asarray(motor.rated_nm) * gear, motor.decode(pm))
    big = np.array([1e4, -1e4, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(motor.saturated(big), [True, True, False, False, False, False])


def test_ft_noise_is_seeded_biased_and_saturates_int16() -> None:
    ft = FtSensorModel(counts_per_unit=(100.0,) * 3 + (1000.0,) * 3, noise_std=(0.05,) * 3 + (0.002,) * 3,
                       bias=(0.5, 0.0, 0.0, 0.0, 0.0, -0.01))
    w = np.array([1.0, -10.0, 400.0, 0.1, 0.0, 0.0])
    a = np.stack([ft.encode(w, r) for r in [np.random.default_rng(7)] for _ in range(1)])
    b = ft.encode(w, np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], b)  # same seed, same counts
    assert b[2] == 32767  # 400 N saturates int16 at 100 counts/N
    rng = np.random.default_rng(3)
    samples = np.stack([ft.decode(ft.encode(w, rng)) for _ in range(4000)])
    mean, std = samples.mean(axis=0), samples.std(axis=0)
    np.testing.assert_allclose(mean[[0, 1, 5]], [1.5, -10.0, -0.01], atol=0.005)  # bias shows up
    np.testing.assert_allclose(std[:2], 0.05, rtol=0.06)  # noise std, plus 0.01 N rounding
    assert SensorSuite.from_config(SensorConfig(ft=FtConfig(seed=5)), _arm()).ft_seed == 5


def test_noise_free_quantization_error_bounded() -> None:
    ft = FtSensorModel(counts_per_unit=(100.0,) * 3 + (1000.0,) * 3, noise_std=(0.0,) * 6, bias=(0.0,) * 6)
    w = np.array([1.234, -5.6789, 0.001, 0.0123, -0.0004, 0.5])
    err = ft.decode(ft.encode(w, np.random.default_rng(0))) - w
    assert np.all(np.abs(err[:3]) <= 0.005 + 1e-12) and np.all(np.abs(err[3:]) <= 0.0005 + 1e-12)


def test_suite_from_config_respects_switches(arm: ArmModel) -> None:
    cfg = SensorConfig(EncoderConfig(ideal=False, counts_per_rev=1000, side="joint"),
                       TorqueConfig(ideal=True), FtConfig(ideal=True))
    s = SensorSuite.from_config(cfg, arm)
    assert not s.encoder.ideal and s.torque.ideal and s.ft.ideal
    np.testing.assert_allclose(s.encoder.counts_per_rad, 1000 / (2 * math.pi))


def _arm() -> ArmModel:
    from hil.model import load_arm

    return load_arm()
