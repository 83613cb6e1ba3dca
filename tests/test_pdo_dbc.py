"""The shipped DBC files are current and cantools decodes codec frames to the codec's values."""

from __future__ import annotations

import can
import cantools
import pytest
from cantools.typechecking import SignalDictType

from hil.fieldbus import pdo
from hil.fieldbus.dbc import dbc_path, layout_dbc
from hil.fieldbus.ftsensor import encode_ft
from hil.fieldbus.layout import load_layout, shipped_layouts


def _load(name: str) -> cantools.database.Database:
    db = cantools.database.load_file(str(dbc_path(name)))
    assert isinstance(db, cantools.database.Database)  # a CAN database, not a diagnostics one
    return db


def _decode(db: cantools.database.Database, m: can.Message) -> SignalDictType:
    dec = db.decode_message(m.arbitration_id, bytes(m.data))
    assert isinstance(dec, dict)  # a plain message, not a container's list of parts
    return dec


@pytest.mark.parametrize("name", shipped_layouts())
def test_shipped_dbc_is_current(name: str) -> None:
    assert dbc_path(name).read_bytes() == layout_dbc(load_layout(name)).encode(), (
        "regenerate with: python -m hil.fieldbus.dbc"
    )


def test_cantools_decodes_classical_frames() -> None:
    db = _load("classical_3bus_vel")
    m = pdo.encode_tpdo1(3, 0x1237, -123456, -321)
    assert _decode(db, m) == {
        "statusword_3": 0x1237,
        "position_actual_3": -123456,
        "torque_actual_3": -321,
    }
    m = pdo.encode_rpdo1(5, 0x0F, -999)
    assert _decode(db, m) == {
        "controlword_5": 15,
        "target_torque_5": -999,
    }
    m = pdo.encode_tpdo2(6, -70000, 0x8250, 10)
    assert _decode(db, m) == {
        "velocity_actual_6": -70000,
        "error_code_6": 0x8250,
        "mode_display_6": 10,
    }
    a, b = encode_ft(0x20, [1, -2, 3, -4, 5, -6], 1, 77)
    assert _decode(db, a) == {"Fx": 1, "Tx": -4, "Fy": -2, "Ty": 5}
    assert _decode(db, b) == {
        "Fz": 3,
        "Tz": -6,
        "FT_status": 1,
        "FT_counter": 77,
    }


def test_cantools_decodes_fd_frames() -> None:
    db = _load("canfd_1bus")
    m = pdo.encode_fd_command([(0x0F, 100 * i - 300) for i in range(6)])
    dec = _decode(db, m)
    assert [dec[f"target_torque_{n}"] for n in range(1, 7)] == [-300, -200, -100, 0, 100, 200]
    assert db.get_message_by_frame_id(pdo.FD_COMMAND_ID).is_fd
    m = pdo.encode_fd_tpdo(4, 0x0237, 2**31 - 1, -(2**31), -1000)
    assert _decode(db, m) == {
        "statusword_4": 0x237,
        "position_actual_4": 2**31 - 1,
        "velocity_actual_4": -(2**31),
        "torque_actual_4": -1000,
    }
