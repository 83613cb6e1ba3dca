"""Benchmark: the controller process alone, against an instant responder (what real drives see).

Real CiA 402 drives with synchronous PDOs answer a SYNC at once with the values they sampled
at it; their answer time does not depend on any physics. The emulated plant has work to do on
each SYNC (drive emulation, sensor models, FMU step), which is in the round trip even with
plant.timing = at_sync. This benchmark replaces the plant by an instant responder: a process
on the bus that answers each SYNC at once with feedback frames precomputed before the run,
so what is measured is the controller process (its wake-up, receive, decode, law, safety,
encode, send and recording) and the transport, which is what a user who swaps in real drives
gets.

The responder is the real PlantNode for everything but the cyclic answer: boot-up, SDO
configuration, NMT and the CiA 402 enable sequence run through its emulated drives, so the
controller sets up exactly as against the plant. From control cycle 1 on, a SYNC (on the
CAN FD layout: the command frame that is the SYNC) is answered with the frames of cycle k
from a table built when every drive reached OPERATION ENABLED: the drives' own TPDOs and
the F/T sensor's frames, encoded from the in-process closed loop's trajectory of the same
scenario and period (forward, then backward, so it can repeat without a position jump),
with the F/T sample counter advanced per SYNC as the sensor does. Nothing else happens on
the cyclic path: no latch, no FMU, no recording.

Cases: real time at 1 kHz (the rig's period) and 5 kHz (0.2 ms, the paper's servo period),
controller SCHED_FIFO 80 on CPU 0, responder on CPU 1, PM QoS 0 us where permitted, Zenoh
on tcp/127.0.0.1 (multicast scouting and gossip off: hil.transport.zenoh_config). Reported:
overruns, cycles with late feedback, SYNC -> feedback complete percentiles and wake-up
jitter, from the controller's own MCAP. Full mode runs 60 s per case, quick mode 3 s.

    python bench/bench_responder.py [--quick]        # or: hil bench responder
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
for _p in (str(REPO), str(REPO / "bench")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import can  # noqa: E402

from hil.benchreport import BenchReport, BenchRow, LatencyStats  # noqa: E402
from hil.plant.node import PlantNode  # noqa: E402

SCENARIO = "plane_4_1"
LAYOUT = "canfd_1bus"
# Half the table's cycles (the trajectory forward; then the same backward).
HALF_CYCLES = 1000


def feedback_table(period_s: float, half: int = HALF_CYCLES) -> dict[str, np.ndarray]:
    """Wire values per cycle, 2 * `half` cycles: the closed loop's trajectory (plant timing
    at_sync), forward then backward with velocities negated (no position jump on repeat)."""
    from hil.apps._simulate import run_one
    from hil.model import load_arm
    from hil.scenario import load_scenario
    from hil.sensors import SensorSuite

    sc = load_scenario(SCENARIO, [("scenario.period_s", repr(period_s)),
                                  ("scenario.duration_s", repr(half * period_s))])
    tr = run_one(sc, "iftc")
    n = min(half, tr.q_rad.shape[0])
    sensors = SensorSuite.from_config(sc.sensors, load_arm())
    pos = sensors.encoder.encode_position(tr.q_rad[:n])
    vel = sensors.encoder.encode_velocity(tr.dq_rad_s[:n])
    ta = np.vstack([np.zeros((1, 6)), sensors.torque.encode(tr.tau_applied_nm[:n - 1])]).astype(np.int64)
    cpu = np.array([sc.sensors.ft.counts_per_n] * 3 + [sc.sensors.ft.counts_per_nm] * 3)
    ft = np.rint(tr.wrench_S_meas[:n] * cpu).astype(np.int64)
    return {"position": np.concatenate([pos, pos[::-1]]), "velocity": np.concatenate([vel, -vel[::-1]]),
            "torque": np.concatenate([ta, ta[::-1]]), "ft": np.concatenate([ft, ft[::-1]])}


class InstantResponder(PlantNode):
    """A PlantNode that, from control cycle 1 on, answers every SYNC at once with the
    precomputed frames of that cycle (see the module docstring)."""

    def __init__(self, *args: Any, table: dict[str, np.ndarray], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.table = table
        self.answers: dict[str, list[list[can.Message]]] | None = None
        self.answered = 0  # SYNCs answered from the table
        self._next: dict[str, int] = {}
        self._ft_b_id = self.ft.config.base_id + 6
        self._ft_counter = 0
        self._table_frames: dict[str, list[list[can.Message]]] = {}
        self._ft_ids = set(self.ft.config.frame_ids)
        self._ft_pending: list[can.Message] = []  # a polled sensor's answer, until its request
        self._build_answers()

    def _build_answers(self) -> None:
        """Every cycle's frames, per bus, built before the run by the drives' and the
        sensor's own encoders: copies of this node's drives put in NMT OPERATIONAL, CiA 402
        OPERATION ENABLED, mode CST (what they report in the run), and a copy of the sensor."""
        from hil.fieldbus import pdo
        from hil.fieldbus.cia402 import State
        from hil.fieldbus.drive import MODE_CST, EmulatedDrive, JointSample
        from hil.fieldbus.ftsensor import FtSensorEmulator

        drives = []
        for d in self.drives:
            twin = EmulatedDrive(d.config)
            twin.nmt_state = pdo.HB_OPERATIONAL
            twin.sm.state = State.OPERATION_ENABLED
            twin.mode = MODE_CST
            drives.append(twin)
        ft = FtSensorEmulator(self.ft.config)
        t = self.table
        n = t["position"].shape[0]
        answers: dict[str, list[list[can.Message]]] = {name: [] for name in self.hosts}
        for i in range(n):
            per_bus: dict[str, list[can.Message]] = {name: [] for name in self.hosts}
            for j, d in enumerate(drives):
                per_bus[self.joint_bus[j]] += d.sample(JointSample(
                    int(t["position"][i, j]), int(t["velocity"][i, j]), int(t["torque"][i, j])))
            # Both F/T frames of the row, for either model: a polled sensor's are held
            # back until the controller's request (handle_frame), a streaming one's go with SYNC.
            per_bus[self.ft_bus] += ft.sample([int(c) for c in t["ft"][i]], anticipate_request=True)
            for name, frames in per_bus.items():
                answers[name].append(frames)
        self._table_frames = answers

    def _on_sync_all(self) -> None:
        super()._on_sync_all()
        if self.answers is None and self.k == 0:
            # Control cycle 0 answered by the emulated drives; from SYNC 1 on, the table.
            self._ft_counter = self.ft.counter
            self._next = {name: 1 % len(rows) for name, rows in self._table_frames.items()}
            self.answers = self._table_frames

    def handle_frame(self, bus_name: str, msg: can.Message) -> str | None:
        answers = self.answers
        if self._ft_pending and bus_name == self.ft_bus and self.ft.is_request(msg):
            # The polled sensor's answer to this cycle's request: the table's F/T frames
            # (cycle 0's request, before the table takes over, the emulated sensor answers).
            self.buses.send_all(bus_name, self._ft_pending)
            self._ft_pending = []
            return None
        if answers is not None and not msg.is_extended_id and self.hosts[bus_name].is_sync(msg):
            table = answers[bus_name]
            i = self._next[bus_name]
            frames = table[i]
            if bus_name == self.ft_bus:
                # The sensor's sample counter tags the SYNC it answers (u16 big-endian, bytes 6-7).
                self._ft_counter = (self._ft_counter + 1) & 0xFFFF
                for m in frames:
                    if m.arbitration_id == self._ft_b_id:
                        m.data[6:8] = self._ft_counter.to_bytes(2, "big")
            if bus_name == self.ft_bus and self.ft.config.polled:
                self._ft_pending = [m for m in frames if m.arbitration_id in self._ft_ids]
                frames = [m for m in frames if m.arbitration_id not in self._ft_ids]
            self.buses.send_all(bus_name, frames)
            self._next[bus_name] = (i + 1) % len(table)
            self.answered += 1
            self.syncs += 1
            self._last_sync_s = time.monotonic()  # the serve loop's idle timeout
            return None
        return super().handle_frame(bus_name, msg)


class _HeldPlant:
    """The plant the responder's set-up phase samples: the scenario's start state, held."""

    def __init__(self, q0: np.ndarray) -> None:
        from hil.plant.fmu import PlantOutputs

        z3, z6 = np.zeros(3), np.zeros(6)
        self._y = PlantOutputs(t_s=0.0, q_rad=q0, dq_rad_s=z6, ddq_rad_s2=z6, tau_applied_nm=z6,
                               wrench_W=z6, wrench_S=z6, p_WE=z3, quat_WE=np.array([1.0, 0, 0, 0]),
                               v_WE=z3, penetration_m=0.0, energy_kinetic_j=0.0, energy_potential_j=0.0)

    def set_environment(self, surface_pos_m: float, surface_vel_m_s: float,
                        stiffness_n_m: float, damping_n_s_m: float) -> None:
        pass

    def step(self, tau_nm: np.ndarray, dt_s: float) -> object:
        return self._y

    def outputs(self) -> object:
        return self._y


def layout_for(rate_hz: int, folder: Path) -> str:
    """The layout of a case: canfd_1bus at 1 kHz; above, the same frames on a hypothetical
    CAN FD bus fast enough for the period (8 / 20 Mbit/s: at 1 / 5 Mbit/s the cycle's frames
    take 747 us, so no CAN bus carries six drives at 0.2 ms; the transport here is Zenoh)."""
    if rate_hz <= 1000:
        return LAYOUT
    from hil.fieldbus.layout import LAYOUT_DIR

    text = (LAYOUT_DIR / f"{LAYOUT}.toml").read_text()
    text = text.replace('name = "canfd_1bus"', f'name = "canfd_1bus_{rate_hz}hz"')
    text = text.replace("period_us = 1000", f"period_us = {round(1e6 / rate_hz)}")
    text = text.replace("nominal_bitrate = 1000000", "nominal_bitrate = 8000000")
    text = text.replace("data_bitrate = 5000000", "data_bitrate = 20000000")
    path = folder / f"canfd_1bus_{rate_hz}hz.toml"
    path.write_text(text)
    return str(path)


def make_responder(buses: Any, period_s: float, table: dict[str, np.ndarray],
                   layout: str = LAYOUT) -> InstantResponder:
    from hil.fieldbus.layout import load_layout
    from hil.model import load_arm
    from hil.scenario import load_scenario
    from hil.sensors import SensorSuite

    sc = load_scenario(SCENARIO, [("scenario.period_s", repr(period_s))])
    sensors = SensorSuite.from_config(sc.sensors, load_arm())
    return InstantResponder(sc, load_layout(layout), buses, _HeldPlant(np.array(sc.start.q_rad)), sensors,
                            table=table)


def _responder_main(a: argparse.Namespace) -> int:
    """Child process: the responder on Zenoh until the controller NMT-stops it."""
    from hil.apps._common import hold_pm_qos
    from hil.fieldbus.layout import load_layout
    from hil.transport.buses import TransportConfig, open_layout_buses
    from hil.transport.busset import BusSet

    if a.cpu is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {a.cpu})
    if a.pm_qos:
        # PM QoS needs root; the report says whether it was applied.
        with contextlib.suppress(Exception):
            hold_pm_qos(0)
    with np.load(a.table) as z:
        table = {k: z[k] for k in z.files}
    tc = TransportConfig(kind="zenoh", zenoh_endpoint=a.endpoint, key_prefix=a.key_prefix)
    raw, release = open_layout_buses(load_layout(a.layout), tc, "plant")
    buses = BusSet(raw)
    if a.fifo:
        # The loop thread only (the transport's threads exist and keep their policy, as in
        # `hil control`): real drives answer in hardware, so the responder must not wait
        # behind other processes.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.fifo))
    try:
        node = make_responder(buses, a.period, table, a.layout)
        print("READY", flush=True)
        result = node.run(idle_timeout_s=30.0)
        print(json.dumps({"answered": node.answered, "syncs": result.syncs, "reason": result.reason}), flush=True)
    finally:
        buses.close()
        release()
    return 0


def _case(tmp: Path, rate_hz: int, seconds: float, pm_qos: bool) -> dict[str, Any]:
    """One real-time run of `hil control` against the responder; the controller's summary and
    its MCAP's cycle statistics."""
    from bench_hil import _cycle_stats

    from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint

    period_s = 1.0 / rate_hz
    table_path = tmp / f"table_{rate_hz}.npz"
    np.savez(table_path, **feedback_table(period_s))  # type: ignore[arg-type]
    endpoint = tcp_endpoint(free_tcp_port())
    prefix = f"hil/can/responder{os.getpid()}_{rate_hz}"
    out = tmp / f"ctrl_{rate_hz}"
    out.mkdir()
    layout = layout_for(rate_hz, tmp)
    resp = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--role", "responder",
                             "--endpoint", endpoint, "--key-prefix", prefix, "--period", repr(period_s),
                             "--table", str(table_path), "--cpu", "1", "--layout", layout, "--fifo", "70"] + (["--pm-qos"] if pm_qos else []),
                            stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert resp.stdout is not None
        line = resp.stdout.readline()
        if line.strip() != "READY":
            raise RuntimeError(f"responder did not start: {line!r}")
        argv = [sys.executable, "-m", "hil.cli", "control", SCENARIO,
                "--set", f"scenario.period_s={period_s!r}", "--set", f"scenario.duration_s={seconds!r}",
                "--layout", layout, "--transport", "zenoh", "--endpoint", endpoint, "--key-prefix", prefix,
                "--mode", "realtime", "--fifo", "80", "--cpu", "0",
                # 20 ms without feedback ends the run at either rate (late cycles are counted).
                "--watchdog-cycles", str(max(20, rate_hz // 50)),
                "--record", str(out / "controller.mcap"), "--summary-json", str(out / "summary.json")]
        if pm_qos:
            argv += ["--cpu-dma-latency-us", "0"]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}
        ctrl = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, env=env, timeout=seconds * 4 + 180)
        rest = resp.communicate(timeout=60)[0]
    finally:
        if resp.poll() is None:
            resp.kill()
            resp.wait()
    summary_path = out / "summary.json"
    if not summary_path.is_file():
        raise RuntimeError(f"hil control at {rate_hz} Hz wrote no summary (exit {ctrl.returncode}): "
                           f"{ctrl.stderr.strip()[-600:]}")
    s = json.loads(summary_path.read_text())
    rtt: LatencyStats | None = None
    jit: LatencyStats | None = None
    with contextlib.suppress(ValueError):  # fewer than two cycles: no percentiles to take
        rtt, jit = _cycle_stats(out / "controller.mcap")
    answered = json.loads(rest.strip().splitlines()[-1]) if rest.strip() else {}
    return {"summary": s, "rtt": rtt, "jitter": jit, "responder": answered, "returncode": ctrl.returncode}


