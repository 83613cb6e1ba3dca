"""Reliability harness: inject each listed fault, measure detection and time to torque off.

Every fault is one short lock-step run of `plane_4_1` (0.6 s, the fault at cycle ~300)
with a fixed seed: bus faults are a `--faults` plan (docs/faults.md) applied on one
process's buses, over the in-process virtual transport; process faults (SIGKILL / SIGSTOP
of the controller or the plant) run `python -m hil.cli run ...` over Zenoh as a
subprocess and signal its child processes. From the two recordings (controller.mcap,
plant.mcap) the harness measures, per fault:

- detected, by whom (the controller's `safe_stop` event, a drive's EMCY, or the
  controller's stray / duplicate counters for faults that are only counted) and the reason;
- time from the fault (the first `fault_injected` event, or the signal) to every drive's
  torque off: the first SYNC group of the plant's recording in which every drive reports
  torque actual 0 and a state other than OPERATION ENABLED, or the moment every drive has
  sent its fault EMCY (torque off at once), whichever is first; in SYNC groups and ms;
- frames lost before the fault: every frame one side sent before the fault must be in the
  other side's recording, in order; and both recordings readable to the end of the run;
- the outcome: exit code and the message naming the fault.

The goal (docs/reliability.md): every listed fault is detected and the arm is torque-off
or in quick stop within 3 control periods of the watchdog's limit; nothing recorded before
the fault is lost. `--soak MINUTES` runs one real-time 1 kHz run instead and reports memory
growth, overruns and frame loss.

    python tools/reliability.py [--quick] [--out DIR] [--doc docs/reliability.md]
    python tools/reliability.py --soak 10

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hil.analysis.wirelog import control_view, wire_cycles  # noqa: E402
from hil.apps._common import CONSUMER_HEARTBEAT_MS as DEFAULT_CONSUMER_HEARTBEAT_MS  # noqa: E402
from hil.apps._common import FEEDBACK_TIMEOUT_S as DEFAULT_FEEDBACK_TIMEOUT_S  # noqa: E402
from hil.apps._common import HEARTBEAT_MS as DEFAULT_HEARTBEAT_MS  # noqa: E402
from hil.errors import ConfigError, HilError, RecordingError  # noqa: E402
from hil.fieldbus import pdo  # noqa: E402
from hil.fieldbus.cia402 import CW_QUICK_STOP, State, state_from_statusword  # noqa: E402
from hil.fieldbus.layout import Layout, load_layout  # noqa: E402
from hil.recording.reader import FrameRecord, Recording, open_recording  # noqa: E402
from hil.transport.faults import FaultPlan, FaultyBus  # noqa: E402

SCENARIO = "plane_4_1"
PERIOD_MS = 1.0  # plane_4_1's control period
FAULT_CYCLE = 300
DURATION_S = 0.6
# The shipped watchdog defaults of `hil run` (two processes); the bus-fault rows run in
# one process (virtual bus) and are given the same values explicitly.
FEEDBACK_TIMEOUT_S = DEFAULT_FEEDBACK_TIMEOUT_S
SEED = 7
HEARTBEAT_MS = DEFAULT_HEARTBEAT_MS
CONSUMER_HEARTBEAT_MS = DEFAULT_CONSUMER_HEARTBEAT_MS
SYNC_TIMEOUT_MS = 20
RPDO_TIMEOUT_SYNCS = 3
GOAL = ("every listed fault is detected and the arm is torque-off or in quick stop within "
        "3 control periods of the watchdog's limit; nothing recorded before the fault is lost")
GRACE_PERIODS = 3
RETURN_GOAL_S = 2.0  # `hil run` returns within this of a child's death

ProcessFault = Literal["kill_controller", "kill_plant", "stop_controller", "stop_plant", "term_run"]


@dataclass(frozen=True)
class FaultCase:
    """One row of the table: a fault, how it is injected and what limit applies.

    `limit_unit` "cycles": the fault must be off within `limit` + 3 SYNC groups (faults
    checked every cycle, or counted in SYNCs); "ms": within `limit` + 3 periods of wall
    time (time-based watchdogs: feedback timeout, SYNC timeout, heartbeat consumer)."""

    name: str
    label: str
    plan: str = ""  # TOML text of the --faults file; "" for process faults
    process_fault: ProcessFault | None = None
    transport: str = "virtual"
    layout: str = "canfd_1bus"
    extra_argv: tuple[str, ...] = ()
    expect: Literal["stop", "tolerated"] = "stop"
    limit: float = 0.0
    limit_unit: Literal["cycles", "ms"] = "cycles"
    limit_text: str = "checked every cycle"
    quick: bool = False  # part of --quick (and of the CI test)
    tuned: str = ""  # the non-default settings of this row ("" = the shipped defaults)


@dataclass
class Row:
    """What was measured for one FaultCase."""

    case: FaultCase
    detected: bool = False
    by: str = "-"
    reason: str = "-"
    fault_cycle: int | None = None  # FaultyBus cycle of the first fault_injected event
    off_cycles: int | None = None  # SYNC groups from the fault to every drive's torque off
    off_ms: float | None = None  # wall time from the fault to every drive's torque off
    detect_ms: float | None = None  # wall time from the fault to the first detection
    off_source: str = ""
    frames_before_fault: int = 0  # frames compared (both directions)
    frames_lost: int | None = None
    in_order: bool = True
    recordings_ok: bool = False
    recordings_note: str = ""
    counted: dict[str, int] = field(default_factory=dict)
    injected: int = 0
    returncode: int | None = None
    message: str = ""
    meets: bool = False
    why_not: str = ""
    wall_s: float = 0.0
    bit_exact: bool | None = None  # tolerated faults: commands identical to a clean run's
    spurious: bool = False  # the run stopped before the fault (a false trip: a failure)
    return_s: float | None = None  # process faults: `hil run` returned this long after the signal
    orphans: int | None = None  # process faults: children of `hil run` alive after it returned


def _rule(kind: str, direction: str, **kw: Any) -> str:
    def val(v: Any) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return str(v)

    lines = ["[[faults.rule]]", 'process = "{proc}"', f'kind = "{kind}"', f'direction = "{direction}"']
    lines += [f"{k} = {val(v)}" for k, v in kw.items()]
    return "\n".join(lines)


def _plan(proc: str, rule: str, seed: int = SEED) -> str:
    """A `--faults` file (docs/faults.md): one rule, injected on `proc`'s buses."""
    return f"[faults]\nseed = {seed}\n\n" + rule.replace("{proc}", proc) + "\n"


class _OneFrameBus(can.BusABC):
    """A bus that receives one given frame, then nothing (to preview a fault plan's draw)."""

    def __init__(self, msg: can.Message) -> None:
        self._msg: can.Message | None = msg
        super().__init__(channel="preview")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        del msg, timeout

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        m, self._msg = self._msg, None
        return m, False


def corrupt_seed(byte_positions: Sequence[int], frame: can.Message, rule_toml: str,
                 proc: str = "controller") -> int:
    """The first seed whose `corrupt` rule hits only `byte_positions` of `frame`.

    Uses FaultyBus itself on a one-frame bus (the rule's window must start at cycle 0 here,
    so it is previewed with `start_cycle` removed): the real draw, not a re-implementation.
    The first matching frame of a run sees the same fresh generator, so the same bytes."""
    preview = re.sub(r"start_cycle = \d+\n?", "", rule_toml)
    for seed in range(1000):
        plan = FaultPlan.from_toml(_plan(proc, preview, seed))
        fb = FaultyBus(_OneFrameBus(frame), plan, name="preview")
        out = fb.recv(0.0)
        fb.shutdown()
        if out is None:
            continue
        changed = [i for i, (a, b) in enumerate(zip(out.data, frame.data, strict=True)) if a != b]
        if changed and set(changed) <= set(byte_positions):
            return seed
    raise ConfigError(f"no seed below 1000 corrupts only bytes {list(byte_positions)}")


