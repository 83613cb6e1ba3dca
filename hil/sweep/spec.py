"""The sweep spec: a typed TOML file that expands into a list of independent runs.

A spec names base scenarios and controllers, noise seeds, fixed `--set` overrides, fault
plans, what to keep per run, and one or more *studies*. A study is a set of parameters over
any `--set` key of a scenario (`plant.payload_mass_kg`, `controller.mbar_scale`, ...):
explicit `values`, `linear`/`log` ranges (`[start, stop]` with `num` points), or a `sample`
range drawn jointly by the study's `[sample]` table (seeded uniform `random`, or a seeded
Latin hypercube `lhs`). Grid parameters combine as a Cartesian product; the sampled points
are crossed with that grid; every point runs for every scenario x controller x seed x fault
plan. Loading checks every key and type with the scenario loader's machinery (`hil.config`:
frozen dataclasses, an unknown key refused with its full name, `ConfigError` -> exit 2
with one line), and
checks that each parameter key names a scenario field. A value that the scenario loader
refuses for one point only (e.g. alpha1 = 1.2 at the end of a range) is not a spec error:
that run is recorded as failed and the others go on.

Each run is identified by a hash of its resolved configuration (the scenario after every
override, the controller, the engine, the plant kind and the fault plan's text), so a
rerun skips what is already done and two studies that share a point run it once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.config import build, read_toml
from hil.errors import ConfigError
from hil.scenario import CONTROLLER_KINDS, Scenario, load_scenario

KEEP_KINDS = ("metrics", "traces", "mcap")
SAMPLE_METHODS = ("random", "lhs")
# The noise generator of a run: the F/T sensor's seed (SensorSuite.new_rng); every other
# part of a run is deterministic.
SEED_KEY = "sensors.ft.seed"
NO_FAULTS = "none"
# Bumped when the meaning of a stored result changes, so old results are not reused.
RESULT_FORMAT = 1


@dataclass(frozen=True)
class ParameterSpec:
    """One swept `--set` key. Exactly one of values / linear / log / sample is given."""

    key: str
    values: tuple[Any, ...] = ()
    linear: tuple[float, ...] = ()  # [start, stop], `num` points, ends included
    log: tuple[float, ...] = ()  # [start, stop] > 0, `num` points evenly spaced in log
    num: int = 0
    sample: tuple[float, ...] = ()  # [low, high]: drawn by the study's [sample]
    scale: Literal["linear", "log"] = "linear"  # of a `sample` range
    integer: bool = False  # round every value to an integer (counts, seeds)

    def __post_init__(self) -> None:
        where = f"parameters.{self.key!r}"
        given = [n for n in ("values", "linear", "log", "sample") if getattr(self, n)]
        if len(given) != 1:
            raise ConfigError(f"{where}: give exactly one of values = [..], linear = [start, stop], "
                              f"log = [start, stop] or sample = [low, high] (got {given or 'none'})")
        kind = given[0]
        if kind in ("linear", "log", "sample") and len(getattr(self, kind)) != 2:
            raise ConfigError(f"{where}.{kind} must be two numbers [start, stop], got {list(getattr(self, kind))}")
        if kind in ("linear", "log"):
            if self.num < 1:
                raise ConfigError(f"{where}: {kind} needs num >= 1 (points, ends included)")
        elif self.num:
            raise ConfigError(f"{where}: num applies to linear/log ranges only (a sample's count "
                              "is the study's [sample] num)")
        if (kind == "log" and min(self.log) <= 0.0) or (kind == "sample" and self.scale == "log"
                                                         and min(self.sample) <= 0.0):
            raise ConfigError(f"{where}: a log range needs positive ends")
        if kind == "sample" and not self.sample[0] < self.sample[1]:
            raise ConfigError(f"{where}.sample must be [low, high] with low < high")
        if self.scale != "linear" and kind != "sample":
            raise ConfigError(f"{where}: scale applies to sample ranges (use log = [..] for a grid)")

    @property
    def kind(self) -> str:
        return next(n for n in ("values", "linear", "log", "sample") if getattr(self, n))

    def grid(self) -> list[Any]:
        """The grid values (not for `sample` parameters)."""
        if self.kind == "values":
            vals: list[Any] = list(self.values)
        elif self.kind == "linear":
            vals = [float(v) for v in np.linspace(self.linear[0], self.linear[1], self.num)]
        else:
            vals = [float(v) for v in np.geomspace(self.log[0], self.log[1], self.num)]
        # 12 significant digits: geomspace's 0.49999999999999994 is the nominal 0.5, and a
        # point two studies share must hash alike.
        return [self._cast(float(f"{v:.12g}") if isinstance(v, float) else v) for v in vals]

    def from_unit(self, u: float) -> Any:
        lo, hi = self.sample
        v = (math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))) if self.scale == "log"
             else lo + u * (hi - lo))
        return self._cast(v)

    def _cast(self, v: Any) -> Any:
        if self.integer:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ConfigError(f"parameters.{self.key!r}: integer = true needs numbers, got {v!r}")
            return round(v)
        return v


@dataclass(frozen=True)
class SampleSpec:
    """How a study's `sample` parameters are drawn: `num` points from one seeded generator."""

    method: Literal["random", "lhs"] = "lhs"
    num: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        if self.num < 1:
            raise ConfigError(f"sample.num = {self.num}: must be >= 1")


