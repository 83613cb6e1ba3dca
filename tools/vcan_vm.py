#!/usr/bin/env python3
"""Run commands, and the vcan test suite, inside a small qemu VM with a real Linux CAN stack.

The host kernel here has no SocketCAN, so the project brings its own: Debian's stock kernel
(`linux-image-amd64`, which ships vcan, can and can-raw as modules) booted under
qemu-system-x86 by virtme-ng (`vng`). virtme-ng shares the host root read-only over 9p,
so the checkout and its virtual environment are visible at the same paths inside the
guest; only the runner's own result folder (and folders the caller names) are shared
read-write. KVM is not available, so the guest runs under software emulation (TCG): no
real time inside, tests there are lock-step (`HIL_LOCKSTEP=1` is exported to them).

Everything the runner needs is installed on first use and cached (see `CacheLayout`):
Debian packages through apt, the kernel unpacked with `dpkg -x` into the cache (nothing
is installed under the host's /boot or /lib/modules), virtme-ng in a venv of its own in
the cache. A second run downloads and unpacks nothing. Every external step has a timeout.

virtme-ng 1.42 without a terminal exits 255 whatever the command returned and shows the
command's output only on the console among the boot messages, so the guest side is a
generated shell script that writes the command's exit code, stdout and stderr into the
read-write result folder; the host reads them from there and keeps the console log
(boot noise) only as a file, shown when something fails.

    python tools/vcan_vm.py setup                     # install + cache, no boot
    python tools/vcan_vm.py check                     # what is installed / cached
    python tools/vcan_vm.py run [--vcan N] [--timeout S] -- CMD...
    python tools/vcan_vm.py pytest [pytest args]      # `pytest -m vcan` inside (CI)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    # The runner must work before the project is pip-installed into the venv.
    sys.path.insert(0, str(REPO_ROOT))

from hil.errors import ConfigError, HilError, HilTimeoutError  # noqa: E402

VIRTME_NG_VERSION = "1.42"
# file: virtme-ng reads the kernel version with `file`; busybox-static: its initramfs;
# kmod: depmod for the unpacked modules, modprobe in the guest; iproute2: `ip link`
# in the guest; can-utils: candump & co. for the cross-checks inside the guest.
DEBIAN_PACKAGES = ("qemu-system-x86", "kmod", "can-utils", "iproute2", "busybox-static", "file")
HOST_TOOLS = {  # binary -> Debian package that provides it
    "qemu-system-x86_64": "qemu-system-x86",
    "depmod": "kmod",
    "busybox": "busybox-static",
    "file": "file",
}
KERNEL_META_PACKAGE = "linux-image-amd64"
# Modules the guest loads; checked in the unpacked kernel so a kernel without them fails at
# setup, not as a confusing modprobe error inside the VM.
REQUIRED_MODULES = ("kernel/net/can/can.ko", "kernel/net/can/can-raw.ko",
                    "kernel/drivers/net/can/vcan.ko")
CAN_MTU = 16
CANFD_MTU = 72
CACHE_FORMAT = 1
LOG_PREFIX = "[vcan_vm]"
# Guest path of a second read-only 9p share of the host root, remounted with cache=loose.
# virtme-ng mounts the root without caching, so every file lookup is a round trip to the
# host under emulation (`import can` took 13 s); bind-mounting the Python trees from the
# cached share cuts that to 3.5-5 s. The host does not change these trees during a run.
FAST_FS_GUEST = "/tmp/hil-fastfs"


class VmError(HilError):
    """The VM runner could not set up, boot or run; the message says what to do."""


class VmTimeoutError(VmError, HilTimeoutError):
    """A VM step (install, download, boot, the command) exceeded its deadline."""


@dataclasses.dataclass(frozen=True)
class Timeouts:
    """Deadlines of every external step, in seconds: nothing the runner does can hang."""

    apt_update_s: float = 300.0
    apt_install_s: float = 1200.0
    download_s: float = 900.0
    unpack_s: float = 600.0
    pip_s: float = 900.0
    lock_s: float = 1800.0
    probe_s: float = 30.0
    boot_s: float = 300.0
    shutdown_s: float = 60.0


@dataclasses.dataclass(frozen=True)
class CacheLayout:
    """Where the runner keeps what it installed; `HIL_VM_CACHE` moves the whole tree."""

    root: Path

    @property
    def venv(self) -> Path:
        return self.root / "virtme-ng-venv"

    @property
    def venv_stamp(self) -> Path:
        return self.venv / f".hil-virtme-ng-{VIRTME_NG_VERSION}"

    @property
    def vng(self) -> Path:
        return self.venv / "bin" / "vng"

    @property
    def kernels(self) -> Path:
        return self.root / "kernels"

    @property
    def downloads(self) -> Path:
        return self.root / "downloads"

    @property
    def kernel_record(self) -> Path:
        return self.root / "kernel.json"

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    @property
    def lock(self) -> Path:
        return self.root / ".setup.lock"


@dataclasses.dataclass(frozen=True)
class KernelInfo:
    """An unpacked Debian kernel: its package, release string, image and module tree."""

    package: str
    version: str
    root: Path

    @property
    def vmlinuz(self) -> Path:
        return self.root / "boot" / f"vmlinuz-{self.version}"

    @property
    def moddir(self) -> Path:
        return self.root / "lib" / "modules" / self.version

    def problems(self) -> list[str]:
        """What is missing from this unpacked kernel (empty when usable)."""
        out = []
        if not self.vmlinuz.is_file():
            out.append(f"kernel image {self.vmlinuz} missing")
        out += [f"module {m} missing from {self.moddir}" for m in REQUIRED_MODULES
                if not (self.moddir / m).is_file()]
        if not (self.moddir / "modules.dep").is_file():
            out.append(f"{self.moddir}/modules.dep missing (depmod did not run)")
        return out


@dataclasses.dataclass(frozen=True)
class VmConfig:
    """One VM run: interfaces to create, limits and the folders shared read-write."""

    n_vcan: int = 3
    mtus: tuple[int, ...] = (CANFD_MTU,)
    timeout_s: float = 600.0
    boot_timeout_s: float = 300.0
    memory: str = "2G"
    cpus: int = 2
    rwdirs: tuple[Path, ...] = ()
    env: tuple[tuple[str, str], ...] = ()
    keep_run_dir: bool = False
    fast_fs: bool = True

    def interface_mtus(self) -> list[tuple[str, int]]:
        """(name, MTU) of every vcan interface; one MTU applies to all, else one each."""
        if self.n_vcan < 1:
            raise ConfigError(f"--vcan must be at least 1, got {self.n_vcan}")
        for mtu in self.mtus:
            if mtu not in (CAN_MTU, CANFD_MTU):
                raise ConfigError(f"vcan MTU {mtu} is neither {CAN_MTU} (classical) nor "
                                  f"{CANFD_MTU} (CAN FD)")
        if len(self.mtus) == 1:
            mtus = self.mtus * self.n_vcan
        elif len(self.mtus) == self.n_vcan:
            mtus = self.mtus
        else:
            raise ConfigError(f"--mtu lists {len(self.mtus)} values for {self.n_vcan} vcan "
                              "interfaces: give one value for all or one per interface")
        return [(f"vcan{i}", mtu) for i, mtu in enumerate(mtus)]


@dataclasses.dataclass(frozen=True)
class VmResult:
    """What came back from the guest, with the host-side timings."""

    exit_code: int
    stdout: str
    stderr: str
    boot_s: float
    command_s: float
    total_s: float
    run_dir: Path
    console_log: Path

    @property
    def overhead_s(self) -> float:
        """Wall time the VM added around the command (boot, setup, shutdown)."""
        return self.total_s - self.command_s


@dataclasses.dataclass(frozen=True)
class JunitCounts:
    """Test counts from a pytest junit xml."""

    tests: int
    failures: int
    errors: int
    skipped: int

    @property
    def executed(self) -> int:
        return self.tests - self.skipped

    @property
    def passed(self) -> int:
        return self.tests - self.skipped - self.failures - self.errors


def _log(msg: str) -> None:
    print(f"{LOG_PREFIX} {msg}", file=sys.stderr, flush=True)


def cache_root(env: Mapping[str, str] | None = None) -> Path:
    """The cache folder: $HIL_VM_CACHE, else $XDG_CACHE_HOME/hil-vm, else ~/.cache/hil-vm."""
    env = os.environ if env is None else env
    if env.get("HIL_VM_CACHE"):
        return Path(env["HIL_VM_CACHE"]).expanduser().resolve()
    base = env.get("XDG_CACHE_HOME") or str(Path(env.get("HOME", str(Path.home()))) / ".cache")
    return (Path(base).expanduser() / "hil-vm").resolve()


def project_venv(env: Mapping[str, str] | None = None) -> Path:
    """The project's venv the guest runs with: the one running this tool, else $HIL_VENV, else .venv."""
    env = os.environ if env is None else env
    if sys.prefix != sys.base_prefix:
        return Path(sys.prefix)
    return Path(env.get("HIL_VENV") or REPO_ROOT / ".venv").resolve()


