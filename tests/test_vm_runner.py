"""Host-side tests of the qemu VM runner (tools/vcan_vm.py): no boot except the one `vm` test.

The runner's pieces are checked where they can be without a VM: argument parsing, the junit
counting that makes CI fail on zero vcan tests, cache-hit detection (a complete cache runs
no subprocess at all), the generated guest script (executed here with stand-in `modprobe`
and `ip`, so its result-file protocol is exercised for real), and the error when qemu is
not on PATH. One end-to-end test boots the VM (`vm`, `slow`).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parent.parent


def _load_tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("vcan_vm", REPO / "tools" / "vcan_vm.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["vcan_vm"] = mod  # dataclasses resolve their module by name
    spec.loader.exec_module(mod)
    return mod


vm = _load_tool()


# --- argument parsing -------------------------------------------------------------------

def test_run_arguments() -> None:
    args, extra = vm.parse_args(["run", "--vcan", "2", "--timeout", "30", "--mtu", "72,16",
                                 "--", "echo", "-n", "hi"])
    assert extra == []
    assert vm._strip_dashdash(args.cmd) == ["echo", "-n", "hi"]
    cfg = vm.vm_config(args)
    assert cfg.timeout_s == 30.0 and cfg.interface_mtus() == [("vcan0", 72), ("vcan1", 16)]


def test_run_rejects_unknown_option_before_the_command() -> None:
    with pytest.raises(SystemExit):
        vm.parse_args(["run", "--bogus", "--", "true"])


def test_pytest_arguments_pass_through() -> None:
    args, extra = vm.parse_args(["pytest", "--vcan", "4", "-k", "fd and not slow", "-x"])
    assert args.vcan == 4 and extra == ["-k", "fd and not slow", "-x"]
    # The default layout: three CAN FD buses and one classical (for the MTU-refusal test).
    assert vm.vm_config(args).interface_mtus() == [("vcan0", 72), ("vcan1", 72),
                                                   ("vcan2", 72), ("vcan3", 16)]
    # After `--` even options the runner knows go to pytest.
    args, extra = vm.parse_args(["pytest", "--", "--timeout", "5", "tests/test_vcan_smoke.py"])
    assert args.timeout == 1800.0 and extra == ["--timeout", "5", "tests/test_vcan_smoke.py"]


@pytest.mark.parametrize(("n", "mtus", "message"), [
    (0, (72,), "at least 1"), (2, (72, 72, 16), "one per interface"), (1, (50,), "classical")])
def test_bad_interface_layouts(n: int, mtus: tuple[int, ...], message: str) -> None:
    with pytest.raises(vm.ConfigError, match=message):
        vm.VmConfig(n_vcan=n, mtus=mtus).interface_mtus()


def test_pytest_command_never_writes_the_checkout(tmp_path: Path) -> None:
    cmd = vm.pytest_command(Path("/v"), tmp_path / "junit.xml", ["-x"])
    assert cmd[:3] == ["/v/bin/python", "-m", "pytest"]
    assert cmd[cmd.index("-m", 3) + 1] == "vcan"
    assert cmd[cmd.index("-p") + 1] == "no:cacheprovider"
    assert f"--junitxml={tmp_path / 'junit.xml'}" in cmd and cmd[-1] == "-x"


def test_vng_shares_only_the_run_dir_read_write(tmp_path: Path) -> None:
    layout = vm.CacheLayout(tmp_path / "cache")
    kernel = vm.KernelInfo("linux-image-x", "6.1.0-1-amd64", tmp_path / "k")
    cfg = vm.VmConfig(rwdirs=(tmp_path / "extra",), cpus=1, memory="1G")
    cmd = vm.vng_command(layout, kernel, cfg, tmp_path / "run", REPO)
    assert "--disable-kvm" in cmd and cmd[cmd.index("--run") + 1] == str(kernel.vmlinuz)
    rw = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--rwdir"]
    assert rw == [str(tmp_path / "run"), str(tmp_path / "extra")]
    assert cmd[-2:] == ["--exec", f"sh {tmp_path / 'run' / 'guest.sh'}"]


# --- junit counting: zero vcan tests is a failure -----------------------------------------

def _junit(tmp_path: Path, cases: str) -> Path:
    path = tmp_path / "junit.xml"
    path.write_text(f'<?xml version="1.0"?><testsuites><testsuite name="pytest">{cases}'
                    "</testsuite></testsuites>")
    return path


def test_junit_counts(tmp_path: Path) -> None:
    cases = ('<testcase name="a"/><testcase name="b"><skipped message="x"/></testcase>'
             '<testcase name="c"><failure message="boom"/></testcase>'
             '<testcase name="d"><error message="setup"/></testcase><testcase name="e"/>')
    counts = vm.parse_junit(_junit(tmp_path, cases))
    assert (counts.tests, counts.skipped, counts.failures, counts.errors) == (5, 1, 1, 1)
    assert counts.executed == 4 and counts.passed == 2


def test_zero_executed_fails_even_with_pytest_exit_0(tmp_path: Path) -> None:
    none = vm.parse_junit(_junit(tmp_path, ""))
    assert vm.pytest_verdict(0, none) == (False, "zero vcan tests executed (0 skipped)")
    all_skipped = vm.parse_junit(_junit(tmp_path, '<testcase name="a"><skipped/></testcase>'))
    ok, reason = vm.pytest_verdict(0, all_skipped)
    assert not ok and "zero vcan tests executed (1 skipped)" in reason


def test_verdicts(tmp_path: Path) -> None:
    two = vm.parse_junit(_junit(tmp_path, '<testcase name="a"/><testcase name="b"/>'))
    assert vm.pytest_verdict(0, two) == (True, "2 vcan tests executed")
    assert vm.pytest_verdict(5, two)[0] is False  # "no tests collected" is a failure
    assert "exit 5" in vm.pytest_verdict(5, None)[1]
    assert vm.pytest_verdict(1, two)[0] is False
    assert vm.pytest_verdict(0, None)[0] is False  # no junit: nothing proves tests ran


def test_unreadable_junit_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "junit.xml").write_text("<testsuites><testsu")
    with pytest.raises(vm.VmError, match="junit xml"):
        vm.parse_junit(tmp_path / "junit.xml")


# --- cache ------------------------------------------------------------------------------

def test_cache_root_from_environment(tmp_path: Path) -> None:
    assert vm.cache_root({"HIL_VM_CACHE": str(tmp_path / "c")}) == tmp_path / "c"
    assert vm.cache_root({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "hil-vm"
    assert vm.cache_root({"HOME": str(tmp_path)}) == tmp_path / ".cache" / "hil-vm"


def _fill_cache(layout: object, version: str = "6.1.0-99-amd64") -> None:
    root = layout.kernels / version  # type: ignore[attr-defined]
    (root / "boot").mkdir(parents=True)
    (root / "boot" / f"vmlinuz-{version}").write_bytes(b"kernel")
    mods = root / "lib" / "modules" / version
    for rel in vm.REQUIRED_MODULES:
        (mods / rel).parent.mkdir(parents=True, exist_ok=True)
        (mods / rel).write_bytes(b"ko")
    (mods / "modules.dep").write_text("")
    layout.kernel_record.write_text(json.dumps(  # type: ignore[attr-defined]
        {"format": vm.CACHE_FORMAT, "package": f"linux-image-{version}", "version": version}))
    layout.vng.parent.mkdir(parents=True)  # type: ignore[attr-defined]
    layout.vng.write_text("#!/bin/sh\n")  # type: ignore[attr-defined]
    layout.venv_stamp.touch()  # type: ignore[attr-defined]


def _all_installed(pkgs: object) -> dict[str, str]:
    return {p: "1.0" for p in pkgs}  # type: ignore[attr-defined]


def test_cache_hit_runs_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    layout = vm.CacheLayout(tmp_path)
    assert not vm.cache_status(layout, _all_installed).complete
    _fill_cache(layout)
    status = vm.cache_status(layout, _all_installed)
    assert status.complete and status.kernel.version == "6.1.0-99-amd64"

    def no_subprocess(*a: object, **k: object) -> None:
        raise AssertionError(f"a cache hit ran a subprocess: {a}")

    monkeypatch.setattr(vm, "_run", no_subprocess)
    monkeypatch.setattr(subprocess, "run", no_subprocess)
    kernel, actions = vm.setup(layout, installed=_all_installed)
    assert actions == [] and kernel.vmlinuz == tmp_path / "kernels" / "6.1.0-99-amd64" / \
        "boot" / "vmlinuz-6.1.0-99-amd64"


def test_cache_miss_detected(tmp_path: Path) -> None:
    layout = vm.CacheLayout(tmp_path)
    _fill_cache(layout)
    (layout.kernels / "6.1.0-99-amd64" / "lib/modules/6.1.0-99-amd64" /
     "kernel/drivers/net/can/vcan.ko").unlink()
    status = vm.cache_status(layout, _all_installed)
    assert not status.complete and any("vcan.ko" in p for p in status.kernel_problems)
    layout.venv_stamp.unlink()  # e.g. a different pinned virtme-ng version
    assert not vm.cache_status(layout, _all_installed).virtme_ng_ok

    def qemu_missing(pkgs: object) -> dict[str, str | None]:
        return {p: (None if p == "qemu-system-x86" else "1") for p in pkgs}  # type: ignore[attr-defined]

    assert vm.cache_status(layout, qemu_missing).missing_packages == ("qemu-system-x86",)


# --- qemu missing -------------------------------------------------------------------------

def test_missing_qemu_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(vm.VmError, match=r"qemu-system-x86_64 \(Debian package qemu-system-x86\)"):
        vm.require_host_tools(path=str(tmp_path))


def test_run_without_qemu_on_path_exits_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    layout = vm.CacheLayout(tmp_path / "cache")
    _fill_cache(layout)
    monkeypatch.setenv("HIL_VM_CACHE", str(layout.root))
    monkeypatch.setattr(vm, "dpkg_installed", _all_installed)
    monkeypatch.setattr(vm, "setup", lambda layout, timeouts=None: (
        vm.cache_status(layout, _all_installed).kernel, []))
    bin_dir = tmp_path / "bin"  # a PATH with the usual tools but no qemu
    bin_dir.mkdir()
    for tool in ("sh", "depmod", "busybox", "file"):
        (bin_dir / tool).symlink_to(shutil.which(tool) or "/bin/true")
    monkeypatch.setenv("PATH", str(bin_dir))
    assert vm.main(["run", "--", "true"]) == 2
    err = capsys.readouterr().err
    assert "qemu-system-x86_64" in err and "apt-get install --no-install-recommends qemu-system-x86" in err


# --- the guest script, run on the host with stand-ins for modprobe and ip -----------------

def _fake_tools(tmp_path: Path, ip_exit: int = 0) -> Path:
    bin_dir = tmp_path / "fakebin"
    bin_dir.mkdir()
    log = tmp_path / "calls.log"
    for tool, rc in (("modprobe", 0), ("ip", ip_exit)):
        (bin_dir / tool).write_text(f'#!/bin/sh\necho "{tool} $*" >> {log}\nexit {rc}\n')
        (bin_dir / tool).chmod(0o755)
    return bin_dir


def _run_guest_script(tmp_path: Path, cmd: list[str], ip_exit: int = 0) -> Path:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = vm.VmConfig(n_vcan=2, mtus=(72, 16), timeout_s=20)
    script = vm.guest_script(cfg, run_dir, cmd, venv=Path(sys.prefix), checkout=REPO)
    (run_dir / "guest.sh").write_text(script)
    env = {"PATH": f"{_fake_tools(tmp_path, ip_exit)}:{os.environ['PATH']}"}
    subprocess.run(["sh", str(run_dir / "guest.sh")], env=env, check=True, timeout=60)
    return run_dir


def test_guest_script_reports_exit_code_and_output(tmp_path: Path) -> None:
    run_dir = _run_guest_script(tmp_path, [
        "sh", "-c", 'echo "out $HIL_VCAN_CHANNELS $HIL_LOCKSTEP"; echo "err it\'s" >&2; exit 7'])
    assert (run_dir / "exit_code").read_text() == "7\n"
    assert (run_dir / "stdout").read_text() == "out vcan0,vcan1 1\n"
    assert (run_dir / "stderr").read_text() == "err it's\n"
    t0, t1 = (int(x) for x in (run_dir / "command_ns").read_text().split())
    assert 0 <= t1 - t0 < 60e9 and (run_dir / "booted").exists()
    calls = (tmp_path / "calls.log").read_text().splitlines()
    assert calls[:3] == ["modprobe can", "modprobe can_raw", "modprobe vcan"]
    assert "ip link set dev vcan0 mtu 72" in calls and "ip link set dev vcan1 mtu 16" in calls
    assert calls.index("ip link add dev vcan1 type vcan") < calls.index("ip link set dev vcan1 up")


def test_guest_script_setup_failure_is_reported(tmp_path: Path) -> None:
    run_dir = _run_guest_script(tmp_path, ["true"], ip_exit=2)
    assert (run_dir / "setup_failed").exists() and not (run_dir / "exit_code").exists()


def test_guest_script_enforces_the_timeout(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = vm.VmConfig(n_vcan=1, timeout_s=1)
    (run_dir / "guest.sh").write_text(vm.guest_script(cfg, run_dir, ["sleep", "30"],
                                                      venv=Path(sys.prefix), checkout=REPO))
    env = {"PATH": f"{_fake_tools(tmp_path)}:{os.environ['PATH']}"}
    subprocess.run(["sh", str(run_dir / "guest.sh")], env=env, check=True, timeout=30)
    assert (run_dir / "exit_code").read_text() == "124\n"  # coreutils timeout's code


# --- end to end: boots the VM ----------------------------------------------------------------

@pytest.mark.vm
@pytest.mark.slow
def test_run_in_vm_end_to_end() -> None:
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "vcan_vm.py"), "run", "--vcan", "2", "--mtu",
         "72,16", "--timeout", "300", "--", "sh", "-c",
         "cat /sys/class/net/vcan0/mtu /sys/class/net/vcan1/mtu; echo to-stderr >&2; "
         "test ! -e /sys/class/net/vcan2; exit 3"],
        capture_output=True, text=True, timeout=900, check=False)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout == "72\n16\n"  # the command's output only, no boot noise
    assert "to-stderr" in proc.stderr and "Linux version" not in proc.stdout + proc.stderr
