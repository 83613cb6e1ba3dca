"""Reading recordings, finished or not: typed iteration, truncation reports, recovery.

A finished file (footer, summary, chunk indexes) is read with mcap's indexed reader
(`make_reader`). A file whose writer died (SIGKILL, power loss, disk full) has no
summary: `make_reader` fails on it and the non-seeking reader yields nothing in
log-time order. Then this module walks the file record by record as
`mcap.stream_reader.StreamReader` does, but with its own framing (opcode + length) so it
knows the byte offset of every record: it keeps every complete record, checks each
chunk's CRC, skips a damaged chunk whose framing is intact (reporting it), and stops at
the first record that runs past the end of the file or has an impossible length. The
result names the offset where the file breaks and how much was recovered;
`open_recording(strict=True)` raises `TruncatedRecordingError` instead.
`recover(src, dst)` rewrites the readable part into a finished, indexed MCAP.

Messages come out of chunks through this module's own parser (`_split_chunk`: one
`struct.unpack_from` per message record, the chunk decompressed once), not mcap's
record-by-record stream reads, which cost most of a report's time; a finished file's
iterators also skip every chunk whose message index names none of the wanted channels.
The output, order included, is what `make_reader().iter_messages(log_time_order=False)`
gives (tested against it). A finished file is not checked when it is opened (that would cost
a full read; `verify=True` and `strict=True` do check it); if one of its chunks then turns
out damaged, the iterator skips it (then and in later passes), goes on with the next chunk
the summary names, logs a warning and records the damage in `Recording.report`.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import can
import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import MAGIC_SIZE
from mcap.writer import CompressionType, IndexType, Writer

from hil.errors import RecordingError, TruncatedRecordingError
from hil.recording import schemas as S

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_REC_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time

# Record classes for the opcodes this scanner parses itself; others are skipped by length.
_RECORD_TYPES: dict[int, Any] = {
    Opcode.HEADER: Header,
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.CHUNK: Chunk,
    Opcode.METADATA: Metadata,
    Opcode.ATTACHMENT: Attachment,
    Opcode.DATA_END: DataEnd,
    Opcode.FOOTER: Footer,
}


@dataclass(frozen=True)
class Damage:
    offset: int  # byte offset of the record that could not be read
    reason: str


@dataclass(frozen=True)
class ReadReport:
    """What could be read from a recording and where it breaks."""

    path: str
    file_size: int
    finished: bool  # footer + summary present and readable
    readable_until: int | None  # offset of the first byte not recovered; None when finished
    messages_recovered: int
    chunks_recovered: int
    damage: tuple[Damage, ...] = ()

    @property
    def complete(self) -> bool:
        return self.finished and not self.damage

    def describe(self) -> str:
        if self.complete:
            return f"{self.path}: finished MCAP, {self.messages_recovered} messages"
        parts = [f"{self.path}: " + ("finished MCAP" if self.finished else "unfinished MCAP (no summary)")]
        if self.readable_until is not None:
            parts.append(f"readable up to byte {self.readable_until} of {self.file_size}")
        parts += [f"damaged record at byte {d.offset}: {d.reason}" for d in self.damage]
        parts.append(f"{self.messages_recovered} messages in {self.chunks_recovered} chunks recovered")
        return "; ".join(parts)


@dataclass(frozen=True)
class FrameRecord:
    """One recorded frame: the python-can Message (timestamp = application wall time, s;
    channel = bus; is_rx from the direction) and the exact integer-ns times."""

    msg: can.Message
    bus: str
    direction: str
    process: str
    mono_ns: int
    wall_ns: int
    hw_ns: int | None
    log_time_ns: int


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    data: dict[str, Any]


def frame_from_json(d: dict[str, Any], log_time_ns: int) -> FrameRecord:
    msg = can.Message(
        timestamp=d["wall_ns"] / 1e9, arbitration_id=d["can_id"], is_extended_id=d["is_extended"],
        is_remote_frame=d["is_remote"], is_error_frame=d["is_error"], is_fd=d["is_fd"],
        bitrate_switch=d["brs"], error_state_indicator=d["esi"], dlc=d["dlc"],
        data=bytes(d["data"]), channel=d["bus"], is_rx=d["direction"] == "rx", check=False)
    return FrameRecord(msg, d["bus"], d["direction"], d["process"], d["mono_ns"], d["wall_ns"],
                       d.get("hw_ns"), log_time_ns)


@dataclass
class _Scan:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    # (offset, is_chunk) of the records that hold messages, in file order
    message_sources: list[tuple[int, bool]] = field(default_factory=list)
    messages: int = 0
    chunks: int = 0
    damage: list[Damage] = field(default_factory=list)
    readable_until: int | None = None
    footer: bool = False


def _read_record_at(f: io.BufferedReader, offset: int, file_size: int) -> tuple[int, int, bytes]:
    """(opcode, length, body) of the record at `offset`; raises _Break when it cannot be read."""
    f.seek(offset)
    head = f.read(_REC_HEAD.size)
    if len(head) < _REC_HEAD.size:
        raise _Break(f"file ends inside a record header ({len(head)} of 9 bytes)")
    opcode, length = _REC_HEAD.unpack(head)
    end = offset + _REC_HEAD.size + length
    if end > file_size:
        raise _Break(f"record (opcode 0x{opcode:02x}) of {length} bytes runs {end - file_size} bytes "
                     f"past the end of the file")
    body = f.read(length)
    return opcode, length, body


class _Break(Exception):
    pass


# What a record with intact framing but bad content raises while parsed or decompressed
# (lz4 raises RuntimeError, zstandard its own ZstdError).
_CONTENT_ERRORS = (McapError, ValueError, struct.error, UnicodeDecodeError, KeyError, RuntimeError,
                   zstandard.ZstdError)


def _chunk_bytes(chunk: Chunk, validate_crc: bool) -> bytes:
    """A chunk's records, decompressed (and checked against its CRC when asked)."""
    if chunk.compression == "zstd":
        # A garbled frame header could ask for any size: refuse before allocating it.
        size = zstandard.frame_content_size(chunk.data)
        if size not in (-1, chunk.uncompressed_size):
            raise McapError(f"zstd frame says {size} bytes, the chunk header {chunk.uncompressed_size}")
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"chunk compression {chunk.compression!r} is not supported (zstd, lz4 or none)")
    if len(data) != chunk.uncompressed_size:
        raise McapError(f"chunk decompressed to {len(data)} bytes, its header says {chunk.uncompressed_size}")
    if validate_crc and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError(f"chunk CRC mismatch: header 0x{chunk.uncompressed_crc:08x}, "
                        f"data 0x{zlib.crc32(data):08x}")
    return data


