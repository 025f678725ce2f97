"""PowerCubeChain start-up in two steps (`hal.base`: open only reads, `enable()` after the yes), `close()`
stopping the chain first, and what a closed chain or nonsense arguments get — against the emulator on
python-can's virtual bus, every frame the host sent captured by a listener on the channel."""
import io
import math
import sys
import time

import can
import numpy as np
import pytest
from fakes import until
from test_powercube_driver import TIMEOUT, Rig

from hal.errors import ModuleError, RobotClosed, RobotError, RobotHalted
from hal.powercube import PowerCubeChain, open_powercube
from hal.powercube import protocol as P
from hal.powercube.protocol import CubeState as S
from hal.powercube.protocol import Param
from vservo.cli import main

ALL_HALTED = "modules 1, 2, 3, 4, 5, 6, 7 HALTED"


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def state_changing(frames):
    """The host frames that can change a module's state: every put (0x0E0+id) and every broadcast (0x100);
    a get (0x0C0+id) only reads."""
    return [f for f in frames if f[0] == P.ALL_ID or P.PUT_BASE < f[0] <= P.PUT_BASE + 31]


def halted_by_a_first_run(rig):
    """What Ctrl-C leaves: a chain that moved, then was halted by its master."""
    first = rig.chain()
    first.move_to(np.full(7, 0.01), 0.02)
    first.halt()
    first.state()                                              # answered after the emulator took HaltAll
    first.close()
    assert all(w & S.HALTED for w in rig.emu.state_words().values())
    rig.heard()


def test_opening_a_halted_chain_without_enable_only_reads(rig):
    halted_by_a_first_run(rig)
    chain = PowerCubeChain(rig.bus, None, timeout=TIMEOUT, enable=False)   # discovery too
    assert chain.module_ids == list(range(1, 8)) and not chain.enabled
    assert chain.needs_reset() == ALL_HALTED
    d = chain.describe()
    assert d["halted"] == ALL_HALTED and d["bus"]["interface"] == "virtual"
    assert [(j["id"], j["state"], j["flags"]) for j in d["joints"]] == [(m, "halted", ["HOME_OK", "HALTED"])
                                                                         for m in range(1, 8)]
    chain.state()
    chain.joint_positions()
    chain.keep_alive()
    with pytest.raises(RobotError, match="not enabled"):
        chain.move_to(np.full(7, 0.01), 0.1)
    with pytest.raises(RobotError, match="not enabled"):
        chain.set_velocities(np.zeros(7))
    with pytest.raises(RobotHalted, match=ALL_HALTED):      # no yes to a reset: refused, naming why
        chain.enable()
    chain.close()
    heard = rig.heard()
    assert heard and state_changing(heard) == []             # reads only: no Reset, Home, write, motion
    assert all(w & S.HALTED for w in rig.emu.state_words().values())


def test_enable_resets_only_when_told_and_then_moves(rig):
    halted_by_a_first_run(rig)
    chain = rig.chain(enable=False)
    chain.enable(reset=True)
    assert chain.enabled and chain.halted is None and chain.needs_reset() is None
    resets = [f for f in rig.heard() if P.PUT_BASE < f[0] and f[1] == b"\x00"]
    assert sorted(f[0] - P.PUT_BASE for f in resets) == list(range(1, 8))
    chain.move_to(np.full(7, 0.02), 0.05)
    assert chain.wait(5.0)


def test_the_default_opening_never_clears_an_emergency_stop(rig):
    halted_by_a_first_run(rig)
    with pytest.raises(RobotHalted, match=ALL_HALTED):
        rig.chain()                                            # enable=True, reset=False
    assert state_changing(rig.heard()) == []


def test_a_faulted_module_is_named_with_its_flags_and_the_chain_latch_in_parentheses(rig):
    rig.emu.inject_error(4)                                    # e.g. a power-on state that wants a Reset
    chain = rig.chain(enable=False)
    assert chain.needs_reset() == "module 4 ERROR, TOW_ERROR"
    assert chain.describe()["joints"][3]["state"] == "fault"
    chain.halt()
    assert chain.needs_reset() == ("modules 1, 2, 3, 5, 6, 7 HALTED; module 4 ERROR, HALTED, TOW_ERROR "
                                   "(halt() was called)")


def test_unreferenced_modules_are_homed_only_when_told():
    r = Rig(range(1, 4), homed=False, initial_positions=[0.2, -0.1, 0.05], home_duration=0.02)
    try:
        chain = r.chain(enable=False)
        assert [j["state"] for j in chain.describe()["joints"]] == ["unreferenced"] * 3
        assert chain.needs_reset() is None                     # not a reset: a homing
        with pytest.raises(ModuleError, match=r"module 1: not homed .*home=True \(--home\)"):
            chain.enable()
        assert state_changing(r.heard()) == []
        chain.enable(home=True)
        assert chain.enabled and np.all(chain.joint_positions() == 0.0)
    finally:
        r.close()


def test_limit_writes_are_checked_at_opening_and_written_only_by_enable(rig):
    with pytest.raises(ValueError, match="above the module's factory limit"):
        rig.chain(max_velocity=2.5, enable=False)
    chain = rig.chain(max_velocity=0.5, enable=False)
    assert state_changing(rig.heard()) == []
    assert [mod.params[Param.MAX_VEL] for mod in rig.emu.modules.values()] == [2.0] * 7
    chain.enable()
    assert [mod.params[Param.MAX_VEL] for mod in rig.emu.modules.values()] == [0.5] * 7
    np.testing.assert_array_equal(chain.limits.max_velocity, np.full(7, 0.5))