def _run(cmd: Sequence[str], timeout_s: float, what: str, *,
         cwd: Path | None = None, env: Mapping[str, str] | None = None,
         check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run a host command with a deadline; failures become a VmError naming the step."""
    try:
        proc = subprocess.run(list(cmd), cwd=cwd, env=None if env is None else dict(env),
                              stdin=subprocess.DEVNULL, capture_output=True, text=True,
                              timeout=timeout_s, check=False)
    except FileNotFoundError as exc:
        raise VmError(f"{what}: {cmd[0]} not found ({exc})") from exc
    except subprocess.TimeoutExpired as exc:
        raise VmTimeoutError(f"{what}: `{shlex.join(cmd)}` did not finish within "
                             f"{timeout_s:.0f} s") from exc
    if check and proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-15:]
        raise VmError(f"{what}: `{shlex.join(cmd)}` exited {proc.returncode}:\n  "
                      + "\n  ".join(tail))
    return proc


def dpkg_installed(packages: Sequence[str], timeout_s: float = 30.0) -> dict[str, str | None]:
    """Installed version of each Debian package, None where it is not installed."""
    if shutil.which("dpkg-query") is None:
        raise VmError("dpkg-query not found: the VM runner needs a Debian/Ubuntu host "
                      f"(it installs {', '.join(DEBIAN_PACKAGES)} with apt-get)")
    out: dict[str, str | None] = {}
    for pkg in packages:
        proc = _run(["dpkg-query", "-W", "-f=${Status}\t${Version}", pkg], timeout_s,
                    "dpkg-query", check=False)
        status, _, version = proc.stdout.partition("\t")
        out[pkg] = version if proc.returncode == 0 and status.endswith(" installed") else None
    return out


def missing_host_tools(path: str | None = None) -> dict[str, str]:
    """Host binaries the VM needs that are not on `path` (default $PATH) -> their package."""
    return {tool: pkg for tool, pkg in HOST_TOOLS.items() if shutil.which(tool, path=path) is None}


def require_host_tools(path: str | None = None) -> None:
    """Fail with the install command when qemu (or another host tool) is not on PATH."""
    missing = missing_host_tools(path)
    if missing:
        names = ", ".join(f"{tool} (Debian package {pkg})" for tool, pkg in missing.items())
        pkgs = " ".join(sorted(set(missing.values())))
        raise VmError(f"not found on PATH: {names}. Install with "
                      f"`apt-get install --no-install-recommends {pkgs}` or run "
                      "`python tools/vcan_vm.py setup` as root")


def read_kernel_record(layout: CacheLayout) -> KernelInfo | None:
    """The cached kernel if its record is there and of this cache format, else None."""
    try:
        data = json.loads(layout.kernel_record.read_text())
    except (OSError, ValueError):
        return None
    if data.get("format") != CACHE_FORMAT:
        return None
    return KernelInfo(package=data["package"], version=data["version"],
                      root=layout.kernels / data["version"])


@dataclasses.dataclass(frozen=True)
class CacheStatus:
    """What a run would still have to install or fetch (all empty: a cache hit)."""

    missing_packages: tuple[str, ...]
    virtme_ng_ok: bool
    kernel: KernelInfo | None
    kernel_problems: tuple[str, ...]

    @property
    def complete(self) -> bool:
        return (not self.missing_packages and self.virtme_ng_ok and self.kernel is not None
                and not self.kernel_problems)


def cache_status(layout: CacheLayout,
                 installed: Callable[[Sequence[str]], Mapping[str, str | None]] = dpkg_installed,
                 ) -> CacheStatus:
    """Inspect packages, virtme-ng venv and kernel without changing anything."""
    versions = installed(DEBIAN_PACKAGES)
    kernel = read_kernel_record(layout)
    problems = tuple(kernel.problems()) if kernel else ("no kernel cached",)
    return CacheStatus(
        missing_packages=tuple(p for p in DEBIAN_PACKAGES if versions.get(p) is None),
        virtme_ng_ok=layout.venv_stamp.is_file() and layout.vng.is_file(),
        kernel=kernel, kernel_problems=problems)


@contextlib.contextmanager
def _setup_lock(layout: CacheLayout, timeout_s: float) -> Iterator[None]:
    """Serialise set-up between concurrent runner processes sharing one cache."""
    layout.root.mkdir(parents=True, exist_ok=True)
    with open(layout.lock, "w") as fh:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError as exc:
                if time.monotonic() > deadline:
                    raise VmTimeoutError(f"another runner held {layout.lock} for over "
                                         f"{timeout_s:.0f} s") from exc
                time.sleep(0.5)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _apt_env() -> dict[str, str]:
    return {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}


class _AptLists:
    """Runs `apt-get update` at most once per set-up, and only when something is fetched."""

    def __init__(self, timeouts: Timeouts) -> None:
        self.timeouts = timeouts
        self.done = False

    def ensure(self) -> None:
        if not self.done:
            _log("apt-get update")
            _run(["apt-get", "update"], self.timeouts.apt_update_s, "apt-get update",
                 env=_apt_env())
            self.done = True


def _require_root(what: str, hint: str) -> None:
    if os.geteuid() != 0:
        raise VmError(f"{what} needs root; run as root: {hint}")


def ensure_debian_packages(timeouts: Timeouts, apt: _AptLists) -> list[str]:
    """Install the missing Debian packages; returns the ones installed."""
    missing = [p for p, v in dpkg_installed(DEBIAN_PACKAGES).items() if v is None]
    if not missing:
        return []
    cmd = ["apt-get", "install", "-y", "--no-install-recommends", *missing]
    _require_root("installing Debian packages", shlex.join(cmd))
    apt.ensure()
    _log(f"installing Debian packages: {' '.join(missing)}")
    _run(cmd, timeouts.apt_install_s, "apt-get install", env=_apt_env())
    still = [p for p, v in dpkg_installed(missing).items() if v is None]
    if still:
        raise VmError(f"apt-get install finished but {', '.join(still)} is not installed")
    return missing


def ensure_virtme_ng(layout: CacheLayout, timeouts: Timeouts) -> bool:
    """Create the cache venv with virtme-ng; returns True when it had to install."""
    if layout.venv_stamp.is_file() and layout.vng.is_file():
        return False
    _log(f"installing virtme-ng {VIRTME_NG_VERSION} into {layout.venv}")
    shutil.rmtree(layout.venv, ignore_errors=True)
    _run([sys.executable, "-m", "venv", str(layout.venv)], timeouts.pip_s, "python -m venv")
    _run([str(layout.venv / "bin" / "python"), "-m", "pip", "install", "-q",
          "--disable-pip-version-check", f"virtme-ng=={VIRTME_NG_VERSION}"],
         timeouts.pip_s, "pip install virtme-ng")
    if not layout.vng.is_file():
        raise VmError(f"pip installed virtme-ng but {layout.vng} is missing")
    layout.venv_stamp.touch()
    return True


_DEPENDS_RE = re.compile(r"^\s*Depends:\s*(linux-image-\S+)\s*$", re.MULTILINE)


def resolve_kernel_package(timeouts: Timeouts, apt: _AptLists) -> str:
    """The versioned kernel package behind linux-image-amd64 ($HIL_VM_KERNEL_PACKAGE wins)."""
    pinned = os.environ.get("HIL_VM_KERNEL_PACKAGE")
    if pinned:
        return pinned
    for attempt in range(2):
        proc = _run(["apt-cache", "depends", KERNEL_META_PACKAGE], timeouts.probe_s,
                    "apt-cache depends", check=False)
        found = _DEPENDS_RE.findall(proc.stdout)
        if found:
            return str(found[0])
        if attempt == 0:
            apt.ensure()
    raise VmError(f"apt-cache knows no {KERNEL_META_PACKAGE}: is a Debian main archive in "
                  "the apt sources? Or set HIL_VM_KERNEL_PACKAGE=linux-image-<version>-amd64")


def ensure_kernel(layout: CacheLayout, timeouts: Timeouts, apt: _AptLists) -> tuple[KernelInfo, bool]:
    """Download and unpack a Debian kernel into the cache; (kernel, True if it had to)."""
    cached = read_kernel_record(layout)
    if cached is not None and not cached.problems():
        return cached, False
    package = resolve_kernel_package(timeouts, apt)
    layout.downloads.mkdir(parents=True, exist_ok=True)
    for old in layout.downloads.glob("*.deb"):
        old.unlink()
    _log(f"downloading {package}")
    proc = _run(["apt-get", "download", package], timeouts.download_s, "apt-get download",
                cwd=layout.downloads, check=False)
    if proc.returncode != 0:
        apt.ensure()
        _run(["apt-get", "download", package], timeouts.download_s, "apt-get download",
             cwd=layout.downloads)
    debs = sorted(layout.downloads.glob("*.deb"))
    if len(debs) != 1:
        raise VmError(f"apt-get download {package} left {len(debs)} .deb files in "
                      f"{layout.downloads}, expected 1")
    layout.kernels.mkdir(parents=True, exist_ok=True)
    # Unpack beside the final place and rename: an interrupted unpack is never mistaken
    # for a cached kernel.
    tmp = Path(tempfile.mkdtemp(prefix=".unpack-", dir=layout.kernels))
    try:
        _log(f"unpacking {debs[0].name}")
        _run(["dpkg-deb", "-x", str(debs[0]), str(tmp)], timeouts.unpack_s, "dpkg-deb -x")
        versions = [p.name for p in (tmp / "lib" / "modules").glob("*") if p.is_dir()]
        if len(versions) != 1:
            raise VmError(f"{debs[0].name} holds {len(versions)} module trees "
                          f"({versions}), expected 1")
        version = versions[0]
        depmod = shutil.which("depmod") or "/usr/sbin/depmod"
        _run([depmod, "-a", "-b", str(tmp), version], timeouts.unpack_s, "depmod")
        final = layout.kernels / version
        shutil.rmtree(final, ignore_errors=True)
        tmp.rename(final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    kernel = KernelInfo(package=package, version=version, root=final)
    problems = kernel.problems()
    if problems:
        raise VmError(f"kernel {package} is not usable for vcan: {'; '.join(problems)}")
    layout.kernel_record.write_text(json.dumps(
        {"format": CACHE_FORMAT, "package": package, "version": version}, indent=1) + "\n")
    debs[0].unlink()
    return kernel, True


def setup(layout: CacheLayout, timeouts: Timeouts = Timeouts(),
          installed: Callable[[Sequence[str]], Mapping[str, str | None]] = dpkg_installed,
          ) -> tuple[KernelInfo, list[str]]:
    """Install and cache everything; returns the kernel and what was done (empty: cache hit)."""
    status = cache_status(layout, installed)
    if status.complete and status.kernel is not None:
        return status.kernel, []
    actions: list[str] = []
    apt = _AptLists(timeouts)
    with _setup_lock(layout, timeouts.lock_s):
        new_pkgs = ensure_debian_packages(timeouts, apt)
        if new_pkgs:
            actions.append("apt-get install " + " ".join(new_pkgs))
        if ensure_virtme_ng(layout, timeouts):
            actions.append(f"pip install virtme-ng=={VIRTME_NG_VERSION} into {layout.venv}")
        kernel, fetched = ensure_kernel(layout, timeouts, apt)
        if fetched:
            actions.append(f"download + unpack {kernel.package} into {kernel.root}")
    return kernel, actions


def guest_script(cfg: VmConfig, run_dir: Path, cmd: Sequence[str], *, venv: Path,
                 checkout: Path) -> str:
    """The shell script the guest runs: modules, vcan interfaces, then the command.

    Results go to files in the read-write `run_dir`: `booted` first (the host times the
    boot by it), `setup.log` / `setup_failed`, then `stdout`, `stderr`, `command_ns` and
    last `exit_code` (written via rename so the host never reads half a number).
    """
    if not cmd:
        raise ConfigError("no command given to run inside the VM")
    q = shlex.quote
    out = q(str(run_dir))
    links = []
    for name, mtu in cfg.interface_mtus():
        links.append(f"  ip link add dev {name} type vcan || return 1")
        links.append(f"  ip link set dev {name} mtu {mtu} || return 1")
        links.append(f"  ip link set dev {name} up || return 1")
    channels = ",".join(name for name, _ in cfg.interface_mtus())
    env = {
        "HOME": "/tmp/hil-home",  # the host's home is read-only in the guest
        "PATH": f"{venv / 'bin'}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "VIRTUAL_ENV": str(venv),
        "PYTHONPATH": str(checkout),
        "PYTHONDONTWRITEBYTECODE": "1",  # the checkout is read-only in the guest
        "MPLBACKEND": "Agg",
        "HIL_IN_VM": "1",
        "HIL_LOCKSTEP": "1",  # software emulation: no real time, only lock-step is valid
        "HIL_VM_OUT": str(run_dir),
        "HIL_VCAN_CHANNELS": channels,
        **dict(cfg.env),
    }
    exports = "\n".join(f"export {k}={q(v)}" for k, v in env.items())
    fast = _fast_fs_lines(cfg, run_dir, venv=venv, checkout=checkout) if cfg.fast_fs else ""
    timeout_s = max(1, round(cfg.timeout_s))
    return f"""#!/bin/sh
# Generated by tools/vcan_vm.py for one VM run; runs as root inside the guest.
out={out}
date +%s%N > "$out/booted"
vcan_setup() {{
  modprobe can || return 1
  modprobe can_raw || return 1
  modprobe vcan || return 1
{chr(10).join(links)}
  ip -details link show type vcan
}}
if ! vcan_setup > "$out/setup.log" 2>&1; then
  touch "$out/setup_failed"
  exit 0
fi
{fast}
{exports}
mkdir -p "$HOME"
cd {q(str(checkout))} || {{ echo "cannot cd to {checkout}" > "$out/setup.log"; touch "$out/setup_failed"; exit 0; }}
t0=$(date +%s%N)
timeout -k 10 {timeout_s} {shlex.join(cmd)} > "$out/stdout" 2> "$out/stderr" < /dev/null
rc=$?
t1=$(date +%s%N)
echo "$t0 $t1" > "$out/command_ns"
echo "$rc" > "$out/exit_code.tmp"
mv "$out/exit_code.tmp" "$out/exit_code"
sync
"""


def _fast_fs_lines(cfg: VmConfig, run_dir: Path, *, venv: Path, checkout: Path) -> str:
    """Guest shell lines: remount the extra root share cached and bind the Python trees.

    A bind over a folder hides the read-write shares below it, so a tree that holds one
    is left on the uncached root. Failure only costs speed: it is logged, not fatal.
    """
    writable = [run_dir, *cfg.rwdirs]
    trees: list[Path] = []
    for tree in (checkout, venv, Path(sys.base_prefix)):
        tree = tree.resolve()
        if any(w == tree or tree in w.parents for w in writable):
            continue
        if any(t == tree or t in tree.parents for t in trees):
            continue  # already inside a bound tree
        trees.append(tree)
    q = shlex.quote
    binds = "\n".join(f"  mount --bind {q(FAST_FS_GUEST + str(t))} {q(str(t))} || ok=0"
                       for t in trees)
    return f"""fast_fs() {{
  tag=$(awk '$2=="{FAST_FS_GUEST}" {{print $1}}' /proc/mounts)
  [ -n "$tag" ] || return 1
  umount {FAST_FS_GUEST} || return 1
  mount -t 9p -o trans=virtio,version=9p2000.L,cache=loose,ro,access=any,msize=512000 \
    "$tag" {FAST_FS_GUEST} || return 1
  ok=1
{binds}
  [ "$ok" = 1 ]
}}
fast_fs >> "$out/setup.log" 2>&1 || echo "cached 9p share not used (slower imports)" >> "$out/setup.log"
"""


def vng_command(layout: CacheLayout, kernel: KernelInfo, cfg: VmConfig, run_dir: Path,
                checkout: Path) -> list[str]:
    """The `vng` invocation: the cached kernel, no KVM, root, only `run_dir` (+ cfg) writable."""
    cmd = [str(layout.vng), "--run", str(kernel.vmlinuz), "--disable-kvm", "--user", "root",
           "--verbose", "--cpus", str(cfg.cpus), "--memory", cfg.memory,
           "--cwd", str(checkout), "--rwdir", str(run_dir)]
    for d in cfg.rwdirs:
        cmd += ["--rwdir", str(d)]
    if cfg.fast_fs:
        cmd += ["--rodir", f"{FAST_FS_GUEST}=/"]
    cmd += ["--exec", f"sh {shlex.quote(str(run_dir / 'guest.sh'))}"]
    return cmd


def make_run_dir(layout: CacheLayout) -> Path:
    """A fresh result folder (the guest's only writable share); old ones are pruned."""
    layout.runs.mkdir(parents=True, exist_ok=True)
    old = sorted(layout.runs.glob("run-*"), key=lambda p: p.stat().st_mtime)
    for stale in old[:-10]:  # keep the last failures around for a look
        shutil.rmtree(stale, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix="run-", dir=layout.runs))


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    """Stop vng and the qemu it started (its own session), TERM then KILL."""
    for sig, grace_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=grace_s)
            return
        except subprocess.TimeoutExpired:
            continue


