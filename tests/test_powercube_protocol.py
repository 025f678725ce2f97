"""PowerCube protocol codec: known layouts, round trips of every frame, strict decoding (fuzzed)."""
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.errors import ProtocolError
from hal.powercube import protocol as P
from hal.powercube.protocol import (
    MODE_LAYOUTS,
    PARAM_TYPES,
    AllCmd,
    Answer,
    Broadcast,
    Cmd,
    Frame,
    Mode,
    Param,
    Request,
)

_SAMPLE = {"f": -1.25, "I": 0xDEADBEEF, "H": 0x0356, "B": 17, "i": -123456, "h": -300}


def _reencode(msg):
    if isinstance(msg, Answer):
        return P.encode_answer(msg)
    if isinstance(msg, Broadcast):
        return P.encode_broadcast(msg)
    return P.encode_request(msg)


def test_known_layouts():
    assert P.set_motion(3, Mode.FSTEP_ACK, 1.0, 500) == Frame(0x0E3, bytes.fromhex("0b10 0000803f f401"))
    assert P.get_extended(31, Param.ACT_POS) == Frame(0x0DF, bytes([0x0A, 0x3C]))
    assert P.broadcast(AllCmd.HALT_ALL) == Frame(0x100, b"\x02")
    assert P.broadcast(AllCmd.SET_BAUD_ALL, 3) == Frame(0x100, b"\x09\x03")
    assert P.reset(1) == Frame(0x0E1, b"\x00")
    ack = P.decode_answer(0x0A5, bytes([0x0B, 0x10]) + struct.pack("<f", 0.5) + bytes([0x51, 0x1F]))
    assert ack == Answer(5, Cmd.SET_MOTION, Mode.FSTEP_ACK, 0.5, 0x51, 0x1F)
    assert P.short_state_names(ack.state) == ("NOT_OK", "MOTION", "INPROGRESS")
    assert P.motion_ack(2, Mode.FRAMP) == Frame(0x0A2, bytes([0x0B, 0x04, 0x64]))
    assert P.set_extended_ack(2, Param.MAX_VEL) == Frame(0x0A2, bytes([0x08, 0x48, 0x64]))


def test_state_word_names():
    word = P.CubeState.ERROR | P.CubeState.HOME_OK | P.CubeState.BEYOND_SOFT
    assert P.state_names(word) == ("ERROR", "HOME_OK", "BEYOND_SOFT")
    assert P.state_names(0) == ()
    assert all(P.FAULT_BITS & b for b in (P.CubeState.POWERFAULT, P.CubeState.POW_HALLERR, P.CubeState.HALTED))
    assert not P.FAULT_BITS & (P.CubeState.HOME_OK | P.CubeState.MOTION)


def _all_requests():
    for cmd in (Cmd.RESET, Cmd.HOME, Cmd.HALT, Cmd.RECALC_PID):
        yield Request(7, cmd)
    for param, code in PARAM_TYPES.items():
        yield Request(9, Cmd.GET_EXTENDED, param)
        yield Request(9, Cmd.SET_EXTENDED, param, _SAMPLE[code])
    for mode, lay in MODE_LAYOUTS.items():
        yield Request(31, Cmd.SET_MOTION, mode, _SAMPLE[lay.value], 1234 if lay.timed else None)
    yield Request(1, Cmd.SET_ISTEP, None, -5000, 20)


def _all_answers():
    for cmd in (Cmd.RESET, Cmd.HOME, Cmd.HALT, Cmd.RECALC_PID, Cmd.SET_ISTEP):
        yield Answer(4, cmd)
    for param, code in PARAM_TYPES.items():
        yield Answer(4, Cmd.GET_EXTENDED, param, _SAMPLE[code])
        yield Answer(4, Cmd.SET_EXTENDED, param)
    for mode, lay in MODE_LAYOUTS.items():
        if lay.extended:
            yield Answer(1, Cmd.SET_MOTION, mode, -1.25 if lay.float_position else -77, 0xA5, 0x3C)
        else:
            yield Answer(1, Cmd.SET_MOTION, mode)


@pytest.mark.parametrize("msg", [*_all_requests(), *_all_answers(),
                                 *(Broadcast(c) for c in AllCmd if c != AllCmd.SET_BAUD_ALL),
                                 *(Broadcast(AllCmd.SET_BAUD_ALL, r) for r in P.BAUD_RATES)], ids=repr)
def test_round_trip(msg):
    frame = _reencode(msg)
    assert len(frame.data) <= 8
    assert P.decode(frame.id, frame.data) == msg


def test_constructors_match_generic_encoder():
    assert P.set_extended(2, Param.MIN_POS, -1.0) == P.encode_request(Request(2, Cmd.SET_EXTENDED, Param.MIN_POS, -1.0))
    assert P.set_istep(2, 10, 5) == P.encode_request(Request(2, Cmd.SET_ISTEP, None, 10, 5))
    assert P.extended_value(2, Param.CUBE_STATE, 3) == P.encode_answer(Answer(2, Cmd.GET_EXTENDED, Param.CUBE_STATE, 3))
    assert P.echo(2, Cmd.HOME) == Frame(0x0A2, b"\x01") and P.home(2) == Frame(0x0E2, b"\x01")
    assert P.halt(2) == Frame(0x0E2, b"\x02")


