"""The controller side of the HIL: a CANopen master running the control law at a fixed period.

The node knows the bus and the drives; the control law it runs is injected (anything with
`update(Measurement) -> tau_nm` and `internals()`), so this module never imports
`controller/`. The same code drives emulated drives today and real CiA 402 drives tomorrow:
all it assumes is the layout (which node IDs on which bus), the EDS and the F/T layout.

Start-up, per bus: NMT reset communication until every node's boot-up heartbeat is seen
(this also finds a plant that started before us), SDO configuration through python
canopen (identity, 0x6060 = 10 CST, 0x6072/0x6076 checked against the scenario's torque
scaling, encoder resolution), NMT start, then the CiA 402 enable sequence over the cyclic
frames. The first feedback in which every drive reports OPERATION ENABLED is control cycle
0. Cycle k (read -> update -> write):

    meas_k = sensors.measurement(k * period, feedback)    # integers -> SI, as the closed loop
    u_k = controller.update(meas_k)
    send RPDOs(u_k) + SYNC on every bus                    # the plant latches, steps, samples
    wait for every TPDO + the F/T frames of cycle k+1

Lock-step mode sends u_k as soon as it is computed and records the cycle while the plant
steps, then waits for the feedback (up to `feedback_timeout_s`), so a run is
deterministic and runs as fast as the machine allows. Real-time mode sends u_k on the next
period's tick, as a fieldbus master sends SYNC, paced on absolute deadlines
(`hil.control.rt.FixedPeriodLoop`); it counts late or missing feedback and stops the arm when it
is missing for `watchdog_cycles` cycles. Any error ends in a safe stop:
quick stop controlword and zero torque to every drive, then the error is raised.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import can
import numpy as np

from hil.control.rt import GC_MODES, FixedPeriodLoop, GcMode, GcPause, RtConfig
from hil.errors import ConfigError, FrameError, HilError, HilTimeoutError, SafetyStop
from hil.fieldbus import pdo
from hil.fieldbus.cia402 import CW_ENABLE_OPERATION, CW_QUICK_STOP, State
from hil.fieldbus.drive import EDS_PATH
from hil.fieldbus.ftsensor import FtDecoder
from hil.fieldbus.layout import Layout
from hil.fieldbus.master import CyclicCodec, DriveInfo, configure_drives, next_controlword
from hil.fieldbus.pdo_map import pdo_objects
from hil.model import ArmModel
from hil.recording.recorder import Recorder
from hil.recording.schemas import ControllerCycle, JointState, Wrench
from hil.scenario import SafetyConfig, Scenario
from hil.sensors import DriveFeedback, Measurement, SensorSuite
from hil.sim.closed_loop import ControllerLike
from hil.transport.busset import BusSet

log = logging.getLogger(__name__)

JOINT_NAMES = tuple(f"joint_{i + 1}" for i in range(6))
Mode = Literal["lockstep", "realtime"]
MASTER_NODE_ID = 0x7F  # the controller's node id for its heartbeat (0x77F)


@dataclass(frozen=True)
class ControlResult:
    cycles: int  # control cycles computed
    period_s: float
    mode: Mode
    wall_s: float  # wall time of the control cycles
    overruns: int = 0  # real-time mode: cycles whose work ended after the next deadline
    missing_feedback_cycles: int = 0  # cycles whose feedback was incomplete at the deadline
    jitter_p99_us: float | None = None
    tau_cmd_wire: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.int64))
    q_counts: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.int64))

    @property
    def speed_x_real_time(self) -> float:
        """Simulated seconds per wall-clock second."""
        return 0.0 if self.wall_s <= 0 else self.cycles * self.period_s / self.wall_s


@dataclass(frozen=True)
class SafetyLimits:
    """Per-cycle checks of the controller process; see `hil.scenario.SafetyConfig`."""

    max_contact_force_n: float = 0.0  # 0 = off
    q_lower_rad: tuple[float, ...] = ()  # () = off
    q_upper_rad: tuple[float, ...] = ()
    max_dq_rad_s: tuple[float, ...] = ()  # () = off
    max_torque_rate_nm_s: float = 0.0  # 0 = off
    watchdog_cycles: int = 3

    @classmethod
    def from_config(cls, cfg: SafetyConfig, arm: ArmModel) -> SafetyLimits:
        dq = (cfg.max_joint_velocity_rad_s,) * 6 if cfg.max_joint_velocity_rad_s > 0 else \
            tuple(d.velocity_limit_rad_s for d in arm.drives)
        return cls(
            max_contact_force_n=cfg.max_contact_force_n,
            q_lower_rad=tuple(d.lower_rad for d in arm.drives) if cfg.joint_limits else (),
            q_upper_rad=tuple(d.upper_rad for d in arm.drives) if cfg.joint_limits else (),
            max_dq_rad_s=dq, max_torque_rate_nm_s=cfg.max_torque_rate_nm_s,
            watchdog_cycles=cfg.watchdog_cycles)

    def __post_init__(self) -> None:
        # Arrays once, not per cycle: this check runs in every control cycle.
        object.__setattr__(self, "_lo", np.asarray(self.q_lower_rad, dtype=np.float64))
        object.__setattr__(self, "_hi", np.asarray(self.q_upper_rad, dtype=np.float64))
        object.__setattr__(self, "_dq", np.asarray(self.max_dq_rad_s, dtype=np.float64))
        object.__setattr__(self, "_lo_l", [float(x) for x in self.q_lower_rad])
        object.__setattr__(self, "_hi_l", [float(x) for x in self.q_upper_rad])
        object.__setattr__(self, "_dq_l", [float(x) for x in self.max_dq_rad_s])

    def check(self, k: int, meas: Measurement, u: np.ndarray, u_prev: np.ndarray | None,
              period_s: float, q_prev: np.ndarray | None = None) -> str | None:
        """The first violated limit as a message naming it, or None.

        With `q_prev`, an encoder plausibility check too: a joint cannot move more than twice
        its velocity limit allows in one period (a corrupt or spoofed position frame)."""
        # Every cycle passes this on Python floats (six joints: cheaper than a dozen numpy
        # calls); only a cycle that fails one test goes through `_explain` for the message.
        lo: list[float] = self._lo_l  # type: ignore[attr-defined]
        hi: list[float] = self._hi_l  # type: ignore[attr-defined]
        dq_max: list[float] = self._dq_l  # type: ignore[attr-defined]
        q = meas.q_rad.tolist()
        if q_prev is not None and dq_max:
            scale = 2.0 * period_s
            for a, b, m in zip(q, q_prev.tolist(), dq_max, strict=True):
                if abs(a - b) > scale * m + 1e-6:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if self.max_contact_force_n > 0:
            fx, fy, fz = meas.wrench_S[:3].tolist()
            if math.sqrt(fx * fx + fy * fy + fz * fz) > self.max_contact_force_n:
                return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if lo:
            for a, low, high in zip(q, lo, hi, strict=True):
                if a < low or a > high:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if dq_max:
            for d, m in zip(meas.dq_rad_s.tolist(), dq_max, strict=True):
                if abs(d) > m:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        if self.max_torque_rate_nm_s > 0 and u_prev is not None:
            lim = self.max_torque_rate_nm_s
            for a, b in zip(u.tolist(), u_prev.tolist(), strict=True):
                if abs(a - b) / period_s > lim:
                    return self._explain(k, meas, u, u_prev, period_s, q_prev)
        return None

    def _explain(self, k: int, meas: Measurement, u: np.ndarray, u_prev: np.ndarray | None,
                 period_s: float, q_prev: np.ndarray | None) -> str | None:
        """`check`'s message for the first violated limit (numpy, as the limits are stated)."""
        lo: np.ndarray = self._lo  # type: ignore[attr-defined]
        hi: np.ndarray = self._hi  # type: ignore[attr-defined]
        dq_max: np.ndarray = self._dq  # type: ignore[attr-defined]
        q = meas.q_rad
        if q_prev is not None and dq_max.size:
            step = np.abs(q - q_prev)
            allowed = 2.0 * period_s * dq_max + 1e-6
            if (step > allowed).any():
                j = int(np.argmax(step > allowed))
                return (f"cycle {k}: joint {j + 1} position jumped {step[j]:.4f} rad in one period "
                        f"(plausible <= {allowed[j]:.4f} rad): corrupt or spoofed position feedback")
        if self.max_contact_force_n > 0:
            fx, fy, fz = float(meas.wrench_S[0]), float(meas.wrench_S[1]), float(meas.wrench_S[2])
            f = math.sqrt(fx * fx + fy * fy + fz * fz)
            if f > self.max_contact_force_n:
                return (f"cycle {k}: contact force {f:.1f} N exceeds safety.max_contact_force_n = "
                        f"{self.max_contact_force_n:g} N")
        if lo.size and ((q < lo).any() or (q > hi).any()):
            j = int(np.argmax((q < lo) | (q > hi)))
            return (f"cycle {k}: joint {j + 1} at {q[j]:.4f} rad is outside its limits "
                    f"[{lo[j]:.4f}, {hi[j]:.4f}] rad")
        if dq_max.size and (np.abs(meas.dq_rad_s) > dq_max).any():
            j = int(np.argmax(np.abs(meas.dq_rad_s) > dq_max))
            return (f"cycle {k}: joint {j + 1} velocity {meas.dq_rad_s[j]:.3f} rad/s exceeds "
                    f"{dq_max[j]:g} rad/s")
        if self.max_torque_rate_nm_s > 0 and u_prev is not None:
            rate = np.abs(u - u_prev) / period_s
            j = int(np.argmax(rate))
            if rate[j] > self.max_torque_rate_nm_s:
                return (f"cycle {k}: joint {j + 1} torque rate {rate[j]:.0f} N.m/s exceeds "
                        f"safety.max_torque_rate_nm_s = {self.max_torque_rate_nm_s:g}")
        return None


