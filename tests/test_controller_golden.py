"""Bit-exactness of the control laws against golden outputs of the laws before the speed-up.

Each law variant of `tests/controller_golden.py` is replayed over a recorded closed-loop
measurement stream; its torques must equal the stored ones exactly (not approximately), and
every `internals()` entry of every cycle must hash to the stored digest. See that module for
the stream, the variants and the command that generated `tests/data/controller_golden.npz`.
"""

from __future__ import annotations

import numpy as np
import pytest
from controller_golden import VARIANTS, golden_platform, load_golden, platform, replay

from hil.model import ArmModel


@pytest.fixture(scope="module")
def golden() -> tuple[dict, dict, dict]:
    return load_golden()


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_law_reproduces_golden_bit_for_bit(arm: ArmModel, golden: tuple[dict, dict, dict], variant: str) -> None:
    streams, taus, digests = golden
    tau, dig = replay(variant, streams, arm)
    if platform() != golden_platform():
        # Another CPU / numpy: BLAS kernels and vector math differ in the last bits.
        np.testing.assert_allclose(tau, taus[variant], rtol=1e-9, atol=1e-9,
                                   err_msg=f"{variant} (platform differs from the golden's: near-equality only)")
        return
    bad = np.flatnonzero(np.any(tau != taus[variant], axis=1))
    assert bad.size == 0, (f"{variant}: torque differs from the golden first at cycle {bad[0]}: "
                           f"{tau[bad[0]]!r} != {taus[variant][bad[0]]!r} (max |diff| "
                           f"{np.max(np.abs(tau - taus[variant])):.3g} N.m)")
    assert set(dig) == set(digests[variant]), f"{variant}: internals keys changed"
    changed = sorted(k for k in dig if dig[k] != digests[variant][k])
    assert not changed, f"{variant}: internals differ from the golden: {changed}"


def test_golden_streams_are_in_contact_and_moving(golden: tuple[dict, dict, dict]) -> None:
    """The streams exercise the contact terms and the TDE: force and motion are not zero."""
    streams, taus, _ = golden
    for s in streams.values():
        assert np.max(np.abs(s["w"][:, 1])) > 5.0
        assert np.max(np.abs(s["dq"])) > 1e-3
        assert np.ptp(s["tau_prev"][:, 1]) > 1.0
    assert not np.array_equal(taus["iftc_3d"], taus["ic_3d"])
