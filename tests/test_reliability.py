"""The reliability harness (tools/reliability.py) on a CI-sized subset of its faults.

Each fault is a short lock-step run with a fixed seed; the assertions are the goal of
docs/reliability.md: the fault is detected (by the controller or a drive), every drive is
torque-off within 3 SYNC groups of the watchdog's limit, nothing sent before the fault is
missing from the peer's recording, both recordings are readable to the end, and the run
ends non-zero with a message naming the fault (or, for a counted fault, completes with the
commands of a clean run bit for bit). One process fault over Zenoh and a 20 s real-time
soak are marked slow.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.fmu

ROOT = Path(__file__).resolve().parents[1]


def _load_tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("reliability", ROOT / "tools" / "reliability.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["reliability"] = mod
    spec.loader.exec_module(mod)
    return mod


R = _load_tool()
# How long after the controller's wait began a dropped TPDO can be seen (a round trip).
DROP_AFTER_WAIT_MS = 20.0
CASES = {c.name: c for c in R.fault_cases()}

# fault -> words the outcome must contain (it names the fault).
NAMES = {
    "corrupt_position": "position jumped",
    "bus_off": "error frame",
    "rpdo_drop_x3": "EMCY 0x8250",
    "tpdo_drop": "feedback incomplete",
}


@pytest.fixture(scope="module")
def out_root(tmp_path_factory: pytest.TempPathFactory, arm_fmu_path: Path) -> Path:
    del arm_fmu_path  # built before the first run
    return tmp_path_factory.mktemp("reliability")


def _common(row: object) -> None:
    assert row.frames_before_fault > 1000  # type: ignore[attr-defined]  # a real comparison
    assert row.frames_lost == 0 and row.in_order, row.why_not  # type: ignore[attr-defined]
    assert row.recordings_ok, row.recordings_note  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", ["corrupt_position", "bus_off", "rpdo_drop_x3"])
def test_fault_checked_every_cycle_stops_within_the_bound(name: str, out_root: Path) -> None:
    case = CASES[name]
    row = R.run_case(case, out_root)
    _common(row)
    assert row.detected, row.why_not
    assert row.returncode != 0 and NAMES[name] in row.message, row.message
    assert row.fault_cycle == R.FAULT_CYCLE
    assert row.off_cycles is not None and row.off_cycles <= case.limit + R.GRACE_PERIODS
    assert row.meets, row.why_not


def test_rpdo_timeout_is_detected_by_the_drive_first(out_root: Path) -> None:
    row = R.run_case(CASES["rpdo_drop_x3"], out_root / "again")
    assert row.by.startswith("drive"), row.by
    assert "0x8250" in row.reason
    # 3 RPDOs lost, timeout 3 SYNCs: the 4th SYNC without RPDO faults the drive.
    assert R.RPDO_TIMEOUT_SYNCS + 1 <= row.off_cycles <= R.RPDO_TIMEOUT_SYNCS + R.GRACE_PERIODS


def test_missing_tpdo_stops_after_the_feedback_timeout(out_root: Path) -> None:
    case = CASES["tpdo_drop"]
    row = R.run_case(case, out_root)
    _common(row)
    assert row.detected and "controller" in row.by
    assert NAMES["tpdo_drop"] in row.message
    # Not before the watchdog's limit; the plant is off within 3 SYNC groups of the stop.
    # (The wall-time bound limit + 3 periods is the harness's; on a loaded CI machine the
    # 50 ms wait itself can end late, so it is reported there, not asserted here.) The time
    # is counted from the drop, which the controller sees a round trip after its wait began:
    # up to ~5-10 ms on a slow day (45.2 ms measured once in CI), so that much is allowed; a
    # stop without the wait would come within a few ms.
    assert row.off_ms is not None and row.off_ms >= case.limit - DROP_AFTER_WAIT_MS
    assert row.off_cycles is not None and row.off_cycles <= R.GRACE_PERIODS


def test_stray_frames_are_counted_and_change_nothing(out_root: Path) -> None:
    row = R.run_case(CASES["stray"], out_root)
    _common(row)
    assert row.returncode == 0
    assert row.counted.get("unexpected_frame") == 5 == row.injected
    assert row.bit_exact is True
    assert row.meets, row.why_not


def test_frames_lost_counts_a_missing_frame() -> None:
    """The loss check itself: one frame missing on the receiving side is counted."""
    import can

    from hil.recording.reader import FrameRecord

    def fr(i: int, t: int) -> FrameRecord:
        return FrameRecord(can.Message(arbitration_id=0x181, data=bytes([i])), "can0", "tx", "p",
                           t, t, None, t)

    sent = [fr(i, 10 * i) for i in range(10)]
    assert R.frames_lost(sent, [fr(i, 10 * i + 1) for i in range(10)], 1000) == (10, 0, True)
    got = [fr(i, 10 * i + 1) for i in range(10) if i != 4]
    assert R.frames_lost(sent, got, 1000) == (10, 1, False)
    assert R.frames_lost(sent, got, 40) == (4, 0, True)  # the loss is after the cutoff


@pytest.mark.slow
@pytest.mark.zenoh
def test_sigkill_of_the_controller_faults_every_drive_on_heartbeat_loss(out_root: Path) -> None:
    case = CASES["kill_controller"]
    row = R.run_case(case, out_root)
    assert row.recordings_ok, row.recordings_note
    assert row.frames_lost == 0, row.why_not
    assert row.by.startswith("drive") and "0x8130" in row.reason
    assert row.off_source == "EMCY"
    # The drives fault within the 0x1016 consumer time of the kill (+3 periods).
    assert row.off_ms is not None and 0 < row.off_ms <= case.limit + R.GRACE_PERIODS * R.PERIOD_MS
    assert row.returncode != 0 and "controller" in row.message


@pytest.mark.slow
@pytest.mark.zenoh
def test_short_soak_reports_memory_overruns_and_frame_loss(tmp_path: Path, arm_fmu_path: Path) -> None:
    """The 30 s version of `tools/reliability.py --soak 10`, with its fault plan."""
    del arm_fmu_path
    res = R.soak(30 / 60, tmp_path)
    assert res.recordings_ok
    assert res.cycles > 0
    assert res.controller_peak_rss_mib > 0 and res.plant_peak_rss_mib > 0
    # Nothing lost controller -> plant (after a safe stop the plant ends on the NMT stop:
    # the controller's last few frames find nobody, R.soak allows 8).
    assert res.lost_ctrl_to_plant <= (0 if res.returncode == 0 else 8)
    # Every injected fault tolerated (the run completes) or a safe stop after the first one.
    assert res.ok, res.verdict
    if res.returncode == 0:
        assert res.faults_injected.get("drop", 0) > 0, res.faults_injected  # the plan ran


def test_soak_verdict_needs_a_stop_the_plan_explains() -> None:
    """A safe stop counts for the soak only when an injected fault kind leads to it: a
    drive's heartbeat EMCY after drops of the master's rx is a false trip, not tolerance."""
    from collections import Counter

    drops = Counter({"drop": 3})
    assert R._explained("cycle 9: feedback incomplete after 50 cycles (node 2)", drops)
    assert not R._explained("EMCY 0x8130 from node 1", drops)
    assert not R._explained("cycle 9: contact force 250.0 N exceeds safety.max_contact_force_n", drops)
    both = Counter({"drop": 3, "corrupt": 1})
    assert R._explained("cycle 9: contact force 250.0 N exceeds safety.max_contact_force_n", both)
    assert not R._explained("cycle 9: drive states ['FAULT']", both)
    assert not R._explained("cycle 9: feedback incomplete", Counter())


# --- every other documented row (docs/reliability.md), one run each, no repeats ------------

# The plant's idle timeout (the harness's 1 s, no SYNC yet) also covers the controller's
# set-up, which took longer on a loaded machine (or under coverage): 5 s. It is not the
# watchdog of any row.
IDLE = ("--idle-timeout", "5.0")
# How long after the controller's wait began a dropped TPDO can be seen (a round trip).
DROP_AFTER_WAIT_MS = 20.0

# The rows run once each, so their watchdogs are set where a loaded 2-core CI machine does
# not trip them falsely (measured: 20 ms SYNC, 50 ms feedback and even 100 ms heartbeat
# timeouts tripped before the fault while other jobs ran, and 100 ms SYNC under coverage):
# feedback timeout 0.2 s, SYNC
# timeout 250 ms, the master heartbeat off (no bus row is about it). Each row's own
# watchdog is still the one that must catch its fault, and the bounds scale with it.
RELAXED_FEEDBACK_S = 0.2
RELAXED_SYNC_MS = 250
RELAXED = {c.name: dataclasses.replace(c, extra_argv=(*c.extra_argv, *IDLE, "--heartbeat-ms", "0"))
           for c in R.fault_cases(feedback_timeout_s=RELAXED_FEEDBACK_S)}
# The drives' SYNC timeout must stay below the controller's feedback timeout (0.5 s here),
# or the controller would see the lost SYNC's missing feedback first.
RELAXED["sync_loss"] = dataclasses.replace(
    RELAXED["sync_loss"], limit=RELAXED_SYNC_MS,
    extra_argv=(*RELAXED["sync_loss"].extra_argv, "--sync-timeout-ms", str(RELAXED_SYNC_MS),
                "--feedback-timeout", "0.5"))
# Tolerated faults must complete: no watchdog is under test there (feedback timeout 5 s).
for _name, _c in list(RELAXED.items()):
    if _c.expect == "tolerated":
        RELAXED[_name] = dataclasses.replace(_c, extra_argv=(*_c.extra_argv, "--feedback-timeout", "5.0"))



# fault -> words the outcome must contain (it names the fault).
NAMES = {
    "corrupt_position": "position jumped",
    "bus_off": "error frame",
    "rpdo_drop_x3": "EMCY 0x8250",
    "tpdo_drop": "feedback incomplete",
}


def _bus_row(name: str, out_root: Path) -> Any:
    return _run_once(RELAXED[name], out_root)


def _run_once(case: Any, out_root: Path, suffix: str = "_once") -> Any:
    """One run of a bus-fault row through the harness's own functions, without its repeat:
    a false trip fails the test. Tolerated faults are compared with a clean run."""
    name = case.name
    out = out_root / f"{name}{suffix}"
    out.mkdir(parents=True, exist_ok=True)
    rc, msg = R.run_bus_fault(case, out)
    row = R.analyse(case, out, rc, msg)
    assert not row.spurious, row.why_not
    if case.expect == "tolerated":
        ref, got = _clean_relaxed(out_root, case.layout), R._commands(out, case.layout)
        row.bit_exact = ref.shape == got.shape and bool(np.array_equal(ref, got))
    return row


def _clean_relaxed(out_root: Path, layout: str) -> np.ndarray:
    """The fault-free run's commands with the same settings (cached per module)."""
    out = out_root / f"clean_relaxed_{layout}"
    if not (out / "done").exists():
        out.mkdir(parents=True, exist_ok=True)
        clean = R.FaultCase("clean", "no fault", layout=layout,
                            extra_argv=("--feedback-timeout", "5.0", "--heartbeat-ms", "0", *IDLE))
        rc, msg = R.run_bus_fault(clean, out)
        assert rc == 0, f"the clean reference run failed: {msg}"
        (out / "done").touch()
    return R._commands(out, layout)