class _BusCycle:
    """Per-bus codec + which layout joints its slots are."""

    def __init__(self, name: str, node_ids: Sequence[int], joints: Sequence[int], *,
                 fd_packed: bool, velocity_tpdo: bool, sync_counter: bool) -> None:
        self.name = name
        self.node_ids = tuple(node_ids)
        self.joints = tuple(joints)
        self.codec = CyclicCodec(node_ids, fd_packed=fd_packed, velocity_tpdo=velocity_tpdo,
                                 sync_counter=sync_counter)
        self.velocity_tpdo = velocity_tpdo or fd_packed


class ControllerNode:
    def __init__(self, scenario: Scenario, layout: Layout, buses: BusSet,
                 controller: ControllerLike, sensors: SensorSuite, *,
                 recorder: Recorder | None = None, mode: Mode = "lockstep",
                 rt: RtConfig | None = None, feedback_timeout_s: float = 5.0,
                 watchdog_cycles: int = 3, boot_timeout_s: float = 30.0,
                 eds_path: Path = EDS_PATH, record_internals: bool = True,
                 progress: Callable[[int, int], None] | None = None,
                 safety: SafetyLimits | None = None, heartbeat_ms: int = 0,
                 consumer_heartbeat_ms: int = 0, sdo_timeout_s: float = 2.0,
                 keep_wire_log: bool = False, gc_mode: GcMode = "pause") -> None:
        if mode not in ("lockstep", "realtime"):
            raise ConfigError(f"mode {mode!r}: choose 'lockstep' or 'realtime'")
        if gc_mode not in GC_MODES:
            raise ConfigError(f"gc_mode {gc_mode!r}: choose one of {GC_MODES}")
        if not boot_timeout_s > 0:
            raise ConfigError(f"boot timeout {boot_timeout_s} s: must be > 0 (--boot-timeout)")
        missing = [b.name for b in layout.buses if b.name not in buses.buses]
        if missing:
            raise ConfigError(f"layout {layout.name} needs buses {missing} that were not opened")
        ft_bus = layout.ft_bus()
        if ft_bus is None or ft_bus.ft_sensor is None:
            raise ConfigError(f"layout {layout.name}: no bus carries the F/T sensor")
        self.scenario = scenario
        self.layout = layout
        self.buses = buses
        self.controller = controller
        self.sensors = sensors
        self.recorder = recorder
        self.mode: Mode = mode
        self.period_s = scenario.scenario.period_s
        self.period_ns = round(self.period_s * 1e9)
        self.rt = rt or RtConfig(period_ns=self.period_ns)
        self.feedback_timeout_s = feedback_timeout_s
        self.watchdog_cycles = watchdog_cycles
        self.boot_timeout_s = boot_timeout_s
        self.eds_path = eds_path
        self.record_internals = record_internals
        self.progress = progress
        self.safety = safety or SafetyLimits(watchdog_cycles=watchdog_cycles)
        # CANopen heartbeat of the master (node MASTER_NODE_ID): the drives consume it
        # (0x1016, written at set-up) and fault if it stops, e.g. when this process dies.
        self.heartbeat_ns = heartbeat_ms * 1_000_000
        self.consumer_heartbeat_ms = consumer_heartbeat_ms
        self.sdo_timeout_s = sdo_timeout_s
        # The cyclic GC is paused over the control loop (hil.control.rt.GcPause): its passes were
        # 0.1-35 ms stalls inside cycles. Reference counting still frees the loop's objects.
        self.gc = GcPause(enabled=gc_mode == "pause")
        self.keep_wire_log = keep_wire_log
        self._next_heartbeat_ns = 0
        self._task_keys: tuple[str, ...] = ()
        self._task_layout: tuple[tuple[str, int], ...] = ()
        self.cycles = [
            _BusCycle(b.name, b.node_ids, b.joints, fd_packed=b.fd_packed,
                      velocity_tpdo=b.velocity_tpdo, sync_counter=b.sync_counter)
            for b in layout.buses
        ]
        self.ft_bus = ft_bus.name
        self.ft = FtDecoder(ft_bus.ft_sensor)
        self.all_nodes = tuple(n for b in layout.buses for n in b.node_ids)
        self.drive_infos: dict[int, DriveInfo] = {}
        self._cws: dict[str, list[int]] = {c.name: [0] * len(c.node_ids) for c in self.cycles}
        self._pos = np.zeros(6, np.int64)
        self._vel = np.zeros(6, np.int64)
        self._tq = np.zeros(6, np.int64)
        self._states: list[State] = [State.NOT_READY_TO_SWITCH_ON] * 6
        self._emcy: list[pdo.Emcy] = []
        self._prev_q: np.ndarray | None = None
        self.velocity_from_position = not all(c.velocity_tpdo for c in self.cycles)
        self.anomalies: dict[str, int] = {}
        self.cycles_done = 0
        self.missing_cycles_done = 0
        self.overruns_done = 0
        self._bus_fault: str | None = None
        self._seen_this_cycle: set[int] = set()
        self._running = False  # control cycles under way (node guarding armed)
        self._node_set = frozenset(self.all_nodes)
        self._ft_expected: int | None = None  # F/T sample counter the current cycle's reply carries
        self._ft_b_id = ft_bus.ft_sensor.frame_ids[1]
        # Frames this master sends itself (a bus that echoes them must not count them as strays).
        self._own_ids = {pdo.SYNC_ID, pdo.NMT_ID, pdo.FD_COMMAND_ID, 0x700 + MASTER_NODE_ID} | {
            base + n for n in self.all_nodes for base in (pdo.RPDO1_BASE, pdo.SDO_RX_BASE, pdo.SDO_TX_BASE)}

    # --- set-up -------------------------------------------------------------------------

    def wait_for_boot(self) -> None:
        """NMT reset communication until every node has sent its boot-up heartbeat."""
        for name in self.buses.names:
            wait = getattr(self.buses.bus(name), "wait_for_peer", None)
            if wait is None and hasattr(self.buses.bus(name), "inner"):
                wait = getattr(self.buses.bus(name).inner, "wait_for_peer", None)  # type: ignore[attr-defined]
            if wait is not None:
                wait(self.boot_timeout_s)
        deadline = time.monotonic() + self.boot_timeout_s
        seen: set[int] = set()
        while time.monotonic() < deadline:
            for name in self.buses.names:
                self.buses.send(name, pdo.encode_nmt(pdo.NMT_RESET_COMMUNICATION, 0))
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end and len(seen) < len(self.all_nodes):
                for name in self.buses.names:
                    msg = self.buses.bus(name).recv(0.01)
                    if msg is None:
                        continue
                    if (msg.arbitration_id & 0x780) == pdo.HEARTBEAT_BASE and len(msg.data) == 1 \
                            and msg.data[0] == pdo.HB_BOOTUP:
                        seen.add(msg.arbitration_id & 0x7F)
            if seen >= set(self.all_nodes):
                return
        raise HilTimeoutError(
            f"no boot-up from node(s) {sorted(set(self.all_nodes) - seen)} within "
            f"{self.boot_timeout_s:.0f} s: is the plant (or are the drives) on the same buses?")

    def configure(self) -> None:
        """SDO set-up of every drive; the drives' torque scaling must be the scenario's."""
        consumer = (MASTER_NODE_ID, self.consumer_heartbeat_ms) if self.consumer_heartbeat_ms > 0 else None
        bus_cfg = {b.name: b for b in self.layout.buses}
        for c in self.cycles:
            # The PDO configuration the hand-packed cyclic frames assume, checked on every drive.
            pdos = {n: pdo_objects(n, **bus_cfg[c.name].drive_profile(n))  # type: ignore[arg-type]
                    for n in c.node_ids}
            infos = configure_drives(self.buses.bus(c.name), c.node_ids, eds_path=self.eds_path,
                                     consumer_heartbeat=consumer, sdo_timeout_s=self.sdo_timeout_s,
                                     pdo_config=pdos)
            self.drive_infos.update(infos)
            for j, nid in zip(c.joints, c.node_ids, strict=True):
                info = infos[nid]
                rated_mnm = round(self.sensors.torque.rated_nm[j] * 1000.0)
                if info.rated_torque_mnm != rated_mnm or \
                        info.max_torque_permille != self.sensors.torque.max_permille[j]:
                    raise ConfigError(
                        f"drive {nid} (joint {j + 1}) reports 0x6076 rated torque "
                        f"{info.rated_torque_mnm} mN.m and 0x6072 max {info.max_torque_permille} "
                        f"per-mille, the scenario scales torques with {rated_mnm} mN.m / "
                        f"{self.sensors.torque.max_permille[j]}; set sensors.torque.rated_nm / "
                        "max_permille to the drive's values (and sensors.torque.side = \"motor\" "
                        "for a drive behind a gearbox, the default: 0x6076 is the motor's torque)")
                self._check_position_scale(j, info)
        for name in self.buses.names:
            self.buses.send(name, pdo.encode_nmt(pdo.NMT_START, 0))

    def _check_position_scale(self, j: int, info: DriveInfo) -> None:
        """The drive's position units per joint revolution (CiA 402 factor group) must be the
        scenario's encoder counts, or every position and velocity would be decoded wrong."""
        if info.polarity:
            # CiA 402 0x607E inverts position (bit 7) and velocity (bit 6), on some drives the
            # torque too; the scenario's directions come from the URDF's gear signs instead,
            # and a sign read wrong closes the position loop with positive feedback.
            raise ConfigError(
                f"drive {info.node_id} (joint {j + 1}) has polarity 0x607E = 0x{info.polarity:02X} "
                "(bit 7: position inverted, bit 6: velocity inverted); set it to 0 on the drive "
                "and state the direction by the sign of the joint's gear ratio in the URDF")
        enc = self.sensors.encoder
        if enc.ideal:
            return  # lossless float bits on the wire: no counts to scale (an emulated drive)
        want = enc.counts_per_joint_rev(j)
        got = info.position_units_per_rev()
        if got is None:
            self._setup_warning(
                "position_scale_unchecked",
                f"drive {info.node_id} (joint {j + 1}) states no position scaling (no 0x6092 "
                "feed constant, no 0x608F encoder resolution): the scenario's "
                f"{want:.9g} counts per joint revolution are trusted unchecked")
            return
        have, source = got
        # Half a count per joint revolution: a drive that rounds 8206562.0992 (a 17-bit
        # encoder behind a 62.6111 gear) to an integer feed constant still passes.
        if abs(have - want) > 0.5:
            raise ConfigError(
                f"drive {info.node_id} (joint {j + 1}) has {have:.9g} position units per joint "
                f"revolution ({source}), the scenario decodes positions with {want:.9g} counts "
                "per joint revolution; set sensors.encoder.counts_per_rev / side to the "
                "drive's encoder, or its factor group (0x608F, 0x6091, 0x6092 or 0x6093) to the "
                "scenario's")
        self._check_velocity_units(j, info, have)

    def _check_velocity_units(self, j: int, info: DriveInfo, units_per_rev: float) -> None:
        """0x606C is decoded in position units per second: the velocity factor 0x6096 must
        then be the position factor (both turn user units into increments), or velocities
        (the inner loop's damping and the TDE) would be off by the ratio of the two."""
        vf = info.velocity_factor
        inc = info.increments_per_rev()
        where = f"drive {info.node_id} (joint {j + 1})"
        if vf is None or inc is None or not vf[1]:
            self._setup_warning(
                "velocity_units_unchecked",
                f"{where}: velocity units not stated (no 0x6096 velocity factor, or no 0x608F "
                "to compare it with): 0x606C is read as position units per second, unchecked")
            return
        want = inc[0] / units_per_rev  # increments per position unit
        have = vf[0] / vf[1]
        if abs(have - want) > 1e-6 * want:
            raise ConfigError(
                f"{where} has velocity factor 0x6096 = {vf[0]} / {vf[1]} = {have:.9g} increments "
                f"per velocity unit, but {want:.9g} increments per position unit, so 0x606C is "
                "not in position units per second as the controller decodes it; set 0x6096 "
                "to the position factor (encoder resolution x gear ratio / feed constant)")

    def _setup_warning(self, kind: str, message: str) -> None:
        """A set-up finding that does not stop the run: logged, and an MCAP event."""
        log.warning(message)
        if self.recorder is not None:
            self.recorder.event(kind, message, level="warning", process="controller")

    # --- one cycle's frames ---------------------------------------------------------------

    def _heartbeat(self) -> None:
        if self.heartbeat_ns <= 0:
            return
        now = time.monotonic_ns()
        if now >= self._next_heartbeat_ns:
            hb = pdo.encode_heartbeat(MASTER_NODE_ID, pdo.HB_OPERATIONAL)
            for name in self.buses.names:
                self.buses.send(name, hb)
            self._next_heartbeat_ns = now + self.heartbeat_ns

    def _send_cycle(self, torque_wire: np.ndarray) -> None:
        self._heartbeat()
        for c in self.cycles:
            tq = [int(torque_wire[j]) for j in c.joints]
            self.buses.send_all(c.name, c.codec.cycle_frames(self._cws[c.name], tq))
        self.ft.reset()
        self._seen_this_cycle.clear()
        if self._ft_expected is not None:
            self._ft_expected = (self._ft_expected + 1) & 0xFFFF

    def _feedback_complete(self) -> bool:
        return self.ft.complete and all(c.codec.feedback.complete for c in self.cycles)

    def _on_frame(self, bus_name: str, msg: can.Message) -> None:
        """One received frame: feedback, F/T, EMCY, or something to count and report.

        A malformed frame from a drive or the sensor (wrong length, bad payload) and a bus
        error frame are faults of the bus: the run stops on them (`self._bus_fault`). Frames
        of IDs this master does not expect (strays, spoofing) and repeats within one cycle
        are counted and recorded, never used.
        """
        if msg.is_error_frame:
            self._bus_fault = self._bus_fault or (
                f"bus {bus_name}: error frame 0x{msg.arbitration_id:X} (bus-off / error passive?)")
            return
        cid = msg.arbitration_id
        try:
            for c in self.cycles:
                if c.name == bus_name:
                    fb = c.codec.feedback
                    if cid in self._seen_this_cycle:
                        self._note("duplicate_frame", f"bus {bus_name}: 0x{cid:03X} twice in cycle")
                    if fb.on_frame(msg):
                        self._seen_this_cycle.add(cid)
                        return
                    break
            if bus_name == self.ft_bus and self.ft.on_frame(msg):
                if cid == self._ft_b_id and self._ft_expected is not None:
                    self._check_sample_counter()
                return
        except FrameError as exc:
            self._bus_fault = self._bus_fault or f"bus {bus_name}: malformed frame 0x{cid:03X}: {exc}"
            return
        base = cid & 0x780
        if base == pdo.EMCY_BASE and cid != pdo.SYNC_ID and len(msg.data) == 8:
            emcy = pdo.decode_emcy(msg)
            if emcy.error_code != pdo.EMCY_NO_ERROR:
                self._emcy.append(emcy)
            return
        if base == pdo.HEARTBEAT_BASE:
            node = cid & 0x7F
            if self._running and node in self._node_set and len(msg.data) == 1 \
                    and msg.data[0] != pdo.HB_OPERATIONAL:
                # A drive that restarted (boot-up 0x00) or left OPERATIONAL mid-run no longer
                # executes our commands as configured: stop, as a CANopen master's node guard does.
                state = {pdo.HB_BOOTUP: "boot-up (it restarted)", pdo.HB_STOPPED: "STOPPED",
                         pdo.HB_PRE_OPERATIONAL: "PRE-OPERATIONAL"}.get(msg.data[0], f"0x{msg.data[0]:02X}")
                self._bus_fault = self._bus_fault or f"node {node} heartbeat reports {state}"
            return
        if cid in self._own_ids:
            return
        self._note("unexpected_frame", f"bus {bus_name}: frame 0x{cid:X} (len {len(msg.data)}) not "
                   "expected by this master: ignored (stray or spoofed?)")

    def _check_sample_counter(self) -> None:
        """The F/T sensor's sample counter tags the SYNC a reply set belongs to. A reply to an
        older SYNC (it came late, after this cycle's SYNC went out) is stale: forget what was
        collected since the previous set, so this cycle completes only with fresh frames and
        a late cycle can never shift the feedback by one period for good."""
        got, want = self.ft.counter, self._ft_expected
        assert want is not None
        ahead = (got - want) & 0xFFFF
        if ahead == 0:
            return
        if ahead < 0x8000:  # the sensor skipped ahead (a SYNC we sent was lost): resync
            self._ft_expected = got
            self._note("sample_counter_jump", f"F/T sample counter {got}, expected {want}")
            return
        self._note("stale_feedback", f"reply set of an earlier SYNC (F/T counter {got}, expected "
                   f"{want}) arrived late: discarded")
        for c in self.cycles:
            c.codec.feedback.reset()
        self.ft.reset()
        self._seen_this_cycle.clear()

    def _note(self, kind: str, message: str) -> None:
        """Count an anomaly; record the first few of each kind (a flood must not flood the MCAP)."""
        n = self.anomalies.get(kind, 0) + 1
        self.anomalies[kind] = n
        if self.recorder is not None and (n <= 10 or n % 1000 == 0):
            self.recorder.event(kind, f"{message} (#{n})", level="warning", process="controller")

    def _wait_feedback(self, deadline_ns: int) -> bool:
        """Receive until this cycle's feedback is complete or `deadline_ns` (monotonic) passes."""
        while not self._feedback_complete():
            now = time.monotonic_ns()
            left_ns = deadline_ns - now
            if left_ns <= 0 or self._bus_fault is not None:
                return False
            if self.heartbeat_ns > 0:
                # A long wait (a stalled plant) must not silence the master's heartbeat.
                self._heartbeat()
                left_ns = min(left_ns, max(self._next_heartbeat_ns - now, 0))
            item = self.buses.recv(max(left_ns, 0) * 1e-9)
            if item is not None:
                self._on_frame(*item)
        return True

    def _collect(self) -> DriveFeedback:
        for c in self.cycles:
            fb = c.codec.feedback
            for slot, j in enumerate(c.joints):
                self._pos[j] = fb.position_counts[slot]
                self._vel[j] = fb.velocity_counts_s[slot]
                self._tq[j] = fb.torque_permille[slot]
            for slot, st in enumerate(fb.states()):
                self._states[c.joints[slot]] = st
        return DriveFeedback(self._pos.copy(), self._vel.copy(), self._tq.copy(),
                             np.asarray(self.ft.wrench_counts, dtype=np.int64))

    def enable(self) -> DriveFeedback:
        """CiA 402 enable sequence; returns the feedback of control cycle 0."""
        deadline = time.monotonic() + self.boot_timeout_s
        zeros = self.sensors.zero_torque_wire()
        while True:
            self._send_cycle(zeros)
            ok = self._wait_feedback(time.monotonic_ns() + int(self.feedback_timeout_s * 1e9))
            if ok:
                fb = self._collect()
                if all(s == State.OPERATION_ENABLED for s in self._states):
                    return fb
                for c in self.cycles:
                    self._cws[c.name] = [next_controlword(self._states[j], cw)
                                         for j, cw in zip(c.joints, self._cws[c.name], strict=True)]
            if time.monotonic() > deadline:
                raise HilTimeoutError(
                    f"drives not OPERATION ENABLED within {self.boot_timeout_s:.0f} s "
                    f"(states {[s.name for s in self._states]}, feedback complete={ok})")

    def safe_stop(self, reason: str) -> None:
        """Quick stop + zero torque to every drive (twice: a lost frame must not leave torque on)."""
        log.error("safe stop: %s", reason)
        self._running = False
        if self.recorder is not None:
            self.recorder.event("safe_stop", reason, level="error", process="controller")
        zeros = self.sensors.zero_torque_wire()
        for c in self.cycles:
            self._cws[c.name] = [CW_QUICK_STOP] * len(c.node_ids)
        for _ in range(2):
            try:
                self._send_cycle(zeros)
            except HilError as exc:
                log.error("safe stop: could not send: %s", exc)
        # Let the quick stop latch (one more SYNC), then NMT-stop the nodes: the plant ends.
        try:
            self._wait_feedback(time.monotonic_ns() + int(0.2e9))
            self._send_cycle(zeros)
            for name in self.buses.names:
                self.buses.send(name, pdo.encode_nmt(pdo.NMT_STOP, 0))
        except HilError as exc:
            log.error("safe stop: could not stop the nodes: %s", exc)
        self._drain_rx()

    def finish(self) -> None:
        """End of run: disable the drives (torque off), then NMT stop every node."""
        self._running = False
        zeros = self.sensors.zero_torque_wire()
        for c in self.cycles:
            self._cws[c.name] = [0] * len(c.node_ids)
        self._send_cycle(zeros)
        self._wait_feedback(time.monotonic_ns() + int(0.5e9))
        for name in self.buses.names:
            self.buses.send(name, pdo.encode_nmt(pdo.NMT_STOP, 0))
        self._drain_rx()

    def _drain_rx(self, quiet_s: float = 0.02, max_s: float = 0.2) -> None:
        """Read (and so record) what is still queued after the last NMT stop: frames that
        reached the socket after the last feedback, e.g. the drives' heartbeats, were on the
        bus and belong in the MCAP. Stops after `quiet_s` without a frame, at most `max_s`."""
        end = time.monotonic() + max_s
        try:
            while time.monotonic() < end:
                if self.buses.recv(quiet_s) is None:
                    return
        except (HilError, can.CanError, OSError) as exc:
            log.warning("after the run: could not read the remaining frames: %s", exc)

    # --- the loop -----------------------------------------------------------------------

    def partial_summary(self) -> Mapping[str, object]:
        """What a run that ended early had done (for the summary of a safe stop)."""
        return {"cycles": self.cycles_done, "mode": self.mode, "overruns": self.overruns_done,
                "missing_feedback_cycles": self.missing_cycles_done}

    def _measurement(self, k: int, fb: DriveFeedback) -> Measurement:
        meas = self.sensors.measurement(k * self.period_ns, fb)
        if self.velocity_from_position:
            # Layouts without a velocity TPDO: backward difference of the decoded positions.
            dq = np.zeros(6) if self._prev_q is None else (meas.q_rad - self._prev_q) / self.period_s
            self._prev_q = meas.q_rad
            meas = Measurement(meas.t_ns, meas.q_rad, dq, meas.wrench_S, meas.tau_prev_nm)
        return meas

    def _record(self, k: int, meas: Measurement, u: np.ndarray, timing: ControllerCycle) -> None:
        rec = self.recorder
        if rec is None:
            return
        wall = time.time_ns()
        mono = time.monotonic_ns()
        rec.controller_cycle(timing, wall_ns=wall)
        rec.joint_state(JointState(mono, wall, JOINT_NAMES, tuple(meas.q_rad.tolist()),
                                   tuple(meas.dq_rad_s.tolist()), tuple(u.tolist())),
                        topic="/controller/joint_state")
        rec.wrench(Wrench(mono, wall, "sensor", tuple(meas.wrench_S.tolist())),
                   topic="/controller/wrench_measured")
        if self.record_internals:
            ints = self.controller.internals()
            keys = tuple(ints)
            if keys != self._task_keys:
                self._task_keys = keys
                self._task_layout = tuple((key, int(np.size(v))) for key, v in ints.items())
            # One float64 buffer, copied into the recorder's ring; the writer process splits
            # it into the TaskState.
            flat = np.concatenate([np.ravel(v) for v in ints.values()]).astype(np.float64, copy=False)
            rec.task_state_packed("/controller/task_state", mono, wall, k, self._task_layout, flat)

    def run(self, n_cycles: int) -> ControlResult:
        """Set up, then `n_cycles` control cycles; always ends torque-off (finish or safe stop)."""
        if n_cycles <= 0:
            raise ConfigError(f"n_cycles = {n_cycles}: must be > 0")
        # The GC's full pass before the loop took up to 115 ms: do it before the first
        # heartbeat, which starts the drives' consumer timeout (hil.control.rt.GcPause.prepare).
        self.gc.prepare()
        try:
            return self._run(n_cycles)
        finally:
            self.gc.release()

    def _run(self, n_cycles: int) -> ControlResult:
        self.wait_for_boot()
        self.configure()
        fb = self.enable()
        self._ft_expected = self.ft.counter  # the sample of control cycle 0
        self._running = True
        # Wire logs for in-process callers; off by default: a long run would grow RSS by
        # ~100 B a cycle (the recording already holds every frame).
        n_log = n_cycles if self.keep_wire_log else 0
        cmd_log = np.zeros((n_log, 6), np.int64)
        q_log = np.zeros((n_log, 6), np.int64)
        pacing = self.mode == "realtime"
        loop = FixedPeriodLoop(replace(self.rt, period_ns=self.period_ns, pacing=pacing))
        cmd = self.sensors.zero_torque_wire()
        u_prev: np.ndarray | None = None
        q_prev: np.ndarray | None = None
        missing_cycles = 0
        progress_every = max(1, n_cycles // 50)
        overruns = 0
        sent_ns = cycle_sync_ns = 0
        # Every drive is enabled: from now on every command frame says "enable operation"
        # (safe_stop / finish replace it).
        for c in self.cycles:
            self._cws[c.name] = [CW_ENABLE_OPERATION] * len(c.node_ids)
        t_start = time.perf_counter()
        k = 0
        gc_pause = self.gc
        try:
            with gc_pause:
                for timing in loop.cycles(n_cycles):
                    k = timing.index
                    fb_ns: int | None = time.monotonic_ns()
                    due = 1 << 62  # cycle 0's sample came with the enable sequence: never late
                    if k > 0:
                        if pacing:
                            self._send_cycle(cmd)  # the command of cycle k-1, on the period's tick
                            # Due before the next deadline (minus compute headroom). Later feedback
                            # is still this cycle's sample (the plant's time advances per SYNC): use
                            # it, count it late (the loop then overruns and skips a slot), and stop
                            # only when it is missing for the watchdog's cycles. Computing on a stale
                            # or skipped sample would feed the TDE a false acceleration.
                            due = timing.scheduled_ns + self.period_ns - self.rt.spin_margin_ns
                            limit = timing.scheduled_ns + self.period_ns * self.safety.watchdog_cycles
                        else:
                            due = limit = time.monotonic_ns() + int(self.feedback_timeout_s * 1e9)
                        complete = self._wait_feedback(limit)
                        if not complete:
                            if self._bus_fault is not None:
                                raise SafetyStop(f"cycle {k}: {self._bus_fault}")
                            what = (f"{self.feedback_timeout_s} s" if not pacing else
                                    f"{self.safety.watchdog_cycles} cycles (watchdog)")
                            raise SafetyStop(
                                f"cycle {k}: feedback incomplete after {what} "
                                f"(drives {[c.codec.feedback.complete for c in self.cycles]}, "
                                f"F/T {self.ft.complete})")
                        fb_ns = time.monotonic_ns()
                        if fb_ns > due:
                            missing_cycles += 1  # late: after the cycle's due time
                        fb = self._collect()
                        if self._bus_fault is not None:
                            raise SafetyStop(f"cycle {k}: {self._bus_fault}")
                        if self._emcy:
                            e = self._emcy[0]
                            raise SafetyStop(f"EMCY 0x{e.error_code:04X} from node {e.node_id}")
                        if any(s != State.OPERATION_ENABLED for s in self._states):
                            raise SafetyStop(f"cycle {k}: drive states {[s.name for s in self._states]}")
                    c0 = time.monotonic_ns()
                    meas = self._measurement(k, fb)
                    u = np.asarray(self.controller.update(meas), dtype=np.float64)
                    if u.shape != (6,) or not np.all(np.isfinite(u)):
                        raise SafetyStop(f"cycle {k}: controller returned {u}")
                    violation = self.safety.check(k, meas, u, u_prev, self.period_s, q_prev)
                    q_prev = meas.q_rad
                    if violation is not None:
                        raise SafetyStop(violation)
                    u_prev = u
                    cmd = self.sensors.encode_command(u)
                    compute_ns = time.monotonic_ns() - c0
                    if not pacing:
                        # Lock-step: the command goes out now and the plant steps while this
                        # process records the cycle (recording is off the round trip).
                        sent_ns = time.monotonic_ns()
                        self._send_cycle(cmd)
                    if n_log:
                        cmd_log[k] = cmd
                        q_log[k] = fb.position_counts
                    if timing.overrun:
                        overruns += 1
                    self._record(k, meas, u, ControllerCycle(
                        # Lock-step: the cycle's SYNC left at the end of the previous cycle; its
                        # time is the "wake" the report measures the round trip from.
                        k, timing.scheduled_ns, timing.woke_ns if pacing or k == 0 else cycle_sync_ns,
                        compute_ns, fb_ns, timing.overrun,
                        overruns, 0, 1 if (pacing and fb_ns is not None and fb_ns > due) else 0))
                    cycle_sync_ns = sent_ns  # the SYNC of cycle k + 1
                    self.cycles_done = k + 1
                    self.missing_cycles_done = missing_cycles
                    self.overruns_done = overruns
                    gc_pause.guard()
                    if self.progress is not None and (k + 1) % progress_every == 0:
                        self.progress(k + 1, n_cycles)
                # The last command goes out too, so the plant steps n_cycles times like the closed loop.
                if pacing:
                    self._send_cycle(cmd)
                self._wait_feedback(time.monotonic_ns() + int(self.feedback_timeout_s * 1e9))
        except BaseException as exc:
            self.safe_stop(f"{type(exc).__name__}: {exc}")
            raise
        wall = time.perf_counter() - t_start
        self.finish()
        summary = loop.summary()
        return ControlResult(
            cycles=k + 1, period_s=self.period_s, mode=self.mode, wall_s=wall, overruns=summary.overruns,
            missing_feedback_cycles=missing_cycles,
            jitter_p99_us=summary.jitter.p99_us if pacing else None,
            tau_cmd_wire=cmd_log[:min(k + 1, n_log)], q_counts=q_log[:min(k + 1, n_log)])


def result_summary(r: ControlResult) -> Mapping[str, object]:
    return {"cycles": r.cycles, "mode": r.mode, "wall_s": round(r.wall_s, 3),
            "speed_x_real_time": round(r.speed_x_real_time, 3),
            "overruns": r.overruns, "missing_feedback_cycles": r.missing_feedback_cycles,
            "jitter_p99_us": r.jitter_p99_us}