def _console_tail(console: Path, n: int = 25) -> str:
    try:
        lines = console.read_text(errors="replace").splitlines()
    except OSError:
        return "(no console log)"
    return "\n  ".join(lines[-n:])


def run_in_vm(cmd: Sequence[str], cfg: VmConfig, *, layout: CacheLayout | None = None,
              run_dir: Path | None = None, timeouts: Timeouts = Timeouts(),
              checkout: Path = REPO_ROOT, venv: Path | None = None) -> VmResult:
    """Boot the VM, create the vcan interfaces, run `cmd` in the checkout; its exit code and output.

    Raises VmTimeoutError when the boot or the command exceeds its deadline and VmError
    when the VM cannot start or the guest never reports back (console log path given).
    """
    layout = layout or CacheLayout(cache_root())
    venv = venv or project_venv()
    kernel, actions = setup(layout, timeouts)
    for action in actions:
        _log(f"set-up: {action}")
    require_host_tools()
    if not (venv / "bin" / "python").exists():
        raise VmError(f"project venv {venv} has no bin/python: run tools/run test (or "
                      "python3 -m venv .venv && .venv/bin/pip install -e .[dev]) first")
    run_dir = run_dir or make_run_dir(layout)
    (run_dir / "guest.sh").write_text(guest_script(cfg, run_dir, cmd, venv=venv,
                                                   checkout=checkout))
    console = run_dir / "console.log"
    env = {**os.environ, "PATH": f"{layout.venv / 'bin'}:{os.environ.get('PATH', '')}"}
    vng = vng_command(layout, kernel, cfg, run_dir, checkout)
    t_start = time.monotonic()
    t_booted: float | None = None
    with open(console, "wb") as console_fh:
        proc = subprocess.Popen(vng, stdin=subprocess.DEVNULL, stdout=console_fh,
                                stderr=subprocess.STDOUT, cwd=checkout, env=env,
                                start_new_session=True)
        try:
            while proc.poll() is None:
                now = time.monotonic()
                if t_booted is None and (run_dir / "booted").exists():
                    t_booted = now
                if t_booted is None and now - t_start > cfg.boot_timeout_s:
                    raise VmTimeoutError(
                        f"the VM did not boot within {cfg.boot_timeout_s:.0f} s (raise "
                        f"--boot-timeout on a loaded machine); console log {console}:\n  "
                        + _console_tail(console))
                if t_booted is not None and now - t_booted > cfg.timeout_s + timeouts.shutdown_s:
                    raise VmTimeoutError(
                        f"the command in the VM ran past --timeout {cfg.timeout_s:.0f} s and "
                        f"the guest did not stop it; console log {console}")
                time.sleep(0.1)
        finally:
            if proc.poll() is None:
                _kill_group(proc)
    total_s = time.monotonic() - t_start
    if t_booted is None and (run_dir / "booted").exists():
        t_booted = time.monotonic()  # booted and finished between two polls
    if (run_dir / "setup_failed").exists():
        raise VmError("setting up vcan in the guest failed (modprobe / ip link):\n  "
                      + (run_dir / "setup.log").read_text(errors="replace").strip()
                      .replace("\n", "\n  ") + f"\nconsole log {console}")
    exit_file = run_dir / "exit_code"
    if not exit_file.exists():
        where = "before the guest finished booting" if t_booted is None else \
            "without reporting the command's exit code (guest crash or out of memory?)"
        raise VmError(f"vng exited {proc.returncode} {where}; console log {console}:\n  "
                      + _console_tail(console))
    exit_code = int(exit_file.read_text().strip())
    t0_ns, t1_ns = (int(x) for x in (run_dir / "command_ns").read_text().split())
    result = VmResult(
        exit_code=exit_code,
        stdout=(run_dir / "stdout").read_text(errors="replace"),
        stderr=(run_dir / "stderr").read_text(errors="replace"),
        boot_s=(t_booted - t_start) if t_booted is not None else float("nan"),
        command_s=(t1_ns - t0_ns) / 1e9, total_s=total_s, run_dir=run_dir,
        console_log=console)
    if exit_code == 124:
        _log(f"the command hit --timeout {cfg.timeout_s:.0f} s inside the VM (exit 124)")
    return result