# fault -> (who detects first, words of the reason, SYNC groups to torque off at most)
STOPS = {
    "sync_loss": ("drive", "EMCY 0x8100 from 6 drive(s)", R.GRACE_PERIODS),
    "wrong_dlc": ("controller", "malformed frame 0x182", R.GRACE_PERIODS),
    "delay_2": ("controller", "feedback incomplete after 0.2 s (drives [False], F/T True)", R.GRACE_PERIODS),
    "silence": ("controller", "feedback incomplete after 0.2 s (drives [False], F/T False)", R.GRACE_PERIODS),
}


@pytest.mark.parametrize("name", sorted(STOPS))
def test_documented_stop_rows(name: str, out_root: Path) -> None:
    row = _bus_row(name, out_root)
    _common(row)
    who, words, max_groups = STOPS[name]
    assert row.detected and row.by.startswith(who), (row.by, row.reason)
    assert words in row.reason, row.reason
    assert row.returncode == 3 and "SafetyStop" in row.message, row.message  # 3: a safe stop
    assert row.fault_cycle == R.FAULT_CYCLE
    assert row.off_cycles is not None and row.off_cycles <= max_groups, row.off_cycles
    case = RELAXED[name]
    if name in ("delay_2", "silence"):
        # The stop waits for the feedback timeout: not before it (from the fault's wait).
        assert row.off_ms is not None and row.off_ms >= case.limit - DROP_AFTER_WAIT_MS, row.off_ms
    if name == "sync_loss":
        # The drives time out on the missing SYNC, not earlier, and fault at once.
        assert row.off_source == "EMCY" and row.off_ms is not None and row.off_ms >= 0.9 * case.limit


