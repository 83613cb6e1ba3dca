"""Replay of a recording: closed-loop regression check against a controller, and frame playback.

Check (`hil replay --check`): the feedback each control cycle got is taken from the
recorded frames (`hil.analysis.wirelog.control_view`: wire integers per cycle, aligned with the
control cycles), decoded exactly as the controller process decodes it
(`hil.control.step.ControlStep`, the step the controller process runs, with the
backward-difference velocity on layouts without a velocity TPDO), and fed to a freshly
built controller: the one control loop over the recording as its hardware. Its
commands, encoded to per-mille, are compared with the commands the recording shows on
the wire; where the recording also has the control law's float output (joint_state
effort) that is compared too, bit for bit. A controller of this version on a lock-step
recording of this version reproduces both exactly; anything else gives a `CommandDiff`
naming the first divergent cycle, the joints, the magnitudes and how many cycles differ.
A real-time recording with missed cycles (feedback incomplete at the next deadline: no
step, the command held) is replayed with those cycles missed too: the recording's
hardware reports them missed, so the replayed law sees the same gaps in time.

Playback (`hil replay --onto`): the recorded frames of chosen IDs, buses and directions are
sent onto any python-can bus at the recorded pace (monotonic application time, scaled by
`speed`) or stepped (as fast as the bus takes them), like can-utils' canplayer. It always
ends: at the last frame, after `max_frames`, or after `max_s` seconds.
"""

from __future__ import annotations

__all__ = ["CommandDiff", "RecordedFeedback", "ReplayedCommands", "compare_commands", "format_diff",
           "missed_cycles", "play_frames", "replay_commands", "select_frames", "velocity_from_position"]

import time
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass

import can
import numpy as np

from hil.analysis.wirelog import ControlView
from hil.control.gc_pause import GcPause
from hil.control.loop import ControlLoop, LockStep
from hil.control.step import ControlStep, StepOutput, velocity_from_position
from hil.errors import ConfigError
from hil.recording.reader import FrameRecord, Recording
from hil.recording.schemas import ControllerCycle
from hil.sensors import DriveFeedback, SensorSuite
from hil.types import ControllerLike

# ----------------------------------------------------------------------------- check


class RecordedFeedback:
    """A recording as `hil.control.hardware.Hardware`: cycle k's feedback is the recorded
    wire integers of cycle k, or None for a cycle in `missed` (the controller missed it);
    commands are not sent anywhere (`ReplayedCommands` keeps them)."""

    def __init__(self, view: ControlView, missed: Collection[int] = ()) -> None:
        self.view = view
        self.missed = frozenset(missed)
        self._k = 0

    def _feedback(self, k: int) -> DriveFeedback:
        v = self.view
        return DriveFeedback(v.position_counts[k].copy(), v.velocity_counts_s[k].copy(),
                             v.torque_actual_permille[k].copy(), v.ft_counts[k].copy())

    def start(self) -> DriveFeedback:
        self._k = 0
        return self._feedback(0)

    def read(self, deadline_ns: int) -> DriveFeedback | None:
        self._k += 1
        if self._k in self.missed:
            return None
        return self._feedback(self._k) if self._k < self.view.n_cycles else None

    def write(self, command_wire: np.ndarray) -> None:
        return None  # a recording takes no commands

    def stop(self, reason: str | None) -> None:
        return None

    def missing(self) -> str:
        return f"the recording ends after {self.view.n_cycles} cycles"


class ReplayedCommands:
    """The replayed commands (per-mille) and control-law outputs (N.m), per cycle."""

    def __init__(self, n: int) -> None:
        self.wire = np.zeros((n, 6), np.int64)
        self.tau = np.zeros((n, 6), np.float64)

    def record(self, k: int, fb: DriveFeedback, out: StepOutput, cycle: ControllerCycle) -> None:
        self.wire[k] = out.cmd_wire
        self.tau[k] = out.u_nm

    def record_missed(self, k: int, cycle: ControllerCycle) -> None:
        """The held command (what went out with the next SYNC), the law's last output."""
        if k > 0:
            self.wire[k] = self.wire[k - 1]
            self.tau[k] = self.tau[k - 1]


