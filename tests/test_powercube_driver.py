"""PowerCubeChain against the emulator on python-can's virtual bus: discovery, motion, safety, faults, logs."""
import itertools
import time

import can
import numpy as np
import pytest

from hal.errors import CommunicationTimeout, LimitViolation, ModuleError, ProtocolError
from hal.powercube import EmulatedChain, PowerCubeChain, open_powercube
from hal.powercube import protocol as P
from hal.powercube.emulated_module import f32
from hal.powercube.protocol import AllCmd, CubeState as S
from rigmodel.kinematics import JointLimits

TIMEOUT, RETRIES = 0.05, 2
_channels = itertools.count()
HALT_ALL = (0x100, b"\x02")


class Rig:
    """An emulator, the driver's bus and a separate listener bus, all on one fresh virtual channel."""

    def __init__(self, module_ids=range(1, 8), **emu_kw):
        self.channel = f"drv-test-{next(_channels)}"
        n = len(list(module_ids))
        emu_kw.setdefault("limits", JointLimits(np.full(n, -1.0), np.full(n, 1.0), np.full(n, 2.0)))
        self.emu = EmulatedChain({"interface": "virtual", "channel": self.channel}, module_ids, **emu_kw).start()
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.listener = can.Bus(interface="virtual", channel=self.channel)

    def chain(self, ids=None, **kw):
        kw.setdefault("timeout", TIMEOUT)
        kw.setdefault("retries", RETRIES)
        return PowerCubeChain(self.bus, self.emu.module_ids if ids is None else ids, **kw)

    def heard(self):
        """Every frame the listener has received so far, as (id, data)."""
        frames = []
        while (msg := self.listener.recv(0)) is not None:
            frames.append((msg.arbitration_id, bytes(msg.data)))
        return frames

    def close(self):
        self.emu.stop()
        self.bus.shutdown()
        self.listener.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _host_motion_frames(frames):
    return [f for f in frames if P.PUT_BASE < f[0] <= P.PUT_BASE + 31 and f[1][:1] == b"\x0B"]


def test_discovery_finds_exactly_the_emulated_ids():
    r = Rig([3, 9, 17, 31])
    try:
        assert PowerCubeChain.discover(r.bus, timeout=TIMEOUT) == [3, 9, 17, 31]
        asked = {f[0] - P.GET_BASE for f in r.heard() if P.GET_BASE < f[0] < P.PUT_BASE}
        assert asked == set(range(1, 32))
    finally:
        r.close()


def test_init_reads_limits_from_modules():
    lim = JointLimits(np.array([-0.5, -1.5]), np.array([0.25, 1.5]), np.array([0.3, 1.2]))
    r = Rig([5, 6], limits=lim, max_acceleration=[2.0, 3.0])
    try:
        chain = r.chain()
        np.testing.assert_array_equal(chain.limits.lower, [f32(-0.5), f32(-1.5)])
        np.testing.assert_array_equal(chain.limits.upper, [f32(0.25), f32(1.5)])
        np.testing.assert_array_equal(chain.limits.max_velocity, [f32(0.3), f32(1.2)])
        np.testing.assert_array_equal(chain.max_acceleration, [2.0, 3.0])
        defaults = r.chain(limits_from_modules=False).limits
        np.testing.assert_array_equal(defaults.upper, JointLimits().upper[:2])
    finally:
        r.close()


def test_move_to_reaches_targets_and_decodes_extended_ack(rig):
    chain = rig.chain()
    q = np.linspace(-0.03, 0.03, 7)
    chain.move_to(q, 0.02)
    assert all({"MOTION", "INPROGRESS"} <= set(s) for s in chain.acked_states)
    chain.move_to(q * 2, 0.02)                                  # queued behind the running step
    assert all("FULLBUFFER" in s for s in chain.acked_states)
    assert chain.wait()
    expected = np.array([f32(v) for v in q * 2])
    np.testing.assert_array_equal(chain.joint_positions(), expected)
    np.testing.assert_array_equal(rig.emu.positions(), expected)
    np.testing.assert_array_equal(chain.joint_velocities(), np.zeros(7))
    states = chain.state()
    assert [s.joint for s in states] == list(range(1, 8)) and all(s.flags == ("HOME_OK",) for s in states)
    chain.move_to(q, 0.02)
    np.testing.assert_array_equal(chain.acked_positions, expected)    # ack reports where the step starts


