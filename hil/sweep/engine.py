"""Fan a sweep's runs out over Dask distributed, store each result as it lands, write the table.

Three ways to run a plan:
- `local` (the default): an embedded `LocalCluster`, one worker *process* per core with one
  thread each (a run is CPU-bound Python holding the GIL), started and stopped here. The
  scheduler, the nannies and the workers listen on 127.0.0.1 only; the dashboard is off,
  or on 127.0.0.1 with `dashboard=True`.
- `scheduler`: an existing cluster (`dask scheduler` + `dask worker` elsewhere), given by
  its address. The workers must have this project installed; the FMU they need comes from
  the client if theirs differs (`hil.sweep.runner.resolve_fmu`).
- `serial`: one after the other in this process (debugging, profiles).

The result store is a folder of one JSON file per run (`runs/<key>.json`, written
atomically as each run returns), so a killed sweep loses only the runs in flight and a
rerun skips every key already there. Kept artifacts (trace.npz, MCAP files) travel back
to the client with the result and land in `runs/<key>/`. `keep` is not part of the key (the
run is the same run whatever is kept), so a stored result counts as done only when it holds
what the current `keep` asks for (`ResultStore.satisfies`): a sweep first run with
keep = "metrics" and rerun with keep = "traces" runs its points again to get their traces,
and says how many; the reverse reuses everything. The table (`results.parquet`,
`results.csv`) has one row per planned run, joined to the stored results by key.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil import progress as hil_progress
from hil.errors import ConfigError
from hil.sweep.runner import STATUS_FAILED, FmuRef, client_fmu_ref, execute_run
from hil.sweep.spec import Plan, RunSpec, RunTask, toml_value

ENGINES = ("local", "scheduler", "serial")
# The files a run's result must hold for each `keep` (hil.sweep.runner.execute_run writes them;
# a HIL run's plant.mcap is kept when the plant wrote one, so only controller.mcap is required).
KEEP_ARTIFACTS: dict[str, tuple[str, ...]] = {"metrics": (), "traces": ("trace.npz",),
                                              "mcap": ("controller.mcap",)}


class ResultStore:
    """runs/<key>.json per finished run (see the module docstring)."""

    def __init__(self, out_dir: Path) -> None:
        self.dir = out_dir / "runs"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.json"

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def get(self, key: str) -> dict[str, Any] | None:
        try:
            return json.loads(self.path(key).read_text())
        except (OSError, ValueError):
            return None  # absent, or cut by a kill mid-write of an old version: run again

    def satisfies(self, result: dict[str, Any], keep: str) -> bool:
        """Whether a stored result holds what `keep` asks for. A failed run has no artifacts
        to keep and stays done (rerun with --fresh to retry it)."""
        if result.get("status") == STATUS_FAILED:
            return True
        have = set(result.get("artifacts", []) or [])
        key = result.get("key", "")
        for name in KEEP_ARTIFACTS.get(keep, ()):
            rel = f"runs/{key}/{name}"
            if rel not in have or not (self.dir / key / name).is_file():
                return False
        return True

    def put(self, result: dict[str, Any]) -> None:
        key = result["key"]
        artifacts: dict[str, bytes] = result.pop("artifacts", {}) or {}
        names = []
        if artifacts:
            adir = self.dir / key
            adir.mkdir(exist_ok=True)
            for name, data in artifacts.items():
                (adir / name).write_bytes(data)
                names.append(f"runs/{key}/{name}")
        result["artifacts"] = names
        tmp = self.path(key).with_suffix(".tmp")
        tmp.write_text(json.dumps(result, sort_keys=True))
        os.replace(tmp, self.path(key))


class Progress:
    """The sweep's counts (done, failed, skipped, re-run for `keep`) on the CLI's one
    progress display (`hil.progress`: a tqdm bar in a terminal, a line per 10 % in a log)."""

    def __init__(self, total: int, skipped: int, enabled: bool = True, rerun_keep: int = 0,
                 keep: str = "metrics") -> None:
        self.total, self.skipped, self.enabled = total, skipped, enabled
        self.rerun_keep, self.keep = rerun_keep, keep
        self.done = self.failed = 0
        self._display = hil_progress.Progress("sweep", total, unit="runs", step_pct=10) \
            if enabled and total > 0 else None

    def note(self) -> str:
        again = f", {self.rerun_keep} re-run for keep={self.keep}" if self.rerun_keep else ""
        return f"{self.failed} failed, {self.skipped} already done{again}"

    def update(self, result: dict[str, Any]) -> None:
        self.done += 1
        self.failed += result.get("status") == STATUS_FAILED
        if self._display is not None:
            self._display.update_to(self.done, note=self.note())

    def close(self) -> None:
        if self._display is not None:
            self._display.close()


@dataclass(frozen=True)
class EngineOptions:
    engine: str = "local"  # local | scheduler | serial
    scheduler: str | None = None  # tcp://HOST:PORT
    n_workers: int | None = None  # local: default os.cpu_count()
    dashboard: bool = False  # local: the scheduler's dashboard on 127.0.0.1 (random port)

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ConfigError(f"engine {self.engine!r}: choose one of {list(ENGINES)}")
        if self.engine == "scheduler":
            if not self.scheduler or "://" not in self.scheduler:
                raise ConfigError(f"--scheduler {self.scheduler!r}: give the address as tcp://HOST:PORT "
                                  "(dask scheduler prints it)")
        elif self.scheduler:
            raise ConfigError("--scheduler is an engine of its own: drop --serial / --workers")
        if self.n_workers is not None and self.n_workers < 1:
            raise ConfigError(f"--workers {self.n_workers}: must be >= 1")


def local_cluster(n_workers: int, dashboard: bool = False) -> Any:
    """The embedded cluster: processes, one thread each, everything on 127.0.0.1."""
    import importlib.util

    from distributed import LocalCluster

    if dashboard and importlib.util.find_spec("bokeh") is None:
        raise ConfigError("--dashboard needs bokeh (pip install 'bokeh>=3.1'), which this project "
                          "does not install; the sweep's own progress line needs nothing")
    import dask

    # A worker's event-loop thread wakes up on timers and takes the GIL from the run each
    # time: the statistical profiler (every 10 ms), the event-loop tick monitor (20 ms), the
    # system monitor (0.5 s). On a loaded machine each hand-over also waits for the OS to
    # schedule that thread. A sweep's workers need none of them often: profiler off, the
    # others slowed down. The nannies pass this configuration to their workers.
    with dask.config.set({"distributed.worker.profile.enabled": False,
                          "distributed.admin.tick.interval": "1s",
                          "distributed.admin.system-monitor.interval": "2s"}):
        return _local_cluster(LocalCluster, n_workers, dashboard)


def _local_cluster(cls: Any, n_workers: int, dashboard: bool) -> Any:
    return cls(
        n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
        protocol="tcp", worker_dashboard_address=None, silence_logs=logging.ERROR,
        # The scheduler's HTTP server (health, metrics; the dashboard when asked) always
        # runs: on 127.0.0.1 and a free port, never Dask's default 8787 on every interface.
        dashboard_address="127.0.0.1:0" if dashboard else None,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0", "dashboard": dashboard},
        # A worker restarts when it passes 95 % of its share of RAM; runs are small.
        memory_limit="auto")


def _run_dask(client: Any, tasks: Sequence[RunTask], on_result: Callable[[dict[str, Any]], None]) -> None:

    # The FMU's bytes, published once: a worker without the same file asks for them.
    fmu_ref: FmuRef | None = None
    published: str | None = None
    if any(t.plant == "fmu" or t.hil for t in tasks):
        ref = client_fmu_ref()
        name = f"hil-fmu-{ref.sha256[:16]}"
        if name not in client.list_datasets():
            data = Path(ref.client_path).read_bytes()
            [fut] = client.scatter([data], broadcast=False)
            client.publish_dataset(fut, name=name)
            published = name
            del fut
        fmu_ref = FmuRef(ref.sha256, ref.client_path, dataset=name)
    try:
        _submit_all(client, tasks, fmu_ref, on_result)
    finally:
        if published is not None:  # an existing cluster outlives the sweep: leave it clean
            client.unpublish_dataset(published)


def _submit_all(client: Any, tasks: Sequence[RunTask], fmu_ref: FmuRef | None,
                on_result: Callable[[dict[str, Any]], None]) -> None:
    from distributed import as_completed

    futures = {client.submit(execute_run, t, fmu_ref, key=f"hil-run-{t.key}-{time.time_ns()}", pure=False,
                             retries=0): t for t in tasks}
    for fut in as_completed(futures):
        t = futures[fut]
        try:
            res = fut.result()
        except Exception as exc:  # the worker died under the run (KilledWorker, ...)
            res = {"key": t.key, "status": STATUS_FAILED, "error": f"{type(exc).__name__}: {exc}",
                   "metrics": {}, "artifacts": {}, "wall_s": math.nan, "cpu_s": math.nan, "worker": "?"}
        on_result(res)
        fut.release()


def run_tasks(tasks: Sequence[RunTask], opts: EngineOptions,
              on_result: Callable[[dict[str, Any]], None]) -> str:
    """Execute `tasks` on the chosen engine; `on_result` sees each result as it arrives.
    Returns a one-line description of the engine used."""
    if not tasks:
        return "nothing to run"
    if opts.engine == "serial":
        fmu = client_fmu_ref() if any(t.plant == "fmu" or t.hil for t in tasks) else None
        for t in tasks:
            on_result(execute_run(t, fmu))
        return "serial, in this process"
    from distributed import Client

    if opts.engine == "scheduler":
        try:
            client = Client(opts.scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {opts.scheduler}: cannot connect ({exc}); is `dask scheduler` "
                              "running there?") from exc
        try:
            n = len(client.scheduler_info().get("workers", {}))
            _run_dask(client, tasks, on_result)
        finally:
            client.close()
        return f"Dask cluster at {opts.scheduler} ({n} workers at the start)"
    n = opts.n_workers or os.cpu_count() or 1
    n = min(n, len(tasks))
    cluster = local_cluster(n, opts.dashboard)
    try:
        client = Client(cluster)
        try:
            where = f"Dask LocalCluster, {n} worker processes x 1 thread on 127.0.0.1"
            if opts.dashboard:
                where += f", dashboard {cluster.dashboard_link}"
                print(f"hil sweep: dashboard at {cluster.dashboard_link}", file=sys.stderr)
            _run_dask(client, tasks, on_result)
        finally:
            client.close()
    finally:
        cluster.close()
    return where


# --- the table -----------------------------------------------------------------------

BASE_COLUMNS = ("study", "scenario", "controller", "seed", "faults", "status", "error", "wall_s",
                "cpu_s", "worker", "run_key", "artifacts")


def _param_value(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return toml_value(v)
    return float(v)


def table_rows(plan: Plan, store: ResultStore) -> list[dict[str, Any]]:
    """One row per planned run: its parameters, its stored result's metrics, status, error."""
    pkeys = plan.param_keys
    rows: list[dict[str, Any]] = []
    metric_names: list[str] = []
    results: dict[str, dict[str, Any] | None] = {}
    for r in plan.runs:
        if r.key and r.key not in results:
            results[r.key] = store.get(r.key)
            res = results[r.key]
            for m in (res or {}).get("metrics", {}):
                if m not in metric_names:
                    metric_names.append(m)
    for r in plan.runs:
        res = results.get(r.key) if r.key else None
        row: dict[str, Any] = {"study": r.study, "scenario": r.scenario, "controller": r.controller,
                               "seed": r.seed, "faults": r.faults}
        params = dict(r.params)
        for k in pkeys:
            row[k] = _param_value(params[k]) if k in params else None
        if res is None:
            row.update(status=STATUS_FAILED if r.error else "missing", error=r.error, wall_s=math.nan,
                       cpu_s=math.nan, worker="", run_key=r.key, artifacts="")
            metrics: dict[str, Any] = {}
        else:
            row.update(status=res["status"], error=res.get("error", ""), wall_s=res.get("wall_s", math.nan),
                       cpu_s=res.get("cpu_s", math.nan), worker=res.get("worker", ""), run_key=r.key, artifacts=" ".join(res.get("artifacts", [])))
            metrics = res.get("metrics", {})
        for m in metric_names:
            row[m] = metrics.get(m, math.nan)
        rows.append(row)
    return rows