def missed_cycles(rec: Recording, view: ControlView) -> frozenset[int]:
    """The control cycles the controller missed: its `/controller/cycle` records with
    feedback_complete_ns null; without such records (a plant's recording) the cycles whose
    recorded feedback is incomplete."""
    cycles = [c.cycle for c in rec.controller_cycles() if c.feedback_complete_ns is None]
    if cycles or any(True for _ in rec.controller_cycles()):
        return frozenset(k for k in cycles if 0 < k < view.n_cycles)
    return frozenset(int(k) for k in np.nonzero(~view.feedback_complete)[0] if k > 0)


def replay_commands(view: ControlView, sensors: SensorSuite, controller: ControllerLike,
                    period_ns: int, *, differentiate_position: bool,
                    progress: Callable[[int, int], None] | None = None,
                    missed: Collection[int] = ()) -> tuple[np.ndarray, np.ndarray]:
    """(per-mille commands (N, 6) int64, control-law output (N, 6) N.m) for the recorded
    feedback: the one control loop over the recording, lock-step, without safety limits;
    the cycles in `missed` are missed (no step, the command held) as the controller missed them."""
    n = view.n_cycles
    out = ReplayedCommands(n)
    if n == 0:
        return out.wire, out.tau
    step = ControlStep(controller, sensors, period_ns, velocity_from_position=differentiate_position,
                       label="replay cycle")
    ControlLoop(RecordedFeedback(view, missed), step, LockStep(period_ns, watchdog_cycles=n + 1),
                recorders=(out,),
                gc=GcPause(enabled=False), progress=progress, progress_every=500).run(n)
    return out.wire, out.tau


@dataclass(frozen=True)
class CommandDiff:
    """Recorded against replayed commands, per-mille on the wire (and N.m where recorded)."""

    n_cycles: int
    n_compared_nm: int  # cycles whose float output was compared (0 if none was recorded)
    first_cycle: int | None  # first cycle whose wire command differs
    first_joints: tuple[int, ...]  # 0-based joints that differ at first_cycle
    first_recorded: tuple[int, ...]  # the six per-mille values at first_cycle
    first_replayed: tuple[int, ...]
    cycles_differ: int  # cycles with any wire difference
    joints_ever: tuple[int, ...]  # joints that differ in any cycle
    max_abs_permille: tuple[int, ...]  # per joint, over the run
    first_cycle_nm: int | None  # first cycle whose float output differs at all
    max_abs_nm: tuple[float, ...]  # per joint
    cycles_differ_nm: int
    length_mismatch: tuple[int, int] | None  # (recorded, replayed) when they differ

    @property
    def identical(self) -> bool:
        return (self.first_cycle is None and self.first_cycle_nm is None
                and self.length_mismatch is None)