def parse_junit(path: Path) -> JunitCounts:
    """Count test cases in a pytest junit xml; a skipped case is not executed."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise VmError(f"cannot read the junit xml {path}: {exc}") from exc
    tests = failures = errors = skipped = 0
    for case in root.iter("testcase"):
        tests += 1
        if case.find("skipped") is not None:
            skipped += 1
        elif case.find("failure") is not None:
            failures += 1
        elif case.find("error") is not None:
            errors += 1
    return JunitCounts(tests=tests, failures=failures, errors=errors, skipped=skipped)


def pytest_verdict(pytest_exit: int, counts: JunitCounts | None) -> tuple[bool, str]:
    """Did the vcan suite pass? Fails on any pytest failure, on exit 5 and on zero executed."""
    if pytest_exit == 5:
        return False, "pytest collected no vcan tests (exit 5)"
    if counts is None:
        return False, f"pytest exited {pytest_exit} and wrote no junit xml"
    if pytest_exit != 0:
        return False, (f"pytest exited {pytest_exit}: {counts.failures} failed, "
                       f"{counts.errors} errors")
    if counts.executed == 0:
        return False, f"zero vcan tests executed ({counts.skipped} skipped)"
    return True, f"{counts.executed} vcan tests executed"


def pytest_command(venv: Path, junit: Path, args: Sequence[str]) -> list[str]:
    """`python -m pytest -m vcan` as run in the guest: no cache writes, junit into the rw dir."""
    return [str(venv / "bin" / "python"), "-m", "pytest", "-m", "vcan", "-p", "no:cacheprovider",
            f"--junitxml={junit}", *args]


def _parse_mtus(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--mtu takes 16, 72 or a comma list, got {text!r}") from exc


def _parse_env(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--env takes KEY=VALUE, got {text!r}")
    return key, value


def _add_vm_options(p: argparse.ArgumentParser, *, n_vcan: int, mtu: str, timeout_s: float) -> None:
    p.add_argument("--vcan", type=int, default=n_vcan, metavar="N",
                   help=f"create vcan0..vcan<N-1> (default {n_vcan})")
    p.add_argument("--mtu", type=_parse_mtus, default=_parse_mtus(mtu),
                   help=f"MTU of the interfaces, 72 (CAN FD) or 16 (classical): one value for "
                        f"all or a comma list, one per interface (default {mtu})")
    p.add_argument("--timeout", type=float, default=timeout_s, metavar="S",
                   help=f"deadline of the command inside the VM (default {timeout_s:.0f} s)")
    p.add_argument("--boot-timeout", type=float, default=Timeouts().boot_s, metavar="S",
                   help="deadline from start to the guest running the script")
    p.add_argument("--memory", default="2G", help="guest memory (qemu -m, default 2G)")
    p.add_argument("--cpus", type=int, default=2, help="guest vCPUs (default 2)")
    p.add_argument("--rwdir", type=Path, action="append", default=[],
                   help="extra host folder shared read-write (repeatable)")
    p.add_argument("--env", type=_parse_env, action="append", default=[], metavar="KEY=VALUE",
                   help="extra environment variable for the command (repeatable)")
    p.add_argument("--keep", action="store_true", help="keep the run folder even on success")
    p.add_argument("--no-fast-fs", dest="fast_fs", action="store_false",
                   help="do not use the cached 9p share for the checkout and Python trees")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tools/vcan_vm.py", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("setup", help="install and cache qemu, the kernel and virtme-ng (no boot)")
    sub.add_parser("check", help="report what is installed and cached; exit 1 if incomplete")
    run = sub.add_parser("run", help="run CMD inside the VM; exit with its exit code")
    _add_vm_options(run, n_vcan=3, mtu="72", timeout_s=600.0)
    run.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD [ARGS...]")
    pyt = sub.add_parser("pytest", help="run `pytest -m vcan` inside the VM (the CI path)")
    # vcan3 is classical-only so the suite can check that CAN FD frames are refused there.
    _add_vm_options(pyt, n_vcan=4, mtu="72,72,72,16", timeout_s=1800.0)
    pyt.epilog = ("Arguments the runner does not know go to pytest unchanged; after `--`, all "
                  "of them do (e.g. `pytest -- --timeout 30`).")
    return parser


def vm_config(args: argparse.Namespace) -> VmConfig:
    cfg = VmConfig(n_vcan=args.vcan, mtus=tuple(args.mtu), timeout_s=args.timeout,
                   boot_timeout_s=args.boot_timeout, memory=args.memory, cpus=args.cpus,
                   rwdirs=tuple(p.resolve() for p in args.rwdir), env=tuple(args.env),
                   keep_run_dir=args.keep, fast_fs=args.fast_fs)
    cfg.interface_mtus()  # validate before booting anything
    return cfg


def _strip_dashdash(argv: Sequence[str]) -> list[str]:
    return list(argv[1:]) if argv and argv[0] == "--" else list(argv)


def parse_args(argv: Sequence[str] | None = None) -> tuple[argparse.Namespace, list[str]]:
    """(options, pytest args): for `pytest`, what the runner does not know goes to pytest."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command != "pytest" and extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if "--" in extra:
        extra.remove("--")  # the first one only: it ended the runner's own options
    return args, extra