def test_a_rows_own_flags_override_the_harness_defaults(tmp_path: Path) -> None:
    """The relaxed rows switch the master heartbeat off; the bus harness's explicit defaults
    (heartbeat 10 ms, consumer 90 ms) came after them and silently won, so a stalled CI
    machine could still trip a row on EMCY 0x8130 before its fault."""
    import argparse

    from hil.apps import run as run_app

    parser = argparse.ArgumentParser()
    run_app.add_arguments(parser)
    args = parser.parse_args(R._run_args(RELAXED["silence"], tmp_path, 0.6))
    assert args.heartbeat_ms == 0 and args.idle_timeout_s == 5.0
    shipped = parser.parse_args(R._run_args(R.fault_cases()[0], tmp_path, 0.6))
    assert shipped.heartbeat_ms == R.HEARTBEAT_MS and shipped.consumer_heartbeat_ms == R.CONSUMER_HEARTBEAT_MS


# fault -> (counter the controller keeps, or None for a fault nobody needs to see)
TOLERATED = {"stray_plant": None, "duplicate": "duplicate_frame", "reorder": None}


@pytest.mark.parametrize("name", sorted(TOLERATED))
def test_documented_tolerated_rows(name: str, out_root: Path) -> None:
    row = _bus_row(name, out_root)
    _common(row)
    assert row.returncode == 0, row.message
    assert row.bit_exact is True  # the commands of a clean run, bit for bit
    assert row.injected >= 5  # the fault really happened (5 cycles of it)
    counter = TOLERATED[name]
    if counter is None:
        assert not row.counted, row.counted
    else:
        assert row.counted.get(counter) == 5, row.counted


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.parametrize("name", ["kill_plant", "stop_plant", "stop_controller"])
def test_documented_process_fault_rows(name: str, out_root: Path) -> None:
    # The plant's idle timeout (the harness's 1 s) also covers the controller's start-up,
    # which took longer on a loaded machine: 5 s. The heartbeat is off where it is not
    # the watchdog under test.
    # The process rows keep the shipped feedback timeout and consumer heartbeat (what the
    # documented table measures).
    extra = ("--idle-timeout", "5.0") + (("--heartbeat-ms", "0") if name.endswith("plant") else ())
    base = {c.name: c for c in R.fault_cases()}[name]
    case = dataclasses.replace(base, extra_argv=(*base.extra_argv, *extra))
    out = out_root / f"{name}_once"
    out.mkdir(parents=True, exist_ok=True)
    rc, msg, t_sig, *_ = R.run_process_fault(case, out)
    row = R.analyse(case, out, rc, msg, t_sig)
    assert row.recordings_ok, row.recordings_note
    assert row.frames_lost == 0 and row.in_order, row.why_not
    assert row.returncode != 0 and row.detected
    if name == "stop_controller":
        # The drives' heartbeat consumer (100 ms) faults them all; not before it.
        assert row.by.startswith("drive") and "0x8130" in row.reason, row.reason
        assert row.off_source == "EMCY" and row.off_ms is not None
        assert 0.9 * case.limit <= row.off_ms <= case.limit + R.GRACE_PERIODS * R.PERIOD_MS, row.off_ms
    else:
        # The process rows run on the shipped defaults (tools/reliability.py: the feedback
        # timeout is the case's limit). A killed plant is seen by whichever comes first: the
        # controller's feedback timeout, or the supervisor's SIGTERM (a safe stop) on the
        # plant's death; a frozen plant only by the timeout, and not before it.
        assert row.by.startswith("controller"), row.by
        timeout_text = f"feedback incomplete after {case.limit / 1000:g} s"
        if name == "kill_plant":
            assert timeout_text in row.reason or "(supervisor stop)" in row.reason, row.reason
        else:
            assert timeout_text in row.reason, row.reason
            assert row.detect_ms is not None and row.detect_ms >= case.limit - DROP_AFTER_WAIT_MS
        if name == "kill_plant":
            assert row.off_source == "quick stop sent"
        else:  # the frozen plant applies the quick stop within 3 SYNC groups of resuming
            assert row.off_cycles is not None and row.off_cycles <= R.GRACE_PERIODS
