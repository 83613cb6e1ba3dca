"""Order statistics of a timing series (integer ns in, floats in the unit asked for out).

Percentiles use numpy's default linear interpolation; p99.9 of fewer than 1000 samples is
an interpolation towards the maximum and says little, so `n` travels with every result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Distribution:
    """Summary of one series, all values in `unit` ("us" for timing)."""

    name: str
    unit: str
    n: int
    median: float
    p99: float
    p999: float
    max: float
    min: float
    mean: float

    def row(self) -> tuple[str, str, str, str, str, str]:
        if self.n == 0:
            return (self.name, "0", "-", "-", "-", "-")
        return (self.name, str(self.n), f"{self.median:.1f}", f"{self.p99:.1f}",
                f"{self.p999:.1f}", f"{self.max:.1f}")


def distribution(name: str, values: np.ndarray, *, scale: float = 1e-3, unit: str = "us") -> Distribution:
    """Median, p99, p99.9, max of `values` (ns) times `scale` (default ns -> us)."""
    v = np.asarray(values, dtype=np.float64) * scale
    if v.size == 0:
        nan = float("nan")
        return Distribution(name, unit, 0, nan, nan, nan, nan, nan, nan)
    p50, p99, p999 = np.percentile(v, [50.0, 99.0, 99.9])
    return Distribution(name, unit, int(v.size), float(p50), float(p99), float(p999),
                        float(v.max()), float(v.min()), float(v.mean()))


def histogram(values: np.ndarray, bins: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """(counts, edges) over the range up to p99.9, so one outlier does not flatten the plot;
    the samples above the range are counted in the last bin."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return np.zeros(bins, np.int64), np.linspace(0.0, 1.0, bins + 1)
    lo = float(v.min())
    hi = float(np.percentile(v, 99.9))
    if hi <= lo:
        hi = lo + 1.0
    counts, edges = np.histogram(np.clip(v, lo, hi), bins=bins, range=(lo, hi))
    return counts, edges
