"""The supervisor of `hil run` (and of `hil demo`, which runs it): start the plant and
controller processes, supervise, stop, report.

Both processes get the same scenario, overrides, layout and transport arguments. The
plant starts first; the controller finds it by NMT reset + boot-up (no start-order race).
If either process fails, the other is stopped (the controller with SIGTERM, which ends in
its safe stop), and the exit code is non-zero with a message naming the process and the
tail of its error output. With `--transport virtual` both run as threads of this process
(python-can's virtual bus is in-process only). Each process writes its own MCAP into
`--out` (plant.mcap, controller.mcap). `add_arguments` is `hil run`'s command line,
`execute` one supervised run, `print_summary` its table; the programs are
`hil/apps/run.py` and `hil/apps/demo.py` (a shared helper, so no app imports another).

Zenoh sessions are opened only through hil.transport.buses / hil.transport.zenoh_config: multicast
scouting and gossip off, explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from hil.apps._common import add_run_arguments, check_live_port
from hil.errors import ConfigError, HilError, SafetyStop
from hil.options import RunOptions, add_option_flags
from hil.progress import Progress

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunOutcome:
    returncode: int
    summary: dict[str, object]
    out_dir: Path
    message: str
    recorded: bool = True  # whether out_dir holds this run's MCAP files (not with --no-record)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser, per_process=False)
    parser.add_argument("--controller", default="iftc", choices=("iftc", "ic", "avic"),
                        help="control law (default iftc)")
    add_option_flags(parser, "run")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder for the MCAP files (default out/<scenario>_<controller>_<transport>)")
    parser.add_argument("--no-record", action="store_true", help="do not write MCAP files")
    parser.add_argument("--cpus", default="auto",
                        help="CPU of the plant and of the controller, e.g. 1,0; 'none' to leave "
                             "them unpinned; 'auto' (default): plant on CPU 1 and controller on "
                             "CPU 0 with PM QoS 0 us when /dev/cpu_dma_latency is writable (each "
                             "keeps its caches, hand-overs stay cheap), else both on CPU 0")
    parser.add_argument("--timeout", type=float, default=None,
                        help="kill both processes after this many seconds (default 120 + 40 x duration)")
    parser.add_argument("--progress", action="store_true",
                        help="progress on stderr even when it is not a terminal (then one line per "
                             "25 %%, no redraws)")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress on stderr, not even in a terminal")
    parser.add_argument("--node-priority", type=int, default=NODE_FIFO_PRIORITY, metavar="PRIO",
                        help="lock-step: SCHED_FIFO priority of the two node processes when "
                             f"permitted (default {NODE_FIFO_PRIORITY}: the short watchdogs must not "
                             "trip when other programs hold the CPU; 0: normal scheduling; "
                             "real-time mode: see --fifo)")
    parser.add_argument("--zenoh-tcp", action="store_true",
                        help="connect the two processes over TCP loopback on a free port instead "
                             "of the default unix socket in the run's private directory (mode 0700)")
    # Per-process flags of `hil control` / `hil plant` that a supervisor of two processes
    # cannot honour as such: refused with what to use instead (check_refused), not ignored.
    for flag in ("--record", "--cpu"):
        parser.add_argument(flag, dest=f"refused_{flag[2:]}", default=None, help=argparse.SUPPRESS)


_REFUSED = {
    "record": "--record is per process; `hil run` writes DIR/plant.mcap and DIR/controller.mcap "
              "with --out DIR (or nothing with --no-record)",
    "cpu": "--cpu pins one process; `hil run` places both with --cpus PLANT,CONTROLLER (or 'none')",
}


def check_refused(args: argparse.Namespace) -> None:
    for name, message in _REFUSED.items():
        if getattr(args, f"refused_{name}", None) is not None:
            raise ConfigError(message)


def options_of(args: argparse.Namespace) -> RunOptions:
    """The run options of `args`, validated; the per-process flags refused."""
    check_refused(args)
    return RunOptions.from_args(args)


def placement(args: argparse.Namespace) -> tuple[int | None, int | None, int | None]:
    """(plant CPU, controller CPU, PM QoS latency us) for `--cpus` / `--cpu-dma-latency-us`.

    Measured here (bench/bench_hil.py): two CPUs without PM QoS are the slowest lock-step
    set-up (waking the halted vCPU costs each hand-over ~100 us), one CPU for both is next
    (the processes evict each other's caches), two CPUs with PM QoS 0 us the fastest."""
    pm = args.cpu_dma_latency_us
    if args.cpus != "auto":
        return (*_cpus(args.cpus), pm)
    n = os.cpu_count() or 1
    if n >= 2 and (pm is not None or os.access("/dev/cpu_dma_latency", os.W_OK)):
        return 1, 0, 0 if pm is None else pm
    return 0, 0, pm


def describe_placement(cpu_p: int | None, cpu_c: int | None, pm: int | None) -> str:
    where = "unpinned" if cpu_p is None else f"plant CPU {cpu_p}, controller CPU {cpu_c}"
    return where + ("" if pm is None else f", PM QoS {pm} us")


def live_ports(args: argparse.Namespace) -> tuple[int | None, int | None]:
    """--live PORT of hil run: the controller's recording on PORT, the plant's on PORT+1."""
    if args.live is None:
        return None, None
    if args.no_record:
        raise ConfigError(f"--live {args.live}: the live view serves the recordings' channels; "
                          "drop --no-record")
    return args.live, args.live + 1


def _common_argv(args: argparse.Namespace, endpoint: str, key_prefix: str,
                 pm_qos_us: int | None = None) -> list[str]:
    argv = [str(args.scenario)]
    for o in args.overrides:
        argv += ["--set", o]
    if args.duration is not None:
        argv += ["--duration", repr(float(args.duration))]
    argv += ["--layout", args.layout, "--transport", args.transport]
    if args.transport == "zenoh":
        argv += ["--endpoint", endpoint, "--key-prefix", key_prefix]
    if args.zenoh_config:
        argv += ["--zenoh-config", args.zenoh_config]
    if args.zenoh_transport:
        argv += ["--zenoh-transport", args.zenoh_transport]
    if args.faults:
        argv += ["--faults", str(args.faults)]
    if args.channels:
        argv += ["--channels", args.channels]
    if args.bus_config:
        argv += ["--bus-config", args.bus_config]
    if pm_qos_us is not None:
        argv += ["--cpu-dma-latency-us", str(pm_qos_us)]
    if args.verbose:
        argv.append("-v")
    return argv


def _cpus(text: str) -> tuple[int | None, int | None]:
    if text == "none":
        return None, None
    try:
        a, b = (int(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"--cpus {text!r}: expected two CPU numbers like 0,0 or 'none'") from None
    n = os.cpu_count() or 1
    if not (0 <= a < n and 0 <= b < n):
        raise ConfigError(f"--cpus {text!r}: this machine has CPUs 0..{n - 1}")
    return a, b


def _tail(path: Path, n: int = 12) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


def _draw_progress(log_path: Path, bar: Progress) -> None:
    """Progress (hil.progress) from the controller's last `progress k/N` line."""
    try:
        with open(log_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 400))
            tail = f.read().decode(errors="replace").splitlines()
    except OSError:
        return
    for line in reversed(tail):
        if line.startswith("progress "):
            try:
                a, b = line.split()[1].split("/")
                bar.update_to(int(a), int(b))
            except ValueError:
                continue
            return


NODE_FIFO_PRIORITY = 1
PLANT_GRACE_S = 1.0
DEAD_MASTER_GRACE_S = 0.3  # > the drives' consumer heartbeat time: they fault, then stop
STOP_WAIT_S = 10.0  # a child that has not ended this long after its SIGTERM is killed
POLL_S = 0.02
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def _child_setup(parent: int, fifo: int) -> None:
    """In the child, before exec: SIGTERM when `hil run` dies, however it dies (SIGKILL
    too), so a child is never left running on its own (Linux PR_SET_PDEATHSIG); and
    SCHED_FIFO at `fifo` (0: not), so the sub-100 ms watchdogs see a node late only when
    it really is stuck, not when other programs hold the CPU."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before prctl
        os.kill(os.getpid(), signal.SIGTERM)
    if fifo > 0:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))


def fifo_allowed(prio: int) -> bool:
    """Whether this process may give its children SCHED_FIFO `prio` (tried on itself, undone)."""
    if prio <= 0:
        return False
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        os.sched_setscheduler(0, policy, param)
        return True
    except (OSError, AttributeError):
        return False


def _describe_rc(rc: int | None) -> str:
    if rc is None:
        return "running"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit {rc}"


def _stop_children(procs: dict[str, subprocess.Popen[bytes]]) -> None:
    """The orderly stop: the controller first (its SIGTERM handler commands torque off,
    then NMT stop), then the plant, which ends by itself on the controller's NMT stop (a
    grace period) or is told to (at once when the controller did not stop cleanly);
    whatever does not end in time is killed. Never returns with a child running."""
    ctrl, plant = procs.get("controller"), procs.get("plant")
    if ctrl is not None and ctrl.poll() is None:
        ctrl.send_signal(signal.SIGTERM)
        try:
            ctrl.wait(timeout=STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            ctrl.kill()
    if plant is not None and plant.poll() is None:
        try:
            # After a clean end or safe stop the plant ends on the NMT stop; after the
            # controller died, its drives fault on the heartbeat loss first (consumer time).
            clean = ctrl is not None and ctrl.wait() in (0, 3)
            plant.wait(timeout=PLANT_GRACE_S if clean else DEAD_MASTER_GRACE_S)
        except subprocess.TimeoutExpired:
            plant.send_signal(signal.SIGTERM)  # closes its MCAP
            try:
                plant.wait(timeout=STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                plant.kill()
    for p in procs.values():
        if p.poll() is None:
            p.kill()
        p.wait()


def _zenoh_endpoint(args: argparse.Namespace, run_dir: Path) -> str:
    """Where the plant listens: a unix socket in the run's private directory (mode 0700:
    only this user can connect) unless TCP loopback or an endpoint was asked for."""
    from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint, unix_endpoint

    if args.endpoint is not None:
        return str(args.endpoint)
    if args.zenoh_tcp:
        return tcp_endpoint(free_tcp_port())  # parallel runs must not share a port
    return unix_endpoint(run_dir / "zenoh.sock")


def preflight(args: argparse.Namespace) -> Any:
    """Everything that can be refused is checked here, before any process starts: the
    scenario, the layout at its period, the fault plan, the sensors, the transport."""
    from hil.apps._common import (
        fault_plan_of,
        layout_of,
        load_arms,
        scenario_of,
        sensors_of,
        transport_of,
    )

    transport_of(args)  # flags of another transport: refused, not ignored
    sc = scenario_of(args, args.duration)
    layout_of(args, sc)
    fault_plan_of(args.faults, sc)
    arm, _ = load_arms(sc)
    sensors_of(sc, arm)
    if args.zenoh_tcp and (args.transport != "zenoh" or args.endpoint is not None):
        raise ConfigError("--zenoh-tcp picks a free TCP loopback port for --transport zenoh; "
                          + ("--endpoint already names one" if args.endpoint is not None
                             else f"not for --transport {args.transport}"))
    if args.endpoint is not None:
        from hil.transport.zenoh_config import check_endpoint, is_loopback_endpoint

        check_endpoint("--endpoint", args.endpoint)
        if not is_loopback_endpoint(args.endpoint):
            raise ConfigError(f"--endpoint {args.endpoint!r} is not on loopback; the two processes "
                              "of a run talk over 127.0.0.1 / ::1 / a unix socket only")
    if args.zenoh_config is not None:
        if not Path(args.zenoh_config).is_file():
            raise ConfigError(f"--zenoh-config {args.zenoh_config}: no such file")
        if args.endpoint is None:
            raise ConfigError("--zenoh-config needs --endpoint (e.g. tls/127.0.0.1:PORT): the plant "
                              "listens there with the file's settings, the controller connects")
    placement(args)  # --cpus
    opts = options_of(args)  # the run options' validator (exit 2, the flag named)
    live_c, live_p = live_ports(args)
    if live_c is not None and live_p is not None:
        check_live_port(live_c)
        check_live_port(live_p)
    if args.timeout is not None and not (args.timeout > 0 and math.isfinite(args.timeout)):
        raise ConfigError(f"--timeout {args.timeout:g}: must be a finite number > 0 s")
    for flag, v in (("--idle-timeout", opts.idle_timeout_s), ("--feedback-timeout", opts.feedback_timeout_s)):
        if not math.isfinite(v):
            raise ConfigError(f"{flag} {v:g}: must be a finite number > 0 s")
    if opts.heartbeat_ms > 0 and 0 < opts.consumer_heartbeat_ms <= opts.heartbeat_ms:
        raise ConfigError(f"--consumer-heartbeat-ms {opts.consumer_heartbeat_ms} must be longer than "
                          f"--heartbeat-ms {opts.heartbeat_ms} (or 0: not written)")
    return sc


def run_processes(args: argparse.Namespace, show_progress: bool = False) -> RunOutcome:
    sc = preflight(args)  # fail early on bad config: nothing started, nothing written
    out = args.out or Path("out") / f"{sc.scenario.name}_{args.controller}_{args.transport}"
    run_dir = Path(tempfile.mkdtemp(prefix="hil-run-"))  # mode 0700
    try:
        return _supervise(args, sc, out, run_dir, show_progress)
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


# long function: the supervisor: start both, watch, stop in order, collect; one sequence to read top-down.
def _supervise(args: argparse.Namespace, sc: Any, out: Path, run_dir: Path,
               show_progress: bool) -> RunOutcome:
    out.mkdir(parents=True, exist_ok=True)
    endpoint = _zenoh_endpoint(args, run_dir)
    key_prefix = args.key_prefix if args.key_prefix is not None else f"hil/can/run{os.getpid()}"
    cpu_p, cpu_c, pm_qos_us = placement(args)
    common = _common_argv(args, endpoint, key_prefix, pm_qos_us)
    # The run options, each process its own (placement is --cpus / PM QoS above).
    opts = dataclasses.replace(options_of(args), cpu=None, cpu_dma_latency_us=None)
    plant_argv = ["plant", *common, *opts.to_argv("plant"),
                  "--summary-json", str(out / "plant_summary.json")]
    ctrl_argv = ["control", *common, "--controller", args.controller, *opts.to_argv("control"),
                 "--summary-json", str(out / "summary.json")]
    if not args.no_record:
        plant_argv += ["--record", str(out / "plant.mcap")]
        ctrl_argv += ["--record", str(out / "controller.mcap")]
    live_c, live_p = live_ports(args)
    if live_c is not None and live_p is not None:
        check_live_port(live_c)
        check_live_port(live_p)
        ctrl_argv += ["--live", str(live_c)]
        plant_argv += ["--live", str(live_p)]
    live_c, live_p = live_ports(args)
    if live_c is not None and live_p is not None:
        ctrl_argv += ["--live", str(live_c)]
        plant_argv += ["--live", str(live_p)]
    if cpu_p is not None:
        plant_argv += ["--cpu", str(cpu_p)]
    if cpu_c is not None:
        ctrl_argv += ["--cpu", str(cpu_c)]
    timeout = args.timeout if args.timeout is not None else 120.0 + 40.0 * sc.scenario.duration_s
    (out / "summary.json").unlink(missing_ok=True)
    (out / "plant_summary.json").unlink(missing_ok=True)
    exe = [sys.executable, "-m", "hil.cli"]
    logs = {name: out / f"{name}.log" for name in ("plant", "controller")}
    signalled: list[int] = []
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def on_signal(signum: int, _frame: object) -> None:
        signalled.append(signum)  # the loop below stops the children in order
        # The controller's safe stop (its SIGTERM handler) starts now, not at the loop's next
        # poll (up to POLL_S = 20 ms later: the quick stop's 10 ms goal was then missed).
        c = procs.get("controller")
        if c is not None and c.poll() is None:
            c.send_signal(signal.SIGTERM)

    # Lock-step only: a real-time run schedules its own loop (`--fifo`, after the transport's
    # threads exist); inherited SCHED_FIFO made Zenoh's threads starve the loop there.
    want = args.node_priority if args.mode == "lockstep" else 0
    fifo = want if fifo_allowed(want) else 0
    if want > 0 and not fifo:
        log.warning("hil run: cannot give the nodes SCHED_FIFO %d (needs root or CAP_SYS_NICE): "
                    "on a loaded machine the %d ms heartbeat / %g s feedback watchdogs may trip "
                    "falsely; pass longer --consumer-heartbeat-ms / --feedback-timeout",
                    args.node_priority, opts.consumer_heartbeat_ms, opts.feedback_timeout_s)
    # Python lets only the main thread install handlers; called from another thread (a Dask
    # worker running a sweep's `--hil` run) the caller owns the signals, and PDEATHSIG and the
    # finally below still stop the children.
    in_main = threading.current_thread() is threading.main_thread()
    old = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS} if in_main else {}
    failed: str | None = None  # the process that failed first
    t_start = time.monotonic()
    me = os.getpid()
    bar = Progress("control cycles", 0, unit="cycles") if show_progress else None
    try:
        with open(logs["plant"], "w") as plog, open(logs["controller"], "w") as clog:
            # Own session: a terminal's Ctrl-C reaches only us, and we stop the children in
            # order (controller first); PDEATHSIG stops them if we are killed outright.
            for name, argv, logf in (("plant", plant_argv, plog), ("controller", ctrl_argv, clog)):
                if signalled:
                    break
                procs[name] = subprocess.Popen(
                    [*exe, *argv], stdout=logf, stderr=subprocess.STDOUT, start_new_session=True,
                    preexec_fn=lambda: _child_setup(me, fifo))
            plant, ctrl = procs.get("plant"), procs.get("controller")
            t_end = t_start + timeout
            t_ctrl_end: float | None = None
            t_plant_end: float | None = None
            while plant is not None and ctrl is not None and not signalled:
                rc_p, rc_c = plant.poll(), ctrl.poll()
                if rc_c is not None and rc_p is not None:
                    break
                if rc_p is not None and rc_c is None:
                    if rc_p != 0:
                        # The plant failed: the controller's safe stop (SIGTERM) at once.
                        failed = failed or "plant"
                        _stop_children(procs)
                        break
                    # The plant ended on the controller's NMT stop: the controller is
                    # finishing (torque off, NMT stop, closing its recording).
                    t_plant_end = t_plant_end or time.monotonic()
                    if time.monotonic() - t_plant_end > STOP_WAIT_S:
                        failed = failed or "controller"
                        _stop_children(procs)
                        break
                if rc_c is not None and rc_p is None:
                    if rc_c not in (0, 3):
                        failed = failed or "controller"
                    # After a safe stop or the end the controller NMT-stopped the drives and
                    # the plant ends by itself; a grace period, then it is told to.
                    t_ctrl_end = t_ctrl_end or time.monotonic()
                    if time.monotonic() - t_ctrl_end > PLANT_GRACE_S or rc_c not in (0, 3):
                        _stop_children(procs)
                        break
                if time.monotonic() > t_end:
                    failed = failed or "timeout"
                    _stop_children(procs)
                    break
                if bar is not None:
                    _draw_progress(logs["controller"], bar)
                time.sleep(POLL_S)
    finally:
        _stop_children(procs)  # on every path, also an exception here: no orphans
        for s, h in old.items():
            signal.signal(s, h)
    if bar is not None:
        _draw_progress(logs["controller"], bar)
        bar.close()
    rc_p = procs["plant"].returncode if "plant" in procs else None
    rc_c = procs["controller"].returncode if "controller" in procs else None
    summary: dict[str, object] = {}
    if (out / "summary.json").is_file():
        summary = json.loads((out / "summary.json").read_text())
    if (out / "plant_summary.json").is_file():
        summary.update(json.loads((out / "plant_summary.json").read_text()))
    summary["placement"] = describe_placement(cpu_p, cpu_c, pm_qos_us)
    state = f"controller {_describe_rc(rc_c)}, plant {_describe_rc(rc_p)}"
    if signalled:
        sig = signalled[0]
        return RunOutcome(128 + sig, summary, out,
                          f"stopped by {signal.Signals(sig).name}: children stopped in order "
                          f"(controller safe stop, then plant); {state}")
    if failed == "timeout":
        return RunOutcome(124, summary, out, f"run exceeded {timeout:.0f} s and was stopped ({state})\n"
                          f"--- controller ---\n{_tail(logs['controller'])}\n--- plant ---\n{_tail(logs['plant'])}")
    if failed is None and (rc_c != 0 or rc_p != 0):
        failed = "controller" if rc_c != 0 else "plant"
    if failed is not None:
        rc_f = rc_p if failed == "plant" else rc_c
        code = 3 if failed == "controller" and rc_c == 3 else (2 if rc_f == 2 else 1)
        what = "stopped safely" if code == 3 else "failed"
        return RunOutcome(code, summary, out,
                          f"{failed} process {what} first ({_describe_rc(rc_f)}; {state}); "
                          f"last lines of {logs[failed]}:\n{_tail(logs[failed])}")
    return RunOutcome(0, summary, out, "ok")


# long function: both nodes as threads: the wiring of two processes in one place.
def run_in_process(args: argparse.Namespace) -> RunOutcome:
    """`--transport virtual`: both nodes as threads on python-can's in-process bus."""
    from controller import make_controller
    from hil.apps._common import (
        fault_plan_of,
        layout_of,
        load_arms,
        open_recorder,
        scenario_of,
        sensors_of,
        transport_of,
        wrap_faults,
    )
    from hil.control.node import ControllerNode, SafetyLimits, result_summary
    from hil.plant.factory import make_fmu_plant
    from hil.plant.node import PlantNode
    from hil.transport.buses import open_layout_buses
    from hil.transport.busset import BusSet

    sc = scenario_of(args, args.duration)
    layout = layout_of(args, sc)
    arm, ctrl_arm = load_arms(sc)
    sensors = sensors_of(sc, arm)
    tc = transport_of(args)
    tc = type(tc)(kind="virtual", virtual_prefix=f"run{time.monotonic_ns()}")
    opts = options_of(args)
    plan = fault_plan_of(args.faults, sc)
    threads = {"--fifo": opts.fifo_priority is not None, "--mlockall": opts.mlockall,
               "--cpus": args.cpus != "auto", "--cpu-dma-latency-us": opts.cpu_dma_latency_us is not None,
               "--timeout": args.timeout is not None, "--zenoh-tcp": args.zenoh_tcp}
    if any(threads.values()):
        raise ConfigError(f"{', '.join(f for f, on in threads.items() if on)}: not for --transport "
                          "virtual, which runs both nodes as threads of this process (use zenoh)")
    out = args.out or Path("out") / f"{sc.scenario.name}_{args.controller}_virtual"
    live_c, live_p = live_ports(args)
    out.mkdir(parents=True, exist_ok=True)
    plant = make_fmu_plant(sc, arm, opts.fmu)
    rec_p = None if args.no_record else open_recorder(out / "plant.mcap", sc, layout, args, "plant",
                                                      live_port=live_p)
    rec_c = None if args.no_record else open_recorder(out / "controller.mcap", sc, layout, args,
                                                      "controller", live_port=live_c)
    pbus = BusSet(wrap_faults(open_layout_buses(layout, tc, "plant")[0], plan, "plant", rec_p),
                  recorder=rec_p, process="plant")
    cbus = BusSet(wrap_faults(open_layout_buses(layout, tc, "controller")[0], plan, "controller",
                              rec_c), recorder=rec_c, process="controller")
    errors: dict[str, BaseException] = {}

    def serve() -> None:
        try:
            PlantNode(sc, layout, pbus, plant, sensors, recorder=rec_p,
                      rpdo_timeout_syncs=opts.rpdo_timeout_syncs,
                      sync_timeout_ms=opts.sync_timeout_ms,
                      bus_timing=opts.bus_timing == "model",
                      gc_mode=opts.gc).run(idle_timeout_s=opts.idle_timeout_s)
        except BaseException as exc:
            errors["plant"] = exc

    # Both nodes are threads of this process: schedule it as `hil run` schedules its node
    # processes (lock-step, SCHED_FIFO when permitted), for the duration of the run.
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    fifo = opts.mode == "lockstep" and fifo_allowed(args.node_priority)
    if fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.node_priority))
    th = threading.Thread(target=serve, name="plant", daemon=True)
    th.start()
    summary: dict[str, object] = {}
    try:
        ctrl = make_controller(args.controller, sc.controller, ctrl_arm, sc.scenario.period_s)
        node = ControllerNode(sc, layout, cbus, ctrl, sensors, options=opts, recorder=rec_c,
                              safety=SafetyLimits.from_config(sc.safety, ctrl_arm,
                                                              watchdog_cycles=opts.watchdog_cycles))
        result = node.run(sc.n_steps)
        summary = dict(result_summary(result), controller=args.controller, scenario=sc.scenario.name,
                       layout=layout.name, transport="virtual")
    except HilError as exc:
        errors["controller"] = exc
    finally:
        th.join(timeout=15.0)
        if fifo:
            os.sched_setscheduler(0, policy, param)
        for b in (pbus, cbus):
            b.close()
        plant.close()
        for r in (rec_p, rec_c):
            if r is not None:
                r.close()
    if errors:
        who, err = next(iter(errors.items()))
        code = 3 if who == "controller" and isinstance(err, SafetyStop) else 1
        return RunOutcome(code, summary, out, f"{who} failed: {type(err).__name__}: {err}")
    return RunOutcome(0, summary, out, "ok")


def execute(args: argparse.Namespace, show_progress: bool = False) -> RunOutcome:
    """Run and supervise; configuration errors come back as an outcome with exit code 2."""
    try:
        if args.transport == "virtual":
            outcome = run_in_process(args)
        else:
            outcome = run_processes(args, show_progress=show_progress)
    except HilError as exc:
        return RunOutcome(2, {}, args.out or Path("out"), f"{type(exc).__name__}: {exc}", recorded=False)
    return dataclasses.replace(outcome, recorded=not args.no_record)


def print_summary(outcome: RunOutcome, stream: TextIO | None = None) -> None:
    s = outcome.summary
    rows: Sequence[tuple[str, object]] = [(k, s[k]) for k in s]
    width = max((len(k) for k, _ in rows), default=0)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}", file=stream or sys.stdout)
    where = outcome.out_dir if outcome.recorded else "none (--no-record)"
    print(f"  {'recordings':<{width}}  {where}", file=stream or sys.stdout)

