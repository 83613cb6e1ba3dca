"""Drive and sensor models: what goes on the wire (integers) and how the controller decodes it.

Shared by the in-process closed loop (`hil/sim/closed_loop.py`) and, later, the plant and
controller processes of the HIL, so both sides quantize exactly alike (docs/contracts.md §3).
- Encoders: position as integer counts (counts per revolution, joint side or motor side
  through the URDF gear ratio, sign kept), velocity as integer counts/s.
- Drive torque (CiA 402): INT16 per-mille of the rated torque 0x6076, clamped at the max
  torque 0x6072 (both per joint; max = 1000 per-mille by default). Torque actual (0x6077)
  reports the per-mille value the drive applied. On the motor side (`sensors.torque.side`,
  the default) the drive's torque is the motor's and the joint gets the signed gear ratio x
  that (default rated = effort limit / |gear ratio| in whole mN.m), as on a real geared
  drive; on the joint side it is the joint's (default rated = URDF effort limit).
- F/T sensor: int16 counts (counts per N / per N.m), with a constant bias and seeded
  Gaussian noise drawn from an explicit `numpy.random.Generator` (one `standard_normal(6)`
  per sample, so both processes draw the same sequence from the same seed), saturating at
  the int16 range.
Each model has `ideal=True`: the value is then carried losslessly as the int64 bit pattern
of its float64 (still an integer on the wire, decoded bit-exactly; no clamping, no noise).
All models are frozen dataclasses; the functions are pure apart from the generator they get.
Each model converts its tuples to numpy arrays once (`functools.cached_property`): the
per-cycle path ran ~20 small tuple -> array conversions, a third of its time. The arithmetic
is the same expressions in the same order, so the wire integers are bit-for-bit unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hil.errors import ConfigError
from hil.model import ArmModel
from hil.scenario import SensorConfig
from hil.types import Measurement

INT16_MAX = 32767
INT32_MAX = 2**31 - 1
_TWO_PI = 2.0 * math.pi


def _bits(x: np.ndarray) -> np.ndarray:
    """float64 -> int64 bit pattern (the lossless 'ideal' wire form)."""
    return np.ascontiguousarray(x, dtype=np.float64).view(np.int64).copy()


def _unbits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.int64).view(np.float64).copy()


@dataclass(frozen=True)
class EncoderModel:
    """Position counts = round(q * counts_per_rad); velocity counts/s likewise."""

    counts_per_rad: tuple[float, ...]  # per joint, sign = direction (motor side: cpr G / 2 pi)
    ideal: bool = False
    # Where the counts come from (the drive's CiA 402 factor group, 0x608F / 0x6091):
    # increments per encoder revolution and encoder revolutions per joint revolution
    # (|gear ratio| on the motor side, 1 on the joint side). 0 / () = not stated.
    counts_per_rev: int = 0
    encoder_revs_per_joint_rev: tuple[float, ...] = ()

    @classmethod
    def build(cls, counts_per_rev: int, gear_ratios: tuple[float, ...], motor_side: bool,
              ideal: bool = False) -> EncoderModel:
        ratios = gear_ratios if motor_side else (1.0,) * len(gear_ratios)
        return cls(tuple(counts_per_rev * g / _TWO_PI for g in ratios), ideal,
                   counts_per_rev, tuple(abs(g) for g in ratios))

    def counts_per_joint_rev(self, j: int) -> float:
        """Position units (0x6064 counts) per joint revolution of joint `j` (0-based)."""
        return abs(self.counts_per_rad[j]) * _TWO_PI

    @property
    def resolution_rad(self) -> np.ndarray:
        return 1.0 / np.abs(np.asarray(self.counts_per_rad))

    @cached_property
    def _cpr(self) -> np.ndarray:
        return np.asarray(self.counts_per_rad)

    def encode_position(self, q_rad: np.ndarray) -> np.ndarray:
        if self.ideal:
            return _bits(q_rad)
        c = np.rint(np.asarray(q_rad) * self._cpr)
        if np.abs(c).max() > INT32_MAX:
            raise ConfigError("encoder position exceeds INT32 counts: lower counts_per_rev")
        return c.astype(np.int64)

    def decode_position(self, counts: np.ndarray) -> np.ndarray:
        if self.ideal:
            return _unbits(counts)
        return np.asarray(counts, dtype=np.float64) / self._cpr

    def encode_velocity(self, dq_rad_s: np.ndarray) -> np.ndarray:
        if self.ideal:
            return _bits(dq_rad_s)
        c = np.rint(np.asarray(dq_rad_s) * self._cpr)
        # = np.clip(c, -INT32_MAX, INT32_MAX) (also for NaN), without clip's Python wrapper
        return np.minimum(np.maximum(c, -INT32_MAX), INT32_MAX).astype(np.int64)

    def decode_velocity(self, counts_s: np.ndarray) -> np.ndarray:
        return self.decode_position(counts_s)


@dataclass(frozen=True)
class TorqueModel:
    """CiA 402 torque: permille = clamp(round(tau / rated * 1000), +-max_permille)."""

    rated_nm: tuple[float, ...]  # the drive's 0x6076 per joint, N.m (the motor's on the motor side)
    max_permille: tuple[int, ...]
    ideal: bool = False
    # Motor side: joint torque per drive torque (the signed gear ratio), so 1000 per-mille is
    # gear x rated at the joint. () = the drive's torque is the joint torque.
    gear: tuple[float, ...] = ()

    @property
    def max_nm(self) -> np.ndarray:
        """Largest joint torque per joint, N.m (magnitude)."""
        return np.abs(self._rated) * np.asarray(self.max_permille) / 1000.0

    @cached_property
    def _rated(self) -> np.ndarray:
        """Joint torque per 1000 per-mille, N.m, signed (x 1.0 exactly on the joint side)."""
        rated = np.asarray(self.rated_nm)
        return rated * np.asarray(self.gear) if self.gear else rated

    @cached_property
    def _lim(self) -> tuple[np.ndarray, np.ndarray]:
        lim = np.asarray(self.max_permille, dtype=np.float64)
        return -lim, lim

    def encode(self, tau_nm: np.ndarray) -> np.ndarray:
        """Command (0x6071) or torque actual (0x6077) on the wire."""
        if self.ideal:
            return _bits(tau_nm)
        pm = np.rint(np.asarray(tau_nm) / self._rated * 1000.0)
        lo, hi = self._lim
        return np.minimum(np.maximum(pm, lo), hi).astype(np.int64)  # = np.clip(pm, lo, hi)

    def decode(self, permille: np.ndarray) -> np.ndarray:
        if self.ideal:
            return _unbits(permille)
        return np.asarray(permille, dtype=np.float64) * self._rated / 1000.0

    def saturated(self, tau_nm: np.ndarray) -> np.ndarray:
        """Which joints the drive clamps at 0x6072 (never in the ideal model)."""
        if self.ideal:
            return np.zeros(len(self.rated_nm), dtype=bool)
        pm = np.rint(np.asarray(tau_nm) / self._rated * 1000.0)
        return np.abs(pm) > np.asarray(self.max_permille)


@dataclass(frozen=True)
class FtSensorModel:
    """counts = clip(round((w + bias + noise) * counts_per_unit), int16)."""

    counts_per_unit: tuple[float, ...]  # 3 x counts per N, 3 x counts per N.m
    noise_std: tuple[float, ...]  # 3 x N, 3 x N.m
    bias: tuple[float, ...]
    ideal: bool = False

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.asarray(self.noise_std), np.asarray(self.bias), np.asarray(self.counts_per_unit)

    def encode(self, wrench: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.ideal:
            return _bits(wrench)
        std, bias, cpu = self._arrays
        # Always draw, even with zero std, so the generator's sequence never depends on config.
        noise = rng.standard_normal(6) * std
        c = np.rint((np.asarray(wrench) + bias + noise) * cpu)
        return np.minimum(np.maximum(c, -INT16_MAX), INT16_MAX).astype(np.int64)  # = np.clip

    def decode(self, counts: np.ndarray) -> np.ndarray:
        if self.ideal:
            return _unbits(counts)
        return np.asarray(counts, dtype=np.float64) / self._arrays[2]


@dataclass(frozen=True)
class DriveFeedback:
    """One cycle's wire feedback (what TPDOs / the F/T frames carry); all int64 arrays (6,)."""

    position_counts: np.ndarray
    velocity_counts_s: np.ndarray
    torque_actual_permille: np.ndarray
    ft_counts: np.ndarray


