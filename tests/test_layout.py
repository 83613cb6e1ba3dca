"""Shipped bus layouts, load checks and the transmission-time model."""

from __future__ import annotations

import logging

import can
import pytest

from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.fieldbus.layout import BusConfig, BusTimeModel, Layout, load_layout, shipped_layouts


def test_shipped_layouts_present() -> None:
    assert {"canfd_1bus", "classical_3bus", "classical_3bus_vel"} <= set(shipped_layouts())


def test_classical_3bus_matches_notes_row() -> None:
    lay = load_layout("classical_3bus")
    loads = {b.bus: b for b in lay.loads()}
    assert (loads["can1"].frames, loads["can1"].time_ns) == (5, pytest.approx(515_000))
    assert (loads["can2"].frames, loads["can2"].load) == (5, pytest.approx(0.515))
    assert (loads["can0"].frames, loads["can0"].time_ns) == (7, pytest.approx(785_000))
    assert lay.joint_map() == [
        ("can0", 1),
        ("can0", 2),
        ("can1", 3),
        ("can1", 4),
        ("can2", 5),
        ("can2", 6),
    ]
    assert lay.ft_bus() is not None and lay.ft_bus().name == "can0"  # type: ignore[union-attr]


def test_canfd_layout() -> None:
    lay = load_layout("canfd_1bus")
    (bl,) = lay.loads()
    # 24 B command 89.6 + 6 x 12 B FD TPDO 64.6 + two classical 8 B F/T frames 135
    assert bl.frames == 9
    assert bl.time_ns == pytest.approx(89_600 + 6 * 64_600 + 2 * 135_000)
    bus = lay.buses[0]
    assert bus.drive_profile(4) == {
        "velocity_tpdo": False,
        "fd_slot": 3,
        "fd_slots": 6,
        "fd_command_id": 0x110,
    }


def test_velocity_layout_refused_at_1khz_accepted_at_2ms() -> None:
    lay = load_layout("classical_3bus_vel")
    assert lay.loads()[0].time_ns == pytest.approx(1_035_000)
    with pytest.raises(ConfigError, match=r"103\.5 %"):
        lay.check(1_000_000)
    assert lay.check(2_000_000)[0].load == pytest.approx(0.5175)


def test_one_classical_bus_refused() -> None:
    bus = BusConfig(name="can0", node_ids=(1, 2, 3, 4, 5, 6), joints=(0, 1, 2, 3, 4, 5))
    with pytest.raises(ConfigError, match="can0"):
        Layout(name="one", period_ns=1_000_000, buses=(bus,))


def test_warns_over_threshold(caplog: pytest.LogCaptureFixture) -> None:
    bus = BusConfig(name="can0", node_ids=(1, 2, 3), joints=(0, 1, 2), velocity_tpdo=False)
    with caplog.at_level(logging.WARNING, logger="hil.fieldbus.layout"):
        Layout(name="w", period_ns=1_000_000, buses=(bus,), warn_load=0.5)  # 745 us
    assert "74.5 % load" in caplog.text


def test_layout_validation() -> None:
    b1 = BusConfig(name="a", node_ids=(1,), joints=(0,))
    b2 = BusConfig(name="b", node_ids=(1,), joints=(1,))
    with pytest.raises(ConfigError, match="node 1"):
        Layout(name="dup", period_ns=1_000_000, buses=(b1, b2))
    with pytest.raises(ConfigError):
        BusConfig(name="x", node_ids=(1,), joints=(0,), profile="fd_packed")
    with pytest.raises(ConfigError, match="not found"):
        load_layout("no_such_layout")


def test_bus_time_model_arbitration() -> None:
    bus = BusConfig(name="can0", node_ids=(1, 2), joints=(0, 1))
    model = BusTimeModel(bus)
    rpdo2 = pdo.encode_rpdo1(2, 0x0F, 0)
    rpdo1 = pdo.encode_rpdo1(1, 0x0F, 0)
    sync = pdo.encode_sync()
    out = model.deliveries([(0, rpdo2), (0, rpdo1), (0, sync)])
    # SYNC (0x080) wins arbitration, then 0x201, 0x202: 55, +95, +95 us
    assert [m.arbitration_id for _, m in out] == [0x080, 0x201, 0x202]
    assert [t for t, _ in out] == [55_000, 150_000, 245_000]
    late = model.deliveries([(0, rpdo2), (500_000, sync)])
    assert [t for t, _ in late] == [95_000, 555_000]
    ext = can.Message(arbitration_id=0x1ABCDEF, data=bytes(8), is_extended_id=True)
    assert bus.message_time_ns(ext) == pytest.approx(160_000)
