"""An emulated CiA 402 servo drive node in cyclic synchronous torque mode (no physics).

What a real CANopen drive does on the bus, driven by frames and by the plant: NMT
(boot-up heartbeat on `start()`, start/stop/pre-operational/reset), an SDO server backed by
python canopen's `LocalNode` and the shipped EDS (`hil/data/cia402_drive.eds`), the CiA 402
state machine on controlword/statusword, SYNC-latched RPDOs (the last RPDO received before
SYNC k is applied from SYNC k), SYNC-sampled TPDOs and a heartbeat producer (0x1017). The
cyclic frames are hand-packed (`hil.fieldbus.pdo`); canopen's own PDO/NMT machinery is not
used on the drive side because it neither sends TPDOs on SYNC nor runs without wall-clock
threads (its heartbeat is a `send_periodic` task), which would break lock-step determinism.

The drive holds no physics. The plant process, per SYNC k (canonical cycle, contracts 3):

    torque_permille = drive.latch()           # RPDO latched at SYNC k: applied over [t_k-1, t_k]
    ... plant.step(torque_permille * rated / 1000, period)  ...
    frames = drive.sample(JointSample(...))   # TPDOs carry the state at t_k

`on_sync(sample)` does both for a plant that already knows the sampled state. No method
touches a bus: every method returns the frames to send, so N drives on one or several
buses live in one process and time is whatever the caller says (`tick(now_ns)`).

Communication-fault reactions, as a real drive reacts (every one: EMCY, CiA 402 fault
reaction = torque off at once, then FAULT; leaving FAULT only by the CiA 402 fault reset,
a rising edge of controlword bit 7, and only once the cause is gone):

- RPDO timeout (`rpdo_timeout_syncs` SYNCs in OPERATION ENABLED without an RPDO): 0x8250.
- SYNC timeout (`sync_timeout_ms` without a SYNC in OPERATION ENABLED, armed by the first
  SYNC): 0x8100 "communication, generic" with vendor byte 0 = 0x01. CiA 301 has no SYNC
  timeout code; 0x8240 means "unexpected SYNC data length" and is what `check_sync` sends
  for a SYNC of the wrong length (the frame is then not treated as a SYNC).
- Master heartbeat lost (0x1016:1 consumer: master node id and time; armed by the first
  heartbeat received, CiA 301): 0x8130; a reset is refused until heartbeats return.

The time of these checks is the caller's clock: `tick(now_ns)` runs them, and SYNCs and
heartbeats are stamped with the `now_ns` passed to `latch` / `on_frame` or, when omitted,
the last `tick` (the plant ticks right after each `recv`, so that is the arrival time).
`next_deadline_ns()` tells the caller when the next check (or heartbeat) is due.

Position scaling is the CiA 402 factor group, read-only (the plant's encoder model fixes
it): 0x608F encoder increments per motor revolution, 0x6091 gear ratio (motor revolutions
per shaft revolution) and 0x6092 feed constant (position units per shaft revolution). The
position unit of 0x6064 is one count of the scenario's encoder, so 0x6092 is what the
master checks; 0x606C is in position units per second, so the velocity factor 0x6096 equals
the position factor (increments per position unit; 0x6093 in DSP402 v2 drives).

The SYNC COB-ID 0x1005 (CiA 301) reads the frame this drive takes as its SYNC: 0x080, or on
the CAN FD packed profile the command frame (0x110), which the master checks there; it is
read-only, as the layout profile fixes it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import can
import canopen
from canopen.objectdictionary import UNSIGNED8, UNSIGNED32, ODArray, ODVariable
from canopen.sdo import SdoAbortedError

from hil.errors import ConfigError, FrameError
from hil.fieldbus import pdo
from hil.fieldbus.cia402 import Cia402StateMachine, State
from hil.fieldbus.pdo_map import PdoEntry, pdo_objects
from hil.fieldbus.profile import (  # noqa: F401 - DEVICE_TYPE, EDS_PATH, MODE_CST re-exported
    DEVICE_TYPE,
    EDS_PATH,
    MODE_CST,
    SUPPORTED_MODES,
    consumer_heartbeat_entry,
    define_dummy_objects,
)

log = logging.getLogger(__name__)

_ABORT_VALUE_RANGE = 0x06090030
U32_MAX = 0xFFFF_FFFF


def u32_ratio(x: float) -> tuple[int, int]:
    """(numerator, denominator), both 1..2**32-1, the closest such fraction to `x` > 0.

    CiA 402 states gear ratio and feed constant as two UNSIGNED32 (0x6091, 0x6092); a
    gear ratio of 62.6111 times a 17-bit encoder is 8206562.0992 counts per joint revolution,
    which needs a denominator, and the numerator must still fit 32 bits."""
    if not (math.isfinite(x) and 1.0 / U32_MAX <= x <= U32_MAX):
        raise ConfigError(f"ratio {x!r} cannot be written as two UNSIGNED32 (1..{U32_MAX})")
    f = Fraction(x).limit_denominator(max(1, min(U32_MAX, math.floor(U32_MAX / x))))
    while f.numerator > U32_MAX:  # the float bound above can be off by one
        f = Fraction(x).limit_denominator(max(1, f.denominator - 1))
    return max(1, f.numerator), f.denominator

# EMCY codes of the communication-fault reactions (see the module docstring).
EMCY_RPDO_TIMEOUT = pdo.EMCY_RPDO_TIMEOUT  # 0x8250
EMCY_HEARTBEAT_LOST = pdo.EMCY_HEARTBEAT  # 0x8130
EMCY_SYNC_LENGTH = pdo.EMCY_SYNC_LENGTH  # 0x8240
EMCY_SYNC_TIMEOUT = 0x8100  # communication generic; vendor byte 0 says which
VENDOR_SYNC_TIMEOUT = b"\x01"
ERR_REG_GENERIC = 0x01


def heartbeat_phase_ms(i: int, n: int, heartbeat_ms: int) -> int:
    """Drive `i` of `n`'s heartbeat phase: spread evenly over the period (separately powered
    drives do not share a heartbeat grid; six on one grid put six frames in one cycle)."""
    return (heartbeat_ms * i) // n if heartbeat_ms > 0 and n > 0 else 0


@dataclass(frozen=True)
class DriveConfig:
    """One drive's parameters, written into its object dictionary at construction."""

    node_id: int
    rated_torque_mnm: int = 100_000  # 0x6076, mN.m
    max_torque_permille: int = 1000  # 0x6072, per-mille of 0x6076
    encoder_increments: int = 1 << 20  # 0x608F:1, encoder increments per encoder_revolutions
    encoder_revolutions: int = 1  # 0x608F:2, motor revolutions
    gear_motor_revs: int = 1  # 0x6091:1, motor revolutions per gear_shaft_revs
    gear_shaft_revs: int = 1  # 0x6091:2, shaft (joint) revolutions
    feed: int = 1 << 20  # 0x6092:1, position units (0x6064 counts) per feed_shaft_revs
    feed_shaft_revs: int = 1  # 0x6092:2, shaft (joint) revolutions
    # The factor-group objects the drive has; real drives often lack 0x6092, some all of
    # them. 0x6093 (DSP402 v2 position factor) and 0x6096 (velocity factor) are derived.
    factor_objects: tuple[int, ...] = (0x608F, 0x6091, 0x6092, 0x6096)
    heartbeat_ms: int = 100  # 0x1017; 0 = no heartbeat
    # First heartbeat this long after the drive's (re)start: separately powered drives do
    # not share one heartbeat grid, and N heartbeats in one cycle would overload it.
    heartbeat_phase_ms: int = 0
    quick_stop_option: int = 2  # 0x605A, see hil.fieldbus.cia402
    vendor_id: int = 0x00000000  # 0x1018 (an emulator has no CiA-assigned vendor id)
    product_code: int = 0x00000402
    revision: int = 0x00010000
    serial: int = 0
    velocity_tpdo: bool = True  # classical: also send TPDO2 (velocity) at SYNC
    fd_slot: int | None = None  # CAN FD packed profile: slot in the broadcast command frame
    fd_slots: int = 0  # number of slots in the broadcast command frame
    fd_command_id: int = pdo.FD_COMMAND_ID
    rpdo_timeout_syncs: int = 0  # >0: fault with EMCY 0x8250 after this many SYNCs without RPDO
    sync_timeout_ms: int = 0  # >0: fault with EMCY 0x8100 when no SYNC for this long (tick clock)
    master_node_id: int = 0  # 0x1016:1 node id of the heartbeat to consume (0 = none)
    master_heartbeat_ms: int = 0  # 0x1016:1 consumer time; 0 = not monitored

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ConfigError(f"drive node_id {self.node_id} out of range 1..127")
        if not 0 < self.max_torque_permille <= 0xFFFF:
            raise ConfigError(f"drive {self.node_id}: max_torque_permille must be 1..65535")
        if self.rated_torque_mnm <= 0:
            raise ConfigError(f"drive {self.node_id}: rated_torque_mnm must be > 0")
        ratios = {"encoder_increments": self.encoder_increments,
                  "encoder_revolutions": self.encoder_revolutions,
                  "gear_motor_revs": self.gear_motor_revs, "gear_shaft_revs": self.gear_shaft_revs,
                  "feed": self.feed, "feed_shaft_revs": self.feed_shaft_revs}
        unknown = set(self.factor_objects) - set(_FACTOR_GROUP)
        if unknown:
            raise ConfigError(
                f"drive {self.node_id}: factor_objects {sorted(unknown)} are not in the "
                "factor group (0x608F, 0x6091, 0x6092, 0x6093, 0x6096)")
        bad = [f"{k}={v}" for k, v in ratios.items() if not 0 < v <= U32_MAX]
        if bad:
            raise ConfigError(
                f"drive {self.node_id}: position factor group {', '.join(bad)} outside "
                f"1..{U32_MAX} (0x608F / 0x6091 / 0x6092 hold UNSIGNED32 ratios)")
        if not 0 <= self.heartbeat_phase_ms < max(self.heartbeat_ms, 1):
            raise ConfigError(
                f"drive {self.node_id}: heartbeat_phase_ms {self.heartbeat_phase_ms} outside "
                f"0..{max(self.heartbeat_ms, 1) - 1} (below the heartbeat period 0x1017)")
        if self.rpdo_timeout_syncs < 0 or self.sync_timeout_ms < 0:
            raise ConfigError(
                f"drive {self.node_id}: rpdo_timeout_syncs and sync_timeout_ms must be >= 0 "
                "(0 switches the check off)"
            )
        if not 0 <= self.master_node_id <= 127 or self.master_node_id == self.node_id:
            raise ConfigError(
                f"drive {self.node_id}: master_node_id {self.master_node_id} must be 1..127 "
                "and not the drive's own id (0 = no heartbeat consumer)"
            )
        if not 0 <= self.master_heartbeat_ms <= 0xFFFF:
            raise ConfigError(
                f"drive {self.node_id}: master_heartbeat_ms {self.master_heartbeat_ms} "
                "outside 0..65535 (0x1016 holds 16 bits of ms)"
            )
        if self.fd_slot is not None and not 0 <= self.fd_slot < self.fd_slots:
            raise ConfigError(
                f"drive {self.node_id}: fd_slot {self.fd_slot} outside 0..{self.fd_slots - 1}"
            )

    @property
    def position_factor(self) -> tuple[int, int]:
        """Increments per position unit (CiA 402: encoder resolution x gear ratio / feed
        constant), as two UNSIGNED32; 0x6093 and, since 0x606C is in position units per
        second, the velocity factor 0x6096 both carry it."""
        return u32_ratio(self.encoder_increments * self.gear_motor_revs * self.feed_shaft_revs
                         / (self.encoder_revolutions * self.gear_shaft_revs * self.feed))


