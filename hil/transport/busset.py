"""Several named python-can buses read as one stream, and every frame handed to the recorder.

A process of the HIL owns one bus per layout bus ("can0", "can1", ...). With one bus the
reader receives on the bus directly (no thread hop: on this 2-vCPU machine waking
another thread costs more than the frame), through the declared batch interface
(`hil.transport.batch.BatchBus`): ZenohBus hands over all frames of one transport message
at once, so a cycle's eight feedback frames cost one trip through the bus layers instead
of eight; a plain bus gives one frame per call. With several, one reader thread per bus feeds
a single queue, so the node's loop still blocks on one call. Every frame received or sent
goes to the optional Recorder with its monotonic and wall-clock times and, where the
transport stamps one (SocketCAN's kernel time), the hardware/kernel timestamp.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping

import can

from hil.errors import TransportError
from hil.recording.recorder import Recorder
from hil.transport.batch import BatchBus, recv_batch, send_batch, wait_for_peer

log = logging.getLogger(__name__)


class RecordedBus(BatchBus):
    """A python-can Bus that hands every frame it sends or receives to a Recorder.

    Wrapping at the Bus API means third-party users of the bus (canopen's SDO client during
    set-up) are recorded too, not only the node's own cyclic frames. The batch interface is
    forwarded to `inner` (`hil.transport.batch`), recorded the same way.
    """

    def __init__(self, inner: can.BusABC, recorder: Recorder, name: str, process: str) -> None:
        self.inner = inner
        self._recorder = recorder
        self._rx = recorder.frame_channel(name, "rx", process)
        self._tx = recorder.frame_channel(name, "tx", process)
        self.channel_info = f"recorded:{inner.channel_info}"
        super().__init__(channel=name)

    # A sent frame is stamped BEFORE it goes out: the reply can be received (and stamped by
    # a reader thread) before send() returns, and the recording's time order must keep the
    # cause first.

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now_m, now_w = time.monotonic_ns(), time.time_ns()
        self.inner.send(msg, timeout)
        self._recorder.frame(self._tx, msg, now_m, now_w)

    def send_batch(self, msgs: list[can.Message]) -> None:
        now_m, now_w = time.monotonic_ns(), time.time_ns()
        send_batch(self.inner, msgs)
        self._recorder.frames(self._tx, msgs, now_m, now_w)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.inner.recv(timeout)
        if msg is not None:
            # SocketCAN stamps frames with the kernel's receive time (SO_TIMESTAMPNS).
            hw_ns = int(msg.timestamp * 1e9) if msg.timestamp else None
            self._recorder.frame(self._rx, msg, time.monotonic_ns(), time.time_ns(), hw_ns)
        return msg, True

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        msgs = recv_batch(self.inner, timeout)
        if msgs:
            now_m, now_w = time.monotonic_ns(), time.time_ns()
            self._recorder.frames(self._rx, msgs, now_m, now_w,
                                  [int(m.timestamp * 1e9) if m.timestamp else None for m in msgs])
        return msgs

    def wait_for_peer(self, timeout_s: float) -> bool:
        return wait_for_peer(self.inner, timeout_s)

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


class BusSet:
    """Named buses of one process; `recv` returns (bus name, frame) or None on timeout.

    With several buses, reader threads start on the first `recv()`, so set-up code that
    uses a bus directly (`bus(name)`, e.g. canopen's SDO client) before that sees every frame.
    """

    def __init__(self, buses: Mapping[str, can.BusABC], *, recorder: Recorder | None = None,
                 process: str = "") -> None:
        if not buses:
            raise TransportError("BusSet needs at least one bus")
        self.recorder = recorder
        self.process = process
        self.buses: dict[str, can.BusABC] = {
            name: (RecordedBus(b, recorder, name, process) if recorder is not None else b)
            for name, b in buses.items()
        }
        self.names = tuple(self.buses)
        self._single = self.buses[self.names[0]] if len(self.names) == 1 else None
        self._ready: deque[can.Message] = deque()
        self._front: deque[tuple[str, can.Message]] = deque()  # several buses: `unread` frames
        self._queue: queue.SimpleQueue[tuple[str, can.Message]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.sent = 0
        self.received = 0

    def bus(self, name: str) -> can.BusABC:
        return self.buses[name]

    def _start_readers(self) -> None:
        for name in self.names:
            t = threading.Thread(target=self._reader, args=(name,), name=f"rx-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def _reader(self, name: str) -> None:
        bus = self.buses[name]
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.05)
            except (can.CanError, OSError, ValueError) as exc:
                if self._stop.is_set():
                    return
                log.error("bus %s: receive failed: %s", name, exc)
                time.sleep(0.01)
                continue
            if msg is not None:
                self._queue.put((name, msg))

    def recv(self, timeout_s: float | None) -> tuple[str, can.Message] | None:
        if self._single is not None:
            if self._ready:
                self.received += 1
                return self.names[0], self._ready.popleft()
            msgs = recv_batch(self._single, timeout_s)
            if not msgs:
                return None
            if len(msgs) > 1:
                self._ready.extend(msgs[1:])
            self.received += 1
            return self.names[0], msgs[0]
        if self._front:
            self.received += 1
            return self._front.popleft()
        if not self._threads:
            self._start_readers()
        try:
            item = self._queue.get(timeout=timeout_s) if timeout_s is None or timeout_s > 0 \
                else self._queue.get_nowait()
        except queue.Empty:
            return None
        self.received += 1
        return item

    def recv_batch(self, timeout_s: float | None) -> tuple[str, list[can.Message]] | None:
        """Like `recv`, but every frame one transport message brought at once: (bus name,
        frames in arrival order), or None on timeout. With several buses, one frame at a
        time (the reader threads' queue holds frames, not transport messages). A caller
        that stops part-way hands the rest back with `unread`, so `recv` sees them next."""
        if self._single is not None:
            if self._ready:
                msgs = list(self._ready)
                self._ready.clear()
            else:
                msgs = recv_batch(self._single, timeout_s)
                if not msgs:
                    return None
            self.received += len(msgs)
            return self.names[0], msgs
        item = self.recv(timeout_s)
        return None if item is None else (item[0], [item[1]])

    def unread(self, bus_name: str, msgs: list[can.Message]) -> None:
        """Give back frames of a `recv_batch` not used yet: the next receive returns them
        first, in their order."""
        if not msgs:
            return
        self.received -= len(msgs)
        if self._single is not None:
            self._ready.extendleft(reversed(msgs))
            return
        self._front.extendleft(reversed([(bus_name, m) for m in msgs]))

    def wait_for_peer(self, bus_name: str, timeout_s: float) -> bool:
        """Wait until a peer listens on the bus (Zenoh discovery), through every wrapper."""
        return wait_for_peer(self.buses[bus_name], timeout_s)

    def send(self, bus_name: str, msg: can.Message) -> None:
        try:
            self.buses[bus_name].send(msg)
        except can.CanError as exc:
            raise TransportError(f"bus {bus_name}: send of 0x{msg.arbitration_id:X} failed: {exc}") from exc
        self.sent += 1

    def send_all(self, bus_name: str, msgs: Iterable[can.Message]) -> None:
        """Send frames back to back (batched into one transport message where possible)."""
        frames = list(msgs)
        if not frames:
            return
        try:
            send_batch(self.buses[bus_name], frames)
        except can.CanError as exc:
            raise TransportError(f"bus {bus_name}: send of {len(frames)} frame(s) failed: {exc}") from exc
        self.sent += len(frames)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        for bus in self.buses.values():
            try:
                bus.shutdown()
            except (can.CanError, OSError) as exc:
                log.warning("bus shutdown failed: %s", exc)
