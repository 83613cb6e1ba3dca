"""Transports: every layer above sees one python-can Bus API, whatever carries the frames.

`bus.open_bus(BusSpec)` opens any python-can interface through python-can's own
configuration (socketcan, pcan, kvaser, gs_usb, virtual, ...), plus `zenoh`
(`zenoh_bus.ZenohBus`, registered as the `can.interface` entry point `zenoh`).
`buses` opens a layout's buses for one process, `busset.BusSet` reads them as one stream
(and records every frame), `batch` declares the batch interface (send_batch,
recv_batch, wait_for_peer) that ZenohBus implements and the wrappers forward,
`faults.FaultyBus` injects seeded faults on any bus. `zenoh_config` builds loopback-only
Zenoh configs; `bridge.CanBridge` forwards frames between two buses.

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""
