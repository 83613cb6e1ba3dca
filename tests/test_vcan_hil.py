"""The two-process HIL over real SocketCAN (vcan) inside the qemu VM, cross-checked by can-utils.

Run by `python tools/vcan_vm.py pytest` (marker `vcan`; the host suite deselects it). Each
module-scoped fixture runs one lock-step HIL scenario as two processes (`hil plant` and
`hil control`, as `hil run` starts them) while can-utils' `candump -L` (and for the
classical layout `canbusload`) listen on the same vcan interfaces. The tests then check:

- canfd_1bus over vcan0 is bit-for-bit the in-process closed loop (`hil.apps._simulate.run_one`):
  every torque command and every joint position count (determinism over vcan);
- its frames are CAN FD with bit-rate switch (24-byte command, 12-byte TPDOs);
- classical_3bus over vcan0..vcan2 equals the same layout over Zenoh in the same VM;
- candump's log equals, frame for frame and in order, what the project recorded in MCAP
  and exports with `hil export --to x.log`;
- `cantools decode` with the project's DBC gives the same positions / F/T counts as the
  MCAP's decoded channels, and the same torque commands as `hil.analysis.wirelog`;
- canbusload (worst-case stuffing, the project's formula) counts the same frames and bits
  as the project, and its load per control cycle is the layout's figure within 3 %.

The plant gets `--fmu build/fmu/Puma560Contact.fmu`: inside the VM the checkout is
read-only and `plant_fmu.build.ensure_built` (which `hil run` would use) opens its lock
file for writing. The FMU must be built on the host first (`tools/run test` does).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import can
import numpy as np
import pytest

if TYPE_CHECKING:
    from hil.analysis.wirelog import ControlView
    from hil.scenario import Scenario
    from hil.sim.closed_loop import Trace

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parent.parent
FMU = REPO / "build" / "fmu" / "Puma560Contact.fmu"
SCENARIO = "plane_4_1"
# Simulated time per run: the guest CPU is emulated (tens of cycles per wall second);
# 0.2 s = 200 control cycles after the enable sequence.
DURATION_S = 0.2
# at_sync named here: plane_4_1 ships with after_step (its paper result needs zero delay),
# and the vcan runs cover the real drives' timing; AFTER_STEP (later, so it wins) the other.
OVERRIDES = (f"scenario.duration_s={DURATION_S}", 'plant.timing="at_sync"')
RUN_TIMEOUT_S = 420.0  # one two-process run, both processes' start-up included
TOOL_TIMEOUT_S = 60.0
MARK_ID = 0x7FF  # sentinel proving candump listens; no project frame uses it
MARK_DATA = b"hilmark!"
LOAD_TOLERANCE = 0.03  # canbusload vs the layout's load per cycle, relative
# The master's heartbeat and the drives' consumer supervision (0x1016) run on the wall
# clock; in the emulated guest a lock-step cycle takes ~100 ms of wall time, so the default
# 50 ms / 500 ms would fault the drives (EMCY 0x8130). Kept on, with VM-sized times.
MASTER_HEARTBEAT = ("--heartbeat-ms", "1000", "--consumer-heartbeat-ms", "60000")
# SDO answers in the emulated VM: its speed varies from ~1 % to ~0.2 % of real time, and at
# the slow end one answer of the classical set-up came after the 2 s default (CI, 2026-12-16).
SDO_TIMEOUT = ("--sdo-timeout", "30")
# The plant's start-up (FMU, EDS, Pinocchio) took 38 s of wall time in the guest once
# (CI, 2026-12-16, later): the controller had given up on its boot-ups after the 30 s default.
BOOT_TIMEOUT = ("--boot-timeout", "240")


def _out_root() -> Path:
    root = Path(os.environ.get("HIL_VM_OUT") or tempfile.mkdtemp(prefix="vcan-hil-"))
    return root / "vcan_hil"


@pytest.fixture(autouse=True, scope="module")
def _require_vm() -> None:
    """Fail (never skip) outside a kernel with AF_CAN and the runner's vcan interfaces."""
    try:
        socket_ok = can.Bus(interface="socketcan", channel="vcan0", fd=True)
        socket_ok.shutdown()
    except (OSError, can.CanError, AttributeError) as exc:
        pytest.fail(f"no SocketCAN vcan0 here ({exc}): these tests run inside the VM: "
                    "`python tools/vcan_vm.py pytest`", pytrace=False)
    if not FMU.is_file():
        pytest.fail(f"{FMU} missing: build the FMU on the host first (`hil build-fmu` or "
                    "`tools/run test`); the VM's file system is read-only", pytrace=False)