def compare_commands(recorded_wire: np.ndarray, replayed_wire: np.ndarray,
                     recorded_nm: np.ndarray | None = None,
                     replayed_nm: np.ndarray | None = None) -> CommandDiff:
    n = min(len(recorded_wire), len(replayed_wire))
    a = np.asarray(recorded_wire[:n], dtype=np.int64)
    b = np.asarray(replayed_wire[:n], dtype=np.int64)
    d = b - a
    rows = np.nonzero(np.any(d != 0, axis=1))[0]
    first = int(rows[0]) if rows.size else None
    first_j: tuple[int, ...] = ()
    rec_v: tuple[int, ...] = ()
    rep_v: tuple[int, ...] = ()
    if first is not None:
        first_j = tuple(int(j) for j in np.nonzero(d[first])[0])
        rec_v, rep_v = tuple(int(v) for v in a[first]), tuple(int(v) for v in b[first])
    max_pm = tuple(int(v) for v in (np.max(np.abs(d), axis=0) if n else np.zeros(6, np.int64)))
    first_nm: int | None = None
    max_nm: tuple[float, ...] = (0.0,) * 6
    differ_nm = 0
    n_nm = 0
    if recorded_nm is not None and replayed_nm is not None:
        n_nm = min(n, len(recorded_nm), len(replayed_nm))
        x = np.asarray(recorded_nm[:n_nm], dtype=np.float64)
        y = np.asarray(replayed_nm[:n_nm], dtype=np.float64)
        dn = np.abs(y - x)
        # Bit-exact: a NaN on either side (never recorded: JSON has none) counts as different.
        ne = ~(x == y)
        r = np.nonzero(np.any(ne, axis=1))[0]
        first_nm = int(r[0]) if r.size else None
        differ_nm = int(r.size)
        max_nm = tuple(float(v) for v in np.nanmax(np.where(ne, dn, 0.0), axis=0)) if n_nm else max_nm
    mism = None if len(recorded_wire) == len(replayed_wire) else (len(recorded_wire), len(replayed_wire))
    return CommandDiff(
        n_cycles=n, n_compared_nm=n_nm, first_cycle=first, first_joints=first_j,
        first_recorded=rec_v, first_replayed=rep_v, cycles_differ=int(rows.size),
        joints_ever=tuple(int(j) for j in np.nonzero(np.any(d != 0, axis=0))[0]),
        max_abs_permille=max_pm, first_cycle_nm=first_nm, max_abs_nm=max_nm,
        cycles_differ_nm=differ_nm, length_mismatch=mism)


def format_diff(diff: CommandDiff, *, period_s: float | None = None) -> str:
    """The readable verdict: one line if identical, else where and how much it differs."""
    if diff.identical:
        extra = f" and {diff.n_compared_nm} float outputs bit-identical" if diff.n_compared_nm else ""
        return f"replay check: identical: {diff.n_cycles} cycles of torque commands{extra}"
    lines = ["replay check: DIFFERENT"]
    if diff.length_mismatch is not None:
        lines.append(f"  cycle count: recorded {diff.length_mismatch[0]}, replayed {diff.length_mismatch[1]}")

    def at(k: int) -> str:
        return f"cycle {k}" + (f" (t = {k * period_s:.3f} s)" if period_s else "")

    if diff.first_cycle is not None:
        joints = ", ".join(f"joint {j + 1}" for j in diff.first_joints)
        lines.append(f"  first divergent {at(diff.first_cycle)}: {joints}")
        for j in diff.first_joints:
            r, p = diff.first_recorded[j], diff.first_replayed[j]
            lines.append(f"    joint {j + 1}: recorded {r:+d}, replayed {p:+d} per-mille ({p - r:+d})")
        lines.append(f"  {diff.cycles_differ} of {diff.n_cycles} cycles differ on the wire; joints "
                     + ", ".join(str(j + 1) for j in diff.joints_ever))
        lines.append("  max |difference| per joint [per-mille]: "
                     + " ".join(str(v) for v in diff.max_abs_permille))
    else:
        lines.append(f"  wire commands identical over {diff.n_cycles} cycles")
    if diff.first_cycle_nm is not None:
        lines.append(f"  control-law output (N.m) first differs at {at(diff.first_cycle_nm)}; "
                     f"{diff.cycles_differ_nm} of {diff.n_compared_nm} cycles differ; max |diff| per "
                     "joint [N.m]: " + " ".join(f"{v:.3g}" for v in diff.max_abs_nm))
    return "\n".join(lines)


# -------------------------------------------------------------------------- playback


@dataclass(frozen=True)
class IdFilter:
    """Inclusive CAN ID ranges; empty = every ID."""

    ranges: tuple[tuple[int, int], ...] = ()

    def __contains__(self, can_id: int) -> bool:
        return not self.ranges or any(lo <= can_id <= hi for lo, hi in self.ranges)