@dataclass(frozen=True)
class JointSample:
    """The joint state the plant measured at a SYNC, already in wire integers."""

    position_counts: int
    velocity_counts_s: int
    torque_actual_permille: int | None = None  # None: report the torque the drive applied


class _CaptureNetwork:
    """Stands in for canopen.Network: the SDO server's responses land in a list."""

    def __init__(self) -> None:
        self.outbox: list[can.Message] = []

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.outbox.append(
            can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False)
        )

    def send_periodic(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("the emulated drive produces its heartbeat in tick(), not a thread")

    def subscribe(self, *args: Any, **kwargs: Any) -> None:
        pass

    def unsubscribe(self, *args: Any, **kwargs: Any) -> None:
        pass


class EmulatedDrive:
    """A CiA 402 CST drive node; see the module docstring for the call sequence."""

    def __init__(self, config: DriveConfig, *, eds_path: Path = EDS_PATH) -> None:
        self.config = config
        self.node_id = config.node_id
        self._eds_path = eds_path
        self._net = _CaptureNetwork()
        self._node = canopen.LocalNode(config.node_id, str(eds_path))
        # LocalNode registers NmtSlave.on_write (0x1017 -> a wall-clock send_periodic
        # thread); the heartbeat here is produced by tick() instead.
        self._node._write_callbacks.clear()
        define_dummy_objects(self._node.object_dictionary)
        _add_consumer_heartbeat_object(self._node.object_dictionary)
        od = self._node.object_dictionary
        for index, (name, subs) in _FACTOR_GROUP.items():
            if index in config.factor_objects:
                _add_ratio_object(od, index, name, subs)
            elif index in od:
                del od[index]  # the SDO server then answers "object does not exist"
        # The PDO configuration this drive's frames really have (static mapping: read-only);
        # sub-indices a user's EDS may lack are added (the shipped one lists them all).
        self.pdo_config = pdo_objects(config.node_id, velocity_tpdo=config.velocity_tpdo,
                                      fd_slot=config.fd_slot, fd_slots=config.fd_slots,
                                      fd_command_id=config.fd_command_id)
        _add_pdo_entries(self._node.object_dictionary, self.pdo_config)
        self._node.sdo.network = self._net  # type: ignore[assignment]
        self._node.add_read_callback(self._on_sdo_read)
        self._node.add_write_callback(self._on_sdo_write)
        self.sm = Cia402StateMachine(quick_stop_option=config.quick_stop_option)
        self._rpdo_id = pdo.RPDO1_BASE + self.node_id
        self._sdo_rx_id = pdo.SDO_RX_BASE + self.node_id
        self.sync_id = config.fd_command_id if config.fd_slot is not None else pdo.SYNC_ID
        # The FD command frame's own branch of `on_frame` (the cyclic path, every SYNC):
        # only for an id no earlier branch of the dispatch could claim.
        fd_id, slot = config.fd_command_id, config.fd_slot
        self._fd_id: int | None = None
        self._fd_len = self._fd_off = 0
        if (slot is not None and 0 <= slot < config.fd_slots and 4 * config.fd_slots <= 64
                and fd_id != pdo.NMT_ID and fd_id & 0x780 != pdo.HEARTBEAT_BASE
                and fd_id != self._sdo_rx_id and fd_id != self._rpdo_id):
            self._fd_id, self._fd_len, self._fd_off = fd_id, pdo.fd_command_length(config.fd_slots), 4 * slot
        self.nmt_state = pdo.HB_BOOTUP
        self._reset_application()

    # --- configuration / identity -------------------------------------------------------

    def _reset_application(self) -> None:
        """Power-on values (NMT reset node): the config's parameters, no mode, torque off."""
        c = self.config
        self._node.data_store.clear()
        self._store(0x1018, 1, c.vendor_id)
        self._store(0x1018, 2, c.product_code)
        self._store(0x1018, 3, c.revision)
        self._store(0x1018, 4, c.serial)
        self._store(0x1017, 0, c.heartbeat_ms)
        self._store(0x605A, 0, c.quick_stop_option)
        self._store(0x6072, 0, c.max_torque_permille)
        self._store(0x6076, 0, c.rated_torque_mnm)
        factors = {0x608F: (c.encoder_increments, c.encoder_revolutions),
                   0x6091: (c.gear_motor_revs, c.gear_shaft_revs),
                   0x6092: (c.feed, c.feed_shaft_revs),
                   0x6093: c.position_factor, 0x6096: c.position_factor}
        if 0x607E in self._node.object_dictionary:  # a user's EDS may lack it
            self._store(0x607E, 0, 0)  # polarity: nothing inverted
        for index in c.factor_objects:
            for sub, value in enumerate(factors[index], start=1):
                self._store(index, sub, value)
        if 0x1005 in self._node.object_dictionary:  # a user's EDS may lack it
            self._store(0x1005, 0, self.sync_id)  # COB-ID SYNC: 0x080, or the FD command frame
        if 0x1016 in self._node.object_dictionary:  # a test may take it away, as drives lack it
            self._store(0x1016, 1, consumer_heartbeat_entry(c.master_node_id, c.master_heartbeat_ms))
        for e in self.pdo_config:
            self._store(e.index, e.subindex, e.value)
        self.mode = 0
        self.max_torque_permille = c.max_torque_permille
        self.heartbeat_ms = c.heartbeat_ms
        self.sm = Cia402StateMachine(quick_stop_option=c.quick_stop_option)
        self.error_code = 0
        self.error_register = 0
        self._pending_cw = 0
        self._pending_torque = 0
        self._applied_torque = 0
        self._limit_active = False
        self._syncs_without_rpdo = 0
        self._position = 0
        self._velocity = 0
        self._torque_actual = 0
        self._queued: list[can.Message] = []
        self._next_heartbeat_ns: int | None = None
        self._reset_comm_monitoring()
        self.fault_log: list[tuple[int | None, int]] = []  # (now_ns, EMCY code) per fault
        self.sync_counter_gaps = 0  # SYNC counter jumps seen (lost or spoofed SYNCs)
        self.bad_syncs = 0  # SYNCs refused for their length (EMCY 0x8240)

    def _reset_comm_monitoring(self) -> None:
        """NMT reset (node or communication): consumer and SYNC monitoring wait to be armed."""
        c = self.config
        self.master_node_id = c.master_node_id
        self.master_heartbeat_ms = c.master_heartbeat_ms
        self._now_ns: int | None = None
        self._master_hb_last_ns: int | None = None
        self.master_heartbeat_lost = False
        self._last_sync_ns: int | None = None
        self.sync_lost = False
        self._last_sync_counter: int | None = None

    def _store(self, index: int, subindex: int, value: int) -> None:
        obj = self._node._find_object(index, subindex)
        self._node.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    def _on_sdo_read(self, index: int, subindex: int, od: Any) -> int | None:
        if index == 0x6041:
            return self.statusword
        if index == 0x6061:
            return self.mode
        if index == 0x6064:
            return self._position
        if index == 0x606C:
            return self._velocity
        if index == 0x6077:
            return self._torque_actual
        if index == 0x603F:
            return self.error_code
        if index == 0x1001:
            return self.error_register
        if index == 0x1016 and subindex == 1:
            return consumer_heartbeat_entry(self.master_node_id, self.master_heartbeat_ms)
        if index == 0x6040:
            return self._pending_cw
        if index == 0x6071:
            return self._pending_torque
        return None

    def _on_sdo_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        if index == 0x6060:
            if value not in SUPPORTED_MODES:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)  # only CST (10) is implemented
            self.mode = value
        elif index == 0x6072:
            self.max_torque_permille = value
        elif index == 0x1017:
            self.heartbeat_ms = value
            self._next_heartbeat_ns = None
        elif index == 0x1016 and subindex == 1:
            node, ms = (value >> 16) & 0xFF, value & 0xFFFF
            if node > 127 or node == self.node_id:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)
            self.master_node_id, self.master_heartbeat_ms = node, ms
            self._master_hb_last_ns = None  # re-armed by the next heartbeat (CiA 301)
            self.master_heartbeat_lost = False
        elif index == 0x605A:
            self.sm.quick_stop_option = value
        elif index == 0x6040:
            self._pending_cw = value
        elif index == 0x6071:
            self._pending_torque = value

    # --- NMT, heartbeat -----------------------------------------------------------------

    def start(self) -> list[can.Message]:
        """Power on: initialisation -> pre-operational, the boot-up heartbeat frame."""
        self._reset_application()
        self.sm.boot()
        self.nmt_state = pdo.HB_PRE_OPERATIONAL
        return [pdo.encode_heartbeat(self.node_id, pdo.HB_BOOTUP)]

    def tick(self, now_ns: int) -> list[can.Message]:
        """The drive's clock: communication checks, then the heartbeat producer (0x1017 ms).

        Returns the frames to send: EMCY of a fault detected now, queued frames, heartbeat.
        """
        self._now_ns = now_ns
        self._check_timeouts(now_ns)
        out = self._flush()
        if self.heartbeat_ms <= 0 or self.nmt_state == pdo.HB_BOOTUP:
            return out
        if self._next_heartbeat_ns is None:
            self._next_heartbeat_ns = now_ns + self.config.heartbeat_phase_ms * 1_000_000
        if now_ns >= self._next_heartbeat_ns:
            out.append(pdo.encode_heartbeat(self.node_id, self.nmt_state))
            period_ns = self.heartbeat_ms * 1_000_000
            # Next slot on the period grid: a late tick does not accumulate drift.
            missed = (now_ns - self._next_heartbeat_ns) // period_ns
            self._next_heartbeat_ns += (missed + 1) * period_ns
        return out

    def _check_timeouts(self, now_ns: int) -> None:
        if self.nmt_state == pdo.HB_BOOTUP:
            return
        ms = self.master_heartbeat_ms
        last = self._master_hb_last_ns
        if (ms > 0 and self.master_node_id and last is not None
                and not self.master_heartbeat_lost and now_ns - last > ms * 1_000_000):
            self.master_heartbeat_lost = True
            log.warning("drive %d: master %d heartbeat missing for %.1f ms (limit %d ms)",
                        self.node_id, self.master_node_id, (now_ns - last) / 1e6, ms)
            if self.sm.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                self._queued.append(self._emcy(EMCY_HEARTBEAT_LOST))
            else:
                self._queued.extend(self.fault(EMCY_HEARTBEAT_LOST))
        t_sync = self.config.sync_timeout_ms
        if (t_sync > 0 and self._last_sync_ns is not None and not self.sync_lost
                and self.nmt_state == pdo.HB_OPERATIONAL
                and now_ns - self._last_sync_ns > t_sync * 1_000_000):
            self.sync_lost = True
            if self.sm.torque_enabled:
                log.warning("drive %d: no SYNC for %.1f ms (limit %d ms)", self.node_id,
                            (now_ns - self._last_sync_ns) / 1e6, t_sync)
                self._queued.extend(self.fault(EMCY_SYNC_TIMEOUT, VENDOR_SYNC_TIMEOUT))

    def next_deadline_ns(self) -> int | None:
        """When `tick` must run next so a timeout is seen on time (None: nothing pending)."""
        cands = []
        if self.heartbeat_ms > 0 and self._next_heartbeat_ns is not None:
            cands.append(self._next_heartbeat_ns)
        if (self.master_heartbeat_ms > 0 and self._master_hb_last_ns is not None
                and not self.master_heartbeat_lost):
            cands.append(self._master_hb_last_ns + self.master_heartbeat_ms * 1_000_000 + 1)
        t_sync = self.config.sync_timeout_ms
        if t_sync > 0 and self._last_sync_ns is not None and not self.sync_lost:
            cands.append(self._last_sync_ns + t_sync * 1_000_000 + 1)
        return min(cands) if cands else None

    def _on_heartbeat(self, msg: can.Message, now_ns: int | None) -> None:
        if (msg.arbitration_id != pdo.HEARTBEAT_BASE + self.master_node_id
                or self.master_node_id == 0 or len(msg.data) != 1):
            return
        t = now_ns if now_ns is not None else self._now_ns
        if t is None:
            return  # no clock yet: the first tick arms nothing without a time
        self._master_hb_last_ns = t
        self.master_heartbeat_lost = False

    def check_sync(self, msg: can.Message, now_ns: int | None = None) -> tuple[bool, list[can.Message]]:
        """Validate a SYNC 0x080 frame before `latch`: (is a valid SYNC, frames to send).

        A SYNC of the wrong length is not a SYNC (EMCY 0x8240 in OPERATIONAL, CiA 301); a
        counter that does not follow the last one counts in `sync_counter_gaps` (a lost,
        repeated or spoofed SYNC) without a fault, as CiA 301 leaves that to the device.
        """
        try:
            counter = pdo.decode_sync(msg)
        except FrameError:
            self.bad_syncs += 1
            if self.nmt_state == pdo.HB_OPERATIONAL:
                return False, [self._emcy(EMCY_SYNC_LENGTH)]
            return False, []
        if counter is not None:
            last = self._last_sync_counter
            if last is not None and counter != last % 240 + 1:
                self.sync_counter_gaps += 1
            self._last_sync_counter = counter
        return True, []

    def _on_nmt(self, msg: can.Message) -> list[can.Message]:
        cmd, target = pdo.decode_nmt(msg)
        if target not in (0, self.node_id) or self.nmt_state == pdo.HB_BOOTUP:
            return []
        if cmd == pdo.NMT_START:
            self.nmt_state = pdo.HB_OPERATIONAL
        elif cmd == pdo.NMT_STOP:
            self.nmt_state = pdo.HB_STOPPED
        elif cmd == pdo.NMT_PRE_OPERATIONAL:
            self.nmt_state = pdo.HB_PRE_OPERATIONAL
        elif cmd == pdo.NMT_RESET_NODE:
            return self.start()
        elif cmd == pdo.NMT_RESET_COMMUNICATION:
            self._node.sdo._buffer = None
            self.nmt_state = pdo.HB_PRE_OPERATIONAL
            self._next_heartbeat_ns = None
            self._reset_comm_monitoring()
            return [pdo.encode_heartbeat(self.node_id, pdo.HB_BOOTUP)]
        if self.nmt_state != pdo.HB_OPERATIONAL and self.sm.torque_enabled:
            # Leaving OPERATIONAL stops PDOs: a real drive treats that as a comm fault.
            return self.fault(pdo.EMCY_RPDO_TIMEOUT)
        return []

    # --- frames in ----------------------------------------------------------------------

    def on_frame(self, msg: can.Message, now_ns: int | None = None) -> list[can.Message]:
        """Handle one received frame (NMT, SDO, RPDO, FD command, the master's heartbeat);
        returns frames to send. `now_ns`: arrival time (default: the last `tick`).

        SYNC (and the FD command frame's SYNC role) is *not* acted on here: the plant
        calls `latch()` / `sample()` so that it controls the order with the physics step.
        Malformed frames never raise: a drive ignores them or answers with EMCY, as on a
        real bus.
        """
        can_id = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return []
        if can_id == self._fd_id:
            # What the dispatch below does for it: nothing unless OPERATIONAL (BOOTUP
            # included), EMCY on a wrong length, else this drive's slot.
            if self.nmt_state != pdo.HB_OPERATIONAL:
                return []
            data = msg.data
            if len(data) != self._fd_len:
                return [self._emcy(pdo.EMCY_PDO_LENGTH)]
            self._pending_cw, self._pending_torque = pdo.FD_SLOT.unpack_from(data, self._fd_off)
            self._syncs_without_rpdo = 0
            return []
        try:
            if can_id == pdo.NMT_ID:
                return self._on_nmt(msg)
            if self.nmt_state == pdo.HB_BOOTUP:
                return []
            if can_id & 0x780 == pdo.HEARTBEAT_BASE:
                self._on_heartbeat(msg, now_ns)
                return []
            if can_id == self._sdo_rx_id:
                if self.nmt_state == pdo.HB_STOPPED or len(msg.data) != 8:
                    return []
                self._node.sdo.on_request(can_id, msg.data, msg.timestamp)
                out = self._net.outbox
                self._net.outbox = []
                return out
            if self.nmt_state != pdo.HB_OPERATIONAL:
                return []
            if can_id == self._rpdo_id:
                if len(msg.data) != pdo.RPDO1_LEN:
                    return [self._emcy(pdo.EMCY_PDO_LENGTH)]
                _, self._pending_cw, self._pending_torque = pdo.decode_rpdo1(msg)
                self._syncs_without_rpdo = 0
                return []
            if self.config.fd_slot is not None and can_id == self.config.fd_command_id:
                if len(msg.data) != pdo.fd_command_length(self.config.fd_slots):
                    return [self._emcy(pdo.EMCY_PDO_LENGTH)]
                self._pending_cw, self._pending_torque = pdo.decode_fd_command_slot(
                    msg, self.config.fd_slot, self.config.fd_slots
                )
                self._syncs_without_rpdo = 0
                return []
        except FrameError as exc:
            log.debug("drive %d ignores frame 0x%03X: %s", self.node_id, can_id, exc)
        return []

    # --- SYNC: latch and sample ---------------------------------------------------------

    def latch(self, now_ns: int | None = None) -> int:
        """SYNC: apply the last received RPDO; returns the torque applied, per-mille of 0x6076.

        Zero unless NMT operational, CiA 402 OPERATION ENABLED and mode CST (0x6061 = 10);
        clamped at +-0x6072. `now_ns`: the SYNC's arrival (default: the last `tick`), which
        arms and feeds the SYNC timeout.
        """
        t = now_ns if now_ns is not None else self._now_ns
        if t is not None:
            self._last_sync_ns = t
            self.sync_lost = False
        if self.nmt_state != pdo.HB_OPERATIONAL:
            self._applied_torque = 0
            return 0
        prev = self.sm.state
        self.sm.cycle()  # complete fault reaction / quick stop entered at an earlier SYNC
        # A fault reset is refused while its cause persists (master heartbeat still missing).
        self.sm.apply_controlword(self._pending_cw, reset_inhibited=self.master_heartbeat_lost)
        if prev == State.FAULT and self.sm.state == State.SWITCH_ON_DISABLED:
            self.error_code = 0
            self.error_register = 0
            self._queued.append(self._emcy(pdo.EMCY_NO_ERROR))  # CiA 301: "error reset"
        timeout = self.config.rpdo_timeout_syncs
        if timeout > 0 and self.sm.torque_enabled:
            self._syncs_without_rpdo += 1
            if self._syncs_without_rpdo > timeout:
                self._queued.extend(self.fault(pdo.EMCY_RPDO_TIMEOUT))
        torque = 0
        self._limit_active = False
        if self.sm.torque_enabled and self.mode == MODE_CST:
            limit = self.max_torque_permille
            torque = self._pending_torque
            if torque > limit:
                torque, self._limit_active = limit, True
            elif torque < -limit:
                torque, self._limit_active = -limit, True
        self._applied_torque = torque
        return torque

    def sample(self, sample: JointSample) -> list[can.Message]:
        """SYNC: sample the plant's values into the TPDOs; returns the frames to send."""
        return self.sample_wire(sample.position_counts, sample.velocity_counts_s,
                                sample.torque_actual_permille)

    def sample_wire(self, position_counts: int, velocity_counts_s: int,
                    torque_actual_permille: int | None = None) -> list[can.Message]:
        """`sample` of a `JointSample`'s values, without the object (the plant's cyclic path)."""
        self._position = position_counts
        self._velocity = velocity_counts_s
        tq = torque_actual_permille
        self._torque_actual = self._applied_torque if tq is None else tq
        out = self._flush()
        if self.nmt_state != pdo.HB_OPERATIONAL:
            return out
        sw = self.statusword
        try:
            if self.config.fd_slot is not None:
                out.append(
                    pdo.encode_fd_tpdo(
                        self.node_id, sw, self._position, self._velocity, self._torque_actual
                    )
                )
                return out
            out.append(pdo.encode_tpdo1(self.node_id, sw, self._position, self._torque_actual))
            if self.config.velocity_tpdo:
                out.append(
                    pdo.encode_tpdo2(self.node_id, self._velocity, self.error_code, self.mode)
                )
        except FrameError as exc:
            raise ConfigError(
                f"drive {self.node_id}: sampled value does not fit its TPDO ({exc}); "
                "check the feed constant 0x6092 (counts per joint revolution) and the torque scaling"
            ) from None
        return out

    def on_sync(self, sample: JointSample) -> tuple[int, list[can.Message]]:
        """`latch()` then `sample(sample)`: applied torque per-mille and the TPDO frames."""
        torque = self.latch()
        return torque, self.sample(sample)

    # --- faults, status -----------------------------------------------------------------

    def fault(self, error_code: int, vendor: bytes = b"") -> list[can.Message]:
        """Enter FAULT REACTION ACTIVE (torque off) and produce the EMCY frame."""
        self.sm.fault()
        self.error_code = error_code
        # Bit 0 only (generic): the master reads the cause from the EMCY code / 0x603F.
        self.error_register |= ERR_REG_GENERIC
        self._applied_torque = 0
        self.fault_log.append((self._now_ns, error_code))
        return [self._emcy(error_code, vendor)]

    def _emcy(self, code: int, vendor: bytes = b"") -> can.Message:
        return pdo.encode_emcy(self.node_id, code, self.error_register, vendor)

    def _flush(self) -> list[can.Message]:
        out, self._queued = self._queued, []
        return out

    @property
    def statusword(self) -> int:
        return self.sm.statusword(limit_active=self._limit_active)

    @property
    def applied_torque_permille(self) -> int:
        return self._applied_torque

    @property
    def state(self) -> State:
        return self.sm.state