def write_table(rows: Sequence[dict[str, Any]], out_dir: Path) -> tuple[Path, Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = list(rows[0]) if rows else list(BASE_COLUMNS)
    pq_path, csv_path = out_dir / "results.parquet", out_dir / "results.csv"
    table = pa.Table.from_pylist(list(rows)) if rows else pa.table({c: [] for c in cols})
    tmp = pq_path.with_suffix(".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, pq_path)
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for row in rows:
            w.writerow({k: "" if v is None else v for k, v in row.items()})
    return pq_path, csv_path


@dataclass(frozen=True)
class SweepOutcome:
    rows: tuple[dict[str, Any], ...]
    n_planned: int
    n_unique: int
    n_skipped: int
    n_ran: int
    n_failed: int
    n_rerun_keep: int  # stored results run again because they lacked what `keep` asks for
    wall_s: float
    engine: str
    parquet: Path
    csv: Path


def run_plan(plan: Plan, out_dir: Path, opts: EngineOptions, *, fresh: bool = False,
             progress: bool = True) -> SweepOutcome:
    out_dir.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out_dir)
    todo: list[RunTask] = []
    skipped = rerun_keep = 0
    keep = plan.spec.keep
    for key, task in plan.tasks.items():
        stored = None if fresh else store.get(key)
        if stored is not None and store.satisfies(stored, keep):
            skipped += 1
        else:
            rerun_keep += stored is not None
            todo.append(task)
    bar = Progress(len(todo), skipped, enabled=progress, rerun_keep=rerun_keep, keep=keep)

    def on_result(res: dict[str, Any]) -> None:
        store.put(res)
        bar.update(res)

    t0 = time.perf_counter()
    try:
        engine = run_tasks(todo, opts, on_result)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    rows = table_rows(plan, store)
    pq_path, csv_path = write_table(rows, out_dir)
    n_failed = sum(1 for r in rows if r["status"] == STATUS_FAILED)
    # One entry per invocation, so a resumed sweep keeps the record of the runs that did the work.
    sessions: list[Any] = []
    with contextlib.suppress(OSError, ValueError, AttributeError):  # none yet, or unreadable
        sessions = list(json.loads((out_dir / "sweep.json").read_text()).get("sessions", []))
    sessions.append({"finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "ran": len(todo),
                     "skipped_already_done": skipped, "rerun_for_keep": rerun_keep, "keep": keep,
                     "wall_s": wall, "engine": engine})
    (out_dir / "sweep.json").write_text(json.dumps({
        "name": plan.spec.name, "runs_planned": len(plan.runs), "runs_unique": len(plan.tasks),
        "failed_rows": n_failed, "hil": plan.spec.hil, "sessions": sessions}, indent=1) + "\n")
    return SweepOutcome(tuple(rows), len(plan.runs), len(plan.tasks), skipped, len(todo), n_failed,
                        rerun_keep, wall, engine, pq_path, csv_path)


def describe_plan(plan: Plan) -> Iterable[str]:
    spec = plan.spec
    yield (f"{spec.name}: {len(plan.runs)} runs ({len(plan.tasks)} distinct configurations), "
           f"{'HIL (two processes over Zenoh)' if spec.hil else 'in-process closed loop'}, keep {spec.keep}")
    for st in spec.studies:
        n = sum(1 for r in plan.runs if r.study == st.name)
        ps = ", ".join(f"{p.key} ({p.kind})" for p in st.parameters) or "no parameters"
        yield f"  study {st.name}: {n} runs over {ps}"
    bad = [r for r in plan.runs if r.error]
    if bad:
        yield f"  {len(bad)} run(s) refused by the scenario loader (recorded as failed), e.g. {bad[0].error}"


def first_failures(rows: Sequence[dict[str, Any]], n: int = 3) -> list[str]:
    out: list[str] = []
    for r in rows:
        if r["status"] == STATUS_FAILED and len(out) < n:
            params = {k: v for k, v in r.items() if "." in k and v is not None}
            out.append(f"{r['study']}/{r['scenario']}/{r['controller']} seed {r['seed']} {params}: "
                       f"{str(r['error'])[:300]}")
    return out


__all__ = ["ENGINES", "EngineOptions", "Progress", "ResultStore", "RunSpec", "SweepOutcome",
           "describe_plan", "local_cluster", "run_plan", "run_tasks", "table_rows", "write_table"]