def run(quick: bool = False) -> BenchReport:
    seconds = 3.0 if quick else 60.0
    pm_qos = os.geteuid() == 0
    rows: list[BenchRow] = []
    notes: list[str] = []
    table = ["| case | cycles | overruns [%] | late feedback [%] | SYNC->feedback median / p99 / p99.9 / max [us] "
             "| wake-up jitter p99 / max [us] |", "|---|---|---|---|---|---|"]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_responder_") as tmp:
        for rate, goal in ((1000, 0.1), (5000, 1.0)):
            r = _case(Path(tmp), rate, seconds, pm_qos)
            s, rtt, jit = r["summary"], r["rtt"], r["jitter"]
            if rtt is None or jit is None:
                rows.append(BenchRow(f"controller vs instant responder, {rate} Hz real time: overruns",
                                     float("nan"), "% of cycles", goal=f"< {goal:g}", met=False))
                notes.append(f"{rate} Hz: no cycles to measure: {s.get('outcome')}: {s.get('reason')}")
                continue
            cycles = int(s.get("cycles", 0))
            over = 100.0 * int(s.get("overruns", 0)) / max(cycles, 1)
            late = 100.0 * int(s.get("missing_feedback_cycles", 0)) / max(cycles, 1)
            rows.append(BenchRow(f"controller vs instant responder, {rate} Hz real time, {seconds:g} s: overruns",
                                 over, "% of cycles", goal=f"< {goal:g}", met=over < goal and s.get("outcome") == "completed"))
            rows.append(BenchRow(f"controller vs instant responder, {rate} Hz: SYNC -> feedback complete, p99",
                                 rtt.p99_us, "us"))
            table.append(f"| {rate} Hz | {cycles} | {over:.3f} | {late:.3f} | {rtt.median_us:.0f} / {rtt.p99_us:.0f} / "
                         f"{rtt.p999_us:.0f} / {rtt.max_us:.0f} | {jit.p99_us:.1f} / {jit.max_us:.0f} |")
            if s.get("outcome") != "completed":
                notes.append(f"{rate} Hz: the run ended early: {s.get('outcome')}: {s.get('reason')}")
            notes.append(f"{rate} Hz: responder answered {r['responder'].get('answered', '?')} SYNCs from its table "
                         f"({r['responder'].get('reason', '?')})")
    notes.append("5 kHz: canfd_1bus's frames on a hypothetical 8 / 20 Mbit/s CAN FD bus (at 1 / 5 Mbit/s a "
                 "cycle's frames take 747 us, so no CAN bus carries six drives at 0.2 ms; the transport is Zenoh)")
    notes.append(f"controller: `hil control` SCHED_FIFO 80 on CPU 0, recording on; responder SCHED_FIFO 70 on CPU 1; "
                 f"PM QoS 0 us {'held by both' if pm_qos else 'not applied (needs root)'}; Zenoh tcp/127.0.0.1")
    notes.append(f"benchmark wall time {time.perf_counter() - t0:.0f} s" + (" (quick mode)" if quick else ""))
    return BenchReport("Controller alone: against an instant responder (real drives' timing)", tuple(rows),
                       tuple(notes), ("\n".join(table),))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--role", choices=["bench", "responder"], default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--key-prefix", help=argparse.SUPPRESS)
    ap.add_argument("--period", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--table", help=argparse.SUPPRESS)
    ap.add_argument("--cpu", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--pm-qos", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--layout", default=LAYOUT, help=argparse.SUPPRESS)
    ap.add_argument("--fifo", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "responder":
        sys.exit(_responder_main(a))
    print(run(a.quick).to_markdown())
