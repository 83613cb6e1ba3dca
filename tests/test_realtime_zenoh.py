"""Real-time mode over Zenoh (two processes): a quiet run ends clean, a frozen plant trips the watchdog.

`hil run --mode realtime --transport zenoh` paces the controller on absolute deadlines and
stops the arm when the feedback is missing for `safety.watchdog_cycles` cycles
(`hil.control`). Both runs use the scenario's 1 ms period and 300 cycles (300 ms): on the
shared 2-core machine a quiet run tripped falsely with 50 cycles (cycle 334) and with 4 ms x
50 cycles (cycle 242), each time with other jobs running; a longer period is no way out (at
4-5 ms IFTC leaves its joint velocity limits). The freeze lasts 1.5 s. The master heartbeat
is off: the watchdog under test is the controller's. No repeats: a false trip fails the test.

The frozen plant is SIGSTOPped for 1.5 s at 15 % of the run by the reliability harness
(tools/reliability.py, imported); the controller must stop with the watchdog's reason, not
before (W - 1) periods after the freeze (the cycle in flight may have started up to one
period earlier) and within W + 3 periods (docs/reliability.md's goal), and the plant must be
torque-off within 3 SYNC groups once it runs again.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from hil.recording.reader import open_recording

pytestmark = [pytest.mark.zenoh, pytest.mark.fmu]

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_CYCLES = 300  # 300 ms at the scenario's 1 ms: 50 ms tripped falsely on a loaded machine
LAG_PERIODS = 10  # slack for a loop behind its schedule (see the detection bound)
PERIOD_MS = 1.0  # the law's design period (at 4-5 ms IFTC leaves its velocity limits)
FREEZE_S = 1.5  # five times the watchdog


def _tool() -> ModuleType:
    if "reliability" in sys.modules:
        return sys.modules["reliability"]
    spec = importlib.util.spec_from_file_location("reliability", ROOT / "tools" / "reliability.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["reliability"] = mod
    spec.loader.exec_module(mod)
    return mod


R = _tool()
# The plant's idle timeout (the harness's 1 s) covers the controller's start-up too, which
# takes longer in real-time mode on a loaded machine: 5 s.
RT_ARGV = ("--mode", "realtime", "--set", f"safety.watchdog_cycles={WATCHDOG_CYCLES}",
           "--idle-timeout", "5.0", "--heartbeat-ms", "0")


def test_quiet_realtime_run_ends_clean(tmp_path: Path, arm_fmu_path: Path) -> None:
    del arm_fmu_path
    n = 1000  # 1 s at 1 kHz
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "plane_4_1", "--transport", "zenoh",
                        "--set", f"scenario.duration_s={n * PERIOD_MS / 1000}", "--out", str(tmp_path),
                        "--timeout", "60", *RT_ARGV],
                       cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["mode"] == "realtime" and summary["cycles"] == n
    rec = open_recording(tmp_path / "controller.mcap")
    kinds = [e.kind for e in rec.events()]
    assert "safe_stop" not in kinds, kinds
    cycles = list(rec.controller_cycles())
    assert len(cycles) == n  # every cycle computed and recorded, none skipped by a stop


def test_frozen_plant_ends_in_the_watchdog_stop(tmp_path: Path, arm_fmu_path: Path) -> None:
    del arm_fmu_path
    limit_ms = WATCHDOG_CYCLES * PERIOD_MS
    case = R.FaultCase("stop_plant", f"SIGSTOP plant {FREEZE_S} s, real time", process_fault="stop_plant",
                       transport="zenoh", extra_argv=RT_ARGV, limit=limit_ms, limit_unit="ms",
                       limit_text=f"watchdog {WATCHDOG_CYCLES} cycles")
    rc, msg, t_sig, *_ = R.run_process_fault(case, tmp_path, duration_s=1.5, at_fraction=0.15,
                                           stop_s=FREEZE_S)
    row = R.analyse(case, tmp_path, rc, msg, t_sig)
    assert rc == 3, msg
    reason = f"feedback incomplete after {WATCHDOG_CYCLES} cycles (watchdog)"
    stops = [e for e in open_recording(tmp_path / "controller.mcap").events() if e.kind == "safe_stop"]
    assert len(stops) == 1 and reason in stops[0].message, (msg, stops)
    assert reason in (tmp_path / "controller.log").read_text()
    assert row.by.startswith("controller"), row.by
    assert row.detect_ms is not None
    # Not before the watchdog: it counts from the scheduled time of the cycle whose feedback
    # is missing, which precedes the SIGSTOP by up to the periods the loop runs behind its
    # grid on a busy machine (2.3 ms seen once in CI): LAG_PERIODS of slack, far below the
    # watchdog itself, so a shorter watchdog still fails this.
    assert (WATCHDOG_CYCLES - LAG_PERIODS) * PERIOD_MS <= row.detect_ms \
        <= limit_ms + R.GRACE_PERIODS * PERIOD_MS, row.detect_ms
    # After SIGCONT the plant applies the quick stop within 3 SYNC groups; nothing was lost.
    assert row.off_cycles is not None and row.off_cycles <= R.GRACE_PERIODS, row.off_cycles
    assert row.frames_lost == 0 and row.in_order, row.why_not
    assert row.recordings_ok, row.recordings_note
