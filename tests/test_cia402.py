"""CiA 402 state machine against the standard's transition table, and the drive's torque gate."""

from __future__ import annotations

import pytest

from hil.fieldbus import pdo
from hil.fieldbus.cia402 import (
    Cia402StateMachine,
    Command,
    State,
    decode_controlword,
    state_from_statusword,
)
from hil.fieldbus.drive import DriveConfig, EmulatedDrive, JointSample

S = State
# (from state, controlword, previous cw, expected state, transition number) per CiA 402 fig. 5.
TABLE = [
    (S.SWITCH_ON_DISABLED, 0x06, 0x00, S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, 0x07, 0x06, S.SWITCHED_ON, 3),
    (S.SWITCHED_ON, 0x0F, 0x07, S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, 0x07, 0x0F, S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, 0x06, 0x07, S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, 0x00, 0x06, S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, 0x02, 0x06, S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, 0x06, 0x0F, S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, 0x00, 0x0F, S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, 0x00, 0x07, S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, 0x02, 0x07, S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, 0x02, 0x0F, S.QUICK_STOP_ACTIVE, 11),
    (S.OPERATION_ENABLED, 0x0B, 0x0F, S.QUICK_STOP_ACTIVE, 11),  # bit 2 low = quick stop
    (S.QUICK_STOP_ACTIVE, 0x00, 0x02, S.SWITCH_ON_DISABLED, 12),
    (S.FAULT, 0x80, 0x00, S.SWITCH_ON_DISABLED, 15),
    (S.READY_TO_SWITCH_ON, 0x0F, 0x06, S.OPERATION_ENABLED, 4),  # 3 + 4 in one step
]


@pytest.mark.parametrize(("start", "cw", "prev", "end", "transition"), TABLE)
def test_transition_table(start: State, cw: int, prev: int, end: State, transition: int) -> None:
    sm = Cia402StateMachine(state=start, last_cw=prev)
    assert sm.apply_controlword(cw) == transition
    assert sm.state == end


@pytest.mark.parametrize("cw", [0x06, 0x07, 0x0F, 0x02, 0x00])
def test_commands_without_transition_leave_state(cw: int) -> None:
    # Commands with no arrow out of FAULT (only the reset edge leaves it).
    sm = Cia402StateMachine(state=S.FAULT)
    assert sm.apply_controlword(cw) is None
    assert sm.state == S.FAULT


def test_fault_reset_needs_rising_edge() -> None:
    sm = Cia402StateMachine(state=S.FAULT, last_cw=0x80)
    assert sm.apply_controlword(0x80) is None  # bit 7 held high: no edge
    assert sm.state == S.FAULT
    sm.apply_controlword(0x00)
    assert sm.apply_controlword(0x80) == 15


def test_fault_entry_and_reaction() -> None:
    sm = Cia402StateMachine(state=S.OPERATION_ENABLED)
    assert sm.fault() == 13
    assert sm.state == S.FAULT_REACTION_ACTIVE and not sm.torque_enabled
    assert sm.apply_controlword(0x0F) is None
    assert sm.cycle() == 14
    assert sm.state == S.FAULT


@pytest.mark.parametrize(
    ("option", "end", "transition"), [(2, S.SWITCH_ON_DISABLED, 12), (6, S.QUICK_STOP_ACTIVE, None)]
)
def test_quick_stop_option_codes(option: int, end: State, transition: int | None) -> None:
    sm = Cia402StateMachine(quick_stop_option=option, state=S.OPERATION_ENABLED, last_cw=0x0F)
    assert sm.apply_controlword(0x02) == 11
    assert not sm.torque_enabled
    assert sm.cycle() == transition
    assert sm.state == end


def test_quick_stop_back_to_enabled_with_option_6() -> None:
    sm = Cia402StateMachine(quick_stop_option=6, state=S.QUICK_STOP_ACTIVE, last_cw=0x02)
    assert sm.apply_controlword(0x0F) == 16
    assert sm.state == S.OPERATION_ENABLED
    sm2 = Cia402StateMachine(quick_stop_option=2, state=S.QUICK_STOP_ACTIVE, last_cw=0x02)
    assert sm2.apply_controlword(0x0F) is None


@pytest.mark.parametrize("state", list(State))
def test_statusword_roundtrip(state: State) -> None:
    sm = Cia402StateMachine(state=state)
    assert state_from_statusword(sm.statusword()) == state
    assert state_from_statusword(sm.statusword(limit_active=True, warning=True)) == state


def test_statusword_standard_values() -> None:
    # The notes' masks: SOD 0x40/0x4F, RTSO 0x21/0x6F, SO 0x23, OE 0x27, FAULT 0x08/0x4F.
    expect = {
        S.SWITCH_ON_DISABLED: (0x4F, 0x40),
        S.READY_TO_SWITCH_ON: (0x6F, 0x21),
        S.SWITCHED_ON: (0x6F, 0x23),
        S.OPERATION_ENABLED: (0x6F, 0x27),
        S.FAULT: (0x4F, 0x08),
    }
    for st, (mask, val) in expect.items():
        assert Cia402StateMachine(state=st).statusword() & mask == val