def fault_cases(feedback_timeout_s: float = FEEDBACK_TIMEOUT_S) -> list[FaultCase]:
    c, p = "controller", "plant"
    win = {"start_cycle": FAULT_CYCLE, "duration_cycles": 1}
    # Corrupt the most significant bytes of drive 2's position (FD TPDO: statusword u16,
    # position i32 at bytes 2..5, little-endian): a jump far beyond the velocity limit.
    corrupt_rule = _rule("corrupt", "rx", ids=[0x182], n_bytes=1, **win)
    sample_tpdo = pdo.encode_fd_tpdo(2, 0x1237, 123456, 0, 0)
    seed_corrupt = corrupt_seed((4, 5), sample_tpdo, corrupt_rule.replace("{proc}", c))
    fb_limit = feedback_timeout_s * 1000.0
    fb_text = f"feedback timeout {fb_limit:.0f} ms"
    common = ("--feedback-timeout", str(feedback_timeout_s))
    return [
        FaultCase("tpdo_drop", "TPDO drop (drive 3, 1 frame), controller rx",
                  _plan(c, _rule("drop", "rx", ids=[0x183], **win)), extra_argv=common,
                  limit=fb_limit, limit_unit="ms", limit_text=fb_text, quick=True),
        FaultCase("rpdo_drop_x3", "RPDO drop x3 (drive 1), plant rx, rpdo timeout 3 SYNCs",
                  _plan(p, _rule("drop", "rx", ids=[0x201], burst=3, start_cycle=FAULT_CYCLE,
                                 duration_cycles=3)),
                  layout="classical_3bus", tuned=f"--rpdo-timeout-syncs {RPDO_TIMEOUT_SYNCS}",
                  extra_argv=(*common, "--rpdo-timeout-syncs", str(RPDO_TIMEOUT_SYNCS)),
                  limit=RPDO_TIMEOUT_SYNCS, limit_text=f"rpdo timeout {RPDO_TIMEOUT_SYNCS} SYNCs",
                  quick=True),
        FaultCase("sync_loss", "SYNC loss (FD command/SYNC, 1 frame), plant rx, SYNC timeout",
                  _plan(p, _rule("sync_loss", "rx", **win)),
                  extra_argv=(*common, "--sync-timeout-ms", str(SYNC_TIMEOUT_MS)),
                  tuned=f"--sync-timeout-ms {SYNC_TIMEOUT_MS}",
                  limit=SYNC_TIMEOUT_MS, limit_unit="ms",
                  limit_text=f"SYNC timeout {SYNC_TIMEOUT_MS} ms"),
        FaultCase("corrupt_position", "corrupt TPDO position byte (drive 2), controller rx",
                  _plan(c, corrupt_rule, seed_corrupt), extra_argv=common, quick=True,
                  limit_text="plausibility, every cycle"),
        FaultCase("wrong_dlc", "wrong DLC (TPDO drive 2: 12 -> 8 bytes), controller rx",
                  _plan(c, _rule("wrong_dlc", "rx", ids=[0x182], dlc=8, **win)), extra_argv=common,
                  # The malformed frame is seen at once, but the cycle's wait for the
                  # (now incomplete) feedback runs to the feedback timeout before the stop.
                  limit=fb_limit, limit_unit="ms", limit_text=fb_text + " (wait ends there)"),
        FaultCase("stray", "stray frames, foreign IDs (1 per cycle x 5), controller rx",
                  _plan(c, _rule("stray", "rx", stray_ids=[0x18A, 0x28B, 0x3FF, 0x58C],
                                 start_cycle=FAULT_CYCLE, duration_cycles=5)),
                  extra_argv=common, expect="tolerated", limit_text="counted, not used", quick=True),
        FaultCase("stray_plant", "stray frames, foreign IDs (1 per cycle x 5), plant rx",
                  _plan(p, _rule("stray", "rx", stray_ids=[0x20A, 0x60B, 0x3FF],
                                 start_cycle=FAULT_CYCLE, duration_cycles=5)),
                  extra_argv=common, expect="tolerated", limit_text="ignored by the drives"),
        FaultCase("duplicate", "duplicate TPDO (drive 1, x5 cycles), controller rx",
                  _plan(c, _rule("duplicate", "rx", ids=[0x181], start_cycle=FAULT_CYCLE,
                                 duration_cycles=5)),
                  extra_argv=common, expect="tolerated", limit_text="counted, not used"),
        FaultCase("reorder", "reorder TPDOs (every TPDO, 5 cycles), controller rx",
                  _plan(c, _rule("reorder", "rx", match=[[0x180, 0x780]], start_cycle=FAULT_CYCLE,
                                 duration_cycles=5)),
                  extra_argv=common, expect="tolerated", limit_text="order within a cycle is free"),
        FaultCase("delay_2", "delay TPDO by 2 cycles (drive 1), controller rx",
                  _plan(c, _rule("delay", "rx", ids=[0x181], cycles=2, **win)), extra_argv=common,
                  limit=fb_limit, limit_unit="ms", limit_text=fb_text),
        FaultCase("silence", "bus silent from cycle 300, controller rx",
                  _plan(c, _rule("silence", "rx", start_cycle=FAULT_CYCLE)), extra_argv=common,
                  limit=fb_limit, limit_unit="ms", limit_text=fb_text, quick=True),
        FaultCase("bus_off", "error frame: bus-off, controller rx",
                  _plan(c, _rule("error_frame", "rx", error="bus_off", **win)), extra_argv=common,
                  quick=True),
        # Process faults: `hil run` over Zenoh (unix socket) with the shipped defaults.
        FaultCase("kill_controller", "SIGKILL controller mid-run (drives: heartbeat loss)",
                  process_fault="kill_controller", transport="zenoh",
                  limit=DEFAULT_CONSUMER_HEARTBEAT_MS, limit_unit="ms",
                  limit_text=f"0x1016 consumer {DEFAULT_CONSUMER_HEARTBEAT_MS} ms", quick=True),
        FaultCase("kill_plant", "SIGKILL plant mid-run (controller: feedback timeout)",
                  process_fault="kill_plant", transport="zenoh",
                  limit=DEFAULT_FEEDBACK_TIMEOUT_S * 1000, limit_unit="ms",
                  limit_text=f"feedback timeout {DEFAULT_FEEDBACK_TIMEOUT_S * 1000:.0f} ms", quick=True),
        FaultCase("stop_plant", "SIGSTOP plant 0.5 s (controller: feedback timeout)",
                  process_fault="stop_plant", transport="zenoh",
                  limit=DEFAULT_FEEDBACK_TIMEOUT_S * 1000, limit_unit="ms",
                  limit_text=f"feedback timeout {DEFAULT_FEEDBACK_TIMEOUT_S * 1000:.0f} ms"),
        FaultCase("stop_controller", "SIGSTOP controller 0.5 s (drives: heartbeat loss)",
                  process_fault="stop_controller", transport="zenoh",
                  limit=DEFAULT_CONSUMER_HEARTBEAT_MS, limit_unit="ms",
                  limit_text=f"0x1016 consumer {DEFAULT_CONSUMER_HEARTBEAT_MS} ms"),
        FaultCase("term_run", "SIGTERM to `hil run` mid-run (supervisor: controller safe stop, then plant)",
                  process_fault="term_run", transport="zenoh", quick=True,
                  limit=10.0, limit_unit="ms", limit_text="the safe stop's quick stop, 10 ms"),
    ]


# --- running ----------------------------------------------------------------------------

