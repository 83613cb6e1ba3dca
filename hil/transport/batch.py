"""The batch interface of a bus, declared: `BatchBus`, a python-can bus that can send and
receive the frames of one cycle as one transport message and wait for its peer.

    send_batch(msgs)           frames back to back (ZenohBus: one Zenoh sample)
    recv_batch(timeout) -> []  every frame that is ready, waiting up to `timeout` for the first
    wait_for_peer(timeout_s)   True once a peer listens (ZenohBus: the matching status)

`ZenohBus` implements it; the wrappers (`hil.transport.busset.RecordedBus`,
`hil.transport.faults.FaultyBus`) forward it to the bus they wrap, so the interface reaches
the bottom of any stack, e.g. `RecordedBus(FaultyBus(ZenohBus))`. A plain python-can bus
(SocketCAN, virtual) does not declare it; the functions below give it the plain meaning
(frame by frame, the peer is always there), chosen by the declared type, never by looking
for attributes.
"""

from __future__ import annotations

import can


class BatchBus(can.BusABC):
    """A python-can bus with the batch interface; the defaults are the frame-by-frame ones."""

    def send_batch(self, msgs: list[can.Message]) -> None:
        for m in msgs:
            self.send(m)

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        msg = self.recv(timeout)
        return [] if msg is None else [msg]

    def wait_for_peer(self, timeout_s: float) -> bool:
        return True


def send_batch(bus: can.BusABC, msgs: list[can.Message]) -> None:
    """Send frames back to back; one transport message where the bus can."""
    if isinstance(bus, BatchBus):
        bus.send_batch(msgs)
        return
    for m in msgs:
        bus.send(m)


def recv_batch(bus: can.BusABC, timeout: float | None) -> list[can.Message]:
    """The frames that are ready (at least one, or [] after `timeout`)."""
    if isinstance(bus, BatchBus):
        return bus.recv_batch(timeout)
    msg = bus.recv(timeout)
    return [] if msg is None else [msg]


def wait_for_peer(bus: can.BusABC, timeout_s: float) -> bool:
    """Wait until a peer listens on `bus` (a bus without the notion: at once, True)."""
    if isinstance(bus, BatchBus):
        return bus.wait_for_peer(timeout_s)
    return True
