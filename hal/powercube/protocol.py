"""PowerCube CAN protocol: pure encode/decode of every frame the driver speaks.

A frame is an 11-bit identifier and 0..8 data bytes; multi-byte values are
little-endian, floats IEEE-754 single precision.  Identifiers (module id 1..31):

    0x0E0 + id   host → module  "put": Reset/Home/Halt/SetExtended/RecalcPID/SetMotion/SetIStep
    0x0C0 + id   host → module  "get": GetExtended
    0x0A0 + id   module → host  answer of module id
    0x100        host → all     broadcast commands, no answer

Data layouts (first byte the command):

    Reset/Home/Halt/RecalcPID   [cmd]                       answer [cmd]
    SetExtended                 [0x08, param, value]         answer [0x08, param, 0x64]
    GetExtended                 [0x0A, param]                answer [0x0A, param, value]
    SetMotion simple            [0x0B, mode, value…]         answer [0x0B, mode, 0x64]
    SetMotion extended (…_ACK)  [0x0B, mode, value…]         answer [0x0B, mode, pos(4), short state, DIO]
    SetIStep                    [0x0D, ticks int32, ms uint16]  answer [0x0D]
    broadcast                   [cmd] ([0x09, rate] for SetBaudAll)

The value width of Get/SetExtended is the parameter's type (`PARAM_TYPES`); the
SetMotion value layout is the mode's (`MODE_LAYOUTS`).  Decoding is strict: any
frame that does not follow these rules exactly (identifier range, unknown command,
parameter or mode, wrong length, non-finite float) raises `ProtocolError`, and for
every frame that decodes, encoding the result gives the frame back.

Requests and answers share one matching key, (module, command, parameter), where
the parameter is the Get/SetExtended parameter id, the SetMotion mode, or None.
"""
from __future__ import annotations

import enum
import math
import operator
import struct
from typing import NamedTuple

from hal.errors import ProtocolError

PUT_BASE, GET_BASE, ACK_BASE, ALL_ID = 0x0E0, 0x0C0, 0x0A0, 0x100
MIN_MODULE, MAX_MODULE = 1, 31
#: The acknowledge byte ('d') of simple answers.
ACK_BYTE = 0x64


class Cmd(enum.IntEnum):
    RESET = 0x00
    HOME = 0x01
    HALT = 0x02
    SET_EXTENDED = 0x08
    RECALC_PID = 0x09
    GET_EXTENDED = 0x0A
    SET_MOTION = 0x0B
    SET_ISTEP = 0x0D


class AllCmd(enum.IntEnum):
    RESET_ALL = 0x00
    HOME_ALL = 0x01
    HALT_ALL = 0x02
    WATCHDOG_REFRESH_ALL = 0x07
    SET_BAUD_ALL = 0x09
    SAVE_POS_ALL = 0x0E
    SYNC_MOTION_ALL = 0x0F


#: SetBaudAll rate byte → bit/s.
BAUD_RATES = {1: 250_000, 2: 500_000, 3: 1_000_000}


class Mode(enum.IntEnum):
    FRAMP = 0x04
    FSTEP = 0x06
    FVEL = 0x07
    FCUR = 0x08
    IRAMP = 0x09
    ISTEP = 0x0B
    IVEL = 0x0C
    ICUR = 0x0D
    FRAMP_ACK = 0x0E
    FSTEP_ACK = 0x10
    FVEL_ACK = 0x11
    FCUR_ACK = 0x12
    IRAMP_ACK = 0x13
    ISTEP_ACK = 0x15
    IVEL_ACK = 0x16
    ICUR_ACK = 0x17


class MotionLayout(NamedTuple):
    value: str        # struct code of the commanded value: f float, i int32, h int16
    timed: bool       # a uint16 time in ms follows the value (step modes)
    extended: bool    # extended acknowledge (position, short state, DIO)
    float_position: bool  # the extended acknowledge's position is a float (F-modes) or int32 ticks