# Tables with a format of their own, read by `hil.config.build` through these loaders
# (`parameters` keyed by scenario field, `set` as "section.key" = value).
_PARAMETERS = {"loader": lambda table, path: _parameters(path, table)}
_SET = {"loader": lambda table, path: _overrides(path, table)}


@dataclass(frozen=True)
class StudySpec:
    name: str
    parameters: tuple[ParameterSpec, ...] = field(default=(), metadata=_PARAMETERS)
    sample: SampleSpec | None = None
    # fixed overrides of this study (after the sweep's)
    set: tuple[tuple[str, Any], ...] = field(default=(), metadata=_SET)
    scenarios: tuple[str, ...] = ()  # () = the sweep's
    controllers: tuple[str, ...] = ()

    def points(self) -> list[tuple[tuple[str, Any], ...]]:
        """Every parameter point: the grid's Cartesian product crossed with the samples."""
        grid = [p for p in self.parameters if p.kind != "sample"]
        sampled = [p for p in self.parameters if p.kind == "sample"]
        if sampled and self.sample is None:
            raise ConfigError(f"study {self.name!r}: parameters {[p.key for p in sampled]} are "
                              "sample ranges; add a [sample] table (method = \"lhs\" or \"random\", num, seed)")
        if self.sample is not None and not sampled:
            raise ConfigError(f"study {self.name!r}: [sample] given but no parameter has sample = [low, high]")
        samples: list[tuple[tuple[str, Any], ...]] = [()]
        if sampled and self.sample is not None:
            u = unit_samples(self.sample.method, self.sample.num, len(sampled), self.sample.seed)
            samples = [tuple((p.key, p.from_unit(float(row[j]))) for j, p in enumerate(sampled)) for row in u]
        grids = [[(p.key, v) for v in p.grid()] for p in grid]
        out = []
        for combo in itertools.product(*grids):
            for s in samples:
                out.append((*combo, *s))
        return out


def unit_samples(method: str, n: int, d: int, seed: int) -> np.ndarray:
    """(n, d) points in [0, 1): seeded uniform, or a Latin hypercube (one point per 1/n
    stratum in every dimension, strata shuffled independently per dimension)."""
    rng = np.random.default_rng(seed)
    if method == "random":
        return rng.random((n, d))
    strata = np.stack([rng.permutation(n) for _ in range(d)], axis=1)
    return (strata + rng.random((n, d))) / n


