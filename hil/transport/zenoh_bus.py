"""CAN frames over Zenoh, packaged as a python-can interface (`can.Bus(interface="zenoh")`).

One Zenoh key expression per bus: `<key_prefix>/<channel>`, default `hil/can/<channel>`.
Every ZenohBus publishes its frames there and subscribes to it, so any number of buses on the
same channel behave like nodes on one CAN bus: everyone sees every frame but its own.

Wire format: `hil.transport.zenoh_codec` (a 28-byte header + data per frame).
A sender may also put several frames in one sample (`send_batch`, used for the frames a
node sends back to back in one control cycle): u8 version (2), u8 reserved, u16 count, then
`count` version-1 frames, each self-delimiting by its data length, the whole sample packed
and unpacked by one struct call (`zenoh_codec.SampleCodec`). They arrive
as separate frames, in order; one sample instead of N saves N-1 puts and callback wake-ups.
A batch larger than `MAX_SAMPLE_BYTES` goes out as several samples (see
`zenoh_config`: the lowlatency transport loses bursts of large samples).

Received samples are validated (size, version, flags, python-can's own `Message` checks,
CAN FD lengths); a malformed one is counted (`stats().rx_malformed`) and logged, never raised.

Timestamps. The sender's timestamp is the message's own `msg.timestamp` when the application
set one (> 0), otherwise the wall-clock time of `send()`; it travels with the frame and
arrives as `ZenohMessage.sender_timestamp_ns`. The receiver sets `msg.timestamp` as python-can
interfaces do: float seconds on the `time.time()` clock, taken when the Zenoh sample reached
this process (like a SocketCAN software receive timestamp). `preserve_timestamps=True`
puts the sender's timestamp into `msg.timestamp` instead (as python-can's virtual bus does).

Receiving never polls: the Zenoh callback only copies the sample's bytes into a
`queue.SimpleQueue` (one item per sample, so a batch of frames wakes the reader once), and
`_recv_internal` blocks on it with the timeout (polling would cost the GIL's 5 ms switch
interval per frame), then decodes and validates in the reader's thread. Decoding in the
callback held the GIL while the woken reader waited for it, up to the switch interval per
frame of a batch. Frames of this bus itself (a shared session delivers them locally) are
recognised by the sender id in the raw header and dropped without decoding; with a session
of its own, or as the only bus of its key on a shared session, a bus does not even get them
(Zenoh `Locality.REMOTE`): local delivery runs our callback inside our own `put`. `send()` uses a reliable, blocking-congestion publisher, so frames from
one sender arrive complete and in order; its `timeout` is not enforceable through Zenoh's
put and is ignored (put blocks only while Zenoh's transmit queue is full).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
import weakref
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import zenoh
from can.bus import CanProtocol

from hil.errors import ConfigError
from hil.transport import zenoh_config as zc
from hil.transport.batch import BatchBus
from hil.transport.zenoh_codec import (  # noqa: F401  (the codec's names, re-exported)
    _SENDER_OFFSET,
    BATCH_HEADER,
    BATCH_VERSION,
    FD_LENGTHS,
    FLAG_BRS,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_RTR,
    HEADER,
    HEADER_SIZE,
    MAX_SAMPLE_BYTES,
    WIRE_VERSION,
    SampleCodec,
    ZenohMessage,
    _chunks,
    decode_frame,
    encode_batch,
    encode_frame,
    frame_problem,
    message_flags,
    split_batch,
)

log = logging.getLogger(__name__)

DEFAULT_KEY_PREFIX = "hil/can"
DEFAULT_RX_QUEUE_SIZE = 65536
# Options python-can's config loading may hand every interface; they describe the physical
# bus (used by the bus-load model) and have no effect on a Zenoh transport.
_PHYSICAL_OPTIONS = frozenset(("bitrate", "data_bitrate", "timing", "sjw", "tseg1", "tseg2",
                               "sample_point", "f_clock"))


# Buses per (shared session, key expression) in this process: only when there are several
# must a publisher deliver locally (Locality.ANY); see ZenohBus._declare_publisher.
_LOCAL_BUSES: dict[tuple[int, str], list[weakref.ref[ZenohBus]]] = {}
_LOCAL_LOCK = threading.Lock()


@dataclass(frozen=True)
class ZenohBusStats:
    tx_frames: int
    rx_frames: int  # delivered to the reader (decoded, validated, passed the filters)
    rx_malformed: int  # payload failed validation (dropped, logged)
    rx_own_dropped: int  # our own frames seen again (shared session, routing loop)
    rx_fd_dropped: int  # CAN FD frames seen by a bus opened with fd=False
    rx_queue_full: int  # dropped because the receive queue was full
    rx_lost: int  # sequence-number gaps: frames another sender sent that never arrived


def _as_bool_option(value: object) -> bool | None:
    """A bus option from python-can's config (a string there, a bool in code)."""
    if value is None or isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"ZenohBus lowlatency={value!r}: expected true or false")