MODE_LAYOUTS: dict[int, MotionLayout] = {
    Mode.FRAMP: MotionLayout("f", False, False, True),
    Mode.FSTEP: MotionLayout("f", True, False, True),
    Mode.FVEL: MotionLayout("f", False, False, True),
    Mode.FCUR: MotionLayout("f", False, False, True),
    Mode.IRAMP: MotionLayout("i", False, False, False),
    Mode.ISTEP: MotionLayout("i", True, False, False),
    Mode.IVEL: MotionLayout("i", False, False, False),
    Mode.ICUR: MotionLayout("h", False, False, False),
    Mode.FRAMP_ACK: MotionLayout("f", False, True, True),
    Mode.FSTEP_ACK: MotionLayout("f", True, True, True),
    Mode.FVEL_ACK: MotionLayout("f", False, True, True),
    Mode.FCUR_ACK: MotionLayout("f", False, True, True),
    Mode.IRAMP_ACK: MotionLayout("i", False, True, False),
    Mode.ISTEP_ACK: MotionLayout("i", True, True, False),
    Mode.IVEL_ACK: MotionLayout("i", False, True, False),
    Mode.ICUR_ACK: MotionLayout("h", False, True, False),
}


class Param(enum.IntEnum):
    DEF_MIN_POS = 0x03
    DEF_MAX_POS = 0x04
    DEF_MAX_VEL = 0x0A
    DEF_MAX_ACC = 0x0C
    DEF_CUBE_SERIAL = 0x1A
    DEF_CONFIG = 0x1B
    DEF_PULSES_PER_TURN = 0x1C
    DEF_CUBE_VERSION = 0x1D
    DEF_ADDRESS = 0x20
    POS_COUNT = 0x24
    CUBE_STATE = 0x27
    CONFIG = 0x39
    MOVE_MODE = 0x3A
    ACT_POS = 0x3C
    DELTA_POS = 0x3F
    MAX_DELTA_POS = 0x40
    ACT_VEL = 0x41
    MIN_POS = 0x45
    MAX_POS = 0x46
    MAX_VEL = 0x48
    MAX_ACC = 0x4A
    MAX_CUR = 0x4C
    CUR = 0x4D
    TARGET_POS = 0x4E
    TARGET_VEL = 0x4F
    TARGET_ACC = 0x50


_F, _U32, _U16, _U8, _I32 = "f", "I", "H", "B", "i"
#: Parameter → struct code of its value.
PARAM_TYPES: dict[int, str] = {
    Param.DEF_MIN_POS: _F, Param.DEF_MAX_POS: _F, Param.DEF_MAX_VEL: _F, Param.DEF_MAX_ACC: _F,
    Param.DEF_CUBE_SERIAL: _U32, Param.DEF_CONFIG: _U32, Param.DEF_PULSES_PER_TURN: _U32,
    Param.DEF_CUBE_VERSION: _U16, Param.DEF_ADDRESS: _U8, Param.POS_COUNT: _I32,
    Param.CUBE_STATE: _U32, Param.CONFIG: _U32, Param.MOVE_MODE: _U8,
    Param.ACT_POS: _F, Param.DELTA_POS: _F, Param.MAX_DELTA_POS: _F, Param.ACT_VEL: _F,
    Param.MIN_POS: _F, Param.MAX_POS: _F, Param.MAX_VEL: _F, Param.MAX_ACC: _F,
    Param.MAX_CUR: _F, Param.CUR: _F, Param.TARGET_POS: _F, Param.TARGET_VEL: _F, Param.TARGET_ACC: _F,
}