def parse_ids(text: str | None) -> IdFilter:
    """'0x181,0x182,0x200-0x27f,1793' -> IdFilter (hex with 0x, else decimal)."""
    if not text:
        return IdFilter()
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo_s, sep, hi_s = part.partition("-")
        try:
            lo = int(lo_s.strip(), 0)
            hi = int(hi_s.strip(), 0) if sep else lo
        except ValueError:
            raise ConfigError(f"--ids {text!r}: {part!r} is not an ID or range "
                              "(write 0x181, 385 or 0x180-0x1ff)") from None
        if not (0 <= lo <= hi <= 0x1FFFFFFF):
            raise ConfigError(f"--ids {text!r}: range {part!r} must be 0 <= low <= high <= 0x1FFFFFFF")
        out.append((lo, hi))
    return IdFilter(tuple(out))


def select_frames(rec: Recording, ids: IdFilter, *, buses: Iterable[str] | None = None,
                  direction: str | None = None, process: str | None = None) -> list[FrameRecord]:
    """Recorded frames matching the filters, in monotonic-time order (stable)."""
    bus_set = set(buses) if buses else None
    frames = [f for f in rec.iter_frames(direction=direction, process=process)
              if (bus_set is None or f.bus in bus_set) and f.msg.arbitration_id in ids]
    frames.sort(key=lambda f: f.mono_ns)
    return frames


@dataclass(frozen=True)
class PlayResult:
    sent: int
    skipped_error_frames: int
    recorded_span_s: float  # first to last selected frame, recorded
    wall_s: float  # how long the playback took
    max_lag_us: float  # paced: the latest a frame went out after its due time
    stopped_by: str  # "end", "max_frames", "max_s"


def outgoing(fr: FrameRecord) -> can.Message:
    m = fr.msg
    return can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                       is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame,
                       is_fd=m.is_fd, bitrate_switch=m.bitrate_switch,
                       error_state_indicator=m.error_state_indicator, dlc=m.dlc, data=m.data,
                       channel=None, check=False)


def play_frames(frames: Sequence[FrameRecord], bus: can.BusABC, *, speed: float = 1.0,
                stepped: bool = False, max_frames: int | None = None, max_s: float | None = None,
                send_timeout_s: float = 1.0, include_error_frames: bool = False,
                progress: Callable[[int, int], None] | None = None) -> PlayResult:
    """Send `frames` onto `bus` at the recorded pace / `speed`, or stepped (no pauses)."""
    if not stepped and not speed > 0.0:
        raise ConfigError(f"--speed {speed}: must be > 0 (or use --stepped)")
    t0_rec = frames[0].mono_ns if frames else 0
    span = (frames[-1].mono_ns - t0_rec) * 1e-9 if frames else 0.0
    start = time.monotonic_ns()
    stop_at = None if max_s is None else start + int(max_s * 1e9)
    sent = skipped = 0
    lag = 0
    stopped = "end"
    for i, fr in enumerate(frames):
        if max_frames is not None and sent >= max_frames:
            stopped = "max_frames"
            break
        if fr.msg.is_error_frame and not include_error_frames:
            skipped += 1
            continue
        now = time.monotonic_ns()
        if stop_at is not None and now >= stop_at:
            stopped = "max_s"
            break
        if not stepped:
            due = start + int((fr.mono_ns - t0_rec) / speed)
            if stop_at is not None and due > stop_at:
                stopped = "max_s"
                break
            if due > now:
                time.sleep((due - now) * 1e-9)
                now = time.monotonic_ns()
            lag = max(lag, now - due)
        bus.send(outgoing(fr), timeout=send_timeout_s)
        sent += 1
        if progress is not None and (i % 1000 == 0):
            progress(i + 1, len(frames))
    return PlayResult(sent, skipped, span, (time.monotonic_ns() - start) * 1e-9, lag * 1e-3, stopped)