def _split_chunk(body: bytes, *, validate_crc: bool, wanted: frozenset[int] | None = None,
                 messages_only: bool = False) -> list[Any]:
    """The Message records (of `wanted` channel ids, or all) of the chunk record whose body
    is `body`, and unless `messages_only` its Schema and Channel records, in record order."""
    data = _chunk_bytes(Chunk.read(ReadDataStream(io.BytesIO(body))), validate_crc)
    out: list[Any] = []
    end_all = len(data)
    off = 0
    head, msg_head = _REC_HEAD, _MSG_HEAD
    msg_op = Opcode.MESSAGE
    while off < end_all:
        if off + head.size > end_all:
            raise McapError(f"chunk record header cut at byte {off} of {end_all}")
        op, length = head.unpack_from(data, off)
        rec = off + head.size  # the record's own body
        end = rec + length
        if end > end_all:
            raise McapError(f"chunk record (opcode 0x{op:02x}) at byte {off} runs {end - end_all} "
                            f"bytes past the chunk's end")
        if op == msg_op:
            if length < msg_head.size:
                raise McapError(f"message record at chunk byte {off}: {length} bytes, "
                                f"shorter than its {msg_head.size}-byte header")
            ch, seq, log_t, pub_t = msg_head.unpack_from(data, rec)
            if wanted is None or ch in wanted:
                out.append(Message(channel_id=ch, sequence=seq, log_time=log_t, publish_time=pub_t,
                                   data=data[rec + msg_head.size:end]))
        elif not messages_only and op in (Opcode.SCHEMA, Opcode.CHANNEL):
            out.append(_RECORD_TYPES[op].read(ReadDataStream(io.BytesIO(data[rec:end]))))
        off = end
    return out


def _count_indexed(f: io.BufferedReader, index_offsets: dict[int, int], file_size: int) -> int | None:
    """Messages a chunk held, from its MessageIndex records (None when one cannot be read)."""
    total = 0
    for off in index_offsets.values():
        try:
            op, _length, body = _read_record_at(f, off, file_size)
            if op != Opcode.MESSAGE_INDEX or len(body) < 6:
                return None
            (n_bytes,) = struct.unpack_from("<I", body, 2)  # after the u16 channel id
        except (_Break, struct.error, OSError):
            return None
        total += n_bytes // 16  # (u64 log time, u64 offset) per message
    return total


