"""Controller-side helpers: configure CiA 402 drives, bring them up, run the cyclic codec.

Setup goes through python canopen (SDO client of a `RemoteNode` built from the shipped
EDS, NMT), because that is what it does well; the cyclic path is the hand-packed
`hil.fieldbus.pdo` codec on the bare python-can Bus. Setup runs a canopen Notifier on the
caller's bus only for its duration and stops it (without shutting the bus down) before
returning, so the cyclic loop can `bus.recv()` directly afterwards.

Sequence of the controller process, per bus:

    infos = configure_drives(bus, node_ids)          # 0x1000, (0x1005), 0x6072, 0x1016, PDOs, 0x6060 = 10,
                                                     # then read_drive_info (hil scan reads it too)
    nmt_start(bus)                                   # all nodes OPERATIONAL
    codec = CyclicCodec(node_ids, fd_packed=..., velocity_tpdo=...)
    enable_operation(bus, codec, period_s=...)       # 0x06 -> 0x0F via the cyclic frames
    loop: bus.send(codec.cycle_frames(cws, torques)); feed codec.feedback.on_frame(msg)
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import canopen
from canopen.objectdictionary import ODVariable

from hil.errors import ConfigError, HilTimeoutError, ProtocolError
from hil.fieldbus import pdo
from hil.fieldbus.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_SHUTDOWN,
    State,
    state_from_statusword,
)
from hil.fieldbus.pdo_map import COB_ID_INVALID, PdoEntry
from hil.fieldbus.profile import (
    DEVICE_TYPE,
    EDS_PATH,
    MODE_CST,
    consumer_heartbeat_entry,
    define_dummy_objects,
)

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class DriveInfo:
    """What the master read from one drive over SDO."""

    node_id: int
    device_type: int
    vendor_id: int
    product_code: int
    revision: int
    serial: int
    rated_torque_mnm: int
    max_torque_permille: int
    mode_display: int
    # CiA 402 factor group of position; None where the drive has no such object.
    encoder_increments: int | None = None  # 0x608F:1, per encoder_revolutions
    encoder_revolutions: int | None = None  # 0x608F:2, motor revolutions
    gear_motor_revs: int | None = None  # 0x6091:1, per gear_shaft_revs
    gear_shaft_revs: int | None = None  # 0x6091:2
    feed: int | None = None  # 0x6092:1, position units per feed_shaft_revs
    feed_shaft_revs: int | None = None  # 0x6092:2
    polarity: int | None = None  # 0x607E: bit 7 position, bit 6 velocity inverted
    position_factor: tuple[int, int] | None = None  # 0x6093 (DSP402 v2): increments per unit
    velocity_factor: tuple[int, int] | None = None  # 0x6096: numerator, divisor
    consumer_heartbeat: int | None = None  # 0x1016:1 as read; None: the drive has no 0x1016
    max_torque_written: bool = True  # False: the drive refused the scenario's 0x6072

    def increments_per_rev(self) -> tuple[float, str] | None:
        """Encoder increments per shaft (joint) revolution: 0x608F x 0x6091 (1:1 if absent)."""
        if self.encoder_increments is None or not self.encoder_revolutions:
            return None
        per_motor_rev = self.encoder_increments / self.encoder_revolutions
        text = f"0x608F encoder {self.encoder_increments} / {self.encoder_revolutions}"
        if self.gear_motor_revs is None:
            return per_motor_rev, text + " (no 0x6091: gear 1:1)"
        if not self.gear_shaft_revs:
            return None
        return per_motor_rev * self.gear_motor_revs / self.gear_shaft_revs, (
            f"{text} x 0x6091 gear {self.gear_motor_revs} / {self.gear_shaft_revs}")

    def position_units_per_rev(self) -> tuple[float, str] | None:
        """Position units of 0x6064 per shaft (joint) revolution, and the objects it came from.

        The feed constant 0x6092 states it. Without one, a DSP402 v2 drive's position factor
        0x6093 (increments per position unit) divides the increments per revolution; a drive
        with neither reports positions in increments (a factor of 1). None when the drive
        states none of it, or a ratio with a zero in it."""
        if self.feed is not None and self.feed_shaft_revs:
            return self.feed / self.feed_shaft_revs, (
                f"0x6092 feed constant {self.feed} / {self.feed_shaft_revs}")
        inc = self.increments_per_rev()
        if inc is None:
            return None
        if self.position_factor is not None:
            num, den = self.position_factor
            if not num or not den:
                return None
            return inc[0] * den / num, f"{inc[1]} / 0x6093 position factor {num} / {den}"
        return inc[0], inc[1] + " (no 0x6092 or 0x6093: positions in increments)"


class SdoObjectAborted(canopen.SdoAbortedError):
    """An SDO abort that knows its object: `index`, `subindex` beside canopen's `code`."""

    def __init__(self, code: int, index: int, subindex: int) -> None:
        super().__init__(code)
        self.index, self.subindex = index, subindex