@pytest.mark.parametrize("make", [
    lambda: P.reset(0), lambda: P.reset(32), lambda: P.reset("x"),
    lambda: P.set_motion(1, Mode.FSTEP, 1.0, 70000), lambda: P.set_motion(1, Mode.FSTEP, 1.0),
    lambda: P.set_motion(1, Mode.FRAMP, 1.0, 10), lambda: P.set_motion(1, 0x55, 1.0),
    lambda: P.set_motion(1, Mode.FRAMP, math.nan), lambda: P.set_motion(1, Mode.FVEL, 1e39),
    lambda: P.set_extended(1, 0x99, 1), lambda: P.set_extended(1, Param.MOVE_MODE, 300),
    lambda: P.broadcast(AllCmd.SET_BAUD_ALL, 7), lambda: P.broadcast(0x55),
    lambda: P.encode_request(Request(1, 0x33)),
], ids=range(14))
def test_encode_rejects_bad_values(make):
    with pytest.raises(ProtocolError):
        make()


@pytest.mark.parametrize("fid, data", [
    (0x0E1, b""), (0x0E1, b"\x00\x00"), (0x0E1, b"\x0A\x3C"), (0x0C1, b"\x00"), (0x0C1, b"\x0A\x99"),
    (0x0E1, b"\x0B\x10\x00\x00"), (0x0E1, b"\x0B\x55\x00\x00\x00\x00"), (0x0E0, b"\x00"), (0x0A0, b"\x00"),
    (0x0C0, b"\x0A\x3C"), (0x200, b"\x00"), (0x100, b"\x55"), (0x100, b"\x09\x05"), (0x0A1, b"\x0B\x10\x00"),
    (0x0A1, b"\x08\x48\x00"), (0x0A1, b"\x0A\x3C\x00\x00\xc0\x7f"), (0x0A1, b"\x77"), (0x0E1, b"\x00" * 9),
    (-1, b"\x00"), (0x7FFFF, b"\x00"),
])
def test_decode_rejects_malformed(fid, data):
    with pytest.raises(ProtocolError):
        P.decode(fid, data)


_KNOWN_FIRST = [*Cmd, *AllCmd]
_VALID = [_reencode(m) for m in (*_all_requests(), *_all_answers(), Broadcast(AllCmd.HALT_ALL),
                                 Broadcast(AllCmd.SET_BAUD_ALL, 2))]
_ids = st.one_of(st.integers(0, 0x7FF), st.sampled_from([0x100, 0x0A1, 0x0BF, 0x0C1, 0x0DF, 0x0E1, 0x0FF]),
                 st.integers(-10, 0x1FFFFFFF))
_random_frames = st.tuples(_ids, st.one_of(
    st.binary(max_size=12),
    st.builds(lambda c, p, rest: bytes([c, p]) + rest, st.sampled_from(_KNOWN_FIRST),
              st.one_of(st.sampled_from([*PARAM_TYPES, *MODE_LAYOUTS]), st.integers(0, 255)), st.binary(max_size=8)),
))


@st.composite
def _near_valid_frames(draw):
    """A valid frame with a random payload, then maybe truncated, extended, re-addressed or with a byte changed."""
    fid, data = draw(st.sampled_from(_VALID))
    data = data[:2] + draw(st.binary(min_size=max(len(data) - 2, 0), max_size=max(len(data) - 2, 0)))
    edit = draw(st.sampled_from(["none", "none", "truncate", "extend", "byte", "id"]))
    if edit == "truncate":
        data = data[:draw(st.integers(0, len(data)))]
    elif edit == "extend":
        data += draw(st.binary(min_size=1, max_size=4))
    elif edit == "byte" and data:
        i = draw(st.integers(0, len(data) - 1))
        data = data[:i] + bytes([draw(st.integers(0, 255))]) + data[i + 1:]
    elif edit == "id":
        fid += draw(st.integers(-40, 40))
    return fid, data


@settings(max_examples=3000, deadline=None, derandomize=True)
@given(st.one_of(_random_frames, _near_valid_frames()))
def test_fuzz_decode_is_strict_and_invertible(frame):
    """Any frame either raises ProtocolError or decodes to a message that re-encodes to the same frame."""
    fid, data = frame
    try:
        msg = P.decode(fid, data)
    except ProtocolError:
        return
    assert _reencode(msg) == Frame(fid, data)


def test_frames_and_keys_in_words():
    assert P.key_name((3, Cmd.GET_EXTENDED, Param.ACT_POS)) == "module 3 GET_EXTENDED ACT_POS"
    assert P.key_name((2, Cmd.SET_MOTION, Mode.FSTEP_ACK)) == "module 2 SET_MOTION FSTEP_ACK"
    assert P.key_name((1, Cmd.RESET, None)) == "module 1 RESET"
    frame = P.set_motion(3, Mode.FSTEP_ACK, 1.0, 500)
    assert P.describe_frame(*frame) == "frame 0x0E3 [0b 10 00 00 80 3f f4 01] (module 3 SET_MOTION FSTEP_ACK)"
    assert P.describe_frame(0x100, b"\x02") == "frame 0x100 [02] (broadcast HALT_ALL)"
    assert P.describe_frame(0x0E3, b"\x77") == "frame 0x0E3 [77]"                    # not decodable: bytes only