# ----------------------------------------------------------------------------- processes


@dataclass(frozen=True)
class HilRun:
    out: Path
    layout: str
    transport: str
    channels: dict[str, str]  # layout bus -> interface (socketcan) or {}
    wall_s: float
    candump: Path | None  # candump -L log (the sentinel frames removed)
    canbusload: str | None  # canbusload's stdout


def _hil(*args: str) -> list[str]:
    return [sys.executable, "-m", "hil.cli", *args]


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10.0)


def _send_marks(ifaces: Sequence[str]) -> None:
    for iface in ifaces:
        bus = can.Bus(interface="socketcan", channel=iface)
        try:
            bus.send(can.Message(arbitration_id=MARK_ID, data=MARK_DATA, is_extended_id=False))
        finally:
            bus.shutdown()


def _wait_for(pred: object, what: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not seen within {timeout_s:.0f} s")
        time.sleep(0.1)


def run_hil(name: str, layout: str, transport: str, *, channels: dict[str, str] | None = None,
            capture: bool = False, busload: bool = False,
            overrides: Sequence[str] = OVERRIDES) -> HilRun:
    """One lock-step run as two processes (what `hil run` starts, plus `--fmu`)."""
    out = _out_root() / name
    out.mkdir(parents=True, exist_ok=True)
    channels = channels or {}
    ifaces = list(channels.values())
    common = [SCENARIO, *(x for o in overrides for x in ("--set", o)), "--layout", layout,
              "--transport", transport]
    if transport == "socketcan":
        common += ["--channels", ",".join(f"{b}={i}" for b, i in channels.items())]
    else:
        from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint

        common += ["--endpoint", tcp_endpoint(free_tcp_port()), "--key-prefix", f"hil/can/{name}"]
    tools: list[subprocess.Popen[bytes]] = []
    candump_log = out / "candump.log"
    busload_out = out / "canbusload.txt"
    try:
        if capture:
            fh = open(candump_log, "wb")  # noqa: SIM115 - closed with the process below
            tools.append(subprocess.Popen(["stdbuf", "-oL", "candump", "-L", *ifaces],
                                          stdout=fh, stderr=subprocess.STDOUT))
            fh.close()
        if capture:
            # Send one sentinel per interface until candump has logged all of them: then it
            # is listening and no frame of the run can be missed.
            def marks_seen() -> bool:
                text = candump_log.read_text(errors="replace")
                return all(f"{i} {MARK_ID:03X}#{MARK_DATA.hex().upper()}" in text for i in ifaces)
            deadline = time.monotonic() + TOOL_TIMEOUT_S
            while not marks_seen():
                assert time.monotonic() < deadline, "candump did not start listening"
                _send_marks(ifaces)
                time.sleep(0.5)
        if busload:
            # Started after the sentinels, so it counts the run's frames only.
            fh = open(busload_out, "wb")  # noqa: SIM115
            tools.append(subprocess.Popen(["canbusload", *(f"{i}@1000000" for i in ifaces)],
                                          stdin=subprocess.PIPE, stdout=fh,
                                          stderr=subprocess.STDOUT))
            fh.close()
            # canbusload prints a block every second; the first block means it is listening.
            _wait_for(lambda: "@1000000" in busload_out.read_text(errors="replace"),
                      "canbusload's first report", TOOL_TIMEOUT_S)
        t0 = time.monotonic()
        with open(out / "plant.log", "wb") as plog, open(out / "controller.log", "wb") as clog:
            plant = subprocess.Popen(_hil("plant", *common, "--fmu", str(FMU), "--idle-timeout", "120",
                                          "--record", str(out / "plant.mcap")),
                                     stdout=plog, stderr=subprocess.STDOUT)
            ctrl = subprocess.Popen(_hil("control", *common, "--controller", "iftc",
                                         "--mode", "lockstep", "--feedback-timeout", "60",
                                         *MASTER_HEARTBEAT, *SDO_TIMEOUT, *BOOT_TIMEOUT,
                                         "--summary-json", str(out / "summary.json"),
                                         "--record", str(out / "controller.mcap")),
                                    stdout=clog, stderr=subprocess.STDOUT)
            try:
                rc_c = ctrl.wait(timeout=RUN_TIMEOUT_S)
                if rc_c != 0:
                    plant.terminate()  # nobody will send it the NMT stop
                rc_p = plant.wait(timeout=60.0)
            finally:
                _stop(ctrl, signal.SIGTERM)
                _stop(plant, signal.SIGTERM)
        wall_s = time.monotonic() - t0
        assert (rc_c, rc_p) == (0, 0), (
            f"{name}: controller exit {ctrl.returncode}, plant exit {plant.returncode}\n"
            f"--- controller ---\n{(out / 'controller.log').read_text()[-3000:]}\n"
            f"--- plant ---\n{(out / 'plant.log').read_text()[-3000:]}")
        if busload:
            time.sleep(2.5)  # let canbusload print the block of the last busy second
    finally:
        for proc in reversed(tools):
            _stop(proc)
    if capture:
        kept = [ln for ln in candump_log.read_text().splitlines()
                if ln.strip() and f" {MARK_ID:03X}#" not in ln]
        candump_log.write_text("\n".join(kept) + "\n")
    return HilRun(out, layout, transport, channels, wall_s, candump_log if capture else None,
                  busload_out.read_text() if busload else None)


# ----------------------------------------------------------------------------- parsing

_LOG_LINE = re.compile(r"^\((?P<ts>[0-9.]+)\)\s+(?P<chan>\S+)\s+(?P<frame>\S+)(?:\s+(?P<dir>[RT]))?$")


def log_lines(path: Path) -> dict[str, list[tuple[str, str]]]:
    """candump -L log -> {channel: [(frame token, 'R' / 'T' / ''), ...]} in file order."""
    out: dict[str, list[tuple[str, str]]] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        m = _LOG_LINE.match(line.strip())
        assert m, f"{path}:{n}: not a candump -L line: {line!r}"
        out.setdefault(m["chan"], []).append((m["frame"], m["dir"] or ""))
    return out


def log_frames(path: Path) -> dict[str, list[str]]:
    """candump -L log -> {channel: ['ID#DATA' / 'ID##FDATA', ...]} in file order."""
    return {ch: [tok for tok, _ in lines] for ch, lines in log_lines(path).items()}


def parse_frame(token: str) -> can.Message:
    """'ID#DATA', 'ID#R' or 'ID##FDATA' (candump -L) -> Message (id, FD flags, data).

    F is the FD flags nibble: 1 = BRS, 2 = ESI, 4 = FDF. Kernels since 6.x set CANFD_FDF on
    every CAN FD frame, so candump 2020.11 writes `##5` where python-can's writer (and
    `hil export`) writes `##1`: the same frame, FD with bit-rate switch.
    """
    ident, _, rest = token.partition("#")
    fd = rest.startswith("#")
    flags = int(rest[1], 16) if fd else 0
    remote = not fd and rest[:1] in ("R", "r")
    data = b"" if remote else bytes.fromhex(rest[2:] if fd else rest)
    return can.Message(arbitration_id=int(ident, 16), is_extended_id=len(ident) == 8, is_fd=fd,
                       is_remote_frame=remote, bitrate_switch=bool(flags & 1),
                       error_state_indicator=bool(flags & 2), data=data, check=False)


def frame_key(token: str) -> tuple[int, bool, bool, bool, bool, bool, bytes]:
    """What identifies a frame on the wire: ID, ID format, RTR, FD, BRS, ESI, data."""
    m = parse_frame(token)
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd, m.bitrate_switch,
            m.error_state_indicator, bytes(m.data))


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def fd_run() -> HilRun:
    return run_hil("canfd_socketcan", "canfd_1bus", "socketcan", channels={"can0": "vcan0"},
                   capture=True)