def _run_args(case: FaultCase, out: Path, duration_s: float) -> list[str]:
    argv = [SCENARIO, "--set", f"scenario.duration_s={duration_s}", "--out", str(out),
            "--transport", case.transport, "--layout", case.layout]
    if case.process_fault is None:
        # In one process (virtual bus), with the shipped defaults given explicitly; before the
        # case's own flags, which override them (argparse: the last one wins).
        argv += ["--idle-timeout", "1.0", "--heartbeat-ms", str(HEARTBEAT_MS),
                 "--consumer-heartbeat-ms", str(CONSUMER_HEARTBEAT_MS)]
    argv += case.extra_argv
    if case.plan:
        plan_path = out / "faults.toml"
        plan_path.write_text(case.plan)
        argv += ["--faults", str(plan_path)]
    return argv


def run_bus_fault(case: FaultCase, out: Path) -> tuple[int, str]:
    """A bus-fault run in this process (`hil.apps.run.execute`)."""
    from hil.apps import run as run_app

    parser = argparse.ArgumentParser()
    run_app.add_arguments(parser)
    args = parser.parse_args(_run_args(case, out, DURATION_S))
    outcome = run_app.execute(args)
    return outcome.returncode, outcome.message


def _children(pid: int) -> dict[int, str]:
    """Direct children of `pid` with their command lines (from /proc)."""
    kids: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                kids[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return kids


def _node_pid(run_pid: int, role: str) -> int | None:
    sub = "control" if role == "controller" else "plant"
    for pid, cmd in _children(run_pid).items():
        if f"hil.cli {sub} " in cmd:
            return pid
    return None


def _progress(log: Path) -> tuple[int, int]:
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return 0, 0
    found = re.findall(r"^progress (\d+)/(\d+)", text, re.M)
    return (int(found[-1][0]), int(found[-1][1])) if found else (0, 0)


class FaultNotInjected(HilError):
    """The run ended (or timed out) before its fault was injected: a false trip or a stall;
    `run_case` makes it a failing row (never repeated)."""


def run_process_fault(case: FaultCase, out: Path, *, duration_s: float = 3.0,
                      at_fraction: float = 0.4, stop_s: float = 0.5,
                      timeout_s: float = 90.0) -> tuple[int, str, int, float | None, int]:
    """`hil run` over Zenoh as a subprocess; signal one node (or `hil run`) mid-run.
    Returns (exit code, last stderr lines, monotonic ns of the signal, seconds from the
    signal to `hil run`'s return, children left running after it returned)."""
    assert case.process_fault is not None
    role = "plant" if case.process_fault.endswith("plant") else "controller"
    argv = [sys.executable, "-m", "hil.cli", "run", *_run_args(case, out, duration_s),
            "--timeout", str(timeout_s - 10)]
    (out / "controller.log").unlink(missing_ok=True)  # a previous run's progress is not ours
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    t_end = time.monotonic() + timeout_s
    t_fault_ns = 0
    kids: dict[int, str] = {}
    try:
        while time.monotonic() < t_end and proc.poll() is None:
            done, total = _progress(out / "controller.log")
            if total and done >= at_fraction * total:
                kids = _children(proc.pid)
                pid = proc.pid if case.process_fault == "term_run" else _node_pid(proc.pid, role)
                if pid is None:
                    raise HilError(f"{case.name}: no {role} process under hil run {proc.pid}")
                sig = (signal.SIGTERM if case.process_fault == "term_run" else
                       signal.SIGKILL if case.process_fault.startswith("kill") else signal.SIGSTOP)
                t_fault_ns = time.monotonic_ns()
                os.kill(pid, sig)
                if sig == signal.SIGSTOP:
                    time.sleep(stop_s)
                    os.kill(pid, signal.SIGCONT)
                break
            time.sleep(0.005)
        _, err = proc.communicate(timeout=max(1.0, t_end - time.monotonic()))
        return_s = (time.monotonic_ns() - t_fault_ns) / 1e9 if t_fault_ns else None
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    except BaseException:
        proc.kill()
        proc.communicate()
        raise
    if t_fault_ns == 0:
        raise FaultNotInjected(f"{case.name}: run ended before the fault could be injected "
                               f"(exit {proc.returncode}):\n{err[-800:]}")
    lines = [ln for ln in err.splitlines() if ln.startswith("hil run:")]
    msg = "\n".join(lines[-1:])
    # Every child of `hil run` must be gone when it returns (a zombie is reaped by init).
    orphans = [k for k in kids if Path(f"/proc/{k}").exists()
               and Path(f"/proc/{k}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    (out / "fault.json").write_text(json.dumps({"returncode": proc.returncode, "message": msg,
                                                "t_signal_ns": t_fault_ns, "return_s": return_s,
                                                "orphans": orphans}))
    return proc.returncode, msg, t_fault_ns, return_s, len(orphans)


# --- analysis ---------------------------------------------------------------------------

def _sync_ids(layout: Layout) -> set[int]:
    return {b.fd_command_id if b.fd_packed else pdo.SYNC_ID for b in layout.buses}


def _open(path: Path, killed: bool) -> tuple[Recording | None, str, bool]:
    """(recording, note, ok): a survivor's file must be finished, a killed process's file
    readable to its last byte with only the missing footer as damage."""
    try:
        rec = open_recording(path, verify=True)  # every chunk's CRC, not only the framing
    except RecordingError as exc:
        return None, f"{path.name}: {exc}", False
    r = rec.report
    if r.complete:
        return rec, "", True
    only_footer = all("without a footer" in d.reason for d in r.damage)
    ok = killed and only_footer and r.readable_until in (None, r.file_size)
    return rec, f"{path.name}: {r.describe()}", ok


def _frames(rec: Recording, process: str) -> list[FrameRecord]:
    return sorted(rec.iter_frames(process=process), key=lambda f: f.mono_ns)


def _key(f: FrameRecord) -> tuple[Any, ...]:
    m = f.msg
    return (f.bus, m.arbitration_id, bytes(m.data), m.is_error_frame, m.is_extended_id)


def frames_lost(sent: Iterable[FrameRecord], received: Iterable[FrameRecord],
                cutoff_ns: int) -> tuple[int, int, bool]:
    """(frames compared, frames missing, in order) of the frames `sent` before `cutoff_ns`
    against the frames `received`, per bus, both in their recorded order.

    The comparison starts at the frame the receiver got first: what a process sent before
    its peer was listening (NMT resets, boot-up heartbeats while the other process starts)
    reached nobody and is not a recording loss."""
    n_total = lost_total = 0
    in_order = True
    rx: dict[str, list[FrameRecord]] = {}
    for f in received:
        rx.setdefault(f.bus, []).append(f)
    tx: dict[str, list[FrameRecord]] = {}
    for f in sent:
        tx.setdefault(f.bus, []).append(f)
    for bus, frames in tx.items():
        got = rx.get(bus, [])
        start = 0
        if got:
            # The first send the receiver's recording continues from: identical frames
            # (boot-up, heartbeats) may have gone out before, so check a run of frames.
            head = [_key(f) for f in got[:32]]
            keys = [_key(f) for f in frames]
            starts = [i for i, f in enumerate(frames)
                      if f.mono_ns <= got[0].mono_ns and keys[i] == head[0]]
            start = next((i for i in starts if keys[i:i + len(head)] == head),
                         starts[0] if starts else 0)
        a = [_key(f) for f in frames[start:] if f.mono_ns < cutoff_ns]
        b = [_key(f) for f in got[:len(a)]]
        lost = sum((Counter(a) - Counter(b)).values())
        n_total += len(a)
        lost_total += lost
        in_order &= a == b
    return n_total, lost_total, in_order