class CubeState(enum.IntFlag):
    """Full state word (parameter CubeState)."""

    ERROR = 0x00000001
    HOME_OK = 0x00000002
    HALTED = 0x00000004
    POWERFAULT = 0x00000008
    TOW_ERROR = 0x00000010
    COMM_ERROR = 0x00000020
    SWR = 0x00000040
    SW1 = 0x00000080
    SW2 = 0x00000100
    BRAKEACTIVE = 0x00000200
    CURLIMIT = 0x00000400
    MOTION = 0x00000800
    RAMP_ACC = 0x00001000
    RAMP_STEADY = 0x00002000
    RAMP_DEC = 0x00004000
    RAMP_END = 0x00008000
    INPROGRESS = 0x00010000
    FULLBUFFER = 0x00020000
    POW_VOLT_ERR = 0x00040000
    POW_FET_TEMP = 0x00080000
    POW_WDG_TEMP = 0x00100000
    POW_SHORTCUR = 0x00200000
    POW_HALLERR = 0x00400000
    POW_INTEGRALERR = 0x00800000
    CPU_OVERLOAD = 0x01000000
    BEYOND_HARD = 0x02000000
    BEYOND_SOFT = 0x04000000
    POW_SETUP_ERR = 0x08000000


class ShortState(enum.IntFlag):
    """Short state byte of extended acknowledges."""

    NOT_OK = 0x01
    SWR = 0x02
    SW1 = 0x04
    SW2 = 0x08
    MOTION = 0x10
    RAMP_END = 0x20
    INPROGRESS = 0x40
    FULLBUFFER = 0x80


#: Power-stage fault bits (POWERFAULT comes with one of these).
POWER_BITS = (CubeState.POW_VOLT_ERR | CubeState.POW_FET_TEMP | CubeState.POW_WDG_TEMP | CubeState.POW_SHORTCUR
              | CubeState.POW_HALLERR | CubeState.POW_INTEGRALERR | CubeState.POW_SETUP_ERR)
#: State bits that stop a module and on which the driver halts the chain.
FAULT_BITS = (CubeState.ERROR | CubeState.HALTED | CubeState.POWERFAULT | CubeState.BEYOND_SOFT
              | CubeState.BEYOND_HARD | POWER_BITS)
#: State bits of a running motion (ramp, step, queued step).
MOTION_BITS = CubeState.MOTION | CubeState.INPROGRESS | CubeState.FULLBUFFER

_CUBE_NAMES = tuple((int(f), f.name) for f in CubeState)
_SHORT_NAMES = tuple((int(f), f.name) for f in ShortState)


def state_names(word: int) -> tuple[str, ...]:
    """Names of the CubeState flags set in a full state word, in bit order."""
    return tuple(name for bit, name in _CUBE_NAMES if word & bit)


def short_state_names(byte: int) -> tuple[str, ...]:
    """Names of the ShortState flags set in a short state byte, in bit order."""
    return tuple(name for bit, name in _SHORT_NAMES if byte & bit)


class Frame(NamedTuple):
    """One standard CAN frame: 11-bit identifier and data bytes."""

    id: int
    data: bytes


class Request(NamedTuple):
    """A host → module command.  `param` is the parameter id or motion mode; `time_ms` of step modes."""

    module: int
    command: int
    param: int | None = None
    value: float | int | None = None
    time_ms: int | None = None

    @property
    def key(self) -> tuple:
        return (self.module, self.command, self.param)


class Broadcast(NamedTuple):
    """A host → all command (no answer); `rate` is SetBaudAll's rate byte."""

    command: int
    rate: int | None = None


class Answer(NamedTuple):
    """A module → host answer.  `value`: GetExtended value or extended-ack position."""

    module: int
    command: int
    param: int | None = None
    value: float | int | None = None
    state: int | None = None   # short state byte (extended acknowledge)
    dio: int | None = None

    @property
    def key(self) -> tuple:
        return (self.module, self.command, self.param)


_ECHO_CMDS = frozenset({Cmd.RESET, Cmd.HOME, Cmd.HALT, Cmd.RECALC_PID})
_PARAM_STRUCTS = {p: struct.Struct("<BB" + code) for p, code in PARAM_TYPES.items()}
_MODE_STRUCTS = {m: struct.Struct("<BB" + lay.value + ("H" if lay.timed else "")) for m, lay in MODE_LAYOUTS.items()}
#: Enum members by value: a dict lookup gives the member `Mode(v)` gives, without the enum call.
_MODES = {int(m): m for m in Mode}
_PARAMS = {int(p): p for p in Param}
_SET_MOTION, _GET_EXTENDED, _SET_EXTENDED = Cmd.SET_MOTION, Cmd.GET_EXTENDED, Cmd.SET_EXTENDED
_EXT_ACK_F = struct.Struct("<BBfBB")
_EXT_ACK_I = struct.Struct("<BBiBB")
_ISTEP = struct.Struct("<BiH")