@pytest.fixture(scope="module")
def classical_run() -> HilRun:
    return run_hil("classical3_socketcan", "classical_3bus", "socketcan",
                   channels={"can0": "vcan0", "can1": "vcan1", "can2": "vcan2"},
                   capture=True, busload=True)


@pytest.fixture(scope="module")
def classical_zenoh_run() -> HilRun:
    return run_hil("classical3_zenoh", "classical_3bus", "zenoh")


@pytest.fixture(scope="module")
def reference() -> Iterator[tuple[Scenario, Trace]]:
    """The in-process closed loop on the same FMU (no bus): the bit-exact reference."""
    from hil.apps._simulate import run_one
    from hil.scenario import load_scenario, parse_overrides

    sc = load_scenario(SCENARIO, parse_overrides(list(OVERRIDES)))
    with pytest.MonkeyPatch.context() as mp:
        # ensure_built writes its lock file; the checkout is read-only in the VM.
        mp.setattr("plant_fmu.build.ensure_built", lambda *a, **k: FMU)
        yield sc, run_one(sc, "iftc")


AFTER_STEP = 'plant.timing="after_step"'  # the paper's zero-delay timing


@pytest.fixture(scope="module")
def fd_after_step_run() -> HilRun:
    return run_hil("canfd_socketcan_after_step", "canfd_1bus", "socketcan", channels={"can0": "vcan0"},
                   overrides=(*OVERRIDES, AFTER_STEP))


