"""The recorder's writer PROCESS: JSON encoding and MCAP writing outside the control process.

Why a process (measured on the 2-vCPU VMs, see docs and docs/design.md, Performance): the JSON + `mcap`
writer costs ~5 us per record in Python. As a thread of the control process it held the
GIL most of the time in a lock-step run, and every GIL re-acquisition of the loop thread
(after the FMU step, a queue wait, a Zenoh put) waited for it: lock-step ran at ~0.7x real
time with recording, ~1.2x without. In its own process the writer has its own GIL and
runs at SCHED_IDLE on another CPU (hil.apps._common.open_recorder); the control process
only packs records into a ring and ships its bytes.

Protocol on stdin (the `Recorder` writes it): messages of `u32 length, u8 codec, payload`,
codec b"M" = `marshal`, b"P" = `pickle` (fallback for values marshal cannot carry). Each
payload is a tuple whose first element says what it is:

    ("H", config, metadata, attachments)          first message: open the file
    ("B", enqueued, dropped, high_water, records) a batch of records (tuples, see _write)
    ("X", enqueued, dropped, high_water)          clean close: final stats, finish the file

codec b"R" = raw records: `RAW_HEAD` (enqueued, dropped, high_water), then records packed
back to back in the layouts below, written by the control loop straight into the
recorder's preallocated ring and shipped from there without any serialisation call (see
`hil.recording.recorder`). `RawDecoder` turns them into the same record tuples as a "B"
batch. Hot kinds have fixed layouts (`R_FRAME` + data bytes, `R_CTRL`, `R_PLANT`, `R_VEC`
+ float64 values); everything rare (channel and topic declarations, events, generic
records) is an `R_OPAQUE` record holding a codec byte and a marshal / pickle blob.

Status goes back through a small shared memory block (a memfd whose number is argv[2]):
`STATUS` = written, durable, flushes, bytes, error length, then the error text. The parent
reads it without any thread. End of stdin without "X" means the control process died
(SIGKILL): the writer writes everything it has, ends the chunk so it is on disk, and
exits WITHOUT finishing the file (it stays truncated, as after any crash; `recover`
rewrites it into a finished one). A SIGKILL of the control process therefore loses only
the records it had not yet shipped (at most one batch, far less than a chunk).

Chunks end at `chunk_size` bytes or every `flush_interval_ms` (or `flush_every_n` records),
so a SIGKILL of the writer itself loses at most the unfinished chunk.
"""

from __future__ import annotations

import array
import contextlib
import ctypes
import marshal
import mmap
import os
import pickle
import select
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from mcap.writer import CompressionType, IndexType, Writer

from hil.recording import schemas as S

PROFILE = ""  # no ROS profile: plain JSON channels
LIBRARY = "hil-iftc recorder"

# Record kinds (first tuple element); small ints compare fastest.
FRAME, CTRL, PLANT, JOINT, WRENCH, TASK, EVENT, GENERIC, CHANNEL, TASK_PACKED, POSE = range(11)
COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}

MSG_HEADER = struct.Struct("<IB")  # payload length, codec
CODEC_MARSHAL = ord("M")
CODEC_PICKLE = ord("P")
CODEC_RAW = ord("R")

