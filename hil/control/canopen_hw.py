"""The CANopen master as `hil.control.hardware.Hardware`: everything between the control
step and the buses, from boot to safe stop.

The same code drives emulated drives today and real CiA 402 drives tomorrow: all it assumes
is the layout (which node IDs on which bus), the EDS and the F/T layout.

`start()`, per bus: NMT reset communication until every node's boot-up heartbeat is seen
(this also finds a plant that started before us), SDO configuration through python
canopen (identity, 0x6072 written from the scenario, 0x1016, PDO mapping, 0x6060 = 10
CST, then the checks `hil scan` prints too, `hil.fieldbus.checks`: 0x6072/0x6076 against
the scenario's torque scaling, position and velocity units, polarity), NMT start, then the
CiA 402 enable sequence over the cyclic frames; the first feedback in which every drive
reports OPERATION ENABLED is control cycle 0's. `write(cmd)`: each drive's RPDO
(controlword + target torque) and SYNC on every bus, the polled F/T sensor's request after
SYNC, plus the master's heartbeat when due.
`read(deadline)`: frames until every TPDO and the F/T frames of the cycle are in (None
at the deadline: the loop misses the cycle, or stops); a bus error or malformed frame, an EMCY, a drive leaving OPERATION
ENABLED or a node's heartbeat leaving OPERATIONAL raises `SafetyStop`; strays and repeats
are counted (`anomalies`) and recorded. `stop(None)`: disable, NMT stop; `stop(reason)`:
quick stop and zero torque to every drive, then NMT stop.

After a missed cycle (feedback incomplete at the deadline) the next SYNC goes out and the
partial reply set is discarded with it (`_send_cycle` resets the cycle's feedback). Its
missing frames may still come, after that SYNC, and must not pass for the new cycle's.
The F/T sensor's sample counter tags its reply set (`_check_sample_counter` discards a
stale one, with what was collected since the SYNC); TPDOs carry no such tag, so the
master uses the order of a bus (frames of one bus arrive in the order they were sent, and
a reply set of SYNC k is sent before the one of SYNC k+1): a TPDO whose ID was outstanding
at the miss, arriving on its bus before any frame that can only be the new set's (an ID
that was not outstanding), may be the old set's. It is taken but not counted: the cycle
completes only with a second frame of that ID (the new one, which overwrites it) or stays
incomplete and is missed too. A lost (not late) TPDO therefore costs one missed cycle, or
two when it was the first of its bus's reply set; a late one never shifts the feedback by
a period.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path

import can
import numpy as np

from hil.control.step import velocity_from_position
from hil.errors import ConfigError, FrameError, HilError, HilTimeoutError, SafetyStop
from hil.fieldbus import pdo
from hil.fieldbus.checks import drive_findings, joint_scaling
from hil.fieldbus.cia402 import CW_ENABLE_OPERATION, CW_QUICK_STOP, State
from hil.fieldbus.ftsensor import FtDecoder, FtSensorConfig
from hil.fieldbus.layout import MASTER_NODE_ID, BusConfig, Layout
from hil.fieldbus.master import CyclicCodec, DriveInfo, Feedback, configure_drives, next_controlword
from hil.fieldbus.pdo_map import pdo_objects
from hil.fieldbus.profile import EDS_PATH
from hil.recording.recorder import Recorder
from hil.sensors import DriveFeedback, SensorSuite
from hil.transport.busset import BusSet

log = logging.getLogger(__name__)



class _BusCycle:
    """Per-bus codec + which layout joints its slots are."""

    def __init__(self, name: str, node_ids: Sequence[int], joints: Sequence[int], *,
                 fd_packed: bool, velocity_tpdo: bool, sync_counter: bool) -> None:
        self.name = name
        self.node_ids = tuple(node_ids)
        self.joints = tuple(joints)
        self.codec = CyclicCodec(node_ids, fd_packed=fd_packed, velocity_tpdo=velocity_tpdo,
                                 sync_counter=sync_counter)
        self.tpdo_ids = self.codec.feedback.frame_ids


def _checked_ft_bus(layout: Layout, buses: BusSet, boot_timeout_s: float) -> tuple[BusConfig, FtSensorConfig]:
    """The master's wiring checked (every layout bus opened, a bus with the F/T sensor, a
    boot timeout); the sensor's bus and its configuration."""
    if not boot_timeout_s > 0:
        raise ConfigError(f"boot timeout {boot_timeout_s} s: must be > 0 (--boot-timeout)")
    missing = [b.name for b in layout.buses if b.name not in buses.buses]
    if missing:
        raise ConfigError(f"layout {layout.name} needs buses {missing} that were not opened")
    ft_bus = layout.ft_bus()
    if ft_bus is None or ft_bus.ft_sensor is None:
        raise ConfigError(f"layout {layout.name}: no bus carries the F/T sensor")
    return ft_bus, ft_bus.ft_sensor


