"""The plant side of the HIL: six emulated CiA 402 drives and an F/T sensor around the arm FMU.

It holds no controller. It speaks only what the hardware speaks: NMT, SDO, SYNC, RPDOs in,
TPDOs, heartbeats, EMCY and the sensor's frames out. Its one cycle, on SYNC k (a SYNC, or
the CAN FD command frame that doubles as SYNC, seen on every bus of the layout), in the
scenario's `plant.timing`:

    torques = [drive.latch()]        # per-mille from the RPDO received before SYNC k, clamped
    at_sync (default, as a CiA 402 drive with synchronous PDOs):
        send TPDOs + F/T of y_k (torque actual: the torque latched at SYNC k-1)   # at once
        plant.set_environment(env(t_k)); y_k+1 = plant.step(torques in N.m)      # [t_k, t_k+1]
        (the step waits until the frames already received are served: a polled sensor's
        request, sent right behind SYNC, is answered before the physics runs)
    after_step (the paper's ideal zero-delay timing):
        y_k = plant.step(torques in N.m)                                          # [t_k-1, t_k]
        plant.set_environment(env(t_k))
        send TPDOs + F/T of y_k (torque actual: torques)
    (the sensor's frames go out on SYNC, or to its request)

which is the cycle of `hil/sim/closed_loop.py` for the same timing split at the bus, so a
lock-step run reproduces the in-process closed loop bit for bit. With at_sync the FMU step
runs while the controller computes, so it is off the round trip. "running" starts at the first SYNC at
which every drive latched OPERATION ENABLED (control cycle 0, torque actual zero); before it, and whenever a
drive leaves OPERATION ENABLED afterwards, the joints' holding brakes hold the arm: the FMU
is not stepped and velocity reads zero. The F/T noise generator is drawn only in control
cycles, so the noise sequence matches the closed loop's. The node ends when the master
puts every drive in NMT STOPPED after the run, or when SYNCs stop for `idle_timeout_s`.

vcan and Zenoh deliver a frame at once. With `bus_timing` the replies leave when a real bus
of the layout would have delivered them (the master's frames of the cycle, then the replies
serialised by arbitration: `hil.fieldbus.layout.BusTimeModel`), so a real-time run shows
the feedback latency of the bus a robot would have, and a bus too slow for the period
shows up as late feedback. Heartbeats, EMCY and SDO answers are sent at once.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from hil.control.gc_pause import GC_MODES, GcMode, GcPause
from hil.control.pacing import make_sleep_until
from hil.errors import ConfigError, HilTimeoutError
from hil.fieldbus import pdo
from hil.fieldbus.cia402 import State
from hil.fieldbus.drive import (
    DriveConfig,
    DriveHost,
    EmulatedDrive,
    heartbeat_phase_ms,
    u32_ratio,
)
from hil.fieldbus.ftsensor import FtSensorEmulator, encode_request
from hil.fieldbus.layout import BusTimeModel, Layout
from hil.plant.environment import environment_at
from hil.recording.recorder import Recorder
from hil.recording.schemas import (
    FOXGLOVE_SCENE_UPDATE,
    PlantCycle,
    surface_scene_update,
)
from hil.scenario import Scenario
from hil.sensors import SensorSuite
from hil.transport.busset import BusSet
from hil.types import PlantLike

log = logging.getLogger(__name__)

JOINT_NAMES = tuple(f"joint_{i + 1}" for i in range(6))


@dataclass(frozen=True)
class PlantResult:
    cycles: int  # control cycles stepped (cycle 0 is not stepped)
    syncs: int  # SYNCs seen (including the enable phase)
    reason: str  # why the node stopped
    t_s: float  # plant time at the end


def drive_configs(layout: Layout, sensors: SensorSuite, *, rpdo_timeout_syncs: int = 0,
                  heartbeat_ms: int = 100, sync_timeout_ms: int = 0) -> dict[int, DriveConfig]:
    """Each joint's DriveConfig, scaled exactly as `sensors` encodes (one source of scaling)."""
    out: dict[int, DriveConfig] = {}
    buses = {b.name: b for b in layout.buses}
    for j, (bus_name, node_id) in enumerate(layout.joint_map()):
        bus = buses[bus_name]
        rated = sensors.torque.rated_nm[j]
        enc = sensors.encoder
        # CiA 402 factor group: position units are the encoder model's counts, so the feed
        # constant is counts per joint revolution; 0x608F and 0x6091 say how they arise.
        feed, feed_revs = u32_ratio(enc.counts_per_joint_rev(j))
        if enc.counts_per_rev and enc.encoder_revs_per_joint_rev:
            increments, enc_revs = enc.counts_per_rev, 1
            gear_motor, gear_shaft = u32_ratio(enc.encoder_revs_per_joint_rev[j])
        else:  # an encoder model built from counts_per_rad alone: a joint-side encoder
            increments, enc_revs, gear_motor, gear_shaft = feed, feed_revs, 1, 1
        out[j] = DriveConfig(
            node_id=node_id,
            rated_torque_mnm=round(rated * 1000.0),
            max_torque_permille=int(sensors.torque.max_permille[j]),
            encoder_increments=increments,
            encoder_revolutions=enc_revs,
            gear_motor_revs=gear_motor,
            gear_shaft_revs=gear_shaft,
            feed=feed,
            feed_shaft_revs=feed_revs,
            heartbeat_ms=heartbeat_ms,
            heartbeat_phase_ms=heartbeat_phase_ms(j, layout.n_joints, heartbeat_ms),
            rpdo_timeout_syncs=rpdo_timeout_syncs,
            sync_timeout_ms=sync_timeout_ms,
            **bus.drive_profile(node_id),  # type: ignore[arg-type]
        )
    return out


