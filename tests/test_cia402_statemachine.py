"""CiA 402 state machine against the standard's tables (CiA 402-2 §6.3: statusword Table 30,
controlword Table 28 / 29, transitions Figure 8) written out here bit by bit."""
import itertools
import time

import canopen
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.cia402 import od as O
from hal.cia402.bus import new_network
from hal.cia402.emulator import EmulatedCia402Chain
from hal.cia402.statemachine import (
    TOWARDS_ENABLED,
    TRANSITIONS,
    Command,
    State,
    decode_command,
    decode_state,
    statusword_flags,
    transition,
)

# Statusword patterns, bits 6 5 3 2 1 0 as in the standard (x = don't care), bit 4 and 7.. free.
STATUS_PATTERNS = {
    State.NOT_READY_TO_SWITCH_ON: "0x0000",
    State.SWITCH_ON_DISABLED: "1x0000",
    State.READY_TO_SWITCH_ON: "010001",
    State.SWITCHED_ON: "010011",
    State.OPERATION_ENABLED: "010111",
    State.QUICK_STOP_ACTIVE: "000111",
    State.FAULT_REACTION_ACTIVE: "0x1111",
    State.FAULT: "0x1000",
}
STATUS_BITS = (6, 5, 3, 2, 1, 0)

# Controlword patterns, bits 7 3 2 1 0.
COMMAND_PATTERNS = {
    Command.SHUTDOWN: "0x110",
    Command.SWITCH_ON: "00111",
    Command.ENABLE_OPERATION: "01111",
    Command.DISABLE_VOLTAGE: "0xx0x",
    Command.QUICK_STOP: "0x01x",
}
COMMAND_BITS = (7, 3, 2, 1, 0)

S, C = State, Command
# (transition, from, controlword, to) of the standard's figure; the controlword is one
# concrete word of the command (the standard's x bits chosen arbitrarily: 0 or 1 below).
STANDARD = [
    (2, S.SWITCH_ON_DISABLED, 0x0006, S.READY_TO_SWITCH_ON),
    (3, S.READY_TO_SWITCH_ON, 0x0007, S.SWITCHED_ON),
    (4, S.SWITCHED_ON, 0x000F, S.OPERATION_ENABLED),
    (5, S.OPERATION_ENABLED, 0x0007, S.SWITCHED_ON),
    (6, S.SWITCHED_ON, 0x0006, S.READY_TO_SWITCH_ON),
    (6, S.SWITCHED_ON, 0x000E, S.READY_TO_SWITCH_ON),
    (7, S.READY_TO_SWITCH_ON, 0x0000, S.SWITCH_ON_DISABLED),
    (7, S.READY_TO_SWITCH_ON, 0x0002, S.SWITCH_ON_DISABLED),   # quick stop
    (8, S.OPERATION_ENABLED, 0x0006, S.READY_TO_SWITCH_ON),
    (9, S.OPERATION_ENABLED, 0x0000, S.SWITCH_ON_DISABLED),
    (9, S.OPERATION_ENABLED, 0x000D, S.SWITCH_ON_DISABLED),
    (10, S.SWITCHED_ON, 0x0000, S.SWITCH_ON_DISABLED),
    (10, S.SWITCHED_ON, 0x000B, S.SWITCH_ON_DISABLED),        # quick stop
    (11, S.OPERATION_ENABLED, 0x0002, S.QUICK_STOP_ACTIVE),
    (11, S.OPERATION_ENABLED, 0x000B, S.QUICK_STOP_ACTIVE),
    (12, S.QUICK_STOP_ACTIVE, 0x0000, S.SWITCH_ON_DISABLED),
    (15, S.FAULT, 0x0080, S.SWITCH_ON_DISABLED),
    (16, S.QUICK_STOP_ACTIVE, 0x000F, S.OPERATION_ENABLED),
]


def _matches(word: int, pattern: str, bits) -> bool:
    return all(ch == "x" or (word >> bit & 1) == int(ch) for ch, bit in zip(pattern, bits))


def _words(pattern: str, bits, free=()):
    """Every word matching `pattern` (x bits both ways), with the `free` bits both ways too."""
    xs = [bit for ch, bit in zip(pattern, bits) if ch == "x"] + list(free)
    base = sum(1 << bit for ch, bit in zip(pattern, bits) if ch == "1")
    for combo in itertools.product((0, 1), repeat=len(xs)):
        yield base | sum(v << bit for v, bit in zip(combo, xs))


@pytest.mark.parametrize("state", list(State))
def test_every_statusword_of_a_state_decodes_to_it(state):
    for word in _words(STATUS_PATTERNS[state], STATUS_BITS, free=(4, 7, 9, 10, 11, 12, 13, 14, 15)):
        assert decode_state(word) is state, f"0x{word:04X}"
    assert _matches(state.bits, STATUS_PATTERNS[state], STATUS_BITS)


@given(st.integers(0, 0xFFFF))
def test_statusword_decodes_to_the_one_matching_state(word):
    matching = [s for s, p in STATUS_PATTERNS.items() if _matches(word, p, STATUS_BITS)]
    if matching:
        assert matching == [decode_state(word)]
    else:
        with pytest.raises(ValueError, match=f"0x{word:04X}"):
            decode_state(word)