def _feedback_index(cycles: Sequence[_BusCycle]) -> tuple[tuple[Feedback, ...], dict[str, Feedback], bool]:
    """The buses' feedback collectors; the one each bus name's TPDOs go to (the first cycle
    of the name, as `_on_frame` picks it); whether one bus carries joints 0..5 in order."""
    fb_of: dict[str, Feedback] = {}
    for c in cycles:
        fb_of.setdefault(c.name, c.codec.feedback)
    one = len(cycles) == 1 and cycles[0].joints == tuple(range(6))
    return tuple(c.codec.feedback for c in cycles), fb_of, one


class CanopenMaster:
    """A CANopen master over `buses` for the drives and the F/T sensor of `layout`.

    Timeouts in seconds; `heartbeat_ms` is the master's own heartbeat period (0: none),
    `consumer_heartbeat_ms` what every drive's 0x1016 is set to (0: not written).
    """

    def __init__(self, layout: Layout, buses: BusSet, sensors: SensorSuite, *,
                 recorder: Recorder | None = None, feedback_timeout_s: float = 5.0,
                 boot_timeout_s: float = 30.0, sdo_timeout_s: float = 2.0,
                 heartbeat_ms: int = 0, consumer_heartbeat_ms: int = 0,
                 eds_path: Path = EDS_PATH, silent_wait_ns: int = 0,
                 silent_text: str = "", silent_grace_ns: int = 1_000_000) -> None:
        ft_bus, ft_sensor = _checked_ft_bus(layout, buses, boot_timeout_s)
        self.layout, self.buses, self.sensors, self.recorder = layout, buses, sensors, recorder
        # Real time: a silent peer's reply is waited for this much longer (see `read`).
        self.silent_wait_ns, self.silent_text, self.silent_grace_ns = silent_wait_ns, silent_text, silent_grace_ns
        self.feedback_timeout_s, self.boot_timeout_s = feedback_timeout_s, boot_timeout_s
        self.eds_path = eds_path
        # CANopen heartbeat of the master (node MASTER_NODE_ID): the drives consume it
        # (0x1016, written at set-up) and fault if it stops, e.g. when this process dies.
        self.heartbeat_ns = heartbeat_ms * 1_000_000
        self.consumer_heartbeat_ms = consumer_heartbeat_ms
        self.sdo_timeout_s = sdo_timeout_s
        self._next_heartbeat_ns = 0
        self.cycles = [
            _BusCycle(b.name, b.node_ids, b.joints, fd_packed=b.fd_packed,
                      velocity_tpdo=b.velocity_tpdo, sync_counter=b.sync_counter)
            for b in layout.buses
        ]
        self.ft_bus = ft_bus.name
        self._fbs, self._fb_of, self._one_bus_in_order = _feedback_index(self.cycles)
        self.ft = FtDecoder(ft_sensor)
        self.all_nodes = tuple(n for b in layout.buses for n in b.node_ids)
        self.drive_infos: dict[int, DriveInfo] = {}
        self._cws: dict[str, list[int]] = {c.name: [0] * len(c.node_ids) for c in self.cycles}
        self._pos, self._vel, self._tq = (np.zeros(6, np.int64) for _ in range(3))
        self._states: list[State] = [State.NOT_READY_TO_SWITCH_ON] * 6
        self._emcy: list[pdo.Emcy] = []
        self.velocity_from_position = velocity_from_position(layout)
        self.anomalies: dict[str, int] = {}
        self._k = 0  # the control cycle whose feedback is awaited
        self._bus_fault: str | None = None
        self._seen_this_cycle: set[int] = set()
        # After a missed cycle (module docstring): per bus, the TPDO IDs outstanding at the
        # miss (`_outstanding`), armed for the next cycle at its SYNC (`_suspect`); IDs taken
        # but not counted yet, whose second frame is the one to use (`_unconfirmed`).
        self._outstanding: dict[str, set[int]] = {}
        self._suspect: dict[str, set[int]] = {}
        self._unconfirmed: set[int] = set()
        self._running = False  # control cycles under way (node guarding armed)
        self._node_set = frozenset(self.all_nodes)
        self._ft_expected: int | None = None  # F/T sample counter the current cycle's reply carries
        self._ft_jump: int | None = None  # a counter ahead of the expected one, not yet confirmed
        self._heard_stale = False  # this cycle discarded a stale reply set (the peer is alive)
        self._ft_b_id = ft_sensor.frame_ids[1]
        # The sensor's reply ids `_take` hands to the decoder directly: not a TPDO id of the
        # sensor's bus (a TPDO is matched first, in `_on_frame` too).
        self._ft_ids = frozenset(ft_sensor.frame_ids) - self._fb_of[self.ft_bus].frame_ids
        # Frames this master sends itself (a bus that echoes them must not count them as strays).
        self._own_ids = {pdo.SYNC_ID, pdo.NMT_ID, pdo.FD_COMMAND_ID, 0x700 + MASTER_NODE_ID,
                         ft_sensor.base_id} | {
            base + n for n in self.all_nodes for base in (pdo.RPDO1_BASE, pdo.SDO_RX_BASE, pdo.SDO_TX_BASE)}

    # --- the Hardware protocol ----------------------------------------------------------

    def start(self) -> DriveFeedback:
        """Boot, configure and enable every drive; the feedback of control cycle 0."""
        self.wait_for_boot()
        self.configure()
        fb = self.enable()
        self._ft_expected = self.ft.counter  # the sample of control cycle 0
        self._running = True
        self._k = 0
        # Every drive is enabled: from now on every command frame says "enable operation"
        # (stop replaces it).
        for c in self.cycles:
            self._cws[c.name] = [CW_ENABLE_OPERATION] * len(c.node_ids)
        return fb

    def write(self, command_wire: np.ndarray) -> None:
        self._send_cycle(command_wire)

    def read(self, deadline_ns: int) -> DriveFeedback | None:
        """The next cycle's feedback, None when incomplete at `deadline_ns`; a fault of the
        bus or a drive raises `SafetyStop`. With `silent_wait_ns`, a read that heard nothing
        at all of its reply by `deadline_ns` waits that much longer for it (a slow or stalled
        peer, not a lost frame), then raises `SafetyStop` ("feedback incomplete after
        {silent_text}")."""
        self._k += 1
        k = self._k
        ok = self._wait_feedback(deadline_ns)
        if not ok and self.silent_wait_ns > 0 and self._bus_fault is None and not self._heard_any():
            # Not one frame of the reply: the peer is slow or stalled, not lossy. A new SYNC
            # would only queue up behind it (a stalled plant would then run the backlog on
            # held torque); wait for this reply instead, up to the watchdog.
            ok = self._wait_feedback(deadline_ns + self.silent_wait_ns, until_heard=True)
            if not ok and self._bus_fault is None and not self._heard_any():
                raise SafetyStop(f"cycle {k}: feedback incomplete after {self.silent_text} ({self.missing()})")
        if not ok:
            if self._bus_fault is not None:
                raise SafetyStop(f"cycle {k}: {self._bus_fault}")
            self._note("missed_cycle", f"cycle {k}: feedback incomplete at its deadline ({self.missing()})")
            heard = self._seen_this_cycle
            self._outstanding = {c.name: set(c.tpdo_ids - heard) for c in self.cycles
                                 if not c.tpdo_ids <= heard}
            return None
        fb = self._collect()
        if self._bus_fault is not None:
            raise SafetyStop(f"cycle {k}: {self._bus_fault}")
        if self._emcy:
            e = self._emcy[0]
            raise SafetyStop(f"EMCY 0x{e.error_code:04X} from node {e.node_id}")
        if self._states.count(State.OPERATION_ENABLED) != len(self._states):
            raise SafetyStop(f"cycle {k}: drive states {[s.name for s in self._states]}")
        return fb

    def _heard_any(self) -> bool:
        """Some frame of this cycle's reply came (a TPDO or an F/T frame)."""
        return bool(self._seen_this_cycle) or self.ft.heard or self._heard_stale

    def missing(self) -> str:
        return f"drives {[c.codec.feedback.complete for c in self.cycles]}, F/T {self.ft.complete}"

    def stop(self, reason: str | None) -> None:
        """None: the last feedback, then torque off and NMT stop; else a safe stop."""
        if reason is not None:
            self.safe_stop(reason)
            return
        self._suspect = {}  # the last feedback only ends the run: whatever comes will do
        try:
            self._wait_feedback(time.monotonic_ns() + int(self.feedback_timeout_s * 1e9))
        except BaseException as exc:
            self.safe_stop(f"{type(exc).__name__}: {exc}")
            raise
        self.finish()

    # --- set-up -------------------------------------------------------------------------

    def wait_for_boot(self) -> None:
        """NMT reset communication until every node has sent its boot-up heartbeat."""
        for name in self.buses.names:
            # Zenoh: frames sent before discovery matched are lost (through every wrapper).
            self.buses.wait_for_peer(name, self.boot_timeout_s)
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
            scaling = {nid: joint_scaling(self.sensors, j) for j, nid in zip(c.joints, c.node_ids, strict=True)}
            infos = configure_drives(self.buses.bus(c.name), c.node_ids, eds_path=self.eds_path,
                                     consumer_heartbeat=consumer, sdo_timeout_s=self.sdo_timeout_s,
                                     pdo_config=pdos, sync_cob_id=bus_cfg[c.name].drive_sync_cob_id,
                                     max_torque_permille={
                                         n: s.max_torque_permille for n, s in scaling.items()})
            self.drive_infos.update(infos)
            # The checks `hil scan` prints too (hil.fieldbus.checks): refuse stops, warn goes on.
            for nid in c.node_ids:
                for f in drive_findings(infos[nid], scaling[nid], before_setup=False,
                                        consumer_ms=self.consumer_heartbeat_ms):
                    if f.level == "refuse":
                        raise ConfigError(f.message)
                    if f.level == "warn":
                        self._setup_warning(f.kind, f.message)
        for name in self.buses.names:
            self.buses.send(name, pdo.encode_nmt(pdo.NMT_START, 0))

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
        wire = np.asarray(torque_wire).tolist()  # Python ints, once (not a numpy scalar a joint)
        for c in self.cycles:
            tq = wire if self._one_bus_in_order else [wire[j] for j in c.joints]
            frames = c.codec.cycle_frames(self._cws[c.name], tq)
            if c.name == self.ft_bus:
                frames = frames + self.ft.cycle_frames()  # a polled sensor's request, after SYNC
            self.buses.send_all(c.name, frames)
        self.ft.reset()
        self._seen_this_cycle.clear()
        self._unconfirmed.clear()
        self._heard_stale = False
        self._suspect, self._outstanding = self._outstanding, {}
        if self._ft_expected is not None:
            self._ft_expected = (self._ft_expected + 1) & 0xFFFF

    def _feedback_complete(self) -> bool:
        if not self.ft.complete:
            return False
        for fb in self._fbs:  # noqa: SIM110 (a loop: no generator object per call, per frame)
            if not fb.complete:
                return False
        return True

    def _take(self, bus_name: str, msgs: list[can.Message], limit: int) -> int:
        """The frames of one transport batch in order, at most `limit`, until this cycle's
        feedback is complete or a frame faults the bus; returns how many were taken (the
        caller hands the rest back, as the frame-by-frame loop left them unread). A
        well-formed TPDO not seen yet this cycle, outside the cycle after a miss, is
        `Feedback.take`n in one call; every other frame goes through `_on_frame`."""
        fb = self._fb_of.get(bus_name)
        seen = self._seen_this_cycle
        ft_ids = self._ft_ids if bus_name == self.ft_bus else ()
        n = 0
        for msg in msgs:
            if n >= limit:
                break
            n += 1
            cid = msg.arbitration_id
            if fb is not None and not self._suspect and cid not in seen and fb.take(msg):
                seen.add(cid)
                if not fb.complete:
                    continue
            elif cid in ft_ids and not msg.is_error_frame:
                # The sensor's reply frame (no TPDO id: `_ft_ids` leaves those out), what
                # `_on_frame` does with it, without its search through the TPDOs.
                try:
                    self.ft.on_frame(msg)
                except FrameError as exc:
                    self._bus_fault = self._bus_fault or f"bus {bus_name}: malformed frame 0x{cid:03X}: {exc}"
                    break
                if cid == self._ft_b_id and self._ft_expected is not None:
                    self._check_sample_counter()
            else:
                self._on_frame(bus_name, msg)
                if self._bus_fault is not None:
                    break
            if self._feedback_complete():
                break
        return n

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
                        if cid in self._unconfirmed:
                            self._unconfirmed.discard(cid)
                            self._note("stale_feedback", f"bus {bus_name}: 0x{cid:03X} twice after a "
                                       "missed cycle: the first was the missed SYNC's, replaced")
                        else:
                            self._note("duplicate_frame", f"bus {bus_name}: 0x{cid:03X} twice in cycle")
                    if fb.on_frame(msg):
                        self._seen_this_cycle.add(cid)
                        if self._suspect:
                            self._after_miss(bus_name, fb, cid)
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

    def _after_miss(self, bus_name: str, fb: Feedback, cid: int) -> None:
        """A TPDO in the cycle after a missed one: see the module docstring."""
        sus = self._suspect.get(bus_name)
        if not sus:
            return
        if cid in sus:  # the missed SYNC's late frame, or this SYNC's: not counted yet
            sus.discard(cid)
            fb.forget(cid)
            self._unconfirmed.add(cid)
        else:  # only this SYNC's set has it: what follows on this bus is this set's too
            del self._suspect[bus_name]

    def _check_sample_counter(self) -> None:
        """The F/T sensor's sample counter tags the SYNC a reply set belongs to. A reply to an
        older SYNC (it came late, after this cycle's SYNC went out) is stale: forget what was
        collected since the previous set, so this cycle completes only with fresh frames and
        a late cycle can never shift the feedback by one period for good."""
        got, want = self.ft.counter, self._ft_expected
        assert want is not None
        ahead = (got - want) & 0xFFFF
        if ahead == 0:
            self._ft_jump = None
            return
        if ahead < 0x8000:
            # Ahead: the sensor skipped SYNCs we sent (lost), or this counter is corrupt. The
            # set is this cycle's either way; resync only when the next set confirms the
            # jump (a corrupt counter once resynced would read every later set as stale).
            confirmed = self._ft_jump is not None and got == (self._ft_jump + 1) & 0xFFFF
            self._ft_jump = None if confirmed else got
            if confirmed:
                self._ft_expected = got
            self._note("sample_counter_jump", f"F/T sample counter {got}, expected {want}"
                       + ("" if confirmed else " (resynced if the next set confirms it)"))
            return
        if self._ft_jump is not None and got == (self._ft_jump + 1) & 0xFFFF:
            # The set after a jump confirms it: the sensor did skip; this set is current.
            self._ft_expected, self._ft_jump = got, None
            self._note("sample_counter_jump", f"F/T sample counter {got}: jump confirmed, resynced")
            return
        self._ft_jump = None
        self._heard_stale = True  # the peer answers: a miss at the deadline, not a silent wait
        self._note("stale_feedback", f"reply set of an earlier SYNC (F/T counter {got}, expected "
                   f"{want}) arrived late: discarded")
        for c in self.cycles:
            c.codec.feedback.reset()
        self.ft.reset()
        self._seen_this_cycle.clear()
        self._unconfirmed.clear()

    def _note(self, kind: str, message: str) -> None:
        """Count an anomaly; record the first few of each kind (a flood must not flood the MCAP)."""
        n = self.anomalies.get(kind, 0) + 1
        self.anomalies[kind] = n
        if self.recorder is not None and (n <= 10 or n % 1000 == 0):
            self.recorder.event(kind, f"{message} (#{n})", level="warning", process="controller")

    def _wait_feedback(self, deadline_ns: int, *, until_heard: bool = False) -> bool:
        """Receive until this cycle's feedback is complete or `deadline_ns` (monotonic) passes.
        At the deadline the frames already received are still taken: a reply set that came
        in one batch is not cut in two by the time its decoding took. `until_heard` (the
        wait for a silent peer's reply): the first frame of the reply ends the wait as if
        the wait one period later (the reply is late, not lost: what comes with it is taken,
        and a frame still missing then is a lost one, a missed cycle)."""
        late_left = 64  # frames taken past the deadline at most (a flood cannot hold us)
        while not self._feedback_complete():
            now = time.monotonic_ns()
            left_ns = deadline_ns - now
            if self._bus_fault is not None:
                return False
            if until_heard and self._heard_any():
                # The rest of the set gets one more period (frames of other buses, or of a
                # transport that delivers frame by frame, follow the first).
                until_heard = False
                deadline_ns = min(deadline_ns, now + self.silent_grace_ns)
                left_ns = deadline_ns - now
            if left_ns <= 0:
                got = self.buses.recv_batch(0) if late_left > 0 else None
                if got is None:
                    return False
                name, msgs = got
                n = self._take(name, msgs, late_left)
                late_left -= n
                if n < len(msgs):
                    self.buses.unread(name, msgs[n:])
                continue
            if self.heartbeat_ns > 0:
                # A long wait (a stalled plant) must not silence the master's heartbeat.
                self._heartbeat()
                left_ns = min(left_ns, max(self._next_heartbeat_ns - now, 0))
            got = self.buses.recv_batch(max(left_ns, 0) * 1e-9)
            if got is not None:
                name, msgs = got
                n = self._take(name, msgs, len(msgs))
                if n < len(msgs):
                    self.buses.unread(name, msgs[n:])
        return True

    def _collect(self) -> DriveFeedback:
        if self._one_bus_in_order:
            # One bus whose slots are the joints 0..5: its lists are the arrays, in order.
            fb = self._fbs[0]
            self._states = fb.states()
            return DriveFeedback(np.array(fb.position_counts, dtype=np.int64),
                                 np.array(fb.velocity_counts_s, dtype=np.int64),
                                 np.array(fb.torque_permille, dtype=np.int64),
                                 np.array(self.ft.wrench_counts, dtype=np.int64))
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