def test_decode_controlword_masks() -> None:
    assert decode_controlword(0x06, 0) == Command.SHUTDOWN
    assert decode_controlword(0x7E, 0) == Command.SHUTDOWN  # bits 4-6 are mode specific
    assert decode_controlword(0x07, 0) == Command.SWITCH_ON
    assert decode_controlword(0x0F, 0) == Command.ENABLE_OPERATION
    assert decode_controlword(0x0D, 0) == Command.DISABLE_VOLTAGE
    assert decode_controlword(0x0B, 0) == Command.QUICK_STOP
    assert decode_controlword(0x8F, 0) == Command.FAULT_RESET
    assert decode_controlword(0x8F, 0x80) == Command.NONE


# --- drive: torque gate and clamp -----------------------------------------------------------


def _operational(cfg: DriveConfig) -> EmulatedDrive:
    d = EmulatedDrive(cfg)
    d.start()
    d.on_frame(pdo.encode_nmt(pdo.NMT_START, 0))
    return d


def _cycle(d: EmulatedDrive, cw: int, tq: int) -> int:
    d.on_frame(pdo.encode_rpdo1(d.node_id, cw, tq))
    return d.latch()


def _enable(d: EmulatedDrive, tq: int = 0) -> None:
    for cw in (0x06, 0x0F):
        _cycle(d, cw, tq)
    assert d.state == S.OPERATION_ENABLED


def test_drive_refuses_torque_unless_operation_enabled() -> None:
    d = _operational(DriveConfig(node_id=3))
    d.mode = 10
    assert _cycle(d, 0x00, 500) == 0  # switch on disabled
    assert _cycle(d, 0x06, 500) == 0  # ready to switch on
    assert _cycle(d, 0x07, 500) == 0  # switched on
    assert _cycle(d, 0x0F, 500) == 500  # operation enabled
    assert _cycle(d, 0x02, 500) == 0  # quick stop
    assert d.state == S.QUICK_STOP_ACTIVE


def test_drive_refuses_torque_without_cst_mode() -> None:
    d = _operational(DriveConfig(node_id=3))
    _enable(d)
    assert _cycle(d, 0x0F, 400) == 0  # 0x6060 never written: no mode, no torque
    d.mode = 10
    assert _cycle(d, 0x0F, 400) == 400


def test_drive_refuses_torque_outside_nmt_operational() -> None:
    d = EmulatedDrive(DriveConfig(node_id=2))
    d.start()
    d.mode = 10
    assert d.on_frame(pdo.encode_rpdo1(2, 0x0F, 100)) == []  # PDOs ignored in pre-operational
    assert d.latch() == 0
    assert d.sample(JointSample(1, 2)) == []  # and no TPDOs


def test_torque_clamped_at_6072() -> None:
    d = _operational(DriveConfig(node_id=4, max_torque_permille=800))
    d.mode = 10
    _enable(d)
    assert _cycle(d, 0x0F, 1200) == 800
    assert d.statusword & 0x0800  # internal limit active
    assert _cycle(d, 0x0F, -32768) == -800
    assert _cycle(d, 0x0F, 799) == 799
    assert not d.statusword & 0x0800


def test_rpdo_latched_at_sync_not_on_reception() -> None:
    d = _operational(DriveConfig(node_id=1))
    d.mode = 10
    _enable(d)
    _cycle(d, 0x0F, 100)
    d.on_frame(pdo.encode_rpdo1(1, 0x0F, 200))
    d.on_frame(pdo.encode_rpdo1(1, 0x0F, 300))  # the last RPDO before SYNC wins
    assert d.applied_torque_permille == 100
    assert d.latch() == 300


def test_rpdo_timeout_faults_with_emcy() -> None:
    d = _operational(DriveConfig(node_id=5, rpdo_timeout_syncs=2))
    d.mode = 10
    _enable(d, 0)
    _cycle(d, 0x0F, 100)
    assert d.latch() == 100  # one SYNC without RPDO: holds the last value
    assert d.latch() == 0  # second missed: fault reaction, torque off
    frames = d.sample(JointSample(0, 0))
    emcy = [pdo.decode_emcy(m) for m in frames if m.arbitration_id == 0x85]
    assert d.state == S.FAULT_REACTION_ACTIVE
    assert [(e.error_code, e.error_register) for e in emcy] == [(0x8250, 0x01)]
    d.latch()
    assert d.state == S.FAULT
    d.on_frame(pdo.encode_rpdo1(5, 0x80, 0))
    d.latch()
    assert d.state == S.SWITCH_ON_DISABLED
    reset = [pdo.decode_emcy(m) for m in d.sample(JointSample(0, 0)) if m.arbitration_id == 0x85]
    assert reset and reset[0].error_code == 0 and d.error_code == 0
