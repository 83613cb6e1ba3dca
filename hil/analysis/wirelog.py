"""Per-SYNC wire values of a recording: what was commanded and fed back in each cycle.

Works on the recording of either process (and on one from real hardware): the frames of
each bus, both directions, are merged in time order and cut at every SYNC (or the CAN FD
command frame, which is also the SYNC). The command of group s is the RPDO (or FD slot)
each drive latched at SYNC s; its feedback is the TPDOs and F/T frames that followed SYNC s.
Control cycle 0 is the first group whose feedback shows every drive OPERATION ENABLED
(`hil.control.node`), so `control_view` lines the groups up with the closed loop's
cycles: feedback k = group k0 + k, command u_k = group k0 + k + 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.errors import FrameError, RecordingError
from hil.fieldbus import pdo
from hil.fieldbus.cia402 import CW_ENABLE_OPERATION, State, state_from_statusword
from hil.fieldbus.ftsensor import decode_ft_a, decode_ft_b
from hil.fieldbus.layout import Layout
from hil.recording.reader import Recording


@dataclass(frozen=True)
class WireCycles:
    """Arrays indexed [group, joint]; every value as it was on the wire (integers)."""

    cmd_controlword: np.ndarray  # (G, 6) controlword latched at SYNC s
    cmd_torque_permille: np.ndarray  # (G, 6) 0x6071 latched at SYNC s
    statusword: np.ndarray  # (G, 6)
    position_counts: np.ndarray  # (G, 6)
    velocity_counts_s: np.ndarray  # (G, 6)
    torque_actual_permille: np.ndarray  # (G, 6)
    ft_counts: np.ndarray  # (G, 6) fx fy fz tx ty tz
    feedback_complete: np.ndarray  # (G,) bool: every TPDO and both F/T frames seen
    sync_mono_ns: np.ndarray  # (G,) monotonic time of the SYNC in the recording process
    undecodable: int  # frames of known IDs that failed to decode (counted, skipped)

    @property
    def n_groups(self) -> int:
        return int(self.sync_mono_ns.shape[0])


@dataclass(frozen=True)
class ControlView:
    """Groups aligned with control cycles 0..N-1."""

    first_group: int
    cmd_torque_permille: np.ndarray  # (N, 6) u_k as sent after feedback k
    position_counts: np.ndarray  # (N, 6) feedback k
    velocity_counts_s: np.ndarray
    torque_actual_permille: np.ndarray
    ft_counts: np.ndarray
    statusword: np.ndarray
    feedback_complete: np.ndarray  # (N,) bool: every TPDO and both F/T frames after SYNC k0 + k

    @property
    def n_cycles(self) -> int:
        return int(self.position_counts.shape[0])


# long function: one pass over the recorded frames, per-cycle state in locals (large files).
def wire_cycles(rec: Recording, layout: Layout, process: str | None = None) -> WireCycles:
    """Decode every bus of `layout` from `rec` into per-SYNC groups (see module docstring)."""
    per_bus: list[dict[str, np.ndarray]] = []
    undecodable = 0
    ft_bus = layout.ft_bus()
    for b in layout.buses:
        frames = sorted(rec.iter_frames(bus=b.name, process=process), key=lambda f: f.mono_ns)
        if not frames:
            raise RecordingError(f"recording has no frames of bus {b.name} "
                                 f"(process {process or 'any'}): wrong layout?")
        slots = {nid: i for i, nid in enumerate(b.node_ids)}
        n = len(b.node_ids)
        rows: list[dict[str, list[int] | int | bool]] = []
        pending_cw = [0] * n
        pending_tq = [0] * n
        cur: dict[str, list[int] | int | bool] | None = None
        seen: set[int] = set()
        expected = n * (2 if (b.velocity_tpdo and not b.fd_packed) else 1) + (2 if b is ft_bus else 0)
        for f in frames:
            m = f.msg
            cid = m.arbitration_id
            if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
                continue
            try:
                is_sync = (cid == b.fd_command_id) if b.fd_packed else (cid == pdo.SYNC_ID)
                if is_sync:
                    if b.fd_packed:
                        for i, (cw, tq) in enumerate(pdo.decode_fd_command(m, n, b.fd_command_id)):
                            pending_cw[i], pending_tq[i] = cw, tq
                    if cur is not None:
                        cur["complete"] = len(seen) >= expected
                    cur = {"cw": list(pending_cw), "tq": list(pending_tq), "sw": [0] * n,
                           "pos": [0] * n, "vel": [0] * n, "ta": [0] * n, "ft": [0] * 6,
                           "t": f.mono_ns, "complete": False}
                    rows.append(cur)
                    seen = set()
                    continue
                base, node = cid & 0x780, cid & 0x7F
                if base == pdo.RPDO1_BASE and node in slots:
                    _, cw, tq = pdo.decode_rpdo1(m)
                    pending_cw[slots[node]], pending_tq[slots[node]] = cw, tq
                    continue
                if cur is None:
                    continue
                if base == pdo.TPDO1_BASE and node in slots:
                    i = slots[node]
                    if b.fd_packed:
                        _, sw, pos, vel, ta = pdo.decode_fd_tpdo(m)
                        cur["vel"][i] = vel  # type: ignore[index]
                    else:
                        _, sw, pos, ta = pdo.decode_tpdo1(m)
                    cur["sw"][i], cur["pos"][i], cur["ta"][i] = sw, pos, ta  # type: ignore[index]
                    seen.add(cid)
                elif base == pdo.TPDO2_BASE and node in slots and b.velocity_tpdo:
                    _, vel, _err, _mode = pdo.decode_tpdo2(m)
                    cur["vel"][slots[node]] = vel  # type: ignore[index]
                    seen.add(cid)
                elif b is ft_bus and b.ft_sensor is not None:
                    a_id, b_id = b.ft_sensor.frame_ids
                    ft = cur["ft"]
                    if cid == a_id:
                        fx, tx, fy, ty = decode_ft_a(m, b.ft_sensor.base_id)
                        ft[0], ft[1], ft[3], ft[4] = fx, fy, tx, ty  # type: ignore[index]
                        seen.add(cid)
                    elif cid == b_id:
                        fz, tz, _st, _cnt = decode_ft_b(m, b.ft_sensor.base_id)
                        ft[2], ft[5] = fz, tz  # type: ignore[index]
                        seen.add(cid)
            except FrameError:
                undecodable += 1
        if cur is not None:
            cur["complete"] = len(seen) >= expected
        per_bus.append({
            "joints": np.asarray(b.joints),
            **{key: np.asarray([r[key] for r in rows], dtype=np.int64).reshape(len(rows), n)
               for key in ("cw", "tq", "sw", "pos", "vel", "ta")},
            "ft": np.asarray([r["ft"] for r in rows], dtype=np.int64).reshape(len(rows), 6),
            "t": np.asarray([r["t"] for r in rows], dtype=np.int64),
            "complete": np.asarray([r["complete"] for r in rows], dtype=bool),
            "has_ft": np.asarray(b is ft_bus),
        })
    g = min(len(p["t"]) for p in per_bus)
    out = {k: np.zeros((g, 6), np.int64) for k in ("cw", "tq", "sw", "pos", "vel", "ta", "ft")}
    complete = np.ones(g, dtype=bool)
    for p in per_bus:
        j = p["joints"]
        for key in ("cw", "tq", "sw", "pos", "vel", "ta"):
            out[key][:, j] = p[key][:g]
        if bool(p["has_ft"]):
            out["ft"] = p["ft"][:g]
        complete &= p["complete"][:g]
    return WireCycles(out["cw"], out["tq"], out["sw"], out["pos"], out["vel"], out["ta"], out["ft"],
                      complete, per_bus[0]["t"][:g], undecodable)


def control_view(wc: WireCycles) -> ControlView:
    """Align groups with control cycles: cycle 0 = first all-OPERATION-ENABLED feedback."""
    enabled = np.array([all(state_from_statusword(int(s)) == State.OPERATION_ENABLED for s in row)
                        for row in wc.statusword])
    idx = np.nonzero(enabled)[0]
    if idx.size == 0:
        raise RecordingError("no cycle in the recording has every drive OPERATION ENABLED")
    k0 = int(idx[0])
    # u_0, u_1, ... are the commands with every controlword ENABLE OPERATION after group k0;
    # the end-of-run disable (or a safe stop's quick stop) ends them.
    n = 0
    while k0 + 1 + n < wc.n_groups and np.all(wc.cmd_controlword[k0 + 1 + n] == CW_ENABLE_OPERATION):
        n += 1
    sl = slice(k0, k0 + n)
    return ControlView(k0, wc.cmd_torque_permille[k0 + 1:k0 + 1 + n], wc.position_counts[sl],
                       wc.velocity_counts_s[sl], wc.torque_actual_permille[sl], wc.ft_counts[sl],
                       wc.statusword[sl], wc.feedback_complete[sl])