def test_one_cycle_sends_all_commands_before_answers(rig):
    chain = rig.chain()
    rig.heard()
    chain.move_to(np.full(7, 0.01), 0.02)
    frames = rig.heard()
    kinds = ["cmd" if f[0] >= P.PUT_BASE else "ack" for f in frames]
    assert kinds == ["cmd"] * 7 + ["ack"] * 7
    assert [f[0] - P.PUT_BASE for f in frames[:7]] == list(range(1, 8))
    assert {f[0] - P.ACK_BASE for f in frames[7:]} == set(range(1, 8))


@pytest.mark.parametrize("q, duration, what", [
    ([0, 0, 1.2, 0, 0, 0, 0], 5.0, "position"),
    ([0, 0, 0, 0, 0, -1.01, 0], 5.0, "position"),
    ([0, 0, 0, 0.5, 0, 0, 0], 0.1, "step velocity"),            # 5 rad/s > 2 rad/s
])
def test_limit_refused_before_any_frame(rig, q, duration, what):
    chain = rig.chain()
    rig.heard()
    with pytest.raises(LimitViolation) as info:
        chain.move_to(q, duration)
    assert info.value.what == what and info.value.joint == int(np.flatnonzero(q)[0]) + 1
    with pytest.raises(LimitViolation):
        chain.set_velocities([0, 0, 0, 0, 0, 0, 2.5])
    assert rig.listener.recv(0.05) is None                       # nothing went on the bus
    chain.move_to(np.zeros(7), 0.02)                             # and the chain is still usable


def test_bad_arguments(rig):
    chain = rig.chain()
    with pytest.raises(ValueError, match="7 joint values"):
        chain.move_to(np.zeros(6), 0.1)
    with pytest.raises(ValueError, match="joint 2 is not finite"):
        chain.move_to([0, np.nan, 0, 0, 0, 0, 0], 0.1)
    with pytest.raises(ValueError, match="duration"):
        chain.move_to(np.zeros(7), 0.0)
    with pytest.raises(ValueError, match="distinct"):
        PowerCubeChain(rig.bus, [1, 1])


def _silence(emu):
    emu.silence(4)
    return lambda: emu.silence(4, False)