class SdoObjectTimeout(canopen.SdoCommunicationError):
    """No (complete) SDO answer for one object within the timeout."""

    def __init__(self, text: str, index: int, subindex: int) -> None:
        super().__init__(text)
        self.index, self.subindex = index, subindex


@contextlib.contextmanager
def _naming_the_object(index: int, subindex: int) -> Iterator[None]:
    """canopen's SDO failures as errors that name the object (an inner one passes as is)."""
    try:
        yield
    except SdoObjectAborted:
        raise
    except canopen.SdoAbortedError as exc:
        raise SdoObjectAborted(exc.code, index, subindex) from None
    except canopen.SdoCommunicationError as exc:
        raise SdoObjectTimeout(str(exc), index, subindex) from None


def sdo_upload(node: canopen.RemoteNode, index: int, subindex: int) -> bytes:
    """One SDO upload (raw: the EDS need not list the object); failures name the object."""
    with _naming_the_object(index, subindex):
        return bytes(node.sdo.upload(index, subindex))


def sdo_download(node: canopen.RemoteNode, index: int, subindex: int, data: bytes) -> None:
    """One SDO download of raw bytes; failures name the object."""
    with _naming_the_object(index, subindex):
        node.sdo.download(index, subindex, data)


def _u(data: bytes, size: int = 4) -> int:
    return int.from_bytes(data[:size], "little")


def _i(data: bytes) -> int:
    return int.from_bytes(data, "little", signed=True)


def object_name(node: canopen.RemoteNode, index: int, subindex: int) -> str:
    """`0x6072:0 (Max torque)`: the object as the user's EDS names it."""
    where = f"0x{index:04X}:{subindex}"
    od = node.object_dictionary
    if index not in od:
        return f"{where} (not in the EDS)"
    obj = od[index]
    if isinstance(obj, ODVariable):
        return f"{where} ({obj.name})"
    if subindex in obj:
        return f"{where} ({obj.name}: {obj[subindex].name})"
    return f"{where} ({obj.name}, sub-index not in the EDS)"


def describe_abort(node: canopen.RemoteNode, exc: canopen.SdoAbortedError) -> str:
    """`SDO transfer of 0x1A00:3 (TPDO1 mapping parameter: ...) aborted by the drive with
    code 0x06040041 (Object cannot be mapped to the PDO)`: the object and the abort."""
    obj = (object_name(node, exc.index, exc.subindex)
           if isinstance(exc, SdoObjectAborted) else "an object")
    return (f"SDO transfer of {obj} aborted by the drive with code 0x{exc.code:08X} "
            f"({_abort_text(exc.code)})")


def describe_sdo_error(node: canopen.RemoteNode, step: str, exc: Exception, timeout_s: float) -> str:
    """The message of a failed set-up transfer: node, step, object (index:sub and EDS name),
    abort code and its CiA 301 text, or the timeout."""
    if isinstance(exc, canopen.SdoAbortedError):
        return f"node {node.id}: {step}: {describe_abort(node, exc)}"
    obj = (object_name(node, exc.index, exc.subindex)
           if isinstance(exc, SdoObjectAborted | SdoObjectTimeout) else "an object")
    return (f"node {node.id}: {step}: no SDO answer for {obj} within {timeout_s:g} s "
            "(--sdo-timeout); is the drive powered, on this bus, and is its node id the layout's?")


# The set-up steps of the PDO configuration, as the messages name them.
PDO_STEP_READ = "read back the PDO configuration"
PDO_STEP_REMAP = "remap the PDOs (CiA 301 sequence)"
PDO_STEP_RESTORE = "write back the previous PDO configuration"
DRIVE_INFO_STEP = "read identity 0x1018, torque scaling, factor group, polarity 0x607E, 0x1016"


def _abort_text(code: int) -> str:
    return canopen.SdoAbortedError.CODES.get(code, "abort code not listed in CiA 301")


# The consumer heartbeat object: what a drive without it cannot do, and the flag that
# accepts that (hil control --consumer-heartbeat-ms 0).
NO_CONSUMER_HEARTBEAT = (
    "it has no consumer heartbeat object 0x1016, so it would not switch its torque off when "
    "the controller's heartbeat stops (controller crashed or cable pulled); run hil control "
    "with --consumer-heartbeat-ms 0 to accept that (then only the drive's own RPDO / SYNC "
    "timeout, if it has one, stops it)")


