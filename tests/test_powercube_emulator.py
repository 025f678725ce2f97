"""Emulated PowerCube modules: analytic motion profiles, module behaviour, the watchdog, the bus thread,
fault injection, and that no frame — fuzzed or odd — stops it answering."""
import itertools
import math

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal import motion
from hal.powercube import protocol as P
from hal.powercube.emulated_module import EmulatedModule, f32
from hal.powercube.emulator import EmulatedChain, default_limits
from hal.powercube.protocol import AllCmd, Cmd, Mode, Param, Request, ShortState
from hal.powercube.protocol import CubeState as S
from rigmodel.kinematics import JointLimits

_channels = itertools.count()


# ------------------------------------------------------------------ profiles
@pytest.mark.parametrize("p0, p1, v, a", [(0.0, 2.0, 1.0, 4.0), (1.0, 0.9, 1.0, 4.0), (-0.5, 0.5, 0.5, 0.5)])
def test_trapezoid_bounds_and_integral(p0, p1, v, a):
    tr = motion.Trapezoid(1.0, p0, p1, v, a)
    t = np.linspace(1.0, tr.t_end, 20001)
    pos, vel = np.array([tr.at(x) for x in t]).T
    assert pos[0] == pytest.approx(p0) and pos[-1] == pytest.approx(p1, abs=1e-12)
    assert np.max(np.abs(vel)) <= v + 1e-12
    acc = np.diff(vel) / np.diff(t)
    assert np.max(np.abs(acc)) <= a * (1 + 1e-6)
    # the reported velocity integrates (trapezoid rule) to the reported position
    integral = p0 + np.concatenate([[0], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(t))])
    np.testing.assert_allclose(integral, pos, atol=1e-7)
    assert tr.phase(1.0) == "acc" and tr.phase(tr.t_end) == "end"


def test_trapezoid_durations():
    long = motion.Trapezoid(0.0, 0.0, 2.0, 1.0, 4.0)       # cruise: 2·v/a + (d − v²/a)/v
    assert long.t_end == pytest.approx(0.5 + 1.75)
    short = motion.Trapezoid(0.0, 0.0, 0.01, 1.0, 4.0)     # triangle: 2·√(d/a)
    assert short.t_end == pytest.approx(2 * math.sqrt(0.01 / 4.0)) and short.v_peak < 1.0


def test_linear_and_velocity_profiles():
    lin = motion.Linear(2.0, 1.0, 2.0, 0.5)
    assert lin.at(2.25) == (1.5, 2.0) and lin.at(3.0) == (2.0, 0.0) and lin.at(1.0) == (1.0, 0.0)
    vel = motion.Velocity(0.0, 0.5, -0.5, -1.0, 1.0)
    assert vel.t_end == pytest.approx(3.0) and vel.at(1.0) == (0.0, -0.5) and vel.at(5.0) == (-1.0, 0.0)
    with pytest.raises(ValueError):
        motion.Linear(0.0, 0.0, 1.0, 0.0)


# ------------------------------------------------------------------ one module, explicit times
def _module(**kw):
    return EmulatedModule(3, -1.0, 1.0, 2.0, 10.0, **kw)


def _step(mod, target, ms, t):
    return mod.handle(Request(3, Cmd.SET_MOTION, Mode.FSTEP_ACK, target, ms), t)


def test_step_queue_fullbuffer():
    mod = _module()
    a = _step(mod, 0.1, 100, 0.0)
    assert a.state == ShortState.MOTION | ShortState.INPROGRESS and a.value == 0.0
    b = _step(mod, 0.3, 100, 0.05)                     # queued behind the running step
    assert b.state & ShortState.FULLBUFFER and b.value == pytest.approx(0.05)
    assert mod.at(0.1) == (pytest.approx(0.1), pytest.approx(2.0))   # second step started at 0.1
    assert mod.at(0.15)[0] == pytest.approx(0.2)
    assert mod.at(0.2) == (pytest.approx(0.3), 0.0) and not mod.state_word(0.2) & P.MOTION_BITS