@pytest.fixture(scope="module")
def after_step_reference() -> Iterator[tuple[Scenario, Trace]]:
    from hil.apps._simulate import run_one
    from hil.scenario import load_scenario, parse_overrides

    sc = load_scenario(SCENARIO, parse_overrides([*OVERRIDES, AFTER_STEP]))
    assert sc.plant.timing == "after_step"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("plant_fmu.build.ensure_built", lambda *a, **k: FMU)
        yield sc, run_one(sc, "iftc")


def _view(run: HilRun, process: str = "controller") -> ControlView:
    from hil.analysis.wirelog import control_view, wire_cycles
    from hil.fieldbus.layout import load_layout
    from hil.recording.reader import open_recording

    rec = open_recording(run.out / f"{process}.mcap")
    return control_view(wire_cycles(rec, load_layout(run.layout, check=False), process))


def _n_cycles() -> int:
    return round(DURATION_S / 1e-3)


# ----------------------------------------------------------------------------- tests


def test_canfd_1bus_over_vcan_is_the_closed_loop_bit_for_bit(fd_run: HilRun,
                                                               reference: tuple[Scenario, Trace]) -> None:
    from hil.model import load_arm
    from hil.sensors import SensorSuite

    sc, trace = reference
    n = _n_cycles()
    view = _view(fd_run)
    assert view.n_cycles == n, view.n_cycles
    tau_ref = np.asarray(trace.tau_cmd_wire)
    q_ref = SensorSuite.from_config(sc.sensors, load_arm()).encoder.encode_position(trace.q_rad)
    assert tau_ref.shape == (n, 6) and q_ref.shape == (n, 6)
    np.testing.assert_array_equal(view.cmd_torque_permille, tau_ref)
    np.testing.assert_array_equal(view.position_counts, q_ref)
    # A run that does nothing would also be "equal": the arm must move and push.
    assert np.abs(np.diff(q_ref, axis=0)).sum() > 100
    assert np.count_nonzero(tau_ref) > n
    # The plant's recording shows the same wire values (both ends saw one bus).
    pview = _view(fd_run, "plant")
    np.testing.assert_array_equal(pview.cmd_torque_permille, tau_ref)
    np.testing.assert_array_equal(pview.position_counts, q_ref)