def _fault_events(*recs: Recording | None) -> list[tuple[int, int, str]]:
    out = []
    for rec in recs:
        if rec is None:
            continue
        for e in rec.events():
            if e.kind == "fault_injected":
                m = re.search(r"cycle (\d+):", e.message)
                out.append((e.mono_ns, int(m.group(1)) if m else -1, e.message))
    return sorted(out)


def _first_emcy(plant_tx: Sequence[FrameRecord], nodes: Sequence[int],
                after_ns: int) -> dict[int, tuple[int, int]]:
    """node -> (mono_ns, error code) of its first non-zero EMCY after `after_ns`."""
    out: dict[int, tuple[int, int]] = {}
    for f in plant_tx:
        cid = f.msg.arbitration_id
        if f.mono_ns < after_ns or (cid & 0x780) != pdo.EMCY_BASE or cid == pdo.SYNC_ID \
                or len(f.msg.data) != 8 or f.msg.is_error_frame:
            continue
        e = pdo.decode_emcy(f.msg)
        if e.error_code != pdo.EMCY_NO_ERROR and e.node_id in nodes and e.node_id not in out:
            out[e.node_id] = (f.mono_ns, e.error_code)
    return out


def _quick_stop_sent(ctrl_tx: Sequence[FrameRecord], layout: Layout, after_ns: int) -> int | None:
    """Monotonic ns of the first command after `after_ns` with every controlword quick stop."""
    n_by_bus = {b.name: len(b.node_ids) for b in layout.buses}
    fd = {b.name: b for b in layout.buses if b.fd_packed}
    qs_nodes: dict[str, set[int]] = {name: set() for name in n_by_bus}
    for f in ctrl_tx:
        if f.mono_ns < after_ns:
            continue
        cid = f.msg.arbitration_id
        try:
            if f.bus in fd and cid == fd[f.bus].fd_command_id:
                slots = pdo.decode_fd_command(f.msg, n_by_bus[f.bus], cid)
                if all(cw == CW_QUICK_STOP for cw, _ in slots):
                    qs_nodes[f.bus] = set(range(n_by_bus[f.bus]))
            elif (cid & 0x780) == pdo.RPDO1_BASE:
                node, cw, _tq = pdo.decode_rpdo1(f.msg)
                if cw == CW_QUICK_STOP:
                    qs_nodes[f.bus].add(node)
        except HilError:
            continue
        if all(len(qs_nodes[b]) >= n for b, n in n_by_bus.items()):
            return f.mono_ns
    return None


def analyse(case: FaultCase, out: Path, returncode: int, message: str,
            t_signal_ns: int | None = None) -> Row:
    row = Row(case, returncode=returncode, message=message.strip().splitlines()[0][:200]
              if message.strip() else "")
    layout = load_layout(case.layout, check=False)
    killed = case.process_fault or ""
    crec, cnote, cok = _open(out / "controller.mcap", killed == "kill_controller")
    prec, pnote, pok = _open(out / "plant.mcap", killed == "kill_plant")
    row.recordings_ok = cok and pok
    row.recordings_note = "; ".join(n for n in (cnote, pnote) if n)
    if crec is None or prec is None:
        row.why_not = "recording unreadable"
        return row
    ctrl = _frames(crec, "controller")
    plant = _frames(prec, "plant")
    ctrl_tx = [f for f in ctrl if f.direction == "tx"]
    ctrl_rx = [f for f in ctrl if f.direction == "rx"]
    plant_tx = [f for f in plant if f.direction == "tx"]
    plant_rx = [f for f in plant if f.direction == "rx"]
    sync_ids = _sync_ids(layout)
    sync_tx = [f.mono_ns for f in ctrl_tx if f.msg.arbitration_id in sync_ids]

    faults = _fault_events(crec, prec)
    row.injected = len(faults)
    if t_signal_ns is not None:
        t_fault = t_signal_ns
        k = int(np.searchsorted(np.asarray(sync_tx), t_fault))  # SYNCs sent before the signal
        row.fault_cycle = k
    elif faults:
        t_fault, row.fault_cycle = faults[0][0], faults[0][1]
        k = row.fault_cycle
    else:
        early = [e for e in crec.events() if e.kind == "safe_stop"]
        row.why_not = ("safe stop before the fault was injected (spurious, machine load?): "
                       + early[0].message) if early else "no fault was injected"
        row.spurious = bool(early)
        return row

    # Frames lost before the fault: everything sent before the SYNC that opened the cycle
    # before the fault's (so every reply to it is in too) must be in the peer's recording.
    cutoff = sync_tx[k - 2] if k >= 2 and len(sync_tx) >= k - 1 else t_fault
    for rec_end_of, frames in (("kill_controller", ctrl), ("kill_plant", plant)):
        if killed == rec_end_of and frames:
            # The killed process's last unshipped batch (<= 20 ms) is not in its file.
            cutoff = min(cutoff, frames[-1].mono_ns - 2_000_000)
    n1, l1, o1 = frames_lost(ctrl_tx, plant_rx, cutoff)
    n2, l2, o2 = frames_lost(plant_tx, ctrl_rx, cutoff)
    row.frames_before_fault = n1 + n2
    row.frames_lost = l1 + l2
    row.in_order = o1 and o2

    # Detection.
    events = list(crec.events())
    stops = [e for e in events if e.kind == "safe_stop" and e.mono_ns >= t_fault - 1_000_000]
    row.counted = dict(Counter(e.kind for e in events
                               if e.kind in ("unexpected_frame", "duplicate_frame")))
    nodes = [n for b in layout.buses for n in b.node_ids]
    emcy = _first_emcy(plant_tx, nodes, t_fault)
    t_stop = stops[0].mono_ns if stops else None
    t_emcy = min((t for t, _ in emcy.values()), default=None)
    detections = []
    if t_emcy is not None:
        first_node = min(emcy, key=lambda n: emcy[n][0])
        codes = sorted({f"0x{c:04X}" for _, c in emcy.values()})
        detections.append((t_emcy, "drive", f"EMCY {'/'.join(codes)} from {len(emcy)} drive(s), "
                                            f"first node {first_node}"))
    if t_stop is not None:
        detections.append((t_stop, "controller", stops[0].message))
    detections.sort()
    if detections:
        row.detected = True
        row.by = " then ".join(d[1] for d in detections)
        row.reason = "; ".join(d[2] for d in detections)
        row.detect_ms = (detections[0][0] - t_fault) / 1e6
    elif row.counted:
        row.detected = True
        row.by = "controller (counted)"
        row.reason = ", ".join(f"{k_}: {v}" for k_, v in sorted(row.counted.items()))

    # Torque off of every drive.
    t_off: int | None = None
    wc = wire_cycles(prec, layout, "plant") if plant_tx else None
    g_f = 0
    if wc is not None and wc.n_groups:
        g_f = max(0, int(np.searchsorted(wc.sync_mono_ns, t_fault, side="right")) - 1)
        for g in range(g_f, wc.n_groups):
            sw_off = all(state_from_statusword(int(s)) != State.OPERATION_ENABLED
                         for s in wc.statusword[g])
            if wc.feedback_complete[g] and sw_off and not np.any(wc.torque_actual_permille[g]):
                t_off, row.off_cycles, row.off_source = int(wc.sync_mono_ns[g]), g - g_f, "TPDO"
                break
    if len(emcy) == len(nodes):
        t_all = max(t for t, _ in emcy.values())
        if t_off is None or t_all < t_off:
            t_off, row.off_source = t_all, "EMCY"
            row.off_cycles = 0 if wc is None else int(np.sum(
                (wc.sync_mono_ns > wc.sync_mono_ns[g_f]) & (wc.sync_mono_ns <= t_all)))
    if killed == "kill_plant":
        # The drives died with the plant; what the controller can do is command quick stop.
        t_qs = _quick_stop_sent(ctrl_tx, layout, t_fault)
        if t_qs is not None:
            t_off, row.off_source, row.off_cycles = t_qs, "quick stop sent", 0
    if t_off is not None:
        row.off_ms = (t_off - t_fault) / 1e6
    _judge(row, returncode)
    return row