def _cmd_check(layout: CacheLayout) -> int:
    print(f"cache dir: {layout.root}")
    versions = dpkg_installed(DEBIAN_PACKAGES)
    for pkg, ver in versions.items():
        print(f"  debian {pkg:16s} {ver or 'MISSING'}")
    qemu = shutil.which("qemu-system-x86_64")
    if qemu:
        out = _run([qemu, "--version"], Timeouts().probe_s, "qemu --version", check=False)
        print(f"  qemu: {qemu} ({out.stdout.splitlines()[0] if out.stdout else '?'})")
    status = cache_status(layout)
    print(f"  virtme-ng {VIRTME_NG_VERSION}: "
          f"{layout.venv if status.virtme_ng_ok else 'MISSING'}")
    if status.kernel is not None and not status.kernel_problems:
        print(f"  kernel: {status.kernel.package} ({status.kernel.version}) at {status.kernel.root}")
    else:
        print(f"  kernel: MISSING ({'; '.join(status.kernel_problems)})")
    print(f"  project venv: {project_venv()}")
    print("ready" if status.complete else "incomplete: run `python tools/vcan_vm.py setup`")
    return 0 if status.complete else 1


def _finish_run_dir(result: VmResult, keep: bool, ok: bool) -> None:
    if ok and not keep:
        shutil.rmtree(result.run_dir, ignore_errors=True)
    else:
        _log(f"run folder kept: {result.run_dir} (console log {result.console_log})")


