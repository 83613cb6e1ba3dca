"""The one progress display of the CLI (hil sim, hil run / demo, hil replay, hil sweep).

In a terminal it is a tqdm bar on stderr (redrawn in place, at most 10 times a second). In
a log (stderr not a terminal: CI, `> run.log 2>&1`) it writes one plain line per 25 %, no
carriage-return redraws, so the log does not pile up `\\r` frames. `force_bar=True` draws
the bar even without a terminal (`hil run --progress`). Nothing in the control loops calls
it: the callers update it from their own pace (the closed loop every few hundred steps,
`hil run` from the controller's log).
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


class Progress:
    """`update_to(done)` as work advances; `close()` at the end (also a context manager)."""

    def __init__(self, label: str, total: int, *, unit: str = "", stream: TextIO | None = None,
                 force_bar: bool = False, step_pct: int = 25) -> None:
        self.label, self.total, self.unit = label, max(0, int(total)), unit
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.perf_counter()
        self.step_pct = step_pct
        self._last_step = -1
        self._done = 0
        self._bar: Any = None
        isatty = getattr(self.stream, "isatty", lambda: False)()
        if isatty or force_bar:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total or None, desc=label, unit=unit or "it", file=self.stream,
                             mininterval=0.1, dynamic_ncols=True, leave=True)

    def update_to(self, done: int, total: int | None = None, note: str = "") -> None:
        """`note`: a short status shown beside the count (a bar's postfix, the log line's tail)."""
        if total is not None and total != self.total:
            self.total = int(total)
            if self._bar is not None:
                self._bar.total = self.total
        done = int(done)
        if self._bar is not None:
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            self._bar.update(done - self._done)
            self._done = done
            return
        self._done = done
        if not self.total:
            return
        step = (100 * done // self.total) // self.step_pct
        if step > self._last_step:
            self._last_step = step
            el = time.perf_counter() - self.t0
            unit = f" {self.unit}" if self.unit else ""
            tail = f", {note}" if note else ""
            self.stream.write(f"{self.label}: {done}/{self.total}{unit} "
                              f"({min(100, step * self.step_pct)} %), {el:.1f} s{tail}\n")
            self.stream.flush()

    def __call__(self, done: int, total: int | None = None) -> None:
        self.update_to(done, total)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