FAULTS = {
    "dropped answers": (lambda emu: emu.drop_answers(RETRIES + 1, module=2), CommunicationTimeout),
    "delayed answers": (lambda emu: emu.delay_answers(RETRIES + 1, delay=TIMEOUT * (RETRIES + 1) * 4, module=5),
                        CommunicationTimeout),
    "corrupt answer": (lambda emu: emu.corrupt_answer(module=3), ProtocolError),
    "silent module": (_silence, CommunicationTimeout),
    "module ERROR": (lambda emu: emu.inject_error(6), ModuleError),
    "power fault": (lambda emu: emu.inject_power_fault(7, S.POW_SHORTCUR), ModuleError),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_fault_halts_and_refuses_motion_until_reset(rig, fault):
    inject, error = FAULTS[fault]
    chain = rig.chain()
    chain.move_to(np.full(7, 0.01), 0.02)
    rig.heard()
    undo = inject(rig.emu)
    with pytest.raises(error) as info:
        chain.move_to(np.full(7, 0.02), 0.02)
    if error is ModuleError:
        assert info.value.module in (6, 7)
        assert ("ERROR" if fault == "module ERROR" else "POWERFAULT") in info.value.flags
    assert HALT_ALL in rig.heard()
    assert chain.faulted
    with pytest.raises(ModuleError, match="refused until reset"):
        chain.move_to(np.full(7, 0.02), 0.02)
    with pytest.raises(ModuleError):
        chain.set_velocities(np.zeros(7))
    assert _host_motion_frames(rig.heard()) == []                # no motion command after the fault
    if callable(undo):
        undo()
    chain.reset()
    assert chain.faulted is None
    chain.move_to(np.full(7, 0.02), 0.02)
    assert len(_host_motion_frames(rig.heard())) == 7


def test_dropped_answers_within_retries_are_recovered(rig):
    chain = rig.chain()
    rig.emu.drop_answers(RETRIES, module=2)
    chain.move_to(np.full(7, 0.01), 0.02)
    assert chain.faulted is None and HALT_ALL not in rig.heard()


def test_delayed_answer_recovered_by_retry(rig):
    chain = rig.chain()
    rig.heard()
    rig.emu.delay_answers(1, delay=TIMEOUT * 1.5, module=1)     # misses the first attempt's window
    np.testing.assert_array_equal(chain.joint_positions(), np.zeros(7))
    asked = [f for f in rig.heard() if f == (P.GET_BASE + 1, b"\x0A\x3C")]
    assert len(asked) == 2 and chain.faulted is None            # asked twice, no halt


def test_halt_and_velocity_mode(rig):
    chain = rig.chain()
    chain.set_velocities(np.full(7, 0.5))
    assert all("MOTION" in s for s in chain.acked_states)
    chain.halt()
    assert HALT_ALL in rig.heard()
    with pytest.raises(ModuleError, match="halt"):
        chain.move_to(np.zeros(7), 1.0)
    assert all("HALTED" in s.flags for s in chain.state())     # answered after the emulator saw HaltAll
    chain.reset()
    q = chain.joint_positions()
    assert np.all(q > 0) and chain.wait(timeout=0)             # moved, then stands still after reset
    chain.move_to(q, 0.02)


def test_home_and_wait_detects_fault():
    r = Rig(range(1, 4), homed=False, initial_positions=[0.2, -0.1, 0.05], home_duration=0.02)
    try:
        chain = r.chain(home=True)
        assert all("HOME_OK" in s.flags for s in chain.state())
        np.testing.assert_array_equal(chain.joint_positions(), np.zeros(3))
        chain.move_to([0.5, 0.5, 0.5], 0.5)
        r.emu.inject_error(2)
        with pytest.raises(ModuleError) as info:
            chain.wait()
        assert info.value.module == 2 and HALT_ALL in r.heard()
    finally:
        r.close()


def test_not_homed_module_is_not_a_fault():
    r = Rig(range(1, 3), homed=False)
    try:
        chain = r.chain()
        chain.move_to([0.01, 0.01], 0.02)                        # NOT_OK only because not homed
        assert all("NOT_OK" in s for s in chain.acked_states) and chain.faulted is None
    finally:
        r.close()


def test_watchdog_refresh(rig):
    chain = rig.chain(watchdog_period=0.005)
    while rig.emu.broadcasts[AllCmd.WATCHDOG_REFRESH_ALL] < 3:
        time.sleep(0.005)
    chain.close()
    assert (0x100, b"\x07") in rig.heard()


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_can_log_round_trips_through_logreader(tmp_path, suffix):
    channel = f"drv-log-{next(_channels)}"
    path = tmp_path / f"traffic{suffix}"
    with EmulatedChain({"interface": "virtual", "channel": channel}, range(1, 4),
                       limits=JointLimits(np.full(3, -1.0), np.full(3, 1.0), np.full(3, 2.0))):
        with open_powercube("virtual", channel, module_ids=None, can_log=path, timeout=TIMEOUT) as chain:
            assert chain.module_ids == [1, 2, 3]
            chain.move_to([0.01, 0.02, 0.03], 0.02)
    frames = [(m.arbitration_id, bytes(m.data), m.is_rx) for m in can.LogReader(str(path))]
    steps = [f for f in frames if P.PUT_BASE < f[0] and f[1][:2] == b"\x0B\x10"]
    acks = [f for f in frames if P.ACK_BASE < f[0] < P.GET_BASE and f[1][:2] == b"\x0B\x10"]
    assert [P.decode(f[0], f[1]).value for f in steps] == [f32(0.01), f32(0.02), f32(0.03)]
    assert sorted(P.decode(f[0], f[1]).module for f in acks) == [1, 2, 3]
    discovery = [f for f in frames if P.GET_BASE < f[0] < P.PUT_BASE and f[1] == b"\x0A\x1D"]
    assert len(discovery) == 31
    if suffix != ".log":                                           # the canutils format has no direction
        assert all(not f[2] for f in steps) and all(f[2] for f in acks)


def test_open_powercube_rejects_bad_log_suffix(tmp_path):
    with pytest.raises(ValueError, match="suffix"):
        open_powercube("virtual", "drv-unused", module_ids=[1], can_log=tmp_path / "x.txt")


def test_open_powercube_without_modules_times_out():
    with pytest.raises(CommunicationTimeout, match="no PowerCube module"):
        open_powercube("virtual", f"drv-empty-{next(_channels)}", timeout=0.01)


def test_bench_wire_time_of_a_cycle():
    from vservo.bench import can_cycle

    assert can_cycle.frame_bits(8) == (111, 135) and can_cycle.frame_bits(0) == (47, 55)
    result, text = can_cycle.run(quick=True)
    wire = result["wire_1mbit"]
    assert (wire["frames"], wire["bits"], wire["bits_worst_stuffing"]) == (14, 14 * 111, 14 * 135)
    assert set(result["cycle_us"]) == {"driver", "bare python-can"} and "wire time" in text