@dataclass(frozen=True)
class SweepSpec:
    name: str
    scenarios: tuple[str, ...]
    controllers: tuple[str, ...] = CONTROLLER_KINDS
    noise_seeds: tuple[int, ...] = ()  # () = each scenario's own sensors.ft.seed
    set: tuple[tuple[str, Any], ...] = field(default=(), metadata=_SET)
    faults: tuple[str, ...] = ()  # fault plan files (relative to the spec) or "none"; needs hil
    keep: Literal["metrics", "traces", "mcap"] = "metrics"
    hil: bool = False  # each run the two-process lock-step run over Zenoh (hil run)
    plant: Literal["fmu", "py"] = "fmu"
    hil_timeout_s: float = 0.0  # per HIL run; 0 = hil run's default (120 + 40 x duration)
    studies: tuple[StudySpec, ...] = field(default=(), metadata={
        "derived": "give studies as [[study]] tables (or top-level [parameters])"})
    # the spec file's folder: relative paths are read from there
    base_dir: Path = field(default=Path("."), metadata={
        "derived": "relative paths are read from the spec file's folder"})

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ConfigError("sweep.scenarios: give at least one scenario (name or TOML path)")
        bad = [c for c in self.controllers if c not in CONTROLLER_KINDS]
        if bad or not self.controllers:
            raise ConfigError(f"sweep.controllers = {list(self.controllers)}: choose from {list(CONTROLLER_KINDS)}")
        if self.keep not in KEEP_KINDS:
            raise ConfigError(f"sweep.keep = {self.keep!r}: choose one of {list(KEEP_KINDS)}")
        if self.hil_timeout_s < 0.0:
            raise ConfigError("sweep.hil_timeout_s must be >= 0 (0 = hil run's default)")

    def with_hil(self, hil: bool) -> SweepSpec:
        return dataclasses.replace(self, hil=self.hil or hil)

    def check_engine(self) -> None:
        """Options that only the HIL run can honour are refused without it."""
        if self.hil:
            if self.plant != "fmu":
                raise ConfigError("sweep.plant = \"py\" is for the in-process loop; a HIL run's plant is the FMU")
            return
        if self.keep == "mcap":
            raise ConfigError("sweep.keep = \"mcap\": only a HIL run writes MCAP files; set hil = true "
                              "(or --hil), or keep = \"traces\" for the in-process loop's signals")
        if any(f != NO_FAULTS for f in self.faults):
            raise ConfigError("sweep.faults: fault plans act on the CAN buses, which only a HIL run has; "
                              "set hil = true (or --hil)")
        if self.hil_timeout_s:
            raise ConfigError("sweep.hil_timeout_s applies to HIL runs only; set hil = true or remove it")


@dataclass(frozen=True)
class RunSpec:
    """One planned run, as the results table shows it."""

    study: str
    scenario: str  # as written in the spec (name or path)
    controller: str
    seed: int | None
    faults: str  # "none" or the plan's path as written
    params: tuple[tuple[str, Any], ...]
    overrides: tuple[tuple[str, str], ...]  # every --set, in order: sweep, study, point, seed
    key: str  # hash of the resolved run config ("" when it could not be resolved)
    error: str = ""  # the scenario loader's refusal of this point, if any


@dataclass(frozen=True)
class RunTask:
    """What a worker needs for one run (picklable, no paths into the client's machine)."""

    key: str
    scenario: Scenario
    scenario_toml: str  # for the HIL run's processes (they read a file)
    overrides: tuple[tuple[str, str], ...]
    controller: str
    hil: bool
    plant: str
    keep: str
    fault_plan_toml: str  # "" = none
    hil_timeout_s: float = 0.0


# --- loading -------------------------------------------------------------------------

_TOP_TABLES = ("parameters", "sample", "study", "sweep")
_RANGES = ("linear", "log", "sample")


def _at(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _resolve(dotted: str) -> Any:
    """The schema type `dotted` names inside `Scenario` (a dataclass for a section), or None."""
    cls: Any = Scenario
    for part in dotted.split("."):
        if not dataclasses.is_dataclass(cls):
            return None
        names = {f.name for f in dataclasses.fields(cls)}
        if part not in names:
            return None
        cls = typing.get_type_hints(cls)[part]
    return cls


def scenario_field_exists(dotted: str) -> bool:
    """Whether `dotted` (section.key or section.sub.key) names a value field of `Scenario`."""
    tp = _resolve(dotted)
    return tp is not None and not dataclasses.is_dataclass(tp)


def _is_section(dotted: str) -> bool:
    tp = _resolve(dotted)
    return tp is not None and dataclasses.is_dataclass(tp)


def _check_key(where: str, key: str) -> None:
    if not scenario_field_exists(key):
        raise ConfigError(f"{where}: {key!r} is not a scenario field (a --set key such as "
                          "plant.payload_mass_kg or controller.mbar_scale; see hil/scenarios/*.toml)")


def _overrides(where: str, table: Any) -> tuple[tuple[str, Any], ...]:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} must be a table of \"section.key\" = value")
    out = []
    for k, v in _flatten(table):
        _check_key(f"{where}", k)
        out.append((k, v))
    return tuple(out)