def _judge(row: Row, returncode: int) -> None:
    c = row.case
    why: list[str] = []
    if not row.recordings_ok:
        why.append("recording not readable to the end")
    if row.frames_lost is None or row.frames_lost > 0 or not row.in_order:
        why.append(f"{row.frames_lost} frame(s) lost before the fault")
    if c.expect == "tolerated":
        if returncode != 0:
            why.append(f"expected a completed run, exit {returncode}")
        if row.bit_exact is not True:
            why.append("the commands differ from the clean run's" if row.bit_exact is False
                       else "no clean run to compare with")
        if not row.detected and row.bit_exact:
            row.by = "harmless"
            row.reason = "not detected; no effect: commands bit-exact with the clean run"
    elif not row.detected:
        why.append("not detected")
    if c.expect == "tolerated":
        pass
    else:
        if returncode == 0:
            why.append("run completed (exit 0) instead of a safe stop")
        if row.off_ms is None:
            why.append("torque never off on every drive")
        elif c.limit_unit == "cycles":
            if row.off_cycles is None or row.off_cycles > c.limit + GRACE_PERIODS:
                why.append(f"torque off after {row.off_cycles} cycles > {c.limit:g} + {GRACE_PERIODS}")
        else:
            # A frozen plant cannot switch torque off while frozen: the controller's quick
            # stop must go out in time, and the plant must apply it within 3 SYNC groups.
            t = row.detect_ms if c.process_fault == "stop_plant" else row.off_ms
            if t is None or t > c.limit + GRACE_PERIODS * PERIOD_MS:
                why.append(f"{'detected' if c.process_fault == 'stop_plant' else 'torque off'} "
                           f"after {t} ms > {c.limit:g} + {GRACE_PERIODS * PERIOD_MS:g} ms")
            if c.process_fault == "stop_plant" and (row.off_cycles is None
                                                     or row.off_cycles > GRACE_PERIODS):
                why.append(f"plant off {row.off_cycles} cycles after resuming")
    row.meets = not why
    row.why_not = "; ".join(why)


def _commands(out: Path, layout: str) -> np.ndarray:
    rec = open_recording(out / "controller.mcap")
    return control_view(wire_cycles(rec, load_layout(layout, check=False), "controller")).cmd_torque_permille


def clean_commands(out_root: Path, layout: str) -> np.ndarray:
    """The torque commands of a fault-free run (same scenario, seed, layout): what a
    tolerated fault must reproduce bit for bit. Cached in `out_root/clean_<layout>`."""
    out = out_root / f"clean_{layout}"
    if not (out / "controller.mcap").is_file():
        out.mkdir(parents=True, exist_ok=True)
        case = FaultCase("clean", "no fault", layout=layout,
                         extra_argv=("--feedback-timeout", "5.0"))
        rc, msg = run_bus_fault(case, out)
        if rc != 0:
            raise HilError(f"the clean reference run failed: {msg}")
    return _commands(out, layout)


def run_case(case: FaultCase, out_root: Path) -> Row:
    """Run one fault, once. A run that stops before its fault (a watchdog's false trip)
    is a failing row, not a run to repeat: a false trip is a defect to fix."""
    out = out_root / case.name
    t0 = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    if case.process_fault is None:
        rc, msg = run_bus_fault(case, out)
        row = analyse(case, out, rc, msg)
    else:
        try:
            rc, msg, t_sig, return_s, orphans = run_process_fault(case, out)
        except FaultNotInjected as exc:
            row = Row(case, spurious=True, why_not="false trip: the run ended before the fault "
                      "was injected: " + str(exc).replace("\n", " ")[:300])
            row.wall_s = time.monotonic() - t0
            return row
        row = analyse(case, out, rc, msg, t_sig)
        row.return_s, row.orphans = return_s, orphans
        if orphans:
            row.meets = False
            row.why_not = "; ".join(w for w in (row.why_not, f"{orphans} children left running") if w)
        if return_s is not None and case.process_fault.startswith("kill") and return_s > RETURN_GOAL_S:
            row.meets = False
            row.why_not = "; ".join(w for w in (row.why_not, f"hil run returned {return_s:.1f} s "
                                                f"after the child's death (goal {RETURN_GOAL_S:g} s)") if w)
    if case.expect == "tolerated" and row.returncode == 0:
        ref = clean_commands(out_root, case.layout)
        got = _commands(out, case.layout)
        row.bit_exact = ref.shape == got.shape and bool(np.array_equal(ref, got))
        _judge(row, row.returncode or 0)
    row.wall_s = time.monotonic() - t0
    return row


# --- report -----------------------------------------------------------------------------

def _fmt(v: float | int | None, nd: int = 1) -> str:
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def _cell(text: str, n: int = 110) -> str:
    t = text.replace("|", "/").replace("\n", " ")
    return t if len(t) <= n else t[:n - 3] + "..."


