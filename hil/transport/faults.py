"""Seeded, reproducible fault injection on any python-can bus (`FaultyBus`, `FaultPlan`).

`FaultyBus(inner, plan, seed)` is a `can.BusABC` that wraps another bus (SocketCAN,
Zenoh, virtual, a bridge's side) and applies the plan's rules to the frames it sends
(`tx`) and receives (`rx`): drop (rate, bursts of N), delay by N cycles, duplicate,
reorder, corrupt payload bytes, wrong DLC, stray frames with foreign IDs, SYNC loss, a bus
going silent from cycle K or time T, and error frames (bus-off, controller, protocol).

A *cycle* is a SYNC seen by the wrapper in either direction (0x080, or the CAN FD command
frame that doubles as SYNC; `FaultPlan.sync_ids`): frames before the first SYNC are in
cycle 0, the n-th SYNC opens cycle n. Rules are active in `[start_cycle, start_cycle +
duration_cycles)` and, with `start_s`, from that many seconds after the wrapper was made
(on its `clock_ns`). Every rule and direction has its own `random.Random`, seeded from
(seed, rule index, direction) by string, so the same seed and the same frame sequence give
the same faults, in any process and with rules added after it.

Every injected fault is reported to `on_event(FaultEvent)` (cycle index, kind, direction,
CAN ID, details), so a node can record it in its MCAP as an Event. The callback runs on
the thread that sent or received the frame and must be quick (a Recorder call is).
Frames the wrapper injects (strays, error frames, released delayed frames) do not pass
through the rules again. A plan is a frozen dataclass loaded from a TOML table (see
`docs/faults.md`); an unknown or misplaced key raises `ConfigError` naming it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import can

from hil.config import bounds, build, convert, parse_toml, read_toml
from hil.errors import ConfigError
from hil.transport.batch import BatchBus, send_batch, wait_for_peer

log = logging.getLogger(__name__)

Direction = Literal["tx", "rx"]
KINDS = ("drop", "delay", "duplicate", "reorder", "corrupt", "wrong_dlc", "stray",
         "sync_loss", "silence", "error_frame")
DEFAULT_SYNC_IDS = (0x080, 0x110)  # SYNC and the CAN FD packed command frame
# python-can / SocketCAN error classes (linux/can/error.h), carried in arbitration_id.
ERROR_CLASSES = {"controller": 0x004, "protocol": 0x008, "ack": 0x020, "bus_off": 0x040,
                 "bus_error": 0x080, "restarted": 0x100}
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

# Fields every rule has, and those that only some kinds use (a TOML key of another kind
# is refused, so a typo like `burst` on `corrupt` cannot silently do nothing).
_COMMON = {"kind", "direction", "process", "ids", "match", "start_cycle", "duration_cycles",
           "start_s", "duration_s"}
_KIND_FIELDS: dict[str, set[str]] = {
    "drop": {"rate", "burst"},
    "sync_loss": {"rate", "burst"},
    "delay": {"rate", "cycles"},
    "duplicate": {"rate", "copies"},
    "reorder": {"rate"},
    "corrupt": {"rate", "n_bytes"},
    "wrong_dlc": {"rate", "dlc"},
    "stray": {"rate", "stray_ids", "count", "dlc", "extended"},
    "silence": set(),
    "error_frame": {"rate", "error"},
}


_ONE = {"scalar_fill": 1}  # `ids = 0x181` is the list [0x181]
_WINDOW_S = bounds(ge=0, why="seconds after the wrapper was made")
Process = Literal["plant", "controller", "both"]


@dataclass(frozen=True)
class FaultRule:
    """One fault. `rate`: probability per matching frame (per cycle for stray/error_frame).

    `process`: whose buses the rule is injected on when a run wraps them (`hil run`,
    `hil plant`, `hil control`: a plan must say, for each rule); None (the default, for a
    `FaultyBus` made by hand) applies it on whatever bus the plan wraps."""

    kind: str
    direction: Literal["tx", "rx", "both"] = "both"
    process: Process | None = None
    ids: tuple[int, ...] = field(default=(), metadata=_ONE)  # exact CAN IDs; with `match` empty too: every frame
    match: tuple[tuple[int, int], ...] = ()  # (can_id, mask) pairs, python-can semantics
    start_cycle: int = field(default=0, metadata=bounds(ge=0))
    duration_cycles: int | None = field(default=None, metadata=bounds(ge=0))  # None: until the end
    start_s: float | None = field(default=None, metadata=_WINDOW_S)  # also wait this long after the wrapper was made
    duration_s: float | None = field(default=None, metadata=_WINDOW_S)
    rate: float = field(default=1.0, metadata=bounds(ge=0, le=1, why="a probability"))
    burst: int = field(default=1, metadata=bounds(ge=1))  # drop / sync_loss: frames dropped per trigger
    cycles: int = field(default=1, metadata=bounds(ge=1))  # delay: SYNCs a frame is held for
    copies: int = field(default=1, metadata=bounds(ge=1))  # duplicate: extra copies
    n_bytes: int = field(default=1, metadata=bounds(ge=1))  # corrupt: payload bytes XORed with a random non-zero mask
    dlc: int | None = None  # wrong_dlc: the new length (None: random); stray: its length
    stray_ids: tuple[int, ...] = field(default=(), metadata=_ONE)
    count: int = field(default=1, metadata=bounds(ge=1))  # stray: frames per trigger
    extended: bool = False  # stray: 29-bit IDs
    error: str = "bus_off"  # error_frame: one of ERROR_CLASSES

    def __post_init__(self) -> None:
        w = f"fault rule {self.kind!r}"
        if self.kind not in KINDS:
            raise ConfigError(f"fault rule kind {self.kind!r}: choose one of {KINDS}")
        if self.direction not in ("tx", "rx", "both"):
            raise ConfigError(f"{w}: direction {self.direction!r} must be tx, rx or both")
        if self.process not in (None, "plant", "controller", "both"):
            raise ConfigError(f"{w}: process {self.process!r} must be plant, controller or both")
        if not 0.0 <= self.rate <= 1.0:
            raise ConfigError(f"{w}: rate {self.rate} must be a probability in 0..1")
        for name in ("burst", "cycles", "copies", "n_bytes", "count"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{w}: {name} = {getattr(self, name)} must be >= 1")
        if self.start_cycle < 0 or (self.duration_cycles is not None and self.duration_cycles < 0):
            raise ConfigError(f"{w}: start_cycle / duration_cycles must be >= 0")
        for name in ("start_s", "duration_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{w}: {name} = {v} must be finite and >= 0 seconds")
        if self.dlc is not None and self.dlc not in _FD_LENGTHS:
            raise ConfigError(f"{w}: dlc {self.dlc} is not a CAN length {_FD_LENGTHS}")
        if self.kind == "stray" and not self.stray_ids:
            raise ConfigError(f"{w}: stray_ids is empty; list the foreign IDs to inject")
        if self.error not in ERROR_CLASSES:
            raise ConfigError(f"{w}: error {self.error!r}: choose one of {sorted(ERROR_CLASSES)}")
        limit = 0x1FFFFFFF
        for i in (*self.ids, *self.stray_ids, *(m[0] for m in self.match)):
            if not 0 <= i <= limit:
                raise ConfigError(f"{w}: CAN ID 0x{i:X} outside 0..0x1FFFFFFF")

    def applies_to(self, direction: Direction) -> bool:
        return self.direction in ("both", direction)

    def injected_by(self, process: str | None) -> bool:
        """Whether a wrapper made for `process` (None: any) injects this rule."""
        return process is None or self.process in (None, "both", process)

    def matches(self, msg: can.Message) -> bool:
        if not self.ids and not self.match:
            return True
        can_id = msg.arbitration_id
        return can_id in self.ids or any(can_id & mask == cid & mask for cid, mask in self.match)

    def active(self, cycle: int, elapsed_ns: int) -> bool:
        if cycle < self.start_cycle:
            return False
        if self.duration_cycles is not None and cycle >= self.start_cycle + self.duration_cycles:
            return False
        if self.start_s is not None:
            start_ns = round(self.start_s * 1e9)
            if elapsed_ns < start_ns:
                return False
            if self.duration_s is not None and elapsed_ns >= start_ns + round(self.duration_s * 1e9):
                return False
        elif self.duration_s is not None and elapsed_ns >= round(self.duration_s * 1e9):
            return False
        return True


@dataclass(frozen=True)
class FaultPlan:
    """The faults of one run (TOML: `[faults]` with `[[faults.rule]]` entries)."""

    rules: tuple[FaultRule, ...] = ()
    seed: int = 0
    sync_ids: tuple[int, ...] = DEFAULT_SYNC_IDS

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], where: str = "faults") -> FaultPlan:
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where} must be a table ([{where}])")
        unknown = sorted(set(table) - {"rule", "seed", "sync_ids"})
        if unknown:
            raise ConfigError(f"{where}.{unknown[0]}: unknown key; a fault plan has seed, "
                              "sync_ids and [[rule]] entries")
        rules_raw = table.get("rule", [])
        if not isinstance(rules_raw, list):
            raise ConfigError(f"{where}.rule must be an array of tables ([[{where}.rule]])")
        rules = tuple(_rule_from_mapping(r, f"{where}.rule[{i}]") for i, r in enumerate(rules_raw))
        seed = convert(f"{where}.seed", table.get("seed", 0), int)
        sync_ids = convert(f"{where}.sync_ids", table.get("sync_ids", list(DEFAULT_SYNC_IDS)),
                           tuple[int, ...], scalar_fill=1)
        return cls(rules=rules, seed=seed, sync_ids=sync_ids)

    @classmethod
    def from_toml(cls, text_or_path: str | Path, table: str = "faults") -> FaultPlan:
        """Load from TOML text or a file; `table` is the dotted table holding the plan."""
        doc: Any = (read_toml(text_or_path, "fault plan") if isinstance(text_or_path, Path)
                    else parse_toml(text_or_path, "fault plan"))
        for part in table.split("."):
            if not isinstance(doc, dict) or part not in doc:
                raise ConfigError(f"fault plan: no [{table}] table")
            doc = doc[part]
        return cls.from_mapping(doc, table)

    @classmethod
    def from_file(cls, path: Path) -> FaultPlan:
        """A `--faults` file: exactly one `[faults]` table (anything else is refused, so a
        misspelled table cannot leave a run without its faults)."""
        doc = read_toml(path, "--faults")
        other = sorted(set(doc) - {"faults"})
        if other:
            hint = (" (the old per-process tables: write [[faults.rule]] entries with "
                    "process = \"plant\" or \"controller\", docs/faults.md)"
                    if set(other) & {"plant", "controller"} else "")
            raise ConfigError(f"--faults {path}: unknown table or key {other[0]!r}; a fault plan "
                              f"file has one [faults] table with [[faults.rule]] entries{hint}")
        if "faults" not in doc:
            raise ConfigError(f"--faults {path}: no [faults] table (docs/faults.md)")
        try:
            return cls.from_mapping(doc["faults"], "faults")
        except ConfigError as exc:
            raise ConfigError(f"--faults {path}: {exc}") from None

    def to_mapping(self) -> dict[str, Any]:
        """The plan as its TOML table (what `from_mapping` reads back): fields left at their
        default are omitted, so a rule holds only its kind's keys."""
        defaults = {f.name: f.default for f in dataclasses.fields(FaultRule)}
        rules = [{k: (list(v) if isinstance(v, tuple) else v)
                  for k, v in dataclasses.asdict(r).items()
                  if k == "kind" or v != defaults[k]} for r in self.rules]
        for r in rules:
            if "match" in r:
                r["match"] = [list(m) for m in r["match"]]
        return {"seed": self.seed, "sync_ids": list(self.sync_ids), "rule": rules}

    def require_processes(self, where: str = "faults") -> None:
        """A run's plan must say whose buses every rule is injected on."""
        for i, r in enumerate(self.rules):
            if r.process is None:
                raise ConfigError(f"{where}.rule[{i}].process: missing; say whose buses the rule "
                                  "is injected on: \"plant\", \"controller\" or \"both\"")

    def for_process(self, process: str) -> bool:
        """Whether any rule is injected on `process`'s buses."""
        return any(r.injected_by(process) for r in self.rules)