def test_after_step_timing_over_vcan_is_the_closed_loop_bit_for_bit(
        fd_after_step_run: HilRun, after_step_reference: tuple[Scenario, Trace],
        reference: tuple[Scenario, Trace]) -> None:
    """Both plant timings are bit-exact over vcan (the default at_sync: the test above)."""
    from hil.model import load_arm
    from hil.sensors import SensorSuite

    sc, trace = after_step_reference
    n = _n_cycles()
    tau_ref = np.asarray(trace.tau_cmd_wire)
    assert np.any(tau_ref != np.asarray(reference[1].tau_cmd_wire))  # the timings differ
    q_ref = SensorSuite.from_config(sc.sensors, load_arm()).encoder.encode_position(trace.q_rad)
    for process in ("controller", "plant"):
        view = _view(fd_after_step_run, process)
        assert view.n_cycles == n, (process, view.n_cycles)
        np.testing.assert_array_equal(view.cmd_torque_permille, tau_ref, err_msg=process)
        np.testing.assert_array_equal(view.position_counts, q_ref, err_msg=process)


def test_canfd_frames_with_brs_on_vcan(fd_run: HilRun) -> None:
    from hil.recording.reader import open_recording

    rec = open_recording(fd_run.out / "controller.mcap")
    frames = [f.msg for f in rec.iter_frames(bus="can0")]
    fd = [m for m in frames if m.is_fd]
    n = _n_cycles()
    cmd = [m for m in fd if m.arbitration_id == 0x110]
    tpdo = [m for m in fd if 0x181 <= m.arbitration_id <= 0x186]
    assert len(cmd) >= n + 1 and len(tpdo) >= 6 * n, (len(cmd), len(tpdo))
    assert all(m.bitrate_switch and len(m.data) == 24 for m in cmd)
    assert all(m.bitrate_switch and len(m.data) == 12 for m in tpdo)
    # The F/T sensor stays classical CAN on the FD bus; so does CANopen management.
    ft = [m for m in frames if m.arbitration_id in (0x25, 0x26)]
    assert len(ft) >= 2 * n and not any(m.is_fd for m in ft)
    # candump (the kernel's view) saw FD frames with BRS, i.e. the flags crossed the socket.
    tokens = log_frames(fd_run.candump)["vcan0"]  # type: ignore[arg-type]
    dumped = [parse_frame(t) for t in tokens if t.startswith("110##")]
    assert len(dumped) == len(cmd) and all(m.bitrate_switch and len(m.data) == 24 for m in dumped)


def test_classical_3bus_over_vcan_equals_zenoh(classical_run: HilRun,
                                               classical_zenoh_run: HilRun) -> None:
    n = _n_cycles()
    v_can = _view(classical_run)
    v_zen = _view(classical_zenoh_run)
    assert v_can.n_cycles == v_zen.n_cycles == n
    for field in ("cmd_torque_permille", "position_counts", "torque_actual_permille",
                  "ft_counts", "statusword"):
        np.testing.assert_array_equal(getattr(v_can, field), getattr(v_zen, field), err_msg=field)
    assert np.abs(np.diff(v_can.position_counts, axis=0)).sum() > 100
    # Three buses really carried traffic, each its own drives' TPDOs.
    tokens = log_frames(classical_run.candump)  # type: ignore[arg-type]
    for iface, nodes in (("vcan0", (1, 2)), ("vcan1", (3, 4)), ("vcan2", (5, 6))):
        ids = {parse_frame(t).arbitration_id for t in tokens[iface]}
        assert {0x180 + i for i in nodes} <= ids and not {0x180 + i for i in range(1, 7)
                                                           if i not in nodes} & ids, iface


def _export(run: HilRun, process: str) -> dict[str, list[tuple[str, str]]]:
    dst = run.out / f"{process}_export.log"
    proc = subprocess.run(_hil("export", str(run.out / f"{process}.mcap"), "--to", str(dst)),
                          capture_output=True, text=True, timeout=TOOL_TIMEOUT_S * 3)
    assert proc.returncode == 0, proc.stderr
    return log_lines(dst)