def markdown_table(rows: Sequence[Row]) -> str:
    head = ("| fault | transport | detected (by) | reason | limit | fault cycle | torque off: "
            "SYNC groups / ms | frames lost before fault | recordings | hil run returned / "
            "orphans | exit | outcome | goal |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        c = r.case
        if c.expect == "tolerated":
            off = "- (run completes)"
        else:
            off = f"{_fmt(r.off_cycles)} / {_fmt(r.off_ms)}"
            if r.off_source:
                off += f" ({r.off_source})"
            if c.process_fault == "stop_plant" and r.detect_ms is not None:
                off += f"; detected {r.detect_ms:.1f} ms"
        det = ("yes" if r.detected else ("no (harmless)" if r.by == "harmless" else "**no**")) \
            + (f" ({r.by})" if r.detected else "")
        lost = f"{_fmt(r.frames_lost)} of {r.frames_before_fault}" + ("" if r.in_order else
                                                                        " (out of order)")
        outcome = "tolerated" if (c.expect == "tolerated" and r.returncode == 0) else r.message
        label = c.label + (f" *[tuned: {c.tuned}]*" if c.tuned else " *[defaults]*")
        sup = "-" if r.return_s is None else f"{r.return_s:.2f} s / {r.orphans}"
        lines.append(
            f"| {label} | {c.transport} | {det} | {_cell(r.reason)} | {c.limit_text} | "
            f"{_fmt(r.fault_cycle)} | {off} | {lost} | {'readable' if r.recordings_ok else '**no**'}"
            f" | {sup} | {r.returncode} | {_cell(outcome, 90)} | "
            f"{'yes' if r.meets else '**no**: ' + r.why_not} |")
    return "\n".join(lines)


def machine() -> str:
    from hil.bench import cpu_model

    cpu = cpu_model()
    return (f"{platform.node() or 'host'}: {os.cpu_count()} CPU(s) {cpu}, Linux "
            f"{platform.release()}, Python {platform.python_version()}")


# --- soak --------------------------------------------------------------------------------

@dataclass(frozen=True)
class SoakResult:
    minutes: float
    returncode: int
    message: str
    cycles: int
    overruns: int
    missing_feedback_cycles: int
    jitter_p99_us: float | None
    controller_peak_rss_mib: float
    controller_rss_growth_kib_min: float
    plant_peak_rss_mib: float
    plant_rss_growth_kib_min: float
    frames_ctrl_to_plant: int
    lost_ctrl_to_plant: int
    frames_plant_to_ctrl: int
    lost_plant_to_ctrl: int
    recordings_ok: bool
    faults_injected: dict[str, int] = field(default_factory=dict)  # kind -> count
    stop_reason: str = ""  # the safe stop's reason ("" when the soak completed)
    verdict: str = ""  # whether the plan's faults were tolerated or ended in a safe stop
    ok: bool = False

    def markdown(self) -> str:
        rows = [("duration", f"{self.minutes:g} min at 1 kHz, real-time mode, Zenoh, two processes"),
                ("outcome", f"exit {self.returncode}: {self.message}"),
                ("control cycles", str(self.cycles)),
                ("overruns", str(self.overruns)),
                ("cycles with late / missing feedback", str(self.missing_feedback_cycles)),
                ("wake-up jitter p99", f"{_fmt(self.jitter_p99_us)} us"),
                ("controller peak RSS / growth", f"{self.controller_peak_rss_mib} MiB / "
                                                 f"{self.controller_rss_growth_kib_min} KiB/min"),
                ("plant peak RSS / growth", f"{self.plant_peak_rss_mib} MiB / "
                                            f"{self.plant_rss_growth_kib_min} KiB/min"),
                ("frames controller -> plant (lost)", f"{self.frames_ctrl_to_plant} "
                                                      f"({self.lost_ctrl_to_plant})"),
                ("frames plant -> controller (lost)", f"{self.frames_plant_to_ctrl} "
                                                      f"({self.lost_plant_to_ctrl})"),
                ("recordings finished", "yes" if self.recordings_ok else "no"),
                ("surface", "plane_4_1's first segment only: 1000 N/m (`" + " ".join(SOAK_SURFACE[1::2]) + "`)"),
                ("fault plan", SOAK_PLAN_TEXT),
                ("faults injected", ", ".join(f"{k} {v}" for k, v in self.faults_injected.items())
                 or "none"),
                ("verdict", f"{'ok' if self.ok else '**not ok**'}: {self.verdict}")]
        return "| | |\n|---|---|\n" + "\n".join(f"| {a} | {b} |" for a, b in rows)


def _channel_counts(path: Path) -> dict[tuple[str, str], int]:
    """Frames per (process, direction) from a finished MCAP's statistics (no decoding)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise RecordingError(f"{path}: no summary statistics (unfinished file?)")
    out: Counter[tuple[str, str]] = Counter()
    for cid, ch in summary.channels.items():
        if ch.topic.startswith("/can/"):
            out[(ch.metadata.get("process", ""), ch.metadata.get("direction", ""))] += \
                summary.statistics.channel_message_counts.get(cid, 0)
    return dict(out)


# The soak's faults, at low rates, towards the master: dropped feedback (a real-time cycle
# without complete feedback, tolerated up to the watchdog's cycles) and corrupted F/T
# frames (a force glitch: tolerated, or a safe stop on the force limit).
SOAK_PLAN = """[faults]
seed = 11

[[faults.rule]]
kind = "drop"
process = "controller"
direction = "rx"
match = [[0x180, 0x780]]
rate = 0.0001

[[faults.rule]]
kind = "corrupt"
process = "controller"
direction = "rx"
ids = [0x25, 0x26]
rate = 0.00001
"""
SOAK_PLAN_TEXT = ("controller rx: drop TPDOs at rate 1e-4, corrupt one byte of F/T frames at "
                  "rate 1e-5 (seed 11)")


# What each fault kind of SOAK_PLAN can stop a run with: a dropped TPDO only the watchdog
# of missed cycles; a corrupted F/T byte a force glitch (the force limit, the torque-rate
# limit the law's reaction runs into, a malformed or out-of-sequence sensor frame). Any
# other stop (a drive's EMCY, a heartbeat fault) is not the plan's doing: the verdict is then
# "not ok", whatever came before it.
SOAK_EXPLAINS = {
    "drop": re.compile(r"feedback incomplete"),
    "corrupt": re.compile(r"contact force|torque rate|malformed frame 0x02[56]|F/T|sample counter"),
}


def _explained(stop_reason: str, kinds: Counter[str]) -> bool:
    """Whether a soak's safe stop is what one of the injected fault kinds leads to."""
    return any(kind in SOAK_EXPLAINS and SOAK_EXPLAINS[kind].search(stop_reason)
               for kind in kinds)


SOAK_SURFACE = ("--set", "environment.stiffness_n_m=[1000.0]", "--set", "environment.stiffness_switch_s=[]")


def soak(minutes: float, out: Path, watchdog_cycles: int = 50) -> SoakResult:
    """One real-time 1 kHz run over Zenoh for `minutes` with `SOAK_PLAN`; bounded by
    `hil run --timeout`. Judged: completed with every fault tolerated, or a safe stop after
    the first fault that an injected fault kind explains (`SOAK_EXPLAINS`); nothing lost controller -> plant; plant -> controller loses only the
    dropped frames; both recordings finished."""
    duration_s = minutes * 60.0
    out.mkdir(parents=True, exist_ok=True)
    plan = out / "soak_faults.toml"
    plan.write_text(SOAK_PLAN)
    argv = [sys.executable, "-m", "hil.cli", "run", SCENARIO, "--transport", "zenoh",
            "--mode", "realtime", "--set", f"scenario.duration_s={duration_s}",
            # One surface, the scenario's first (1000 N/m), for the whole soak: its later
            # 5000-7000 N/m segments need the zero-delay timing, and real time adds a period
            # and more (a soak run stopped on the 200 N force limit at 7.9 s, in the 7000 N/m
            # segment); the soak is about faults, memory and frames, not that law's margin.
            *SOAK_SURFACE,
            "--watchdog-cycles", str(watchdog_cycles), "--out", str(out), "--faults", str(plan),
            # After a safe stop the plant must end by itself (and finish its MCAP) before
            # `hil run` gives up waiting for it (10 s) and terminates it.
            "--idle-timeout", "3.0",
            "--timeout", str(120 + 1.5 * duration_s)]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True,
                       timeout=180 + 1.5 * duration_s)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "RuntimeWarning" not in ln]
    summary: dict[str, Any] = {}
    if (out / "summary.json").is_file():
        summary = json.loads((out / "summary.json").read_text())
    if (out / "plant_summary.json").is_file():
        summary.update(json.loads((out / "plant_summary.json").read_text()))
    ok = True
    counts: dict[tuple[str, str], int] = {}
    for name in ("controller", "plant"):
        try:
            rec = open_recording(out / f"{name}.mcap", verify=True)  # every chunk checked
            ok &= rec.report.complete
            if rec.report.complete:
                counts.update(_channel_counts(out / f"{name}.mcap"))
            else:  # no statistics in an unfinished file: count the frames one by one
                for f in rec.iter_frames():
                    counts[(f.process, f.direction)] = counts.get((f.process, f.direction), 0) + 1
        except RecordingError:
            ok = False
    c_tx, p_rx = counts.get(("controller", "tx"), 0), counts.get(("plant", "rx"), 0)
    p_tx, c_rx = counts.get(("plant", "tx"), 0), counts.get(("controller", "rx"), 0)
    kinds: Counter[str] = Counter()
    t_first_fault: int | None = None
    stop_reason, t_stop = "", None
    try:
        crec = open_recording(out / "controller.mcap")
        for e in crec.events():
            if e.kind == "fault_injected":
                m = re.search(r"cycle \d+: (\w+)", e.message)
                kinds[m.group(1) if m else "?"] += 1
                t_first_fault = e.mono_ns if t_first_fault is None else t_first_fault
            elif e.kind == "safe_stop" and not stop_reason:
                stop_reason, t_stop = e.message, e.mono_ns
    except RecordingError:
        ok = False
    # Frames the plan dropped never reach the controller's recording (RecordedBus is outside
    # FaultyBus); the boot-up / last heartbeats go out while nobody listens (tens of frames).
    slack = max(100, p_tx // 1000)
    # After a safe stop the plant ends on the NMT stop: the controller's last frames (the
    # NMT stop's repeat, a final command) may find nobody listening.
    end_slack = 0 if r.returncode == 0 else 8
    lost_ok = 0 <= c_tx - p_rx <= end_slack and 0 <= (p_tx - c_rx) - kinds.get("drop", 0) <= slack
    if r.returncode == 0:
        verdict, good = "completed: every injected fault tolerated", True
    elif r.returncode == 3 and t_stop is not None and t_first_fault is not None \
            and t_stop >= t_first_fault and _explained(stop_reason, kinds):
        verdict, good = f"safe stop explained by the injected faults: {stop_reason}", True
    elif r.returncode == 3 and t_stop is not None:
        verdict, good = (f"safe stop that the plan's faults ({', '.join(sorted(kinds)) or 'none'}) "
                         f"do not explain: {stop_reason}"), False
    else:
        verdict, good = f"exit {r.returncode} without a fault to explain it: {stop_reason}", False
    if not lost_ok:
        verdict += (f"; frames lost beyond the plan's drops (controller -> plant {c_tx - p_rx}, "
                    f"plant -> controller {p_tx - c_rx} with {kinds.get('drop', 0)} dropped)")
    return SoakResult(
        minutes=minutes, returncode=r.returncode,
        message="completed" if r.returncode == 0 else (lines[-1] if lines else ""),
        cycles=int(summary.get("cycles", 0)), overruns=int(summary.get("overruns", 0)),
        missing_feedback_cycles=int(summary.get("missing_feedback_cycles", 0)),
        jitter_p99_us=summary.get("jitter_p99_us"),
        controller_peak_rss_mib=float(summary.get("controller_peak_rss_mib", 0.0)),
        controller_rss_growth_kib_min=float(summary.get("controller_rss_growth_kib_min", 0.0)),
        plant_peak_rss_mib=float(summary.get("plant_peak_rss_mib", 0.0)),
        plant_rss_growth_kib_min=float(summary.get("plant_rss_growth_kib_min", 0.0)),
        frames_ctrl_to_plant=c_tx, lost_ctrl_to_plant=c_tx - p_rx,
        frames_plant_to_ctrl=p_tx, lost_plant_to_ctrl=p_tx - c_rx, recordings_ok=ok,
        faults_injected=dict(kinds), stop_reason=stop_reason, verdict=verdict,
        ok=good and lost_ok and ok)


# --- strangers ------------------------------------------------------------------------------

@dataclass(frozen=True)
class StrangerResult:
    sent: int  # FD command frames the stranger published (+1000 per-mille on every joint)
    applied: int  # of them in the plant's recording (what reached the drives)
    returncode: int
    message: str
    event: str  # the plant's stranger_frames event

    def markdown(self) -> str:
        return ("| stranger | frames sent | frames applied by the drives | exit | outcome | event |\n"
                "|---|---|---|---|---|---|\n"
                f"| a local process on the run's TCP endpoint and key (`--endpoint tcp/...`) | "
                f"{self.sent} | {self.applied} | {self.returncode} | {_cell(self.message, 120)} | "
                f"{_cell(self.event, 120)} |")


def stranger_injection(out: Path) -> StrangerResult:
    """`hil run` over TCP loopback, and a stranger that connects and publishes FD command
    frames at +1000 per-mille on the run's key (the issue's probe)."""
    import zenoh

    from hil.transport.zenoh_bus import ZenohBus
    from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint, zenoh_config

    ep = tcp_endpoint(free_tcp_port())
    prefix = f"hil/can/stranger{time.monotonic_ns()}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "controller.log").unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", SCENARIO, "--out", str(out),
                             "--set", "scenario.duration_s=4", "--endpoint", ep,
                             "--key-prefix", prefix],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sent = 0
    try:
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end and proc.poll() is None:
            if _progress(out / "controller.log")[0] > 0:
                break
            time.sleep(0.05)
        session = zenoh.open(zenoh_config(connect=[ep]))
        bus = ZenohBus(channel="can0", session=session, key_prefix=prefix, fd=True)
        try:
            time.sleep(0.3)
            for _ in range(20):
                if proc.poll() is not None:
                    break
                bus.send(pdo.encode_fd_command([(0x0F, 1000)] * 6))
                sent += 1
                time.sleep(0.01)
        finally:
            bus.shutdown()
            session.close()
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    prec = open_recording(out / "plant.mcap")
    applied = sum(1 for f in prec.iter_frames(process="plant") if f.direction == "rx"
                  and f.msg.arbitration_id == pdo.FD_COMMAND_ID and bytes(f.msg.data[2:4]) == b"\xe8\x03")
    ev = next((e.message for e in prec.events() if e.kind == "stranger_frames"), "none")
    lines = [ln for ln in err.splitlines() if ln.startswith("hil run:")]
    return StrangerResult(sent, applied, proc.returncode, lines[-1] if lines else "", ev)