def test_target_beyond_soft_limit_stops_module():
    mod = _module()
    a = _step(mod, 1.5, 100, 0.0)
    assert a.state & ShortState.NOT_OK and mod.state_word(0.0) & S.BEYOND_SOFT
    assert _step(mod, 0.5, 100, 0.1).value == 0.0 and mod.at(1.0)[0] == 0.0   # faulted: does not move
    mod.handle(Request(3, Cmd.RESET), 1.0)
    assert not mod.faulted
    _step(mod, 0.5, 100, 1.0)
    assert mod.at(2.0)[0] == pytest.approx(0.5)


def test_ramp_phases_and_ramp_end():
    mod = _module()
    mod.handle(Request(3, Cmd.SET_MOTION, Mode.FRAMP, 0.9), 0.0)     # v 2, a 10: t_a 0.2, cruise 0.25
    assert mod.state_word(0.1) & S.RAMP_ACC and mod.state_word(0.3) & S.RAMP_STEADY
    assert mod.state_word(0.6) & S.RAMP_DEC
    word = mod.state_word(1.0)
    assert word & S.RAMP_END and not word & S.MOTION and mod.at(1.0)[0] == pytest.approx(0.9)


def test_velocity_mode_clipped_and_stops_at_soft_limit():
    mod = _module()
    a = mod.handle(Request(3, Cmd.SET_MOTION, Mode.FVEL_ACK, 5.0), 0.0)
    assert a.state & ShortState.MOTION
    assert mod.at(0.25) == (pytest.approx(0.5), pytest.approx(2.0))   # clipped to MaxVel 2
    assert mod.at(1.0) == (pytest.approx(1.0), 0.0) and mod.state_word(1.0) & S.BEYOND_SOFT


def test_halt_error_and_reset():
    mod = _module()
    _step(mod, 0.5, 100, 0.0)
    mod.handle(Request(3, Cmd.HALT), 0.05)
    assert mod.at(1.0)[0] == pytest.approx(0.25) and mod.state_word(1.0) & S.HALTED
    mod.handle(Request(3, Cmd.RESET), 1.0)
    assert mod.state_word(1.0) == S.HOME_OK


def test_home_sets_home_ok_after_duration():
    mod = _module(homed=False, position=0.4, home_duration=0.1)
    a = _step(mod, 0.1, 10, 0.0)
    assert a.state & ShortState.NOT_OK                              # not homed
    mod.handle(Request(3, Cmd.HOME), 0.0)
    assert mod.state_word(0.05) & S.MOTION and not mod.state_word(0.05) & S.HOME_OK
    assert mod.state_word(0.1) & S.HOME_OK and mod.at(0.1)[0] == 0.0
    assert not mod.handle(Request(3, Cmd.SET_MOTION, Mode.FSTEP_ACK, 0.1, 10), 0.2).state & ShortState.NOT_OK


def test_integer_modes_and_parameters():
    mod = _module()
    tpr = 4096 / (2 * math.pi)
    a = mod.handle(Request(3, Cmd.SET_MOTION, Mode.ISTEP_ACK, 500, 100), 0.0)
    assert isinstance(a.value, int)
    assert mod.at(1.0)[0] == pytest.approx(500 / tpr)
    assert mod.read(Param.POS_COUNT, 1.0) == 500
    mod.handle(Request(3, Cmd.SET_EXTENDED, Param.MAX_VEL, f32(0.5)), 1.0)
    assert mod.read(Param.MAX_VEL, 1.0) == 0.5
    mod.handle(Request(3, Cmd.SET_EXTENDED, Param.DEF_MAX_VEL, 9.0), 1.0)         # read-only: ignored
    assert mod.read(Param.DEF_MAX_VEL, 1.0) == 2.0
    # every parameter reads as a value its type can carry
    for param in P.PARAM_TYPES:
        P.extended_value(3, param, mod.read(param, 1.0))