def _flatten(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """{"plant.payload_mass_kg" = 1} and [plant] payload_mass_kg = 1 mean the same."""
    out: list[tuple[str, Any]] = []
    for k, v in table.items():
        full = f"{prefix}{k}"
        if isinstance(v, Mapping) and _is_section(full):
            out += _flatten(v, full + ".")
        else:
            out.append((full, v))
    return out


def _parameters(where: str, table: Any) -> tuple[ParameterSpec, ...]:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} must be a table: \"section.key\" = {{ values = [..] }}")
    out = []
    for key, body in _flatten(table):
        _check_key(f"{where}", key)
        if key == SEED_KEY:
            raise ConfigError(f"{where}: sweep {SEED_KEY} with sweep.noise_seeds = [..]")
        path = f'{where}."{key}"'
        if not isinstance(body, Mapping):
            raise ConfigError(f"{path} must be a table such as {{ values = [1, 2] }} or "
                              "{ linear = [0, 5], num = 6 }")
        if "key" in body:
            raise ConfigError(f"{path}.key: a parameter's key is its name in [parameters]")
        for r in _RANGES:  # not a scalar filled out to a vector, as a scenario's gains are
            if r in body and not isinstance(body[r], list):
                raise ConfigError(f"{path}.{r} must be two numbers [start, stop], got {body[r]!r}")
        out.append(build(ParameterSpec, {**body, "key": key}, path))
    keys = [p.key for p in out]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{where}: a key is given twice")
    return tuple(out)


def _study(where: str, data: Mapping[str, Any], default_name: str) -> StudySpec:
    st = build(StudySpec, {"name": default_name, **data}, where)
    if not st.name:
        raise ConfigError(f"{_at(where, 'name')} must be a non-empty string")
    bad = [c for c in st.controllers if c not in CONTROLLER_KINDS]
    if bad:
        raise ConfigError(f"{_at(where, 'controllers')}: unknown {bad}; choose from {list(CONTROLLER_KINDS)}")
    st.points()  # sample/parameter consistency, integer casts
    return st


def spec_from_dict(data: Mapping[str, Any], base_dir: Path = Path("."), default_name: str = "sweep") -> SweepSpec:
    for k in data:
        if k not in _TOP_TABLES:
            raise ConfigError(f"unknown table {k!r}; valid: {list(_TOP_TABLES)} (see docs/sweeps.md)")
    sw = data.get("sweep")
    if not isinstance(sw, Mapping):
        raise ConfigError("the spec needs a [sweep] table with at least scenarios = [..]")
    spec = build(SweepSpec, {"name": default_name, **sw}, "sweep")
    studies = []
    if "parameters" in data or "sample" in data or "study" not in data:
        studies.append(_study("", {k: data[k] for k in ("parameters", "sample") if k in data} |
                              {"name": "main"}, "main"))
    raw_studies = data.get("study", [])
    if not isinstance(raw_studies, list):
        raise ConfigError("study must be an array of tables: [[study]]")
    for i, st in enumerate(raw_studies):
        if not isinstance(st, Mapping):
            raise ConfigError(f"study[{i}] must be a table")
        studies.append(_study(f"study[{i}]", st, f"study{i}"))
    names = [s.name for s in studies]
    if len(set(names)) != len(names):
        raise ConfigError(f"study names must be unique, got {names}")
    spec = dataclasses.replace(spec, studies=tuple(studies), base_dir=base_dir)
    if SEED_KEY in dict(spec.set):
        raise ConfigError(f"sweep.set: set {SEED_KEY} through sweep.noise_seeds")
    return spec


def load_spec(path: str | Path) -> SweepSpec:
    p = Path(path)
    data = read_toml(p, "sweep spec")
    try:
        return spec_from_dict(data, p.resolve().parent, default_name=p.stem)
    except ConfigError as exc:
        raise ConfigError(f"{p.name}: {exc}") from exc


# --- planning ------------------------------------------------------------------------


