"""Run options of the HIL's processes: one typed, frozen `RunOptions` (units in the names),
its command-line flags defined once, and one validator.

`hil run`, `hil control`, `hil plant`, `hil demo` and `hil scan` all add their flags with
`add_option_flags(parser, role)` (role "control", "plant", "run" for both, or "scan": the
set-up flags `hil scan` shares with `hil control`) and read them back with
`RunOptions.from_args`; `hil run` hands them to its two processes with `to_argv(role)`, so
the supervisor and the processes cannot disagree on a flag's name, default or meaning (the
one default that differs on purpose is `SCAN_DEFAULTS`'). `RunOptions.__post_init__` is the
validator: a bad value is a `ConfigError` naming the flag, and a flag that would have no
effect in the chosen mode (e.g. `--fifo` in lock-step) is refused rather than ignored. The
scenario, fault plan and layout are not run options: they are files, read by the typed
loader of `hil.config` (`read_toml`, `build`) through `hil.scenario`, `hil.transport.faults`
and `hil.fieldbus.layout`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

from hil.control.gc_pause import GcMode
from hil.errors import ConfigError

Mode = Literal["lockstep", "realtime"]
BusTiming = Literal["instant", "model"]
Role = Literal["control", "plant", "run", "scan"]


@dataclass(frozen=True)
class RunOptions:
    """How one HIL run runs (not what it simulates: that is the scenario)."""

    # controller process
    mode: Mode = "lockstep"
    # Watchdog defaults (docs/reliability.md measures them): a killed or frozen controller
    # faults the drives on heartbeat loss within consumer_heartbeat_ms, a killed or frozen
    # plant stops the controller after feedback_timeout_s, both inside 100 ms (`hil run`
    # schedules the nodes SCHED_FIFO 1 in lock-step so that other programs cannot trip them).
    feedback_timeout_s: float = 0.09
    boot_timeout_s: float = 30.0
    sdo_timeout_s: float = 2.0
    watchdog_cycles: int | None = None  # None: the scenario's safety.watchdog_cycles
    heartbeat_ms: int = 10
    consumer_heartbeat_ms: int = 90
    fifo_priority: int | None = None
    mlockall: bool = False
    # plant process
    bus_timing: BusTiming = "instant"
    idle_timeout_s: float = 20.0
    rpdo_timeout_syncs: int = 0
    sync_timeout_ms: int = 0
    fmu: Path | None = None
    # both
    gc: GcMode = "pause"
    cpu: int | None = None  # one process's CPU (`hil run` places both with --cpus)
    cpu_dma_latency_us: int | None = None

    def __post_init__(self) -> None:
        def flag(name: str) -> str:
            return FLAGS[name].flag

        if self.mode not in ("lockstep", "realtime"):
            raise ConfigError(f"{flag('mode')} {self.mode!r}: choose 'lockstep' or 'realtime'")
        if self.gc not in ("pause", "default"):
            raise ConfigError(f"{flag('gc')} {self.gc!r}: choose 'pause' or 'default'")
        if self.bus_timing not in ("instant", "model"):
            raise ConfigError(f"{flag('bus_timing')} {self.bus_timing!r}: choose 'instant' or 'model'")
        for name in ("feedback_timeout_s", "boot_timeout_s", "sdo_timeout_s", "idle_timeout_s"):
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"{flag(name)} {value:g}: must be > 0 s")
        for name in ("heartbeat_ms", "consumer_heartbeat_ms", "rpdo_timeout_syncs", "sync_timeout_ms"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{flag(name)} {getattr(self, name)}: must be >= 0 (0: off)")
        if self.watchdog_cycles is not None and self.watchdog_cycles < 1:
            raise ConfigError(f"{flag('watchdog_cycles')} {self.watchdog_cycles}: must be >= 1")
        if self.fifo_priority is not None and not 1 <= self.fifo_priority <= 99:
            raise ConfigError(f"{flag('fifo_priority')} {self.fifo_priority}: SCHED_FIFO priorities are 1..99")
        if self.cpu is not None and self.cpu < 0:
            raise ConfigError(f"{flag('cpu')} {self.cpu}: a CPU number >= 0")
        if self.cpu_dma_latency_us is not None and self.cpu_dma_latency_us < 0:
            raise ConfigError(f"{flag('cpu_dma_latency_us')} {self.cpu_dma_latency_us}: must be >= 0 us")
        if self.mode != "realtime":
            # These act only on the real-time loop: accepted in lock-step they would do nothing.
            for name, off in (("fifo_priority", None), ("mlockall", False), ("watchdog_cycles", None)):
                if getattr(self, name) != off:
                    raise ConfigError(f"{flag(name)}: applies to --mode realtime only (lock-step "
                                      "waits for every cycle's feedback; use --feedback-timeout)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunOptions:
        """The options among `args` (flags a parser did not add keep their defaults)."""
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)})

    def to_argv(self, role: Role) -> list[str]:
        """The flags that give a `role` process ("run": `hil run`) these options (defaults left out)."""
        argv: list[str] = []
        for f in fields(self):
            spec = FLAGS[f.name]
            value = getattr(self, f.name)
            if value == f.default or (role != "run" and role not in spec.roles) or \
                    (role == "run" and f.name == "cpu"):
                continue
            if isinstance(value, bool):
                argv.append(spec.flag)
            else:
                argv += [spec.flag, str(value)]
        return argv


@dataclass(frozen=True)
class _Flag:
    flag: str
    roles: tuple[str, ...]  # the processes the option acts on ("run" gets them all)
    help: str
    kind: type | None = None  # argparse type; None: a string, or a bool switch
    choices: Sequence[str] | None = None
    metavar: str | None = None


_C, _P, _B = ("control",), ("plant",), ("control", "plant")
_CS = ("control", "scan")  # the drive set-up flags `hil scan` checks against, as hil control
FLAGS: dict[str, _Flag] = {
    "mode": _Flag("--mode", _C, "lockstep: next cycle when the feedback is in (deterministic); "
                  "realtime: absolute deadlines at the scenario period", choices=("lockstep", "realtime")),
    "feedback_timeout_s": _Flag("--feedback-timeout", _C, "lock-step: safe stop when a cycle's "
                                "feedback takes longer, s", float),
    "boot_timeout_s": _Flag("--boot-timeout", _C, "how long to wait for every drive's boot-up and "
                            "then for OPERATION ENABLED, s (drives whose firmware boots slowly, or an "
                            "emulated plant that starts slowly, need more)", float),
    "sdo_timeout_s": _Flag("--sdo-timeout", _CS, "SDO answer timeout during set-up, s (real drives "
                           "answer in ms, an emulated plant on a loaded machine can take longer)", float),
    "watchdog_cycles": _Flag("--watchdog-cycles", _C, "real time: safe stop after this many cycles of "
                             "missing feedback (default: the scenario's safety.watchdog_cycles)", int),
    "heartbeat_ms": _Flag("--heartbeat-ms", _CS, "the master's CANopen heartbeat period (node 0x7F), "
                          "ms (0: none)", int),
    "consumer_heartbeat_ms": _Flag("--consumer-heartbeat-ms", _CS, "written to every drive's 0x1016: "
                                   "it faults (EMCY 0x8130) when the master's heartbeat is missing "
                                   "this long, ms; a drive without 0x1016 is refused (0: not "
                                   "written, such drives accepted; needs --heartbeat-ms > 0)", int),
    "fifo_priority": _Flag("--fifo", _C, "real time: SCHED_FIFO priority of the controller's loop "
                           "(needs root / CAP_SYS_NICE)", int, metavar="PRIO"),
    "mlockall": _Flag("--mlockall", _C, "real time: lock the controller's memory (no page faults mid-run)"),
    "bus_timing": _Flag("--bus-timing", _P, "plant: replies leave at once (instant, as vcan / Zenoh "
                        "deliver) or when a real bus of the layout would have delivered them (model; "
                        "for real-time runs)", choices=("instant", "model")),
    "idle_timeout_s": _Flag("--idle-timeout", _P, "the plant gives up when no SYNC arrives for this "
                            "long, s", float),
    "rpdo_timeout_syncs": _Flag("--rpdo-timeout-syncs", _P, "drives fault (EMCY 0x8250) after this "
                                "many SYNCs without RPDO (0: off)", int),
    "sync_timeout_ms": _Flag("--sync-timeout-ms", _P, "drives fault (EMCY 0x8100) when no SYNC "
                             "arrives for this long, ms (0: off)", int),
    "fmu": _Flag("--fmu", _P, "plant FMU (default: the project's arm FMU, built if needed)", Path),
    "gc": _Flag("--gc", _B, "cyclic garbage collector during the loop: 'pause' (collect and freeze "
                "before, none during, measure what is left after) or 'default' (CPython's automatic "
                "passes, 0.1-35 ms each on this VM)", choices=("pause", "default")),
    "cpu": _Flag("--cpu", _B, "pin this process to one CPU", int),
    "cpu_dma_latency_us": _Flag("--cpu-dma-latency-us", _B, "PM QoS: hold /dev/cpu_dma_latency at US "
                                "while running (0: idle CPUs poll, as cyclictest does; cheap hand-overs "
                                "between CPUs; needs root)", int, metavar="US"),
}


# `hil scan`'s own defaults where they differ from a run's. --sdo-timeout: scan asks every
# layout node and every `--probe` id over SDO, and each silent id costs one timeout
# (`--probe 1-127` at the run's 2 s would take four minutes); it writes nothing, so an
# answer slower than 0.5 s is reported as a refusal to look into, not a failed set-up.
# The heartbeat flags keep hil control's defaults: scan reports what hil control would do.
SCAN_DEFAULTS: dict[str, object] = {"sdo_timeout_s": 0.5}


def add_option_flags(parser: argparse.ArgumentParser, role: Role) -> None:
    """Add the flags of the options that act on `role` ("run": both processes; its own
    placement flag --cpus replaces the per-process --cpu; "scan": `hil scan`'s set-up
    flags, with `SCAN_DEFAULTS`)."""
    defaults = {f.name: f.default for f in fields(RunOptions)}
    if role == "scan":
        defaults.update(SCAN_DEFAULTS)
    for name, spec in FLAGS.items():
        if role == "run" and name == "cpu":
            continue
        if role != "run" and role not in spec.roles:
            continue
        default = defaults[name]
        shown = "" if default is None or isinstance(default, bool) else f" (default {default})"
        if isinstance(default, bool):
            parser.add_argument(spec.flag, dest=name, action="store_true", help=spec.help)
            continue
        kw: dict[str, object] = {"dest": name, "default": default, "help": spec.help + shown}
        if spec.kind is not None:
            kw["type"] = spec.kind
        if spec.choices is not None:
            kw["choices"] = spec.choices
        if spec.choices is None:
            kw["metavar"] = spec.metavar or spec.flag.lstrip("-").upper().replace("-", "_")
        parser.add_argument(spec.flag, **kw)  # type: ignore[arg-type]
