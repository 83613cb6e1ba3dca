"""The shipped DBC files are current and cantools decodes codec frames to the codec's values."""

from __future__ import annotations

import cantools
import pytest

from hil.fieldbus import pdo
from hil.fieldbus.dbc import dbc_path, layout_dbc
from hil.fieldbus.ftsensor import encode_ft
from hil.fieldbus.layout import load_layout, shipped_layouts


@pytest.mark.parametrize("name", shipped_layouts())
def test_shipped_dbc_is_current(name: str) -> None:
    assert dbc_path(name).read_bytes() == layout_dbc(load_layout(name)).encode(), (
        "regenerate with: python -m hil.fieldbus.dbc"
    )


def test_cantools_decodes_classical_frames() -> None:
    db = cantools.database.load_file(str(dbc_path("classical_3bus_vel")))
    m = pdo.encode_tpdo1(3, 0x1237, -123456, -321)
    assert db.decode_message(m.arbitration_id, m.data) == {
        "statusword_3": 0x1237,
        "position_actual_3": -123456,
        "torque_actual_3": -321,
    }
    m = pdo.encode_rpdo1(5, 0x0F, -999)
    assert db.decode_message(m.arbitration_id, m.data) == {
        "controlword_5": 15,
        "target_torque_5": -999,
    }
    m = pdo.encode_tpdo2(6, -70000, 0x8250, 10)
    assert db.decode_message(m.arbitration_id, m.data) == {
        "velocity_actual_6": -70000,
        "error_code_6": 0x8250,
        "mode_display_6": 10,
    }
    a, b = encode_ft(0x20, [1, -2, 3, -4, 5, -6], 1, 77)
    assert db.decode_message(a.arbitration_id, a.data) == {"Fx": 1, "Tx": -4, "Fy": -2, "Ty": 5}
    assert db.decode_message(b.arbitration_id, b.data) == {
        "Fz": 3,
        "Tz": -6,
        "FT_status": 1,
        "FT_counter": 77,
    }


def test_cantools_decodes_fd_frames() -> None:
    db = cantools.database.load_file(str(dbc_path("canfd_1bus")))
    m = pdo.encode_fd_command([(0x0F, 100 * i - 300) for i in range(6)])
    dec = db.decode_message(m.arbitration_id, m.data)
    assert [dec[f"target_torque_{n}"] for n in range(1, 7)] == [-300, -200, -100, 0, 100, 200]
    assert db.get_message_by_frame_id(pdo.FD_COMMAND_ID).is_fd
    m = pdo.encode_fd_tpdo(4, 0x0237, 2**31 - 1, -(2**31), -1000)
    assert db.decode_message(m.arbitration_id, m.data) == {
        "statusword_4": 0x237,
        "position_actual_4": 2**31 - 1,
        "velocity_actual_4": -(2**31),
        "torque_actual_4": -1000,
    }
