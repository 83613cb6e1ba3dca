"""The real PlantNode and ControllerNode joined by an in-process loopback bus, in one thread.

For counting a whole cycle of each process (bench_instructions) without a transport, threads
or waits: the controller's send hands its frames to the plant at once and the plant serves
them (receive, latch, sample, send, FMU step, record) before the send returns; the plant's
replies wait in the controller's inbox for its next `_wait_feedback`. (Until 2026-12-24 the
plant's share ticked the drives after every frame, skipped the serve loop's deadline look-ups
and served frame by frame, its replies in two sends instead of one; on commit 7252be8 the
faithful share counts 1.6 % more instructions: 1 538 602 against 1 513 676 a cycle.) Both nodes record to
real MCAP files through their BusSets and Recorders, as in `hil run`. The controller cycle is
one lock-step cycle of `hil.control.loop.ControlLoop` over the node's own parts: the CANopen
master's `read` (receive, decode, collect), the `ControlStep` (measurement, law, safety,
encode), the master's `write` (send) and the node's cycle recorders. `on_plant` brackets the
plant's share so a caller can count the two apart.
"""

from __future__ import annotations

import tempfile
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can

from hil.fieldbus import pdo
from hil.fieldbus.cia402 import CW_ENABLE_OPERATION
from hil.transport.batch import BatchBus


class LoopbackBus(BatchBus):
    """One end of an in-process bus: `send` puts frames in the peer's inbox (and calls the
    peer's pump), `recv_batch` hands over what this end's inbox holds."""

    def __init__(self, name: str) -> None:
        self.inbox: deque[can.Message] = deque()
        self.peer: LoopbackBus | None = None
        self.pump: Callable[[], None] | None = None  # runs the peer after each send
        self.channel_info = f"loopback:{name}"
        super().__init__(channel=name)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_batch([msg])

    def send_batch(self, msgs: list[can.Message]) -> None:
        assert self.peer is not None
        self.peer.inbox.extend(msgs)
        if self.pump is not None:
            self.pump()

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        out = list(self.inbox)
        self.inbox.clear()
        return out

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.inbox.popleft() if self.inbox else None), False


class NodePair:
    """PlantNode + ControllerNode (IFTC, plane 4.1, canfd_1bus) over a LoopbackBus pair."""

    def __init__(self, overrides: Sequence[tuple[str, str]] = (), *, record: bool = True,
                 folder: Path | None = None) -> None:
        from controller import make_controller
        from hil.apps.plant import make_fmu_plant
        from hil.control.node import ControllerNode
        from hil.fieldbus.layout import load_layout
        from hil.model import load_arm
        from hil.plant.node import PlantNode
        from hil.recording.recorder import Recorder
        from hil.scenario import load_scenario
        from hil.sensors import SensorSuite
        from hil.transport.busset import BusSet

        self._tmp = None
        if folder is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="node_pair_")
            folder = Path(self._tmp.name)
        self.folder = folder
        sc = load_scenario("plane_4_1", list(overrides))
        layout = load_layout("canfd_1bus")
        arm = load_arm()
        sensors = SensorSuite.from_config(sc.sensors, arm)
        name = layout.buses[0].name
        self.ctrl_raw, self.plant_raw = LoopbackBus(name), LoopbackBus(name)
        self.ctrl_raw.peer, self.plant_raw.peer = self.plant_raw, self.ctrl_raw
        # The timer thread never ships within a benchmark (records stay in the ring), so what
        # is counted is the loop thread's hand-over, the same every run.
        rec_cfg: dict[str, Any] = {"ship_interval_ms": 600_000, "hot_ship_records": 1 << 30}
        self.recorders = [Recorder(folder / f"{p}.mcap", **rec_cfg) for p in ("controller", "plant")] \
            if record else []
        rc, rp = (self.recorders[0], self.recorders[1]) if record else (None, None)
        self.ctrl_buses = BusSet({name: self.ctrl_raw}, recorder=rc, process="controller")
        self.plant_buses = BusSet({name: self.plant_raw}, recorder=rp, process="plant")
        self.fmu = make_fmu_plant(sc, arm, None)
        self.plant = PlantNode(sc, layout, self.plant_buses, self.fmu, sensors, recorder=rp)
        law = make_controller("iftc", sc.controller, arm, sc.scenario.period_s)
        self.ctrl = ControllerNode(sc, layout, self.ctrl_buses, law, sensors, recorder=rc)
        self.sensors = sensors
        self.on_plant: tuple[Callable[[], None], Callable[[], None]] | None = None
        self.ctrl_raw.pump = self._pump
        self.plant.start()
        self.ctrl_buses.recv(0)  # the boot-ups
        for n in self.ctrl_buses.names:
            self.ctrl_buses.send(n, pdo.encode_nmt(pdo.NMT_START, 0))
        hw = self.ctrl.hw  # CanopenMaster.start() without the boot wait and SDO set-up
        fb = hw.enable()
        hw._ft_expected = hw.ft.counter
        hw._running = True
        hw._k = 0
        for bc in hw.cycles:
            hw._cws[bc.name] = [CW_ENABLE_OPERATION] * len(bc.node_ids)
        self.k = 0
        self._fb = fb

    def _pump(self) -> None:
        """The plant serves what the controller just sent, as `PlantNode.serve` does without
        its waits: per receive the drives' supervision deadlines and clock tick, then
        `serve_ready` (the frames that arrived together, their replies sent together), and
        the at_sync step once nothing waits."""
        hooks = self.on_plant
        if hooks is not None:
            hooks[0]()
        buses, node = self.plant_buses, self.plant
        hosts = node.hosts
        while True:
            for h in hosts.values():
                h.next_deadline_ns()
            item = buses.recv(0)
            if item is None:
                node.step_pending()
                break
            now_ns = time.monotonic_ns()
            for name, h in hosts.items():
                hb = h.tick(now_ns)
                if hb:
                    buses.send_all(name, hb)
            node.serve_ready(*item)
        if hooks is not None:
            hooks[1]()

    def controller_cycle(self) -> None:
        """One lock-step controller cycle k (k = 0 uses the enable sequence's feedback)."""
        from hil.errors import SafetyStop
        from hil.recording.schemas import ControllerCycle

        node, k = self.ctrl, self.k
        hw = node.hw
        fb = self._fb
        fb_ns = time.monotonic_ns()
        if k > 0:
            got = hw.read(time.monotonic_ns() + 5_000_000_000)
            if got is None:
                raise SafetyStop(f"cycle {k}: no feedback over the loopback")
            fb = got
            fb_ns = time.monotonic_ns()
        c0 = time.monotonic_ns()
        out = node.step(k, fb)
        compute_ns = time.monotonic_ns() - c0
        sent = time.monotonic_ns()
        hw.write(out.cmd_wire)
        cycle = ControllerCycle(k, sent, sent, compute_ns, fb_ns, False, 0, 0, 0)
        for r in node.recorders:
            r.record(k, fb, out, cycle)
        self.k = k + 1

    def close(self) -> None:
        self.ctrl_buses.close()
        self.plant_buses.close()
        for r in self.recorders:
            r.close()
        if self._tmp is not None:
            self._tmp.cleanup()