def _rule_from_mapping(raw: Any, where: str) -> FaultRule:
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where} must be a table")
    kind = raw.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{where}.kind = {kind!r}: choose one of {KINDS}")
    allowed = _COMMON | _KIND_FIELDS[kind]
    for key in raw:
        if key not in allowed:
            raise ConfigError(f"{where}.{key}: not a field of a {kind!r} rule "
                              f"(fields: {sorted(allowed)})")
    try:
        return build(FaultRule, raw, where)
    except ConfigError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(where) or where in msg
                          else f"{where}: {msg}") from None


@dataclass(frozen=True)
class FaultEvent:
    """One injected fault, for the recording: `cycle` is the wrapper's SYNC count."""

    cycle: int
    t_ns: int  # on the wrapper's clock_ns
    bus: str
    direction: str
    kind: str
    rule: int  # index in the plan
    can_id: int | None
    detail: str

    def message(self) -> str:
        cid = "" if self.can_id is None else f" 0x{self.can_id:03X}"
        return f"{self.bus} {self.direction} cycle {self.cycle}: {self.kind}{cid} {self.detail}".strip()


def _copy(msg: can.Message, **changes: Any) -> can.Message:
    kw: dict[str, Any] = dict(
        timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame, channel=msg.channel, dlc=msg.dlc,
        data=bytes(msg.data), is_fd=msg.is_fd, is_rx=msg.is_rx,
        bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator)
    kw.update(changes)
    if "data" in changes and "dlc" not in changes:
        kw["dlc"] = len(changes["data"])
    return can.Message(**kw)


