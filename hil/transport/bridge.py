"""Forward CAN frames between two python-can buses (e.g. a SocketCAN bus and a Zenoh bus).

The use case: a real or vcan bus on one host, a Zenoh bus reaching it from another, so the
controller process can run where the drives are not. Per direction one reader thread
blocks in `src.recv(timeout)` and puts frames into a bounded queue; one writer thread takes
them and `dst.send()`s them. The queue decouples a slow destination from the source's
receive buffer; when it is full, frames are dropped and counted (a CAN bus has no
backpressure either), never blocking the reader.

Loops: a frame the bridge sends on bus B must not come back to it from B, so both buses
must have `receive_own_messages` off (checked). The bridge never stamps frames: the
destination bus does what its interface does with `msg.timestamp` (ZenohBus carries it as
the sender timestamp).

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass

import can

from hil.errors import ConfigError

log = logging.getLogger(__name__)

_POLL_TIMEOUT_S = 0.05  # how quickly stop() is noticed; recv blocks, it does not poll


@dataclass(frozen=True)
class BridgeStats:
    forwarded: int  # frames sent on the destination
    dropped_queue_full: int  # frames lost because the queue was full
    send_errors: int  # dst.send() raised (frame lost, logged)


class _Direction:
    def __init__(self, name: str, src: can.BusABC, dst: can.BusABC, queue_size: int) -> None:
        self.name = name
        self.src = src
        self.dst = dst
        self.queue: queue.Queue[can.Message | None] = queue.Queue(maxsize=queue_size)
        self.forwarded = 0
        self.dropped = 0
        self.send_errors = 0
        self.error: BaseException | None = None

    def read_loop(self, stop: threading.Event) -> None:
        try:
            while not stop.is_set():
                msg = self.src.recv(timeout=_POLL_TIMEOUT_S)
                if msg is None:
                    continue
                try:
                    self.queue.put_nowait(msg)
                except queue.Full:
                    self.dropped += 1
                    if self.dropped <= 10 or self.dropped % 1000 == 0:
                        log.warning("bridge %s: queue full, dropped frame #%d", self.name, self.dropped)
        except can.CanError as exc:
            if not stop.is_set():
                self.error = exc
                log.error("bridge %s: receiving failed: %s", self.name, exc)
        finally:
            self.queue.put(None)  # wakes the writer; it exits after draining

    def write_loop(self) -> None:
        while True:
            msg = self.queue.get()
            if msg is None:
                return
            try:
                self.dst.send(msg)
                self.forwarded += 1
            except (can.CanError, ValueError) as exc:
                self.send_errors += 1
                if self.send_errors <= 10 or self.send_errors % 1000 == 0:
                    log.warning("bridge %s: send failed (#%d): %s", self.name, self.send_errors, exc)

    def stats(self) -> BridgeStats:
        return BridgeStats(self.forwarded, self.dropped, self.send_errors)


class CanBridge:
    """Forward frames a -> b and (unless one_way) b -> a. Start with `start()` or as a
    context manager; `stop()` joins the threads (bounded). The buses stay open: their owner
    shuts them down."""

    def __init__(self, a: can.BusABC, b: can.BusABC, *, queue_size: int = 4096,
                 one_way: bool = False, name: str = "bridge") -> None:
        if queue_size <= 0:
            raise ConfigError(f"{name}: queue_size must be > 0, got {queue_size}")
        for label, bus in (("a", a), ("b", b)):
            if getattr(bus, "receive_own_messages", False):
                raise ConfigError(f"{name}: bus {label} ({bus}) has receive_own_messages on; "
                                  "the bridge would forward its own frames back (a loop)")
        self.name = name
        self._dirs = [_Direction(f"{name} a->b", a, b, queue_size)]
        if not one_way:
            self._dirs.append(_Direction(f"{name} b->a", b, a, queue_size))
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> CanBridge:
        if self._threads:
            return self
        for d in self._dirs:
            self._threads.append(threading.Thread(target=d.read_loop, args=(self._stop,),
                                                  name=f"{d.name} rx", daemon=True))
            self._threads.append(threading.Thread(target=d.write_loop, name=f"{d.name} tx",
                                                  daemon=True))
        for t in self._threads:
            t.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout_s)
        alive = [t.name for t in self._threads if t.is_alive()]
        if alive:
            log.error("%s: threads still running after %.1f s: %s", self.name, timeout_s, alive)

    def stats(self) -> dict[str, BridgeStats]:
        """Per direction, keyed "a->b" and "b->a"."""
        return {d.name.rsplit(" ", 1)[1]: d.stats() for d in self._dirs}

    @property
    def errors(self) -> list[BaseException]:
        return [d.error for d in self._dirs if d.error is not None]

    def __enter__(self) -> CanBridge:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()