class ZenohBus(BatchBus):  # the batch interface, declared (hil.transport.batch)
    """A python-can bus whose frames travel over Zenoh (see the module docstring).

    :param channel: bus name; the key expression is `<key_prefix>/<channel>`.
    :param listen, connect: Zenoh endpoints (list or comma-separated string). With neither
        (and no `zenoh_config` or `session`), the first bus on the host listens on
        tcp/127.0.0.1:7447 and later ones connect to it (`zenoh_config.default_endpoints`).
    :param mode: "peer" (default), "client" or "router".
    :param zenoh_config: path of a user Zenoh config file (json5): routers, TLS, access
        control. Our defaults are then not applied, except multicast scouting off unless
        the file enables it.
    :param allow_remote: accept non-loopback endpoints (bridging to another host).
    :param session: an open `zenoh.Session` to share (it is not closed by `shutdown()`).
    :param receive_own_messages: also receive this bus's own frames (is_rx=False), as
        python-can's SocketCAN does; default False.
    :param preserve_timestamps: deliver the sender's timestamp as `msg.timestamp`.
    :param fd: accept CAN FD frames (python-can's convention: default False; an FD frame is
        then refused on send and dropped on receive).
    :param rx_queue_size: receive queue bound; frames beyond it are dropped and counted.
    :param express: Zenoh express (no batching). Off: measured 10x lower throughput, no
        latency gain.
    :param lowlatency: Zenoh's lowlatency unicast transport for a session this bus opens
        (None: on, unless `zenoh_config` is given; see `hil.transport.zenoh_config`).
    """

    # long function: one option per python-can/Zenoh setting, validated where it is read.
    def __init__(
        self,
        channel: Any = "bus0",
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        listen: str | Iterable[str] | None = None,
        connect: str | Iterable[str] | None = None,
        mode: str | None = None,
        zenoh_config: str | Path | None = None,
        allow_remote: bool = False,
        session: zenoh.Session | None = None,
        key_prefix: str = DEFAULT_KEY_PREFIX,
        receive_own_messages: bool = False,
        preserve_timestamps: bool = False,
        fd: bool = False,
        rx_queue_size: int = DEFAULT_RX_QUEUE_SIZE,
        express: bool = False,
        lowlatency: bool | None = None,
        **kwargs: Any,
    ) -> None:
        self._closed = True  # until fully open, so shutdown() after a failed init is safe
        self._filters = can_filters or None  # read by _on_sample, which may run before super().__init__
        unknown = sorted(set(kwargs) - _PHYSICAL_OPTIONS)
        if unknown:
            log.warning("ZenohBus %s ignores options it does not know: %s", channel, unknown)
        self.bitrate = kwargs.get("bitrate")
        self.data_bitrate = kwargs.get("data_bitrate")
        if channel is None or str(channel) == "":
            raise ConfigError("ZenohBus needs a channel name (it becomes the key expression)")
        self.channel_name = str(channel)
        self.key_expr = f"{key_prefix.rstrip('/')}/{self.channel_name}"
        try:
            zenoh.KeyExpr(self.key_expr)
        except zenoh.ZError as exc:
            raise ConfigError(f"ZenohBus channel {channel!r}: {self.key_expr!r} is not a valid "
                              f"Zenoh key expression ({exc})") from exc
        if any(c in self.key_expr for c in "*$?#"):
            raise ConfigError(f"ZenohBus channel {channel!r} must be a plain key, no wildcards")
        if rx_queue_size <= 0:
            raise ConfigError(f"ZenohBus rx_queue_size must be > 0, got {rx_queue_size}")

        self.receive_own_messages = bool(receive_own_messages)
        self.preserve_timestamps = bool(preserve_timestamps)
        self.fd = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if self.fd else CanProtocol.CAN_20
        self._rx_queue_size = int(rx_queue_size)
        # Items: (raw sample bytes, arrival time) from the callback, a decoded own frame
        # (receive_own_messages), or None (shutdown).
        self._queue: queue.SimpleQueue[tuple[bytes, float] | ZenohMessage | None] = queue.SimpleQueue()
        self._pending: deque[ZenohMessage] = deque()  # decoded, not yet returned by recv
        self.sender_id = int.from_bytes(os.urandom(8), "little") or 1
        self._sender_bytes = self.sender_id.to_bytes(8, "little")
        self._seq = 0
        self._codec = SampleCodec()  # one struct call per sample, shapes cached
        self._tx_lock = threading.Lock()
        self._last_seq: dict[int, int] = {}
        self._matching = threading.Event()
        self._tx_frames = 0
        self._rx_frames = 0
        self._rx_malformed = 0
        self._rx_own = 0
        self._rx_fd_dropped = 0
        self._rx_full = 0
        self._rx_lost = 0

        self._owns_session = session is None
        if session is None:
            if listen is None and connect is None and zenoh_config is None:
                eps = zc.default_endpoints()
                listen, connect = eps.listen, eps.connect
            cfg = zc.zenoh_config(mode=mode, listen=listen, connect=connect,
                                  config_file=zenoh_config, allow_remote=allow_remote,
                                  lowlatency=_as_bool_option(lowlatency))
            self._endpoints = f"listen={zc.config_summary(cfg)['listen']} connect={zc.config_summary(cfg)['connect']}"
            try:
                session = zenoh.open(cfg)
            except zenoh.ZError as exc:
                raise can.CanInitializationError(
                    f"ZenohBus {self.channel_name}: could not open the Zenoh session "
                    f"({self._endpoints}): {exc}. Is the port in use or the peer's "
                    "address wrong?") from exc
        else:
            self._endpoints = "shared session"
        self._session = session
        self._express = express
        self._local = False
        self._local_key = (id(session), self.key_expr)
        try:
            with _LOCAL_LOCK:
                peers = self._register_local() if not self._owns_session else []
                self._local = bool(peers)
                self._publisher, self._matching_listener = self._declare_publisher(local=self._local)
                for peer in peers:
                    peer._redeclare_local()
            self._subscriber = session.declare_subscriber(self.key_expr, self._on_sample)
        except zenoh.ZError as exc:
            if self._owns_session:
                session.close()
            raise can.CanInitializationError(
                f"ZenohBus {self.channel_name}: could not declare {self.key_expr}: {exc}") from exc
        self.channel_info = f"Zenoh CAN bus {self.key_expr} ({self._endpoints})"
        self._closed = False
        super().__init__(channel=self.channel_name, can_filters=can_filters, **kwargs)

    def _declare_publisher(self, *, local: bool) -> tuple[Any, Any]:
        # REMOTE: our own subscriber never receives our frames (when we own the session, or
        # are the only bus of this key on a shared one). Other buses of the key on the same
        # session must see them: ANY, and the sender-id drop in _on_sample.
        pub = self._session.declare_publisher(
            self.key_expr,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=self._express,
            allowed_destination=zenoh.Locality.ANY if local else zenoh.Locality.REMOTE,
        )
        return pub, pub.declare_matching_listener(self._on_matching)

    def _register_local(self) -> list[ZenohBus]:
        """Add this bus to the registry; return the other open buses of its key (lock held)."""
        refs = [r for r in _LOCAL_BUSES.get(self._local_key, []) if (b := r()) is not None and not b._closed]
        peers = [b for r in refs if (b := r()) is not None]
        refs.append(weakref.ref(self))
        _LOCAL_BUSES[self._local_key] = refs
        return peers

    def _redeclare_local(self) -> None:
        """Another bus joined our key on our session: deliver locally from now on."""
        if self._local:
            return
        with self._tx_lock:
            old_pub, old_listener = self._publisher, self._matching_listener
            self._publisher, self._matching_listener = self._declare_publisher(local=True)
            self._local = True
            for entity in (old_listener, old_pub):
                try:
                    entity.undeclare()
                except zenoh.ZError as exc:
                    log.debug("ZenohBus %s: undeclare failed: %s", self.key_expr, exc)

    # -- receive path (Zenoh's thread) -------------------------------------------------
    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            self._matching.set()
        else:
            self._matching.clear()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: as little as possible under the GIL (see the module docstring)."""
        arrival_s = time.time()
        payload = sample.payload.to_bytes()
        if payload[:1] == b"\x02":  # batch: every frame of it comes from one sender
            off = BATCH_HEADER.size + _SENDER_OFFSET
            if payload[off:off + 8] == self._sender_bytes:
                self._rx_own += int.from_bytes(payload[2:4], "little")
                return
        elif payload[_SENDER_OFFSET:_SENDER_OFFSET + 8] == self._sender_bytes:
            self._rx_own += 1
            return
        if self._queue.qsize() >= self._rx_queue_size:
            self._rx_full += int.from_bytes(payload[2:4], "little") if payload[:1] == b"\x02" else 1
            if self._rx_full <= 10 or self._rx_full % 1000 == 0:
                log.warning("ZenohBus %s: receive queue full (%d samples), %d frames dropped so far",
                            self.key_expr, self._rx_queue_size, self._rx_full)
            return
        self._queue.put((payload, arrival_s))

    def _decode_sample(self, payload: bytes, arrival_s: float) -> None:
        """Reader's thread: one sample's frames into `_pending` (validated, counted, filtered),
        a batch unpacked by one struct call (`zenoh_codec.SampleCodec`)."""
        try:
            msgs = self._codec.decode(payload)
        except ValueError as exc:
            self._rx_malformed += 1
            n = self._rx_malformed
            if n <= 10 or n % 1000 == 0:
                log.warning("ZenohBus %s: dropped malformed sample #%d (%d bytes): %s",
                            self.key_expr, n, len(payload), exc)
            return
        for msg in msgs:
            self._accept(msg, arrival_s)

    def _on_payload(self, payload: bytes, arrival_s: float) -> None:
        """One version-1 frame's payload (kept for callers that hand single frames)."""
        self._decode_sample(payload, arrival_s)

    def _accept(self, msg: ZenohMessage, arrival_s: float) -> None:
        if msg.sender_id == self.sender_id:
            self._rx_own += 1
            return
        last = self._last_seq.get(msg.sender_id)
        if last is not None:
            self._rx_lost += (msg.seq - last - 1) & 0xFFFFFFFF
        self._last_seq[msg.sender_id] = msg.seq
        if msg.is_fd and not self.fd:
            self._rx_fd_dropped += 1
            return
        if self._filters is not None and not self._matches_filters(msg):
            return
        msg.timestamp = msg.sender_timestamp_ns / 1e9 if self.preserve_timestamps else arrival_s
        msg.channel = self.channel_name
        self._rx_frames += 1
        self._pending.append(msg)

    def _enqueue(self, msg: ZenohMessage) -> None:
        """An own frame for the reader (receive_own_messages)."""
        if self._queue.qsize() >= self._rx_queue_size:
            self._rx_full += 1
            if self._rx_full <= 10 or self._rx_full % 1000 == 0:
                log.warning("ZenohBus %s: receive queue full (%d), dropped frame #%d",
                            self.key_expr, self._rx_queue_size, self._rx_full)
            return
        self._queue.put(msg)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        # Filtering happens when the reader decodes a sample, with BusABC's own matcher
        # (self._filters is set by set_filters before this hook); recv() re-checks own
        # frames, so frames decoded under older filters are still judged by the current ones.
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError(f"ZenohBus {self.key_expr} is shut down")
        pending = self._pending
        if pending:
            return pending.popleft(), False
        deadline = None if timeout is None or timeout <= 0 else time.monotonic() + timeout
        q = self._queue
        while True:
            try:
                if timeout is not None and timeout <= 0:
                    item = q.get_nowait()
                elif deadline is None:
                    item = q.get()
                else:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return None, False
                    item = q.get(timeout=left)
            except queue.Empty:
                return None, False
            if item is None:  # shutdown() woke us; let any other blocked reader wake too
                q.put(None)
                return None, False
            if isinstance(item, ZenohMessage):  # own frame (receive_own_messages)
                return item, False
            self._decode_sample(*item)
            if pending:
                return pending.popleft(), False

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        """Every frame that is ready, waiting up to `timeout` for the first: the frames of
        one sample (a batch) come back in one call instead of one `recv()` each. Filters
        apply as in `recv()`; own frames (receive_own_messages) are included."""
        msg, _ = self._recv_internal(timeout)
        if msg is None:
            return []
        out = [msg]
        pending = self._pending
        while pending:
            out.append(pending.popleft())
        if self._filters is not None:
            # As recv() judges every frame (own ones too) by the current filters.
            out = [m for m in out if self._matches_filters(m)]
        return out

    # -- transmit path -------------------------------------------------------------------
    def send_batch(self, msgs: list[can.Message]) -> None:
        """Send frames back to back as one Zenoh sample (they arrive as separate frames)."""
        if len(msgs) == 1:
            self.send(msgs[0])
            return
        if not msgs:
            return
        if self._closed:
            raise can.CanOperationError(f"ZenohBus {self.key_expr} is shut down")
        now_ns = time.time_ns()
        if not self.fd:
            for msg in msgs:
                if msg.is_fd:
                    raise can.CanOperationError(
                        f"ZenohBus {self.key_expr} was opened with fd=False; cannot send CAN FD "
                        f"frame 0x{msg.arbitration_id:x}")
        # One sample, packed by one struct call, unless it would be too large for Zenoh's
        # lowlatency transport (then frame by frame into several batches, as before).
        one = BATCH_HEADER.size + sum(HEADER_SIZE + (0 if m.is_remote_frame else len(m.data)) for m in msgs) \
            <= MAX_SAMPLE_BYTES
        with self._tx_lock:
            seq = self._seq
            try:
                if one:
                    payload = self._codec.encode(msgs, self.sender_id, seq, now_ns)
                    samples = [(payload, len(msgs))]
                else:
                    parts: list[bytes] = []
                    for msg in msgs:
                        ts_ns = int(msg.timestamp * 1e9) if msg.timestamp > 0 else now_ns
                        parts.append(encode_frame(msg, self.sender_id, (seq + len(parts)) & 0xFFFFFFFF, ts_ns))
                    samples = [(encode_batch(c) if len(c) > 1 else c[0], len(c)) for c in _chunks(parts)]
                for payload, n in samples:
                    self._publisher.put(payload)
                    self._tx_frames += n
                    seq = (seq + n) & 0xFFFFFFFF
            except zenoh.ZError as exc:
                raise can.CanOperationError(f"ZenohBus {self.key_expr}: put failed: {exc}") from exc
            finally:
                self._seq = seq
        if self.receive_own_messages:
            for payload, _ in samples:
                for own in self._codec.decode(payload):
                    own.is_rx = False
                    # As send(): with preserve_timestamps the timestamp that travelled.
                    own.timestamp = own.sender_timestamp_ns / 1e9 if self.preserve_timestamps \
                        else now_ns / 1e9
                    own.channel = self.channel_name
                    self._enqueue(own)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed:
            raise can.CanOperationError(f"ZenohBus {self.key_expr} is shut down")
        if msg.is_fd and not self.fd:
            raise can.CanOperationError(
                f"ZenohBus {self.key_expr} was opened with fd=False; cannot send CAN FD frame "
                f"0x{msg.arbitration_id:x} (open the bus with fd=True)")
        now_s = time.time()
        ts_ns = int(msg.timestamp * 1e9) if msg.timestamp > 0 else int(now_s * 1e9)
        with self._tx_lock:  # sequence numbers and put order must agree
            payload = encode_frame(msg, self.sender_id, self._seq, ts_ns)
            try:
                self._publisher.put(payload)
            except zenoh.ZError as exc:
                raise can.CanOperationError(f"ZenohBus {self.key_expr}: put failed: {exc}") from exc
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            self._tx_frames += 1
        if self.receive_own_messages:
            own = decode_frame(payload)
            own.is_rx = False
            own.timestamp = ts_ns / 1e9 if self.preserve_timestamps else now_s
            own.channel = self.channel_name
            self._enqueue(own)

    # -- housekeeping ----------------------------------------------------------------------
    def wait_for_peer(self, timeout_s: float) -> bool:
        """Block until another bus subscribes to this channel (Zenoh matching status), so
        frames sent next are not lost to discovery. True when matched within timeout_s."""
        return self._matching.wait(timeout_s)

    def stats(self) -> ZenohBusStats:
        return ZenohBusStats(self._tx_frames, self._rx_frames, self._rx_malformed, self._rx_own,
                             self._rx_fd_dropped, self._rx_full, self._rx_lost)

    @property
    def malformed_count(self) -> int:
        return self._rx_malformed

    def shutdown(self) -> None:
        if self._closed:
            super().shutdown()
            return
        self._closed = True
        super().shutdown()
        with _LOCAL_LOCK:
            refs = [r for r in _LOCAL_BUSES.get(self._local_key, []) if (b := r()) is not None and b is not self
                    and not b._closed]
            if refs:
                _LOCAL_BUSES[self._local_key] = refs
            else:
                _LOCAL_BUSES.pop(self._local_key, None)
        for entity in (self._subscriber, self._matching_listener, self._publisher):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("ZenohBus %s: undeclare failed during shutdown: %s", self.key_expr, exc)
        if self._owns_session:
            self._session.close()
        self._queue.put(None)
