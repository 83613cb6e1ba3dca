"""VM benchmark: the lock-step HIL over SocketCAN (vcan) beside Zenoh, in the same qemu VM.

`run(quick)` on the host boots the vcan VM (`tools/vcan_vm.py`, software emulation) and
runs this file inside it (`--inside`); inside, it runs the two-process lock-step scenario
(`hil plant` + `hil control`, canfd_1bus, plane_4_1) once over vcan0 and once over Zenoh
on loopback, alternating, and reads back the controller's recording:

- round trip SYNC -> feedback: per control cycle, from the controller's wake-up (it then
  sends the FD command = SYNC) to the moment the last TPDO / F/T frame of that cycle is in
  (`ControllerCycle.feedback_complete_ns - actual_wake_ns`): transport both ways plus the
  plant's FMU step; median and p99 over the cycles;
- speed: simulated seconds per wall second of the control cycles (`speed_x_real_time`).

The guest CPU is emulated (TCG, no KVM), 10-100x slower than the host: absolute numbers
mean little, the vcan / Zenoh ratio (same guest, same run) is the result.

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hil.benchreport import BenchReport, BenchRow, LatencyStats  # noqa: E402

FMU = REPO / "build" / "fmu" / "Puma560Contact.fmu"
SCENARIO = "plane_4_1"
LAYOUT = "canfd_1bus"
RUN_TIMEOUT_S = 900.0


def _hil_run(out: Path, transport: str, duration_s: float) -> dict[str, Any]:
    """One lock-step two-process run inside the VM; the measurements of its recording."""
    from hil.recording.reader import open_recording
    from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint

    out.mkdir(parents=True, exist_ok=True)
    common = [SCENARIO, "--set", f"scenario.duration_s={duration_s}", "--layout", LAYOUT,
              "--transport", transport]
    if transport == "socketcan":
        common += ["--channels", "can0=vcan0"]
    else:
        common += ["--endpoint", tcp_endpoint(free_tcp_port()), "--key-prefix", f"bench/{out.name}"]
    exe = [sys.executable, "-m", "hil.cli"]
    with open(out / "plant.log", "wb") as plog, open(out / "controller.log", "wb") as clog:
        plant = subprocess.Popen([*exe, "plant", *common, "--fmu", str(FMU), "--idle-timeout", "120"],
                                 stdout=plog, stderr=subprocess.STDOUT)
        ctrl = subprocess.Popen([*exe, "control", *common, "--mode", "lockstep",
                                 "--feedback-timeout", "60", "--heartbeat-ms", "1000",
                                 "--consumer-heartbeat-ms", "60000", "--sdo-timeout", "30",
                                 "--boot-timeout", "240", "--summary-json",
                                 str(out / "summary.json"), "--record", str(out / "controller.mcap")],
                                stdout=clog, stderr=subprocess.STDOUT)
        try:
            rc_c = ctrl.wait(timeout=RUN_TIMEOUT_S)
            if rc_c != 0:
                plant.terminate()
            rc_p = plant.wait(timeout=60.0)
        finally:
            for p in (ctrl, plant):
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
                    try:
                        p.wait(timeout=10.0)
                    except subprocess.TimeoutExpired:
                        p.kill()
    if (rc_c, rc_p) != (0, 0):
        raise RuntimeError(f"{transport} run failed (controller {rc_c}, plant {rc_p}): "
                           f"{(out / 'controller.log').read_text()[-2000:]}\n"
                           f"{(out / 'plant.log').read_text()[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    rec = open_recording(out / "controller.mcap")
    rt_ns = [c.feedback_complete_ns - c.actual_wake_ns for c in rec.controller_cycles()
             if c.cycle > 0 and c.feedback_complete_ns is not None]
    return {"speed_x_real_time": summary["speed_x_real_time"], "cycles": summary["cycles"],
            "wall_s": summary["wall_s"], "round_trip_ns": rt_ns}


def inside(quick: bool, json_out: Path) -> int:
    """Runs in the guest: alternate vcan and Zenoh runs, write the raw numbers as JSON."""
    duration_s = 0.2 if quick else 0.5
    repeats = 1 if quick else 2
    out_root = Path(os.environ.get("HIL_VM_OUT", "/tmp")) / "bench_vm"
    results: dict[str, list[dict[str, Any]]] = {"socketcan": [], "zenoh": []}
    for i in range(repeats):
        for transport in ("socketcan", "zenoh"):
            results[transport].append(_hil_run(out_root / f"{transport}{i}", transport, duration_s))
    json_out.write_text(json.dumps({"duration_s": duration_s, "repeats": repeats,
                                    "results": results}))
    return 0


def _report(data: dict[str, Any], vm: Any) -> BenchReport:
    res = data["results"]
    stats = {t: LatencyStats.from_ns([x for r in res[t] for x in r["round_trip_ns"]])
             for t in ("socketcan", "zenoh")}
    speed = {t: sorted(r["speed_x_real_time"] for r in res[t])[len(res[t]) // 2]
             for t in ("socketcan", "zenoh")}
    rows = (
        BenchRow("VM: lock-step round trip SYNC -> feedback, vcan, median", stats["socketcan"].median_us,
                 "us", stats["zenoh"].median_us, "Zenoh (same VM)"),
        BenchRow("VM: lock-step round trip SYNC -> feedback, vcan, p99", stats["socketcan"].p99_us,
                 "us", stats["zenoh"].p99_us, "Zenoh (same VM)"),
        BenchRow("VM: lock-step speed, vcan", speed["socketcan"], "x real time", speed["zenoh"],
                 "Zenoh (same VM)"),
    )
    n = sum(len(r["round_trip_ns"]) for r in res["socketcan"])
    notes = (
        f"inside the qemu VM (software emulation, 2 vCPUs): {SCENARIO} on {LAYOUT}, "
        f"{data['duration_s']} s simulated per run, {data['repeats']} run(s) per transport "
        f"alternating, {n} vcan cycles; plant and controller are two processes, lock-step",
        "round trip = controller wake-up (sends the FD command, which is the SYNC) to the last "
        "feedback frame of the cycle: both directions of the transport plus the plant's FMU step",
        "ratio column = Zenoh / vcan: for the round trip > 1 means vcan is faster, for the "
        "speed < 1 means vcan is faster; absolute values under emulation are not "
        "representative, the ratio is",
        f"VM: boot {vm.boot_s:.1f} s, command {vm.command_s:.1f} s, total {vm.total_s:.1f} s",
    )
    return BenchReport("vcan vs Zenoh inside the VM (lock-step HIL)", rows, notes)


def run(quick: bool) -> BenchReport:
    """On the host: boot the VM, run `inside` there, turn its numbers into a BenchReport."""
    sys.path.insert(0, str(REPO / "tools"))
    import vcan_vm

    layout = vcan_vm.CacheLayout(vcan_vm.cache_root())
    run_dir = vcan_vm.make_run_dir(layout)
    json_out = run_dir / "bench_vm.json"
    venv = vcan_vm.project_venv()
    cmd = [str(venv / "bin" / "python"), str(Path(__file__).resolve()), "--inside",
           "--json", str(json_out), *(["--quick"] if quick else [])]
    cfg = vcan_vm.VmConfig(n_vcan=1, timeout_s=1800.0)
    t0 = time.monotonic()
    result = vcan_vm.run_in_vm(cmd, cfg, layout=layout, run_dir=run_dir, venv=venv)
    if result.exit_code != 0 or not json_out.is_file():
        raise RuntimeError(f"bench_vm inside the VM exited {result.exit_code} after "
                           f"{time.monotonic() - t0:.0f} s:\n{result.stdout[-2000:]}\n"
                           f"{result.stderr[-3000:]}\n(run folder {run_dir})")
    return _report(json.loads(json_out.read_text()), result)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="one short run per transport")
    p.add_argument("--inside", action="store_true", help="(used by run()) measure in this guest")
    p.add_argument("--json", type=Path, default=None, help="(with --inside) where to write the raw numbers")
    args = p.parse_args(argv)
    if args.inside:
        if os.environ.get("HIL_IN_VM") != "1":
            print("bench_vm --inside runs in the vcan VM; run `python bench/bench_vm.py`",
                  file=sys.stderr)
            return 2
        return inside(args.quick, args.json or Path(os.environ["HIL_VM_OUT"]) / "bench_vm.json")
    print(run(args.quick).to_markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