def _module(module) -> int:
    try:
        m = operator.index(module)
    except TypeError:
        m = None
    if m is None or not MIN_MODULE <= m <= MAX_MODULE:
        raise ProtocolError(f"module id {module!r} outside {MIN_MODULE}..{MAX_MODULE}")
    return m


def _pack(st: struct.Struct, what: str, *values) -> bytes:
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            raise ProtocolError(f"{what}: non-finite value {v!r}")
    try:
        return st.pack(*values)
    except (struct.error, OverflowError, TypeError) as exc:
        raise ProtocolError(f"{what}: value out of range for its field ({exc})") from None


def _check_finite(values, what: str):
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            raise ProtocolError(f"{what}: non-finite float in frame")
    return values


def _layout(mode) -> MotionLayout:
    try:
        return MODE_LAYOUTS[mode]
    except (KeyError, TypeError):
        raise ProtocolError(f"unknown motion mode {mode!r}") from None


def _param_struct(param) -> struct.Struct:
    try:
        return _PARAM_STRUCTS[param]
    except (KeyError, TypeError):
        raise ProtocolError(f"unknown parameter {param!r}") from None


# ---------------------------------------------------------------- encoding: requests
def encode_request(req: Request) -> Frame:
    """Frame of a host → module command (put identifier, or get for GetExtended)."""
    m, cmd = _module(req.module), req.command
    if cmd in _ECHO_CMDS:
        return Frame(PUT_BASE + m, bytes((cmd,)))
    if cmd == Cmd.GET_EXTENDED:
        _param_struct(req.param)
        return Frame(GET_BASE + m, bytes((Cmd.GET_EXTENDED, req.param)))
    if cmd == Cmd.SET_EXTENDED:
        return Frame(PUT_BASE + m, _pack(_param_struct(req.param), f"SetExtended 0x{req.param:02X}",
                                         Cmd.SET_EXTENDED, req.param, req.value))
    if cmd == Cmd.SET_MOTION:
        lay, st = _layout(req.param), _MODE_STRUCTS.get(req.param)
        values = (req.value, req.time_ms) if lay.timed else (req.value,)
        return Frame(PUT_BASE + m, _pack(st, f"SetMotion mode 0x{req.param:02X}", Cmd.SET_MOTION, req.param, *values))
    if cmd == Cmd.SET_ISTEP:
        return Frame(PUT_BASE + m, _pack(_ISTEP, "SetIStep", Cmd.SET_ISTEP, req.value, req.time_ms))
    raise ProtocolError(f"unknown command {cmd!r}")


def reset(module: int) -> Frame:
    return encode_request(Request(module, Cmd.RESET))


def home(module: int) -> Frame:
    return encode_request(Request(module, Cmd.HOME))


def halt(module: int) -> Frame:
    return encode_request(Request(module, Cmd.HALT))


def get_extended(module: int, param: int) -> Frame:
    return encode_request(Request(module, Cmd.GET_EXTENDED, param))


def set_extended(module: int, param: int, value) -> Frame:
    return encode_request(Request(module, Cmd.SET_EXTENDED, param, value))


def set_motion(module: int, mode: int, value, time_ms: int | None = None) -> Frame:
    """SetMotion frame; `time_ms` (uint16) is required by the step modes and refused by the others."""
    if (time_ms is not None) != _layout(mode).timed:
        raise ProtocolError(f"motion mode 0x{mode:02X}: time_ms {'required' if time_ms is None else 'not allowed'}")
    return encode_request(Request(module, Cmd.SET_MOTION, mode, value, time_ms))


