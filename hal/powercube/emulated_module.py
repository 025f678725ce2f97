"""One emulated PowerCube module: parameters, state word and motion, answering decoded requests.

Behaviour (protocol page, "behaviour worth emulating"):
- A module with a fault bit (ERROR, HALTED, POWERFAULT/POW_*, BEYOND_SOFT/HARD) answers
  every command but does not move; Reset clears the fault bits (unless the fault is made
  to resist it, `resets_resisted`) and stops motion.
- A position target outside [MinPos, MaxPos] stops the module with BEYOND_SOFT; a
  velocity motion that reaches MinPos/MaxPos stops there with BEYOND_SOFT.
- Ramps (FRAMP/IRAMP) follow a rest-to-rest trapezoid bounded by min(TargetVel, MaxVel)
  and min(TargetAcc, MaxAcc), starting from the current position; RAMP_END is set when done.
- Steps (FSTEP/ISTEP/SetIStep) move linearly to the target in the given time; a step
  arriving while one runs is queued (FULLBUFFER, a buffer of one: a newer step replaces
  the queued one) and starts where and when the running step ends.
- FVEL/IVEL move at the commanded velocity clipped to ±MaxVel; FCUR/ICUR hold position.
- Home runs a linear move to position 0 lasting `home_duration`, then sets HOME_OK.
- Integer modes use ticks = rad · DefPulsesPerTurn / 2π (saturated to int32 on the wire).
- SetExtended writes take only values a module accepts (`ACCEPTS`: DefMinPos ≤ MinPos < MaxPos ≤
  DefMaxPos, 0 < MaxVel ≤ DefMaxVel, 0 < MaxAcc ≤ DefMaxAcc, positive TargetVel/TargetAcc/
  MaxDeltaPos/MaxCur); any other write is acknowledged and leaves the parameter as it was.
- Watchdog: once a WatchdogRefreshAll has arrived, the module halts (HALTED, motion stopped
  where it is) `watchdog_timeout` s after the last refresh; it is armed again by the next one.

Parameters are held as float32-rounded values, as they travel on the bus, so limits read
by a host compare exactly with the module's own checks.
"""
from __future__ import annotations

import math
import struct

from hal import motion
from hal.powercube.protocol import (
    FAULT_BITS,
    MODE_LAYOUTS,
    PARAM_TYPES,
    AllCmd,
    Answer,
    Cmd,
    Mode,
    Param,
    Request,
    ShortState,
)
from hal.powercube.protocol import CubeState as S

_F32 = struct.Struct("<f")
_INT32 = (-2 ** 31, 2 ** 31 - 1)

#: Bits Reset clears.
RESET_CLEARS = FAULT_BITS | S.TOW_ERROR | S.COMM_ERROR | S.CPU_OVERLOAD

#: Writable parameter → the values a module accepts for it, given the parameters `p` it holds.
ACCEPTS = {
    Param.MIN_POS: lambda v, p: p[Param.DEF_MIN_POS] <= v < p[Param.MAX_POS],
    Param.MAX_POS: lambda v, p: p[Param.MIN_POS] < v <= p[Param.DEF_MAX_POS],
    Param.MAX_VEL: lambda v, p: 0 < v <= p[Param.DEF_MAX_VEL],
    Param.MAX_ACC: lambda v, p: 0 < v <= p[Param.DEF_MAX_ACC],
    Param.TARGET_VEL: lambda v, p: v > 0,
    Param.TARGET_ACC: lambda v, p: v > 0,
    Param.MAX_DELTA_POS: lambda v, p: v > 0,
    Param.MAX_CUR: lambda v, p: v > 0,
    Param.CONFIG: lambda v, p: True,
    Param.MOVE_MODE: lambda v, p: True,
}
_RAMP_PHASE = {"acc": S.RAMP_ACC, "steady": S.RAMP_STEADY, "dec": S.RAMP_DEC, "end": 0}
_POSITION_KINDS = {Mode.FRAMP: "ramp", Mode.IRAMP: "ramp", Mode.FRAMP_ACK: "ramp", Mode.IRAMP_ACK: "ramp",
                   Mode.FSTEP: "step", Mode.ISTEP: "step", Mode.FSTEP_ACK: "step", Mode.ISTEP_ACK: "step",
                   Mode.FVEL: "vel", Mode.IVEL: "vel", Mode.FVEL_ACK: "vel", Mode.IVEL_ACK: "vel",
                   Mode.FCUR: "cur", Mode.ICUR: "cur", Mode.FCUR_ACK: "cur", Mode.ICUR_ACK: "cur"}


