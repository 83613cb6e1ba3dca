"""Scenario files: the shipped ones load with the paper's numbers; bad input names the field."""

from __future__ import annotations

import pytest

from hil.errors import ConfigError
from hil.scenario import load_scenario, parse_overrides, scenario_from_dict, shipped_scenarios


def test_shipped_scenarios_carry_the_papers_numbers() -> None:
    assert shipped_scenarios() == ["plane_4_1", "sinusoid_4_3", "slope_4_2"]
    plane = load_scenario("plane_4_1")
    c = plane.controller
    assert (c.m_d_kg[0], c.b_d_ns_m[0], c.k_d_n_m[0], c.k_b[0], c.k_p[0]) == (1.0, 30.0, 10.0, 20.0, 500.0)
    assert len(c.m_d_kg) == 6
    env = plane.environment
    assert env.stiffness(0.5) == 1000 and env.stiffness(2.0) == 1000 and env.stiffness(2.001) == 3000
    assert env.stiffness(5.0) == 5000 and env.stiffness(7.0) == 7000
    assert plane.events_s() == (0.0, 2.0, 4.0, 6.0)
    # Derived: F_d presses into the material (world -y), X_d 10 mm inside the surface.
    assert c.f_d_w[1] == -10.0 and c.ref_offset_m == pytest.approx(-0.140)
    slope = load_scenario("slope_4_2")
    assert slope.environment.surface(2.0) == (pytest.approx(-0.110), pytest.approx(0.01))
    sin = load_scenario("sinusoid_4_3")
    pos, vel = sin.environment.surface(1.0)
    assert pos == pytest.approx(-0.130 + 0.01 * 0.8414709848) and vel == pytest.approx(0.01 * 0.5403023059)


def test_overrides_parse_as_toml() -> None:
    sc = load_scenario("plane_4_1", parse_overrides(["controller.alpha1=0.8", "controller.k_p=[1,2,3,4,5,6]",
                                                     "controller.task=6d", "task.desired_force_n=15"]))
    assert sc.controller.alpha1 == 0.8 and sc.controller.k_p == (1, 2, 3, 4, 5, 6)
    assert sc.controller.task == "6d" and sc.controller.f_d_w[1] == -15.0


@pytest.mark.parametrize(("override", "match"), [
    ("controller.alpah1=0.8", r"unknown key 'controller.alpah1'"),
    ("controller.alpha1=fast", r"controller.alpha1 must be a number"),
    ("controller.alpha1=1.5", r"controller.alpha1 = 1.5: must be in \(0, 1\]"),
    ("controller.k_p=[1,2]", r"controller.k_p has 2 entries, needs 6"),
    ("controller.accel_estimate=eq25", r"choose one of \['pos2', 'eq24', 'vel1'\]"),
    ("environment.material_side=0", r"material_side = 0: must be \+1 or -1"),
    ("environment.stiffness_switch_s=[1.0]", r"one more entry than stiffness_switch_s"),
    ("controller.f_d_w=[0,0,0,0,0,0]", r"derived: set \[task\]"),
    ("sensors.encoder.counts_per_rev=2.5", r"must be an integer"),
    ("controller.sigma=-0.1", r"negative is always unstable"),
    ("sensors.ft.ideal=1", r"must be true or false"),
    ("run.controllers=['pid']", r"choose from"),
])
def test_bad_fields_raise_config_error_naming_the_field(override: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_scenario("plane_4_1", parse_overrides([override]))


def test_malformed_override_and_missing_scenario() -> None:
    with pytest.raises(ConfigError, match=r"section\.key=value"):
        parse_overrides(["alpha1"])
    with pytest.raises(ConfigError, match="no shipped scenario of that name"):
        load_scenario("plane_9_9")


def test_defaults_only_scenario_is_valid() -> None:
    sc = scenario_from_dict({})
    assert sc.n_steps == 8000 and sc.controller.task == "3d"
