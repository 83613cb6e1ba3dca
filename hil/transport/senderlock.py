"""One sender per bus: frames from a second sender id are refused and stop the run.

On a Zenoh key every process that can reach the session can publish, so a third process
that found the key (subscribing to `hil/**`) could command torque. `SenderLock(inner)`
wraps a bus whose frames carry the sender id of the `ZenohBus` that sent them
(`ZenohMessage.sender_id`): the first sender it receives from is the peer of the run (on
the plant's buses, the master that resets and starts the drives; on the controller's, the
plant), and a frame from any other sender id is never delivered. It is counted
(`strangers`), reported once per stranger to `on_stranger(sender_id, msg)` (the nodes
record it as an MCAP event), and `recv` then raises `StrangerFrame`, a `SafetyStop`:
the controller commands its safe stop, the plant stops, and `hil run` stops the other
process. A second master on a CAN bus is a fault, too; SocketCAN frames carry no sender
id and pass unchecked (docs/security.md: on SocketCAN anyone on the bus is trusted).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import can

from hil.errors import SafetyStop
from hil.transport.batch import BatchBus, recv_batch, send_batch, wait_for_peer
from hil.transport.zenoh_bus import ZenohMessage

log = logging.getLogger(__name__)


class StrangerFrame(SafetyStop):
    """A frame from a sender that is not the run's peer arrived (refused, never applied)."""


class SenderLock(BatchBus):
    """A python-can bus passing frames of one sender only (see the module docstring).

    It declares the batch interface (`hil.transport.batch`) and forwards it to `inner`, as
    every wrapper must: undeclared, `wait_for_peer` returned at once without waiting for
    Zenoh's discovery, and every batch went out frame by frame, one sample each.
    """

    def __init__(self, inner: can.BusABC, *, name: str = "",
                 on_stranger: Callable[[int, can.Message], None] | None = None) -> None:
        self.inner = inner
        self.name = name or str(getattr(inner, "channel_info", "bus"))
        self.on_stranger = on_stranger
        self.peer: int | None = None
        self.strangers = 0  # frames refused
        self._seen: set[int] = set()
        self.channel_info = f"senderlock:{getattr(inner, 'channel_info', self.name)}"
        super().__init__(channel=self.name)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.inner.recv(timeout)
        if msg is not None:
            self._admit(msg)
        return msg, False

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        # Every frame is judged: the frames ready at once may come from several samples.
        # A stranger among them stops the run before any of the batch is delivered.
        msgs = recv_batch(self.inner, timeout)
        for msg in msgs:
            self._admit(msg)
        return msgs

    def wait_for_peer(self, timeout_s: float) -> bool:
        return wait_for_peer(self.inner, timeout_s)

    def _admit(self, msg: can.Message) -> None:
        """Return if `msg` is the peer's (or carries no sender id); else count, report, raise."""
        if not isinstance(msg, ZenohMessage):
            return
        if self.peer is None:
            self.peer = msg.sender_id
        if msg.sender_id == self.peer:
            return
        self.strangers += 1
        if msg.sender_id not in self._seen:
            self._seen.add(msg.sender_id)
            log.error("bus %s: frame 0x%X from sender %016x, not the run's peer %016x: refused",
                      self.name, msg.arbitration_id, msg.sender_id, self.peer)
            if self.on_stranger is not None:
                self.on_stranger(msg.sender_id, msg)
        raise StrangerFrame(f"bus {self.name}: frame 0x{msg.arbitration_id:X} from a second sender "
                            f"(id {msg.sender_id:016x}; the run's peer is {self.peer:016x}): refused, "
                            "the run stops")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def send_batch(self, msgs: list[can.Message]) -> None:
        send_batch(self.inner, msgs)

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()