def open_setup(bus: can.BusABC) -> canopen.Network:
    """A canopen Network on `bus` with a Notifier for the set-up's duration (`close_setup`)."""
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.05)
    return network


def close_setup(network: canopen.Network) -> None:
    if network.notifier is not None:
        network.notifier.stop(0.5)
    network.notifier = None


def add_remote_node(network: canopen.Network, node_id: int, eds_path: Path,
                    sdo_timeout_s: float) -> canopen.RemoteNode:
    """A RemoteNode whose every SDO transfer gives up after `sdo_timeout_s`.

    canopen's client counts MAX_RETRIES down before it tests it: 1 is one attempt, 0 would
    retry for ever (it becomes -1). Two attempts of half the time each: a request or answer
    lost by a loaded adapter or socket is sent again, and a node that never answers still
    fails within `sdo_timeout_s` (plus canopen's 0.1 s retry delay)."""
    node = canopen.RemoteNode(node_id, str(eds_path))
    define_dummy_objects(node.object_dictionary)
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s / 2
    node.sdo.MAX_RETRIES = 2
    return node


def read_drive_info(node: canopen.RemoteNode, *, mode: int = MODE_CST) -> DriveInfo:
    """What the controller needs to know of a drive, read only (`configure_drives` and
    `hil scan` share it). Raises Sdo* errors naming the object."""
    # CiA 301 makes only the vendor-ID (0x1018:1) mandatory; product, revision, serial read 0
    # on a drive without them.
    ident = [_u(sdo_upload(node, 0x1018, 1))] + [_read_optional(node, 0x1018, s) or 0
                                                  for s in (2, 3, 4)]
    assert node.id is not None  # a RemoteNode always has one
    return DriveInfo(
        node_id=node.id,
        device_type=_u(sdo_upload(node, 0x1000, 0)),
        vendor_id=ident[0], product_code=ident[1], revision=ident[2], serial=ident[3],
        rated_torque_mnm=_u(sdo_upload(node, 0x6076, 0)),
        max_torque_permille=_u(sdo_upload(node, 0x6072, 0), 2),
        mode_display=mode,
        encoder_increments=_read_optional(node, 0x608F, 1),
        encoder_revolutions=_read_optional(node, 0x608F, 2),
        gear_motor_revs=_read_optional(node, 0x6091, 1),
        gear_shaft_revs=_read_optional(node, 0x6091, 2),
        feed=_read_optional(node, 0x6092, 1),
        feed_shaft_revs=_read_optional(node, 0x6092, 2),
        polarity=_read_optional(node, 0x607E, 0, 1),
        position_factor=_read_ratio(node, 0x6093),
        velocity_factor=_read_ratio(node, 0x6096),
        consumer_heartbeat=_read_optional(node, 0x1016, 1),
    )


SYNC_COB_ID_GENERATE = 0x4000_0000  # 0x1005 bit 30: the node produces the SYNC
SYNC_COB_ID_EXTENDED = 0x2000_0000  # 0x1005 bit 29: 29-bit CAN-ID


def read_sync_cob_id(node: canopen.RemoteNode) -> int | None:
    """The drive's SYNC COB-ID 0x1005 (CiA 301), or None when it has no such object."""
    return _read_optional(node, 0x1005, 0)


def sync_cob_id_problem(node_id: int, got: int | None, expected: int) -> str | None:
    """Why a drive whose 0x1005 reads `got` (None: no such object) cannot run the fd_packed
    profile, whose command frame `expected` is every drive's SYNC; None when it can. Bit 31
    is "don't care" (CiA 301); bit 30 (the drive generates SYNC) and bit 29 (29-bit ID) set,
    or another CAN-ID, mean the drive would not take the command frame as its SYNC, so it
    would never apply a command (TPDOs and RPDOs are synchronous, transmission type 1)."""
    if got is not None and got & ~COB_ID_INVALID == expected:
        return None
    have = ("has no SYNC COB-ID object 0x1005" if got is None else
            f"has SYNC COB-ID 0x1005 = 0x{got:08X}" + (
                " (bit 30: it generates SYNC)" if got & SYNC_COB_ID_GENERATE else "")
            + (" (bit 29: a 29-bit ID)" if got & SYNC_COB_ID_EXTENDED else ""))
    return (f"node {node_id}: {have}; the fd_packed layout needs 0x1005 = 0x{expected:08X} "
            f"(CiA 301 COB-ID SYNC): the CAN FD command frame 0x{expected:03X} is every "
            "drive's SYNC on that profile. Set the drive's 0x1005 to that value (a drive "
            "that cannot treat the command frame as its SYNC does not fit fd_packed), or use "
            "a classical layout (SYNC 0x080)")