# ------------------------------------------------------------------ the bus thread
@pytest.fixture
def rig():
    channel = f"emu-test-{next(_channels)}"
    emu = EmulatedChain({"interface": "virtual", "channel": channel}, [2, 4, 6],
                        limits=JointLimits(np.full(3, -1.0), np.full(3, 1.0), np.full(3, 2.0)))
    host = can.Bus(interface="virtual", channel=channel)
    with emu:
        yield emu, host
    host.shutdown()


def _ask(host, frame, timeout=0.5):
    host.send(can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False))
    msg = host.recv(timeout)
    return None if msg is None else P.decode(msg.arbitration_id, msg.data)


def test_answers_only_its_modules(rig):
    emu, host = rig
    for m in (2, 4, 6):
        assert _ask(host, P.get_extended(m, Param.DEF_ADDRESS)).value == m
    assert _ask(host, P.get_extended(3, Param.DEF_ADDRESS), timeout=0.05) is None
    host.send(can.Message(arbitration_id=0x0E2, data=b"\x77", is_extended_id=False))   # malformed: ignored
    assert _ask(host, P.reset(2)).command == Cmd.RESET
    assert emu.malformed == 1


def test_motion_seen_in_positions(rig):
    emu, host = rig
    ans = _ask(host, P.set_motion(4, Mode.FSTEP_ACK, 0.02, 10))
    assert ans.state & ShortState.INPROGRESS
    while emu.state_words()[4] & P.MOTION_BITS:
        pass
    np.testing.assert_allclose(emu.positions(), [0.0, f32(0.02), 0.0])


def test_broadcast_halt_and_counters(rig):
    emu, host = rig
    host.send(can.Message(arbitration_id=0x100, data=b"\x02", is_extended_id=False))
    assert _ask(host, P.get_extended(6, Param.CUBE_STATE)).value & S.HALTED
    assert emu.broadcasts[P.AllCmd.HALT_ALL] == 1


def test_fault_drop_corrupt_delay(rig):
    emu, host = rig
    emu.drop_answers(1, module=2)
    assert _ask(host, P.reset(2), timeout=0.05) is None
    assert _ask(host, P.reset(2)) is not None
    emu.corrupt_answer()
    host.send(can.Message(arbitration_id=0x0C4, data=b"\x0A\x3C", is_extended_id=False))
    raw = host.recv(0.5)
    with pytest.raises(P.ProtocolError):
        P.decode(raw.arbitration_id, raw.data)
    emu.delay_answers(1, delay=0.3)
    assert _ask(host, P.reset(6), timeout=0.02) is None
    late = host.recv(2.0)
    assert late is not None and late.arbitration_id == 0x0A6


def test_fault_silence_error_power(rig):
    emu, host = rig
    emu.silence(4)
    assert _ask(host, P.reset(4), timeout=0.05) is None
    emu.silence(4, False)
    emu.inject_error(2)
    word = _ask(host, P.get_extended(2, Param.CUBE_STATE)).value
    assert word & S.ERROR and word & S.TOW_ERROR
    emu.inject_power_fault(6, S.POW_FET_TEMP)
    assert _ask(host, P.set_motion(6, Mode.FSTEP_ACK, 0.1, 10)).state & ShortState.NOT_OK
    assert P.state_names(_ask(host, P.get_extended(6, Param.CUBE_STATE)).value) == ("HOME_OK", "POWERFAULT",
                                                                                   "POW_FET_TEMP")
    with pytest.raises(ValueError, match="no module 5"):
        emu.inject_error(5)