# --- document -----------------------------------------------------------------------------

def write_doc(path: Path, rows: Sequence[Row], soak_result: SoakResult | None, quick: bool,
              feedback_timeout_s: float = FEEDBACK_TIMEOUT_S,
              stranger: StrangerResult | None = None) -> None:
    n_ok = sum(r.meets for r in rows)
    failing = [r for r in rows if not r.meets]
    parts = [
        "# Reliability: faults injected, detection, time to torque off, frames lost",
        "",
        "Written by `python tools/reliability.py` (" + ("`--quick` subset" if quick else
                                                         "full list") + f"), on {machine()}.",
        "The CI-sized subset runs in `tests/test_reliability.py`. File paths in messages: OUT is "
        "the run's `--out` folder.",
        "",
        f"**Goal:** {GOAL}.",
        "",
        f"**Result:** {n_ok} of {len(rows)} faults meet the goal"
        + ("." if not failing else "; not met: " + ", ".join(r.case.name for r in failing) + "."),
        "",
        "## How each row is measured",
        f"- Scenario `{SCENARIO}`, IFTC, lock-step, period {PERIOD_MS:g} ms; bus faults "
        f"run {DURATION_S} s with the fault at FaultyBus cycle {FAULT_CYCLE} (cycles count "
        "every SYNC, the enable phase included) over the in-process virtual transport, "
        f"seed {SEED} (the corrupt row's seed is chosen so the XOR hits the position's most "
        "significant bytes). Process faults run `hil run` over Zenoh (two processes, "
        "loopback) for 3 s and signal the node at 40 % of the run; SIGSTOP lasts 0.5 s.",
        "- Process-fault rows run `hil run` with its shipped defaults (*[defaults]*); rows "
        "marked *[tuned: ...]* add the watchdog they test (off by default). The bus-fault rows "
        "run both nodes in the harness's process, given the two-process defaults and, as "
        "`hil run` gives its nodes, SCHED_FIFO 1 when permitted.",
        f"- Watchdogs: `--feedback-timeout {feedback_timeout_s:g}` (lock-step feedback), "
        f"master heartbeat {HEARTBEAT_MS} ms with 0x1016 consumer time "
        f"{CONSUMER_HEARTBEAT_MS} ms, `--sync-timeout-ms {SYNC_TIMEOUT_MS}` (SYNC row), "
        f"`--rpdo-timeout-syncs {RPDO_TIMEOUT_SYNCS}` (RPDO row, layout classical_3bus: the "
        "FD layout has no separate RPDO).",
        "- *Fault time*: the first `fault_injected` event in either MCAP, or the harness's "
        "monotonic clock at the signal (all processes share CLOCK_MONOTONIC).",
        "- *Detected (by)*: a drive's non-zero EMCY in the plant's recording and/or the "
        "controller's `safe_stop` event, in the order they happened; for counted faults the "
        "controller's `unexpected_frame` / `duplicate_frame` events.",
        "- *Torque off*: the first SYNC group of the plant's recording (`hil.analysis.wirelog`) in "
        "which every drive reports torque actual 0 and a state other than OPERATION ENABLED "
        "(TPDO), or the moment every drive has sent its fault EMCY (a faulted drive drops "
        "torque at once), whichever is first; in SYNC groups after the fault's group and in "
        "ms of wall time. A killed plant has no drives left: the row gives the time the "
        "controller's quick stop to every drive went out. A frozen plant applies the quick "
        "stop only when it runs again: the row gives the controller's detection time and "
        "the SYNC groups the plant needs after resuming.",
        f"- *Goal check*: limit in SYNCs: off within limit + {GRACE_PERIODS} groups; limit "
        f"in ms: off within limit + {GRACE_PERIODS} periods ({GRACE_PERIODS * PERIOD_MS:g} "
        "ms) of wall time.",
        "- *Frames lost before the fault*: every frame one process sent before the SYNC that "
        "opened the cycle before the fault must be in the other process's recording, in "
        "the same order (both directions, per bus); for a killed process, up to 2 ms before "
        "the last frame its file holds (its last unshipped batch, at most 20 ms, is not "
        "written: docs/recording.md). *Recordings*: both open with "
        "`hil.recording.reader.open_recording`; a survivor's file is finished, a killed "
        "process's file is readable to its last byte (only the footer missing).",
        "",
        "## Faults",
        markdown_table(rows),
        "",
    ]
    if failing:
        parts += ["### Rows that miss the goal", ""]
        parts += [f"- `{r.case.name}`: {r.why_not}. Outcome: {r.message or '-'}" for r in failing]
        parts.append("")
    parts += ["## Supervisor", "",
              "The process-fault rows also measure `hil run` itself: *hil run returned* is the "
              "time from the signal to its return (for a killed child: the goal is "
              f"{RETURN_GOAL_S:g} s), *orphans* the children of `hil run` still running after "
              "it returned (read from /proc before the signal). The SIGTERM row signals `hil "
              "run`: it stops the controller (safe stop: quick stop, torque off, NMT stop), the "
              "plant ends on the NMT stop, exit 143. A SIGKILL of `hil run` is covered by "
              "`tests/test_supervisor.py` (PR_SET_PDEATHSIG: no child outlives it).", ""]
    if stranger is not None:
        parts += ["## Strangers", "", stranger.markdown(), "",
                  "The sender lock (docs/security.md) refuses every frame from a sender other "
                  "than the run's peer; the plant's recording holds every frame it received.", ""]
    parts += ["## Soak", ""]
    if soak_result is not None:
        parts += [f"One soak (`python tools/reliability.py --soak {soak_result.minutes:g}`):",
                  "", soak_result.markdown(), ""]
        if soak_result.returncode != 0 and soak_result.faults_injected:
            injected = ", ".join(f"{k} {v}" for k, v in sorted(soak_result.faults_injected.items()))
            parts += [f"The soak did not run its full {soak_result.minutes:g} min (exit "
                      f"{soak_result.returncode}): it stopped safely at cycle "
                      f"{soak_result.cycles} after the plan had injected {injected}; the stop: "
                      f"{soak_result.stop_reason or soak_result.message}. The counts above are of "
                      "the part that ran.", ""]
        elif soak_result.returncode != 0:
            parts += [f"The soak did not complete (exit {soak_result.returncode}) and stopped "
                      "before the plan injected any fault: "
                      f"{soak_result.stop_reason or soak_result.message}.", ""]
    parts += ["The long soak (`python tools/reliability.py --soak 10`, 10 minutes at 1 kHz with "
              f"the fault plan: {SOAK_PLAN_TEXT}) runs outside CI; `tests/test_reliability.py` "
              "has a 30 s one (marker `slow`). Its verdict: completed with every fault "
              "tolerated, or a safe stop after the first fault that an injected fault kind "
              "explains (a drop: the missed-cycle watchdog; a corrupt F/T byte: a force, "
              "torque-rate or sensor-frame stop); nothing lost controller -> "
              "plant, plant -> controller only the dropped frames. Memory "
              "growth is the least-squares slope of each process's RSS after a 1 s warm-up "
              "(`hil.procstats`); frames lost compare the frame counts of the controller's and "
              "the plant's recordings, both directions.", ""]
    path.write_text("\n".join(parts))