def check_device_type(node_id: int, device_type: int) -> None:
    if device_type & 0xFFFF != DEVICE_TYPE & 0xFFFF:
        raise ProtocolError(
            f"node {node_id}: device type 0x1000 = 0x{device_type:08X} is not CiA 402 "
            f"(expected 0x{DEVICE_TYPE:08X}); check the node id / bus config")


# long function: the SDO set-up sequence of a drive, in the order CiA 301/402 prescribe.
def configure_drives(
    bus: can.BusABC,
    node_ids: Sequence[int],
    *,
    eds_path: Path = EDS_PATH,
    sdo_timeout_s: float = 0.5,
    max_torque_permille: Mapping[int, int] | None = None,
    consumer_heartbeat: tuple[int, int] | None = None,
    pdo_config: Mapping[int, Sequence[PdoEntry]] | None = None,
    sync_cob_id: int | None = None,
) -> dict[int, DriveInfo]:
    """SDO setup of each drive: check 0x1000, write 0x6072 / 0x1016 / the PDOs / 0x6060 = 10,
    check 0x6061, then read what the controller needs (`read_drive_info`).

    `pdo_config` (node id -> `hil.fieldbus.pdo_map.pdo_objects`): the PDO configuration the
    cyclic frames need. Each object is read back; where a drive differs it is remapped by
    the CiA 301 sequence (`remap_pdos`), and a drive that refuses (static mapping) stops
    the set-up with a ConfigError that lists every difference.

    `max_torque_permille` (node id -> value) writes 0x6072 (the scenario's limit); a drive
    that refuses the write keeps its own value, which the caller's check then compares
    (`DriveInfo.max_torque_written` says which). `consumer_heartbeat` = (master node id,
    time ms) writes 0x1016:1 so each drive faults (EMCY 0x8130) when the master's heartbeat
    stops for that long; a drive without 0x1016 is refused (ConfigError naming the object
    and --consumer-heartbeat-ms 0), since it would keep its torque on when the master dies.

    `sync_cob_id` (`BusConfig.drive_sync_cob_id`: the fd_packed command frame's ID) is read
    from each drive's 0x1005 before anything is written; a drive whose SYNC COB-ID differs,
    or that has none, is refused (ConfigError: `sync_cob_id_problem`). It is not written:
    a drive that does not already take the command frame as its SYNC does not speak the
    project's packed profile.

    Every SDO transfer gives up after `sdo_timeout_s` (HilTimeoutError naming node, step
    and object); an abort raises ProtocolError naming node, step, object (index:sub and
    EDS name) and the abort code's text.
    """
    network = open_setup(bus)
    try:
        out: dict[int, DriveInfo] = {}
        for node_id in node_ids:
            node = add_remote_node(network, node_id, eds_path, sdo_timeout_s)
            step = "read device type"
            try:
                check_device_type(node_id, _u(sdo_upload(node, 0x1000, 0)))
                if sync_cob_id is not None:
                    step = "read SYNC COB-ID 0x1005"
                    problem = sync_cob_id_problem(node_id, read_sync_cob_id(node), sync_cob_id)
                    if problem is not None:
                        raise ConfigError(problem)
                written = True
                if max_torque_permille and node_id in max_torque_permille:
                    step = "write max torque 0x6072 from the scenario"
                    try:
                        sdo_download(node, 0x6072, 0,
                                     max_torque_permille[node_id].to_bytes(2, "little"))
                    except canopen.SdoAbortedError as exc:
                        log.warning("%s", describe_sdo_error(node, step, exc, sdo_timeout_s)
                                    + "; its own value is checked against the scenario instead")
                        written = False
                if consumer_heartbeat is not None:
                    step = "write consumer heartbeat 0x1016:1"
                    master, ms = consumer_heartbeat
                    try:
                        sdo_download(node, 0x1016, 1, consumer_heartbeat_entry(master, ms)
                                     .to_bytes(4, "little"))
                    except canopen.SdoAbortedError as exc:
                        if exc.code in _ABSENT:
                            raise ConfigError(f"node {node_id}: {NO_CONSUMER_HEARTBEAT} (SDO "
                                              f"abort 0x{exc.code:08X}: {_abort_text(exc.code)})"
                                              ) from None
                        raise
                if pdo_config is not None and node_id in pdo_config:
                    step = "check / remap the PDO configuration"
                    ensure_pdo_config(node, pdo_config[node_id])
                step = "write modes of operation 0x6060 = 10 (CST)"
                sdo_download(node, 0x6060, 0, bytes([MODE_CST]))
                step = "read modes of operation display 0x6061"
                mode = _i(sdo_upload(node, 0x6061, 0)[:1])
                if mode != MODE_CST:
                    raise ProtocolError(
                        f"node {node_id}: {step}: 0x6061 reads {mode} after writing 0x6060 = 10 "
                        "(CST): the drive did not switch to cyclic synchronous torque, the only "
                        "mode the controller commands (check 0x6502 bit 9 and the drive's mode "
                        "settings)")
                step = DRIVE_INFO_STEP
                info = read_drive_info(node, mode=mode)
                out[node_id] = dataclasses.replace(info, max_torque_written=written)
            except canopen.SdoCommunicationError as exc:
                raise HilTimeoutError(describe_sdo_error(node, step, exc, sdo_timeout_s)) from None
            except canopen.SdoAbortedError as exc:
                raise ProtocolError(describe_sdo_error(node, step, exc, sdo_timeout_s)) from None
        return out
    finally:
        close_setup(network)