def test_bad_configuration():
    with pytest.raises(ValueError, match="distinct"):
        EmulatedChain(can.Bus(interface="virtual", channel="emu-bad"), [1, 1])
    with pytest.raises(ValueError, match="limits for 7"):
        EmulatedChain({"interface": "virtual", "channel": "emu-bad"}, [1, 2], limits=JointLimits())
    with pytest.raises(ValueError, match="watchdog_timeout"):
        EmulatedChain({"interface": "virtual", "channel": "emu-bad"}, [1, 2], watchdog_timeout=-1)
    with pytest.raises(ValueError, match="joint 2"):
        EmulatedChain({"interface": "virtual", "channel": "emu-bad"}, range(1, 8),
                      initial_positions=[0, 9, 0, 0, 0, 0, 0])




def test_default_limits_follow_the_arm_model():
    model = JointLimits()
    np.testing.assert_array_equal(default_limits(7).upper, model.upper)
    lim = default_limits(9)
    np.testing.assert_array_equal(lim.lower[7:], model.lower[:2])
    np.testing.assert_array_equal(lim.max_velocity, np.full(9, model.max_velocity[0]))


# ------------------------------------------------------------------ watchdog (explicit times)
def test_watchdog_halts_where_the_module_was_when_it_expired():
    mod = _module(watchdog_timeout=0.1)
    _step(mod, 0.5, 1000, 0.0)                                       # 0.5 rad/s
    assert not mod.state_word(5.0) & S.HALTED                        # never refreshed: not armed
    mod = _module(watchdog_timeout=0.1)
    _step(mod, 0.5, 1000, 0.0)
    mod.broadcast(AllCmd.WATCHDOG_REFRESH_ALL, 0.05)
    mod.broadcast(AllCmd.WATCHDOG_REFRESH_ALL, 0.12)                 # in time
    assert mod.at(0.2) == (pytest.approx(0.1), pytest.approx(0.5)) and not mod.state_word(0.2) & S.HALTED
    word = mod.state_word(0.5)                                       # the last refresh + 0.1 s passed at 0.22
    assert word & S.HALTED and not word & S.MOTION and mod.at(0.5)[0] == pytest.approx(0.11)
    mod.handle(Request(3, Cmd.RESET), 0.6)
    assert not mod.state_word(10.0) & S.HALTED                       # disarmed until the next refresh
    mod.broadcast(AllCmd.WATCHDOG_REFRESH_ALL, 10.0)
    assert mod.state_word(10.2) & S.HALTED


def test_late_refresh_does_not_undo_an_expired_watchdog():
    mod = _module(watchdog_timeout=0.1)
    mod.broadcast(AllCmd.WATCHDOG_REFRESH_ALL, 0.0)
    mod.broadcast(AllCmd.WATCHDOG_REFRESH_ALL, 0.3)
    assert mod.state_word(0.3) & S.HALTED


# ------------------------------------------------------------------ odd requests a module must survive
def test_parameter_writes_take_only_values_a_module_accepts():
    mod = _module()
    write = lambda param, v: mod.handle(Request(3, Cmd.SET_EXTENDED, param, v), 0.0)  # noqa: E731
    for param, value in [(Param.TARGET_VEL, 0.0), (Param.TARGET_ACC, -1.0), (Param.MAX_VEL, 3.0e38),
                         (Param.MAX_POS, 1.0e30), (Param.MIN_POS, 2.0), (Param.MAX_ACC, 0.0)]:
        before = mod.read(param, 0.0)
        assert write(param, value).command == Cmd.SET_EXTENDED                # acknowledged …
        assert mod.read(param, 0.0) == before                                 # … and left as it was
    write(Param.MAX_POS, f32(0.5))
    assert mod.read(Param.MAX_POS, 0.0) == f32(0.5)
    a = mod.handle(Request(3, Cmd.SET_MOTION, Mode.FRAMP_ACK, 0.4), 0.0)      # a ramp after TargetVel 0
    assert not a.state & ShortState.NOT_OK and mod.at(5.0)[0] == pytest.approx(0.4)


