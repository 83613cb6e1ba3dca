"""`hil sweep` end to end: per-run metrics equal lone runs bit for bit, failed runs recorded,
resume after a kill (serial and LocalCluster) and with another `keep`, a LocalCluster of 2
workers, an external scheduler + 2 workers on 127.0.0.1 started and stopped here running the
same plan (rows equal bit for bit), one of them without the FMU so that it takes the
client's checked bytes, the CLI's --serial / --scheduler / --hil, and HIL runs over Zenoh
with one endpoint each. Runs are 0.1-1 s of simulated time."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from hil.errors import HilError
from hil.sweep.engine import EngineOptions, run_plan
from hil.sweep.runner import FmuRef, flat_metrics, resolve_fmu
from hil.sweep.spec import Plan, load_spec, plan_sweep, spec_from_dict

pytestmark = pytest.mark.fmu
REPO = Path(__file__).resolve().parent.parent


def _small(seeds: list[int], duration_s: float = 0.15, **sweep: Any) -> Plan:
    return plan_sweep(spec_from_dict({
        "sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc", "ic"], "noise_seeds": seeds,
                  "set": {"scenario.duration_s": duration_s}, **sweep},
        "parameters": {"plant.payload_mass_kg": {"values": [0.0, 3.0]}}}))


def _metrics_by_point(rows: Any) -> dict[tuple[Any, ...], dict[str, Any]]:
    out = {}
    for r in rows:
        key = (r["controller"], r["seed"], r["plant.payload_mass_kg"])
        out[key] = {k: v for k, v in r.items() if k not in ("wall_s", "cpu_s", "worker", "artifacts")}
    return out


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    def norm(v: Any) -> Any:
        return "nan" if isinstance(v, float) and math.isnan(v) else v
    return {k: norm(v) for k, v in a.items()} == {k: norm(v) for k, v in b.items()}


def test_serial_sweep_rows_equal_lone_runs_bit_for_bit(tmp_path: Path) -> None:
    from hil.apps._simulate import metrics_of, run_one
    from hil.sweep.runner import _peak_force

    plan = _small([3], keep="traces")
    out = run_plan(plan, tmp_path, EngineOptions(engine="serial"), progress=False)
    assert out.n_ran == 4 and out.n_failed == 0
    for row in out.rows:
        task = plan.tasks[row["run_key"]]
        trace = run_one(task.scenario, row["controller"])  # what `hil sim` runs
        alone = flat_metrics(metrics_of(task.scenario, row["controller"], trace), _peak_force(trace, task))
        assert _same({k: row[k] for k in alone}, alone)  # floats compared exactly (NaN = NaN)
        assert row["status"] == "ok" and row["wall_s"] > 0
        npz = tmp_path / row["artifacts"]
        import numpy as np

        with np.load(npz) as z:
            assert np.array_equal(z["tau_cmd_wire"], trace.tau_cmd_wire)
    # The table files hold the same rows.
    import pyarrow.parquet as pq

    table = pq.read_table(out.parquet).to_pylist()
    assert len(table) == 4 and table[0]["force_rms_error_n"] == out.rows[0]["force_rms_error_n"]
    assert (tmp_path / "results.csv").read_text().count("\n") == 5


def test_failed_runs_are_recorded_and_the_sweep_goes_on(tmp_path: Path) -> None:
    plan = plan_sweep(spec_from_dict({
        "sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"], "set": {"scenario.duration_s": 0.1}},
        "study": [
            # alpha1 = 1.5 is refused by the scenario loader; 6d from q = 0 (the wrist
            # singularity) fails inside the run.
            {"name": "a", "parameters": {"controller.alpha1": {"values": [0.7, 1.5]}}},
            {"name": "t", "parameters": {"controller.task": {"values": ["3d", "6d"]}}},
        ]}))
    out = run_plan(plan, tmp_path, EngineOptions(engine="serial"), progress=False)
    status = {(r["study"], r.get("controller.alpha1"), r.get("controller.task")): r for r in out.rows}
    assert status[("a", 0.7, None)]["status"] == "ok"
    assert status[("a", 1.5, None)]["status"] == "failed" and "alpha1" in status[("a", 1.5, None)]["error"]
    six = status[("t", None, '"6d"')]
    assert six["status"] == "failed" and six["error"] and math.isnan(six["force_rms_error_n"])
    assert status[("t", None, '"3d"')]["status"] == "ok"
    assert out.n_failed == 2
    # A failed run is a result too: a rerun does not retry it (use --fresh for that).
    again = run_plan(plan, tmp_path, EngineOptions(engine="serial"), progress=False)
    assert again.n_ran == 0 and again.n_failed == 2


def test_resume_honours_keep(tmp_path: Path) -> None:
    # keep is not part of the run key: a result stored with keep = "metrics" has no trace, so
    # a rerun with keep = "traces" runs it again; one stored with traces serves a metrics rerun.
    metrics = plan_sweep(spec_from_dict({
        "sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"], "set": {"scenario.duration_s": 0.1}},
        "parameters": {"plant.payload_mass_kg": {"values": [0.0, 3.0]}}}))
    traces = plan_sweep(spec_from_dict({
        "sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"], "keep": "traces",
                  "set": {"scenario.duration_s": 0.1}},
        "parameters": {"plant.payload_mass_kg": {"values": [0.0, 3.0]}}}))
    assert metrics.tasks.keys() == traces.tasks.keys()  # same runs, same keys
    first = run_plan(metrics, tmp_path, EngineOptions(engine="serial"), progress=False)
    assert first.n_ran == 2 and first.n_rerun_keep == 0
    assert not list((tmp_path / "runs").glob("*/trace.npz"))
    second = run_plan(traces, tmp_path, EngineOptions(engine="serial"), progress=False)
    assert second.n_ran == 2 and second.n_skipped == 0 and second.n_rerun_keep == 2
    for row in second.rows:
        assert (tmp_path / "runs" / row["run_key"] / "trace.npz").is_file()
        assert row["artifacts"] == f"runs/{row['run_key']}/trace.npz"
    assert json.loads((tmp_path / "sweep.json").read_text())["sessions"][-1]["rerun_for_keep"] == 2
    third = run_plan(metrics, tmp_path, EngineOptions(engine="serial"), progress=False)
    assert third.n_ran == 0 and third.n_skipped == 2 and third.n_rerun_keep == 0
    # A trace deleted by hand is noticed too.
    (tmp_path / "runs" / second.rows[0]["run_key"] / "trace.npz").unlink()
    fourth = run_plan(traces, tmp_path, EngineOptions(engine="serial"), progress=False)
    assert fourth.n_ran == 1 and fourth.n_rerun_keep == 1 and fourth.n_skipped == 1


def test_checksum_of_a_worker_fmu_is_checked(tmp_path: Path, arm_fmu_path: Path) -> None:
    good = FmuRef(sha256=hashlib.sha256(arm_fmu_path.read_bytes()).hexdigest(), client_path=str(arm_fmu_path))
    assert resolve_fmu(good).read_bytes() == arm_fmu_path.read_bytes()
    with pytest.raises(Exception, match="no FMU with SHA-256"):
        resolve_fmu(FmuRef(sha256="0" * 64, client_path=str(arm_fmu_path)))


def _cli(*args: str, **kw: Any) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "hil.cli", "sweep", *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)


@pytest.mark.slow
def test_resume_after_a_killed_sweep(tmp_path: Path) -> None:
    spec = tmp_path / "resume.toml"
    spec.write_text('[sweep]\nscenarios = ["plane_4_1"]\ncontrollers = ["iftc", "ic"]\n'
                    'noise_seeds = [1, 2, 3]\n[sweep.set]\n"scenario.duration_s" = 0.2\n')
    out = tmp_path / "out"
    proc = _cli(str(spec), "--serial", "--out", str(out), "--no-plots")
    runs = out / "runs"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and len(list(runs.glob("*.json"))) < 2:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = {p.name: p.stat().st_mtime_ns for p in runs.glob("*.json")}
    assert 2 <= len(done_before) < 6
    assert not (out / "results.parquet").exists()  # killed before the table
    proc = _cli(str(spec), "--serial", "--out", str(out), "--no-plots")
    text, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, text
    m = re.search(r"(\d+) run\(s\) on .*; (\d+) already done; 0 of 6 rows failed", text)
    assert m, text
    assert int(m.group(2)) == len(done_before) and int(m.group(1)) == 6 - len(done_before)
    # The finished runs were not run again.
    assert {p.name: p.stat().st_mtime_ns for p in runs.glob("*.json") if p.name in done_before} == done_before
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert len(rows) == 6 and {r["status"] for r in rows} == {"ok"}


# The plan the LocalCluster and the external-scheduler tests both run: 2 controllers x
# 2 payloads x 2 seeds, compared with the same plan run serially, bit for bit.
CLUSTER_SEEDS = [1, 2]


@pytest.fixture(scope="module")
def serial_reference(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[Any, ...], dict[str, Any]]:
    out = run_plan(_small(CLUSTER_SEEDS), tmp_path_factory.mktemp("serial"), EngineOptions(engine="serial"),
                   progress=False)
    assert out.n_ran == 8 and out.n_failed == 0
    return _metrics_by_point(out.rows)


@pytest.mark.slow
def test_local_cluster_of_two_workers_on_loopback(
        tmp_path: Path, serial_reference: dict[tuple[Any, ...], dict[str, Any]]) -> None:
    dask = run_plan(_small(CLUSTER_SEEDS), tmp_path / "dask", EngineOptions(engine="local", n_workers=2),
                    progress=False)
    assert dask.n_ran == 8 and dask.n_failed == 0 and "2 worker processes" in dask.engine
    b = _metrics_by_point(dask.rows)
    assert serial_reference.keys() == b.keys() and all(_same(serial_reference[k], b[k]) for k in b)
    assert len({r["worker"] for r in dask.rows}) == 2  # both workers took runs


@pytest.mark.slow
def test_resume_after_a_killed_local_cluster_sweep(tmp_path: Path) -> None:
    import psutil

    spec = tmp_path / "resume.toml"
    spec.write_text('[sweep]\nscenarios = ["plane_4_1"]\ncontrollers = ["iftc", "ic"]\n'
                    'noise_seeds = [1, 2, 3, 4]\n[sweep.set]\n"scenario.duration_s" = 1.0\n')
    out = tmp_path / "out"
    # Its own session: the kill takes the client, the nannies and the workers at once, as a
    # crash of the machine's session would.
    proc = _cli(str(spec), "--workers", "2", "--out", str(out), "--no-plots", start_new_session=True)
    runs = out / "runs"
    family: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and len(list(runs.glob("*.json"))) < 2:
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            time.sleep(0.02)
        family = psutil.Process(proc.pid).children(recursive=True)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        _, alive = psutil.wait_procs(family, timeout=20)
        for p in alive:  # none expected: they were in the killed process group
            p.kill()
    assert not alive
    assert len(family) >= 2  # the workers (and their nannies) were there and are gone
    done_before = {p.name: p.stat().st_mtime_ns for p in runs.glob("*.json")}
    assert 2 <= len(done_before) < 8
    assert not (out / "results.parquet").exists()  # killed before the table
    proc = _cli(str(spec), "--workers", "2", "--out", str(out), "--no-plots", "--no-progress")
    try:
        text, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, text
    m = re.search(r"(\d+) run\(s\) on Dask LocalCluster, (\d) worker .*; (\d+) already done; 0 of 8 rows failed",
                  text)
    assert m, text
    assert int(m.group(3)) == len(done_before) and int(m.group(1)) == 8 - len(done_before)
    assert m.group(2) == str(min(2, 8 - len(done_before)))
    assert {p.name: p.stat().st_mtime_ns for p in runs.glob("*.json") if p.name in done_before} == done_before
    assert len(list(runs.glob("*.json"))) == 8 and not list(runs.glob("*.tmp"))
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert len(rows) == 8 and {r["status"] for r in rows} == {"ok"}
    assert sorted((r["controller"], r["seed"]) for r in rows) == sorted(
        (c, s) for c in ("iftc", "ic") for s in (1, 2, 3, 4))


@pytest.mark.slow
@pytest.mark.zenoh
def test_cli_serial_hil_sweep(tmp_path: Path) -> None:
    spec = tmp_path / "hil.toml"
    spec.write_text('[sweep]\nscenarios = ["plane_4_1"]\ncontrollers = ["iftc"]\n'
                    '[sweep.set]\n"scenario.duration_s" = 0.2\n')
    proc = _cli(str(spec), "--serial", "--hil", "--out", str(tmp_path / "out"), "--no-plots", "--no-progress")
    try:
        text, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, text
    assert "HIL (two processes over Zenoh)" in text
    assert re.search(r"1 run\(s\) on serial, in this process .*; 0 already done; 0 of 1 rows failed", text), text
    import pyarrow.parquet as pq

    [row] = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    assert row["status"] == "ok" and row["controller"] == "iftc" and math.isfinite(row["force_rms_error_n"])
    assert json.loads((tmp_path / "out" / "sweep.json").read_text())["hil"] is True


@pytest.mark.slow
def test_local_cluster_binds_loopback_and_ships_the_fmu(tmp_path: Path) -> None:
    from distributed import Client

    from hil.sweep.engine import local_cluster

    fake = b"not really an FMU, but its bytes and checksum travel the same way"
    sha = hashlib.sha256(fake).hexdigest()
    with local_cluster(2) as cluster, Client(cluster) as client:
        import psutil

        info = client.scheduler_info()
        assert info["address"].startswith("tcp://127.0.0.1:") and len(info["workers"]) == 2
        # Every listening socket of the scheduler (this process), the workers and their
        # nannies (the workers' parents) is on 127.0.0.1: none on 0.0.0.0 or another interface.
        pids = {os.getpid()}
        for pid in client.run(os.getpid).values():
            pids |= {pid, psutil.Process(pid).ppid()}
        listening = [c.laddr for pid in pids for c in psutil.Process(pid).net_connections("inet")
                     if c.status == psutil.CONN_LISTEN]
        assert len(listening) >= 5 and all(a.ip == "127.0.0.1" for a in listening), listening
        assert "127.0.0.1" in (cluster.dashboard_link or "127.0.0.1")
        [fut] = client.scatter([fake], broadcast=False)
        client.publish_dataset(fut, name="fmu-test")
        ref = FmuRef(sha256=sha, client_path=str(tmp_path / "not-here.fmu"), dataset="fmu-test")
        path = client.submit(lambda r: str(resolve_fmu(r)), ref, pure=False).result()
        assert Path(path).read_bytes() == fake
        bad = FmuRef(sha256="1" * 64, client_path=str(tmp_path / "nope.fmu"), dataset="fmu-test")
        with pytest.raises(HilError, match="refusing it"):
            client.submit(resolve_fmu, bad, pure=False).result()
        Path(path).unlink()


def _dask_cli() -> str:
    return str(Path(sys.executable).with_name("dask"))


def _stop(procs: list[subprocess.Popen[Any]]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


def _project_copy_without_fmu(dest: Path) -> Path:
    """The project's packages without build/: plant_fmu.build.fmu_path() of a process that
    imports them points to an FMU that is not there."""
    import shutil

    for pkg in ("hil", "controller", "plant_fmu"):
        shutil.copytree(REPO / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


@pytest.mark.slow
def test_external_scheduler_and_two_workers_one_without_the_fmu(
        tmp_path: Path, arm_fmu_path: Path, serial_reference: dict[tuple[Any, ...], dict[str, Any]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    import hil.sweep.engine as engine
    from hil.sweep.runner import sha256_file

    env = dict(os.environ, PYTHONPATH=str(REPO))
    # Worker "bare" stands for another machine: its project copy has no build/ and its temp
    # folder (the runner's cache of shipped FMUs) is empty, so it must take the client's bytes.
    bare_src = _project_copy_without_fmu(tmp_path / "bare_src")
    bare_tmp = tmp_path / "bare_tmp"
    bare_tmp.mkdir()
    bare_env = dict(os.environ, PYTHONPATH=str(bare_src), TMPDIR=str(bare_tmp))
    sha = sha256_file(arm_fmu_path)
    shipped = bare_tmp / "hil-sweep-fmu" / f"{sha[:32]}.fmu"
    sched_file = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen[Any]] = [subprocess.Popen(
        [_dask_cli(), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
         "--scheduler-file", str(sched_file)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            assert procs[0].poll() is None, "dask scheduler exited"
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker_args = [_dask_cli(), "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                       "--nworkers", "1", "--no-dashboard", "--no-nanny"]
        procs.append(subprocess.Popen(worker_args, env=env, cwd=tmp_path,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        bare_cwd = tmp_path / "bare_cwd"
        bare_cwd.mkdir()
        bare = subprocess.Popen(worker_args, env=bare_env, cwd=bare_cwd,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(bare)
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=90)
            where = c.run(lambda: __import__("plant_fmu.build", fromlist=["fmu_path"]).fmu_path().is_file())
            assert sorted(where.values()) == [False, True]  # one worker has the build, one has not
        # The client's FMU is a copy that is gone once published: on one host the bare worker
        # could otherwise read it at the client's path, which a worker elsewhere cannot.
        client_copy = tmp_path / "client" / arm_fmu_path.name
        client_copy.parent.mkdir()
        shutil.copyfile(arm_fmu_path, client_copy)
        monkeypatch.setattr(engine, "client_fmu_ref", lambda: FmuRef(sha, str(client_copy)))
        real_submit = engine._submit_all

        def submit_without_client_copy(*a: Any, **kw: Any) -> None:
            client_copy.unlink()
            real_submit(*a, **kw)

        monkeypatch.setattr(engine, "_submit_all", submit_without_client_copy)
        out = run_plan(_small(CLUSTER_SEEDS), tmp_path / "out",
                       EngineOptions(engine="scheduler", scheduler=address), progress=False)
        assert out.n_ran == 8 and out.n_failed == 0, [r["error"] for r in out.rows]
        assert address in out.engine
        # Same rows as the serial run of the same plan (and so as the LocalCluster's), bit for bit.
        b = _metrics_by_point(out.rows)
        assert serial_reference.keys() == b.keys() and all(_same(serial_reference[k], b[k]) for k in b)
        # The bare worker ran FMU runs with the client's bytes, checked and written to its cache.
        assert any(r["worker"].endswith(f":{bare.pid}") for r in out.rows)
        assert shipped.is_file() and sha256_file(shipped) == sha
        with Client(address, timeout="30s") as c:
            assert not c.list_datasets()  # the sweep unpublished its FMU

        # The same cluster through the CLI's --scheduler.
        spec = tmp_path / "cli.toml"
        spec.write_text('[sweep]\nscenarios = ["plane_4_1"]\ncontrollers = ["iftc", "ic"]\n'
                        '[sweep.set]\n"scenario.duration_s" = 0.1\n')
        proc = _cli(str(spec), "--scheduler", address, "--out", str(tmp_path / "cli"), "--no-plots",
                    "--no-progress")
        text, _ = proc.communicate(timeout=180)
        assert proc.returncode == 0, text
        assert re.search(rf"2 run\(s\) on Dask cluster at {re.escape(address)} .*; 0 already done; "
                         r"0 of 2 rows failed", text), text
        import pyarrow.parquet as pq

        rows = pq.read_table(tmp_path / "cli" / "results.parquet").to_pylist()
        assert sorted(r["controller"] for r in rows) == ["ic", "iftc"] and {r["status"] for r in rows} == {"ok"}
    finally:
        _stop(procs)


@pytest.mark.slow
@pytest.mark.zenoh
def test_hil_runs_in_parallel_each_equal_to_hil_run_alone(tmp_path: Path) -> None:
    from hil.analysis.control import control_metrics, read_control_signals, trace_from_signals
    from hil.apps import run as run_app
    from hil.model import load_arm
    from hil.recording.reader import open_recording
    from hil.sensors import SensorSuite
    from hil.sweep.runner import _peak_force

    plan = plan_sweep(spec_from_dict({
        "sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"], "noise_seeds": [1, 2], "hil": True,
                  "keep": "mcap", "set": {"scenario.duration_s": 0.2}}}))
    out = run_plan(plan, tmp_path / "sweep", EngineOptions(engine="local", n_workers=2), progress=False)
    assert out.n_failed == 0, [r["error"] for r in out.rows]
    for row in out.rows:
        assert "controller.mcap" in row["artifacts"] and "plant.mcap" in row["artifacts"]
        task = plan.tasks[row["run_key"]]
        p = argparse.ArgumentParser()
        run_app.add_arguments(p)
        argv = ["plane_4_1", "--controller", "iftc", "--out", str(tmp_path / f"alone{row['seed']}"),
                "--cpus", "none"]
        for k, v in task.overrides:
            argv += ["--set", f"{k}={v}"]
        outcome = run_app.execute(p.parse_args(argv))
        assert outcome.returncode == 0, outcome.message
        sensors = SensorSuite.from_config(task.scenario.sensors, load_arm())
        trace = trace_from_signals(read_control_signals(open_recording(outcome.out_dir / "controller.mcap")),
                                   task.scenario, sensors)
        alone = flat_metrics(control_metrics(trace, task.scenario, "iftc"), _peak_force(trace, task))
        assert _same({k: row[k] for k in alone}, alone)


def test_shipped_spec_dry_run(capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    spec = REPO / "hil" / "data" / "sweeps" / "robustness_4_1.toml"
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    n = len(plan_sweep(load_spec(spec)).runs)
    assert capsys.readouterr().out.count("\n") == n


@pytest.mark.slow
@pytest.mark.zenoh
def test_hil_fault_plans_are_a_dimension(tmp_path: Path) -> None:
    # Stray frames with a foreign ID from the plant side: the controller counts them and never
    # uses them, so the control is unchanged while the run (and its key) differ.
    (tmp_path / "stray.toml").write_text(
        '[faults]\nseed = 3\n[[faults.rule]]\nprocess = "plant"\nkind = "stray"\nrate = 0.5\n'
        'stray_ids = [0x7F0]\ncount = 1\ndlc = 8\n')
    (tmp_path / "spec.toml").write_text(
        '[sweep]\nscenarios = ["plane_4_1"]\ncontrollers = ["iftc"]\nhil = true\nkeep = "mcap"\n'
        'faults = ["none", "stray.toml"]\n[sweep.set]\n"scenario.duration_s" = 0.2\n')
    plan = plan_sweep(load_spec(tmp_path / "spec.toml"))
    assert len(plan.runs) == 2 and len(plan.tasks) == 2
    out = run_plan(plan, tmp_path / "out", EngineOptions(engine="serial"), progress=False)
    rows = {r["faults"]: r for r in out.rows}
    assert out.n_failed == 0, [r["error"] for r in out.rows]
    metric_cols = [k for k in rows["none"] if k.endswith(("_n", "_nm", "_mm")) or k.startswith("settle")]
    assert _same({k: rows["none"][k] for k in metric_cols}, {k: rows["stray.toml"][k] for k in metric_cols})
    from hil.recording.reader import open_recording

    def plant_events(row: dict[str, Any]) -> list[Any]:
        [name] = [a for a in row["artifacts"].split() if a.endswith("plant.mcap")]
        return list(open_recording(tmp_path / "out" / name).events())

    events, clean = plant_events(rows["stray.toml"]), plant_events(rows["none"])
    assert len(events) > len(clean)  # the plant recorded the injected faults


def test_sweep_hil_heartbeat_supervision(tmp_path: Path) -> None:
    """A sweep's HIL run without faults supervises the master heartbeat at 1000 ms (runs
    share the CPUs); one with a fault plan keeps hil run's default, and the flag parses."""
    from hil.apps import _supervisor
    from hil.options import RunOptions
    from hil.sweep.runner import SWEEP_CONSUMER_HEARTBEAT_MS, hil_argv

    plan = plan_sweep(spec_from_dict({"sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"],
                                                "hil": True}}))
    task = next(iter(plan.tasks.values()))
    argv = hil_argv(task, tmp_path / "arm.fmu", tmp_path)
    i = argv.index("--consumer-heartbeat-ms")
    assert argv[i + 1] == str(SWEEP_CONSUMER_HEARTBEAT_MS) == "1000"
    p = argparse.ArgumentParser()
    _supervisor.add_arguments(p)
    assert p.parse_args(argv).consumer_heartbeat_ms == 1000
    faulty = dataclasses.replace(task, fault_plan_toml='[[fault]]\nkind = "drop"\n')
    argv_f = hil_argv(faulty, tmp_path / "arm.fmu", tmp_path)
    assert "--consumer-heartbeat-ms" not in argv_f and "--faults" in argv_f
    assert p.parse_args(argv_f).consumer_heartbeat_ms == RunOptions().consumer_heartbeat_ms == 90