@pytest.mark.parametrize("command", [c for c in Command if c is not Command.FAULT_RESET])
def test_every_controlword_of_a_command_decodes_to_it(command):
    for word in _words(COMMAND_PATTERNS[command], COMMAND_BITS, free=(4, 5, 6, 8)):
        assert decode_command(word) is command, f"0x{word:04X}"
    assert _matches(command.word, COMMAND_PATTERNS[command], COMMAND_BITS)


def test_bit_7_reads_as_fault_reset():
    for word in _words("1xxxx", COMMAND_BITS):
        assert decode_command(word) is Command.FAULT_RESET


@pytest.mark.parametrize("number, src, word, dst", STANDARD)
def test_transitions_of_the_standard(number, src, word, dst):
    new, taken = transition(src, decode_command(word), fault_reset_edge=True, quick_stop_option=6)
    assert (new, taken) == (dst, number)
    assert TRANSITIONS[number][0] in (src, None) and TRANSITIONS[number][2] is dst


def test_switch_on_and_enable_from_ready_takes_3_and_4():
    assert transition(S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION) == (S.OPERATION_ENABLED, 4)


def test_fault_reset_needs_the_rising_edge_and_a_fault():
    assert transition(S.FAULT, C.FAULT_RESET, fault_reset_edge=False) == (S.FAULT, None)
    assert transition(S.OPERATION_ENABLED, C.FAULT_RESET, fault_reset_edge=True) == (S.OPERATION_ENABLED, None)


def test_enable_from_quick_stop_depends_on_the_option_code():
    for option in range(0, 9):
        expected = (S.OPERATION_ENABLED, 16) if option >= 5 else (S.QUICK_STOP_ACTIVE, None)
        assert transition(S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION, quick_stop_option=option) == expected


def test_commands_without_a_transition_leave_the_state():
    assert transition(S.SWITCH_ON_DISABLED, C.SWITCH_ON) == (S.SWITCH_ON_DISABLED, None)
    assert transition(S.SWITCH_ON_DISABLED, C.QUICK_STOP) == (S.SWITCH_ON_DISABLED, None)
    assert transition(S.FAULT, C.SHUTDOWN) == (S.FAULT, None)
    assert transition(S.OPERATION_ENABLED, C.ENABLE_OPERATION) == (S.OPERATION_ENABLED, None)


@pytest.mark.parametrize("start", [s for s in State if s not in (S.NOT_READY_TO_SWITCH_ON,
                                                                  S.FAULT_REACTION_ACTIVE)])
def test_towards_enabled_reaches_operation_enabled(start):
    state, steps, edge = start, 0, True
    while state is not S.OPERATION_ENABLED:
        state, number = transition(state, TOWARDS_ENABLED[state], fault_reset_edge=edge)
        assert number is not None
        steps += 1
        assert steps <= 4
    assert TOWARDS_ENABLED[S.OPERATION_ENABLED] is None


def test_statusword_flags_name_the_state_and_the_mode_bits():
    assert statusword_flags(0x1637, 8)[:1] == ("OPERATION_ENABLED",)
    assert statusword_flags(0x1637, 8) == ("OPERATION_ENABLED", "VOLTAGE_ENABLED", "REMOTE", "TARGET_REACHED",
                                           "FOLLOWS_TARGET")
    assert statusword_flags(0x3437, 6)[-2:] == ("HOMING_ATTAINED", "HOMING_ERROR")
    assert statusword_flags(0x0208) == ("FAULT", "REMOTE")


# ---------------------------------------------------------------- the emulated drive, over SDO
#: Controlwords that bring a drive from SWITCH ON DISABLED into a state (standard commands).
PATHS = {S.SWITCH_ON_DISABLED: [], S.READY_TO_SWITCH_ON: [0x06], S.SWITCHED_ON: [0x06, 0x07],
         S.OPERATION_ENABLED: [0x06, 0x07, 0x0F], S.QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02], S.FAULT: [0x00]}
_channels = itertools.count()


@pytest.fixture
def drive():
    """(emulated chain, canopen RemoteNode) of one drive, node 2, on a fresh virtual channel."""
    channel = f"cia402-sm-test-{next(_channels)}"
    emu = EmulatedCia402Chain({"interface": "virtual", "channel": channel}, [2]).start()
    network = new_network()
    network.connect(interface="virtual", channel=channel)
    node = network.add_node(canopen.RemoteNode(2, O.load_od(None, 2)))
    node.sdo.RESPONSE_TIMEOUT = 0.5
    yield emu, node
    network.disconnect()
    emu.stop()


@pytest.mark.parametrize("number, src, word, dst", STANDARD)
def test_each_transition_on_the_emulated_drive(drive, number, src, word, dst):
    emu, node = drive
    node.sdo[O.QUICK_STOP_OPTION].raw = 6          # stay in QUICK STOP ACTIVE, so 16 is allowed
    for w in PATHS[src]:
        node.sdo[O.CONTROLWORD].raw = w
    if src is S.FAULT:
        emu.inject_emcy(2, 0x5000)
        deadline = time.monotonic() + 5.0
        while not _matches(node.sdo[O.STATUSWORD].raw, STATUS_PATTERNS[S.FAULT], STATUS_BITS):
            assert time.monotonic() < deadline, "no FAULT after the injected fault"
    assert _matches(node.sdo[O.STATUSWORD].raw, STATUS_PATTERNS[src], STATUS_BITS)
    node.sdo[O.CONTROLWORD].raw = word
    sw = node.sdo[O.STATUSWORD].raw
    assert _matches(sw, STATUS_PATTERNS[dst], STATUS_BITS), f"transition {number}: statusword 0x{sw:04X}"