def test_integer_answers_saturate_instead_of_overflowing():
    mod = EmulatedModule(3, -1.0e7, 1.0e7, 1.0e7, 1.0e7)
    mod.handle(Request(3, Cmd.SET_MOTION, Mode.ISTEP, 2 ** 31 - 1, 1), 0.0)    # 3.3e6 rad
    mod.handle(Request(3, Cmd.SET_MOTION, Mode.FSTEP, 9.0e6, 1), 1.0)          # beyond int32 ticks
    a = mod.handle(Request(3, Cmd.SET_MOTION, Mode.IVEL_ACK, 5), 2.0)
    assert a.value == 2 ** 31 - 1 and P.encode_answer(a)
    assert mod.read(Param.POS_COUNT, 2.0) == 2 ** 31 - 1


def test_velocity_from_outside_the_soft_limits_stops_the_module():
    mod = _module(position=0.5)
    mod.handle(Request(3, Cmd.SET_EXTENDED, Param.MIN_POS, f32(0.6)), 0.0)
    a = mod.handle(Request(3, Cmd.SET_MOTION, Mode.FVEL_ACK, -1.0), 0.0)
    assert a.state & ShortState.NOT_OK and mod.state_word(0.0) & S.BEYOND_SOFT and mod.at(1.0)[0] == 0.5


# ------------------------------------------------------------------ the bus thread
def test_a_request_it_cannot_carry_out_puts_the_module_in_error_and_is_still_answered(rig, monkeypatch):
    emu, host = rig

    def broken(req, t):
        raise ArithmeticError("emulator bug")
    monkeypatch.setattr(emu.modules[4], "handle", broken)
    ans = _ask(host, P.set_motion(4, Mode.FSTEP_ACK, 0.1, 10))
    assert ans.state & ShortState.NOT_OK and emu.internal_errors == 1
    assert _ask(host, P.get_extended(4, Param.CUBE_STATE)).value == 0          # the error answer …
    assert emu.modules[4].flags & S.ERROR                                      # … of a module in ERROR
    monkeypatch.undo()
    assert _ask(host, P.get_extended(4, Param.CUBE_STATE)).value & S.ERROR
    assert _ask(host, P.get_extended(2, Param.DEF_ADDRESS)).value == 2


def test_duplicate_remote_and_ordered_delay_faults(rig):
    emu, host = rig
    emu.duplicate_answers(1, module=2)
    host.send(can.Message(arbitration_id=0x0C2, data=b"\x0a\x20", is_extended_id=False))
    first, second = host.recv(0.5), host.recv(0.5)
    twice = {(m.arbitration_id, bytes(m.data)) for m in (first, second)}
    assert twice == {(0x0A2, b"\x0a\x20\x02")}
    emu.remote_answers(1, module=4)
    host.send(can.Message(arbitration_id=0x0C4, data=b"\x0a\x20", is_extended_id=False))
    rtr = host.recv(0.5)
    assert rtr.is_remote_frame and rtr.arbitration_id == 0x0A4 and rtr.dlc == 3
    emu.delay_answers(1, delay=0.1, module=6)
    for param in (Param.DEF_ADDRESS, Param.DEF_CUBE_VERSION):                  # the second is not delayed …
        host.send(can.Message(arbitration_id=0x0C6, data=bytes([0x0A, param]), is_extended_id=False))
    got = [P.decode(m.arbitration_id, m.data).param for m in (host.recv(1.0), host.recv(1.0))]
    assert got == [Param.DEF_ADDRESS, Param.DEF_CUBE_VERSION]                  # … but waits behind the first
    assert emu.pending_answers == 0


def test_frames_not_addressed_to_its_modules_are_not_counted(rig):
    emu, host = rig
    for fid, data in ((0x0E3, b"\x77"), (0x0A2, b"\x00"), (0x123, b"\x01\x02"), (0x0C2, b"\x0a\x20")):
        host.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    host.send(can.Message(arbitration_id=0x0E2, is_remote_frame=True, dlc=1, is_extended_id=False))
    assert _ask(host, P.get_extended(2, Param.DEF_ADDRESS)).value == 2       # answer to the 0x0C2 frame
    assert emu.malformed == 1                                                  # only the RTR to module 2