# SDO abort codes of an object or sub-index that does not exist (CiA 301 table 22).
_ABSENT = (0x0602_0000, 0x0609_0011)


def _read_optional(node: canopen.RemoteNode, index: int, subindex: int, size: int = 4) -> int | None:
    """An object's unsigned value over SDO (raw, so the EDS need not list it), or None when
    the drive has no such object; other aborts raise."""
    try:
        value = sdo_upload(node, index, subindex)
    except canopen.SdoAbortedError as exc:
        if exc.code in _ABSENT:
            return None
        raise
    return int.from_bytes(value[:size], "little")


def _read_ratio(node: canopen.RemoteNode, index: int) -> tuple[int, int] | None:
    """A two-entry UNSIGNED32 factor (sub 1 / sub 2), or None if the drive lacks it."""
    num, den = _read_optional(node, index, 1), _read_optional(node, index, 2)
    return None if num is None or den is None else (num, den)


_RTR_NOT_ALLOWED = 0x4000_0000  # COB-ID bit 30: the drive's business, not the layout's


def _matches(e: PdoEntry, got: int | None) -> bool:
    """Whether a read-back value is what `e` needs. COB-IDs: a PDO that must be off only
    needs bit 31 (or no such object at all); a valid one needs bit 31 clear and the same
    CAN-ID and frame type, whatever bit 30 (RTR allowed) says."""
    if e.is_cob_id and e.value & COB_ID_INVALID:
        return got is None or bool(got & COB_ID_INVALID)
    if got is None:
        return False
    if e.is_cob_id:
        return got & ~_RTR_NOT_ALLOWED == e.value
    return got == e.value


def _read(node: canopen.RemoteNode, e: PdoEntry) -> int | None:
    """The PDO object's value; None when the drive has no such object."""
    return _read_optional(node, e.index, e.subindex, e.size)


def _differences(node: canopen.RemoteNode, expected: Sequence[PdoEntry]) -> list[tuple[PdoEntry, str]]:
    out = []
    for e in expected:
        try:
            got = _read(node, e)
        except canopen.SdoAbortedError as exc:
            out.append((e, f"{e.name} {e.what} cannot be read: {PDO_STEP_READ}: "
                           f"{describe_abort(node, exc)}; the layout needs "
                           f"0x{e.value:0{2 * e.size}X}"))
            continue
        if not _matches(e, got):
            have = "absent" if got is None else f"0x{got:0{2 * e.size}X}"
            out.append((e, f"{e.name} {e.what} is {have}, the layout needs 0x{e.value:0{2 * e.size}X}"))
    return out


def read_pdo_differences(node: canopen.RemoteNode, expected: Sequence[PdoEntry]) -> list[str]:
    """Each PDO object that reads back other than `expected` (or not at all), described."""
    return [text for _, text in _differences(node, expected)]