def motion_frames(modules, mode: int, values, time_ms: int | None = None) -> list[Frame]:
    """The SetMotion frames of one mode to several modules, `values[i]` to `modules[i]`: the frames
    `set_motion` gives, with its checks (the mode and `time_ms` once, each module id and value)."""
    lay = _layout(mode)
    if (time_ms is not None) != lay.timed:
        raise ProtocolError(f"motion mode 0x{mode:02X}: time_ms {'required' if time_ms is None else 'not allowed'}")
    pack, isfinite, new_frame = _MODE_STRUCTS[mode].pack, math.isfinite, tuple.__new__
    frames = []
    for m, v in zip(modules, values):
        if isinstance(v, float) and not isfinite(v):
            raise ProtocolError(f"SetMotion mode 0x{mode:02X}: non-finite value {v!r}")
        try:
            data = pack(_SET_MOTION, mode, v, time_ms) if lay.timed else pack(_SET_MOTION, mode, v)
        except (struct.error, OverflowError, TypeError) as exc:
            raise ProtocolError(f"SetMotion mode 0x{mode:02X}: value out of range for its field ({exc})") from None
        frames.append(new_frame(Frame, (PUT_BASE + _module(m), data)))
    return frames


def set_istep(module: int, ticks: int, time_ms: int) -> Frame:
    return encode_request(Request(module, Cmd.SET_ISTEP, None, ticks, time_ms))


def encode_broadcast(b: Broadcast) -> Frame:
    """Frame of a broadcast command: [cmd], or [0x09, rate] for SetBaudAll."""
    if b.command == AllCmd.SET_BAUD_ALL:
        if b.rate not in BAUD_RATES:
            raise ProtocolError(f"SetBaudAll rate byte {b.rate!r} not one of {sorted(BAUD_RATES)}")
        return Frame(ALL_ID, bytes((AllCmd.SET_BAUD_ALL, b.rate)))
    if b.command not in AllCmd._value2member_map_ or b.rate is not None:
        raise ProtocolError(f"bad broadcast command {b!r}")
    return Frame(ALL_ID, bytes((b.command,)))


def broadcast(command: int, rate: int | None = None) -> Frame:
    return encode_broadcast(Broadcast(command, rate))


# ---------------------------------------------------------------- encoding: answers
def encode_answer(ans: Answer) -> Frame:
    """Frame of a module → host answer (identifier 0x0A0 + module)."""
    m, cmd = _module(ans.module), ans.command
    fid = ACK_BASE + m
    if cmd in _ECHO_CMDS or cmd == Cmd.SET_ISTEP:
        return Frame(fid, bytes((cmd,)))
    if cmd == Cmd.SET_EXTENDED:
        _param_struct(ans.param)
        return Frame(fid, bytes((Cmd.SET_EXTENDED, ans.param, ACK_BYTE)))
    if cmd == Cmd.GET_EXTENDED:
        return Frame(fid, _pack(_param_struct(ans.param), f"GetExtended 0x{ans.param:02X}",
                                Cmd.GET_EXTENDED, ans.param, ans.value))
    if cmd == Cmd.SET_MOTION:
        lay = _layout(ans.param)
        if not lay.extended:
            return Frame(fid, bytes((Cmd.SET_MOTION, ans.param, ACK_BYTE)))
        st = _EXT_ACK_F if lay.float_position else _EXT_ACK_I
        return Frame(fid, _pack(st, f"extended ack mode 0x{ans.param:02X}", Cmd.SET_MOTION, ans.param,
                                ans.value, ans.state, ans.dio))
    raise ProtocolError(f"unknown command {cmd!r}")


def echo(module: int, command: int) -> Frame:
    return encode_answer(Answer(module, command))


def extended_value(module: int, param: int, value) -> Frame:
    """Answer to GetExtended."""
    return encode_answer(Answer(module, Cmd.GET_EXTENDED, param, value))


def set_extended_ack(module: int, param: int) -> Frame:
    return encode_answer(Answer(module, Cmd.SET_EXTENDED, param))


def motion_ack(module: int, mode: int, position=None, state: int = 0, dio: int = 0) -> Frame:
    """Answer to SetMotion: simple for plain modes, extended (position, short state, DIO) for …_ACK modes."""
    if _layout(mode).extended:
        return encode_answer(Answer(module, Cmd.SET_MOTION, mode, position, state, dio))
    return encode_answer(Answer(module, Cmd.SET_MOTION, mode))


