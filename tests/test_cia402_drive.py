"""Emulated drive: NMT boot-up/start/stop/reset, heartbeat producer, EDS objects, SDO path."""

from __future__ import annotations

import can
import canopen
import pytest
from canopen.objectdictionary import ODRecord, ODVariable

from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.fieldbus.drive import EDS_PATH, DriveConfig, EmulatedDrive, JointSample


def _record(od: canopen.ObjectDictionary, index: int) -> ODRecord:
    obj = od[index]
    assert isinstance(obj, ODRecord), f"object {index:#06x} is a {type(obj).__name__}"
    return obj


def test_eds_loads_with_cia402_objects() -> None:
    od = canopen.import_od(str(EDS_PATH), node_id=7)
    device_type = od[0x1000]
    assert isinstance(device_type, ODVariable)
    assert device_type.default == 0x00020192
    assert _record(od, 0x1800)[1].default == 0x187 and _record(od, 0x1400)[1].default == 0x207
    tpdo1_map, tpdo2_map, rpdo1_map = _record(od, 0x1A00), _record(od, 0x1A01), _record(od, 0x1600)
    assert [tpdo1_map[i].default for i in (1, 2, 3)] == [0x60410010, 0x60640020, 0x60770010]
    assert [tpdo2_map[i].default for i in (1, 2, 3)] == [0x606C0020, 0x603F0010, 0x60610008]
    assert [rpdo1_map[i].default for i in (1, 2)] == [0x60400010, 0x60710010]
    for idx in (
        0x6040,
        0x6041,
        0x6060,
        0x6061,
        0x6064,
        0x606C,
        0x6071,
        0x6072,
        0x6076,
        0x6077,
        0x608F,
        0x6091,
        0x6092,
    ):
        assert idx in od


def test_boot_up_and_nmt() -> None:
    d = EmulatedDrive(DriveConfig(node_id=8))
    (boot,) = d.start()
    assert (boot.arbitration_id, bytes(boot.data)) == (0x708, b"\x00")
    assert d.nmt_state == pdo.HB_PRE_OPERATIONAL
    d.on_frame(pdo.encode_nmt(pdo.NMT_START, 9))  # other node
    assert d.nmt_state == pdo.HB_PRE_OPERATIONAL
    d.on_frame(pdo.encode_nmt(pdo.NMT_START, 8))
    assert d.nmt_state == pdo.HB_OPERATIONAL
    d.on_frame(pdo.encode_nmt(pdo.NMT_STOP, 0))
    assert d.nmt_state == pdo.HB_STOPPED
    d.mode = 10
    (reset,) = d.on_frame(pdo.encode_nmt(pdo.NMT_RESET_NODE, 8))
    assert reset.arbitration_id == 0x708 and d.mode == 0  # reset node: power-on values


def test_heartbeat_period_on_caller_clock() -> None:
    d = EmulatedDrive(DriveConfig(node_id=1, heartbeat_ms=10))
    d.start()
    times = [t * 1_000_000 for t in range(0, 35)]
    beats = [t for t in times if d.tick(t)]
    assert beats == [0, 10_000_000, 20_000_000, 30_000_000]
    assert d.tick(95_000_000)[0].data[0] == pdo.HB_PRE_OPERATIONAL
    assert d.tick(99_000_000) == []  # next slot is 100 ms: no drift after a late tick


def test_sample_without_velocity_tpdo_and_torque_actual_override() -> None:
    d = EmulatedDrive(DriveConfig(node_id=2, velocity_tpdo=False))
    d.start()
    d.on_frame(pdo.encode_nmt(pdo.NMT_START))
    (m,) = d.sample(JointSample(-5, 9, torque_actual_permille=-12))
    assert pdo.decode_tpdo1(m)[2:] == (-5, -12)


def test_value_not_fitting_tpdo_is_config_error() -> None:
    d = EmulatedDrive(DriveConfig(node_id=2))
    d.start()
    d.on_frame(pdo.encode_nmt(pdo.NMT_START))
    with pytest.raises(ConfigError, match="0x6092"):
        d.sample(JointSample(2**31, 0))


def test_malformed_rpdo_answers_emcy_and_junk_is_ignored() -> None:
    d = EmulatedDrive(DriveConfig(node_id=3))
    d.start()
    d.on_frame(pdo.encode_nmt(pdo.NMT_START))
    (e,) = d.on_frame(can.Message(arbitration_id=0x203, data=b"\x01", is_extended_id=False))
    assert pdo.decode_emcy(e).error_code == 0x8210
    assert d.on_frame(can.Message(arbitration_id=0x603, data=b"\x40", is_extended_id=False)) == []
    assert d.on_frame(can.Message(arbitration_id=0x000, data=b"\x01", is_extended_id=False)) == []


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        DriveConfig(node_id=0)
    with pytest.raises(ConfigError):
        DriveConfig(node_id=1, fd_slot=3, fd_slots=3)
