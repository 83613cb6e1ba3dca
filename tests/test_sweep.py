"""`hil sweep` end to end: per-run metrics equal lone runs bit for bit, failed runs recorded,
resume after a kill, a LocalCluster of 2 workers, an external scheduler + 2 workers on
127.0.0.1 started and stopped here, the FMU sent to a worker with its checksum checked, and
HIL runs over Zenoh with one endpoint each. Runs are 0.1-0.3 s of simulated time."""

from __future__ import annotations

import argparse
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


@pytest.mark.slow
def test_local_cluster_of_two_workers_on_loopback(tmp_path: Path) -> None:
    plan = _small([1, 2])
    serial = run_plan(plan, tmp_path / "serial", EngineOptions(engine="serial"), progress=False)
    dask = run_plan(plan, tmp_path / "dask", EngineOptions(engine="local", n_workers=2), progress=False)
    assert dask.n_ran == 8 and dask.n_failed == 0 and "2 worker processes" in dask.engine
    a, b = _metrics_by_point(serial.rows), _metrics_by_point(dask.rows)
    assert a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    assert len({r["worker"] for r in dask.rows}) == 2  # both workers took runs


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


@pytest.mark.slow
def test_external_scheduler_and_two_workers(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([_dask_cli(), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for _ in range(2):
            procs.append(subprocess.Popen(
                [_dask_cli(), "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--no-nanny"], env=env, cwd=tmp_path,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=90)
        plan = _small([1])
        out = run_plan(plan, tmp_path / "out", EngineOptions(engine="scheduler", scheduler=address),
                       progress=False)
        assert out.n_ran == 4 and out.n_failed == 0 and address in out.engine
        serial = run_plan(plan, tmp_path / "serial", EngineOptions(engine="serial"), progress=False)
        a, b = _metrics_by_point(serial.rows), _metrics_by_point(out.rows)
        assert a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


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
