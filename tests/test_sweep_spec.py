"""The sweep spec: validation (unknown keys named, exit 2 with one line), expansion
(grids, log ranges, seeded random and Latin-hypercube samples), run keys. No runs here."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.errors import ConfigError
from hil.sweep.spec import (
    SEED_KEY,
    load_spec,
    plan_sweep,
    spec_from_dict,
    toml_value,
    unit_samples,
)

BASE = {"sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc"],
                  "set": {"scenario.duration_s": 0.2}}}


def _spec(extra: dict[str, object]) -> dict[str, object]:
    d: dict[str, object] = {k: dict(v) if isinstance(v, dict) else v for k, v in BASE.items()}
    for k, v in extra.items():
        if k == "sweep":
            d["sweep"] = {**BASE["sweep"], **v}  # type: ignore[dict-item]
        else:
            d[k] = v
    return d


@pytest.mark.parametrize(("extra", "needle"), [
    ({"sweep": {"controlers": ["iftc"]}}, "unknown key 'sweep.controlers'"),
    ({"bogus": {}}, "unknown table 'bogus'"),
    ({"parameters": {"plant.payload_kg": {"values": [1.0]}}}, "'plant.payload_kg' is not a scenario field"),
    ({"parameters": {"plant.payload_mass_kg": {"valeus": [1.0]}}}, "unknown key 'parameters.\"plant.payload_mass_kg\".valeus'"),
    ({"parameters": {"plant.payload_mass_kg": {"values": [1.0], "linear": [0.0, 1.0], "num": 2}}},
     "exactly one of"),
    ({"parameters": {"controller.mbar_scale": {"log": [0.0, 1.0], "num": 3}}}, "positive ends"),
    ({"parameters": {"controller.mbar_scale": {"linear": [0.1, 1.0]}}}, "num >= 1"),
    ({"parameters": {"controller.k_p": {"sample": [1.0, 2.0]}}}, "add a [sample] table"),
    ({"parameters": {SEED_KEY: {"values": [1, 2]}}}, "noise_seeds"),
    ({"sweep": {"keep": "mcap"}}, "only a HIL run writes MCAP"),
    ({"sweep": {"keep": "everything"}}, "choose one of"),
    ({"sweep": {"faults": ["none", "plan.toml"]}}, "only a HIL run has"),
    ({"sweep": {"controllers": ["pid"]}}, "choose from"),
    ({"sweep": {"noise_seeds": [1.5]}}, "sweep.noise_seeds[0] must be an integer"),
    ({"sweep": {"set": {"plant.nope": 1}}}, "'plant.nope' is not a scenario field"),
    ({"study": [{"name": "a", "paramters": {}}]}, "unknown key 'study[0].paramters'"),
    # hil.config's loader: a range is a list (not a scalar filled out to six), derived
    # fields are refused from the file, a study's table of the wrong type is named.
    ({"parameters": {"controller.mbar_scale": {"linear": 0.5, "num": 2}}},
     'parameters."controller.mbar_scale".linear must be two numbers'),
    ({"sweep": {"studies": []}}, "sweep.studies is derived"),
    ({"study": [{"name": "a", "sample": 3}]}, "study[0].sample must be a table"),
    ({"sweep": {"hil_timeout_s": float("nan")}}, "sweep.hil_timeout_s must be finite"),
])
def test_bad_specs_are_refused_with_the_field_named(extra: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as exc:
        plan_sweep(spec_from_dict(_spec(extra)))
    assert needle in str(exc.value)


def test_cli_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text('[sweep]\nscenarios = ["plane_4_1"]\nkep = "traces"\n')
    assert main(["sweep", str(spec), "--serial"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key 'sweep.kep'" in err[0] and "Traceback" not in err[0]
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2


def test_grids_ranges_and_the_cartesian_product() -> None:
    spec = spec_from_dict(_spec({"parameters": {
        "plant.payload_mass_kg": {"linear": [0.0, 5.0], "num": 3},
        "controller.mbar_scale": {"log": [0.125, 2.0], "num": 5},
    }, "sweep": {"noise_seeds": [1, 2]}}))
    plan = plan_sweep(spec)
    assert len(plan.runs) == 3 * 5 * 2
    pays = sorted({dict(r.params)["plant.payload_mass_kg"] for r in plan.runs})
    mbars = sorted({dict(r.params)["controller.mbar_scale"] for r in plan.runs})
    assert pays == [0.0, 2.5, 5.0]
    assert mbars == [0.125, 0.25, 0.5, 1.0, 2.0]  # exact: log points rounded to 12 digits
    # The resolved scenario carries every value, and the seed goes to the F/T noise.
    r = next(r for r in plan.runs if dict(r.params)["plant.payload_mass_kg"] == 5.0 and r.seed == 2)
    sc = plan.tasks[r.key].scenario
    assert sc.plant.payload_mass_kg == 5.0 and sc.sensors.ft.seed == 2 and sc.scenario.duration_s == 0.2


def test_latin_hypercube_fills_every_stratum_and_is_seeded() -> None:
    u = unit_samples("lhs", 10, 3, seed=4)
    assert u.shape == (10, 3) and np.all((u >= 0) & (u < 1))
    for j in range(3):
        assert sorted(np.floor(u[:, j] * 10).astype(int)) == list(range(10))
    assert np.array_equal(u, unit_samples("lhs", 10, 3, seed=4))
    assert not np.array_equal(u, unit_samples("lhs", 10, 3, seed=5))
    r = unit_samples("random", 10, 3, seed=4)
    assert np.array_equal(r, unit_samples("random", 10, 3, seed=4)) and not np.array_equal(r, u)


def test_samples_map_onto_their_ranges_log_and_integer() -> None:
    spec = spec_from_dict(_spec({
        "sample": {"method": "lhs", "num": 6, "seed": 1},
        "parameters": {"controller.k_b": {"sample": [10.0, 40.0], "scale": "log"},
                       "sensors.encoder.counts_per_rev": {"sample": [4096.0, 131072.0], "integer": True}},
    }))
    plan = plan_sweep(spec)
    assert len(plan.runs) == 6
    kb = np.array([dict(r.params)["controller.k_b"] for r in plan.runs])
    counts = [dict(r.params)["sensors.encoder.counts_per_rev"] for r in plan.runs]
    assert np.all((kb >= 10.0) & (kb <= 40.0))
    # Log scale: one sample per log stratum.
    assert sorted(np.floor(np.log(kb / 10.0) / np.log(4.0) * 6).astype(int)) == list(range(6))
    assert all(isinstance(c, int) for c in counts)
    assert plan.tasks[plan.runs[0].key].scenario.sensors.encoder.counts_per_rev == counts[0]


def test_shared_points_run_once_and_keys_follow_the_resolved_config() -> None:
    spec = spec_from_dict({
        "sweep": {"scenarios": ["plane_4_1"], "controllers": ["iftc", "ic"], "noise_seeds": [1, 2]},
        "study": [
            {"name": "payload", "parameters": {"plant.payload_mass_kg": {"values": [0.0, 1.0]}}},
            {"name": "mbar", "parameters": {"controller.mbar_scale": {"log": [0.125, 2.0], "num": 3}}},
        ]})
    plan = plan_sweep(spec)
    assert len(plan.runs) == (2 + 3) * 2 * 2
    # payload 0 and mbar 0.5 are both the nominal scenario: one run per controller x seed.
    assert len(plan.tasks) == (2 + 3 - 1) * 2 * 2
    keys = {(r.study, r.controller, r.seed, tuple(r.params)): r.key for r in plan.runs}
    assert keys[("payload", "iftc", 1, (("plant.payload_mass_kg", 0.0),))] == \
        keys[("mbar", "iftc", 1, (("controller.mbar_scale", 0.5),))]
    assert keys[("payload", "iftc", 1, (("plant.payload_mass_kg", 0.0),))] != \
        keys[("payload", "iftc", 2, (("plant.payload_mass_kg", 0.0),))]
    assert plan_sweep(spec).runs == plan.runs  # deterministic


def test_an_impossible_point_is_a_failed_run_not_a_spec_error() -> None:
    plan = plan_sweep(spec_from_dict(_spec({"parameters": {"controller.alpha1": {"values": [0.7, 1.5]}}})))
    bad = [r for r in plan.runs if r.error]
    assert len(bad) == 1 and "alpha1" in bad[0].error and not bad[0].key
    assert len(plan.tasks) == 1


@pytest.mark.parametrize("v", [1, 2.5, 1e-7, True, "6d", [1000.0, 3000.0], []])
def test_toml_value_round_trips(v: object) -> None:
    assert tomllib.loads(f"v = {toml_value(v)}")["v"] == v


def test_shipped_campaign_specs_load() -> None:
    root = Path(__file__).resolve().parent.parent / "hil" / "data" / "sweeps"
    specs = sorted(root.glob("*.toml"))
    assert specs
    for p in specs:
        plan = plan_sweep(load_spec(p))
        assert plan.runs and not any(r.error for r in plan.runs)
