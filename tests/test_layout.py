"""Shipped bus layouts, load checks and the transmission-time model."""

from __future__ import annotations

import logging
from pathlib import Path

import can
import pytest

from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.fieldbus.layout import (
    LAYOUT_DIR,
    BusConfig,
    BusTimeModel,
    Layout,
    load_layout,
    shipped_layouts,
)


def test_shipped_layouts_present() -> None:
    assert {"canfd_1bus", "classical_3bus", "classical_3bus_vel"} <= set(shipped_layouts())


def test_classical_3bus_matches_notes_row() -> None:
    lay = load_layout("classical_3bus")
    loads = {b.bus: b for b in lay.loads()}
    assert (loads["can1"].frames, loads["can1"].time_ns) == (5, pytest.approx(515_000))
    assert (loads["can2"].frames, loads["can2"].load) == (5, pytest.approx(0.515))
    # + the F/T sensor's 1-byte request (65 us) before its two answers
    assert (loads["can0"].frames, loads["can0"].time_ns) == (8, pytest.approx(850_000))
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
    # 24 B command 89.6 + 6 x 12 B FD TPDO 64.6 + the F/T request (1 B, 65) + two classical
    # 8 B F/T answers 135
    assert bl.frames == 10
    assert bl.time_ns == pytest.approx(89_600 + 6 * 64_600 + 65_000 + 2 * 135_000)
    bus = lay.buses[0]
    assert bus.drive_profile(4) == {
        "velocity_tpdo": False,
        "fd_slot": 3,
        "fd_slots": 6,
        "fd_command_id": 0x110,
    }


def test_velocity_layout_refused_at_1khz_accepted_at_2ms() -> None:
    lay = load_layout("classical_3bus_vel")
    assert lay.loads()[0].time_ns == pytest.approx(1_100_000)
    with pytest.raises(ConfigError, match=r"110\.0 %"):
        lay.check(1_000_000)
    assert lay.check(2_000_000)[0].load == pytest.approx(0.55)


def test_one_classical_bus_refused() -> None:
    bus = BusConfig(name="can0", node_ids=(1, 2, 3, 4, 5, 6), joints=(0, 1, 2, 3, 4, 5))
    with pytest.raises(ConfigError, match="can0"):
        Layout(name="one", period_ns=1_000_000, buses=(bus,))


def test_warns_over_threshold(caplog: pytest.LogCaptureFixture) -> None:
    bus = BusConfig(name="can0", node_ids=(1, 2, 3), joints=(0, 1, 2), velocity_tpdo=False)
    with caplog.at_level(logging.WARNING, logger="hil.fieldbus.layout"):
        Layout(name="w", period_ns=1_000_000, buses=(bus,), warn_load=0.5)  # 745 + 135 us
    assert "88.0 % load at worst" in caplog.text


def test_the_check_budgets_the_acyclic_worst_case() -> None:
    """Heartbeats of every node (drives and master), an EMCY, an NMT command and an SDO
    exchange; the cycle must fit with one of the lower-priority frames already on the wire."""
    bus = BusConfig(name="can0", node_ids=(1, 2), joints=(0, 1), velocity_tpdo=False)
    names = [f.name for f in bus.acyclic_frames()]
    assert names == ["HEARTBEAT_1", "HEARTBEAT_2", "HEARTBEAT_MASTER", "EMCY_1", "NMT",
                     "SDO_RX_1", "SDO_TX_1"]
    # 3 x 65 (1 B) + 135 (8 B) + 75 (2 B) + 2 x 135 us
    assert bus.acyclic_time_ns() == pytest.approx(3 * 65_000 + 135_000 + 75_000 + 270_000)
    assert bus.blocking_time_ns() == pytest.approx(135_000)  # an 8-byte SDO frame
    (bl,) = Layout(name="x", period_ns=1_000_000, buses=(bus,)).loads()
    assert (bl.worst_ns, bl.drain_cycles) == (pytest.approx(650_000), 2)  # 675 us in 350 us idle
    # 900 us of cyclic frames fit 1 ms, but not with a 135 us frame blocking the start.
    bus3 = BusConfig(name="can0", node_ids=(1, 2, 3), joints=(0, 1, 2), velocity_tpdo=False,
                     ft_sensor=None)
    assert Layout(name="ok", period_ns=800_000, buses=(bus3,), _check=False).loads()[0].load < 1
    with pytest.raises(ConfigError, match=r"\+ 135.0 us for a heartbeat or SDO frame already on "
                       r"the wire = 880.0 us per 800 us cycle"):
        Layout(name="tight", period_ns=800_000, buses=(bus3,))


@pytest.mark.parametrize("name", ["canfd_1bus", "classical_3bus", "classical_3bus_vel"])
def test_shipped_layouts_fit_at_worst(name: str) -> None:
    for bl in load_layout(name).loads():
        assert bl.worst_load < 1.0 and bl.drain_cycles is not None, bl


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


def test_the_ft_model_is_a_layout_field(tmp_path: Path) -> None:
    """ati_netft (polled): the request frame is part of the cycle; sync_stream: it is not."""
    src = (LAYOUT_DIR / "classical_3bus.toml").read_text()
    assert 'model = "ati_netft"' in src
    p = tmp_path / "stream.toml"
    p.write_text(src.replace('model = "ati_netft"', 'model = "sync_stream"'))
    polled, stream = load_layout("classical_3bus").buses[0], load_layout(p).buses[0]
    assert [f.name for f in polled.cycle_frames()][-3:] == ["FT_REQUEST", "FT_A", "FT_B"]
    assert "FT_REQUEST" not in [f.name for f in stream.cycle_frames()]
    assert polled.cycle_time_ns() - stream.cycle_time_ns() == pytest.approx(65_000)
    p.write_text(src.replace('model = "ati_netft"', 'model = "robotiq"'))
    with pytest.raises(ConfigError, match="F/T model 'robotiq' unknown"):
        load_layout(p)