@pytest.mark.parametrize("which", ["fd", "classical"])
def test_candump_log_equals_mcap_export(which: str, request: pytest.FixtureRequest) -> None:
    from hil.recording.reader import open_recording

    run: HilRun = request.getfixturevalue("fd_run" if which == "fd" else "classical_run")
    dumped = log_frames(run.candump)  # type: ignore[arg-type]
    for process in ("controller", "plant"):
        exported = _export(run, process)
        assert set(exported) == set(run.channels), (process, set(exported))
        for bus, iface in run.channels.items():
            a = [frame_key(t) for t in dumped[iface]]
            b = [frame_key(t) for t, _ in exported[bus]]
            where = f"{process} {bus}"
            # Which process sent a frame follows from its ID (CANopen: the master sends
            # NMT, SYNC, RPDOs, SDO requests; the drives TPDOs, heartbeats, SDO answers).
            tx_ids = {k[0] for k, (_, d) in zip(b, exported[bus], strict=True) if d == "T"}
            rx_ids = {k[0] for k, (_, d) in zip(b, exported[bus], strict=True) if d == "R"}
            assert tx_ids and rx_ids and not tx_ids & rx_ids, (where, tx_ids & rx_ids)
            # A process cannot record what crossed the bus before it opened its socket or
            # after it closed it: the plant misses the first NMT resets the master sends while
            # it starts, the master the last heartbeats after its NMT stop. Those, and only
            # those, are left out: frames of the other side before its first own frame or
            # after its last.
            own = [i for i, k in enumerate(a) if k[0] in tx_ids]
            missing = len(a) - len(b)
            assert missing >= 0, (where, len(a), len(b))
            want = sorted(b)
            lead = next((i for i in range(missing + 1)
                         if sorted(a[i:i + len(b)]) == want), None)
            assert lead is not None, f"{where}: candump and MCAP hold different frames"
            trail = len(a) - lead - len(b)
            assert lead <= own[0] and len(a) - trail > own[-1], (where, lead, trail, own[0], own[-1])
            assert all(k[0] in rx_ids for k in a[:lead] + a[len(a) - trail:]), where
            a = a[lead:lead + len(b)]
            assert len(a) > 3 * _n_cycles(), (where, len(a))
            # Each side's frames: exactly candump's order.
            for ids in (tx_ids, rx_ids):
                a_dir = [k for k in a if k[0] in ids]
                b_dir = [k for k in b if k[0] in ids]
                first = next((i for i, (x, y) in enumerate(zip(a_dir, b_dir, strict=True))
                              if x != y), None)
                assert first is None, (f"{where}: frame {first} of one direction differs: "
                                       f"{a_dir[first]} vs {b_dir[first]}")
            # Merged order: the export sorts by application wall time, stamped after send()
            # returns and when a frame is read, so a frame of the other side crossing the bus
            # in that window lands on the other side of it (docs/vcan_tests.md). The kernel's
            # order is in the MCAP too: every received frame carries SocketCAN's receive
            # stamp, the same skb time candump prints. Frame for frame, to the microsecond
            # (float seconds in python-can: +-1 us).
            ts = _candump_times_us(run.candump, iface)[lead:lead + len(b)]  # type: ignore[arg-type]
            rec = open_recording(run.out / f"{process}.mcap")
            rx = sorted((f for f in rec.iter_frames(bus=bus, direction="rx")),
                        key=lambda f: f.hw_ns or 0)
            kernel_rx = [(t, k) for t, k in zip(ts, a, strict=True) if k[0] in rx_ids]
            assert len(rx) == len(kernel_rx), (where, len(rx), len(kernel_rx))
            for f, (t_us, k) in zip(rx, kernel_rx, strict=True):
                assert f.hw_ns is not None and _msg_key(f.msg) == k, (where, f, k)
                assert abs(f.hw_ns // 1000 - t_us) <= 1, (where, f.hw_ns, t_us, k)


def _msg_key(m: can.Message) -> tuple[int, bool, bool, bool, bool, bool, bytes]:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd, m.bitrate_switch,
            m.error_state_indicator, bytes(m.data))


