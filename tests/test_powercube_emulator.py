"""Emulated PowerCube modules: analytic motion profiles, module behaviour, the bus thread and fault injection."""
import itertools
import math

import can
import numpy as np
import pytest

from hal.powercube import motion, protocol as P
from hal.powercube.emulated_module import EmulatedModule, f32
from hal.powercube.emulator import EmulatedChain
from hal.powercube.protocol import Cmd, CubeState as S, Mode, Param, Request, ShortState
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
        EmulatedChain({"interface": "virtual", "channel": "emu-bad"}, [1, 2])
    with pytest.raises(ValueError, match="joint 2"):
        EmulatedChain({"interface": "virtual", "channel": "emu-bad"}, range(1, 8), initial_positions=[0, 9, 0, 0, 0, 0, 0])


def test_cli_emulator_answers_discovery(capsys):
    import json
    import threading

    from hal.powercube import PowerCubeChain
    from vservo import cli

    channel = f"emu-cli-{next(_channels)}"
    host = can.Bus(interface="virtual", channel=channel)
    codes = []
    runner = threading.Thread(target=lambda: codes.append(cli.main(
        ["emulate-powercube", "--channel", channel, "--modules", "3", "--duration", "1.0", "--json"])))
    runner.start()
    try:
        found = []
        while not found and runner.is_alive():
            found = PowerCubeChain.discover(host, timeout=0.05)
    finally:
        runner.join()
        host.shutdown()
    assert found == [1, 2, 3] and codes == [0]
    out = json.loads(capsys.readouterr().out)
    assert out["modules"] == [1, 2, 3] and out["answers"] >= 3


def test_cli_rejects_bad_module_count(capsys):
    from vservo import cli

    assert cli.main(["emulate-powercube", "--channel", "x", "--modules", "40"]) == 2
    assert "--modules 40" in capsys.readouterr().err
