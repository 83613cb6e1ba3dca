"""DBC files for the cyclic frames of a layout, so cantools / SavvyCAN / PlotJuggler decode the bus.

Generated from the same layout and frame definitions as the codec (`hil.fieldbus.pdo`,
`hil.fieldbus.ftsensor`) so the two cannot disagree; `tests/test_pdo_dbc.py` checks the
shipped files in `hil/data/` are current and that cantools decodes codec frames to the
codec's values. Raw integer signals (scale 1): counts, per-mille, CiA 402 words.
Regenerate: `python -m hil.fieldbus.dbc` (writes hil/data/<layout>.dbc for each layout).
"""

from __future__ import annotations

from pathlib import Path

from cantools.database import Database, Message, Signal
from cantools.database.can.bus import Bus
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition
from cantools.database.can.formats.dbc.dbc_specifics import DbcSpecifics

from hil.fieldbus.layout import LAYOUT_DIR, Layout, load_layout, shipped_layouts

DATA_DIR = LAYOUT_DIR.parent


def _sig(
    name: str, start: int, length: int, signed: bool, big: bool = False, unit: str = ""
) -> Signal:
    # cantools numbers big-endian start bits from the MSB in DBC "sawtooth" order.
    if big:
        start = (start // 8) * 8 + 7
    return Signal(
        name=name,
        start=start,
        length=length,
        byte_order="big_endian" if big else "little_endian",
        is_signed=signed,
        unit=unit or None,
    )


# long function: one DBC message per frame kind of the layout, spelled out.
def layout_messages(layout: Layout) -> list[Message]:
    msgs: dict[int, Message] = {}
    for bus in layout.buses:
        for spec in bus.cycle_frames():
            cid = spec.can_id
            if cid in msgs:
                continue
            if spec.name == "SYNC":
                sigs = [_sig("SYNC_counter", 0, 8, False)] if spec.length else []
            elif spec.name.startswith("RPDO1_"):
                n = spec.name[6:]
                sigs = [
                    _sig(f"controlword_{n}", 0, 16, False),
                    _sig(f"target_torque_{n}", 16, 16, True, unit="permille"),
                ]
            elif spec.name.startswith("TPDO1_"):
                n = spec.name[6:]
                sigs = [
                    _sig(f"statusword_{n}", 0, 16, False),
                    _sig(f"position_actual_{n}", 16, 32, True, unit="counts"),
                    _sig(f"torque_actual_{n}", 48, 16, True, unit="permille"),
                ]
            elif spec.name.startswith("TPDO2_"):
                n = spec.name[6:]
                sigs = [
                    _sig(f"velocity_actual_{n}", 0, 32, True, unit="counts/s"),
                    _sig(f"error_code_{n}", 32, 16, False),
                    _sig(f"mode_display_{n}", 48, 8, True),
                ]
            elif spec.name.startswith("FD_TPDO_"):
                n = spec.name[8:]
                sigs = [
                    _sig(f"statusword_{n}", 0, 16, False),
                    _sig(f"position_actual_{n}", 16, 32, True, unit="counts"),
                    _sig(f"velocity_actual_{n}", 48, 32, True, unit="counts/s"),
                    _sig(f"torque_actual_{n}", 80, 16, True, unit="permille"),
                ]
            elif spec.name == "FD_COMMAND":
                sigs = []
                for slot, nid in enumerate(bus.node_ids):
                    sigs.append(_sig(f"controlword_{nid}", 32 * slot, 16, False))
                    sigs.append(
                        _sig(f"target_torque_{nid}", 32 * slot + 16, 16, True, unit="permille")
                    )
            elif spec.name == "FT_REQUEST":
                sigs = [_sig("FT_opcode", 0, 8, False)]
            elif spec.name == "FT_A":
                sigs = [
                    _sig(nm, 8 * i * 2, 16, True, big=True, unit="counts")
                    for i, nm in enumerate(("Fx", "Tx", "Fy", "Ty"))
                ]
            elif spec.name == "FT_B":
                sigs = [
                    _sig("Fz", 0, 16, True, big=True, unit="counts"),
                    _sig("Tz", 16, 16, True, big=True, unit="counts"),
                    _sig("FT_status", 32, 16, False, big=True),
                    _sig("FT_counter", 48, 16, False, big=True),
                ]
            else:
                raise AssertionError(f"no DBC definition for frame {spec.name}")
            msgs[cid] = Message(
                frame_id=cid,
                name=spec.name,
                length=spec.length,
                signals=sigs,
                is_fd=spec.fd,
                senders=None,
            )
    return [msgs[k] for k in sorted(msgs)]


def layout_dbc(layout: Layout) -> str:
    # A bus with fd_baudrate makes cantools write the VFrameFormat attribute (FD frames).
    first = layout.buses[0]
    bus = Bus(layout.name, baudrate=first.nominal_bitrate, fd_baudrate=first.data_bitrate)
    specifics = DbcSpecifics()
    if any(b.fd for b in layout.buses):
        # BusType "CAN FD" makes cantools write VFrameFormat, so FD frames stay FD.
        definition = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
        specifics.attribute_definitions["BusType"] = definition
        specifics.attributes["BusType"] = DbcAttribute("CAN FD", definition)
    db = Database(messages=layout_messages(layout), buses=[bus], dbc_specifics=specifics)
    return str(db.as_dbc_string())


def dbc_path(layout_name: str) -> Path:
    return DATA_DIR / f"{layout_name}.dbc"


def write_all() -> list[Path]:
    out = []
    for name in shipped_layouts():
        p = dbc_path(name)
        p.write_bytes(layout_dbc(load_layout(name)).encode())
        out.append(p)
    return out


if __name__ == "__main__":
    for path in write_all():
        print(path)