def _candump_times_us(path: Path, iface: str) -> list[int]:
    out = []
    for line in path.read_text().splitlines():
        m = _LOG_LINE.match(line.strip())
        if m and m["chan"] == iface:
            sec, _, frac = m["ts"].partition(".")
            out.append(int(sec) * 1_000_000 + int(frac.ljust(6, "0")[:6]))
    return out


def _cantools_decode(dbc: Path, log: Path) -> list[tuple[str, dict[str, int]]]:
    """`cantools decode --single-line` of a candump log: (message name, {signal: raw})."""
    cantools = Path(sys.executable).parent / "cantools"
    proc = subprocess.run([str(cantools), "decode", "--single-line", "--no-decode-choices", str(dbc)],
                          stdin=open(log), capture_output=True, text=True,  # noqa: SIM115
                          timeout=TOOL_TIMEOUT_S * 3)
    assert proc.returncode == 0, proc.stderr
    out: list[tuple[str, dict[str, int]]] = []
    for line in proc.stdout.splitlines():
        m = re.search(r"::\s+(\w+)\((.*)\)\s*$", line)
        if not m:
            continue  # frames the DBC does not describe (NMT, SDO, heartbeat) stay undecoded
        # "name: value unit, ..." (units from the DBC, e.g. "counts", "permille")
        sigs = {k: int(v) for k, v in re.findall(r"(\w+): (-?\d+)\b", m[2])}
        out.append((m[1], sigs))
    return out


def test_cantools_decode_matches_recorded_signals(fd_run: HilRun) -> None:
    from hil.model import load_arm
    from hil.recording.reader import open_recording
    from hil.scenario import load_scenario, parse_overrides
    from hil.sensors import SensorSuite

    dbc = REPO / "hil" / "data" / "canfd_1bus.dbc"
    decoded = _cantools_decode(dbc, fd_run.candump)  # type: ignore[arg-type]
    # Group by the FD command frame (it is also the SYNC), as hil.analysis.wirelog does.
    groups: list[dict[str, dict[str, int]]] = []
    for name, sigs in decoded:
        if name == "FD_COMMAND":
            groups.append({name: sigs})
        elif groups:
            groups[-1][name] = sigs
    view = _view(fd_run)
    k0, n = view.first_group, view.n_cycles
    pos = np.array([[g[f"FD_TPDO_{j}"][f"position_actual_{j}"] for j in range(1, 7)]
                    for g in groups[k0:k0 + n]])
    cmd = np.array([[g["FD_COMMAND"][f"target_torque_{j}"] for j in range(1, 7)]
                    for g in groups[k0 + 1:k0 + 1 + n]])
    ft = np.array([[g["FT_A"]["Fx"], g["FT_A"]["Fy"], g["FT_B"]["Fz"],
                    g["FT_A"]["Tx"], g["FT_A"]["Ty"], g["FT_B"]["Tz"]] for g in groups[k0:k0 + n]])
    # The MCAP's decoded channels (SI units) back to wire integers with the scenario scaling.
    sc = load_scenario(SCENARIO, parse_overrides(list(OVERRIDES)))
    suite = SensorSuite.from_config(sc.sensors, load_arm())
    rec = open_recording(fd_run.out / "controller.mcap")
    q = np.array([m.data["position"] for m in rec.iter_messages(["/controller/joint_state"])])
    w = np.array([[d["force"]["x"], d["force"]["y"], d["force"]["z"], d["torque"]["x"],
                   d["torque"]["y"], d["torque"]["z"]]
                  for d in (m.data for m in rec.iter_messages(["/controller/wrench_measured"]))])
    assert q.shape == (n, 6) and w.shape == (n, 6), (q.shape, w.shape)
    np.testing.assert_array_equal(pos, suite.encoder.encode_position(q))
    scale = np.array([sc.sensors.ft.counts_per_n] * 3 + [sc.sensors.ft.counts_per_nm] * 3)
    np.testing.assert_array_equal(ft, np.rint(w * scale).astype(np.int64))
    np.testing.assert_array_equal(cmd, view.cmd_torque_permille)


