"""The controller refuses drives whose scaling is not its scenario's, before any torque.

A real drive reports its torque scaling (0x6076 rated torque, 0x6072 max) and its position
scaling (the CiA 402 factor group: 0x608F encoder resolution per motor revolution, 0x6091
gear ratio, 0x6092 feed constant = position units per joint revolution) over SDO. A
controller that scaled either differently would command the wrong torque or read the wrong
joint angles; `configure()` stops with a ConfigError that names the objects, both values
and the setting to change. A drive without a feed constant is checked through 0x608F and
0x6091; one that states no position scaling at all is accepted with a warning event.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from collections.abc import Callable

import can
import pytest
from canopen.objectdictionary import ODVariable
from drive_server import DriveServer

from controller import make_controller
from hil.control.node import ControllerNode
from hil.errors import ConfigError
from hil.fieldbus.drive import DriveConfig, EmulatedDrive, u32_ratio
from hil.fieldbus.layout import load_layout
from hil.model import load_arm
from hil.plant.node import drive_configs
from hil.scenario import load_scenario
from hil.sensors import SensorSuite
from hil.transport.busset import BusSet

SCENARIO = "plane_4_1"


class _Events:
    """Stands in for the Recorder: keeps the events configure() records."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str]] = []

    def event(self, kind: str, message: str, **_: object) -> None:
        self.events.append((kind, message))


def _configure(plant_overrides: list[tuple[str, str]], ctrl_overrides: list[tuple[str, str]], *,
               config: Callable[[DriveConfig], DriveConfig] | None = None,
               overwrite: tuple[tuple[int, int, bytes], ...] = ()) -> ControllerNode:
    """Emulated drives scaled as `plant_overrides` say (then changed by `config`; drive 3
    reports the (index, subindex, value) of `overwrite`, which it does not apply), configured
    by a controller of `ctrl_overrides`; returns the node after `configure()`."""
    arm = load_arm()
    layout = load_layout("canfd_1bus")
    sc_p = load_scenario(SCENARIO, plant_overrides)
    sc_c = load_scenario(SCENARIO, ctrl_overrides)
    cfgs = drive_configs(layout, SensorSuite.from_config(sc_p.sensors, arm)).values()
    drives = [EmulatedDrive(config(c) if config else c) for c in cfgs]
    channel = f"hil-scaling-{uuid.uuid4().hex}"
    srv = DriveServer(channel, drives)
    buses = BusSet({"can0": can.Bus(interface="virtual", channel=channel)})
    try:
        srv.start()  # power-on values; then what a real drive might have been set to
        for index, sub, value in overwrite:
            drives[2]._node.set_data(index, sub, value)
        ctrl = make_controller("iftc", sc_c.controller, arm, sc_c.scenario.period_s)
        node = ControllerNode(sc_c, layout, buses, ctrl, SensorSuite.from_config(sc_c.sensors, arm),
                              recorder=_Events())  # type: ignore[arg-type]
        node.configure()
        assert set(node.drive_infos) == {1, 2, 3, 4, 5, 6}
        return node
    finally:
        buses.close()
        srv.close()


def test_drives_scaled_like_the_scenario_are_accepted() -> None:
    _configure([], [])


def test_max_torque_is_written_from_the_scenario() -> None:
    """0x6072 is the scenario's sensors.torque.max_permille after set-up, on every drive."""
    node = _configure([], [("sensors.torque.max_permille", "[800, 1000, 1000, 1000, 1000, 700]")])
    assert [node.drive_infos[n].max_torque_permille for n in range(1, 7)] == [800, 1000, 1000,
                                                                              1000, 1000, 700]


def test_a_drive_that_refuses_the_max_torque_write_is_refused_with_both_values() -> None:
    arm = load_arm()
    layout = load_layout("canfd_1bus")
    sc = load_scenario(SCENARIO, [("sensors.torque.max_permille", "[800, 1000, 1000, 1000, 1000, 1000]")])
    cfgs = drive_configs(layout, SensorSuite.from_config(load_scenario(SCENARIO, []).sensors, arm))
    drives = [EmulatedDrive(c) for c in cfgs.values()]
    limit = drives[0]._node.object_dictionary[0x6072]
    assert isinstance(limit, ODVariable)
    limit.access_type = "ro"  # a drive with a fixed limit
    channel = f"hil-scaling-{uuid.uuid4().hex}"
    srv = DriveServer(channel, drives)
    buses = BusSet({"can0": can.Bus(interface="virtual", channel=channel)})
    try:
        srv.start()
        ctrl = make_controller("iftc", sc.controller, arm, sc.scenario.period_s)
        node = ControllerNode(sc, layout, buses, ctrl, SensorSuite.from_config(sc.sensors, arm))
        with pytest.raises(ConfigError, match=r"drive 1 \(joint 1\): 0x6072 max torque reads 1000 "
                           r"per-mille, the scenario's sensors.torque.max_permille is 800 \(the "
                           r"drive refused the write\)"):
            node.configure()
    finally:
        buses.close()
        srv.close()