# long function: one pass over the records, each opcode's handling next to the framing checks.
def _scan(path: str) -> _Scan:
    sc = _Scan()
    file_size = os.path.getsize(path)
    with open(path, "rb") as f:
        if f.read(MAGIC_SIZE) != MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (bad magic at byte 0)")
        offset = MAGIC_SIZE
        while offset < file_size:
            try:
                opcode, length, body = _read_record_at(f, offset, file_size)
            except _Break as exc:
                sc.damage.append(Damage(offset, str(exc)))
                sc.readable_until = offset
                break
            nxt = offset + _REC_HEAD.size + length
            try:
                if opcode == Opcode.CHUNK:
                    records = _split_chunk(body, validate_crc=True)
                    n = 0
                    for r in records:
                        if isinstance(r, Message):
                            n += 1
                        elif isinstance(r, Schema):
                            sc.schemas[r.id] = r
                        elif isinstance(r, Channel):
                            sc.channels[r.id] = r
                    sc.messages += n
                    sc.chunks += 1
                    if n:
                        sc.message_sources.append((offset, True))
                elif opcode == Opcode.MESSAGE:
                    Message.read(ReadDataStream(io.BytesIO(body)), length)
                    sc.messages += 1
                    sc.message_sources.append((offset, False))
                elif opcode in _RECORD_TYPES:
                    rec = _RECORD_TYPES[opcode].read(ReadDataStream(io.BytesIO(body)))
                    if isinstance(rec, Header):
                        sc.header = rec
                    elif offset == MAGIC_SIZE:
                        raise McapError(f"the first record is opcode 0x{opcode:02x}, not a Header")
                    elif isinstance(rec, Schema):
                        sc.schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        sc.channels[rec.id] = rec
                    elif isinstance(rec, Metadata):
                        sc.metadata.append(rec)
                    elif isinstance(rec, Attachment):
                        sc.attachments.append(rec)
                    elif isinstance(rec, Footer):
                        sc.footer = True
                        f.seek(nxt)
                        tail = f.read(MAGIC_SIZE + 1)
                        if tail != MCAP_MAGIC:
                            # A footer without its trailing magic: the file was cut (or
                            # damaged) in its last bytes; the writer's last write is missing.
                            sc.footer = False
                            sc.damage.append(Damage(nxt, "trailing magic missing or damaged "
                                                    f"({len(tail)} of {MAGIC_SIZE} bytes after "
                                                    "the footer): the file is unfinished"))
                            sc.readable_until = file_size
                            return sc
                        break
                # other opcodes (indexes, statistics, summary offsets) are not needed
            except _CONTENT_ERRORS as exc:
                if offset == MAGIC_SIZE:  # without its Header the file is not an MCAP to trust
                    raise RecordingError(f"{path}: damaged MCAP Header record at byte {offset}: "
                                         f"{type(exc).__name__}: {exc}") from None
                # Framing intact, content bad (CRC, compression, garbled fields): skip this record.
                sc.damage.append(Damage(offset, f"opcode 0x{opcode:02x}, {length} bytes: "
                                                f"{type(exc).__name__}: {exc}"))
            offset = nxt
        else:
            sc.readable_until = file_size
            if not sc.footer:
                sc.damage.append(Damage(file_size, "file ends without a footer (writer did not finish)"))
    return sc


