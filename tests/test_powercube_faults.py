"""The PowerCube chain under bus faults: each ends in a latched halt (HaltAll sent, `RobotHalted` on motion
until `reset()`, no motion frame meanwhile) and correct positions afterwards; stray answers are never
taken for fresh ones; frames the driver must not act on (RTR, error frames) are ignored."""
import errno
import time

import can
import numpy as np
import pytest
from fakes import until
from test_powercube_driver import HALT_ALL, RETRIES, TIMEOUT, Rig, host_motion_frames

from hal.errors import BusError, CommunicationTimeout, ModuleError, ProtocolError, RobotHalted
from hal.powercube import protocol as P
from hal.powercube.emulated_module import f32
from hal.powercube.link import BusConflict
from hal.powercube.protocol import AllCmd, Mode, Param
from hal.powercube.protocol import CubeState as S


class FaultyBus:
    """The driver's bus whose sends fail on demand: after `after` good sends, `times` fail (None: until
    `recover()`) with `error` — a full transmit buffer, a bus-off."""

    def __init__(self, bus: can.BusABC):
        self.bus, self.plan = bus, None

    def fail(self, after: int = 0, times: int | None = 1, error: Exception | None = None):
        self.plan = [after, times, error or can.CanOperationError("bus-off")]

    def recover(self):
        self.plan = None

    def send(self, msg, timeout=None):
        if self.plan is not None:
            if self.plan[0] > 0:
                self.plan[0] -= 1
            elif self.plan[1] is None or self.plan[1] > 0:
                if self.plan[1] is not None:
                    self.plan[1] -= 1
                raise self.plan[2]
        self.bus.send(msg, timeout)

    def recv(self, timeout=None):
        return self.bus.recv(timeout)

    def shutdown(self):
        self.bus.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def send(bus, frame, **kw):
    bus.send(can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False, **kw))


def assert_latched_then_recovers(rig, chain, seen=(), undo=None):
    """HaltAll went out (in `seen`, the frames heard since the fault, or now), motion is refused and sends
    nothing until reset; afterwards the chain reads the emulator's true positions and moves again."""
    heard = list(seen) + rig.heard()
    assert HALT_ALL in heard and chain.halted is not None
    assert host_motion_frames(heard[heard.index(HALT_ALL):]) == []
    with pytest.raises(RobotHalted):
        chain.move_to(np.full(7, 0.03), 0.05)
    with pytest.raises(RobotHalted):
        chain.set_velocities(np.zeros(7))
    assert host_motion_frames(rig.heard()) == []
    if undo is not None:
        undo()
    while rig.emu.pending_answers:                    # late answers still to come: let them arrive first
        time.sleep(0.005)
    chain.reset()
    assert chain.halted is None
    np.testing.assert_allclose(chain.joint_positions(), rig.emu.positions().astype(np.float32), atol=1e-7)
    target = np.linspace(-0.02, 0.02, 7)
    chain.move_to(target, 0.05)
    assert chain.wait()
    np.testing.assert_array_equal(chain.joint_positions(), [f32(v) for v in target])


# ------------------------------------------------------------------ the bus refuses frames
@pytest.mark.parametrize("error", [can.CanOperationError("Transmit buffer full"),
                                   OSError(errno.ENOBUFS, "No buffer space available")])
def test_send_failure_mid_command_latches_a_bus_error_naming_the_frame(rig, error):
    bus = FaultyBus(rig.bus)
    chain = rig.chain(bus=bus)
    chain.move_to(np.full(7, 0.01), 0.05)
    rig.heard()
    bus.fail(after=3, times=1, error=error)           # the 4th FSTEP is refused, the bus takes the next frame
    with pytest.raises(BusError, match=r"module 4 SET_MOTION FSTEP_ACK\) failed") as info:
        chain.move_to(np.full(7, 0.02), 0.05)
    assert str(error) in str(info.value)
    heard = rig.heard()
    assert [f[0] - P.PUT_BASE for f in host_motion_frames(heard)] == [1, 2, 3] and heard[-1] == HALT_ALL
    assert_latched_then_recovers(rig, chain, heard)


@pytest.mark.parametrize("next_call", ["joint_positions", "keep_alive", "reset"])
def test_bus_off_owes_halt_all_until_the_bus_takes_frames_again(rig, next_call):
    bus = FaultyBus(rig.bus)
    chain = rig.chain(bus=bus)
    chain.move_to(np.full(7, 0.01), 0.05)
    rig.heard()
    bus.fail(after=2, times=None)                     # bus-off after two frames
    with pytest.raises(BusError, match="module 3 SET_MOTION FSTEP_ACK"):
        chain.move_to(np.full(7, 0.02), 0.05)
    assert HALT_ALL not in rig.heard() and chain.halted
    with pytest.raises(BusError, match=r"broadcast HALT_ALL\) failed"):   # still off: HaltAll is tried first
        getattr(chain, next_call)()
    bus.recover()
    getattr(chain, next_call)()
    heard = rig.heard()
    sent = [f for f in heard if not P.ACK_BASE < f[0] <= P.ACK_BASE + P.MAX_MODULE]  # a late answer may come first
    assert sent[0] == HALT_ALL                        # before anything else this driver sends
    if next_call == "reset":
        assert chain.halted is None
        np.testing.assert_allclose(chain.joint_positions(), rig.emu.positions().astype(np.float32), atol=1e-7)
    else:
        assert_latched_then_recovers(rig, chain, heard)


