"""The cyclic garbage collector kept out of a loop (`GcPause`), and what that cost.

Used by both nodes' loops (controller and plant); see the class for the measurements
behind it.
"""

from __future__ import annotations

import time
from typing import Literal

from hil.errors import ConfigError

# ---------------------------------------------------------------------------------------
# The cyclic garbage collector, paused around a loop

GcMode = Literal["pause", "default"]
GC_MODES: tuple[str, ...] = ("pause", "default")
# Net new container objects (gc.get_count()[0]) after which a paused loop still collects
# once: at ~100 B each about 100 MiB, far above what a loop keeps alive between records
# shipped (a few thousand), so it only fires when something accumulates.
DEFAULT_GC_GUARD_OBJECTS = 1_000_000


class GcPause:
    """Keep CPython's cyclic garbage collector out of a loop, and say what that cost.

    CPython collects its youngest generation whenever 700 more container objects were
    made than freed, in whichever thread allocates. Measured in the two HIL processes on
    this VM: gen-0 passes of 130-200 us, gen 1 1.2-6.7 ms, gen 2 18-115 ms, all in set-up;
    today's loops free what they allocate and ran none (0 passes in 4000 lock-step and
    10 000 real-time cycles with the default collector). A pass inside a cycle would be an
    overrun at 1 kHz; the pause makes sure none can run there, whatever a controller or a
    long run allocates, and the counts below show it.

    On entry: one full collection, `gc.freeze()` (everything alive now, the models and the
    libraries, moves to the permanent generation and is never traversed again) and
    `gc.disable()`. The full collection is the slow part (18-115 ms): `prepare()` does it
    ahead of time, before a process starts producing heartbeats, and entry then only
    freezes what was made since (microseconds). Without that, the controller's heartbeat
    paused 60-88 ms at the loop's entry in every run, and a drive with a 100 ms consumer
    heartbeat timeout now and then faulted there (EMCY 0x8130). Objects of the loop are
    still freed by reference counting; only reference cycles wait. `guard()`, called at a cheap point of the loop, collects once
    when `guard_objects` net new containers have piled up (counted in `forced`). On exit:
    the collector is enabled again, and one collection of the young generations measures
    the cyclic garbage the loop left (`garbage_after`: 0 means pausing lost nothing) and how
    long it took; leaving on an exception skips that collection, so the caller's safe stop
    is not delayed by it. `collections` counts the passes that ran inside the window: none while
    paused (but an explicit `gc.collect()` somewhere); with `enabled=False` (the "default"
    mode, to compare against) the collector is left alone and its passes are counted."""

    def __init__(self, enabled: bool = True, *, guard_objects: int = DEFAULT_GC_GUARD_OBJECTS) -> None:
        if guard_objects < 1:
            raise ConfigError(f"GcPause guard_objects={guard_objects}: must be >= 1")
        self.enabled = enabled
        self.guard_objects = guard_objects
        self.frozen_objects = 0
        self.collections = 0
        self.forced = 0
        self.garbage_after = 0
        self.final_collect_us = 0.0
        self._active = False
        self._was_enabled = True
        self._prepared = False

    def prepare(self) -> None:
        """The full collection and freeze of entry, done now (the collector keeps running
        until entry; its passes then traverse only what was made since)."""
        if self.enabled and not self._prepared:
            import gc

            gc.collect()
            gc.freeze()
            self._prepared = True

    def release(self) -> None:
        """Undo a `prepare()` that no loop entered (set-up failed): unfreeze."""
        if self._prepared and not self._active:
            import gc

            gc.unfreeze()
            self._prepared = False

    def _on_gc(self, phase: str, _info: dict[str, int]) -> None:
        if phase == "start":
            self.collections += 1

    def __enter__(self) -> GcPause:
        import gc

        if self.enabled:
            self._was_enabled = gc.isenabled()
            if not self._prepared:
                gc.collect()
            gc.freeze()
            self.frozen_objects = gc.get_freeze_count()
            gc.disable()
        gc.callbacks.append(self._on_gc)
        self._active = True
        return self

    def guard(self) -> None:
        """Collect the young generations once if `guard_objects` containers piled up."""
        if self._active and self.enabled:
            import gc

            if gc.get_count()[0] > self.guard_objects:
                self.forced += 1
                gc.collect(1)

    def __exit__(self, exc_type: type[BaseException] | None, *_exc: object) -> None:
        if not self._active:
            return
        import gc

        self._active = False
        self._prepared = False
        gc.callbacks.remove(self._on_gc)
        if not self.enabled:
            return
        if exc_type is not None:
            # Leaving on an error: the caller's safe stop comes first, not a collection.
            gc.unfreeze()
            if self._was_enabled:
                gc.enable()
            return
        t0 = time.perf_counter_ns()
        self.garbage_after = gc.collect(1)
        self.final_collect_us = (time.perf_counter_ns() - t0) / 1e3
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def summary(self) -> dict[str, object]:
        """Fields for a run summary (`gc_*`)."""
        return {"gc_mode": "pause" if self.enabled else "default",
                "gc_frozen_objects": self.frozen_objects,
                "gc_collections_in_loop": self.collections, "gc_forced": self.forced,
                "gc_garbage_after_loop": self.garbage_after,
                "gc_final_collect_us": round(self.final_collect_us, 1)}
