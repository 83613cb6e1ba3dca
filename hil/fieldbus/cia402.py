"""The CiA 402 (IEC 61800-7-201) power drive state machine, pure and side-effect free.

Controlword commands are decoded with the masks of the standard (Beckhoff SSC
`cia402appl.h` and python canopen `profiles/p402.py` agree), the statusword is encoded
from the state, and the transition numbers 0..16 of the standard are the ones named in
the comments. Quick-stop reaction (0x605A quick stop option code) in cyclic synchronous
torque mode: the "ramp" of a torque-mode drive is modelled as instantaneous, so every
option code means torque off at once; codes 0..4 then complete to SWITCH ON DISABLED
(transition 12) at the next drive cycle, codes 5..8 stay in QUICK STOP ACTIVE, from where
enable operation returns to OPERATION ENABLED (transition 16). A fault enters FAULT
REACTION ACTIVE (13, torque off) and completes to FAULT (14) at the next cycle. FAULT is
left only by the standard's procedure, a rising edge of controlword bit 7 (transition 15);
while the drive still sees the fault's cause (`reset_inhibited`), the edge is consumed and
the drive stays in FAULT, as real drives refuse to reset an active fault.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class State(enum.IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


class Command(enum.Enum):
    """The device-control commands a controlword can carry."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch_on"
    SWITCH_ON_ENABLE = "switch_on_enable_operation"
    DISABLE_VOLTAGE = "disable_voltage"
    QUICK_STOP = "quick_stop"
    DISABLE_OPERATION = "disable_operation"
    ENABLE_OPERATION = "enable_operation"
    FAULT_RESET = "fault_reset"
    NONE = "none"  # bit 7 held high after a reset edge, or a reserved pattern


# Controlword values a master sends (lowest bits; bits 4-6, 8-15 are mode/vendor specific).
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_DISABLE_OPERATION = 0x0007
CW_FAULT_RESET = 0x0080

# Statusword bits.
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 1 = quick stop NOT active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_INTERNAL_LIMIT = 1 << 11
SW_CST_FOLLOWS_TARGET = 1 << 12  # CSx: drive follows the command value

# State bits of the statusword (without voltage-enabled, remote and mode bits).
_STATE_BITS = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021,
    State.SWITCHED_ON: 0x0023,
    State.OPERATION_ENABLED: 0x0027,
    State.QUICK_STOP_ACTIVE: 0x0007,
    State.FAULT_REACTION_ACTIVE: 0x000F,
    State.FAULT: 0x0008,
}
_VOLTAGE_ON = {
    State.READY_TO_SWITCH_ON,
    State.SWITCHED_ON,
    State.OPERATION_ENABLED,
    State.QUICK_STOP_ACTIVE,
    State.FAULT_REACTION_ACTIVE,
}



def _state_statusword(state: State) -> int:
    """A state's statusword bits: state, remote, voltage enabled, CST follows the target."""
    sw = _STATE_BITS[state] | SW_REMOTE
    if state in _VOLTAGE_ON:
        sw |= SW_VOLTAGE_ENABLED
    if state == State.OPERATION_ENABLED:
        sw |= SW_CST_FOLLOWS_TARGET
    return sw


# Indexed by the state's value (an IntEnum): one lookup per TPDO, no enum hashing.
_STATUSWORD_OF_STATE = tuple(_state_statusword(State(v)) for v in range(max(State) + 1))


def decode_controlword(cw: int, previous_cw: int) -> Command:
    """The command in `cw`; `previous_cw` is needed for the fault-reset rising edge."""
    if cw & 0x80:
        return Command.FAULT_RESET if not previous_cw & 0x80 else Command.NONE
    if cw & 0x82 == 0x00:
        return Command.DISABLE_VOLTAGE
    if cw & 0x86 == 0x02:
        return Command.QUICK_STOP
    if cw & 0x87 == 0x06:
        return Command.SHUTDOWN
    if cw & 0x8F == 0x07:
        return Command.SWITCH_ON  # also "disable operation" in OPERATION ENABLED
    if cw & 0x8F == 0x0F:
        return Command.ENABLE_OPERATION
    return Command.NONE


def state_from_statusword(sw: int) -> State:
    """Decode a statusword (any vendor bits) into its state, with the standard's masks."""
    if sw & 0x4F == 0x00:
        return State.NOT_READY_TO_SWITCH_ON
    if sw & 0x4F == 0x40:
        return State.SWITCH_ON_DISABLED
    if sw & 0x4F == 0x0F:
        return State.FAULT_REACTION_ACTIVE
    if sw & 0x4F == 0x08:
        return State.FAULT
    masked = sw & 0x6F
    for state in (
        State.READY_TO_SWITCH_ON,
        State.SWITCHED_ON,
        State.OPERATION_ENABLED,
        State.QUICK_STOP_ACTIVE,
    ):
        if masked == _STATE_BITS[state]:
            return state
    # Reserved combinations: report as not ready (the safe reading: torque off).
    return State.NOT_READY_TO_SWITCH_ON