# ---------------------------------------------------------------- decoding
def _bad(fid: int, data: bytes, why: str) -> ProtocolError:
    return ProtocolError(f"frame 0x{fid:03X} [{bytes(data).hex(' ')}]: {why}")


def _unpack(st: struct.Struct, fid: int, data: bytes, what: str):
    if len(data) != st.size:
        raise _bad(fid, data, f"{what} needs {st.size} bytes, got {len(data)}")
    return _check_finite(st.unpack(data), f"frame 0x{fid:03X}")


def decode_request(fid: int, data: bytes) -> Request | Broadcast:
    """Decode a host → module or broadcast frame; ProtocolError if it breaks any rule."""
    data = bytes(data)
    if len(data) > 8:
        raise _bad(fid, data, "more than 8 data bytes")
    if not data:
        raise _bad(fid, data, "no data")
    cmd = data[0]
    if fid == ALL_ID:
        if cmd == AllCmd.SET_BAUD_ALL:
            if len(data) != 2 or data[1] not in BAUD_RATES:
                raise _bad(fid, data, "SetBaudAll needs [0x09, rate 1..3]")
            return Broadcast(AllCmd.SET_BAUD_ALL, data[1])
        if cmd not in AllCmd._value2member_map_ or len(data) != 1:
            raise _bad(fid, data, "unknown broadcast command or bad length")
        return Broadcast(AllCmd(cmd))
    if GET_BASE + MIN_MODULE <= fid <= GET_BASE + MAX_MODULE:
        if cmd != Cmd.GET_EXTENDED or len(data) != 2:
            raise _bad(fid, data, "get identifier carries only [0x0A, param]")
        if data[1] not in PARAM_TYPES:
            raise _bad(fid, data, f"unknown parameter 0x{data[1]:02X}")
        return Request(fid - GET_BASE, Cmd.GET_EXTENDED, Param(data[1]))
    if not PUT_BASE + MIN_MODULE <= fid <= PUT_BASE + MAX_MODULE:
        raise _bad(fid, data, "identifier is not a put, get or broadcast identifier")
    m = fid - PUT_BASE
    if cmd in _ECHO_CMDS:
        if len(data) != 1:
            raise _bad(fid, data, "command takes no arguments")
        return Request(m, Cmd(cmd))
    if len(data) < 2:
        raise _bad(fid, data, "command too short")
    if cmd == Cmd.SET_EXTENDED:
        if data[1] not in PARAM_TYPES:
            raise _bad(fid, data, f"unknown parameter 0x{data[1]:02X}")
        _, p, value = _unpack(_PARAM_STRUCTS[data[1]], fid, data, "SetExtended")
        return Request(m, Cmd.SET_EXTENDED, Param(p), value)
    if cmd == Cmd.SET_MOTION:
        lay = MODE_LAYOUTS.get(data[1])
        if lay is None:
            raise _bad(fid, data, f"unknown motion mode 0x{data[1]:02X}")
        values = _unpack(_MODE_STRUCTS[data[1]], fid, data, "SetMotion")
        return Request(m, Cmd.SET_MOTION, Mode(data[1]), values[2], values[3] if lay.timed else None)
    if cmd == Cmd.SET_ISTEP:
        _, ticks, ms = _unpack(_ISTEP, fid, data, "SetIStep")
        return Request(m, Cmd.SET_ISTEP, None, ticks, ms)
    raise _bad(fid, data, f"unknown put command 0x{cmd:02X}")


#: Per motion mode, how its acknowledgement decodes: (mode member, extended, the extended layout's
#: struct, whether its position is a float); and the commands' members by value.
_MOTION_ACKS = {int(m): (m, lay.extended, _EXT_ACK_F if lay.float_position else _EXT_ACK_I, lay.float_position)
                for m, lay in MODE_LAYOUTS.items()}
