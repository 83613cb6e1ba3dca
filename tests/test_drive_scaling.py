"""The controller refuses drives whose torque scaling is not its scenario's, before any torque.

A real drive reports its torque scaling (0x6076 rated torque, 0x6072 max) over SDO. A
controller that scaled torques differently would command the wrong torque; `configure()`
stops with a ConfigError that names the objects, both values and the setting to change.
(The encoder is not checked: CiA 402 gives 0x608F per motor revolution and the position
unit through 0x6091 / 0x6092, which the emulated drive does not model.)
"""

from __future__ import annotations

import uuid

import can
import pytest
from test_canopen_master import DriveServer

from controller import make_controller
from hil.busset import BusSet
from hil.controller_node import ControllerNode
from hil.errors import ConfigError
from hil.fieldbus.drive import EmulatedDrive
from hil.fieldbus.layout import load_layout
from hil.model import load_arm
from hil.plant_node import drive_configs
from hil.scenario import load_scenario
from hil.sensors import SensorSuite

SCENARIO = "plane_4_1"


def _configure(plant_overrides: list[tuple[str, str]], ctrl_overrides: list[tuple[str, str]]) -> None:
    arm = load_arm()
    layout = load_layout("canfd_1bus")
    sc_p = load_scenario(SCENARIO, plant_overrides)
    sc_c = load_scenario(SCENARIO, ctrl_overrides)
    drives = [EmulatedDrive(c) for c in
              drive_configs(layout, SensorSuite.from_config(sc_p.sensors, arm)).values()]
    channel = f"hil-scaling-{uuid.uuid4().hex}"
    srv = DriveServer(channel, drives)
    buses = BusSet({"can0": can.Bus(interface="virtual", channel=channel)})
    try:
        srv.start()
        ctrl = make_controller("iftc", sc_c.controller, arm, sc_c.scenario.period_s)
        node = ControllerNode(sc_c, layout, buses, ctrl, SensorSuite.from_config(sc_c.sensors, arm))
        node.configure()
        assert set(node.drive_infos) == {1, 2, 3, 4, 5, 6}
    finally:
        buses.close()
        srv.close()


def test_drives_scaled_like_the_scenario_are_accepted() -> None:
    _configure([], [])


@pytest.mark.parametrize("key, value, match", [
    ("sensors.torque.max_permille", "[800, 1000, 1000, 1000, 1000, 1000]",
     r"drive 1 \(joint 1\) reports 0x6076 rated torque .* 0x6072 max 1000 per-mille.*/ 800"),
    ("sensors.torque.rated_nm", "[97.6, 186.4, 89.4, 24.2, 20.1, 21.3]",
     r"drive 1 \(joint 1\) reports 0x6076 rated torque \d+ mN.m .* scales torques with 97600 mN.m"),
])
def test_drives_scaled_otherwise_are_refused_with_the_object_and_both_values(
        key: str, value: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _configure([], [(key, value)])