class DriveHost:
    """N drives sharing one bus: routes each frame to the drives it concerns."""

    def __init__(self, drives: list[EmulatedDrive]) -> None:
        ids = [d.node_id for d in drives]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"duplicate node ids on one bus: {sorted(ids)}")
        self.drives = drives
        self._by_id: dict[int, EmulatedDrive] = {}
        for d in drives:
            for cob in (pdo.RPDO1_BASE + d.node_id, pdo.SDO_RX_BASE + d.node_id):
                self._by_id[cob] = d
        self._broadcast_ids = {pdo.NMT_ID} | {
            d.config.fd_command_id for d in drives if d.config.fd_slot is not None
        }
        self.sync_ids = frozenset(d.sync_id for d in drives)

    def start(self) -> list[can.Message]:
        return [m for d in self.drives for m in d.start()]

    def on_frame(self, msg: can.Message, now_ns: int | None = None) -> list[can.Message]:
        can_id = msg.arbitration_id
        if can_id in self._broadcast_ids or can_id & 0x780 == pdo.HEARTBEAT_BASE:
            # Heartbeats go to every drive: each knows (0x1016, SDO-writable) whom it consumes.
            return [m for d in self.drives for m in d.on_frame(msg, now_ns)]
        d = self._by_id.get(can_id)
        return d.on_frame(msg, now_ns) if d is not None else []

    def check_sync(self, msg: can.Message, now_ns: int | None = None) -> tuple[bool, list[can.Message]]:
        """Every drive's `check_sync` for a SYNC 0x080 (the FD command frame is checked by
        `on_frame`): (valid SYNC for all drives, EMCY frames to send)."""
        if msg.arbitration_id != pdo.SYNC_ID:
            return True, []
        ok, out = True, []
        for d in self.drives:
            valid, frames = d.check_sync(msg, now_ns)
            ok = ok and valid
            out += frames
        return ok, out

    def next_deadline_ns(self) -> int | None:
        """Earliest `next_deadline_ns` of the drives (when the caller must `tick` next)."""
        ds = [t for t in (d.next_deadline_ns() for d in self.drives) if t is not None]
        return min(ds) if ds else None

    def is_sync(self, msg: can.Message) -> bool:
        return msg.arbitration_id in self.sync_ids and not msg.is_extended_id

    def tick(self, now_ns: int) -> list[can.Message]:
        return [m for d in self.drives for m in d.tick(now_ns)]