def remap_pdos(node: canopen.RemoteNode, expected: Sequence[PdoEntry]) -> None:
    """Write `expected` by CiA 301's sequence, PDO by PDO: switch the PDO off (its current
    COB-ID with bit 31: the CAN-ID may only change while it is off), mapping count 0, the
    entries, the count, transmission type, then the new COB-ID. A PDO that must be off is
    only switched off. Raises canopen.SdoAbortedError where the drive refuses."""
    pdos: dict[int, list[PdoEntry]] = {}
    for e in expected:
        pdos.setdefault(e.comm_index, []).append(e)
    for index in sorted(pdos):
        entries = pdos[index]
        cob = next((e for e in entries if e.is_cob_id), None)
        if cob is not None:
            current = _read(node, cob)
            if current is None:
                if cob.value & COB_ID_INVALID:
                    continue  # no such PDO: it is off
            elif not current & COB_ID_INVALID:
                sdo_download(node, index, 1, (current | COB_ID_INVALID).to_bytes(4, "little"))
            if cob.value & COB_ID_INVALID:
                continue
        mapping = index + 0x200
        count = next((e for e in entries if (e.index, e.subindex) == (mapping, 0)), None)
        if count is not None:
            sdo_download(node, mapping, 0, bytes([0]))
            for e in entries:
                if e.index == mapping and e.subindex > 0:
                    sdo_download(node, mapping, e.subindex, e.value.to_bytes(4, "little"))
            sdo_download(node, mapping, 0, bytes([count.value]))
        for e in entries:
            if (e.index, e.subindex) == (index, 2):
                sdo_download(node, index, 2, bytes([e.value]))
        if cob is not None:
            sdo_download(node, index, 1, cob.value.to_bytes(4, "little"))


def _snapshot(node: canopen.RemoteNode, entries: Sequence[PdoEntry]) -> list[PdoEntry] | None:
    """The drive's present values of the objects `entries` will write (None: unreadable).
    Mapping entries above the drive's own count are left out: they are not in use, and
    writing them back could be refused."""
    out = []
    try:
        for e in entries:
            got = _read(node, e)
            if got is not None:
                out.append(dataclasses.replace(e, value=got))
    except canopen.SdoAbortedError:
        return None
    counts = {e.index: e.value for e in out if e.subindex == 0 and e.index != e.comm_index}
    return [e for e in out if e.index not in counts or e.subindex <= counts[e.index]]


def _changed(node: canopen.RemoteNode, before: Sequence[PdoEntry]) -> list[PdoEntry]:
    """The snapshot entries whose value on the drive is no longer the snapshot's (exact:
    both are read-backs from the same drive, bit 30 included); unreadable counts as changed."""
    out = []
    for e in before:
        try:
            if _read(node, e) != e.value:
                out.append(e)
        except canopen.SdoAbortedError:
            out.append(e)
    return out


def _restore_pdos(node: canopen.RemoteNode, before: Sequence[PdoEntry]) -> list[str]:
    """Write back, PDO by PDO, the snapshot objects that changed, in CiA 301's order (off,
    count 0, entries, count, transmission type), the COB-ID last and in any case, so a
    mapping the drive refuses does not leave its PDO switched off. Returns the failures."""
    failures: list[str] = []
    changed = _changed(node, before)
    for index in sorted({e.comm_index for e in changed}):
        pdo_changed = [e for e in changed if e.comm_index == index]
        cob = next((e for e in before if e.comm_index == index and e.is_cob_id), None)
        mapping = index + 0x200
        try:
            others = [e for e in pdo_changed if not e.is_cob_id]
            if others and cob is not None:
                current = _read(node, cob)
                if current is not None and not current & COB_ID_INVALID:
                    sdo_download(node, index, 1, (current | COB_ID_INVALID).to_bytes(4, "little"))
            entries = [e for e in others if e.index == mapping and e.subindex > 0]
            count = next((e for e in before if (e.index, e.subindex) == (mapping, 0)), None)
            if count is not None and (entries or count in others):
                sdo_download(node, mapping, 0, bytes([0]))
                for e in entries:
                    sdo_download(node, mapping, e.subindex, e.value.to_bytes(4, "little"))
                sdo_download(node, mapping, 0, bytes([count.value]))
            for e in others:
                if (e.index, e.subindex) == (index, 2):
                    sdo_download(node, index, 2, bytes([e.value]))
        except canopen.SdoAbortedError as exc:
            failures.append(describe_abort(node, exc))
        finally:
            if cob is not None:
                try:
                    if _read(node, cob) != cob.value:
                        sdo_download(node, index, 1, cob.value.to_bytes(4, "little"))
                except canopen.SdoAbortedError as exc:
                    failures.append(describe_abort(node, exc))
    return failures


