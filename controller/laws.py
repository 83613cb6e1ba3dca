"""The paper's element-wise nonlinearities: Sat (eq. 16) and Sig^alpha (eq. 17)."""

from __future__ import annotations

import numpy as np


def sig(x: np.ndarray, alpha: float) -> np.ndarray:
    """Sig(x)^alpha = |x|^alpha sgn(x), element-wise (sgn(0) = 0, so Sig(0) = 0)."""
    return np.copysign(np.abs(x) ** alpha, x)


def sat(x: np.ndarray) -> np.ndarray:
    """Sat(x) = x clipped to [-1, 1], element-wise."""
    return np.maximum(np.minimum(x, 1.0), -1.0)