# ------------------------------------------------------------------ stray answers
def test_late_answers_are_never_taken_for_fresh_ones(rig):
    """200 position reads while the arm moves, every 10th with an answer late beyond the first attempt:
    every read lies between the true positions just before and just after it (a stale one lags)."""
    chain = rig.chain()
    chain.move_to(np.full(7, 0.9), 30.0)              # 0.03 rad/s on every joint
    rng = np.random.default_rng(5)
    stale = 0
    for i in range(200):
        if i % 10 == 5:
            rig.emu.delay_answers(1, delay=TIMEOUT * 1.5, module=int(rng.integers(1, 8)))
        before = rig.emu.positions()
        q = chain.joint_positions()
        after = rig.emu.positions()
        stale += not np.all((q >= before.astype(np.float32) - 1e-7) & (q <= after.astype(np.float32) + 1e-7))
    assert stale == 0 and chain.halted is None
    asked = [f for f in rig.heard() if f[0] > P.GET_BASE and f[1] == b"\x0a\x3c"]
    assert len(asked) > 200 * 7                       # the late ones were asked again


def test_a_duplicated_answer_breaks_the_pairing_and_halts(rig):
    chain = rig.chain()
    rig.heard()
    rig.emu.duplicate_answers(1, module=1)            # module 1 answers twice, before the others answer once
    with pytest.raises(ProtocolError, match="module 1 GET_EXTENDED ACT_POS.*pairing is lost"):
        chain.joint_positions()
    assert_latched_then_recovers(rig, chain)


def test_an_answer_nobody_asked_for_halts(rig):
    chain = rig.chain()
    with can.Bus(interface="virtual", channel=rig.channel) as intruder:
        send(intruder, P.extended_value(2, Param.ACT_POS, 0.5))          # a stale position, out of nowhere
        with pytest.raises(ProtocolError, match="module 2 GET_EXTENDED ACT_POS: an answer no request"):
            chain.joint_positions()
    assert_latched_then_recovers(rig, chain)


def test_remote_and_error_frames_are_ignored(rig):
    chain = rig.chain()
    with can.Bus(interface="virtual", channel=rig.channel) as intruder:
        for fid in (P.PUT_BASE + 3, P.GET_BASE + 3, P.ACK_BASE + 3, P.ALL_ID):
            intruder.send(can.Message(arbitration_id=fid, is_remote_frame=True, dlc=2, is_extended_id=False))
        intruder.send(can.Message(arbitration_id=0x20000080, is_error_frame=True, dlc=8, data=bytes(8)))
        chain.move_to(np.full(7, 0.02), 0.05)
        chain.keep_alive()
        assert chain.wait()
    assert chain.halted is None
    np.testing.assert_array_equal(chain.joint_positions(), np.full(7, f32(0.02)))
    assert rig.emu.malformed == 3                      # the RTR frames on its put, get and broadcast ids


# ------------------------------------------------------------------ another master
@pytest.mark.parametrize("frame, module, via", [
    (P.set_motion(3, Mode.FSTEP_ACK, 0.3, 100), 3, "move_to"),
    (P.get_extended(5, Param.ACT_POS), 5, "keep_alive"),
    (P.broadcast(P.AllCmd.RESET_ALL), None, "move_to"),
])
def test_a_second_master_halts_the_chain_naming_the_module(rig, frame, module, via):
    chain = rig.chain()
    chain.move_to(np.full(7, 0.01), 0.05)
    rig.heard()
    with can.Bus(interface="virtual", channel=rig.channel) as intruder:
        send(intruder, frame)
        with pytest.raises(BusConflict, match="another master") as info:
            chain.move_to(np.full(7, 0.02), 0.05) if via == "move_to" else chain.keep_alive()
    assert info.value.module == module
    assert (f"module {module}" if module else "every module") in str(info.value)
    heard = rig.heard()
    assert host_motion_frames(heard) in ([], [(frame.id, frame.data)])   # only the intruder's: ours not sent
    assert_latched_then_recovers(rig, chain, heard)


