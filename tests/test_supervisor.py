"""`hil run` owns its children, and a fault plan in the documented format is injected.

Through the CLI, two processes over the default unix-socket endpoint: SIGTERM / SIGINT /
SIGHUP to `hil run` stop the controller first (safe stop: torque off, NMT stop) and then
the plant, exit 128 + signal; SIGKILL of `hil run` leaves no child behind (PDEATHSIG); a
killed child is named as the process that failed first, with an exit code <= 128 + signal.
And the plan format of docs/faults.md, from `--faults` or from a scenario's `[faults]`
table, really injects: fault events in the MCAP and the controller's safe stop.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.recording.reader import open_recording
from hil.scenario import SCENARIO_DIR

pytestmark = [pytest.mark.zenoh, pytest.mark.fmu]
ROOT = Path(__file__).resolve().parent.parent

PLAN = """
[faults]
seed = 7

[[faults.rule]]            # foreign frames towards the master: counted, tolerated
kind = "stray"
process = "controller"
direction = "rx"
stray_ids = [0x18A, 0x3FF]
start_cycle = 50
duration_cycles = 5

[[faults.rule]]            # the bus goes silent towards the master: feedback timeout
kind = "silence"
process = "controller"
direction = "rx"
start_cycle = 150
"""


def _children(pid: int) -> dict[int, str]:
    kids: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                kids[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _hil_run(out: Path, *argv: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "plane_4_1", "--out", str(out),
                             "--set", "scenario.duration_s=4", "--cpus", "none", *argv],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_running(proc: subprocess.Popen[str], out: Path, timeout_s: float = 90.0) -> dict[int, str]:
    """Until the controller reports its first cycles; then both children are up."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.communicate()
        try:
            if "progress " in (out / "controller.log").read_text():
                kids = _children(proc.pid)
                assert len(kids) == 2, kids
                return kids
        except OSError:
            pass
        time.sleep(0.02)
    proc.kill()
    raise AssertionError("the run did not start")


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_signal_stops_both_children_in_order(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "out"
    proc = _hil_run(out)
    kids = _wait_running(proc, out)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    assert f"stopped by {sig.name}" in err
    assert not [k for k in kids if _alive(k)], "children outlived hil run"
    # The controller stopped first, safely (torque off, NMT stop), and the plant ended on
    # the NMT stop; both recordings are finished.
    assert "SAFE STOP: terminated by SIGTERM" in (out / "controller.log").read_text()
    assert "stopped by the master (NMT stop)" in (out / "plant.log").read_text()
    for name in ("controller.mcap", "plant.mcap"):
        assert open_recording(out / name).report.complete, name


def test_sigkill_of_hil_run_leaves_no_orphans(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = _hil_run(out)
    kids = _wait_running(proc, out)
    proc.kill()
    proc.communicate(timeout=30)
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and [k for k in kids if _alive(k)]:
        time.sleep(0.05)
    left = [k for k in kids if _alive(k)]
    for k in left:
        os.kill(k, signal.SIGKILL)
    assert not left, f"orphans after SIGKILL of hil run: {left}"


@pytest.mark.slow
@pytest.mark.parametrize("role", ["controller", "plant"])
def test_a_killed_child_is_named_and_the_run_returns(tmp_path: Path, role: str) -> None:
    out = tmp_path / "out"
    proc = _hil_run(out)
    kids = _wait_running(proc, out)
    sub = "control" if role == "controller" else "plant"
    (pid,) = [k for k, cmd in kids.items() if f"hil.cli {sub} " in cmd]
    os.kill(pid, signal.SIGKILL)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=60)
    returned_s = time.monotonic() - t0
    assert proc.returncode == 1, err
    assert f"{role} process failed first (killed by SIGKILL" in err
    assert not [k for k in kids if _alive(k)]
    # 2 s on a quiet machine (docs/reliability.md); a loose bound here: CI machines are busy.
    assert returned_s < 15.0, returned_s


def _fault_events(path: Path) -> list[str]:
    return [e.message for e in open_recording(path).events() if e.kind == "fault_injected"]


def test_a_plan_in_the_documented_format_is_injected(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "plane_4_1", "--out", str(out),
                        "--set", "scenario.duration_s=0.5", "--faults", str(plan)],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 3, r.stderr  # the silence ends in the controller's safe stop
    assert "controller process stopped safely first" in r.stderr
    events = _fault_events(out / "controller.mcap")
    assert any("stray 0x18A" in e or "stray 0x3FF" in e for e in events), events[:5]
    assert any("cycle 150: silence" in e for e in events), events[:5]
    assert not _fault_events(out / "plant.mcap")  # every rule said process = "controller"
    reasons = [e.message for e in open_recording(out / "controller.mcap").events()
               if e.kind == "safe_stop"]
    assert reasons and "feedback incomplete" in reasons[0], reasons
    rep = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(out / "controller.mcap"),
                          "--no-plots"], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert "run stopped: safe_stop: " in rep.stdout and "fault events: fault_injected " in rep.stdout and "stray 0x" in rep.stdout, rep.stdout


def test_a_scenario_carries_its_fault_plan(tmp_path: Path) -> None:
    sc = tmp_path / "faulty.toml"
    sc.write_text((SCENARIO_DIR / "plane_4_1.toml").read_text() + PLAN)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(sc), "--transport", "virtual",
                        "--out", str(out), "--set", "scenario.duration_s=0.5"],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode != 0, r.stderr  # stopped by the silence
    events = _fault_events(out / "controller.mcap")
    assert any("cycle 150: silence" in e for e in events), events[:5]