def check_ft_scaling(layout: Layout, sensors: SensorSuite) -> None:
    """The sensor's counts per unit are stated twice (layout for the DBC, scenario for the
    physics); refuse a run where they disagree, since the DBC would then decode wrong values."""
    bus = layout.ft_bus()
    if bus is None or bus.ft_sensor is None:
        raise ConfigError(f"layout {layout.name}: no bus carries the F/T sensor (add ft_sensor to one bus)")
    cpf, cpt = sensors.ft.counts_per_unit[0], sensors.ft.counts_per_unit[3]
    if cpf != bus.ft_sensor.counts_per_force or cpt != bus.ft_sensor.counts_per_torque:
        raise ConfigError(
            f"F/T scaling differs: scenario sensors.ft counts_per_n={cpf}, counts_per_nm={cpt} but "
            f"layout {layout.name} bus {bus.name} ft_sensor counts_per_force="
            f"{bus.ft_sensor.counts_per_force}, counts_per_torque={bus.ft_sensor.counts_per_torque}; "
            "set them equal (e.g. --set sensors.ft.counts_per_n=...)")


class PlantNode:
    """Drives + sensor + FMU on a BusSet; `run()` serves SYNCs until the master stops it."""

    # long function: the node's state, each field with why it is there; no logic to split out.
    def __init__(self, scenario: Scenario, layout: Layout, buses: BusSet, plant: PlantLike,
                 sensors: SensorSuite, *, recorder: Recorder | None = None,
                 rpdo_timeout_syncs: int = 0, sync_timeout_ms: int = 0,
                 bus_timing: bool = False, gc_mode: GcMode = "pause") -> None:
        check_ft_scaling(layout, sensors)
        if gc_mode not in GC_MODES:
            raise ConfigError(f"gc_mode {gc_mode!r}: choose one of {GC_MODES}")
        if layout.n_joints != 6:
            raise ConfigError(f"layout {layout.name} has {layout.n_joints} joints; the arm has 6")
        missing = [b.name for b in layout.buses if b.name not in buses.buses]
        if missing:
            raise ConfigError(f"layout {layout.name} needs buses {missing} that were not opened")
        self.scenario = scenario
        self.layout = layout
        self.buses = buses
        self.plant = plant
        self.sensors = sensors
        self.recorder = recorder
        self.period_s = scenario.scenario.period_s
        self.period_ns = round(self.period_s * 1e9)
        # The cyclic GC stays out of the serve loop (hil.control.gc_pause.GcPause), as in the controller.
        self.gc = GcPause(enabled=gc_mode == "pause")
        cfgs = drive_configs(layout, sensors, rpdo_timeout_syncs=rpdo_timeout_syncs,
                             sync_timeout_ms=sync_timeout_ms)
        self.drives = [EmulatedDrive(cfgs[j]) for j in range(6)]
        self.joint_bus = [bus for bus, _ in layout.joint_map()]
        self.hosts = {b.name: DriveHost([self.drives[j] for j in b.joints]) for b in layout.buses}
        ft_bus = layout.ft_bus()
        assert ft_bus is not None and ft_bus.ft_sensor is not None
        self.ft_bus = ft_bus.name
        self.ft = FtSensorEmulator(ft_bus.ft_sensor)
        self._rng = sensors.new_rng()
        # Pre-run samples (brakes on) must not consume the run's noise sequence.
        self._idle_rng = np.random.default_rng(0)
        self._sync_seen: set[str] = set()
        self.unexpected_frames = 0
        self._listen_ids = {
            b.name: {base + n for n in b.node_ids for base in (pdo.RPDO1_BASE, pdo.SDO_RX_BASE)}
            | ({b.fd_command_id} if b.fd_packed else set())
            for b in layout.buses}
        # Bus timing model (opt-in): each reply frame leaves when a real bus would have
        # delivered it (see `_release_times`), instead of at once as vcan / Zenoh do.
        self.bus_timing = bus_timing
        self._time_models = {b.name: BusTimeModel(b) for b in layout.buses}
        self._cmd_bus_ns: dict[str, float] = {b.name: 0.0 for b in layout.buses}
        self._sync_rx_ns: dict[str, int] = {b.name: 0 for b in layout.buses}
        self._sync_cmd_ns: dict[str, float] = {b.name: 0.0 for b in layout.buses}
        self._sleep_until = make_sleep_until() if bus_timing else None
        # Bus time of the polled F/T sensor's request (counted in the SYNC's cycle; 0: none).
        self._ft_request_ns = (self._time_models[self.ft_bus].bus.message_time_ns(
            encode_request(ft_bus.ft_sensor.base_id)) if ft_bus.ft_sensor.polled else 0.0)
        self.k = -1  # control cycle index; -1 until every drive is enabled
        self.syncs = 0
        self._y: Any = None
        self._braked = True
        self._max_syncs: int | None = None
        self.at_sync = scenario.plant.timing == "at_sync"
        self._ta_wire = sensors.zero_torque_wire()  # torque latched at the previous SYNC
        # at_sync: the FMU step of the cycle just answered, run once the frames already
        # received are served (`step_pending`): a polled F/T sensor's request arrives right
        # behind SYNC and must not wait for the physics.
        self._pending: tuple[int, np.ndarray | None, Any, np.ndarray, Any] | None = None
        # The replies to the frames that arrived together (one transport batch: the SYNC or
        # FD command and a polled sensor's request) leave together, one send per bus: on
        # Zenoh that is one sample instead of two, and each sample costs a wake-up of the
        # other process. None: every reply is sent at once (outside `serve_ready`).
        self._outbox: dict[str, list[can.Message]] | None = None
        self._box: dict[str, list[can.Message]] = {}  # the one dict `serve_ready` lends it
        # at_sync: the next sample's wire values, encoded after the step (`_precompute`).
        self._pre: tuple[Any, list[int], list[int], list[int]] | None = None
        # The cycle's records, packed into preallocated buffers (Recorder.vec_packed).
        self._js_buf = np.zeros(18)
        self._w_buf = np.zeros(6)
        if recorder is not None:
            self._js_topic = recorder.joint_state_topic("/plant/joint_state", JOINT_NAMES)
            self._w_topic = recorder.wrench_topic("/plant/wrench_true", "world")
        self._last_sync_s = 0.0  # monotonic s of the last valid SYNC (the idle timeout)

    def _on_sync_all(self) -> None:
        """One SYNC on every bus: latch, then (after_step) step, sample, send, or (at_sync)
        sample, send, step. See the module docstring."""
        self._flush()  # a new SYNC: the previous cycle's replies leave first
        if self._pending is not None:
            self.step_pending()  # the previous cycle's physics before this cycle's sample
        t0 = time.monotonic_ns()
        torques = np.array([d.latch() for d in self.drives], dtype=np.int64)
        enabled = all(d.state == State.OPERATION_ENABLED for d in self.drives)
        at_sync = self.at_sync
        stepping = False  # this SYNC ends (after_step) or starts (at_sync) a control step
        if self.k < 0:
            if enabled:
                self.k = 0
                self._braked = False
                stepping = at_sync
                # Cycle 0's torque actual: the drives were idle over the step before it.
                self._ta_wire = self.sensors.zero_torque_wire()
        elif enabled and not self._braked:
            self.k += 1
            stepping = True
        else:
            # A drive left OPERATION ENABLED (quick stop, fault, disable): brakes hold the arm.
            self._braked = True
        step_ns = 0
        tau_nm = None
        if stepping and not at_sync:
            # after_step: physics over [t_k-1, t_k] with the torque latched now, then answer.
            tau_nm = self.sensors.decode_command(torques)
            s0 = time.monotonic_ns()
            self._y = self.plant.step(tau_nm, self.period_s)
            step_ns = time.monotonic_ns() - s0
        ek: Any = None
        if self._y is None:
            ek = self._environment_now()
            self.plant.set_environment(ek.surface_pos_m, ek.surface_vel_m_s, ek.stiffness_n_m,
                                       ek.damping_n_s_m)
            self._y = self.plant.outputs()
        y: Any = self._y
        # Torque actual (0x6077): the torque applied over the step that ended at t_k, which is
        # the one latched now (after_step) or at the previous SYNC (at_sync).
        ta_wire = self._ta_wire if at_sync else torques
        self._send_sample(y, ta_wire)
        # What only the step needs comes after the answer.
        if stepping and at_sync:
            tau_nm = self.sensors.decode_command(torques)
        if ek is None:
            ek = self._environment_now()
        self.plant.set_environment(ek.surface_pos_m, ek.surface_vel_m_s, ek.stiffness_n_m,
                                   ek.damping_n_s_m)
        self._ta_wire = torques
        if at_sync:
            # The answer is out; physics over [t_k, t_k+1] with the torque latched now, once
            # the frames queued behind this SYNC are served (the serve loop calls step_pending
            # before it blocks, and the next SYNC at the latest).
            self._pending = (t0, tau_nm, y, torques, ek)
            return
        if self.recorder is not None:
            self._record(t0, step_ns, y, torques, tau_nm, ek)

    def _environment_now(self) -> Any:
        return environment_at(self.scenario.environment, max(self.k, 0) * self.period_ns * 1e-9)

    def _send(self, bus_name: str, frames: list[can.Message]) -> None:
        if not frames:
            return
        box = self._outbox
        if box is None:
            self.buses.send_all(bus_name, frames)
        else:
            box.setdefault(bus_name, []).extend(frames)

    def _flush(self) -> None:
        """Send what `serve_ready` collected so far, one batch per bus, in arrival order."""
        box = self._outbox
        if box:
            for name, frames in box.items():
                if frames:
                    self.buses.send_all(name, frames)
            box.clear()

    def serve_ready(self, bus_name: str, msg: can.Message) -> str | None:
        """`handle_frame` for `msg` and every frame already received behind it, their
        replies sent together at the end (see `_outbox`); returns as `handle_frame`."""
        self._outbox = self._box
        try:
            stop = self.handle_frame(bus_name, msg)
            while stop is None:
                item = self.buses.recv(0)
                if item is None:
                    break
                stop = self.handle_frame(*item)
            self._flush()
        finally:
            self._box.clear()  # a stop or an error mid-batch: nothing left for the next one
            self._outbox = None
        return stop

    def step_pending(self) -> bool:
        """at_sync: run the FMU step (and the cycle's records) of the SYNC last answered, if
        it has not run yet; True if it ran. The serve loop calls it when no frame is waiting."""
        pending = self._pending
        if pending is None:
            return False
        self._pending = None
        t0, tau_nm, y, torques, ek = pending
        step_ns = 0
        if tau_nm is not None:
            s0 = time.monotonic_ns()
            self._y = self.plant.step(tau_nm, self.period_s)
            step_ns = time.monotonic_ns() - s0
            if not self._braked:
                self._precompute(self._y, torques)
        if self.recorder is not None:
            self._record(t0, step_ns, y, torques, tau_nm, ek)
        return True

    def _precompute(self, y: Any, ta_wire: np.ndarray) -> None:
        """at_sync: the wire values of the next SYNC's sample, from the state the step just
        reached, encoded now (idle time) instead of between SYNC and the answer. The noise
        draw is the one that sample would make: nothing else draws from this generator. A
        SYNC that finds the drives braked (a stop; braking is for good) discards it."""
        wire = self.sensors.encode_feedback(np.asarray(y.q_rad), np.asarray(y.dq_rad_s), ta_wire,
                                            np.asarray(y.wrench_S), self._rng)
        self._pre = (y, wire.position_counts.tolist(), wire.velocity_counts_s.tolist(),
                     wire.ft_counts.tolist())

    def _record(self, t0: int, step_ns: int, y: Any, torques: np.ndarray,
                tau_nm: np.ndarray | None, ek: Any) -> None:
        """The cycle's plant records: timing, the true joint state and wrench (packed)."""
        rec = self.recorder
        assert rec is not None
        now_wall = time.time_ns()
        rec.plant_cycle(PlantCycle(self.k, t0, step_ns), wall_ns=now_wall)
        if self.k >= 0:
            mono = time.monotonic_ns()
            js = self._js_buf  # positions, velocities, applied torques (N.m), one buffer
            js[0:6] = y.q_rad
            if self._braked:
                js[6:12] = 0.0
            else:
                js[6:12] = y.dq_rad_s
            js[12:18] = tau_nm if tau_nm is not None else self.sensors.decode_command(torques)
            rec.vec_packed(self._js_topic, mono, now_wall, js)
            self._w_buf[:] = y.wrench_W
            rec.vec_packed(self._w_topic, mono, now_wall, self._w_buf)
            self._record_scene(rec, y, ek, mono, now_wall)

    def _send_sample(self, y: Any, ta_wire: np.ndarray) -> None:
        """Encode the state `y` (brakes on: velocity zero) into TPDOs and F/T frames; send them."""
        pre, self._pre = self._pre, None
        running = self.k >= 0 and not self._braked
        if pre is not None and pre[0] is y and running:
            pos, vel, ft_counts = pre[1], pre[2], pre[3]
        else:
            q = np.asarray(y.q_rad)
            dq = np.asarray(y.dq_rad_s) if not self._braked else np.zeros(6)
            w_s = np.asarray(y.wrench_S)
            wire = self.sensors.encode_feedback(q, dq, ta_wire, w_s, self._rng if running else self._idle_rng)
            # Python ints once per vector (indexing numpy scalars per joint costs more).
            pos, vel = wire.position_counts.tolist(), wire.velocity_counts_s.tolist()
            ft_counts = wire.ft_counts.tolist()
        ta = ta_wire.tolist()
        out: dict[str, list[can.Message]] = {name: [] for name in self.hosts}
        joint_bus = self.joint_bus
        for j, d in enumerate(self.drives):
            out[joint_bus[j]] += d.sample_wire(pos[j], vel[j], ta[j])
        out[self.ft_bus] += self.ft.sample(ft_counts, anticipate_request=self.bus_timing)
        if self.bus_timing and self._ft_request_ns:
            # The polled sensor's request follows SYNC on the wire: the replies queue behind it.
            self._sync_cmd_ns[self.ft_bus] += self._ft_request_ns
        if self.bus_timing:
            self._send_timed(out)
        else:
            for name, frames in out.items():
                self._send(name, frames)

    def _record_scene(self, rec: Recorder, y: Any, ek: Any, mono: int, now_wall: int) -> None:
        """The tool pose (foxglove.FrameTransform world -> tool) every cycle and, ten times a
        second, the contact surface (foxglove.SceneUpdate), for Foxglove's 3D panel."""
        p_we = np.asarray(y.p_WE).tolist()
        qw, qx, qy, qz = np.asarray(y.quat_WE).tolist()
        rec.frame_transform("/plant/tf", mono, now_wall, "world", "tool", p_we, (qx, qy, qz, qw))
        if self.k % 100 == 0:
            env = self.scenario.environment
            rec.generic("/plant/surface", FOXGLOVE_SCENE_UPDATE, surface_scene_update(
                now_wall, env.normal, env.material_side, ek.surface_pos_m, p_we,
                ek.stiffness_n_m, ek.damping_n_s_m), now_wall)

    def _release_times(self, out: Mapping[str, list[can.Message]]) -> list[tuple[int, str, can.Message]]:
        """When each reply frame would be delivered on a real bus, monotonic ns, in send order.

        The master's frames of the cycle (RPDOs, then SYNC or the FD command frame) reached
        us instantly; on the bus they would have taken `_sync_cmd_ns`, so the SYNC is
        delivered that long after its arrival here, and the replies queue behind it, by
        arbitration (`BusTimeModel`). Buses run in parallel."""
        timed: list[tuple[int, str, can.Message]] = []
        for name, frames in out.items():
            if not frames:
                continue
            t_sync = self._sync_rx_ns[name] + round(self._sync_cmd_ns[name])
            for t_rel, msg in self._time_models[name].deliveries([(0, m) for m in frames]):
                timed.append((t_sync + t_rel, name, msg))
        timed.sort(key=lambda t: t[0])
        return timed

    def _send_timed(self, out: Mapping[str, list[can.Message]]) -> None:
        """Send each reply at its modelled delivery time (sleep, then spin the last 150 us)."""
        sleep_until = self._sleep_until
        assert sleep_until is not None
        for t_ns, name, msg in self._release_times(out):
            if t_ns - time.monotonic_ns() > 300_000:
                sleep_until(t_ns - 150_000)
            while time.monotonic_ns() < t_ns:
                pass
            self.buses.send_all(name, [msg])

    def _expected(self, bus_name: str, msg: can.Message) -> bool:
        """Frames a drive or the sensor on this bus listens to; everything else is foreign."""
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame:
            return False
        if cid in (pdo.NMT_ID, pdo.SYNC_ID) or (cid & 0x780) == pdo.HEARTBEAT_BASE:
            return True
        if bus_name == self.ft_bus and cid == self.ft.config.base_id:
            return True
        return cid in self._listen_ids[bus_name]

    def _note_unexpected(self, bus_name: str, msg: can.Message) -> None:
        self.unexpected_frames += 1
        n = self.unexpected_frames
        if self.recorder is not None and (n <= 10 or n % 1000 == 0):
            self.recorder.event("unexpected_frame",
                                f"plant bus {bus_name}: frame 0x{msg.arbitration_id:X} no drive or "
                                f"sensor listens to: ignored (#{n})", level="warning", process="plant")

    def handle_frame(self, bus_name: str, msg: can.Message) -> str | None:
        """One received frame; a SYNC seen on every bus runs the cycle. Returns None to go on,
        "" when the master NMT-stopped every drive, or the reason to stop otherwise."""
        host = self.hosts.get(bus_name)
        if host is None:
            return None
        if self.bus_timing and not (bus_name == self.ft_bus and self.ft.is_request(msg)):
            self._cmd_bus_ns[bus_name] += self._time_models[bus_name].bus.message_time_ns(msg)
        if host.is_sync(msg):
            if self.bus_timing:
                self._sync_rx_ns[bus_name] = time.monotonic_ns()
                self._sync_cmd_ns[bus_name] = self._cmd_bus_ns[bus_name]
                self._cmd_bus_ns[bus_name] = 0.0
            valid, emcy = host.check_sync(msg)
            if emcy:
                self._send(bus_name, emcy)
            if not valid:
                return None  # a SYNC of the wrong length is no SYNC (EMCY 0x8240)
            if msg.arbitration_id != pdo.SYNC_ID:
                # CAN FD profile: the command frame is also the SYNC; hand it to the drives.
                self._send(bus_name, host.on_frame(msg))
            if bus_name == self.ft_bus:
                self.ft.on_sync()  # a polled sensor's request now waits for this sample
            self._sync_seen.add(bus_name)
            self._last_sync_s = time.monotonic()
            if len(self._sync_seen) == len(self.hosts):
                self._sync_seen.clear()
                self.syncs += 1
                self._on_sync_all()
                self.gc.guard()
                if self._max_syncs is not None and self.syncs >= self._max_syncs:
                    return f"max_syncs={self._max_syncs} reached"
            return None
        if not self._expected(bus_name, msg):
            self._note_unexpected(bus_name, msg)
            return None
        out = host.on_frame(msg)
        if out:
            self._send(bus_name, out)
        if bus_name == self.ft_bus:
            ft_out = self.ft.on_frame(msg)
            if ft_out:
                self._send(bus_name, ft_out)
        if (msg.arbitration_id == pdo.NMT_ID and self.k >= 0
                and all(d.nmt_state == pdo.HB_STOPPED for d in self.drives)):
            return ""
        return None

    def start(self) -> None:
        """Announce the drives (boot-up heartbeats), as `run` does first."""
        for name, h in self.hosts.items():
            self.buses.send_all(name, h.start())

    def run(self, *, idle_timeout_s: float = 10.0, max_syncs: int | None = None) -> PlantResult:
        """Serve the bus until every drive is NMT STOPPED after a run, or SYNCs stop."""
        with self.gc:
            return self._serve(idle_timeout_s, max_syncs)

    # long function: the plant's per-SYNC hot path: locals instead of attributes, no calls split off.
    def _serve(self, idle_timeout_s: float, max_syncs: int | None) -> PlantResult:
        self._max_syncs = max_syncs
        self.start()
        last_sync = time.monotonic()
        tick_ns = 0  # the drives' clock never runs backwards
        reason = "stopped by the master (NMT stop)"
        while True:
            # Wake in time for the drives' own supervision (SYNC / heartbeat timeouts).
            wait_s = 0.1
            for h in self.hosts.values():
                dl = h.next_deadline_ns()
                if dl is not None:
                    wait_s = min(wait_s, max(0.0, (dl - time.monotonic_ns()) * 1e-9))
            item = None
            if self._pending is not None:
                # Serve what already arrived (the F/T request behind SYNC) before the step.
                item = self.buses.recv(0)
                if item is None:
                    self.step_pending()
            if item is None:
                item = self.buses.recv(wait_s)
            now = time.monotonic()
            now_ns = time.monotonic_ns()
            if item is not None and item[1].timestamp > 0:
                # Supervise as of the frame's arrival: frames queued behind it (a heartbeat
                # among them) are not read yet, and a plant that was itself stalled must not
                # fault its drives on a master heartbeat that waits in its own queue.
                age_ns = int((time.time() - item[1].timestamp) * 1e9)
                if 0 < age_ns < 1_000_000_000:
                    now_ns -= age_ns
            tick_ns = now_ns = max(now_ns, tick_ns)
            for name, h in self.hosts.items():
                hb = h.tick(now_ns)
                if hb:
                    self.buses.send_all(name, hb)
            if item is None:
                if now - last_sync > idle_timeout_s:
                    if self.k >= 0 or self.syncs > 0:
                        raise HilTimeoutError(
                            f"plant: no SYNC for {idle_timeout_s:.1f} s after {self.syncs} SYNCs "
                            "(controller gone?)")
                    raise HilTimeoutError(f"plant: no SYNC within {idle_timeout_s:.1f} s of start; "
                                          "is the controller running on the same buses?")
                continue
            stop = self.serve_ready(*item)
            if stop is not None:
                if stop:
                    reason = stop
                break
            last_sync = max(last_sync, self._last_sync_s)
        self.step_pending()  # the last cycle's records
        return PlantResult(cycles=max(self.k, 0), syncs=self.syncs, reason=reason,
                           t_s=max(self.k, 0) * self.period_s)


def plant_summary(result: PlantResult) -> Mapping[str, object]:
    return {"cycles": result.cycles, "syncs": result.syncs, "reason": result.reason,
            "t_s": result.t_s}