@pytest.mark.parametrize("key, value, match", [
    ("sensors.torque.rated_nm", "[97.6, 186.4, 89.4, 24.2, 20.1, 21.3]",
     r"drive 1 \(joint 1\) reports 0x6076 rated torque \d+ mN.m, the scenario scales torques with 97600 mN.m"),
])
def test_drives_scaled_otherwise_are_refused_with_the_object_and_both_values(
        key: str, value: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _configure([], [(key, value)])


def test_the_factor_group_says_how_the_counts_arise() -> None:
    """Default scenario: a 17-bit motor encoder behind the URDF gears (joint 1: -62.6111)."""
    node = _configure([], [])
    info = node.drive_infos[1]
    assert (info.encoder_increments, info.encoder_revolutions) == (131072, 1)
    assert (info.gear_motor_revs, info.gear_shaft_revs) == (626111, 10000)
    assert info.feed is not None and info.feed_shaft_revs is not None
    assert info.feed / info.feed_shaft_revs == pytest.approx(131072 * 62.6111, rel=1e-12)
    got = info.position_units_per_rev()
    assert got is not None and got[1].startswith("0x6092 feed constant")
    # Both routes to counts per joint revolution agree on every drive.
    for i in node.drive_infos.values():
        assert i.encoder_increments and i.gear_motor_revs and i.gear_shaft_revs
        assert i.feed and i.feed_shaft_revs
        assert i.feed / i.feed_shaft_revs == pytest.approx(
            i.encoder_increments * i.gear_motor_revs / i.gear_shaft_revs, rel=1e-11)


@pytest.mark.parametrize("key, value", [
    ("sensors.encoder.counts_per_rev", "4096"),
    ("sensors.encoder.side", '"joint"'),
])
def test_drives_with_another_encoder_are_refused(key: str, value: str) -> None:
    with pytest.raises(ConfigError, match=r"drive 1 \(joint 1\) has 8206562.1 position units per "
                       r"joint revolution \(0x6092 feed constant \d+ / \d+\), the scenario "
                       r"decodes positions with \d+(\.\d+)? counts.*sensors.encoder"):
        _configure([], [(key, value)])


def test_a_feed_constant_rounded_to_whole_counts_is_accepted() -> None:
    """8206562.0992 counts per revolution stated as 8206562 / 1: 0.1 count per revolution."""
    def whole(c: DriveConfig) -> DriveConfig:
        return dataclasses.replace(c, feed=round(c.feed / c.feed_shaft_revs), feed_shaft_revs=1)
    _configure([], [], config=whole)


def _without(*indices: int) -> Callable[[DriveConfig], DriveConfig]:
    def drop(c: DriveConfig) -> DriveConfig:
        return dataclasses.replace(
            c, factor_objects=tuple(i for i in c.factor_objects if i not in indices))
    return drop


def test_without_a_feed_constant_the_encoder_and_gear_are_checked() -> None:
    node = _configure([], [], config=_without(0x6092))
    got = node.drive_infos[1].position_units_per_rev()
    assert got is not None and got[1].endswith("0x6091 gear 626111 / 10000 (no 0x6092 or 0x6093: positions in increments)")
    with pytest.raises(ConfigError, match=r"\(0x608F encoder 131072 / 1 x 0x6091 gear"):
        _configure([], [("sensors.encoder.counts_per_rev", "65536")], config=_without(0x6092))


def test_a_drive_stating_no_position_scaling_is_accepted_with_a_warning() -> None:
    node = _configure([], [], config=_without(0x6092, 0x6091, 0x608F))
    assert node.drive_infos[1].position_units_per_rev() is None
    events = node.recorder.events  # type: ignore[union-attr]
    assert len(events) == 6 and all(k == "position_scale_unchecked" for k, _ in events)
    assert "drive 1 (joint 1) states no position scaling" in events[0][1]


@pytest.mark.parametrize("index, sub, cmd", [(0x6092, 1, 0x23), (0x608F, 1, 0x23), (0x6096, 2, 0x23),
                                             (0x6076, 0, 0x23), (0x607E, 0, 0x2F)])
def test_scaling_objects_are_read_only(index: int, sub: int, cmd: int) -> None:
    """The plant applies the scenario's scaling, so the drive refuses to pretend otherwise
    (abort 0x06010002, write to a read-only object)."""
    d = EmulatedDrive(DriveConfig(node_id=3))
    d.start()
    size = 4 if cmd == 0x23 else 1
    req = can.Message(arbitration_id=0x603, is_extended_id=False,
                      data=bytes([cmd, index & 0xFF, index >> 8, sub])
                      + (1000 % (1 << (8 * size))).to_bytes(size, "little").ljust(4, b"\0"))
    (resp,) = d.on_frame(req)
    assert resp.data[0] == 0x80 and int.from_bytes(resp.data[4:8], "little") == 0x06010002


@pytest.mark.parametrize("x", [131072 * 62.6111, 62.6111, 107.815, 1.0, 0.5, 3.0e9,
                               131072 * 76.686 / (2 * math.pi) * (2 * math.pi)])
def test_u32_ratio_is_close_and_fits_32_bits(x: float) -> None:
    num, den = u32_ratio(x)
    assert 1 <= num <= 0xFFFF_FFFF and 1 <= den <= 0xFFFF_FFFF
    assert num / den == pytest.approx(x, rel=1e-11)


@pytest.mark.parametrize("x", [0.0, -1.0, math.inf, math.nan, 5e9, 1e-12])
def test_u32_ratio_refuses_what_two_unsigned32_cannot_hold(x: float) -> None:
    with pytest.raises(ConfigError, match="UNSIGNED32"):
        u32_ratio(x)


def test_motor_side_torque_is_checked_against_the_motors_rated_torque() -> None:
    """Drives behind gearboxes report the motor's rated torque in 0x6076: the default
    scenario (sensors.torque.side = "motor") matches them, a joint-side one is told to set it."""
    node = _configure([], [])
    arm = load_arm()
    assert node.drive_infos[1].rated_torque_mnm == round(
        arm.drives[0].effort_limit_nm / abs(arm.drives[0].gear_ratio) * 1000.0)
    with pytest.raises(ConfigError, match=r'sensors.torque.side = "motor" for a drive behind a gearbox'):
        _configure([], [("sensors.torque.side", '"joint"')])


@pytest.mark.parametrize("polarity", [0x80, 0x40, 0xC0])
def test_a_drive_with_inverted_polarity_is_refused(polarity: int) -> None:
    """0x607E bit 7 / bit 6 invert position / velocity: read the wrong way round, the
    position loop would have positive feedback."""
    assert _configure([], []).drive_infos[3].polarity == 0
    with pytest.raises(ConfigError, match=rf"drive 3 \(joint 3\) has polarity 0x607E = 0x{polarity:02X}.*"
                       "sign of the joint's gear ratio in the URDF"):
        _configure([], [], overwrite=((0x607E, 0, bytes([polarity])),))


def test_velocity_units_other_than_position_units_per_second_are_refused() -> None:
    """0x6096 600000 / 1048576 (a real drive's default: rpm-like units) while positions are
    in increments: 0x606C would be decoded 1.7x off."""
    u32 = lambda v: v.to_bytes(4, "little")  # noqa: E731
    with pytest.raises(ConfigError, match=r"drive 3 \(joint 3\) has velocity factor 0x6096 = "
                       r"600000 / 1048576 = 0.57220459 increments per velocity unit, but 1 "
                       r"increments per position unit"):
        _configure([], [], overwrite=((0x6096, 1, u32(600_000)), (0x6096, 2, u32(1_048_576))))


def test_a_dsp402_v2_drive_is_checked_through_its_position_factor() -> None:
    """No 0x6092 and no 0x6096, but 0x6093 (increments per position unit): the position scale
    is checked through it, the velocity units are left unchecked with a warning event."""
    node = _configure([], [], config=lambda c: dataclasses.replace(
        c, factor_objects=(0x608F, 0x6091, 0x6093)))
    got = node.drive_infos[1].position_units_per_rev()
    assert got is not None and "/ 0x6093 position factor 1 / 1" in got[1]
    kinds = [k for k, _ in node.recorder.events]  # type: ignore[union-attr]
    assert kinds == ["velocity_units_unchecked"] * 6
    # A position factor that makes the units 2 increments is refused.
    with pytest.raises(ConfigError, match=r"drive 3 \(joint 3\) has 3519696.08 position units per joint revolution "
                       r"\(0x608F .* / 0x6093 position factor 2 / 1\)"):
        _configure([], [], config=lambda c: dataclasses.replace(
            c, factor_objects=(0x608F, 0x6091, 0x6093)),
            overwrite=((0x6093, 1, (2).to_bytes(4, "little")),))