class Recording:
    """An opened recording. Iterators read the file lazily, in file order (for a recording
    of one process that is also log-time order per channel)."""

    def __init__(self, path: str, report: ReadReport, scan: _Scan | None) -> None:
        self.path = path
        self.report = report
        self._scan = scan
        self._chunks: list[tuple[int, dict[int, int]]]
        self._bad_chunks: set[int] = set()  # offsets of a finished file's chunks found damaged
        if scan is None:
            with open(path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                assert summary is not None
                self.schemas = dict(summary.schemas)
                self.channels = dict(summary.channels)
                # Every chunk in the summary's order (mcap's reader's order): its offset and
                # its MessageIndex records' offsets by channel id (empty: no message index).
                self._chunks = [(ci.chunk_start_offset, dict(ci.message_index_offsets))
                                for ci in summary.chunk_indexes]
                self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                self.attachments = list(reader.iter_attachments())
                h = reader.get_header()
                self.profile, self.library = h.profile, h.library
        else:
            self._chunks = []
            self.schemas = dict(scan.schemas)
            self.channels = dict(scan.channels)
            self.metadata = {m.name: dict(m.metadata) for m in scan.metadata}
            self.attachments = list(scan.attachments)
            self.profile = scan.header.profile if scan.header else ""
            self.library = scan.header.library if scan.header else ""

    @property
    def finished(self) -> bool:
        return self.report.finished

    def topics(self) -> list[str]:
        return sorted({c.topic for c in self.channels.values()})

    def schema_name(self, channel: Channel) -> str:
        s = self.schemas.get(channel.schema_id)
        return s.name if s is not None else ""

    def iter_raw(self, topics: Iterable[str] | None = None) -> Iterator[tuple[Channel, Message]]:
        wanted = None if topics is None else set(topics)
        ids = None if wanted is None else frozenset(i for i, c in self.channels.items() if c.topic in wanted)
        channels = self.channels
        size = self.report.file_size
        if self._scan is None:
            with open(self.path, "rb") as f:
                for offset, index_offsets in self._chunks:
                    if offset in self._bad_chunks or (ids is not None and index_offsets
                                                      and ids.isdisjoint(index_offsets)):
                        continue
                    try:
                        _op, _length, body = _read_record_at(f, offset, size)
                        msgs = _split_chunk(body, validate_crc=True, wanted=ids, messages_only=True)
                    except (_Break, *_CONTENT_ERRORS) as exc:
                        self._note_bad_chunk(f, offset, index_offsets, exc)
                        continue
                    for m in msgs:
                        ch = channels.get(m.channel_id)
                        if ch is not None:
                            yield ch, m
            return
        yield from self._iter_scanned(ids)

    def _note_bad_chunk(self, f: io.BufferedReader, offset: int, index_offsets: dict[int, int],
                        exc: BaseException) -> None:
        """A finished file's chunk failed to read: skip it from now on, and say so in `report`
        (the summary still knows every other chunk, so reading goes on after it)."""
        self._bad_chunks.add(offset)
        lost = _count_indexed(f, index_offsets, self.report.file_size)
        r = self.report
        reason = f"chunk: {type(exc).__name__}: {exc}"
        self.report = dataclasses.replace(
            r, chunks_recovered=r.chunks_recovered - 1, damage=(*r.damage, Damage(offset, reason)),
            messages_recovered=r.messages_recovered - (lost or 0))
        log.warning("%s: damaged chunk at byte %d (%s: %s)%s; reading on past it", self.path, offset,
                    type(exc).__name__, exc,
                    f", {lost} messages lost" if lost is not None else ", its message count unknown")

    def _iter_scanned(self, ids: frozenset[int] | None) -> Iterator[tuple[Channel, Message]]:
        """Messages of the scanned file's readable records, in file order."""
        assert self._scan is not None
        channels = self.channels
        size = self.report.file_size
        with open(self.path, "rb") as f:
            for offset, is_chunk in self._scan.message_sources:
                _op, length, body = _read_record_at(f, offset, size)
                if is_chunk:
                    records = _split_chunk(body, validate_crc=True, wanted=ids, messages_only=True)
                else:
                    records = [Message.read(ReadDataStream(io.BytesIO(body)), length)]
                for r in records:
                    ch = channels.get(r.channel_id)
                    if ch is None:
                        continue
                    if ids is None or r.channel_id in ids:
                        yield ch, r

    def iter_messages(self, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        for ch, m in self.iter_raw(topics):
            yield RecordedMessage(ch.topic, self.schema_name(ch), m.log_time, m.publish_time,
                                  json.loads(m.data))

    def _topics_of(self, schema_name: str) -> list[str]:
        return [c.topic for c in self.channels.values() if self.schema_name(c) == schema_name]

    def iter_records(self, schema_name: str) -> Iterator[Any]:
        """Every record of one schema (e.g. schemas.CONTROLLER_CYCLE) as its dataclass."""
        topics = self._topics_of(schema_name)
        if not topics:
            return
        for rm in self.iter_messages(topics):
            yield S.decode_record(schema_name, rm.data)

    def frame_channels(self) -> list[Channel]:
        return [c for c in self.channels.values() if self.schema_name(c) == S.CAN_FRAME]

    def iter_frames(self, bus: str | None = None, direction: str | None = None,
                    process: str | None = None) -> Iterator[FrameRecord]:
        topics = [c.topic for c in self.frame_channels()
                  if (bus is None or c.metadata.get("bus") == bus)
                  and (direction is None or c.metadata.get("direction") == direction)
                  and (process is None or c.metadata.get("process") == process)]
        if not topics:
            return
        for ch, m in self.iter_raw(topics):
            del ch
            yield frame_from_json(json.loads(m.data), m.log_time)

    def controller_cycles(self) -> Iterator[S.ControllerCycle]:
        return self.iter_records(S.CONTROLLER_CYCLE)

    def plant_cycles(self) -> Iterator[S.PlantCycle]:
        return self.iter_records(S.PLANT_CYCLE)

    def events(self) -> Iterator[S.Event]:
        return self.iter_records(S.EVENT)

    def recorder_stats(self) -> list[S.RecorderStats]:
        return list(self.iter_records(S.RECORDER_STATS))


def _is_finished(path: str) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * MAGIC_SIZE + 9:
                return False
            f.seek(-MAGIC_SIZE, os.SEEK_END)
            if f.read(MAGIC_SIZE) != MCAP_MAGIC:
                return False
            f.seek(0)
            summary = make_reader(f).get_summary()
            return summary is not None and bool(summary.chunk_indexes)
    except (McapError, ValueError, struct.error, OSError, KeyError):
        return False


def open_recording(path: str | os.PathLike[str], *, strict: bool = False, verify: bool = False) -> Recording:
    """Open a recording.

    Finished files use the indexed reader (fast): a damaged chunk then shows only when an
    iterator reaches it (skipped, logged, added to `report`). Otherwise, or with
    `verify=True` (which also checks every chunk's CRC up front) or `strict=True`, the file is
    scanned record by record: `strict=True` raises TruncatedRecordingError naming the byte
    offset where it breaks or the first damaged record; the default (lenient) returns a
    Recording of what is readable, with `report` saying what was lost.
    """
    p = os.fspath(path)
    if os.path.isdir(p):
        inside = sorted(n for n in os.listdir(p) if n.endswith(".mcap"))
        hint = f"pass one of its files: {', '.join(os.path.join(p, n) for n in inside)}" if inside \
            else "it holds no .mcap file"
        raise RecordingError(f"recording {p} is a folder; {hint}")
    if not os.path.isfile(p):
        raise RecordingError(f"recording {p} does not exist")
    size = os.path.getsize(p)
    # strict: the caller refuses any damage, so it must be known now, not mid-iteration.
    if not verify and not strict and _is_finished(p):
        try:
            with open(p, "rb") as f:
                summary = make_reader(f).get_summary()
                assert summary is not None
                stats = summary.statistics
                n = stats.message_count if stats else 0
                chunks = len(summary.chunk_indexes)
            return Recording(p, ReadReport(p, size, True, None, n, chunks), None)
        except _CONTENT_ERRORS:
            pass  # damaged where the indexed reader looks (the Header, the summary): scan it
    sc = _scan(p)
    report = ReadReport(p, size, sc.footer, None if (sc.footer and sc.readable_until in (None, size)
                                                    and not sc.damage) else sc.readable_until,
                        sc.messages, sc.chunks, tuple(sc.damage))
    if strict and not report.complete:
        first = sc.damage[0] if sc.damage else Damage(size, "unknown")
        exc = TruncatedRecordingError(
            f"{report.describe()}. First break at byte {first.offset}: {first.reason}. "
            f"Open with strict=False to read the readable part, or rewrite it with "
            f"hil.recording.recover(src, dst)")
        exc.readable_until = first.offset  # type: ignore[attr-defined]
        exc.report = report  # type: ignore[attr-defined]
        raise exc
    return Recording(p, report, sc)


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
            chunk_size: int = 1024 * 1024) -> ReadReport:
    """Rewrite every readable record of `src` into a finished, indexed MCAP at `dst`.

    Returns the report of `src` (what was recovered, where it broke). Schemas, channels,
    metadata and attachments are kept; message log/publish times and sequences are kept.
    """
    if os.path.abspath(src) == os.path.abspath(dst):
        raise RecordingError(f"recover: source and destination are the same file {src}")
    # Scanned: the "recovered" metadata below must say what was lost before it is read.
    rec = open_recording(src, verify=True)
    with open(dst, "wb") as out:
        w = Writer(out, chunk_size=chunk_size, compression=CompressionType.LZ4, index_types=IndexType.ALL)
        w.start(profile=rec.profile, library=rec.library or "hil-iftc recover")
        for name, md in rec.metadata.items():
            w.add_metadata(name, md)
        w.add_metadata("recovered", {"source": os.fspath(src), "report": rec.report.describe()})
        for a in rec.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schema_map: dict[int, int] = {}
        for sid, s in sorted(rec.schemas.items()):
            schema_map[sid] = w.register_schema(s.name, s.encoding, s.data)
        channel_map: dict[int, int] = {}
        for cid, c in sorted(rec.channels.items()):
            channel_map[cid] = w.register_channel(c.topic, c.message_encoding,
                                                  schema_map.get(c.schema_id, 0), dict(c.metadata))
        for ch, m in rec.iter_raw():
            w.add_message(channel_map[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return rec.report
