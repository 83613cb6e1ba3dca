"""`hil scan`'s work: who is on the bus, and what `hil control` would accept, change or refuse.

Read-only and bounded: per bus it listens `listen_s` for boot-up and heartbeat frames
(CiA 301 NMT error control, 0x700 + node id), then asks every node of the layout for its
identity over SDO (0x1000 device type, 0x1018) and reads what the controller's set-up needs
(0x6502 supported modes, 0x6060 / 0x6061, 0x6071, 0x6072, 0x6076, the factor group,
0x607E, 0x1016, the PDO configuration of the layout and, on an fd_packed bus, the SYNC
COB-ID 0x1005). Each SDO transfer gives up after
`sdo_timeout_s`. Nothing is written, no NMT command and no SYNC is sent, so nothing moves.
The verdicts come from the same code `hil control` runs after its set-up
(`hil.fieldbus.checks`, `hil.fieldbus.master.read_drive_info` / `read_pdo_differences`),
with "change" for what the set-up would write. A polled F/T sensor gets one request frame.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen

from hil.fieldbus import pdo
from hil.fieldbus.checks import Finding, JointScaling, drive_findings
from hil.fieldbus.ftsensor import FtDecoder, encode_request
from hil.fieldbus.layout import BusConfig
from hil.fieldbus.master import (
    add_remote_node,
    check_device_type,
    close_setup,
    describe_sdo_error,
    open_setup,
    read_drive_info,
    read_pdo_differences,
    read_sync_cob_id,
    sdo_upload,
    sync_cob_id_problem,
)
from hil.fieldbus.pdo_map import pdo_objects
from hil.fieldbus.profile import EDS_PATH, MODE_CST

_NMT_STATES = {pdo.HB_BOOTUP: "boot-up", pdo.HB_STOPPED: "STOPPED",
               pdo.HB_OPERATIONAL: "OPERATIONAL", pdo.HB_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
_CST_BIT = 1 << 9  # 0x6502 supported drive modes, bit 9 = cyclic synchronous torque


@dataclass
class NodeReport:
    """One node: how it showed itself, its identity, and the findings."""

    bus: str
    node_id: int
    joint: int | None  # None: answers, but the layout does not list it
    heard: list[str] = field(default_factory=list)  # "boot-up", "heartbeat PRE-OPERATIONAL"
    identity: str = ""
    findings: list[Finding] = field(default_factory=list)

    @property
    def refused(self) -> bool:
        return any(f.level == "refuse" for f in self.findings)


@dataclass
class ScanReport:
    nodes: list[NodeReport]
    ft: list[Finding]

    @property
    def refused(self) -> bool:
        return any(n.refused for n in self.nodes) or any(f.level == "refuse" for f in self.ft)


def listen(bus: can.BusABC, seconds: float) -> dict[int, list[str]]:
    """Boot-up and heartbeat frames heard within `seconds`: node id -> what was heard."""
    heard: dict[int, list[str]] = {}
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None or msg.is_extended_id or len(msg.data) != 1:
            continue
        if msg.arbitration_id & 0x780 == pdo.HEARTBEAT_BASE:
            state = msg.data[0] & 0x7F
            what = "boot-up" if state == pdo.HB_BOOTUP else \
                f"heartbeat {_NMT_STATES.get(state, f'0x{state:02X}')}"
            seen = heard.setdefault(msg.arbitration_id & 0x7F, [])
            if what not in seen:
                seen.append(what)
    return heard


def _scan_drive(node: canopen.RemoteNode, rep: NodeReport, bus_cfg: BusConfig,
                scaling: JointScaling, consumer_ms: int, sdo_timeout_s: float) -> None:
    nid = rep.node_id
    step = "read device type 0x1000"
    try:
        device_type = int.from_bytes(sdo_upload(node, 0x1000, 0)[:4], "little")
        rep.heard.append("SDO")
        try:
            check_device_type(nid, device_type)
        except Exception as exc:  # ProtocolError: the message is the finding
            rep.findings.append(Finding(nid, "refuse", "device_type", str(exc)))
            return
        step = "read identity 0x1018"
        ident = [int.from_bytes(sdo_upload(node, 0x1018, 1)[:4], "little")] + [
            _optional(node, 0x1018, s) or 0 for s in (2, 3, 4)]  # only the vendor-ID is mandatory
        rep.identity = (f"device type 0x{device_type:08X}, vendor 0x{ident[0]:08X}, product "
                        f"0x{ident[1]:08X}, revision 0x{ident[2]:08X}, serial {ident[3]}")
        if bus_cfg.drive_sync_cob_id is not None:
            step = "read SYNC COB-ID 0x1005"
            sync = read_sync_cob_id(node)
            problem = sync_cob_id_problem(nid, sync, bus_cfg.drive_sync_cob_id)
            rep.findings.append(Finding(nid, "refuse", "sync_cob_id", problem) if problem else Finding(
                nid, "ok", "sync_cob_id", f"node {nid}: SYNC COB-ID 0x1005 = 0x{sync or 0:08X}: takes "
                f"the command frame 0x{bus_cfg.drive_sync_cob_id:03X} as its SYNC (fd_packed)"))
        step = "read supported drive modes 0x6502"
        modes = _optional(node, 0x6502, 0)
        if modes is None:
            rep.findings.append(Finding(nid, "warn", "modes", (
                f"node {nid}: no 0x6502 supported drive modes: whether it has CST (mode 10) is "
                "only known when the set-up writes 0x6060 = 10")))
        elif not modes & _CST_BIT:
            rep.findings.append(Finding(nid, "refuse", "modes", (
                f"node {nid}: 0x6502 = 0x{modes:08X} lacks bit 9, cyclic synchronous torque "
                "(CST, mode 10): the controller commands torque only")))
        step = "read modes of operation 0x6060 / 0x6061"
        asked = int.from_bytes(sdo_upload(node, 0x6060, 0)[:1], "little", signed=True)
        mode = int.from_bytes(sdo_upload(node, 0x6061, 0)[:1], "little", signed=True)
        rep.findings.append(Finding(nid, "ok" if mode == MODE_CST else "change", "mode", (
            f"node {nid}: 0x6060 = {asked}, 0x6061 mode {mode}"
            + ("" if mode == MODE_CST else " -> 0x6060 = 10 (CST) at set-up"))))
        step = "read target torque 0x6071"
        sdo_upload(node, 0x6071, 0)
        step = "read torque scaling, factor group, polarity, 0x1016"
        info = read_drive_info(node, mode=mode)
        rep.findings += drive_findings(info, scaling, consumer_ms=consumer_ms, before_setup=True)
        step = "read the PDO configuration"
        diffs = read_pdo_differences(node, pdo_objects(nid, **bus_cfg.drive_profile(nid)))  # type: ignore[arg-type]
        if diffs:
            rep.findings.append(Finding(nid, "change", "pdo", (
                f"node {nid}: PDO configuration differs from layout bus {bus_cfg.name}, remapped at "
                "set-up (a drive with static mapping refuses, and hil control stops): "
                + "; ".join(diffs))))
        else:
            rep.findings.append(Finding(nid, "ok", "pdo", f"node {nid}: PDO configuration as the layout"))
    except canopen.SdoCommunicationError as exc:
        rep.findings.append(Finding(nid, "refuse", "sdo", describe_sdo_error(node, step, exc, sdo_timeout_s)))
    except canopen.SdoAbortedError as exc:
        rep.findings.append(Finding(nid, "refuse", "sdo", describe_sdo_error(node, step, exc, sdo_timeout_s)))


def _optional(node: canopen.RemoteNode, index: int, sub: int) -> int | None:
    try:
        return int.from_bytes(sdo_upload(node, index, sub)[:4], "little")
    except canopen.SdoAbortedError as exc:
        if exc.code in (0x0602_0000, 0x0609_0011):
            return None
        raise


def _scan_ft(bus: can.BusABC, cfg: BusConfig, timeout_s: float) -> list[Finding]:
    ft = cfg.ft_sensor
    assert ft is not None
    if not ft.polled:
        return [Finding(0, "warn", "ft", (
            f"F/T sensor (model {ft.model}, frames 0x{ft.frame_ids[0]:03X}/0x{ft.frame_ids[1]:03X} "
            f"on {cfg.name}) streams on SYNC: not checked, hil scan sends no SYNC"))]
    dec = FtDecoder(ft)
    bus.send(encode_request(ft.base_id))
    end = time.monotonic() + timeout_s
    while not dec.complete and (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None:
            try:
                dec.on_frame(msg)
            except Exception as exc:  # FrameError: a wrong frame at the sensor's IDs
                return [Finding(0, "refuse", "ft", f"F/T sensor on {cfg.name}: {exc}")]
    if dec.complete:
        return [Finding(0, "ok", "ft", (
            f"F/T sensor (model {ft.model}) answered the request at 0x{ft.base_id:03X} on "
            f"{cfg.name}: status 0x{dec.status:04X}, sample counter {dec.counter}"))]
    return [Finding(0, "refuse", "ft", (
        f"F/T sensor (model {ft.model}): no answer at 0x{ft.frame_ids[0]:03X}/0x"
        f"{ft.frame_ids[1]:03X} on {cfg.name} within {timeout_s:g} s of a request at "
        f"0x{ft.base_id:03X}; check its base ID (layout ft_sensor.base_id) and bit rate"))]


def scan_bus(bus: can.BusABC, cfg: BusConfig, scaling: Mapping[int, JointScaling], *,
             consumer_ms: int, sdo_timeout_s: float = 0.5, listen_s: float = 0.3,
             eds_path: Path = EDS_PATH, probe: Sequence[int] = ()
             ) -> tuple[list[NodeReport], list[Finding]]:
    """One bus of the layout: its nodes' reports (layout nodes first, then other nodes
    heard, or answering 0x1000 among the `probe` ids) and the F/T sensor's findings if it
    lives here."""
    heard = listen(bus, listen_s)
    reports: list[NodeReport] = []
    network = open_setup(bus)
    try:
        for nid, joint in zip(cfg.node_ids, cfg.joints, strict=True):
            rep = NodeReport(cfg.name, nid, joint, list(heard.get(nid, [])))
            node = add_remote_node(network, nid, eds_path, sdo_timeout_s)
            _scan_drive(node, rep, cfg, scaling[nid], consumer_ms, sdo_timeout_s)
            reports.append(rep)
        for nid in sorted((set(heard) | set(probe)) - set(cfg.node_ids)):
            rep = NodeReport(cfg.name, nid, None, list(heard.get(nid, [])))
            node = add_remote_node(network, nid, eds_path, sdo_timeout_s)
            try:
                ident = [int.from_bytes(sdo_upload(node, i, s)[:4], "little")
                         for i, s in ((0x1000, 0), (0x1018, 1))] + [_optional(node, 0x1018, 2) or 0]
                rep.heard.append("SDO")
                rep.identity = (f"device type 0x{ident[0]:08X}, vendor 0x{ident[1]:08X}, "
                                f"product 0x{ident[2]:08X}")
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
                if nid not in heard:
                    continue  # a probed id nobody answers: no such node
            rep.findings.append(Finding(
                nid, "warn", "not_in_layout", f"node {nid} is on bus {cfg.name} but not in the "
                "layout: hil control leaves it alone (its heartbeat shares the bus time)"))
            reports.append(rep)
    finally:
        close_setup(network)
    ft = _scan_ft(bus, cfg, sdo_timeout_s) if cfg.ft_sensor is not None else []
    return reports, ft


_MARK = {"ok": "accept", "change": "change", "warn": "warn", "refuse": "REFUSE"}


def format_report(rep: ScanReport) -> str:
    """The text `hil scan` prints: per node what was heard, identity, one line per finding."""
    out: list[str] = []
    for n in rep.nodes:
        where = f"joint {n.joint + 1}" if n.joint is not None else "not in the layout"
        heard = ", ".join(n.heard) if n.heard else "nothing heard"
        out.append(f"{n.bus} node {n.node_id} ({where}): {heard}")
        if n.identity:
            out.append(f"  {n.identity}")
        out += [f"  {_MARK[f.level]:7s} {f.message}" for f in n.findings]
    out += [f"F/T {_MARK[f.level]:7s} {f.message}" for f in rep.ft]
    verdict = ("hil control would REFUSE this bus set-up (see REFUSE above)" if rep.refused else
               "hil control would accept these devices (after the changes listed)")
    out.append(verdict)
    return "\n".join(out)
