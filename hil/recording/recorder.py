"""MCAP recorder: the control thread packs records into a ring, a writer PROCESS encodes and writes.

Why this shape (measured, see docs/design.md, Performance, and bench/bench_recording.py):
`mcap.Writer.add_message` plus the JSON encoding costs ~5 us per record and finishing a
chunk stalls 0.1-0.5 ms, so none of it may run on the control thread. It may not run on
another thread of the control process either: such a writer thread held the GIL most of
the time in a lock-step run, and every GIL re-acquisition of the loop thread (after the
FMU step, a queue wait, a Zenoh put) waited up to the switch interval for it; the loop ran
at ~0.7x real time with recording against ~1.2x without. So the writer is a child process
(`hil.recording.writer_process`, its own GIL), and a record call here only packs its plain
values into a preallocated ring buffer (`ring_bytes`, every page touched at start) with
one `struct.pack_into` under a lock (a batch of frames under one lock: 1.7-3.5 us a frame
on a day this VM ran 2.7x slower than usual, the tuple path it replaced 1.6 us in the
same minute); the hot records (frames, cycles, joint state,
wrench, packed task state) have fixed binary layouts (`writer_process.R_*`), rare ones
(events, declarations) go in as a marshal blob. Every `ship_interval_ms` a small timer
thread writes what the ring holds to the child's stdin pipe straight from the ring
(non-blocking `os.write` of a memoryview: no serialisation, no allocation), so nothing in
the control process grows per record: the marshal batches this replaced left resident
memory growing by 0.4-0.7 MiB a minute in 60 s lock-step runs, the ring keeps it flat
(measured with /proc/<pid>/status, side by side). The loop thread ships itself only if
`hot_ship_records` pile up. While the pipe is full the records wait in the ring, so a
slow writer never blocks the loop. At most `queue_max` records are in flight (enqueued,
not yet written by the child) and at most `ring_bytes` of them; beyond that a record is
dropped and counted (`dropped`), and the writer records a `queue_overflow` Event plus a
RecorderStats record, so an overflow is never silent.

Crash safety: the writer gets an unbuffered file, so every finished chunk reaches the
kernel (the page cache survives a SIGKILL; no fsync needed) the moment it is written.
Chunks end at `chunk_size` bytes or at the latest every `flush_interval_ms` (or
`flush_every_n` records). A SIGKILL of the control process loses the records not yet
shipped (at most `ship_interval_ms`, far less than a chunk): the writer then
sees the end of its input, writes what it got, ends the chunk and leaves the file without
footer, like any crashed recording; `hil.recording.reader.recover` rewrites it into a
finished file. Metadata and attachments are written first so they survive too.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import marshal
import mmap
import operator
import os
import pickle
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import can

from hil.errors import ConfigError, RecordingError
from hil.recording import schemas as S
from hil.recording import writer_process as W

_WRITER_MAIN = "import sys; from hil.recording.writer_process import main; sys.exit(main(sys.argv[1:]))"

log = logging.getLogger(__name__)

_FRAME, _CTRL, _PLANT, _JOINT, _WRENCH, _TASK, _EVENT, _GENERIC, _CHANNEL, _TASK_PACKED = (
    W.FRAME, W.CTRL, W.PLANT, W.JOINT, W.WRENCH, W.TASK, W.EVENT, W.GENERIC, W.CHANNEL, W.TASK_PACKED)
_F_SETPIPE_SZ = 1031  # Linux fcntl: grow the pipe so bursts never wait for the writer
_PIPE_SIZE = 1 << 20
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])


def _getter(cls: type) -> Callable[[Any], tuple[Any, ...]]:
    """A record dataclass -> tuple of its fields (in order), as one C call."""
    return operator.attrgetter(*(f.name for f in fields(cls)))


_R_FRAME_SIZE = W.R_FRAME.size
_pack_frame = W.R_FRAME.pack_into
_R_CTRL = W.R_CTRL
_R_PLANT = W.R_PLANT
_R_VEC = W.R_VEC
_R_OPAQUE = W.R_OPAQUE
_NO_NS = W.NO_NS
_FLOATS: dict[int, struct.Struct] = {}


def _floats(n: int) -> struct.Struct:
    st = _FLOATS.get(n)
    if st is None:
        st = _FLOATS[n] = struct.Struct(f"<{n}d")
    return st


_EVENT_FIELDS = _getter(S.Event)


@dataclass(frozen=True)
class RecorderConfig:
    chunk_size: int = 64 * 1024  # bytes; 0.1-0.3 ms to finish one, ~20 ms of a 1 kHz run
    flush_every_n: int = 0  # finish a chunk after this many records (0: off)
    flush_interval_ms: int = 250  # finish a chunk at least this often (0: off)
    queue_max: int = 200_000  # records in flight at most (~10 s of a 1 kHz 6-joint run)
    compression: str = "lz4"  # "lz4" (fast), "zstd" (smaller, slower chunk finish), "none"
    stats_interval_ms: int = 1000  # how often a RecorderStats record is written
    cpu: int | None = None  # pin the writer process to this CPU (None: leave as is)
    # Niceness of the writer process: it shares a CPU with the other HIL process's loop and
    # must give way to it at once; 0 keeps the parent's. Raising it needs no privilege.
    writer_nice: int = 10
    # SCHED_IDLE writer: it runs only when its CPU has nothing else to do, and any thread of
    # the loop processes (their Zenoh threads too) preempts it at once. At nice 10 alone a
    # woken Zenoh thread could wait out the writer's slice: 1.5-4 ms feedback delays in
    # ~7 % of real-time cycles, 3.6 % with SCHED_IDLE (10 s `hil run --mode realtime`, side by side).
    writer_idle: bool = True
    ship_interval_ms: int = 20  # the timer thread ships what is pending this often
    # A record call ships itself only when this many records wait (the timer thread is
    # starved): shipping on the loop thread woke the writer every few cycles and cost
    # the lock-step run ~20 % of its speed (measured, bench/bench_hil.py).
    hot_ship_records: int = 4096
    # Bytes of the preallocated ring the record calls pack into (touched once at start, so
    # resident memory does not creep up as it fills); ~6 s of a 1 kHz controller's records.
    ring_bytes: int = 8 << 20
    # Live view: the writer process also serves every channel it writes over the Foxglove
    # WebSocket protocol on 127.0.0.1:live_port (foxglove-sdk); None: off.
    live_port: int | None = None

    def __post_init__(self) -> None:
        if self.chunk_size < 1024:
            raise ConfigError(f"Recorder chunk_size={self.chunk_size}: must be >= 1024 bytes")
        if self.queue_max < 1:
            raise ConfigError(f"Recorder queue_max={self.queue_max}: must be >= 1")
        if self.compression not in W.COMPRESSION:
            raise ConfigError(f"Recorder compression={self.compression!r}: choose from {list(W.COMPRESSION)}")
        if not 0 <= self.writer_nice <= 19:
            raise ConfigError(f"Recorder writer_nice={self.writer_nice}: must be 0..19")
        if self.hot_ship_records < 1:
            raise ConfigError(f"Recorder hot_ship_records={self.hot_ship_records}: must be >= 1")
        if self.ship_interval_ms < 1:
            raise ConfigError(f"Recorder ship_interval_ms={self.ship_interval_ms}: must be >= 1")
        if self.live_port is not None and not 0 < self.live_port < 65536:
            raise ConfigError(f"Recorder live_port={self.live_port}: must be 1..65535")
        if self.ring_bytes < 64 * 1024:
            raise ConfigError(f"Recorder ring_bytes={self.ring_bytes}: must be >= 65536 bytes")


@dataclass(frozen=True)
class FrameChannel:
    """Handle of one frame channel (`/can/<bus>/<direction>/<process>`)."""

    index: int
    bus: str
    direction: str
    process: str

    @property
    def topic(self) -> str:
        return S.frame_topic(self.bus, self.direction, self.process)


class Recorder:
    """Records CAN frames and per-cycle records into one MCAP file.

    Thread-safe producers; the writing happens in a child process. Use as a context
    manager or call `close()`. Record calls never block and never raise on the control
    path: after a writer failure they drop (and count) records; `close()` then raises the
    RecordingError.
    """

    # long function: sets up the ring, the writer process and the timer thread in the order they depend on.
    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        attachments: Sequence[tuple[str, str, bytes]] = (),
        config: RecorderConfig | None = None,
        **overrides: Any,
    ) -> None:
        cfg = config or RecorderConfig()
        if overrides:
            try:
                cfg = RecorderConfig(**{**cfg.__dict__, **overrides})
            except TypeError as exc:
                raise ConfigError(f"Recorder: unknown option in {sorted(overrides)}: {exc}") from exc
        self.config = cfg
        self.path = os.fspath(path)
        try:  # fail here, in the caller, on a bad path (the child would only report it later)
            with open(self.path, "wb"):
                pass
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from exc
        self._status_fd = os.memfd_create("hil-recorder-status")
        os.ftruncate(self._status_fd, W.STATUS_SIZE)
        self._status = mmap.mmap(self._status_fd, W.STATUS_SIZE)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_PACKAGE_ROOT, env.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                # -c, not -m: the package imports writer_process, and `-m` would run it a second
                # time as __main__ (runpy warns about exactly that).
                [sys.executable, "-c", _WRITER_MAIN, self.path, str(self._status_fd)],
                stdin=subprocess.PIPE, pass_fds=(self._status_fd,), env=env)
        except OSError as exc:
            raise RecordingError(f"cannot start the recording writer for {self.path}: {exc}") from exc
        assert self._proc.stdin is not None
        self._pipe = self._proc.stdin
        self._fd = self._pipe.fileno()
        with contextlib.suppress(OSError):
            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, _PIPE_SIZE)
        os.set_blocking(self._fd, False)

        self._frame_channels: list[FrameChannel] = []
        self._channel_lock = threading.Lock()
        # The ring: records in [tail, head), or [tail, wrap) + [0, head) after a wrap. Record
        # calls pack into it under _ring_lock; the timer thread ships [tail, ...) straight
        # from it and moves tail on once the pipe took the bytes.
        self._ring = bytearray(cfg.ring_bytes)
        for i in range(0, cfg.ring_bytes, mmap.PAGESIZE):
            self._ring[i] = 1  # fault every page in now, not mid-run
        self._ring_view = memoryview(self._ring)
        self._cap = cfg.ring_bytes
        self._head = 0
        self._tail = 0
        self._wrap: int | None = None
        self._ring_lock = threading.Lock()
        # Bound once: `with lock:` costs about twice an acquire() + release() pair.
        self._lock_acquire = self._ring_lock.acquire
        self._lock_release = self._ring_lock.release
        self._topic_ids: dict[tuple[Any, ...], int] = {}
        self._last_task: tuple[Any, str, int] | None = None  # task_state_packed's last topic
        self._topic_kinds: dict[int, int] = {}
        self._task_bytes: dict[int, int] = {}  # packed task state topic id -> buffer bytes
        self._shipped_enq = 0  # `enqueued` when the last ship took its snapshot
        self._hot_n = cfg.hot_ship_records
        self._queue_max = cfg.queue_max
        self._ship_lock = threading.Lock()
        # Pieces the pipe has not taken yet: (bytes or a ring view, ring tail once written or -1).
        self._out: deque[tuple[bytes | memoryview, int]] = deque()
        self._out_off = 0
        self._written_seen = 0
        self._enq_limit = cfg.queue_max  # records may be enqueued while enqueued < this
        self.enqueued = 0
        self.dropped = 0
        self.queue_high_water = 0
        self._closing = False
        self._closed = False
        self._error: BaseException | None = None
        self._last_ship_ns = time.monotonic_ns()
        header_cfg = {k: getattr(cfg, k) for k in ("chunk_size", "flush_every_n", "flush_interval_ms",
                                                    "queue_max", "compression", "stats_interval_ms", "cpu", "writer_nice",
                                                    "writer_idle", "live_port")}
        md = {str(n): {str(k): str(v) for k, v in e.items()} for n, e in (metadata or {}).items()}
        att = [(str(n), str(t), bytes(d)) for n, t, d in attachments]
        self._out.append((W.encode_message(("H", header_cfg, md, att)), -1))
        with self._ship_lock:
            self._drain()
        self._stop = threading.Event()
        self._timer = threading.Thread(target=self._run_timer, name="hil-recorder-ship", daemon=True)
        self._timer.start()

    # ------------------------------------------------------------------ status (child's counters)
    def _read_status(self) -> tuple[int, int, int, int, int]:
        return W.STATUS.unpack_from(self._status, 0)

    @property
    def written(self) -> int:
        return self._read_status()[0]

    @property
    def durable(self) -> int:
        """Records in finished chunks (on disk, survive a SIGKILL) as of the writer's last flush."""
        return self._read_status()[1]

    @property
    def flushes(self) -> int:
        return self._read_status()[2]

    @property
    def queue_len(self) -> int:
        return max(0, self.enqueued - self.written)

    @property
    def error(self) -> BaseException | None:
        self._check_child()
        return self._error

    def _check_child(self) -> None:
        if self._error is None:
            n = self._read_status()[4]
            if n:
                text = bytes(self._status[W.STATUS.size:W.STATUS.size + n]).decode(errors="replace")
                self._error = RecordingError(f"writer process failed: {text}")

    # ------------------------------------------------------------------ producer API
    def frame_channel(self, bus: str, direction: str, process: str) -> FrameChannel:
        """Declare the channel of one bus, direction ("rx"/"tx") and process; cheap, idempotent."""
        if direction not in ("rx", "tx"):
            raise ConfigError(f"frame_channel direction={direction!r}: must be 'rx' or 'tx'")
        for part, what in ((bus, "bus"), (process, "process")):
            if not part or "/" in part or " " in part:
                raise ConfigError(f"frame_channel {what}={part!r}: must be non-empty, without '/' or spaces")
        with self._channel_lock:
            for ch in self._frame_channels:
                if (ch.bus, ch.direction, ch.process) == (bus, direction, process):
                    return ch
            ch = FrameChannel(len(self._frame_channels), bus, direction, process)
            self._frame_channels.append(ch)
            # declared before use, in order; a declaration, not a record (not counted)
            self._opaque((_CHANNEL, ch.index, bus, direction, process), count=False)
            return ch

    def _reserve(self, n: int) -> int:
        """Offset of `n` free ring bytes (caller holds _ring_lock), or -1: the record must be
        dropped (ring full, too many records in flight, writer failed, closing)."""
        if self._error is not None or self._closing:
            return -1
        if self.enqueued >= self._enq_limit:
            self._written_seen = self._read_status()[0]
            self._enq_limit = self._written_seen + self._queue_max
            if self.enqueued >= self._enq_limit:
                return -1
        head = self._head
        if self._wrap is None:
            if head + n <= self._cap:
                return head
            if n < self._tail:  # wrap to the front (head must never catch up with tail)
                self._wrap = head
                self._head = 0
                return 0
            return -1
        return head if head + n < self._tail else -1

    def _committed(self) -> None:
        """After a record went in (caller released _ring_lock): ship from the loop thread
        only when the timer thread is starved."""
        if self.enqueued - self._shipped_enq >= self._hot_n:
            self._ship_nowait()

    def _opaque(self, item: tuple[Any, ...], *, count: bool = True) -> bool:
        """A rare record (event, generic, declaration) as a marshal / pickle blob."""
        try:
            blob = marshal.dumps(item)
            # marshal writes any buffer object (a numpy scalar) as bytes without complaint;
            # the writer then failed on them and the recording with it. Only a round trip
            # shows it; rare records, so the microseconds do not matter.
            if marshal.loads(blob) != item:
                raise ValueError("marshal changed the record")
            codec = W.CODEC_MARSHAL
        except ValueError:
            blob = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
            codec = W.CODEC_PICKLE
        n = _R_OPAQUE.size + len(blob)
        self._lock_acquire()
        try:
            o = self._reserve(n)
            if o < 0:
                if count:
                    self.dropped += 1
                return False
            _R_OPAQUE.pack_into(self._ring, o, W.OPAQUE, len(blob), codec)
            self._ring[o + _R_OPAQUE.size:o + n] = blob
            self._head = o + n
            if count:
                self.enqueued += 1
        finally:
            self._lock_release()
        self._committed()
        return True

    def _topic_id(self, kind: int, topic: str, extra: Any) -> int:
        """Id of (kind, topic, extra) for raw records; declared in the stream on first use."""
        key = (kind, topic, extra)
        tid = self._topic_ids.get(key)
        if tid is None:
            tid = len(self._topic_ids)
            if tid > 0xFFFF:
                raise ConfigError(f"recorder {self.path}: more than 65536 record topics")
            self._topic_ids[key] = tid
            self._topic_kinds[tid] = kind
            if kind == _TASK_PACKED:
                self._task_bytes[tid] = 8 * sum(n for _, n in extra)
            self._opaque((W.TOPIC, tid, kind, topic, extra), count=False)
        return tid

    def _vec(self, kind: int, tid: int, mono_ns: int, wall_ns: int, cycle: int,
             values: Sequence[float] | None, raw: Any = None, n_raw: int = 0) -> bool:
        """One R_VEC record: float64 `values` (packed here) or `raw` (a float64 buffer)."""
        n_vals = n_raw if values is None else len(values)
        n = _R_VEC.size + 8 * n_vals
        ring = self._ring
        self._lock_acquire()
        try:
            o = self._reserve(n)
            if o < 0:
                self.dropped += 1
                return False
            _R_VEC.pack_into(ring, o, kind, tid, mono_ns, wall_ns, cycle, n_vals)
            if values is None:
                ring[o + _R_VEC.size:o + n] = raw
            else:
                _floats(n_vals).pack_into(ring, o + _R_VEC.size, *values)
            self._head = o + n
            self.enqueued += 1
        finally:
            self._lock_release()
        self._committed()
        return True

    def frame(self, channel: FrameChannel, msg: can.Message, mono_ns: int, wall_ns: int,
              hw_ns: int | None = None) -> bool:
        """Record one frame (its values are copied now). Returns False if it was dropped
        (too many records in flight or writer failed; counted and reported)."""
        return self.frames(channel, (msg,), mono_ns, wall_ns, None if hw_ns is None else (hw_ns,)) == 1

    # The one-check batch and the checked per-frame path, inline on purpose: a call per frame costs
    # more than packing it.
    # long function: every process's hot path, inline (see above).
    def frames(self, channel: FrameChannel, msgs: Sequence[can.Message], mono_ns: int, wall_ns: int,
               hw_ns: Sequence[int | None] | None = None) -> int:
        """Record frames with the same times (and `hw_ns[i]` each, if given), under one lock;
        returns how many were accepted. The hot path of every process: kept inline."""
        if hw_ns is not None and len(hw_ns) != len(msgs):
            raise ConfigError(f"frames(): {len(msgs)} frames but {len(hw_ns)} hw times")
        idx = channel.index
        ring = self._ring
        accepted = 0
        too_long: list[can.Message] | None = None
        self._lock_acquire()
        try:
            # The common case: the batch fits before the ring's end (frames of at most 64
            # bytes), in the in-flight limit, no wrap pending, no error: one check for the
            # batch, none per frame. A longer frame (malformed) and what follows take the
            # checked path.
            o = self._head
            start = 0
            if (self._wrap is None and self.enqueued + len(msgs) <= self._enq_limit
                    and self._error is None and not self._closing
                    and o + len(msgs) * (_R_FRAME_SIZE + 64) <= self._cap):
                no_hw = _NO_NS
                for m in msgs:
                    remote = m.is_remote_frame
                    data = b"" if remote else m.data
                    nd = len(data)
                    if nd > 64:
                        break
                    hw = no_hw if hw_ns is None else hw_ns[start]
                    _pack_frame(ring, o, _FRAME, idx, m.arbitration_id,
                                m.is_extended_id | m.is_fd << 1 | m.bitrate_switch << 2
                                | m.error_state_indicator << 3 | m.is_error_frame << 4 | remote << 5,
                                m.dlc, nd, mono_ns, wall_ns, no_hw if hw is None else hw)
                    o += _R_FRAME_SIZE
                    ring[o:o + nd] = data
                    o += nd
                    start += 1
                self._head = o
                self.enqueued += start
                accepted = start
            for i in range(start, len(msgs)):
                m = msgs[i]
                remote = m.is_remote_frame
                data = b"" if remote else m.data
                nd = len(data)
                if nd > 64:
                    # No CAN frame: the hil.CanFrame schema (and the writer's templates)
                    # stop at CAN FD's 64 bytes. Kept whole as an event, after the lock.
                    too_long = [] if too_long is None else too_long
                    too_long.append(m)
                    continue
                n = _R_FRAME_SIZE + nd
                o = self._reserve(n)
                if o < 0:
                    self.dropped += 1
                    continue
                hw = None if hw_ns is None else hw_ns[i]
                _pack_frame(ring, o, _FRAME, idx, m.arbitration_id,
                            m.is_extended_id | m.is_fd << 1 | m.bitrate_switch << 2
                            | m.error_state_indicator << 3 | m.is_error_frame << 4 | remote << 5,
                            m.dlc, nd, mono_ns, wall_ns, _NO_NS if hw is None else hw)
                ring[o + _R_FRAME_SIZE:o + n] = data
                self._head = o + n
                self.enqueued += 1
                accepted += 1
        finally:
            self._lock_release()
        if too_long is not None:
            for m in too_long:
                self.event("malformed_frame", f"{channel.topic}: frame 0x{m.arbitration_id:X} with "
                           f"{len(m.data)} data bytes (a CAN FD frame holds at most 64), not a "
                           f"frame record: data {bytes(m.data).hex()}", level="warning",
                           process=channel.process)
        if self.enqueued - self._shipped_enq >= self._hot_n:
            self._ship_nowait()
        return accepted

    def _fixed(self, st: struct.Struct, *values: Any) -> bool:
        """One fixed-layout record (`values` in `st`'s order, the kind first)."""
        self._lock_acquire()
        try:
            o = self._reserve(st.size)
            if o < 0:
                self.dropped += 1
                return False
            st.pack_into(self._ring, o, *values)
            self._head = o + st.size
            self.enqueued += 1
        finally:
            self._lock_release()
        self._committed()
        return True

    def controller_cycle(self, c: S.ControllerCycle, wall_ns: int | None = None) -> bool:
        fb = c.feedback_complete_ns
        return self._fixed(_R_CTRL, _CTRL, c.cycle, c.scheduled_wake_ns, c.actual_wake_ns,
                           c.compute_ns, _NO_NS if fb is None else fb, c.overrun, c.overrun_count,
                           c.missing_frames, c.late_frames,
                           time.time_ns() if wall_ns is None else wall_ns)

    def plant_cycle(self, p: S.PlantCycle, wall_ns: int | None = None) -> bool:
        return self._fixed(_R_PLANT, _PLANT, p.cycle, p.sync_arrival_ns, p.fmu_step_ns,
                           time.time_ns() if wall_ns is None else wall_ns)

    def joint_state(self, js: S.JointState, topic: str = "/joint_state") -> bool:
        n = len(js.position)
        if len(js.velocity) != n or len(js.effort) != n or len(js.name) != n:
            raise ConfigError(f"joint state on {topic}: {len(js.name)} names, {n} positions, "
                              f"{len(js.velocity)} velocities, {len(js.effort)} efforts")
        tid = self._topic_id(_JOINT, topic, tuple(js.name))
        return self._vec(_JOINT, tid, js.mono_ns, js.wall_ns, 0,
                         (*js.position, *js.velocity, *js.effort))

    def wrench(self, w: S.Wrench, topic: str = "/wrench") -> bool:
        if len(w.wrench) != 6:
            raise ConfigError(f"wrench on {topic}: {len(w.wrench)} values, a wrench has 6")
        tid = self._topic_id(_WRENCH, topic, w.frame_id)
        return self._vec(_WRENCH, tid, w.mono_ns, w.wall_ns, 0, w.wrench)

    def frame_transform(self, topic: str, mono_ns: int, wall_ns: int, parent: str, child: str,
                        translation: Sequence[float], rotation_xyzw: Sequence[float]) -> bool:
        """A pose of `child` in `parent` (m, unit quaternion x y z w), written as Foxglove's
        well-known foxglove.FrameTransform."""
        if len(translation) != 3 or len(rotation_xyzw) != 4:
            raise ConfigError(f"frame transform on {topic}: translation needs 3 values, "
                              f"rotation 4 (x, y, z, w)")
        tid = self._topic_id(W.POSE, topic, (parent, child))
        return self._vec(W.POSE, tid, mono_ns, wall_ns, 0, (*translation, *rotation_xyzw))

    # Packed forms of joint_state / wrench for the cyclic path: the topic is declared once
    # (`*_topic`, an id), each record is then one copy of a float64 buffer into the ring: no
    # record object, no tuple of 18 floats, no topic lookup per cycle. Same MCAP messages.
    def joint_state_topic(self, topic: str, names: Sequence[str]) -> int:
        return self._topic_id(_JOINT, topic, tuple(names))

    def wrench_topic(self, topic: str, frame_id: str) -> int:
        return self._topic_id(_WRENCH, topic, frame_id)

    def vec_packed(self, topic_id: int, mono_ns: int, wall_ns: int, values: Any) -> bool:
        """A joint state (positions, velocities, efforts) or wrench of a `*_topic` id, as a
        contiguous float64 buffer in that order (3 x joints or 6 values)."""
        mv = memoryview(values).cast("B")
        kind = _JOINT if self._topic_kinds[topic_id] == _JOINT else _WRENCH
        return self._vec(kind, topic_id, mono_ns, wall_ns, 0, None, mv, mv.nbytes // 8)

    def task_state(self, t: S.TaskState, topic: str = "/controller/task_state") -> bool:
        return self._opaque((_TASK, topic, (t.mono_ns, t.wall_ns, t.cycle, t.X, t.X_c, t.X_d, t.F_d,
                                         dict(t.internals))))

    def task_state_packed(self, topic: str, mono_ns: int, wall_ns: int, cycle: int,
                          layout: tuple[tuple[str, int], ...], values: Any) -> bool:
        """A TaskState as one float64 buffer (`layout`: each vector's name and length, in
        buffer order; X, X_c, X_d, F_d become the fields, the rest the internals). The
        writer process splits it: the control loop pays one copy, not a tuple per vector."""
        mv = memoryview(values).cast("B")
        last = self._last_task
        if last is not None and last[0] is layout and last[1] == topic:
            tid = last[2]  # the same layout object as last cycle: no hash of its 17 pairs
        else:
            tid = self._topic_id(_TASK_PACKED, topic, layout)
            self._last_task = (layout, topic, tid)
        if mv.nbytes != self._task_bytes[tid]:
            raise ConfigError(f"packed task state on {topic}: {mv.nbytes} bytes, the layout "
                              f"wants {self._task_bytes[tid]}")
        return self._vec(_TASK_PACKED, tid, mono_ns, wall_ns, cycle, None, mv, mv.nbytes // 8)

    def event(self, kind: str, message: str, *, level: str = "info", process: str = "",
              count: int = 1) -> bool:
        ev = S.Event(time.monotonic_ns(), time.time_ns(), kind, level, process, message, count)
        return self._opaque((_EVENT, _EVENT_FIELDS(ev)))

    def generic(self, topic: str, schema_name: str, obj: Mapping[str, Any], log_time_ns: int) -> bool:
        """Any JSON object on `topic` with a schema of `schemas.SCHEMAS` (encoded here: such
        records are rare, and a bad object then fails in the caller, not in the writer)."""
        if schema_name not in S.SCHEMAS:
            raise ConfigError(f"generic record on {topic}: unknown schema {schema_name!r}")
        return self._opaque((_GENERIC, topic, schema_name, S.encode_json(obj), log_time_ns))

    # ------------------------------------------------------------------ shipping
    def _ship_nowait(self) -> None:
        if self._ship_lock.acquire(blocking=False):
            try:
                self._ship()
            finally:
                self._ship_lock.release()

    def _ship(self) -> None:
        """Hand what the ring holds to the pipe (caller holds _ship_lock): one raw message per
        contiguous part, written straight from the ring, no serialisation. The ring bytes are
        freed (tail moves) only once the pipe took them; while the pipe is full the records
        wait in the ring, so a slow writer never blocks the loop."""
        for _ in range(2):  # a wrapped ring is two parts
            self._drain()
            if self._out:
                return  # pipe full: the timer thread retries
            with self._ring_lock:
                head, tail, wrap = self._head, self._tail, self._wrap
                enq, dropped = self.enqueued, self.dropped
                self._shipped_enq = enq
            if wrap is not None and tail == wrap:
                with self._ring_lock:
                    self._tail, self._wrap = 0, None
                tail, wrap = 0, None
            end = head if wrap is None else wrap
            if end == tail:
                return
            self._written_seen = self._read_status()[0]
            self._enq_limit = self._written_seen + self._queue_max
            in_flight = enq - self._written_seen
            if in_flight > self.queue_high_water:
                self.queue_high_water = in_flight
            head_bytes = W.MSG_HEADER.pack(W.RAW_HEAD.size + end - tail, W.CODEC_RAW) + W.RAW_HEAD.pack(
                enq, dropped, self.queue_high_water)
            self._out.append((head_bytes, -1))
            self._out.append((self._ring_view[tail:end], end))
            self._last_ship_ns = time.monotonic_ns()
        self._drain()

    def _drain(self) -> None:
        out = self._out
        try:
            while out:
                buf, new_tail = out[0]
                n = os.write(self._fd, buf[self._out_off:])
                self._out_off += n
                if self._out_off >= len(buf):
                    out.popleft()
                    self._out_off = 0
                    if new_tail >= 0:
                        with self._ring_lock:
                            self._tail = new_tail
        except BlockingIOError:
            return  # pipe full: the timer thread or the next batch retries
        except OSError as exc:  # BrokenPipe: the writer died
            self._check_child()
            if self._error is None:
                self._error = RecordingError(f"writer process of {self.path} is gone: {exc}")
            out.clear()
            self._out_off = 0
            log.error("recorder %s: %s", self.path, self._error)

    def _run_timer(self) -> None:
        interval_s = self.config.ship_interval_ms * 1e-3
        while not self._stop.wait(interval_s):
            if self._head != self._tail or self._out:
                with self._ship_lock:
                    self._ship()
            if self._error is None:
                self._check_child()

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Ship everything, let the writer write final stats and finish the file."""
        if self._closed:
            return
        self._closing = True
        self._stop.set()
        self._timer.join()
        self._closed = True
        with self._ship_lock:
            self._ship()
            if self._error is None:
                os.set_blocking(self._fd, True)
                self._ship()  # blocking now: everything left in the ring goes
                self._out.append((W.encode_message(("X", self.enqueued, self.dropped,
                                                    self.queue_high_water)), -1))
                self._drain()
        with contextlib.suppress(OSError):
            self._pipe.close()
        rc = self._proc.wait()
        self._check_child()
        if self._error is None and rc != 0:
            self._error = RecordingError(f"writer process exited with code {rc}")
        self._status_final = self._read_status()
        with contextlib.suppress(OSError, ValueError):
            os.close(self._status_fd)
        if self._error is not None:
            raise RecordingError(f"recording {self.path} failed: {self._error}; "
                                 "recover the readable part with hil.recording.recover") from self._error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # Never closed (a crash path): end the writer's input, so it writes what it got and
        # leaves a truncated file, as after a SIGKILL.
        with contextlib.suppress(Exception):
            if not self._closed:
                self._pipe.close()