_PARAMS = sorted(P.PARAM_TYPES)
_MODES = sorted(P.MODE_LAYOUTS)
_ODD_FLOATS = st.one_of(st.sampled_from([0.0, -0.0, 1e-45, -1e-45, 3.4e38, -3.4e38, 1e30, -1e30]),
                        st.floats(-1e6, 1e6, width=32))


def _value_for(code: str):
    return {"f": _ODD_FLOATS, "i": st.integers(-2 ** 31, 2 ** 31 - 1), "h": st.integers(-2 ** 15, 2 ** 15 - 1),
            "I": st.integers(0, 2 ** 32 - 1), "H": st.integers(0, 2 ** 16 - 1), "B": st.integers(0, 255)}[code]


@st.composite
def _odd_request(draw, modules):
    """A well-formed request with extreme values (a frame every module must answer)."""
    m = draw(st.sampled_from(modules))
    kind = draw(st.sampled_from(["get", "set", "motion", "istep", "control"]))
    if kind == "get":
        return P.get_extended(m, draw(st.sampled_from(_PARAMS)))
    if kind == "set":
        param = draw(st.sampled_from(_PARAMS))
        return P.set_extended(m, param, draw(_value_for(P.PARAM_TYPES[param])))
    if kind == "motion":
        mode = draw(st.sampled_from(_MODES))
        lay = P.MODE_LAYOUTS[mode]
        return P.set_motion(m, mode, draw(_value_for(lay.value)), draw(st.integers(0, 0xFFFF)) if lay.timed else None)
    if kind == "istep":
        return P.set_istep(m, draw(_value_for("i")), draw(st.integers(0, 0xFFFF)))
    return P.encode_request(Request(m, draw(st.sampled_from([Cmd.RESET, Cmd.HOME, Cmd.HALT, Cmd.RECALC_PID]))))


_RAW = st.builds(P.Frame, st.sampled_from([0x0E2, 0x0C4, 0x0E6, 0x100]), st.binary(max_size=8))
_FRAMES = st.lists(st.one_of(_odd_request([2, 4, 6]), _RAW,
                             st.sampled_from([P.broadcast(c) for c in AllCmd if c != AllCmd.SET_BAUD_ALL])),
                   min_size=1, max_size=12)


def _is_malformed(frame) -> bool:
    try:
        P.decode_request(frame.id, frame.data)
    except P.ProtocolError:
        return True
    return False


def _all_answer(emu, host, received):
    """Once the emulator has handled `received` frames in all (the sent ones: a random request may ask
    DefAddress too, so the probe's answer alone does not show the queue is read), every module answers
    DefAddress with its id."""
    assert emu.wait_received(received, timeout=60.0), f"emulator handled {emu.received} of {received} frames"
    while host.recv(0) is not None:
        pass
    for m in emu.module_ids:
        host.send(can.Message(arbitration_id=P.GET_BASE + m, data=bytes([0x0A, Param.DEF_ADDRESS]),
                              is_extended_id=False))
        while True:
            msg = host.recv(2.0)
            assert msg is not None, f"module {m} no longer answers"
            ans = P.decode(msg.arbitration_id, msg.data)
            if ans.key == (m, Cmd.GET_EXTENDED, Param.DEF_ADDRESS):
                assert ans.value == m
                break


def test_fuzzed_frames_over_the_bus_never_stop_the_emulator(rig):
    emu, host = rig

    @settings(max_examples=40, derandomize=True, database=None, deadline=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(frames=_FRAMES)
    def check(frames):
        before, received = emu.malformed, emu.received
        for frame in frames:
            host.send(can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False))
        _all_answer(emu, host, received + len(frames))
        assert emu.malformed - before == sum(map(_is_malformed, frames))
        assert emu.internal_errors == 0 and emu._thread.is_alive()

    check()