_ANSWER_IDS = range(ACK_BASE + MIN_MODULE, ACK_BASE + MAX_MODULE + 1)
_new_answer = tuple.__new__  # every field given: Answer's own __new__ (its defaults) is not needed


def decode_answer(fid: int, data: bytes) -> Answer:
    """Decode a module → host answer frame; ProtocolError if it breaks any rule.  (The motion
    acknowledgement, the one a control loop receives most, is tried first.)"""
    data = bytes(data)
    n = len(data)
    if fid not in _ANSWER_IDS:
        raise _bad(fid, data, "identifier is not an answer identifier 0x0A1..0x0BF")
    if not 0 < n <= 8:
        raise _bad(fid, data, "answer needs 1..8 data bytes")
    m, cmd = fid - ACK_BASE, data[0]
    if cmd == _SET_MOTION and n >= 2:
        ack = _MOTION_ACKS.get(data[1])
        if ack is None:
            raise _bad(fid, data, f"unknown motion mode 0x{data[1]:02X}")
        mode, extended, st, float_position = ack
        if not extended:
            if n != 3 or data[2] != ACK_BYTE:
                raise _bad(fid, data, "simple motion acknowledge must be [0x0B, mode, 0x64]")
            return Answer(m, _SET_MOTION, mode)
        if n != st.size:
            raise _bad(fid, data, f"extended acknowledge needs {st.size} bytes, got {n}")
        _, _, pos, state, dio = st.unpack(data)
        if float_position and not math.isfinite(pos):  # the one field that can be a float
            raise ProtocolError(f"frame 0x{fid:03X}: non-finite float in frame")
        return _new_answer(Answer, (m, _SET_MOTION, mode, pos, state, dio))
    if cmd in _ECHO_CMDS or cmd == Cmd.SET_ISTEP:
        if n != 1:
            raise _bad(fid, data, "echo answer must be one byte")
        return Answer(m, Cmd(cmd))
    if n < 2:
        raise _bad(fid, data, "answer too short")
    if cmd == _GET_EXTENDED:
        st = _PARAM_STRUCTS.get(data[1])
        if st is None:
            raise _bad(fid, data, f"unknown parameter 0x{data[1]:02X}")
        _, p, value = _unpack(st, fid, data, "GetExtended answer")
        return Answer(m, _GET_EXTENDED, _PARAMS[p], value)
    if cmd == _SET_EXTENDED:
        if data[1] not in PARAM_TYPES or n != 3 or data[2] != ACK_BYTE:
            raise _bad(fid, data, "SetExtended answer must be [0x08, known param, 0x64]")
        return Answer(m, _SET_EXTENDED, _PARAMS[data[1]])
    raise _bad(fid, data, f"unknown answer command 0x{cmd:02X}")


def decode(fid: int, data: bytes) -> Request | Broadcast | Answer:
    """Decode any PowerCube frame by its identifier range (answer, put/get or broadcast)."""
    if ACK_BASE <= fid < GET_BASE:
        return decode_answer(fid, data)
    return decode_request(fid, data)



# ---------------------------------------------------------------- naming (for messages)
def _name(kind: type[enum.IntEnum], value: int) -> str:
    try:
        return kind(value).name
    except ValueError:
        return f"0x{value:02X}"


def key_name(key: tuple) -> str:
    """A matching key (module, command, parameter) in words, e.g. "module 3 GET_EXTENDED ACT_POS"."""
    module, command, param = key
    text = f"module {module} {_name(Cmd, command)}"
    if param is not None:
        text += " " + _name(Mode if command == Cmd.SET_MOTION else Param, param)
    return text


def describe_frame(fid: int, data: bytes) -> str:
    """Any frame in words, e.g. "frame 0x0E3 [0b 10 …] (module 3 SET_MOTION FSTEP_ACK)"."""
    text = f"frame 0x{fid:03X} [{bytes(data).hex(' ')}]"
    try:
        msg = decode(fid, data)
    except ProtocolError:
        return text
    what = f"broadcast {_name(AllCmd, msg.command)}" if isinstance(msg, Broadcast) else key_name(msg.key)
    return f"{text} ({what})"
