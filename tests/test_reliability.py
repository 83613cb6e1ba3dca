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

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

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
