"""What the controller requires of a drive, as findings: one implementation for two users.

`hil control` (`hil.control.node.ControllerNode.configure`) applies the findings after the
SDO set-up: a "refuse" stops the start-up with its message (ConfigError, exit 2), a "warn"
is logged and recorded, and the run goes on. `hil scan` (`hil.fieldbus.scan`) prints the
same findings before anything is written, with "change" for what the set-up would write
(0x6072 from the scenario, a PDO remap, 0x6060 = 10). Each check takes what the drive
reported (`DriveInfo`, read by `hil.fieldbus.master.read_drive_info`) and the scenario's
numbers, never a bus, so both callers run exactly the same test.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from hil.fieldbus.master import NO_CONSUMER_HEARTBEAT, DriveInfo
from hil.sensors import SensorSuite

Level = Literal["ok", "change", "warn", "refuse"]


@dataclass(frozen=True)
class Finding:
    node_id: int
    level: Level
    kind: str
    message: str


@dataclass(frozen=True)
class JointScaling:
    """The scenario's view of one joint's drive (`hil.sensors.SensorSuite` gives it)."""

    joint: int  # 0-based
    rated_torque_mnm: int  # 0x6076 the scenario scales torques with
    max_torque_permille: int  # 0x6072 the scenario writes
    counts_per_joint_rev: float | None  # None: ideal encoder (lossless floats, no counts)


def torque_findings(info: DriveInfo, s: JointScaling, *, before_setup: bool) -> list[Finding]:
    """0x6076 must be the scenario's (read-only on most drives: checked, never written);
    0x6072 is written from the scenario, so before the set-up a difference is a change and
    after it a difference means the drive refused the write."""
    where = f"drive {info.node_id} (joint {s.joint + 1})"
    out: list[Finding] = []
    if info.rated_torque_mnm != s.rated_torque_mnm:
        out.append(Finding(info.node_id, "refuse", "rated_torque", (
            f"{where} reports 0x6076 rated torque {info.rated_torque_mnm} mN.m, the scenario "
            f"scales torques with {s.rated_torque_mnm} mN.m; set sensors.torque.rated_nm to "
            "the drive's value (and sensors.torque.side = \"motor\" for a drive behind a "
            "gearbox, the default: 0x6076 is the motor's torque)")))
    else:
        out.append(Finding(info.node_id, "ok", "rated_torque",
                           f"{where}: 0x6076 rated torque {info.rated_torque_mnm} mN.m as the scenario"))
    if info.max_torque_permille == s.max_torque_permille:
        out.append(Finding(info.node_id, "ok", "max_torque",
                           f"{where}: 0x6072 max torque {info.max_torque_permille} per-mille as the scenario"))
    elif before_setup:
        out.append(Finding(info.node_id, "change", "max_torque", (
            f"{where}: 0x6072 max torque {info.max_torque_permille} -> {s.max_torque_permille} "
            "per-mille (sensors.torque.max_permille, written at set-up)")))
    else:
        how = ("the drive refused the write" if not info.max_torque_written
               else "the drive took the write but reads back another value")
        out.append(Finding(info.node_id, "refuse", "max_torque", (
            f"{where}: 0x6072 max torque reads {info.max_torque_permille} per-mille, the "
            f"scenario's sensors.torque.max_permille is {s.max_torque_permille} ({how}); set "
            "sensors.torque.max_permille to the drive's value or make 0x6072 writable")))
    return out


def consumer_heartbeat_finding(info: DriveInfo, consumer_ms: int, *,
                               before_setup: bool) -> Finding:
    """0x1016 is needed when the controller asks for a consumer heartbeat (> 0 ms)."""
    if info.consumer_heartbeat is None:
        if consumer_ms > 0:
            return Finding(info.node_id, "refuse", "consumer_heartbeat",
                           f"node {info.node_id}: {NO_CONSUMER_HEARTBEAT}")
        return Finding(info.node_id, "warn", "consumer_heartbeat", (
            f"node {info.node_id}: no consumer heartbeat object 0x1016 (--consumer-heartbeat-ms "
            "0): the drive will not switch its torque off when the controller stops"))
    if consumer_ms > 0 and not before_setup:
        return Finding(info.node_id, "ok", "consumer_heartbeat", (
            f"node {info.node_id}: 0x1016:1 = 0x{info.consumer_heartbeat:08X}: consumes the "
            f"master's heartbeat, {consumer_ms} ms"))
    if consumer_ms > 0:
        return Finding(info.node_id, "change", "consumer_heartbeat", (
            f"node {info.node_id}: 0x1016:1 = 0x{info.consumer_heartbeat:08X} -> consumer of "
            f"the master's heartbeat, {consumer_ms} ms (--consumer-heartbeat-ms)"))
    # The user chose --consumer-heartbeat-ms 0 (or --heartbeat-ms 0) for a drive that could.
    return Finding(info.node_id, "ok", "consumer_heartbeat", (
        f"node {info.node_id}: 0x1016 left as it is (--consumer-heartbeat-ms 0)"))


def scaling_findings(info: DriveInfo, s: JointScaling) -> list[Finding]:
    """Polarity 0x607E, position units (factor group) and velocity units (0x6096)."""
    where = f"drive {info.node_id} (joint {s.joint + 1})"
    nid = info.node_id
    if info.polarity:
        # CiA 402 0x607E inverts position (bit 7) and velocity (bit 6), on some drives the
        # torque too; the scenario's directions come from the URDF's gear signs instead,
        # and a sign read wrong closes the position loop with positive feedback.
        return [Finding(nid, "refuse", "polarity", (
            f"{where} has polarity 0x607E = 0x{info.polarity:02X} (bit 7: position inverted, "
            "bit 6: velocity inverted); set it to 0 on the drive and state the direction by "
            "the sign of the joint's gear ratio in the URDF"))]
    want = s.counts_per_joint_rev
    if want is None:
        return [Finding(nid, "ok", "position_scale",
                        f"{where}: ideal encoder (lossless floats on the wire): no counts to scale")]
    got = info.position_units_per_rev()
    if got is None:
        return [Finding(nid, "warn", "position_scale_unchecked", (
            f"{where} states no position scaling (no 0x6092 feed constant, no 0x608F encoder "
            f"resolution): the scenario's {want:.9g} counts per joint revolution are trusted "
            "unchecked"))]
    have, source = got
    # Half a count per joint revolution: a drive that rounds 8206562.0992 (a 17-bit
    # encoder behind a 62.6111 gear) to an integer feed constant still passes.
    if abs(have - want) > 0.5:
        return [Finding(nid, "refuse", "position_scale", (
            f"{where} has {have:.9g} position units per joint revolution ({source}), the "
            f"scenario decodes positions with {want:.9g} counts per joint revolution; set "
            "sensors.encoder.counts_per_rev / side to the drive's encoder, or its factor "
            "group (0x608F, 0x6091, 0x6092 or 0x6093) to the scenario's"))]
    out = [Finding(nid, "ok", "position_scale",
                   f"{where}: {have:.9g} position units per joint revolution ({source})")]
    # 0x606C is decoded in position units per second: the velocity factor 0x6096 must then
    # be the position factor (both turn user units into increments), or velocities (the
    # inner loop's damping and the TDE) would be off by the ratio of the two.
    vf = info.velocity_factor
    inc = info.increments_per_rev()
    if vf is None or inc is None or not vf[1]:
        out.append(Finding(nid, "warn", "velocity_units_unchecked", (
            f"{where}: velocity units not stated (no 0x6096 velocity factor, or no 0x608F to "
            "compare it with): 0x606C is read as position units per second, unchecked")))
        return out
    want_f = inc[0] / have  # increments per position unit
    have_f = vf[0] / vf[1]
    if abs(have_f - want_f) > 1e-6 * want_f:
        out.append(Finding(nid, "refuse", "velocity_units", (
            f"{where} has velocity factor 0x6096 = {vf[0]} / {vf[1]} = {have_f:.9g} increments "
            f"per velocity unit, but {want_f:.9g} increments per position unit, so 0x606C is "
            "not in position units per second as the controller decodes it; set 0x6096 to "
            "the position factor (encoder resolution x gear ratio / feed constant)")))
    else:
        out.append(Finding(nid, "ok", "velocity_units", (
            f"{where}: 0x6096 velocity factor {vf[0]} / {vf[1]} = the position factor: 0x606C "
            "in position units per second")))
    return out


def drive_findings(info: DriveInfo, s: JointScaling, *, consumer_ms: int,
                   before_setup: bool) -> list[Finding]:
    """Every check of one drive, in the order `hil scan` prints them."""
    return [*torque_findings(info, s, before_setup=before_setup),
            consumer_heartbeat_finding(info, consumer_ms, before_setup=before_setup),
            *scaling_findings(info, s)]


def joint_scaling(sensors: SensorSuite, j: int) -> JointScaling:
    """Joint `j`'s drive as the scenario's sensor models see it."""
    enc = sensors.encoder
    return JointScaling(j, round(sensors.torque.rated_nm[j] * 1000.0),
                        int(sensors.torque.max_permille[j]),
                        None if enc.ideal else enc.counts_per_joint_rev(j))