@dataclass
class _RuleState:
    rule: FaultRule
    index: int
    rng: random.Random
    burst_left: int = 0
    held: can.Message | None = None  # reorder


@dataclass
class _Dir:
    name: Direction
    rules: list[_RuleState]
    delayed: list[tuple[int, int, can.Message]] = field(default_factory=list)  # (due, rule, msg)
    seen_cycle: int = 0
    pending: deque[can.Message] = field(default_factory=deque)  # rx: frames to deliver next


class FaultyBus(BatchBus):
    """A python-can Bus applying a `FaultPlan` to `inner` (see the module docstring).

    `seed` (default: the plan's) makes the faults reproducible; `on_event` receives every
    `FaultEvent`; `clock_ns` is the clock of `start_s` and of the events (monotonic ns).
    `process` ("plant" / "controller"; None: every rule) keeps only the rules injected on
    that process's buses (rule indices, and so their random streams, stay the plan's).
    `shutdown()` shuts `inner` down too (as `RecordedBus` does). The batch interface
    (`hil.transport.batch.BatchBus`) is forwarded: a batch goes through the fault pipeline
    and on to `inner` as one batch, `wait_for_peer` waits for `inner`'s peer; received
    frames go through the pipeline one at a time.
    """

    def __init__(self, inner: can.BusABC, plan: FaultPlan, seed: int | None = None, *,
                 on_event: Callable[[FaultEvent], None] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns, name: str = "",
                 can_filters: can.typechecking.CanFilters | None = None,
                 process: str | None = None) -> None:
        self.inner = inner
        self.plan = plan
        self.seed = plan.seed if seed is None else seed
        self.on_event = on_event
        self._clock = clock_ns
        self._t0 = clock_ns()
        self.name = name or str(inner.channel_info)
        self._sync_ids = frozenset(plan.sync_ids)
        self._lock = threading.Lock()
        self.cycle = 0
        self.counts: dict[str, int] = dict.fromkeys(KINDS, 0)
        self.events: deque[FaultEvent] = deque(maxlen=10_000)  # the last ones, for tests/logs
        self._dirs: dict[Direction, _Dir] = {}
        for d in ("tx", "rx"):
            self._dirs[d] = _Dir(d, [
                _RuleState(r, i, random.Random(f"hil.faults:{self.seed}:{i}:{d}"))
                for i, r in enumerate(plan.rules) if r.applies_to(d) and r.injected_by(process)])
        self.channel_info = f"faulty:{inner.channel_info}"
        super().__init__(channel=self.name, can_filters=can_filters)

    # --- the fault pipeline (called with the lock held) ----------------------------------

    def _emit(self, evs: list[FaultEvent], d: _Dir, rs: _RuleState, kind: str,
              can_id: int | None, detail: str, cycle: int | None = None) -> None:
        self.counts[kind] += 1
        evs.append(FaultEvent(self.cycle if cycle is None else cycle, self._clock(), self.name,
                              d.name, kind, rs.index, can_id, detail))

    def _catch_up(self, d: _Dir, evs: list[FaultEvent]) -> list[can.Message]:
        """Per-cycle work of the cycles this direction has not seen yet: due delayed frames,
        strays and error frames (in cycle order)."""
        out: list[can.Message] = []
        elapsed = self._clock() - self._t0
        while d.seen_cycle < self.cycle:
            d.seen_cycle += 1
            c = d.seen_cycle
            due = [x for x in d.delayed if x[0] <= c]
            if due:
                d.delayed = [x for x in d.delayed if x[0] > c]
                out += [m for _, _, m in due]
            for rs in d.rules:
                r = rs.rule
                if r.kind not in ("stray", "error_frame") or not r.active(c, elapsed):
                    continue
                if rs.rng.random() >= r.rate:
                    continue
                if r.kind == "stray":
                    for _ in range(r.count):
                        cid = rs.rng.choice(r.stray_ids)
                        n = r.dlc if r.dlc is not None else rs.rng.randint(0, 8)
                        data = bytes(rs.rng.getrandbits(8) for _ in range(n))
                        out.append(can.Message(arbitration_id=cid, data=data,
                                               is_extended_id=r.extended or cid > 0x7FF,
                                               is_fd=n > 8, is_rx=d.name == "rx"))
                        self._emit(evs, d, rs, "stray", cid, f"len {n} data {data.hex()}", c)
                else:
                    cls = ERROR_CLASSES[r.error]
                    out.append(can.Message(arbitration_id=cls, is_error_frame=True,
                                           dlc=8, data=bytes(8), is_extended_id=False,
                                           is_rx=d.name == "rx"))
                    self._emit(evs, d, rs, "error_frame", None, f"{r.error} (class 0x{cls:03X})",
                               c)
        return out

    def _apply(self, d: _Dir, msg: can.Message, evs: list[FaultEvent]) -> list[can.Message]:
        is_sync = msg.arbitration_id in self._sync_ids and not msg.is_extended_id
        if is_sync:
            self.cycle += 1  # the SYNC opens the next cycle, also when it is dropped below
        elapsed = self._clock() - self._t0
        frames = [msg]
        for rs in d.rules:
            r = rs.rule
            if r.kind in ("stray", "error_frame"):
                continue
            nxt: list[can.Message] = []
            for m in frames:
                nxt += self._apply_rule(d, rs, m, is_sync, elapsed, evs)
            frames = nxt
        tail = self._catch_up(d, evs)
        # A SYNC's own cycle work (released delayed frames, strays) follows the SYNC.
        return frames + tail if is_sync else tail + frames

    # long function: one branch per fault kind, the same RNG draw order for reproducibility.
    def _apply_rule(self, d: _Dir, rs: _RuleState, m: can.Message, is_sync: bool,
                    elapsed: int, evs: list[FaultEvent]) -> list[can.Message]:
        r = rs.rule
        out = [m]
        m_in = m
        if r.kind == "reorder" and rs.held is not None:
            held, rs.held = rs.held, None
            out = [m, held]  # the held frame goes out after the next one
        if not (r.active(self.cycle, elapsed) and r.matches(m_in)):
            return out
        if r.kind == "sync_loss" and not is_sync:
            return out
        cid = m_in.arbitration_id
        if r.kind in ("drop", "sync_loss"):
            if rs.burst_left > 0:
                rs.burst_left -= 1
                self._emit(evs, d, rs, r.kind, cid, f"burst, {rs.burst_left} left")
                return out[1:]
            if rs.rng.random() < r.rate:
                rs.burst_left = r.burst - 1
                self._emit(evs, d, rs, r.kind, cid, f"dropped (burst of {r.burst})")
                return out[1:]
            return out
        if r.kind == "silence":
            self._emit(evs, d, rs, "silence", cid, "bus silent")
            return out[1:]
        if rs.rng.random() >= r.rate:
            return out
        if r.kind == "delay":
            d.delayed.append((self.cycle + r.cycles, rs.index, m_in))
            self._emit(evs, d, rs, "delay", cid, f"held {r.cycles} cycle(s), out at cycle "
                       f"{self.cycle + r.cycles}")
            return out[1:]
        if r.kind == "duplicate":
            self._emit(evs, d, rs, "duplicate", cid, f"{r.copies} extra cop(ies)")
            return [out[0]] + [_copy(m_in) for _ in range(r.copies)] + out[1:]
        if r.kind == "reorder":
            if len(out) > 1:  # just released a held frame: do not hold this one too
                return out
            rs.held = m_in
            self._emit(evs, d, rs, "reorder", cid, "held until after the next frame")
            return []
        if r.kind == "corrupt":
            data = bytearray(m_in.data)
            if not data:
                return out
            pos = sorted(rs.rng.sample(range(len(data)), min(r.n_bytes, len(data))))
            masks = [rs.rng.randint(1, 255) for _ in pos]
            for p, mk in zip(pos, masks, strict=True):
                data[p] ^= mk
            self._emit(evs, d, rs, "corrupt", cid, "bytes " + ", ".join(
                f"{p}^0x{mk:02X}" for p, mk in zip(pos, masks, strict=True)))
            return [_copy(m_in, data=bytes(data)), *out[1:]]
        if r.kind == "wrong_dlc":
            n_old = len(m_in.data)
            lengths = _FD_LENGTHS if m_in.is_fd else tuple(range(9))
            if r.dlc is not None:
                n = r.dlc
            else:
                choices = [x for x in lengths if x != n_old]
                n = rs.rng.choice(choices)
            if n > 8 and not m_in.is_fd:
                n = 8 if n_old != 8 else 0
            new = bytes(m_in.data[:n]) + bytes(rs.rng.getrandbits(8) for _ in range(n - n_old))
            self._emit(evs, d, rs, "wrong_dlc", cid, f"length {n_old} -> {n}")
            return [_copy(m_in, data=new), *out[1:]]
        return out

    def _report(self, evs: list[FaultEvent]) -> None:
        for e in evs:
            self.events.append(e)
            log.debug("fault injected: %s", e.message())
            if self.on_event is not None:
                self.on_event(e)

    # --- python-can Bus API ----------------------------------------------------------------

    def _process(self, direction: Direction, msgs: Iterable[can.Message]) -> list[can.Message]:
        evs: list[FaultEvent] = []
        with self._lock:
            d = self._dirs[direction]
            batch = list(msgs)
            out = ([f for m in batch for f in self._apply(d, m, evs)] if batch
                   else self._catch_up(d, evs))
        self._report(evs)
        return out

    def _send_frames(self, frames: list[can.Message], timeout: float | None) -> None:
        for f in frames:
            try:
                self.inner.send(f, timeout)
            except can.CanError:
                if not f.is_error_frame:
                    raise
                # SocketCAN cannot send error frames from user space: say so, once per frame.
                log.warning("bus %s cannot send an injected error frame; inject it on rx",
                            self.name)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send_frames(self._process("tx", [msg]), timeout)

    def send_batch(self, msgs: list[can.Message]) -> None:
        frames = self._process("tx", msgs)
        if frames and not any(f.is_error_frame for f in frames):
            send_batch(self.inner, frames)
        else:
            self._send_frames(frames, None)

    def wait_for_peer(self, timeout_s: float) -> bool:
        return wait_for_peer(self.inner, timeout_s)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        d = self._dirs["rx"]
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if d.pending:
                return d.pending.popleft(), False
            with self._lock:
                behind = d.seen_cycle < self.cycle
            if behind:  # a tx SYNC opened cycles this direction has not caught up with
                d.pending.extend(self._process("rx", []))
                if d.pending:
                    continue
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self.inner.recv(left)
            if msg is None:
                return None, False
            d.pending.extend(self._process("rx", [msg]))
            if not d.pending and deadline is not None and time.monotonic() >= deadline:
                return None, False

    def stats(self) -> dict[str, int]:
        """Injected faults per kind, plus the current cycle."""
        return {**self.counts, "cycle": self.cycle}

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()