def ensure_pdo_config(node: canopen.RemoteNode, expected: Sequence[PdoEntry]) -> None:
    """Check the drive's PDO configuration against `expected`; remap the PDOs that differ."""
    diffs = _differences(node, expected)
    if not diffs:
        return
    differing = {e.comm_index for e, _ in diffs}
    todo = [e for e in expected if e.comm_index in differing]
    before = _snapshot(node, todo)
    try:
        remap_pdos(node, todo)
    except canopen.SdoAbortedError as exc:
        # A drive that refuses part-way would be left with PDOs off and empty mappings;
        # put back what it had, so a retry or another master finds the drive as it was.
        if before is None:
            restored = "its PDO configuration could not be read first, so it was not restored"
        elif not _changed(node, before):
            restored = "it had not changed"
        else:
            failed = _restore_pdos(node, before)
            restored = "its previous PDO configuration was written back" if not failed else (
                f"{PDO_STEP_RESTORE} failed too ({'; '.join(failed)}): "
                "NMT reset node restores the drive's stored values")
        raise ConfigError(
            f"node {node.id}: its PDO configuration does not match the layout and it refused "
            f"to be remapped ({describe_sdo_error(node, PDO_STEP_REMAP, exc, 0)}); {restored}. Differences: "
            + "; ".join(t for _, t in diffs) + ". Configure the "
            "drive's PDOs to the layout (docs/fieldbus.md, 'PDO configuration') or pick the "
            "layout that matches the drive") from None
    left = read_pdo_differences(node, expected)
    if left:
        raise ConfigError(f"node {node.id}: {PDO_STEP_READ} after the remap: it still differs: "
                          + "; ".join(left))


def nmt_start(bus: can.BusABC, node_id: int = 0) -> None:
    """NMT start remote node (0 = all nodes)."""
    bus.send(pdo.encode_nmt(pdo.NMT_START, node_id))


class Feedback:
    """The feedback of one cycle from a bus's drives, as wire integers (index = slot)."""

    def __init__(self, node_ids: Sequence[int], *, fd_packed: bool, velocity_tpdo: bool) -> None:
        self.node_ids = tuple(node_ids)
        n = len(self.node_ids)
        self._slot = {nid: i for i, nid in enumerate(self.node_ids)}
        self._fd = fd_packed
        self._vel = velocity_tpdo and not fd_packed
        self.statusword = [0] * n
        self.position_counts = [0] * n
        self.velocity_counts_s = [0] * n
        self.torque_permille = [0] * n
        self.error_code = [0] * n
        self._expected = n * (2 if self._vel else 1)
        self._seen: set[int] = set()
        # `take`'s table: TPDO COB-ID -> (slot, which layout): 0 FD, 1 TPDO1, 2 TPDO2.
        self._take_of: dict[int, tuple[int, int]] = {
            pdo.TPDO1_BASE + nid: (i, 0 if fd_packed else 1) for i, nid in enumerate(self.node_ids)}
        if self._vel:
            self._take_of.update({pdo.TPDO2_BASE + nid: (i, 2) for i, nid in enumerate(self.node_ids)})

    def reset(self) -> None:
        self._seen.clear()

    def forget(self, can_id: int) -> None:
        """Do not count `can_id` towards this cycle's completeness (its value stays until
        the next frame of that ID overwrites it)."""
        self._seen.discard(can_id)

    @property
    def frame_ids(self) -> frozenset[int]:
        """The IDs of one cycle's TPDOs on this bus."""
        return frozenset(self._take_of)

    @property
    def complete(self) -> bool:
        return len(self._seen) >= self._expected

    def on_frame(self, msg: can.Message) -> bool:
        """Take a TPDO of this bus's drives; returns False for any other frame."""
        can_id = msg.arbitration_id
        base = can_id & 0x780
        node = can_id & 0x7F
        slot = self._slot.get(node)
        if slot is None or msg.is_extended_id:
            return False
        if base == pdo.TPDO1_BASE:
            if self._fd:
                _, sw, pos, vel, tq = pdo.decode_fd_tpdo(msg)
                self.velocity_counts_s[slot] = vel
            else:
                _, sw, pos, tq = pdo.decode_tpdo1(msg)
            self.statusword[slot] = sw
            self.position_counts[slot] = pos
            self.torque_permille[slot] = tq
            self._seen.add(can_id)
            return True
        if base == pdo.TPDO2_BASE and self._vel:
            _, vel, err, _mode = pdo.decode_tpdo2(msg)
            self.velocity_counts_s[slot] = vel
            self.error_code[slot] = err
            self._seen.add(can_id)
            return True
        return False

    def take(self, msg: can.Message) -> bool:
        """`on_frame` for a well-formed TPDO of this bus's drives (a standard data frame of
        its length), in one call: the cyclic path's common case. Returns False for anything
        else, which `on_frame` then checks (and raises on, if malformed); what it stores is
        what `on_frame` stores for the same frame."""
        can_id = msg.arbitration_id
        entry = self._take_of.get(can_id)
        if entry is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        slot, kind = entry
        data = msg.data
        if kind == 0:
            if len(data) != pdo.FD_TPDO_LEN:
                return False
            (self.statusword[slot], self.position_counts[slot], self.velocity_counts_s[slot],
             self.torque_permille[slot]) = pdo.FD_TPDO.unpack(data)
        elif kind == 1:
            if len(data) != pdo.TPDO1_LEN:
                return False
            self.statusword[slot], self.position_counts[slot], self.torque_permille[slot] = \
                pdo.TPDO1.unpack(data)
        else:
            if len(data) != pdo.TPDO2_LEN:
                return False
            self.velocity_counts_s[slot], self.error_code[slot], _mode = pdo.TPDO2.unpack(data)
        self._seen.add(can_id)
        return True

    def states(self) -> list[State]:
        return [state_of(sw) for sw in self.statusword]