@dataclass(frozen=True)
class DecodedFeedback:
    """The same sample decoded to SI on the controller side."""

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_actual_nm: np.ndarray
    wrench_S: np.ndarray


@dataclass(frozen=True)
class SensorSuite:
    encoder: EncoderModel
    torque: TorqueModel
    ft: FtSensorModel
    ft_seed: int

    @classmethod
    def from_config(cls, cfg: SensorConfig, arm: ArmModel) -> SensorSuite:
        e, t, f = cfg.encoder, cfg.torque, cfg.ft
        encoder = EncoderModel.build(e.counts_per_rev, tuple(d.gear_ratio for d in arm.drives),
                                     motor_side=(e.side == "motor"), ideal=e.ideal)
        motor = t.side == "motor"
        # Motor side: the drive states 0x6076 in whole mN.m, so the model uses what it states.
        rated = t.rated_nm or tuple(round(d.effort_limit_nm / abs(d.gear_ratio) * 1000.0) / 1000.0
                                    if motor else d.effort_limit_nm for d in arm.drives)
        torque = TorqueModel(tuple(rated), tuple(t.max_permille or (1000,) * 6), ideal=t.ideal,
                             gear=tuple(d.gear_ratio for d in arm.drives) if motor else ())
        ft = FtSensorModel(
            counts_per_unit=(f.counts_per_n,) * 3 + (f.counts_per_nm,) * 3,
            noise_std=(f.noise_force_n,) * 3 + (f.noise_torque_nm,) * 3,
            bias=tuple(f.bias), ideal=f.ideal)
        return cls(encoder, torque, ft, f.seed)

    @classmethod
    def ideal_for(cls, arm: ArmModel) -> SensorSuite:
        from hil.scenario import EncoderConfig, FtConfig, TorqueConfig

        return cls.from_config(SensorConfig(EncoderConfig(ideal=True), TorqueConfig(ideal=True),
                                            FtConfig(ideal=True)), arm)

    def new_rng(self) -> np.random.Generator:
        """The F/T noise generator; the plant process creates the same one from the same seed."""
        return np.random.default_rng(self.ft_seed)

    def encode_feedback(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, torque_actual_permille: np.ndarray,
                        wrench_S: np.ndarray, rng: np.random.Generator) -> DriveFeedback:
        """Drive / sensor side: plant outputs -> wire integers. Torque actual is already on the
        wire (the per-mille value the drive latched), so it passes through unchanged."""
        return DriveFeedback(
            position_counts=self.encoder.encode_position(q_rad),
            velocity_counts_s=self.encoder.encode_velocity(dq_rad_s),
            torque_actual_permille=np.asarray(torque_actual_permille, dtype=np.int64).copy(),
            ft_counts=self.ft.encode(wrench_S, rng),
        )

    def decode_feedback(self, fb: DriveFeedback) -> DecodedFeedback:
        """Controller side: wire integers -> SI floats."""
        return DecodedFeedback(
            q_rad=self.encoder.decode_position(fb.position_counts),
            dq_rad_s=self.encoder.decode_velocity(fb.velocity_counts_s),
            tau_actual_nm=self.torque.decode(fb.torque_actual_permille),
            wrench_S=self.ft.decode(fb.ft_counts),
        )

    def measurement(self, t_ns: int, fb: DriveFeedback) -> Measurement:
        """Decode a wire sample into the controller's `Measurement`."""
        d = self.decode_feedback(fb)
        return Measurement(int(t_ns), d.q_rad, d.dq_rad_s, d.wrench_S, d.tau_actual_nm)

    def encode_command(self, tau_nm: np.ndarray) -> np.ndarray:
        """Controller side: torque command (N.m) -> 0x6071 per-mille on the wire, clamped at 0x6072."""
        return self.torque.encode(tau_nm)

    def decode_command(self, permille: np.ndarray) -> np.ndarray:
        """Drive side: the torque it applies to the joint."""
        return self.torque.decode(permille)

    def zero_torque_wire(self) -> np.ndarray:
        return self.torque.encode(np.zeros(6))