def quick_stop_stays_active(option_code: int) -> bool:
    """0x605A codes 5..8 keep the drive in QUICK STOP ACTIVE after the stop."""
    return 5 <= option_code <= 8


@dataclass
class Cia402StateMachine:
    """One drive's device-control state.

    Mutable on purpose (it is the drive's state); every method is deterministic and
    returns the transition number taken (or None), so tests check the standard's table.
    """

    quick_stop_option: int = 2  # 0x605A default: quick stop ramp, then switch on disabled
    state: State = State.NOT_READY_TO_SWITCH_ON
    last_cw: int = 0

    def boot(self) -> int:
        """Transitions 0 + 1: self-test done, power electronics waits in SWITCH ON DISABLED."""
        self.state = State.SWITCH_ON_DISABLED
        return 1

    # long function: the CiA 402 transition table, one case per transition.
    def apply_controlword(self, cw: int, *, reset_inhibited: bool = False) -> int | None:
        """Apply one controlword; returns the transition number (3+4 returns 4).

        `reset_inhibited`: the fault's cause is still present, so a fault-reset edge is
        consumed without leaving FAULT (the master must send a new edge once it is gone).
        """
        s = self.state
        if s is State.OPERATION_ENABLED and cw & 0x8F == 0x0F:
            # The cyclic case, every SYNC of a running drive: ENABLE OPERATION (bit 7 clear,
            # so no reset edge either) keeps OPERATION ENABLED; the table's answer, early.
            self.last_cw = cw & 0xFFFF
            return None
        cmd = decode_controlword(cw, self.last_cw)
        self.last_cw = cw & 0xFFFF
        if s in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
            return None  # automatic states: the controlword is ignored
        if s == State.FAULT:
            if cmd == Command.FAULT_RESET and not reset_inhibited:
                self.state = State.SWITCH_ON_DISABLED
                return 15
            return None
        if s == State.SWITCH_ON_DISABLED:
            if cmd == Command.SHUTDOWN:
                self.state = State.READY_TO_SWITCH_ON
                return 2
            return None
        if s == State.READY_TO_SWITCH_ON:
            if cmd in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
                self.state = State.SWITCH_ON_DISABLED
                return 7
            if cmd == Command.SWITCH_ON:
                self.state = State.SWITCHED_ON
                return 3
            if cmd == Command.ENABLE_OPERATION:
                # 0x0F carries the switch-on bits too: 3 then 4 (Beckhoff SSC does so).
                self.state = State.OPERATION_ENABLED
                return 4
            return None
        if s == State.SWITCHED_ON:
            if cmd == Command.SHUTDOWN:
                self.state = State.READY_TO_SWITCH_ON
                return 6
            if cmd in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
                self.state = State.SWITCH_ON_DISABLED
                return 10
            if cmd == Command.ENABLE_OPERATION:
                self.state = State.OPERATION_ENABLED
                return 4
            return None
        if s == State.OPERATION_ENABLED:
            if cmd == Command.SWITCH_ON:  # = disable operation
                self.state = State.SWITCHED_ON
                return 5
            if cmd == Command.SHUTDOWN:
                self.state = State.READY_TO_SWITCH_ON
                return 8
            if cmd == Command.DISABLE_VOLTAGE:
                self.state = State.SWITCH_ON_DISABLED
                return 9
            if cmd == Command.QUICK_STOP:
                self.state = State.QUICK_STOP_ACTIVE
                return 11
            return None
        # QUICK_STOP_ACTIVE
        if cmd == Command.DISABLE_VOLTAGE:
            self.state = State.SWITCH_ON_DISABLED
            return 12
        if cmd == Command.ENABLE_OPERATION and quick_stop_stays_active(self.quick_stop_option):
            self.state = State.OPERATION_ENABLED
            return 16
        return None

    def fault(self) -> int:
        """Transition 13 from any state: a fault was detected."""
        self.state = State.FAULT_REACTION_ACTIVE
        return 13

    def cycle(self) -> int | None:
        """Complete the automatic transitions at a drive cycle (SYNC): 14, or 12 after a quick stop."""
        if self.state is State.OPERATION_ENABLED:  # the cyclic case: nothing to complete
            return None
        if self.state == State.FAULT_REACTION_ACTIVE:
            self.state = State.FAULT
            return 14
        if self.state == State.QUICK_STOP_ACTIVE and not quick_stop_stays_active(
            self.quick_stop_option
        ):
            self.state = State.SWITCH_ON_DISABLED
            return 12
        return None

    @property
    def torque_enabled(self) -> bool:
        """Only OPERATION ENABLED produces torque (quick stop and fault reaction: torque off in CST)."""
        # `is` first (the cyclic case, cheaper than IntEnum's ==); == still for a plain int state.
        return self.state is State.OPERATION_ENABLED or self.state == State.OPERATION_ENABLED

    def statusword(self, *, limit_active: bool = False, warning: bool = False) -> int:
        sw = _STATUSWORD_OF_STATE[self.state]
        if limit_active:
            sw |= SW_INTERNAL_LIMIT
        if warning:
            sw |= SW_WARNING
        return sw