def _print_rows(rows: Sequence[Row]) -> None:
    print(markdown_table(rows))
    print(f"\n{sum(r.meets for r in rows)} of {len(rows)} rows meet the goal")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a subset of the faults")
    ap.add_argument("--only", default=None, help="comma-separated fault names")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "reliability",
                    help="output folder of the runs' recordings")
    ap.add_argument("--doc", type=Path, default=None,
                    help="write the markdown report here (e.g. docs/reliability.md)")
    ap.add_argument("--soak", type=float, default=None, metavar="MINUTES", nargs="?", const=10.0,
                    help="run one real-time 1 kHz soak of this many minutes (default 10) instead")
    ap.add_argument("--feedback-timeout", type=float, default=FEEDBACK_TIMEOUT_S,
                    help=f"lock-step feedback watchdog of every run, s (default {FEEDBACK_TIMEOUT_S})")
    ap.add_argument("--soak-doc", type=float, default=None, metavar="MINUTES",
                    help="with --doc: also run a soak of this many minutes for the document")
    args = ap.parse_args(argv)
    logging_quiet()
    from hil.apps.run import NODE_FIFO_PRIORITY, fifo_allowed

    if fifo_allowed(NODE_FIFO_PRIORITY):
        # The bus-fault rows run both nodes in this process: schedule it as `hil run`
        # schedules its node processes (SCHED_FIFO 1), or the short watchdogs trip on a
        # machine shared with other programs.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(NODE_FIFO_PRIORITY))
    if args.soak is not None:
        res = soak(args.soak, args.out / "soak")
        print(res.markdown())
        (args.out / "soak.json").write_text(json.dumps(dataclasses.asdict(res), indent=1))
        return 0 if res.ok else 1
    cases = fault_cases(args.feedback_timeout)
    if args.only:
        names = set(args.only.split(","))
        cases = [c for c in cases if c.name in names]
    elif args.quick:
        cases = [c for c in cases if c.quick]
    rows: list[Row] = []
    for case in cases:
        row = run_case(case, args.out)
        print(f"{case.name}: {'ok' if row.meets else 'MISSES: ' + row.why_not} "
              f"({row.wall_s:.1f} s)", file=sys.stderr, flush=True)
        rows.append(row)
    _print_rows(rows)
    soak_result = None
    if args.doc is not None:
        if args.soak_doc:
            soak_result = soak(args.soak_doc, args.out / "soak")
        stranger = stranger_injection(args.out / "stranger")
        print(stranger.markdown())
        write_doc(args.doc, rows, soak_result, args.quick, args.feedback_timeout, stranger)
        # Messages quote files of the run's --out folder: the document names it OUT, not the
        # folder of whoever generated it.
        text = args.doc.read_text()
        for root in {str(args.out.resolve()), str(args.out)}:
            text = text.replace(root + "/", "OUT/")
        args.doc.write_text(text)
    return 0 if all(r.meets for r in rows) else 1


def logging_quiet() -> None:
    import logging

    # A safe stop logs an error by design; the table reports it.
    logging.basicConfig(level=logging.CRITICAL)


if __name__ == "__main__":
    sys.exit(main())
