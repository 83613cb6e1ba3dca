"""MCAP recorder: the control thread enqueues tiny tuples, a writer thread encodes and writes.

Why this shape (measured, see ../shared/design/perf-notes.md and bench/bench_recording.py):
`mcap.Writer.add_message` costs ~3 us and finishing a chunk stalls 0.1-0.5 ms, so nothing
of it may run on the control thread. A record call appends one tuple to a bounded
`collections.deque` (~0.2-0.4 us, no lock, no JSON); when the queue holds `queue_max`
items the record is dropped and counted (`dropped`), and the writer thread writes a
`queue_overflow` Event plus a RecorderStats record, so an overflow is never silent.

The writer thread shares the GIL with the control thread. A thread waiting for the GIL
waits up to the switch interval (5 ms) before CPython forces a hand-over, so the writer
works in slices of `slice_records` records and then sleeps briefly, which bounds how
long a waking control thread can wait for the GIL to about one slice (~0.1 ms).

Crash safety: the mcap writer gets an unbuffered file, so every finished chunk reaches
the kernel (the page cache survives a SIGKILL of the process; no fsync needed) the moment
it is written. Chunks end at `chunk_size` bytes or at the latest every `flush_interval_ms`
(or `flush_every_n` records), so a SIGKILL loses at most the unfinished chunk and what
was still queued. `hil.recording.reader.recover` rewrites the rest into a finished file.
Metadata and attachments are written first so they survive too.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import logging
import os
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can
from mcap.writer import CompressionType, IndexType, Writer

from hil.errors import ConfigError, RecordingError
from hil.recording import schemas as S

log = logging.getLogger(__name__)

PROFILE = ""  # no ROS profile: plain JSON channels
LIBRARY = "hil-iftc recorder"

# Queue item kinds (first tuple element); small ints compare fastest.
_FRAME, _CTRL, _PLANT, _JOINT, _WRENCH, _TASK, _EVENT, _GENERIC = range(8)
_FLAGS = S.FRAME_FLAGS
_TEMPLATES = S.FRAME_TEMPLATES


def _tight_timer_slack() -> None:
    """prctl(PR_SET_TIMERSLACK, 1) for the calling thread (Linux; ignored elsewhere)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(29, 1, 0, 0, 0)