def toml_value(v: Any) -> str:
    """A Python value as the TOML text `--set` parses (hil.scenario parses values as TOML)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot pass {v!r} as a --set value")


def _scenario_source(spec: SweepSpec, name: str) -> tuple[str, str]:
    """(what load_scenario gets, the file's text)."""
    p = Path(name)
    cand = p if p.is_absolute() else spec.base_dir / p
    if name.endswith(".toml") or cand.is_file():
        if not cand.is_file():
            raise ConfigError(f"sweep.scenarios: {name!r}: no such file (relative paths are read "
                              f"from the spec's folder {spec.base_dir})")
        return str(cand), cand.read_text()
    from hil.scenario import SCENARIO_DIR, shipped_scenarios

    shipped = SCENARIO_DIR / f"{name}.toml"
    if not shipped.is_file():
        raise ConfigError(f"sweep.scenarios: {name!r} is neither a file nor a shipped scenario "
                          f"({shipped_scenarios()})")
    return str(shipped), shipped.read_text()


def _fault_source(spec: SweepSpec, name: str) -> str:
    if name == NO_FAULTS:
        return ""
    p = Path(name)
    cand = p if p.is_absolute() else spec.base_dir / p
    if not cand.is_file():
        raise ConfigError(f"sweep.faults: {name!r}: no such file (relative to {spec.base_dir}); "
                          f"\"{NO_FAULTS}\" runs without faults")
    text = cand.read_text()
    from hil.transport.faults import FaultPlan

    try:
        plan = FaultPlan.from_toml(text)  # the one format: [faults] + [[faults.rule]] (docs/faults.md)
    except ConfigError as exc:
        raise ConfigError(f"sweep.faults: {name}: {exc}") from exc
    if not plan.rules:
        raise ConfigError(f"sweep.faults: {name}: the plan has no [[faults.rule]] (docs/faults.md); "
                          f"\"{NO_FAULTS}\" runs without faults")
    return text


def run_key(sc: Scenario, controller: str, hil: bool, plant: str, fault_text: str) -> str:
    blob = json.dumps({"format": RESULT_FORMAT, "scenario": dataclasses.asdict(sc), "controller": controller,
                       "engine": "hil" if hil else "closed_loop", "plant": plant,
                       "faults": fault_text}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


@dataclass(frozen=True)
class Plan:
    spec: SweepSpec
    runs: tuple[RunSpec, ...]
    tasks: Mapping[str, RunTask] = field(default_factory=dict)  # key -> task (unique runs)

    @property
    def param_keys(self) -> list[str]:
        keys: list[str] = []
        for st in self.spec.studies:
            for p in st.parameters:
                if p.key not in keys:
                    keys.append(p.key)
        return keys


def plan_sweep(spec: SweepSpec) -> Plan:
    """Every run of the spec, resolved (scenario loaded with all its overrides) and keyed."""
    spec.check_engine()
    sources = {name: _scenario_source(spec, name) for st in spec.studies for name in (st.scenarios or spec.scenarios)}
    faults = spec.faults or (NO_FAULTS,)
    fault_texts = {f: _fault_source(spec, f) for f in faults}
    seeds: Sequence[int | None] = spec.noise_seeds or (None,)
    runs: list[RunSpec] = []
    tasks: dict[str, RunTask] = {}
    for st in spec.studies:
        for point in st.points():
            for scen in st.scenarios or spec.scenarios:
                path, text = sources[scen]
                for ctrl in st.controllers or spec.controllers:
                    for seed in seeds:
                        for fname in faults:
                            ov = [(k, toml_value(v)) for k, v in (*spec.set, *st.set, *point)]
                            if seed is not None:
                                ov.append((SEED_KEY, str(seed)))
                            try:
                                sc = load_scenario(path, ov)
                            except ConfigError as exc:
                                runs.append(RunSpec(st.name, scen, ctrl, seed, fname, point, tuple(ov), "",
                                                    error=f"ConfigError: {exc}"))
                                continue
                            key = run_key(sc, ctrl, spec.hil, spec.plant, fault_texts[fname])
                            runs.append(RunSpec(st.name, scen, ctrl, seed, fname, point, tuple(ov), key))
                            tasks.setdefault(key, RunTask(
                                key=key, scenario=sc, scenario_toml=text, overrides=tuple(ov),
                                controller=ctrl, hil=spec.hil, plant=spec.plant, keep=spec.keep,
                                fault_plan_toml=fault_texts[fname], hil_timeout_s=spec.hil_timeout_s))
    return Plan(spec=spec, runs=tuple(runs), tasks=tasks)