# Raw records (little-endian, unaligned). NO_NS stands for None in an optional ns field.
NO_NS = -(1 << 63)
RAW_HEAD = struct.Struct("<qqq")  # enqueued, dropped, high_water
# kind, channel index, can id, flag bits, dlc, data length, mono, wall, hw (NO_NS: none); data
R_FRAME = struct.Struct("<BHIBBBqqq")
# kind, the ControllerCycle fields (feedback_complete_ns NO_NS: none), wall ns of the record
R_CTRL = struct.Struct("<Bqqqqq?qqqq")
R_PLANT = struct.Struct("<Bqqqq")  # kind, the PlantCycle fields, wall ns
# kind, topic id, mono, wall, cycle (task state; 0 otherwise), value count; float64 values.
# JointState: position, velocity, effort; Wrench: force, torque; TaskState: the packed buffer;
# Pose (foxglove.FrameTransform, extra = (parent, child)): translation xyz, rotation xyzw.
R_VEC = struct.Struct("<BHqqqI")
R_OPAQUE = struct.Struct("<BIB")  # kind OPAQUE, blob length, codec; blob
OPAQUE = 255
TOPIC = "T"  # opaque ("T", topic id, kind, topic, extra): names / frame id / task layout
STATUS = struct.Struct("<qqqqq")  # written, durable, flushes, bytes written, error text length
STATUS_SIZE = 4096
_ERROR_OFFSET = STATUS.size

_FLAGS = S.FRAME_FLAGS
_TEMPLATES = S.FRAME_TEMPLATES


def unpack_task_state(mono_ns: int, wall_ns: int, cycle: int, layout: tuple[tuple[str, int], ...],
                      values: bytes) -> S.TaskState:
    """A TaskState from `Recorder.task_state_packed`: `values` is float64 native order,
    `layout` names each vector and its length in buffer order."""
    flat = array.array("d")
    flat.frombytes(values)
    if sum(n for _, n in layout) != len(flat):
        raise ValueError(f"packed task state of cycle {cycle}: layout wants "
                         f"{sum(n for _, n in layout)} values, buffer holds {len(flat)}")
    vecs: dict[str, tuple[float, ...]] = {}
    off = 0
    for name, n in layout:
        vecs[name] = tuple(flat[off:off + n])
        off += n
    x, x_c, x_d, f_d = (vecs.pop(k, ()) for k in ("X", "X_c", "X_d", "F_d"))
    return S.TaskState(mono_ns, wall_ns, cycle, x, x_c, x_d, f_d, vecs)


def encode_message(obj: Any) -> bytes:
    """One protocol message; marshal (fast) unless a value needs pickle (e.g. numpy scalars)."""
    try:
        body = marshal.dumps(obj)
        codec = CODEC_MARSHAL
    except ValueError:
        body = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        codec = CODEC_PICKLE
    return MSG_HEADER.pack(len(body), codec) + body


