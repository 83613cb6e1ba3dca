"""`hil bench`: run every benchmark of the project and write docs/performance.md.

Benchmarks are scripts under `bench/`, listed here explicitly, in the order they appear in
the report. Each is run as what it is, a script (`python bench/X.py [--quick]`, in a
process of its own, so one benchmark's threads, real-time settings or imports cannot
change the next one's numbers); it prints its `hil.benchreport.BenchReport` as Markdown
on stdout, which becomes its section. The report opens with the machine it ran on,
because numbers from this 2-vCPU VM only compare within one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from hil.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
BENCH_DIR = REPO / "bench"
# name -> script file under bench/. Explicit wiring: add a line to plug a benchmark in.
BENCHMARKS: dict[str, str] = {
    "fmu": "bench_fmu.py",
    "controller": "bench_controller.py",
    "transport": "bench_transport.py",
    "rt": "bench_rt.py",
    "hil": "bench_hil.py",
    "floor": "bench_floor.py",  # the machine's own bound on the lock-step cycle over Zenoh
    "vm": "bench_vm.py",  # boots the qemu VM: vcan beside Zenoh inside it
    "recording": "bench_recording.py",
    "wake": "bench_wake.py",
    "instructions": "bench_instructions.py",  # valgrind counts: before/after on a noisy machine
    "sweep": "bench_sweep.py",  # hil sweep on Dask: 1 vs 2 workers, overhead vs a lone run
    "responder": "bench_responder.py",  # the controller alone against an instant responder
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default all: {', '.join(BENCHMARKS)})")
    parser.add_argument("--quick", action="store_true", help="shorter runs (smoke check, noisier numbers)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "performance.md",
                        help="report file to write (default docs/performance.md)")


def run_script(name: str, quick: bool) -> str:
    """One benchmark script's Markdown section (its stdout); its progress goes to stderr."""
    path = BENCH_DIR / BENCHMARKS[name]
    if not path.is_file():
        raise ConfigError(f"benchmark {name!r}: script {path} does not exist")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p))
    r = subprocess.run([sys.executable, str(path), *(["--quick"] if quick else [])], cwd=REPO,
                       env=env, stdout=subprocess.PIPE, text=True, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"{path.name} exited with {r.returncode}")
    return r.stdout.strip()


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ("unknown" elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def machine_summary() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                             text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = "unknown"
    cpu = cpu_model()
    return (f"- machine: {platform.node()}, {os.cpu_count()} CPUs ({cpu}), "
            f"Linux {platform.release()}, Python {platform.python_version()}\n"
            f"- git revision: {rev}; run at {time.strftime('%Y-%m-%d %H:%M:%S %Z')}\n")


def run(args: argparse.Namespace) -> int:
    names = args.names or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise ConfigError(f"unknown benchmark(s) {unknown}; choose from {list(BENCHMARKS)}")
    sections = []
    failed = []
    for i, name in enumerate(names, 1):
        print(f"[{i}/{len(names)}] benchmark {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            md = run_script(name, args.quick)
        except (RuntimeError, OSError) as exc:  # a broken benchmark must not hide the others' numbers
            failed.append(name)
            sections.append(f"## {name}\n\nFAILED: {type(exc).__name__}: {exc}\n")
            print(f"  failed: {exc}", file=sys.stderr)
            continue
        print(md)
        sections.append(md)
        print(f"  done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    text = ("# Performance\n\nWritten by `hil bench`" + (" --quick" if args.quick else "") +
            ". Medians and percentiles; ratios are against baselines measured in the same run.\n\n"
            + machine_summary() + "\n" + "\n".join(sections))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}", file=sys.stderr)
    return 1 if failed else 0