_EXTREMES = {"f": [0.0, -0.0, 1e-45, -1e-45, 3.4e38, -3.4e38, 1e30, -1e30, 1e-3],
             "i": [-2 ** 31, 2 ** 31 - 1, 0, -1], "h": [-2 ** 15, 2 ** 15 - 1], "I": [0, 2 ** 32 - 1],
             "H": [0, 2 ** 16 - 1], "B": [0, 255]}


def _odd_value(rng, code: str):
    if rng.random() < 0.5:
        return _EXTREMES[code][int(rng.integers(len(_EXTREMES[code])))]
    if code == "f":
        return float(rng.uniform(-10.0, 10.0))
    lo, hi = {"i": (-2 ** 31, 2 ** 31 - 1), "h": (-2 ** 15, 2 ** 15 - 1), "I": (0, 2 ** 32 - 1),
              "H": (0, 2 ** 16 - 1), "B": (0, 255)}[code]
    return int(rng.integers(lo, hi, endpoint=True))


def _soak_frame(rng, modules):
    """One frame of the soak: raw bytes on an emulated module's identifier, or a well-formed request
    with odd values (extremes, zero times, every parameter and motion mode), or a broadcast."""
    m, r = int(rng.choice(modules)), rng.random()
    if r < 0.3:
        fid = int(rng.choice([P.PUT_BASE + m, P.GET_BASE + m, P.ALL_ID]))
        return P.Frame(fid, rng.bytes(int(rng.integers(0, 9))))
    if r < 0.45:
        return P.get_extended(m, _PARAMS[int(rng.integers(len(_PARAMS)))])
    if r < 0.65:
        param = _PARAMS[int(rng.integers(len(_PARAMS)))]
        return P.set_extended(m, param, _odd_value(rng, P.PARAM_TYPES[param]))
    if r < 0.9:
        mode = _MODES[int(rng.integers(len(_MODES)))]
        lay = P.MODE_LAYOUTS[mode]
        return P.set_motion(m, mode, _odd_value(rng, lay.value), _odd_value(rng, "H") if lay.timed else None)
    if r < 0.95:
        return P.set_istep(m, _odd_value(rng, "i"), _odd_value(rng, "H"))
    if r < 0.98:
        return P.encode_request(Request(m, [Cmd.RESET, Cmd.HOME, Cmd.HALT, Cmd.RECALC_PID][int(rng.integers(4))]))
    return [P.broadcast(c) for c in AllCmd if c != AllCmd.SET_BAUD_ALL][int(rng.integers(6))]


def test_ten_thousand_odd_and_malformed_frames_leave_every_module_answering(rig):
    """10⁴ frames: ~30 % malformed (random bytes), 2 % remote frames, the rest well-formed requests with
    odd values.  Each well-formed request is answered, each malformed one counted, every module answers."""
    emu, host = rig
    rng = np.random.default_rng(11)
    malformed = requests = 0
    received = emu.received
    for _ in range(10_000):
        if rng.random() < 0.02:
            fid = int(rng.choice([0x0E2, 0x0C4, 0x100]))
            host.send(can.Message(arbitration_id=fid, is_remote_frame=True, dlc=2, is_extended_id=False))
            malformed += 1
            continue
        frame = _soak_frame(rng, [2, 4, 6])
        host.send(can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False))
        try:
            requests += isinstance(P.decode_request(frame.id, frame.data), Request)
        except P.ProtocolError:
            malformed += 1
    _all_answer(emu, host, received + 10_000)
    assert emu.malformed == malformed > 2000 and requests > 5000
    assert emu.answered == requests + 3                     # every request answered, and the 3 probes
    assert emu.internal_errors == 0 and emu.bus_errors == 0