def f32(x: float) -> float:
    """x rounded to IEEE single precision."""
    return _F32.unpack(_F32.pack(x))[0]


class EmulatedModule:
    """State and behaviour of module `module_id`; `handle(request, t)` returns its Answer."""

    def __init__(self, module_id: int, lower: float, upper: float, max_vel: float, max_acc: float,
                 position: float = 0.0, *, homed: bool = True, home_duration: float = 0.05,
                 pulses_per_turn: int = 4096, version: int = 0x0356, watchdog_timeout: float | None = None):
        self.id = module_id
        self.home_duration = float(home_duration)
        self.watchdog_timeout = watchdog_timeout or None
        self.watchdog_deadline: float | None = None   # armed by the first WatchdogRefreshAll
        self.params: dict[int, float | int] = {
            Param.DEF_MIN_POS: f32(lower), Param.DEF_MAX_POS: f32(upper), Param.DEF_MAX_VEL: f32(max_vel),
            Param.DEF_MAX_ACC: f32(max_acc), Param.DEF_CUBE_SERIAL: 10_000 + module_id, Param.DEF_CONFIG: 0,
            Param.DEF_PULSES_PER_TURN: pulses_per_turn, Param.DEF_CUBE_VERSION: version,
            Param.DEF_ADDRESS: module_id, Param.CONFIG: 0, Param.MOVE_MODE: 0, Param.MAX_DELTA_POS: f32(0.1),
            Param.MIN_POS: f32(lower), Param.MAX_POS: f32(upper), Param.MAX_VEL: f32(max_vel),
            Param.MAX_ACC: f32(max_acc), Param.MAX_CUR: f32(5.0), Param.CUR: 0.0,
            Param.TARGET_VEL: f32(max_vel), Param.TARGET_ACC: f32(max_acc),
        }
        self.flags = int(S.HOME_OK) if homed else 0    # latched bits; motion bits are derived
        self.segment = motion.Hold(f32(position))
        self.queued: tuple[float, float] | None = None  # (target, duration) of the buffered step
        self.dio = 0
        self.resets_resisted = 0  # how many coming Resets leave the fault bits in place (fault injection)

    # ------------------------------------------------------------ time evolution
    def settle(self, t: float) -> None:
        """Advance to time t: the watchdog's halt if it expired on the way, then the profile chain."""
        deadline = self.watchdog_deadline
        if deadline is not None and t >= deadline:
            self._advance(deadline)
            self.segment = motion.Hold(self.segment.at(deadline)[0])
            self.queued = None
            self.flags |= S.HALTED
            self.watchdog_deadline = None
        self._advance(t)

    def _advance(self, t: float) -> None:
        """Advance the profile chain to time t: start a queued step, latch end-of-motion flags."""
        seg = self.segment
        while t >= seg.t_end:
            end, p = seg.t_end, seg.target
            if seg.kind == "step" and self.queued is not None:
                target, duration = self.queued
                self.queued = None
                seg = motion.Linear(end, p, target, duration)
                continue
            if seg.kind == "ramp":
                self.flags |= S.RAMP_END
            elif seg.kind == "home":
                self.flags |= S.HOME_OK | S.RAMP_END
            elif seg.kind == "vel":
                self.flags |= S.BEYOND_SOFT
            seg = motion.Hold(p)
        self.segment = seg

    def at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time t."""
        self.settle(t)
        return self.segment.at(t)

    def state_word(self, t: float) -> int:
        self.settle(t)
        seg, word = self.segment, self.flags
        if seg.kind == "step":
            word |= S.MOTION | S.INPROGRESS | (S.FULLBUFFER if self.queued is not None else 0)
        elif seg.kind == "ramp":
            word |= S.MOTION | _RAMP_PHASE[seg.phase(t)]
        elif seg.kind == "home" or (seg.kind == "vel" and seg.velocity):
            word |= S.MOTION
        return int(word)

    def short_state(self, t: float) -> int:
        """Short state byte: NOT_OK if faulted or not homed, then switch and motion bits."""
        w = self.state_word(t)
        b = ShortState.NOT_OK if (w & FAULT_BITS or not w & S.HOME_OK) else 0
        for full, short in ((S.SWR, ShortState.SWR), (S.SW1, ShortState.SW1), (S.SW2, ShortState.SW2),
                            (S.MOTION, ShortState.MOTION), (S.RAMP_END, ShortState.RAMP_END),
                            (S.INPROGRESS, ShortState.INPROGRESS), (S.FULLBUFFER, ShortState.FULLBUFFER)):
            if w & full:
                b |= short
        return int(b)

    @property
    def faulted(self) -> bool:
        return bool(self.flags & FAULT_BITS)

    # ------------------------------------------------------------ actions
    def freeze(self, t: float, set_flags: int = 0) -> None:
        """Stop at the current position (dropping any queued step) and latch `set_flags`."""
        self.segment = motion.Hold(self.at(t)[0])
        self.queued = None
        self.flags |= set_flags

    def reset(self, t: float) -> None:
        self.freeze(t)
        if self.resets_resisted > 0:
            self.resets_resisted -= 1
            return
        self.flags &= ~RESET_CLEARS

    def home(self, t: float) -> None:
        if self.faulted:
            return
        p = self.at(t)[0]
        self.flags &= ~(S.HOME_OK | S.RAMP_END)
        self.queued = None
        self.segment = motion.Linear(t, p, 0.0, self.home_duration, kind="home")

    def broadcast(self, command: int, t: float) -> None:
        """ResetAll, HomeAll and HaltAll act as the module's own Reset, Home and Halt (same codes);
        WatchdogRefreshAll (re)arms the watchdog."""
        if command in (AllCmd.RESET_ALL, AllCmd.HOME_ALL, AllCmd.HALT_ALL):
            self._control(Cmd(command), t)
        elif command == AllCmd.WATCHDOG_REFRESH_ALL and self.watchdog_timeout is not None:
            self.settle(t)
            self.watchdog_deadline = t + self.watchdog_timeout

    def _control(self, cmd: Cmd, t: float) -> None:
        """Reset, Home or Halt."""
        if cmd == Cmd.RESET:
            self.reset(t)
        elif cmd == Cmd.HOME:
            self.home(t)
        else:
            self.freeze(t, S.HALTED)

    def _ticks_per_rad(self) -> float:
        return self.params[Param.DEF_PULSES_PER_TURN] / (2 * math.pi)

    def _ticks(self, position: float) -> int:
        return min(max(round(position * self._ticks_per_rad()), _INT32[0]), _INT32[1])

    def _move(self, kind: str, value: float, duration: float | None, t: float) -> None:
        """Start a motion of `kind` (ramp/step/vel/cur) with target or velocity `value`."""
        if self.faulted:
            return
        p = self.params
        pos = self.at(t)[0]
        outside = not p[Param.MIN_POS] <= (value if kind in ("ramp", "step") else pos) <= p[Param.MAX_POS]
        if kind != "cur" and outside:  # a position target (or, for a velocity, the start) beyond the soft limits
            self.freeze(t, S.BEYOND_SOFT)
            return
        self.flags &= ~S.RAMP_END
        if kind == "step":
            if self.segment.kind == "step":
                self.queued = (value, duration)
            else:
                self.segment = motion.Linear(t, pos, value, duration)
            return
        self.queued = None
        if kind == "ramp":
            self.segment = motion.Trapezoid(t, pos, value, min(p[Param.TARGET_VEL], p[Param.MAX_VEL]),
                                            min(p[Param.TARGET_ACC], p[Param.MAX_ACC]))
        elif kind == "vel":
            v = max(-p[Param.MAX_VEL], min(p[Param.MAX_VEL], value))
            self.segment = (motion.Velocity(t, pos, v, p[Param.MIN_POS], p[Param.MAX_POS]) if v
                            else motion.Hold(pos))
        else:  # current mode: the emulated joint holds its position
            self.segment = motion.Hold(pos)

    def read(self, param: int, t: float):
        """Value of a parameter at time t (derived ones computed from the motion state)."""
        if param == Param.ACT_POS:
            return self.at(t)[0]
        if param == Param.ACT_VEL:
            return self.at(t)[1]
        if param == Param.CUBE_STATE:
            return self.state_word(t)
        if param == Param.POS_COUNT:
            return self._ticks(self.at(t)[0])
        if param == Param.TARGET_POS:
            return self.segment.target
        if param == Param.DELTA_POS:
            return 0.0
        return self.params[param]

    # ------------------------------------------------------------ protocol
    def handle(self, req: Request, t: float) -> Answer:
        """Apply a request at time t and return the module's answer."""
        cmd = req.command
        if cmd in (Cmd.RESET, Cmd.HOME, Cmd.HALT):
            self._control(cmd, t)
        elif cmd == Cmd.GET_EXTENDED:
            return Answer(self.id, cmd, req.param, self.read(req.param, t))
        elif cmd == Cmd.SET_EXTENDED:
            accepts = ACCEPTS.get(req.param)
            if accepts is not None and accepts(req.value, self.params):
                self.params[req.param] = req.value
            return Answer(self.id, cmd, req.param)
        elif cmd == Cmd.SET_ISTEP:
            self._move("step", req.value / self._ticks_per_rad(), max(req.time_ms, 1) / 1000.0, t)
        elif cmd == Cmd.SET_MOTION:
            return self._set_motion(req, t)
        return Answer(self.id, cmd)

    def _set_motion(self, req: Request, t: float) -> Answer:
        lay, kind = MODE_LAYOUTS[req.param], _POSITION_KINDS[req.param]
        value = req.value if lay.float_position else req.value / self._ticks_per_rad()
        if kind == "cur":
            self.params[Param.CUR] = f32(req.value if lay.float_position else float(req.value))
        duration = max(req.time_ms, 1) / 1000.0 if lay.timed else None
        self._move(kind, value, duration, t)
        if not lay.extended:
            return Answer(self.id, Cmd.SET_MOTION, req.param)
        pos = self.at(t)[0]
        position = pos if lay.float_position else self._ticks(pos)
        return Answer(self.id, Cmd.SET_MOTION, req.param, position, self.short_state(t), self.dio)

    def error_answer(self, req: Request, t: float) -> Answer:
        """The answer to `req` of a module that could not carry it out (it is then in ERROR): the
        plain acknowledgement, zero for a value, the position and NOT_OK for an extended one."""
        self.freeze(t, S.ERROR)
        if req.command == Cmd.GET_EXTENDED:
            return Answer(self.id, req.command, req.param, 0.0 if PARAM_TYPES[req.param] == "f" else 0)
        if req.command == Cmd.SET_MOTION and MODE_LAYOUTS[req.param].extended:
            pos = self.at(t)[0]
            return Answer(self.id, req.command, req.param, pos if MODE_LAYOUTS[req.param].float_position
                          else self._ticks(pos), self.short_state(t), self.dio)
        return Answer(self.id, req.command, req.param if req.command in (Cmd.SET_EXTENDED, Cmd.SET_MOTION) else None)

