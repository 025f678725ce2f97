"""The CiA 402 drive state machine: statusword decoding, controlword commands, transitions.

Statusword (0x6041) bits 0–3, 5, 6 give the state (x = any):

    Not ready to switch on   xxxx xxxx x0xx 0000      Switch on disabled   x1xx 0000
    Ready to switch on       x01x 0001                Switched on          x01x 0011
    Operation enabled        x01x 0111                Quick stop active    x00x 0111
    Fault reaction active    x0xx 1111                Fault                x0xx 1000

Controlword (0x6040) bits 7, 3, 2, 1, 0 give the command:

    Shutdown            0 x 1 1 0     transitions 2, 6, 8
    Switch on           0 0 1 1 1     transition 3 (disable operation, 5, from OPERATION ENABLED)
    Switch on + enable  0 1 1 1 1     transitions 3 + 4 (from READY TO SWITCH ON)
    Enable operation    0 1 1 1 1     transitions 4, 16
    Disable voltage     0 x x 0 x     transitions 7, 9, 10, 12
    Quick stop          0 x 0 1 x     transitions 7, 10, 11
    Fault reset         0 → 1 edge    transition 15

Transitions 0, 1 (power-up), 13 (any fault), 14 (fault reaction done) are the drive's own;
12 is also taken automatically after a quick stop when the quick stop option code
(0x605A) is 1–4; with 5–8 the drive stays in QUICK STOP ACTIVE, from where 16 is allowed.
"""
from __future__ import annotations

import enum


class State(enum.Enum):
    """Drive states with (statusword mask, value)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def mask(self) -> int:
        return self.value[0]

    @property
    def bits(self) -> int:
        """The state's statusword bits (the `x` bits clear)."""
        return self.value[1]


class Command(enum.Enum):
    """Device-control commands with (controlword mask, value) for bits 7, 3, 2, 1, 0."""

    SHUTDOWN = (0x87, 0x06)
    SWITCH_ON = (0x8F, 0x07)
    ENABLE_OPERATION = (0x8F, 0x0F)
    DISABLE_VOLTAGE = (0x82, 0x00)
    QUICK_STOP = (0x86, 0x02)
    FAULT_RESET = (0x80, 0x80)

    @property
    def mask(self) -> int:
        return self.value[0]

    @property
    def word(self) -> int:
        """A controlword giving this command (the `x` bits clear)."""
        return self.value[1]


#: Disable operation is the switch-on pattern given in OPERATION ENABLED.
DISABLE_OPERATION = Command.SWITCH_ON

# Statusword bits besides the state
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5          # 0 = quick stop active
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_OMS_12 = 1 << 12             # PP: set-point acknowledge; CSP: drive follows target; HM: homing attained
SW_OMS_13 = 1 << 13             # PP, CSP: following error; HM: homing error

# Controlword bits besides the command
CW_NEW_SETPOINT = 1 << 4        # PP: rising edge takes the target; HM: start homing
CW_CHANGE_IMMEDIATELY = 1 << 5  # PP: the new set-point replaces the one in progress
CW_RELATIVE = 1 << 6            # PP: target relative to the current one
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