def _tight_timer_slack() -> None:
    """prctl(PR_SET_TIMERSLACK, 1) (Linux; ignored elsewhere)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(29, 1, 0, 0, 0)


class UnbufferedFile:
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


class RecordWriter:
    """Encodes record tuples into MCAP messages (runs in the writer process)."""

    def __init__(self, path: str, config: Mapping[str, Any], metadata: Mapping[str, Mapping[str, str]],
                 attachments: Sequence[tuple[str, str, bytes]]) -> None:
        self.config = dict(config)
        self.path = path
        self._file = UnbufferedFile(path)
        self._writer = Writer(self._file, chunk_size=int(config["chunk_size"]),  # type: ignore[arg-type]
                              compression=COMPRESSION[str(config["compression"])],
                              index_types=IndexType.ALL)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        now = time.time_ns()
        for name, entries in metadata.items():
            self._writer.add_metadata(name, {str(k): str(v) for k, v in entries.items()})
        for name, media_type, data in attachments:
            self._writer.add_attachment(create_time=now, log_time=now, name=name,
                                        media_type=media_type, data=bytes(data))
        self._schema_ids: dict[tuple[str, Any], int] = {}
        self._schema_of: dict[int, tuple[str, bytes]] = {}  # schema id -> name, JSON (live view)
        # Live view (--live): the same messages, as written, to a Foxglove WebSocket server on
        # 127.0.0.1 in this process (off the control path). `_add` writes and serves.
        self._live: dict[int, Any] | None = None
        self._live_server: Any = None
        self._add: Callable[..., None] = self._writer.add_message
        port = config.get("live_port")
        if port is not None:
            import foxglove

            self._live_ctx = foxglove.Context()
            self._live_server = foxglove.start_server(
                name=f"hil {os.path.basename(path)}", host="127.0.0.1", port=int(port),
                context=self._live_ctx)
            self._live = {}
            self._add = self._add_live
        self._topic_ids: dict[str, int] = {}
        self._frame_ids: dict[int, int] = {}  # FrameChannel.index -> mcap channel id
        self._frame_prefix: dict[int, bytes] = {}
        self.written = 0
        self.flushes = 0
        self.durable = 0
        self.enqueued = 0
        self.dropped = 0
        self.high_water = 0
        self.queue_max = int(config["queue_max"])
        self._dropped_reported = 0

    @property
    def bytes_written(self) -> int:
        return self._file.tell()

    def _schema(self, name: str, internals: tuple[tuple[str, int], ...] | None = None) -> int:
        key = (name, internals)
        sid = self._schema_ids.get(key)
        if sid is None:
            sid = self._writer.register_schema(name, "jsonschema", S.schema_bytes(name, internals))
            self._schema_ids[key] = sid
            self._schema_of[sid] = (name, S.schema_bytes(name, internals))
        return sid

    def _channel(self, topic: str, sid: int, metadata: Mapping[str, str] | None = None) -> int:
        cid = self._writer.register_channel(topic, "json", sid, dict(metadata or {}))
        if self._live is not None:
            import foxglove

            name, data = self._schema_of[sid]
            self._live[cid] = foxglove.Channel(topic, schema=foxglove.Schema(
                name=name, encoding="jsonschema", data=data), message_encoding="json",
                context=self._live_ctx)
        return cid

    def _add_live(self, cid: int, log_time: int, data: bytes, publish_time: int) -> None:
        self._writer.add_message(cid, log_time, data, publish_time)
        assert self._live is not None
        self._live[cid].log(data, log_time=log_time)

    def _topic(self, topic: str, schema_name: str) -> int:
        cid = self._topic_ids.get(topic)
        if cid is None:
            cid = self._channel(topic, self._schema(schema_name))
            self._topic_ids[topic] = cid
        return cid

    def _task_topic(self, topic: str, ts: S.TaskState) -> int:
        """A task state topic's channel, its schema naming the internals of its first record
        (the controller's internals are the same every cycle)."""
        cid = self._topic_ids.get(topic)
        if cid is None:
            names = tuple((k, len(v)) for k, v in ts.internals.items())
            cid = self._channel(topic, self._schema(S.TASK_STATE, names))
            self._topic_ids[topic] = cid
        return cid

    def write_records(self, records: Sequence[tuple[Any, ...]]) -> None:
        add = self._add
        ids = self._frame_ids
        prefix = self._frame_prefix
        n = 0
        for item in records:
            kind = item[0]
            if kind == FRAME:
                _, idx, can_id, bits, dlc, data, mono, wall, hw = item
                add(ids[idx], wall, _TEMPLATES[len(data)] % (
                    prefix[idx], can_id, _FLAGS[bits], dlc, *data, mono, wall,
                    b"" if hw is None else b',"hw_ns":%d' % hw), wall)
            elif kind == CTRL:
                c = S.ControllerCycle(*item[1])
                add(self._topic(S.TOPIC_CONTROLLER_CYCLE, S.CONTROLLER_CYCLE), item[2],
                    S.encode_dataclass(c), item[2])
            elif kind == PLANT:
                p = S.PlantCycle(*item[1])
                add(self._topic(S.TOPIC_PLANT_CYCLE, S.PLANT_CYCLE), item[2], S.encode_dataclass(p), item[2])
            elif kind == JOINT:
                js = S.JointState(*item[2])
                add(self._topic(item[1], S.JOINT_STATE), js.wall_ns, S.encode_joint_state(js), js.wall_ns)
                # The same state as Foxglove's well-known JointStates (filterable by name).
                add(self._topic(S.joint_states_topic(item[1]), S.FOXGLOVE_JOINT_STATES), js.wall_ns,
                    S.encode_foxglove_joint_states(js), js.wall_ns)
            elif kind == WRENCH:
                wr = S.Wrench(*item[2])
                add(self._topic(item[1], S.WRENCH), wr.wall_ns, S.encode_wrench(wr), wr.wall_ns)
            elif kind == TASK:
                ts = S.TaskState(*item[2])
                add(self._task_topic(item[1], ts), ts.wall_ns, S.encode_task_state(ts), ts.wall_ns)
            elif kind == TASK_PACKED:
                ts = unpack_task_state(*item[2])
                add(self._task_topic(item[1], ts), ts.wall_ns, S.encode_task_state(ts), ts.wall_ns)
            elif kind == POSE:
                _, topic, (mono, wall, (parent, child), v) = item
                add(self._topic(topic, S.FOXGLOVE_FRAME_TRANSFORM), wall,
                    S.encode_frame_transform(wall, parent, child, v[:3], v[3:7]), wall)
            elif kind == EVENT:
                self._event(S.Event(*item[1]))
            elif kind == GENERIC:
                _, topic, schema_name, data, t = item
                add(self._topic(topic, schema_name), t, data, t)
            elif kind == CHANNEL:
                _, idx, bus, direction, process = item
                ids[idx] = self._channel(
                    S.frame_topic(bus, direction, process), self._schema(S.CAN_FRAME),
                    {"bus": bus, "direction": direction, "process": process})
                prefix[idx] = S.frame_prefix(bus, direction, process)
                continue  # a declaration, not a record
            else:
                raise ValueError(f"unknown record kind {kind!r}")
            n += 1
        self.written += n

    def _event(self, ev: S.Event) -> None:
        add = self._add
        add(self._topic(S.TOPIC_EVENTS, S.EVENT), ev.wall_ns, S.encode_dataclass(ev), ev.wall_ns)
        add(self._topic(S.TOPIC_LOG, S.FOXGLOVE_LOG), ev.wall_ns, S.encode_foxglove_log(ev), ev.wall_ns)

    def producer_counts(self, enqueued: int, dropped: int, high_water: int) -> None:
        self.enqueued = enqueued
        self.high_water = max(self.high_water, high_water)
        self.dropped = dropped
        if dropped != self._dropped_reported:
            self.report_overflow()

    def report_overflow(self) -> None:
        delta = self.dropped - self._dropped_reported
        if delta == 0:
            return
        self._dropped_reported = self.dropped
        # Counted as a written record, as the thread writer did (written == enqueued + events).
        self._event(S.Event(time.monotonic_ns(), time.time_ns(), "queue_overflow", "error", "recorder",
                            f"recorder queue full ({self.queue_max}); {delta} records dropped, "
                            f"{self.dropped} in total", delta))
        self.write_stats()

    def write_stats(self) -> None:
        st = S.RecorderStats(time.monotonic_ns(), time.time_ns(), self.enqueued, self.written,
                             self.dropped, self.high_water, self.queue_max, self._file.tell(), self.flushes)
        self._add(self._topic(S.TOPIC_STATS, S.RECORDER_STATS), st.wall_ns,
                  S.encode_dataclass(st), st.wall_ns)

    def flush(self) -> None:
        """Finish the current chunk: it is on disk (page cache) now."""
        self._writer.flush()
        self.flushes += 1
        self.durable = self.written

    def finish(self) -> None:
        self.report_overflow()
        self.write_stats()
        self._writer.finish()
        self.stop_live()

    def stop_live(self) -> None:
        if self._live_server is not None:
            self._live_server.stop()
            self._live_server = None

    def close_file(self) -> None:
        self._file.close()


def _decode(codec: int, body: bytes) -> Any:
    return marshal.loads(body) if codec == CODEC_MARSHAL else pickle.loads(body)


class RawDecoder:
    """Raw records -> the record tuples `RecordWriter.write_records` takes. Keeps the topic
    declarations, which come in the same stream before the first record of each topic."""

    def __init__(self) -> None:
        self._topics: dict[int, tuple[int, str, Any]] = {}

    def decode(self, body: bytes | memoryview) -> tuple[int, int, int, list[tuple[Any, ...]]]:
        enq, dropped, high = RAW_HEAD.unpack_from(body, 0)
        out: list[tuple[Any, ...]] = []
        add = out.append
        off = RAW_HEAD.size
        end = len(body)
        topics = self._topics
        while off < end:
            kind = body[off]
            if kind == FRAME:
                _, idx, can_id, bits, dlc, n, mono, wall, hw = R_FRAME.unpack_from(body, off)
                off += R_FRAME.size
                add((FRAME, idx, can_id, bits, dlc, bytes(body[off:off + n]), mono, wall,
                     None if hw == NO_NS else hw))
                off += n
            elif kind in (JOINT, WRENCH, TASK_PACKED, POSE):
                _, tid, mono, wall, cycle, n = R_VEC.unpack_from(body, off)
                off += R_VEC.size
                values = bytes(body[off:off + 8 * n])
                off += 8 * n
                tkind, topic, extra = topics[tid]
                if tkind != kind:
                    raise ValueError(f"raw record kind {kind} on topic id {tid} declared as {tkind}")
                if kind == TASK_PACKED:
                    add((TASK_PACKED, topic, (mono, wall, cycle, extra, values)))
                    continue
                v = struct.unpack(f"<{n}d", values)
                if kind == JOINT:
                    k = n // 3
                    add((JOINT, topic, (mono, wall, extra, v[:k], v[k:2 * k], v[2 * k:])))
                elif kind == POSE:
                    add((POSE, topic, (mono, wall, extra, v)))
                else:
                    add((WRENCH, topic, (mono, wall, extra, v)))
            elif kind == CTRL:
                f = R_CTRL.unpack_from(body, off)
                off += R_CTRL.size
                c = list(f[1:10])
                if c[4] == NO_NS:
                    c[4] = None
                add((CTRL, tuple(c), f[10]))
            elif kind == PLANT:
                f = R_PLANT.unpack_from(body, off)
                off += R_PLANT.size
                add((PLANT, f[1:4], f[4]))
            elif kind == OPAQUE:
                _, n, codec = R_OPAQUE.unpack_from(body, off)
                off += R_OPAQUE.size
                rec = _decode(codec, bytes(body[off:off + n]))
                off += n
                if rec[0] == TOPIC:
                    _, tid, tkind, topic, extra = rec
                    topics[tid] = (tkind, topic, extra)
                else:
                    add(rec)
            else:
                raise ValueError(f"raw record of unknown kind {kind} at byte {off}")
        return enq, dropped, high, out


# long function: the writer process's one receive-decode-write loop; its locals are the hot path.
def serve(in_fd: int, status: mmap.mmap, path: str) -> int:
    """Read messages from `in_fd` until the clean close or end of input; 0 on success."""
    buf = bytearray()
    writer: RecordWriter | None = None
    flush_n = flush_ns = stats_ns = 0
    since_flush = 0
    last_flush = last_stats = time.monotonic_ns()
    closed = False
    eof = False
    raw = RawDecoder()

    def publish() -> None:
        if writer is not None:
            STATUS.pack_into(status, 0, writer.written, writer.durable, writer.flushes,
                             writer.bytes_written, 0)

    while not (closed or eof):
        timeout = None
        if writer is not None and since_flush and flush_ns:
            timeout = max(0.0, (last_flush + flush_ns - time.monotonic_ns()) * 1e-9)
        if writer is not None and stats_ns:
            t_stats = max(0.0, (last_stats + stats_ns - time.monotonic_ns()) * 1e-9)
            timeout = t_stats if timeout is None else min(timeout, t_stats)
        ready, _, _ = select.select([in_fd], [], [], timeout)
        if ready:
            chunk = os.read(in_fd, 1 << 20)
            if not chunk:
                eof = True
            buf += chunk
        off = 0
        wrote = 0
        while len(buf) - off >= MSG_HEADER.size:
            length, codec = MSG_HEADER.unpack_from(buf, off)
            end = off + MSG_HEADER.size + length
            if end > len(buf):
                break
            if codec == CODEC_RAW:
                assert writer is not None, "records before header"
                with memoryview(buf) as mv, mv[off + MSG_HEADER.size:end] as part:
                    # released before `del buf[:off]` below resizes the buffer
                    enq, dropped, high, records = raw.decode(part)
                off = end
                writer.write_records(records)
                wrote += len(records)
                writer.producer_counts(enq, dropped, high)
                continue
            msg = _decode(codec, bytes(buf[off + MSG_HEADER.size:end]))
            off = end
            tag = msg[0]
            if tag == "B":
                assert writer is not None, "batch before header"
                _, enq, dropped, high, records = msg
                writer.write_records(records)
                wrote += len(records)
                writer.producer_counts(enq, dropped, high)
            elif tag == "H":
                _, cfg, metadata, attachments = msg
                writer = RecordWriter(path, cfg, metadata, attachments)
                flush_n = int(cfg["flush_every_n"])
                flush_ns = int(cfg["flush_interval_ms"]) * 1_000_000
                stats_ns = int(cfg["stats_interval_ms"]) * 1_000_000
                cpu = cfg.get("cpu")
                if cpu is not None:
                    with contextlib.suppress(OSError):
                        os.sched_setaffinity(0, {int(cpu)})
                nice = int(cfg.get("writer_nice") or 0)
                if nice > 0:
                    with contextlib.suppress(OSError):
                        os.setpriority(os.PRIO_PROCESS, 0, nice)
                if cfg.get("writer_idle"):
                    # Lowering one's own policy needs no privilege.
                    with contextlib.suppress(OSError, AttributeError):
                        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            elif tag == "X":
                assert writer is not None, "close before header"
                _, enq, dropped, high = msg
                writer.producer_counts(enq, dropped, high)
                closed = True
                break
            else:
                raise ValueError(f"unknown message tag {tag!r}")
        del buf[:off]
        if writer is None:
            continue
        since_flush += wrote
        now = time.monotonic_ns()
        if stats_ns and now - last_stats >= stats_ns:
            writer.write_stats()
            last_stats = now
        if since_flush and (eof or (flush_n and since_flush >= flush_n)
                            or (flush_ns and now - last_flush >= flush_ns)):
            writer.flush()
            since_flush = 0
            last_flush = now
        publish()
    if writer is None:
        return 0
    if closed:
        writer.finish()
    # else: the producer died; everything it shipped is in finished chunks (flushed above),
    # the file stays without summary/footer like any crashed recording.
    writer.stop_live()
    writer.close_file()
    publish()
    return 0


def main(argv: Sequence[str]) -> int:
    path, status_fd = argv[0], int(argv[1])
    _tight_timer_slack()
    status = mmap.mmap(status_fd, STATUS_SIZE)
    try:
        return serve(0, status, path)
    except BaseException as exc:  # report to the producer through the status block, then fail
        text = f"{type(exc).__name__}: {exc}".encode(errors="replace")[:STATUS_SIZE - _ERROR_OFFSET]
        status[_ERROR_OFFSET:_ERROR_OFFSET + len(text)] = text
        written = struct.unpack_from("<q", status, 0)[0]
        STATUS.pack_into(status, 0, written, struct.unpack_from("<q", status, 8)[0],
                         struct.unpack_from("<q", status, 16)[0], struct.unpack_from("<q", status, 24)[0],
                         len(text))
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