def _timing_line(result: VmResult) -> str:
    return (f"boot {result.boot_s:.1f} s, command {result.command_s:.1f} s, "
            f"total {result.total_s:.1f} s (VM overhead {result.overhead_s:.1f} s)")


def main(argv: Sequence[str] | None = None) -> int:
    args, pytest_args = parse_args(argv)
    layout = CacheLayout(cache_root())
    try:
        if args.command == "check":
            return _cmd_check(layout)
        if args.command == "setup":
            kernel, actions = setup(layout)
            for action in actions:
                print(f"did: {action}")
            if not actions:
                print("cache hit: nothing to install, download or unpack")
            print(f"ready: kernel {kernel.version} ({kernel.package}), cache {layout.root}")
            return 0
        cfg = vm_config(args)
        if args.command == "run":
            cmd = _strip_dashdash(args.cmd)
            if not cmd:
                raise ConfigError("run needs a command: tools/vcan_vm.py run -- CMD [ARGS]")
            result = run_in_vm(cmd, cfg, layout=layout)
            sys.stdout.write(result.stdout)
            sys.stderr.write(result.stderr)
            _log(f"exit {result.exit_code}; {_timing_line(result)}")
            _finish_run_dir(result, cfg.keep_run_dir, result.exit_code == 0)
            return result.exit_code
        # pytest
        run_dir = make_run_dir(layout)
        junit = run_dir / "junit.xml"
        venv = project_venv()
        result = run_in_vm(pytest_command(venv, junit, pytest_args),
                           cfg, layout=layout, run_dir=run_dir, venv=venv)
        sys.stderr.write(result.stderr)
        sys.stdout.write(result.stdout)
        sys.stdout.flush()
        counts = parse_junit(junit) if junit.exists() else None
        ok, reason = pytest_verdict(result.exit_code, counts)
        _log(f"{'PASS' if ok else 'FAIL'}: {reason}; {_timing_line(result)}")
        _finish_run_dir(result, cfg.keep_run_dir, ok)
        if counts is not None:
            # The plain closing line CI summaries read: the VM's own count, last.
            print(f"vcan: {counts.passed} passed, {counts.failures + counts.errors} failed, "
                  f"{counts.skipped} skipped", flush=True)
        return 0 if ok else 1
    except HilError as exc:
        _log(f"error: {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