_BUSLOAD_LINE = re.compile(r"^\s*(?P<iface>\w+)@(?P<rate>\d+)\s+(?P<frames>\d+)\s+(?P<bits>\d+)\s+"
                           r"(?P<payload>\d+)\s+(?P<pct>\d+)%")


def test_canbusload_agrees_with_project_bus_load(classical_run: HilRun) -> None:
    from hil.fieldbus.layout import frame_bits, load_layout

    totals: dict[str, list[int]] = {}
    for line in (classical_run.canbusload or "").splitlines():
        m = _BUSLOAD_LINE.match(line)
        if m:
            t = totals.setdefault(m["iface"], [0, 0])
            t[0] += int(m["frames"])
            t[1] += int(m["bits"])
    layout = load_layout("classical_3bus", check=False)
    loads = {bl.bus: bl for bl in layout.loads()}
    dumped = log_frames(classical_run.candump)  # type: ignore[arg-type]
    for bus, iface in classical_run.channels.items():
        msgs = [parse_frame(t) for t in dumped[iface]]
        frames, bits = totals[iface]
        # Same frames, and the same worst-case bits: canbusload's default estimate
        # (55 + 10 n for an 11-bit ID) is the project's formula (hil.fieldbus.layout).
        assert frames == len(msgs), (iface, frames, len(msgs))
        ours = sum(frame_bits(len(m.data), fd=m.is_fd, extended=m.is_extended_id) for m in msgs)
        assert bits == ours, (iface, bits, ours)
        # Per control cycle: canbusload's bits minus the frames that are not part of the
        # cycle (NMT, SDO, heartbeats: the heartbeats follow the wall clock, and the VM runs
        # at ~1 % of real time, so they are ~10 % of the raw total here), per SYNC, at
        # 1 Mbit/s and the 1 ms period, is the layout's own load figure.
        cfg = next(b for b in layout.buses if b.name == bus)
        cyclic_ids = {spec.can_id for spec in cfg.cycle_frames()}
        other_bits = sum(frame_bits(len(m.data), fd=m.is_fd, extended=m.is_extended_id)
                         for m in msgs if m.arbitration_id not in cyclic_ids)
        syncs = sum(1 for m in msgs if m.arbitration_id == 0x80 and not m.is_extended_id)
        assert syncs >= _n_cycles()
        load_cb = (bits - other_bits) / syncs / (layout.period_ns * 1e-9 * cfg.nominal_bitrate)
        assert load_cb == pytest.approx(loads[bus].load, rel=LOAD_TOLERANCE), (iface, load_cb,
                                                                               loads[bus].load)
        # What is not cyclic is set-up and supervision only: NMT, SDO requests/answers, EMCY
        # and heartbeats. (Their share of the bits follows the VM's speed: ~10 % at 1 % of real
        # time, 55 % on a day it ran at 0.2 %; so no bound on the share.)
        other_ids = {m.arbitration_id for m in msgs if m.arbitration_id not in cyclic_ids}
        assert all(i == 0x000 or 0x080 < i < 0x100 or 0x580 <= i < 0x680 or 0x700 <= i < 0x780
                   for i in other_ids), (iface, sorted(hex(i) for i in other_ids))


def test_vcan_recording_round_trip_report_and_replay_check(fd_run: HilRun) -> None:
    """run -> record -> report -> replay --check on a recording made over vcan."""
    mcap = fd_run.out / "controller.mcap"
    rep = subprocess.run(_hil("report", str(mcap), "--out", str(fd_run.out / "report"), "--no-plots", "-q"),
                         capture_output=True, text=True, timeout=600)
    assert rep.returncode == 0, rep.stderr[-2000:]
    assert (fd_run.out / "report" / "report.json").is_file()
    chk = subprocess.run(_hil("replay", str(mcap), "--check", "-q"), capture_output=True, text=True,
                         timeout=600)
    assert chk.returncode == 0, chk.stdout[-2000:] + chk.stderr[-2000:]
    assert "identical" in (chk.stdout + chk.stderr)