def test_open_powercube_takes_enable_and_no_max_speed(rig):
    with open_powercube("virtual", rig.channel, module_ids=range(1, 8), timeout=TIMEOUT, enable=False) as chain:
        assert not chain.enabled
    with pytest.raises(TypeError, match="max_speed"):
        open_powercube("virtual", rig.channel, module_ids=range(1, 8), timeout=TIMEOUT, max_speed=0.5)
    assert state_changing(rig.heard()) == []


# ------------------------------------------------------------------ close() stops the chain
def emulated_motion(rig):
    """(velocity of every module now, whether any still has a step running or queued)."""
    with rig.emu._lock:
        now = time.monotonic()
        return ([mod.at(now)[1] for mod in rig.emu.modules.values()],
                any(mod.state_word(now) & P.MOTION_BITS for mod in rig.emu.modules.values()))


def test_close_ends_velocity_mode(rig):
    chain = rig.chain()
    chain.set_velocities(np.full(7, 0.2))
    assert all(v == pytest.approx(0.2) for v in emulated_motion(rig)[0])
    chain.close()
    velocities, moving = emulated_motion(rig)
    assert velocities == [0.0] * 7 and not moving
    assert not any(w & S.HALTED for w in rig.emu.state_words().values())     # at rest, not halted
    frames = rig.heard()
    stops = [P.decode(*f) for f in frames if P.PUT_BASE < f[0] and f[1][:1] == b"\x0b"]
    assert [s.value for s in stops][-7:] == [0.0] * 7                         # FVEL_ACK 0 to each module


def test_close_mid_step_ends_at_the_target_never_mid_step(rig):
    chain = rig.chain()
    chain.move_to(np.full(7, 0.05), 0.3)
    chain.close()
    velocities, moving = emulated_motion(rig)
    assert velocities == [0.0] * 7 and not moving
    np.testing.assert_allclose(rig.emu.positions(), np.full(7, 0.05), atol=1e-7)


def test_close_halts_a_chain_that_does_not_stop_in_time(rig):
    chain = rig.chain(stop_timeout=0.01)
    chain.move_to(np.full(7, 0.5), 30.0)                       # far from its end
    chain.close()
    assert (0x100, b"\x02") in rig.heard()
    until(lambda: all(w & S.HALTED for w in rig.emu.state_words().values()), "the modules halted")
    assert not emulated_motion(rig)[1]


# ------------------------------------------------------------------ closed, nonsense
def test_every_call_after_close_is_refused_as_closed(rig):
    chain = rig.chain()
    chain.close()
    chain.close()                                               # idempotent
    rig.heard()
    calls = [chain.joint_positions, chain.joint_velocities, chain.state, chain.feedback_positions,
             chain.step_start, chain.describe, chain.needs_reset, chain.enable, chain.wait, chain.keep_alive,
             chain.halt, chain.reset, chain.home, lambda: chain.move_to(np.zeros(7), 0.1),
             lambda: chain.set_velocities(np.zeros(7))]
    for call in calls:
        with pytest.raises(RobotClosed, match="powercube: the chain is closed"):
            call()
    assert rig.heard() == []


@pytest.mark.parametrize("timeout", [math.nan, -1, 0, "x", math.inf])
def test_wait_refuses_a_nonsense_timeout(rig, timeout):
    with pytest.raises(ValueError, match="wait: timeout"):
        rig.chain().wait(timeout)


@pytest.mark.parametrize("q", [np.zeros(7) + 1j, ["0"] * 7, [True] * 7])
def test_move_to_refuses_complex_and_text(rig, q):
    chain = rig.chain()
    rig.heard()
    with pytest.raises(ValueError, match="expected 7 real numbers"):
        chain.move_to(q, 0.1)
    assert state_changing(rig.heard()) == []


# ------------------------------------------------------------------ through the CLI
def test_servo_answered_no_leaves_a_halted_chain_halted_with_no_reset_logged(rig, monkeypatch, tmp_path, capsys):
    """`vservo servo --backend powercube` on a halted chain (python-can's configuration names the virtual
    channel, so the CLI asks as it would on hardware): answered "n", it exits 2, the emulated modules are
    still halted, and the --can-log holds reads only."""
    halted_by_a_first_run(rig)
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", rig.channel)
    monkeypatch.setattr(sys, "stdin", io.StringIO("n\n"))
    log = tmp_path / "bus.asc"
    status = main(["servo", "--backend", "powercube", "--modules", "1-7", "--can-log", str(log),
                   "--trials", "1", "--max-iter", "2"])
    err = capsys.readouterr().err
    assert status == 2, err
    assert "The chain is halted (modules 1, 2, 3, 4, 5, 6, 7 HALTED). Reset it and move? [y/N]" in err
    assert "not confirmed: nothing was sent" in err
    logged = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]
    assert logged and state_changing(logged) == []            # no Reset (0x0E1 [00] …), nothing else
    assert all(w & S.HALTED for w in rig.emu.state_words().values())


def test_servo_with_yes_but_no_reset_refuses_a_halted_chain_and_sends_nothing(rig, monkeypatch, tmp_path, capsys):
    halted_by_a_first_run(rig)
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", rig.channel)
    log = tmp_path / "bus.blf"
    status = main(["servo", "--backend", "powercube", "--modules", "1-7", "--can-log", str(log), "--yes",
                   "--trials", "1", "--max-iter", "2"])
    err = capsys.readouterr().err
    assert status == 2 and "not reset without --reset" in err and ALL_HALTED in err, err
    logged = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]
    assert logged and state_changing(logged) == []
    assert all(w & S.HALTED for w in rig.emu.state_words().values())