#: Transition number → (from state, command or None for the drive's own, to state).
S, C = State, Command
TRANSITIONS: dict[int, tuple[State | None, Command | None, State]] = {
    0: (None, None, S.NOT_READY_TO_SWITCH_ON),
    1: (S.NOT_READY_TO_SWITCH_ON, None, S.SWITCH_ON_DISABLED),
    2: (S.SWITCH_ON_DISABLED, C.SHUTDOWN, S.READY_TO_SWITCH_ON),
    3: (S.READY_TO_SWITCH_ON, C.SWITCH_ON, S.SWITCHED_ON),
    4: (S.SWITCHED_ON, C.ENABLE_OPERATION, S.OPERATION_ENABLED),
    5: (S.OPERATION_ENABLED, DISABLE_OPERATION, S.SWITCHED_ON),
    6: (S.SWITCHED_ON, C.SHUTDOWN, S.READY_TO_SWITCH_ON),
    7: (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    8: (S.OPERATION_ENABLED, C.SHUTDOWN, S.READY_TO_SWITCH_ON),
    9: (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    10: (S.SWITCHED_ON, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    11: (S.OPERATION_ENABLED, C.QUICK_STOP, S.QUICK_STOP_ACTIVE),
    12: (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    13: (None, None, S.FAULT_REACTION_ACTIVE),
    14: (S.FAULT_REACTION_ACTIVE, None, S.FAULT),
    15: (S.FAULT, C.FAULT_RESET, S.SWITCH_ON_DISABLED),
    16: (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION, S.OPERATION_ENABLED),
}
#: Quick stop also takes transitions 7 (from READY TO SWITCH ON) and 10 (from SWITCHED ON).
_QUICK_STOP_ALSO = {S.READY_TO_SWITCH_ON: 7, S.SWITCHED_ON: 10}
del S, C


def decode_state(statusword: int) -> State:
    """The state a statusword shows (ValueError for a pattern the standard does not define)."""
    for state in State:
        if statusword & state.mask == state.bits:
            return state
    raise ValueError(f"statusword 0x{statusword:04X} shows no CiA 402 state")


def decode_command(controlword: int) -> Command:
    """The command a controlword gives.  Bit 7 set reads as FAULT_RESET (it acts on its
    rising edge, which the drive detects); otherwise the first matching pattern in the
    order disable voltage, quick stop, shutdown, switch on, enable operation (which
    together cover every word)."""
    if controlword & Command.FAULT_RESET.mask:
        return Command.FAULT_RESET
    for command in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP, Command.SHUTDOWN, Command.SWITCH_ON):
        if controlword & command.mask == command.word:
            return command
    return Command.ENABLE_OPERATION  # bits 3..0 all set: the one pattern left


def transition(state: State, command: Command, fault_reset_edge: bool = False,
               quick_stop_option: int = 2) -> tuple[State, int | None]:
    """(new state, transition number or None) when a drive in `state` gets `command`.

    FAULT_RESET acts only on a rising edge (`fault_reset_edge`).  Switch on + enable in
    READY TO SWITCH ON takes 3 then 4 (reported as 4).  Enable operation in QUICK STOP
    ACTIVE (16) needs a quick stop option code 5–8.  A command with no transition from
    `state` leaves it unchanged (None).
    """
    if command is Command.FAULT_RESET:
        return (State.SWITCH_ON_DISABLED, 15) if state is State.FAULT and fault_reset_edge else (state, None)
    if command is Command.QUICK_STOP and state in _QUICK_STOP_ALSO:
        return State.SWITCH_ON_DISABLED, _QUICK_STOP_ALSO[state]
    if command is Command.ENABLE_OPERATION and state is State.READY_TO_SWITCH_ON:
        return State.OPERATION_ENABLED, 4
    if command is Command.ENABLE_OPERATION and state is State.QUICK_STOP_ACTIVE and not 5 <= quick_stop_option <= 8:
        return state, None
    for number, (src, cmd, dst) in TRANSITIONS.items():
        if src is state and cmd is command:
            return dst, number
    return state, None


#: The command that moves a drive one step towards OPERATION ENABLED (None: wait or done).
#: From QUICK STOP ACTIVE the path goes through SWITCH ON DISABLED, valid for every option code.
TOWARDS_ENABLED: dict[State, Command | None] = {
    State.NOT_READY_TO_SWITCH_ON: None,
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
    State.SWITCHED_ON: Command.ENABLE_OPERATION,
    State.OPERATION_ENABLED: None,
    State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
    State.FAULT_REACTION_ACTIVE: None,
    State.FAULT: Command.FAULT_RESET,
}

_BIT_NAMES = ((SW_VOLTAGE_ENABLED, "VOLTAGE_ENABLED"), (SW_WARNING, "WARNING"), (SW_REMOTE, "REMOTE"),
              (SW_TARGET_REACHED, "TARGET_REACHED"), (SW_INTERNAL_LIMIT, "INTERNAL_LIMIT"))
#: Names of statusword bits 12 and 13 per mode of operation.
MODE_BIT_NAMES = {1: ("SETPOINT_ACKNOWLEDGE", "FOLLOWING_ERROR"), 6: ("HOMING_ATTAINED", "HOMING_ERROR"),
                  8: ("FOLLOWS_TARGET", "FOLLOWING_ERROR")}


def statusword_flags(statusword: int, mode: int | None = None) -> tuple[str, ...]:
    """The state's name, then the names of the other set bits (12, 13 named per `mode`)."""
    try:
        names = [decode_state(statusword).name]
    except ValueError:
        names = [f"UNDEFINED_STATE_0x{statusword & 0x6F:02X}"]
    names += [name for bit, name in _BIT_NAMES if statusword & bit]
    bit12, bit13 = MODE_BIT_NAMES.get(mode, ("MODE_BIT_12", "MODE_BIT_13"))
    names += [name for bit, name in ((SW_OMS_12, bit12), (SW_OMS_13, bit13)) if statusword & bit]
    return tuple(names)