_STATE_OF: dict[int, State] = {}


def state_of(statusword: int) -> State:
    """`state_from_statusword`, remembered per statusword (at most 65536 of them)."""
    st = _STATE_OF.get(statusword)
    if st is None:
        st = _STATE_OF[statusword] = state_from_statusword(statusword)
    return st


class CyclicCodec:
    """Per-bus cyclic frames of the controller: commands out, feedback in."""

    def __init__(
        self,
        node_ids: Sequence[int],
        *,
        fd_packed: bool = False,
        velocity_tpdo: bool = True,
        fd_command_id: int = pdo.FD_COMMAND_ID,
        sync_counter: bool = False,
    ) -> None:
        if not node_ids:
            raise ConfigError("CyclicCodec needs at least one node id")
        self.node_ids = tuple(node_ids)
        self.fd_packed = fd_packed
        self.fd_command_id = fd_command_id
        self._counter = 0 if sync_counter else None
        self.feedback = Feedback(node_ids, fd_packed=fd_packed, velocity_tpdo=velocity_tpdo)

    def cycle_frames(
        self, controlwords: Sequence[int], torques_permille: Sequence[int]
    ) -> list[can.Message]:
        """The frames of one cycle, in send order: RPDOs then SYNC, or the FD command alone."""
        self.feedback.reset()
        if self.fd_packed:
            return [
                pdo.encode_fd_command(
                    list(zip(controlwords, torques_permille, strict=True)), self.fd_command_id
                )
            ]
        frames = [
            pdo.encode_rpdo1(nid, cw, tq)
            for nid, cw, tq in zip(self.node_ids, controlwords, torques_permille, strict=True)
        ]
        if self._counter is None:
            frames.append(pdo.encode_sync())
        else:
            self._counter = self._counter % 240 + 1
            frames.append(pdo.encode_sync(self._counter))
        return frames


def next_controlword(state: State, previous_cw: int) -> int:
    """The controlword that moves a drive one step towards OPERATION ENABLED."""
    if state == State.FAULT:
        # Rising edge of bit 7: send 0 first if bit 7 was already high.
        return CW_DISABLE_VOLTAGE if previous_cw & CW_FAULT_RESET else CW_FAULT_RESET
    if state == State.SWITCH_ON_DISABLED:
        return CW_SHUTDOWN
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED):
        return CW_ENABLE_OPERATION
    if state == State.QUICK_STOP_ACTIVE:
        return CW_DISABLE_VOLTAGE
    return CW_DISABLE_VOLTAGE  # not ready / fault reaction: wait


def enable_operation(
    bus: can.BusABC,
    codec: CyclicCodec,
    *,
    period_s: float = 0.001,
    timeout_s: float = 2.0,
    on_other: Callable[[can.Message], None] | None = None,
) -> list[int]:
    """Walk every drive to OPERATION ENABLED with zero torque; returns the last controlwords.

    Each cycle sends the cyclic frames (so SYNC-latched RPDOs take effect) and waits up to
    `period_s` for the feedback; frames that are not this bus's TPDOs go to `on_other`.
    """
    n = len(codec.node_ids)
    cws = [CW_DISABLE_VOLTAGE] * n
    zeros = [0] * n
    deadline = time.monotonic() + timeout_s
    fb = codec.feedback
    while True:
        for m in codec.cycle_frames(cws, zeros):
            bus.send(m)
        cycle_end = time.monotonic() + period_s
        while not fb.complete:
            left = cycle_end - time.monotonic()
            if left <= 0:
                break
            msg = bus.recv(left)
            if msg is not None and not fb.on_frame(msg) and on_other is not None:
                on_other(msg)
        if fb.complete:
            states = fb.states()
            if all(s == State.OPERATION_ENABLED for s in states):
                return cws
            cws = [next_controlword(s, cw) for s, cw in zip(states, cws, strict=True)]
        if time.monotonic() > deadline:
            states = fb.states()
            raise HilTimeoutError(
                f"drives {list(codec.node_ids)} not OPERATION ENABLED within {timeout_s} s "
                f"(states {[s.name for s in states]}, feedback complete={fb.complete})"
            )
