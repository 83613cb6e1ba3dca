"""Shared record types for benchmarks, and the latency statistics they quote.

Every benchmark script under `bench/` exposes `run(quick: bool) -> BenchReport` and, when
run as a script, prints `report.to_markdown()`. `hil bench` runs them all and writes
`docs/performance.md`. A row holds a measured value and, where the benchmark has one, the
baseline measured in the same run, so ratios are side by side and never against a number
remembered from another day (this machine varies 1.5-4x between runs).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.types import LatencyStats

__all__ = ["BenchReport", "BenchRow", "LatencyStats"]  # LatencyStats lives in hil.types


@dataclass(frozen=True)
class BenchRow:
    name: str  # what was measured, e.g. "doStep 1 ms, 10 sub-steps"
    value: float
    unit: str  # e.g. "us", "x real time", "frames/s"
    baseline: float | None = None  # same quantity for the baseline, measured in the same run
    baseline_name: str = ""  # e.g. "Pinocchio from Python"
    goal: str = ""  # the goal, e.g. ">= 20 x real time"
    met: bool | None = None  # whether `value` meets `goal`, None when there is no goal

    @property
    def ratio(self) -> float | None:
        if self.baseline is None or self.value == 0.0:
            return None
        return self.baseline / self.value


@dataclass(frozen=True)
class BenchReport:
    title: str
    rows: tuple[BenchRow, ...]
    notes: tuple[str, ...] = field(default_factory=tuple)
    # Markdown tables (already formatted) for results that are not one number per row.
    tables: tuple[str, ...] = field(default_factory=tuple)

    def to_markdown(self) -> str:
        lines = [f"## {self.title}", ""]
        if self.rows:
            lines += [
                "| measurement | value | unit | baseline | baseline value | ratio (baseline/value) | goal | met |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for r in self.rows:
                ratio = r.ratio
                lines.append(
                    f"| {r.name} | {_fmt(r.value)} | {r.unit} | {r.baseline_name} | "
                    f"{'' if r.baseline is None else _fmt(r.baseline)} | "
                    f"{'' if ratio is None else f'{ratio:.2f}'} | {r.goal} | "
                    f"{'' if r.met is None else ('yes' if r.met else 'NO')} |"
                )
            lines.append("")
        for t in self.tables:
            lines += [t, ""]
        for n in self.notes:
            lines.append(f"- {n}")
        if self.notes:
            lines.append("")
        return "\n".join(lines)


def _fmt(x: float) -> str:
    if x == 0 or 0.01 <= abs(x) < 1e6:
        return f"{x:.4g}"
    return f"{x:.3e}"