class _UnbufferedFile:
    """Write-through file for mcap.Writer: every record it writes goes to the kernel at once.

    A plain `open(..., "wb")` would keep up to 8 KiB in a user-space buffer that a SIGKILL
    throws away, possibly the tail of the last complete chunk. (Passing a raw FileIO does
    not help: mcap.Writer wraps any RawIOBase in a BufferedWriter.)
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._fd = os.open(os.fspath(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        os.close(self._fd)


@dataclass(frozen=True)
class RecorderConfig:
    chunk_size: int = 64 * 1024  # bytes; 0.1-0.3 ms to finish one, ~20 ms of a 1 kHz run
    flush_every_n: int = 0  # finish a chunk after this many records (0: off)
    flush_interval_ms: int = 250  # finish a chunk at least this often (0: off)
    queue_max: int = 200_000  # ~10 s of a 1 kHz 6-joint run
    compression: str = "lz4"  # "lz4" (fast), "zstd" (smaller, slower chunk finish), "none"
    slice_records: int = 32  # writer works this many records, then lets the GIL go
    stats_interval_ms: int = 1000  # how often a RecorderStats record is written
    cpu: int | None = None  # pin the writer thread to this CPU (None: leave as is)

    def __post_init__(self) -> None:
        if self.chunk_size < 1024:
            raise ConfigError(f"Recorder chunk_size={self.chunk_size}: must be >= 1024 bytes")
        if self.queue_max < 1:
            raise ConfigError(f"Recorder queue_max={self.queue_max}: must be >= 1")
        if self.compression not in _COMPRESSION:
            raise ConfigError(f"Recorder compression={self.compression!r}: choose from {list(_COMPRESSION)}")
        if self.slice_records < 1:
            raise ConfigError(f"Recorder slice_records={self.slice_records}: must be >= 1")


_COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}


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

    Thread-safe producers; one writer thread. Use as a context manager or call `close()`.
    Record calls never block and never raise on the control path: after a writer failure
    they drop (and count) records; `close()` then raises the RecordingError.
    """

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
        try:
            self._file = _UnbufferedFile(path)
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from exc
        self._writer = Writer(self._file, chunk_size=cfg.chunk_size,  # type: ignore[arg-type]
                              compression=_COMPRESSION[cfg.compression], index_types=IndexType.ALL)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        now = time.time_ns()
        for name, entries in (metadata or {}).items():
            self._writer.add_metadata(name, {str(k): str(v) for k, v in entries.items()})
        for name, media_type, data in attachments:
            self._writer.add_attachment(create_time=now, log_time=now, name=name,
                                        media_type=media_type, data=bytes(data))
        self._schema_ids: dict[str, int] = {}
        self._topic_ids: dict[str, int] = {}  # generic topics -> mcap channel id
        self._frame_channels: list[FrameChannel] = []
        self._frame_ids: list[int] = []  # FrameChannel.index -> mcap channel id
        self._frame_prefix: list[bytes] = []
        self._channel_lock = threading.Lock()

        self._queue: collections.deque[tuple[Any, ...]] = collections.deque()
        self._append = self._queue.append
        self._queue_max = cfg.queue_max
        self._drop_lock = threading.Lock()
        self.enqueued = 0
        self.dropped = 0
        self.written = 0
        self.flushes = 0
        # Records of finished chunks (on disk, survive a SIGKILL) as of the last timed /
        # counted flush; a lower bound, chunks that fill up also land on disk.
        self.durable = 0
        self.queue_high_water = 0
        self._dropped_reported = 0
        self._closing = False
        self._closed = False
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="hil-recorder", daemon=True)
        self._thread.start()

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
            self._frame_prefix.append(S.frame_prefix(bus, direction, process))
            return ch

    def _put(self, item: tuple[Any, ...]) -> bool:
        q = self._queue
        if len(q) >= self._queue_max or self._error is not None or self._closing:
            with self._drop_lock:
                self.dropped += 1
            return False
        self._append(item)
        self.enqueued += 1
        return True

    def frame(self, channel: FrameChannel, msg: can.Message, mono_ns: int, wall_ns: int,
              hw_ns: int | None = None) -> bool:
        """Record one frame. O(1): stores a reference, so do not mutate `msg` afterwards.

        Returns False if the record was dropped (queue full; counted and reported).
        """
        q = self._queue
        if len(q) >= self._queue_max or self._error is not None or self._closing:
            with self._drop_lock:
                self.dropped += 1
            return False
        self._append((_FRAME, channel.index, msg, mono_ns, wall_ns, hw_ns))
        self.enqueued += 1
        return True

    def controller_cycle(self, c: S.ControllerCycle, wall_ns: int | None = None) -> bool:
        return self._put((_CTRL, c, time.time_ns() if wall_ns is None else wall_ns))

    def plant_cycle(self, p: S.PlantCycle, wall_ns: int | None = None) -> bool:
        return self._put((_PLANT, p, time.time_ns() if wall_ns is None else wall_ns))

    def joint_state(self, js: S.JointState, topic: str = "/joint_state") -> bool:
        return self._put((_JOINT, topic, js))

    def wrench(self, w: S.Wrench, topic: str = "/wrench") -> bool:
        return self._put((_WRENCH, topic, w))

    def task_state(self, t: S.TaskState, topic: str = "/controller/task_state") -> bool:
        return self._put((_TASK, topic, t))

    def event(self, kind: str, message: str, *, level: str = "info", process: str = "",
              count: int = 1) -> bool:
        ev = S.Event(time.monotonic_ns(), time.time_ns(), kind, level, process, message, count)
        return self._put((_EVENT, ev))

    def generic(self, topic: str, schema_name: str, obj: Mapping[str, Any], log_time_ns: int) -> bool:
        """Any JSON object on `topic` with a schema of `schemas.SCHEMAS` (encoded on the writer)."""
        if schema_name not in S.SCHEMAS:
            raise ConfigError(f"generic record on {topic}: unknown schema {schema_name!r}")
        return self._put((_GENERIC, topic, schema_name, obj, log_time_ns))

    @property
    def queue_len(self) -> int:
        return len(self._queue)

    @property
    def error(self) -> BaseException | None:
        return self._error

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Drain the queue, write final stats, finish the file (summary + indexes)."""
        if self._closed:
            return
        self._closing = True
        self._thread.join()
        self._closed = True
        try:
            if self._error is None:
                self._report_overflow()
                self._write_stats()
                self._writer.finish()
        except Exception as exc:
            self._error = exc
        finally:
            self._file.close()
        if self._error is not None:
            raise RecordingError(f"recording {self.path} failed: {self._error}; "
                                 "recover the readable part with hil.recording.recover") from self._error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread
    def _schema(self, name: str) -> int:
        sid = self._schema_ids.get(name)
        if sid is None:
            sid = self._writer.register_schema(name, "jsonschema", S.schema_bytes(name))
            self._schema_ids[name] = sid
        return sid

    def _topic(self, topic: str, schema_name: str) -> int:
        cid = self._topic_ids.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic, "json", self._schema(schema_name))
            self._topic_ids[topic] = cid
        return cid

    def _frame_id(self, index: int) -> int:
        ids = self._frame_ids
        while len(ids) <= index:
            ch = self._frame_channels[len(ids)]
            ids.append(self._writer.register_channel(
                ch.topic, "json", self._schema(S.CAN_FRAME),
                {"bus": ch.bus, "direction": ch.direction, "process": ch.process}))
        return ids[index]

    def _write(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        w = self._writer
        if kind == _FRAME:
            _, idx, m, mono, wall, hw = item
            cid = self._frame_ids[idx] if idx < len(self._frame_ids) else self._frame_id(idx)
            data = m.data if not m.is_remote_frame else b""
            flags = _FLAGS[m.is_extended_id | m.is_fd << 1 | m.bitrate_switch << 2
                           | m.error_state_indicator << 3 | m.is_error_frame << 4
                           | m.is_remote_frame << 5]
            w.add_message(cid, wall, _TEMPLATES[len(data)] % (
                self._frame_prefix[idx], m.arbitration_id, flags, m.dlc, *data, mono, wall,
                b"null" if hw is None else b"%d" % hw), wall)
        elif kind == _CTRL:
            w.add_message(self._topic(S.TOPIC_CONTROLLER_CYCLE, S.CONTROLLER_CYCLE), item[2],
                          S.encode_dataclass(item[1]), item[2])
        elif kind == _PLANT:
            w.add_message(self._topic(S.TOPIC_PLANT_CYCLE, S.PLANT_CYCLE), item[2],
                          S.encode_dataclass(item[1]), item[2])
        elif kind == _JOINT:
            js = item[2]
            w.add_message(self._topic(item[1], S.JOINT_STATE), js.wall_ns, S.encode_joint_state(js), js.wall_ns)
        elif kind == _WRENCH:
            wr = item[2]
            w.add_message(self._topic(item[1], S.WRENCH), wr.wall_ns, S.encode_wrench(wr), wr.wall_ns)
        elif kind == _TASK:
            ts = item[2]
            w.add_message(self._topic(item[1], S.TASK_STATE), ts.wall_ns, S.encode_task_state(ts), ts.wall_ns)
        elif kind == _EVENT:
            ev = item[1]
            w.add_message(self._topic(S.TOPIC_EVENTS, S.EVENT), ev.wall_ns, S.encode_dataclass(ev), ev.wall_ns)
            w.add_message(self._topic(S.TOPIC_LOG, S.FOXGLOVE_LOG), ev.wall_ns, S.encode_foxglove_log(ev), ev.wall_ns)
        else:
            _, topic, schema_name, obj, t = item
            w.add_message(self._topic(topic, schema_name), t, S.encode_json(obj), t)
        self.written += 1

    def _report_overflow(self) -> None:
        dropped = self.dropped
        if dropped != self._dropped_reported:
            delta = dropped - self._dropped_reported
            self._dropped_reported = dropped
            log.warning("recorder %s: queue overflow, %d records dropped (%d in total)",
                        self.path, delta, dropped)
            self._write((_EVENT, S.Event(time.monotonic_ns(), time.time_ns(), "queue_overflow", "error",
                                         "recorder", f"recorder queue full ({self._queue_max}); "
                                         f"{delta} records dropped, {dropped} in total", delta)))
            self._write_stats()

    def _write_stats(self) -> None:
        st = S.RecorderStats(time.monotonic_ns(), time.time_ns(), self.enqueued, self.written,
                             self.dropped, self.queue_high_water, self._queue_max,
                             self._file.tell(), self.flushes)
        self._writer.add_message(self._topic(S.TOPIC_STATS, S.RECORDER_STATS), st.wall_ns,
                                 S.encode_dataclass(st), st.wall_ns)

    def _run(self) -> None:
        cfg = self.config
        _tight_timer_slack()  # so the 20 us GIL-yield sleep lasts ~20 us, not 70
        if cfg.cpu is not None:
            try:
                os.sched_setaffinity(0, {cfg.cpu})  # 0 = this thread on Linux
            except OSError as exc:
                log.warning("recorder: cannot pin writer thread to CPU %d: %s", cfg.cpu, exc)
        q = self._queue
        popleft = q.popleft
        write = self._write
        slice_n = cfg.slice_records
        flush_n = cfg.flush_every_n
        flush_ns = cfg.flush_interval_ms * 1_000_000
        stats_ns = cfg.stats_interval_ms * 1_000_000
        since_flush = 0
        last_flush = last_stats = time.monotonic_ns()
        try:
            while True:
                n = len(q)
                if n > self.queue_high_water:
                    self.queue_high_water = n
                done = 0
                while q and done < slice_n:
                    write(popleft())
                    done += 1
                since_flush += done
                now = time.monotonic_ns()
                if self.dropped != self._dropped_reported:
                    self._report_overflow()
                if stats_ns and now - last_stats >= stats_ns:
                    self._write_stats()
                    last_stats = now
                if since_flush and ((flush_n and since_flush >= flush_n)
                                    or (flush_ns and now - last_flush >= flush_ns)):
                    self._writer.flush()  # finish the chunk: it is on disk (page cache) now
                    self.flushes += 1
                    self.durable = self.written
                    since_flush = 0
                    last_flush = now
                if q:
                    time.sleep(0.00002)  # a slice done: let a waiting control thread take the GIL
                elif self._closing:
                    return
                else:
                    time.sleep(0.002)
        except BaseException as exc:  # keep the failure for close(); producers start dropping
            self._error = exc
            log.error("recorder %s: writer thread failed: %s", self.path, exc)
