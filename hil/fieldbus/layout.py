"""Bus topology as configuration, and the bus time it costs per control cycle.

A layout names the buses, says which drive node ids (and which joint each is) and which
F/T sensor live on each, classical CAN or CAN FD, and the bitrates. From it this module
derives the frames every cycle puts on each bus, their worst-case duration and the load
at the control period; it refuses a layout over 100 % (ConfigError) and warns above
`warn_load`. vcan and Zenoh deliver frames instantly, so `BusTimeModel` gives a
co-simulation the time a real bus would need (arbitration by ID, frames serialised).

Frame length in bits, worst-case stuffing (Linux include/linux/can/length.h):
- classical: stuff(H + 8n + 16) + 9 + 3, H = 19 (11-bit ID) or 39 (29-bit ID),
  stuff(x) = x + (x - 1) // 4; for an 11-bit ID this is exactly 55 + 10 n.
- CAN FD: stuff(H + 8n) + CRC + 9 + 3, H = 22 / 41, CRC field (stuff count, CRC,
  fixed stuff bits, delimiter) = 28 bits for n <= 16, 33 for n > 16.
- With bit-rate switch the frame splits at BRS and at the CRC delimiter. Counted at the
  nominal rate (worst case, both boundary bits nominal): the stuffed arbitration part
  SOF..BRS (17 bits -> 21 stuffed; 29-bit: 36 -> 44), the CRC delimiter, ACK slot,
  ACK delimiter, EOF and intermission (1 + 9 + 3): 34 bits for an 11-bit ID. The rest
  runs at the data rate. 64 bytes at 1/5 Mbit/s: 34 us + 678 bits / 5 = 169.6 us.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import can

from hil.config import bounds, build, read_toml
from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.fieldbus.ftsensor import FtSensorConfig

log = logging.getLogger(__name__)

LAYOUT_DIR = Path(__file__).resolve().parent.parent / "data" / "layouts"
PROFILES = ("cia402", "fd_packed")
MASTER_NODE_ID = 0x7F  # the controller's node id for its heartbeat (0x77F)


def _stuffed(bits: int) -> int:
    return bits + (bits - 1) // 4


def frame_bits(length: int, *, fd: bool = False, extended: bool = False) -> int:
    """Worst-case bits on the wire of one data frame incl. 3 bits intermission."""
    if fd:
        if length not in pdo.FD_LENGTHS:
            raise ConfigError(f"CAN FD payload length {length} invalid (one of {pdo.FD_LENGTHS})")
        header = 41 if extended else 22
        crc = 28 if length <= 16 else 33
        return _stuffed(header + 8 * length) + crc + 9 + 3
    if not 0 <= length <= 8:
        raise ConfigError(f"classical CAN payload length {length} invalid (0..8)")
    header = 39 if extended else 19
    return _stuffed(header + 8 * length + 16) + 9 + 3


def fd_nominal_bits(*, extended: bool = False) -> int:
    """Bits of a BRS frame that run at the nominal rate (see module docstring)."""
    return _stuffed(36 if extended else 17) + 1 + 9 + 3


def frame_time_ns(
    length: int,
    *,
    nominal_bitrate: int,
    data_bitrate: int | None = None,
    fd: bool = False,
    brs: bool = False,
    extended: bool = False,
) -> float:
    """Worst-case duration of one frame in ns (float: 1 Mbit/s bits are whole us)."""
    total = frame_bits(length, fd=fd, extended=extended)
    if fd and brs:
        if not data_bitrate:
            raise ConfigError("a CAN FD frame with bit-rate switch needs data_bitrate")
        nominal = fd_nominal_bits(extended=extended)
        return nominal * 1e9 / nominal_bitrate + (total - nominal) * 1e9 / data_bitrate
    return total * 1e9 / nominal_bitrate


@dataclass(frozen=True)
class FrameSpec:
    """One frame a cycle puts on a bus."""

    name: str
    can_id: int
    length: int
    fd: bool = False
    brs: bool = False
    extended: bool = False


@dataclass(frozen=True)
class BusConfig:
    name: str
    node_ids: tuple[int, ...]
    joints: tuple[int, ...]  # joint index (0-based) of each node id, same order
    fd: bool = False
    nominal_bitrate: int = 1_000_000
    data_bitrate: int | None = None
    profile: str = "cia402"
    velocity_tpdo: bool = True
    sync_counter: bool = False
    fd_command_id: int = pdo.FD_COMMAND_ID
    ft_sensor: FtSensorConfig | None = None

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ConfigError(f"bus {self.name}: profile {self.profile!r} not in {PROFILES}")
        if len(self.node_ids) != len(self.joints):
            raise ConfigError(f"bus {self.name}: node_ids and joints must have equal length")
        if self.profile == "fd_packed" and not self.fd:
            raise ConfigError(f"bus {self.name}: profile fd_packed needs fd = true")
        if self.fd and self.data_bitrate is None:
            raise ConfigError(f"bus {self.name}: a CAN FD bus needs data_bitrate")
        if self.nominal_bitrate <= 0:
            raise ConfigError(f"bus {self.name}: nominal_bitrate must be > 0")

    @property
    def fd_packed(self) -> bool:
        return self.profile == "fd_packed"

    @property
    def drive_sync_cob_id(self) -> int | None:
        """The SYNC COB-ID (CiA 301 0x1005) a drive of this bus must have where the profile
        relies on it: on fd_packed the broadcast command frame is every drive's SYNC. None on
        a classical bus (SYNC 0x080, every drive's default, is not checked)."""
        return self.fd_command_id if self.fd_packed else None

    def cycle_frames(self) -> list[FrameSpec]:
        """Every frame of one control cycle on this bus, in send order."""
        frames: list[FrameSpec] = []
        if self.fd_packed:
            n = pdo.fd_command_length(len(self.node_ids))
            frames.append(FrameSpec("FD_COMMAND", self.fd_command_id, n, True, True))
            for nid in self.node_ids:
                frames.append(FrameSpec(f"FD_TPDO_{nid}", pdo.TPDO1_BASE + nid, 12, True, True))
        else:
            for nid in self.node_ids:
                frames.append(FrameSpec(f"RPDO1_{nid}", pdo.RPDO1_BASE + nid, pdo.RPDO1_LEN))
            frames.append(FrameSpec("SYNC", pdo.SYNC_ID, 1 if self.sync_counter else 0))
            for nid in self.node_ids:
                frames.append(FrameSpec(f"TPDO1_{nid}", pdo.TPDO1_BASE + nid, pdo.TPDO1_LEN))
                if self.velocity_tpdo:
                    frames.append(FrameSpec(f"TPDO2_{nid}", pdo.TPDO2_BASE + nid, pdo.TPDO2_LEN))
        if self.ft_sensor is not None:
            a, b = self.ft_sensor.frame_ids
            # ATI Net F/T speaks classical CAN; an FD controller carries those frames as is.
            if self.ft_sensor.polled:
                frames.append(FrameSpec("FT_REQUEST", self.ft_sensor.base_id, 1))
            frames.append(FrameSpec("FT_A", a, 8))
            frames.append(FrameSpec("FT_B", b, 8))
        return frames

    def acyclic_frames(self, master_node_id: int = MASTER_NODE_ID) -> list[FrameSpec]:
        """The worst case of acyclic traffic on this bus: every node's heartbeat (the drives'
        and the master's, 1 byte), one EMCY (8 bytes), one NMT command (2 bytes) and one SDO
        exchange (request and response, 8 bytes each); classical frames at the nominal rate."""
        first = min(self.node_ids)
        frames = [FrameSpec(f"HEARTBEAT_{n}", pdo.HEARTBEAT_BASE + n, 1) for n in self.node_ids]
        frames.append(FrameSpec("HEARTBEAT_MASTER", pdo.HEARTBEAT_BASE + master_node_id, 1))
        frames += [FrameSpec(f"EMCY_{first}", pdo.EMCY_BASE + first, 8),
                   FrameSpec("NMT", pdo.NMT_ID, 2),
                   FrameSpec(f"SDO_RX_{first}", pdo.SDO_RX_BASE + first, 8),
                   FrameSpec(f"SDO_TX_{first}", pdo.SDO_TX_BASE + first, 8)]
        return frames

    def acyclic_time_ns(self) -> float:
        return sum(self.spec_time_ns(s) for s in self.acyclic_frames())

    def blocking_time_ns(self) -> float:
        """The longest acyclic frame of lower priority (higher ID) than the cycle's first frame:
        CAN does not pre-empt a frame on the wire, so one such frame (a heartbeat, an SDO
        frame) that started just before the cycle delays all of the cycle's frames."""
        first_id = min(s.can_id for s in self.cycle_frames())
        return max((self.spec_time_ns(s) for s in self.acyclic_frames() if s.can_id > first_id),
                   default=0.0)

    def spec_time_ns(self, spec: FrameSpec) -> float:
        return frame_time_ns(
            spec.length,
            nominal_bitrate=self.nominal_bitrate,
            data_bitrate=self.data_bitrate,
            fd=spec.fd,
            brs=spec.brs,
            extended=spec.extended,
        )

    def message_time_ns(self, msg: can.Message) -> float:
        """Worst-case duration of a python-can frame on this bus."""
        return frame_time_ns(
            len(msg.data),
            nominal_bitrate=self.nominal_bitrate,
            data_bitrate=self.data_bitrate,
            fd=msg.is_fd,
            brs=msg.bitrate_switch,
            extended=msg.is_extended_id,
        )

    def cycle_time_ns(self) -> float:
        return sum(self.spec_time_ns(s) for s in self.cycle_frames())

    def drive_profile(self, node_id: int) -> dict[str, object]:
        """The DriveConfig fields this bus imposes on drive `node_id`."""
        if node_id not in self.node_ids:
            raise ConfigError(f"node {node_id} is not on bus {self.name} ({self.node_ids})")
        if self.fd_packed:
            return {
                "velocity_tpdo": False,
                "fd_slot": self.node_ids.index(node_id),
                "fd_slots": len(self.node_ids),
                "fd_command_id": self.fd_command_id,
            }
        return {"velocity_tpdo": self.velocity_tpdo}


@dataclass(frozen=True)
class BusLoad:
    bus: str
    frames: int
    time_ns: float  # the cycle's own frames
    load: float  # fraction of the period
    blocking_ns: float = 0.0  # one lower-priority acyclic frame already on the wire
    acyclic_ns: float = 0.0  # the worst-case acyclic burst (BusConfig.acyclic_frames)
    period_ns: int = 0

    @property
    def worst_ns(self) -> float:
        """Until the cycle's last frame is delivered, at worst: its frames plus the blocking."""
        return self.time_ns + self.blocking_ns

    @property
    def worst_load(self) -> float:
        return self.worst_ns / self.period_ns if self.period_ns else float("nan")

    @property
    def drain_cycles(self) -> int | None:
        """Cycles whose idle time carries the whole acyclic burst (None: no idle time)."""
        idle = self.period_ns - self.worst_ns
        return None if idle <= 0 else max(1, math.ceil(self.acyclic_ns / idle))


@dataclass(frozen=True)
class Layout:
    name: str
    period_ns: int
    buses: tuple[BusConfig, ...]
    warn_load: float = 0.8
    description: str = ""
    _check: bool = field(default=True, repr=False)

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ConfigError(f"layout {self.name}: period must be > 0")
        seen: dict[int, str] = {}
        joints: list[int] = []
        for b in self.buses:
            for nid in b.node_ids:
                if nid in seen:
                    raise ConfigError(f"layout {self.name}: node {nid} on {seen[nid]} and {b.name}")
                seen[nid] = b.name
            joints.extend(b.joints)
        if sorted(joints) != list(range(len(joints))):
            raise ConfigError(
                f"layout {self.name}: joints {sorted(joints)} must be 0..n-1, once each"
            )
        if self._check:
            self.check(self.period_ns)

    @property
    def n_joints(self) -> int:
        return sum(len(b.joints) for b in self.buses)

    def joint_map(self) -> list[tuple[str, int]]:
        """(bus name, node id) of joint 0, 1, ..."""
        out: list[tuple[str, int]] = [("", 0)] * self.n_joints
        for b in self.buses:
            for j, nid in zip(b.joints, b.node_ids, strict=True):
                out[j] = (b.name, nid)
        return out

    def ft_bus(self) -> BusConfig | None:
        for b in self.buses:
            if b.ft_sensor is not None:
                return b
        return None

    def loads(self, period_ns: int | None = None) -> list[BusLoad]:
        p = self.period_ns if period_ns is None else period_ns
        if p <= 0:
            raise ConfigError(f"layout {self.name}: period {p} ns must be > 0")
        return [
            BusLoad(b.name, len(b.cycle_frames()), b.cycle_time_ns(), b.cycle_time_ns() / p,
                    b.blocking_time_ns(), b.acyclic_time_ns(), p)
            for b in self.buses
        ]

    def check(self, period_ns: int | None = None) -> list[BusLoad]:
        """Refuse a bus whose cycle does not fit the period at worst; warn above warn_load.

        At worst = the cycle's frames plus one acyclic frame of lower priority (a heartbeat or
        SDO frame, `BusConfig.blocking_time_ns`) that holds the bus as the cycle starts. The
        rest of the acyclic worst case (`BusConfig.acyclic_frames`: every heartbeat, an EMCY,
        an NMT command, an SDO exchange) waits for idle bus time by arbitration; the check
        requires idle time for it and reports in how many cycles it drains. EMCY and NMT
        (IDs below the PDOs') pre-empt the cycle's frames, but they come with a fault or at
        start / stop, when the cycle's feedback is not used."""
        loads = self.loads(period_ns)
        p = self.period_ns if period_ns is None else period_ns
        for bl in loads:
            if bl.load > 1.0:
                raise ConfigError(
                    f"layout {self.name}: bus {bl.bus} needs {bl.time_ns / 1e3:.1f} us per "
                    f"{p / 1e3:.0f} us cycle ({100 * bl.load:.1f} % load, worst-case stuffing); "
                    "split the nodes over more buses, use CAN FD or a longer period"
                )
            if bl.worst_load >= 1.0:
                raise ConfigError(
                    f"layout {self.name}: bus {bl.bus} needs {bl.time_ns / 1e3:.1f} us of cyclic "
                    f"frames + {bl.blocking_ns / 1e3:.1f} us for a heartbeat or SDO frame already "
                    f"on the wire = {bl.worst_ns / 1e3:.1f} us per {p / 1e3:.0f} us cycle "
                    f"({100 * bl.worst_load:.1f} %), leaving no time for heartbeats, EMCY, NMT "
                    "and SDO; split the nodes over more buses, use CAN FD or a longer period")
            if bl.worst_load > self.warn_load:
                log.warning(
                    "layout %s: bus %s at %.1f %% load at worst (%d frames, %.1f us + %.1f us "
                    "blocking per %.0f us; acyclic worst case %.1f us drains in %s cycles)",
                    self.name, bl.bus, 100 * bl.worst_load, bl.frames, bl.time_ns / 1e3,
                    bl.blocking_ns / 1e3, p / 1e3, bl.acyclic_ns / 1e3, bl.drain_cycles)
        return loads


@dataclass(frozen=True)
class LayoutFile:
    """The TOML form of a layout (hil/data/layouts/*.toml), read by `hil.config.build`."""

    name: str
    period_us: int = field(metadata=bounds(gt=0, why="the control period the layout was designed for"))
    bus: tuple[BusConfig, ...] = ()
    warn_load: float = field(default=0.8, metadata=bounds(gt=0, le=1))
    description: str = ""


def load_layout(path: Path | str, *, check: bool = True) -> Layout:
    """Read a layout TOML; a bare name means `hil/data/layouts/<name>.toml`."""
    p = Path(path)
    if p.suffix != ".toml":
        if not p.name or p.name != str(path) or not (LAYOUT_DIR / f"{p}.toml").is_file():
            raise ConfigError(f"layout {str(path)!r} not found: not a shipped layout nor a .toml "
                              f"file (shipped: {shipped_layouts()})")
        p = LAYOUT_DIR / f"{p}.toml"
    if not p.is_file():
        raise ConfigError(f"layout file {p} not found (shipped: {shipped_layouts()})")
    data = read_toml(p, "layout file")
    try:
        f = build(LayoutFile, data)
        if not f.bus:
            raise ConfigError("bus: a layout needs at least one [[bus]] table")
        return Layout(name=f.name, period_ns=f.period_us * 1000, buses=f.bus,
                      warn_load=f.warn_load, description=f.description, _check=check)
    except ConfigError as exc:
        raise ConfigError(f"layout file {p}: {exc}") from None


def shipped_layouts() -> list[str]:
    return sorted(p.stem for p in LAYOUT_DIR.glob("*.toml"))


class BusTimeModel:
    """When frames queued on one bus are delivered: CAN arbitration, one frame at a time.

    `deliveries` takes (ready time ns, frame) pairs and returns (delivery time ns, frame)
    in bus order: whenever the bus is idle, the lowest ID among the frames ready wins
    (the ID with most leading dominant bits), and a frame is delivered when its last bit
    (incl. intermission) has passed. Error frames and retransmissions are not modelled.
    """

    def __init__(self, bus: BusConfig) -> None:
        self.bus = bus

    def deliveries(self, queued: list[tuple[int, can.Message]]) -> list[tuple[int, can.Message]]:
        pending = sorted(queued, key=lambda t: t[0])
        out: list[tuple[int, can.Message]] = []
        t = 0.0
        while pending:
            t = max(t, float(pending[0][0]))
            ready = [q for q in pending if q[0] <= t]
            win = min(ready, key=lambda q: (q[1].arbitration_id, q[0]))
            pending.remove(win)
            t += self.bus.message_time_ns(win[1])
            out.append((round(t), win[1]))
        return out