def test_two_drivers_on_one_bus_both_stop(rig):
    """The incident: two drivers streaming to the same joints.  The second's start-up is seen by the
    first, whose HaltAll is in turn seen by the second; neither moves the arm again."""
    first = rig.chain()
    first.move_to(np.full(7, 0.05), 0.1)
    other_bus = can.Bus(interface="virtual", channel=rig.channel)
    try:
        second = rig.chain(bus=other_bus)
        with pytest.raises(BusConflict, match="module 1"):
            first.move_to(np.full(7, 0.1), 0.1)
        with pytest.raises(BusConflict, match="every module"):          # first's HaltAll
            second.move_to(np.full(7, 0.1), 0.1)
        assert first.halted and second.halted
        while rig.emu.broadcasts[P.AllCmd.HALT_ALL] < 2:                # both HaltAll frames arrived
            time.sleep(0.001)
        assert all(w & S.HALTED for w in rig.emu.state_words().values())
        second.close()
    finally:
        other_bus.shutdown()


# ------------------------------------------------------------------ every emulator fault mode
def _silence(emu):
    emu.silence(4)
    return lambda: emu.silence(4, False)


FAULTS = {
    "dropped answers": (lambda emu: emu.drop_answers(RETRIES + 1, module=2), CommunicationTimeout),
    "late answers": (lambda emu: emu.delay_answers(RETRIES + 1, delay=0.3, module=5), CommunicationTimeout),
    "remote frames instead of answers": (lambda emu: emu.remote_answers(RETRIES + 1, module=6), CommunicationTimeout),
    "duplicated answer": (lambda emu: emu.duplicate_answers(1, module=1), ProtocolError),
    "corrupt answer": (lambda emu: emu.corrupt_answer(module=3), ProtocolError),
    "silent module": (_silence, CommunicationTimeout),
    "module ERROR": (lambda emu: emu.inject_error(6), ModuleError),
    "power fault": (lambda emu: emu.inject_power_fault(7, S.POW_SHORTCUR), ModuleError),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_every_emulator_fault_latches_until_reset(rig, fault):
    inject, error = FAULTS[fault]
    chain = rig.chain()
    chain.move_to(np.full(7, 0.01), 0.05)
    rig.heard()
    undo = inject(rig.emu)
    with pytest.raises(error) as info:
        chain.move_to(np.full(7, 0.02), 0.05)
    if error is ModuleError:
        assert info.value.module in (6, 7)
        assert ("ERROR" if fault == "module ERROR" else "POWERFAULT") in info.value.flags
    assert_latched_then_recovers(rig, chain, rig.heard(), undo if callable(undo) else None)


@pytest.mark.parametrize("n", range(1, RETRIES + 1))
def test_lost_answers_within_the_retries_are_recovered(rig, n):
    chain = rig.chain()
    rig.emu.drop_answers(n, module=2)
    rig.emu.remote_answers(1, module=3)
    chain.move_to(np.full(7, 0.01), 0.05)
    chain.move_to(np.full(7, 0.02), 0.05)              # the retried FSTEP's second answer is not taken here
    assert chain.wait() and chain.halted is None and HALT_ALL not in rig.heard()
    np.testing.assert_array_equal(chain.joint_positions(), np.full(7, f32(0.02)))


def test_watchdog_halts_the_modules_when_refreshes_stop():
    r = Rig(watchdog_timeout=0.25)
    try:
        chain = r.chain(watchdog=True, watchdog_period=0.02, keep_alive_timeout=0.1)
        for _ in range(50):                            # refreshed every 10 ms: never halts
            chain.keep_alive()
            time.sleep(0.01)
        assert not any(w & S.HALTED for w in r.emu.state_words().values())
        chain.move_to(np.full(7, 0.3), 6.0)
        while not all(w & S.HALTED for w in r.emu.state_words().values()):   # the loop stalled: no refresh
            time.sleep(0.01)
        moved = r.emu.positions()
        assert np.all((moved > 0) & (moved < 0.3))     # stopped where it was
        r.heard()
        with pytest.raises(ModuleError, match="HALTED"):
            chain.move_to(np.full(7, 0.31), 3.0)
        assert_latched_then_recovers(r, chain)
    finally:
        r.close()


def test_the_watchdog_is_refreshed_while_the_loop_is_slow_but_alive():
    """A loop period longer than the modules' watchdog time (a slow camera grab) does not halt them: the
    refresher thread keeps refreshing while keep_alive() came within keep_alive_timeout."""
    r = Rig(watchdog_timeout=0.25)
    try:
        chain = r.chain(watchdog=True, watchdog_period=0.02, keep_alive_timeout=30.0)
        chain.keep_alive()
        chain.move_to(np.full(7, 0.3), 3.0)
        first = r.emu.broadcasts[AllCmd.WATCHDOG_REFRESH_ALL]
        until(lambda: r.emu.broadcasts[AllCmd.WATCHDOG_REFRESH_ALL] >= first + 40,  # ≥ 0.8 s without keep_alive()
              "40 refreshes by the refresher thread", limit=60.0)
        assert not any(w & S.HALTED for w in r.emu.state_words().values())
        chain.keep_alive()
        assert chain.halted is None
    finally:
        r.close()