def _add_consumer_heartbeat_object(od: Any) -> None:
    """0x1016 consumer heartbeat time (one entry), added to the drive's own dictionary.

    The shipped EDS lists it; a user's EDS for the emulator may not.
    """
    if 0x1016 in od:
        return
    arr = ODArray("Consumer heartbeat time", 0x1016)
    count = ODVariable("Highest sub-index supported", 0x1016, 0)
    count.data_type, count.access_type, count.default = UNSIGNED8, "ro", 1
    entry = ODVariable("Consumer heartbeat time 1", 0x1016, 1)
    entry.data_type, entry.access_type, entry.default = UNSIGNED32, "rw", 0
    arr.add_member(count)
    arr.add_member(entry)
    od.add_object(arr)


# The CiA 402 factor group of position (read-only here; see the module docstring).
_FACTOR_GROUP = {
    0x608F: ("Position encoder resolution", ("Encoder increments", "Motor revolutions")),
    0x6091: ("Gear ratio", ("Motor revolutions", "Shaft revolutions")),
    0x6092: ("Feed constant", ("Feed", "Shaft revolutions")),
    0x6093: ("Position factor", ("Numerator", "Feed constant")),
    0x6096: ("Velocity factor", ("Numerator", "Divisor")),
}


def _add_ratio_object(od: Any, index: int, name: str, subs: tuple[str, str]) -> None:
    """A two-entry UNSIGNED32 array (0x608F, 0x6091, 0x6092) a user's EDS may lack."""
    if index in od:
        return
    rec = ODArray(name, index)
    count = ODVariable("Highest sub-index supported", index, 0)
    count.data_type, count.access_type, count.default = UNSIGNED8, "const", 2
    rec.add_member(count)
    for sub, sub_name in enumerate(subs, start=1):
        var = ODVariable(sub_name, index, sub)
        var.data_type, var.access_type, var.default = UNSIGNED32, "ro", 1
        rec.add_member(var)
    od.add_object(rec)


def _add_pdo_entries(od: Any, entries: tuple[PdoEntry, ...]) -> None:
    """Sub-indices of the PDO objects that the drive's EDS does not list (read-only): the
    shipped one lists them all, a user's EDS may not."""
    for e in entries:
        obj = od[e.index]
        if e.subindex in obj:
            continue
        var = ODVariable(f"Mapped object {e.subindex}", e.index, e.subindex)
        var.data_type = UNSIGNED8 if e.size == 1 else UNSIGNED32
        var.access_type, var.default = "ro", 0
        obj.add_member(var)
