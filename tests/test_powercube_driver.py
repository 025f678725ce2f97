"""PowerCubeChain against the emulator on python-can's virtual bus: start-up, limits, motion, step buffer,
feedback, watchdog refresh, opening through python-can's configuration, logs.  (Faults: test_powercube_faults.)"""
import time
import uuid

import can
import numpy as np
import pytest

from hal.base import Robot
from hal.errors import BusError, CommunicationTimeout, LimitViolation, ModuleError, RobotHalted
from hal.powercube import EmulatedChain, PowerCubeChain, open_powercube
from hal.powercube import protocol as P
from hal.powercube.emulated_module import f32
from hal.powercube.protocol import AllCmd, Param
from rigmodel.kinematics import JointLimits

TIMEOUT, RETRIES = 0.05, 2
HALT_ALL = (0x100, b"\x02")
MODEL_V = JointLimits().max_velocity[0]  # the arm model's velocity limit (60°/s)


class Rig:
    """An emulator, the driver's bus and a separate listener bus, all on one fresh virtual channel."""

    def __init__(self, module_ids=range(1, 8), **emu_kw):
        self.channel = f"drv-test-{uuid.uuid4().hex}"
        n = len(list(module_ids))
        emu_kw.setdefault("limits", JointLimits(np.full(n, -1.0), np.full(n, 1.0), np.full(n, 2.0)))
        self.emu = EmulatedChain({"interface": "virtual", "channel": self.channel}, module_ids, **emu_kw).start()
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.listener = can.Bus(interface="virtual", channel=self.channel)

    def chain(self, ids=None, bus=None, **kw):
        kw.setdefault("timeout", TIMEOUT)
        kw.setdefault("retries", RETRIES)
        return PowerCubeChain(bus or self.bus, self.emu.module_ids if ids is None else ids, **kw)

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


def host_motion_frames(frames):
    return [f for f in frames if P.PUT_BASE < f[0] <= P.PUT_BASE + 31 and f[1][:1] == b"\x0B"]


def gets(frames):
    return [f for f in frames if P.GET_BASE < f[0] < P.PUT_BASE]


# ------------------------------------------------------------------ start-up
def test_discovery_finds_exactly_the_emulated_ids():
    r = Rig([3, 9, 17, 31])
    try:
        assert PowerCubeChain.discover(r.bus, timeout=TIMEOUT) == [3, 9, 17, 31]
        asked = {f[0] - P.GET_BASE for f in r.heard() if P.GET_BASE < f[0] < P.PUT_BASE}
        assert asked == set(range(1, 32))
        chain = PowerCubeChain(r.bus, None, timeout=TIMEOUT)   # module_ids None: discovered
        assert chain.module_ids == [3, 9, 17, 31] and isinstance(chain, Robot)
        assert (chain.name, chain.realtime) == ("powercube", True)
    finally:
        r.close()


def test_limits_are_the_module_limits_intersected_with_the_model():
    lim = JointLimits(np.array([-0.5, -2.5]), np.array([0.25, 2.5]), np.array([0.3, 1.2]))
    r = Rig([5, 6], limits=lim, max_acceleration=[2.0, 3.0])
    try:
        chain = r.chain()
        model = JointLimits()
        lo, hi = chain.limits.lower, chain.limits.upper
        assert (lo[0], hi[0]) == (f32(-0.5), f32(0.25))                                 # the module's
        below = np.nextafter(np.float32(lo[1]), np.float32(-np.inf))                   # the next float32 out
        above = np.nextafter(np.float32(hi[1]), np.float32(np.inf))
        assert np.float32(lo[1]) == lo[1] >= model.lower[1] > below                     # the model's, the
        assert np.float32(hi[1]) == hi[1] <= model.upper[1] < above                     # float32 just inside
        np.testing.assert_array_equal(chain.limits.max_velocity, [f32(0.3), MODEL_V])   # 1.2 > 60°/s
        np.testing.assert_array_equal(chain.max_acceleration, [2.0, 3.0])
        np.testing.assert_array_equal(chain.module_limits.upper, [f32(0.25), f32(2.5)])
        # a model limit that float32 cannot carry is rounded inwards: every target sent stays inside it
        own = JointLimits(np.array([-0.1, -0.1]), np.array([0.1, 0.2]), np.array([0.25, 0.25]))
        inner = r.chain(model_limits=own).limits
        assert inner.upper[0] == float(np.nextafter(np.float32(0.1), np.float32(0))) and inner.upper[0] < 0.1
        assert inner.lower[0] == float(np.nextafter(np.float32(-0.1), np.float32(0))) and inner.lower[0] > -0.1
        assert np.float32(inner.upper[1]) == inner.upper[1] <= 0.2
        np.testing.assert_array_equal(inner.max_velocity, [0.25, 0.25])                # min(0.3, 0.25), unscaled
        with pytest.raises(TypeError, match="max_speed"):                               # the loop scales, once
            r.chain(max_speed=0.5)
        with pytest.raises(ValueError, match="model limits for 7 joints"):
            r.chain(model_limits=JointLimits())
        apart = JointLimits(np.array([0.5, -1.0]), np.array([0.9, 1.0]), np.array([1.0, 1.0]))
        with pytest.raises(ValueError, match=r"joint 1 \(module 5\).*do not overlap"):
            r.chain(model_limits=apart)
    finally:
        r.close()


def test_max_velocity_and_acceleration_are_written_within_the_factory_limits(rig):
    chain = rig.chain(max_velocity=0.5, max_acceleration=[1.0, 2.0, 3.0, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(chain.limits.max_velocity, np.full(7, 0.5))
    np.testing.assert_array_equal(chain.max_acceleration, [1.0, 2.0, 3.0, 1.0, 1.0, 1.0, 1.0])
    assert [mod.params[Param.MAX_VEL] for mod in rig.emu.modules.values()] == [0.5] * 7
    with pytest.raises(ValueError, match=r"max_velocity: joint 1 \(module 1\) 2\.5 is above the module's factory"):
        rig.chain(max_velocity=2.5)
    with pytest.raises(ValueError, match=r"max_acceleration: joint 3 \(module 3\) must be a positive number"):
        rig.chain(max_acceleration=[1, 1, 0, 1, 1, 1, 1])
    with pytest.raises(ValueError, match="one value or 7"):
        rig.chain(max_velocity=[0.5, 0.5])


def test_unhomed_modules_are_refused_unless_homing_is_asked_for():
    r = Rig(range(1, 4), homed=False, initial_positions=[0.2, -0.1, 0.05], home_duration=0.02)
    try:
        with pytest.raises(ModuleError, match="not homed") as info:
            r.chain()
        assert info.value.module == 1
        assert host_motion_frames(r.heard()) == []
        chain = r.chain(home=True)
        assert all("HOME_OK" in s.flags for s in chain.state())
        np.testing.assert_array_equal(chain.joint_positions(), np.zeros(3))
    finally:
        r.close()


def test_reset_retries_until_the_fault_clears(rig):
    chain = rig.chain(reset_attempts=3)
    rig.emu.inject_error(4)
    rig.emu.resist_resets(4, 2)                     # cleared by the third Reset
    chain.reset()
    assert chain.halted is None and not rig.emu.modules[4].faulted
    rig.emu.inject_error(4)
    rig.emu.resist_resets(4, 3)
    with pytest.raises(ModuleError, match=r"fault remains after 3 reset\(s\)") as info:
        chain.reset()
    assert info.value.module == 4 and "ERROR" in info.value.flags
    with pytest.raises(RobotHalted):
        chain.move_to(np.zeros(7), 0.1)
    chain.reset()
    chain.move_to(np.full(7, 0.01), 0.02)


def test_describe_names_the_bus_the_modules_and_their_flags(rig):
    d = rig.chain().describe()
    assert (d["backend"], d["bus"]["interface"], d["halted"]) == ("powercube", "virtual", None)
    assert rig.channel in d["bus"]["channel"] and "bitrate" not in d["bus"]          # only what is known
    assert [(j["joint"], j["id"], j["state"], j["flags"]) for j in d["joints"]] == [
        (m, m, "ready", ["HOME_OK"]) for m in range(1, 8)]
    assert d["joints"][0]["upper_deg"] == pytest.approx(np.degrees(1.0), abs=1e-3)
    assert d["joints"][0]["max_velocity_deg_s"] == pytest.approx(60.0, abs=1e-3)


# ------------------------------------------------------------------ motion
def test_move_to_reaches_targets_and_decodes_extended_ack(rig):
    chain = rig.chain()
    q = np.linspace(-0.03, 0.03, 7)
    chain.move_to(q, 0.5)
    assert all({"MOTION", "INPROGRESS"} <= set(s) for s in chain.acked_states)
    chain.move_to(q * 2, 0.05)                                  # queued behind the running step
    assert all("FULLBUFFER" in s for s in chain.acked_states)
    assert chain.wait()
    expected = np.array([f32(v) for v in q * 2])
    np.testing.assert_array_equal(chain.joint_positions(), expected)
    np.testing.assert_array_equal(rig.emu.positions(), expected)
    np.testing.assert_array_equal(chain.joint_velocities(), np.zeros(7))
    states = chain.state()
    assert [s.joint for s in states] == list(range(1, 8)) and all(s.flags == ("HOME_OK",) for s in states)
    rig.heard()
    chain.move_to(q, 0.05)
    np.testing.assert_array_equal(chain.feedback_positions(), expected)    # the ack: where the step starts
    assert gets(rig.heard()) == []                                         # … taken from the acks, no read


def test_one_cycle_sends_all_commands_before_answers(rig):
    chain = rig.chain()
    chain.move_to(np.full(7, 0.005), 0.02)
    rig.heard()
    chain.move_to(np.full(7, 0.01), 0.02)
    frames = rig.heard()
    kinds = ["cmd" if f[0] >= P.PUT_BASE else "ack" for f in frames]
    assert kinds == ["cmd"] * 7 + ["ack"] * 7
    assert [f[0] - P.PUT_BASE for f in frames[:7]] == list(range(1, 8))
    assert {f[0] - P.ACK_BASE for f in frames[7:]} == set(range(1, 8))


def test_feedback_falls_back_to_a_read_only_when_the_acks_are_stale(rig):
    chain = rig.chain(feedback_max_age=0.0)
    chain.move_to(np.full(7, 0.01), 0.02)
    rig.heard()
    chain.feedback_positions()
    assert len(gets(rig.heard())) == 7                                      # too old: read
    fresh = rig.chain(feedback_max_age=60.0)
    fresh.move_to(np.full(7, 0.02), 0.02)
    rig.heard()
    fresh.feedback_positions()
    assert gets(rig.heard()) == []


def _emulator_next_start(mod, t):
    """Where the emulated module starts a step arriving at time t (independent of the driver)."""
    mod.settle(t)
    return mod.segment.target if mod.segment.kind == "step" else mod.at(t)[0]


def test_step_start_is_where_the_module_starts_the_next_step(rig):
    chain = rig.chain()
    q1, q2, q3 = np.full(7, 0.2), np.full(7, -0.1), np.full(7, 0.4)
    chain.move_to(q1, 3.0)                                      # running for 3 s
    np.testing.assert_array_equal(chain.step_start(), q1)
    chain.move_to(q2, 3.0)                                      # queued behind it
    start = chain.step_start()                                  # a third step would replace the queued one
    truth = [_emulator_next_start(mod, time.monotonic()) for mod in rig.emu.modules.values()]
    np.testing.assert_allclose(start, truth, atol=1e-7)
    np.testing.assert_array_equal(start, q1)
    chain.move_to(q3, 3.0)                                      # replaces q2: starts at q1 (0.2 rad in 3 s)
    assert all(mod.queued == (f32(0.4), 3.0) for mod in rig.emu.modules.values())
    with pytest.raises(LimitViolation, match="step velocity"):  # from q1, not from q3 nor q2
        chain.move_to(np.full(7, 0.2 + 1.1 * MODEL_V * 0.5), 0.5)
    chain.halt()
    chain.reset()
    np.testing.assert_allclose(chain.step_start(), rig.emu.positions(), atol=1e-7)   # measured after a reset


@pytest.mark.parametrize("q, duration, what", [
    ([0, 0, 1.2, 0, 0, 0, 0], 5.0, "position"),
    ([0, 0, 0, 0, 0, -1.01, 0], 5.0, "position"),
    ([0, 0, 0, 0.5, 0, 0, 0], 0.1, "step velocity"),            # 5 rad/s > 60°/s
])
def test_limit_refused_before_any_frame(rig, q, duration, what):
    chain = rig.chain()
    rig.heard()
    with pytest.raises(LimitViolation) as info:
        chain.move_to(q, duration)
    assert info.value.what == what and info.value.joint == int(np.flatnonzero(q)[0]) + 1
    with pytest.raises(LimitViolation):
        chain.set_velocities([0, 0, 0, 0, 0, 0, 1.1])
    assert host_motion_frames(rig.heard()) == []                 # no motion command went on the bus
    chain.move_to(np.zeros(7), 0.02)                             # and the chain is still usable


def test_duration_is_whole_milliseconds_and_checked_as_sent(rig):
    chain = rig.chain()
    step = 0.99 * MODEL_V * 0.0104                               # within the limit over 10.4 ms …
    with pytest.raises(LimitViolation, match="step velocity"):   # … but sent as 10 ms: 3 % too fast
        chain.move_to(np.full(7, step), 0.0104)
    with pytest.raises(ValueError, match="duration"):
        chain.move_to(np.zeros(7), 0.0004)
    with pytest.raises(ValueError, match="duration"):
        chain.move_to(np.zeros(7), 70.0)
    assert host_motion_frames(rig.heard()) == []
    chain.move_to(np.full(7, 0.99 * MODEL_V * 0.010), 0.0104)   # fine at 10 ms
    assert [P.decode(*f).time_ms for f in host_motion_frames(rig.heard())] == [10] * 7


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


def test_halt_and_velocity_mode(rig):
    chain = rig.chain()
    chain.set_velocities(np.full(7, 0.5))
    assert all("MOTION" in s for s in chain.acked_states)
    chain.halt()
    assert HALT_ALL in rig.heard()
    with pytest.raises(RobotHalted, match="halt"):
        chain.move_to(np.zeros(7), 1.0)
    with pytest.raises(RobotHalted):
        chain.set_velocities(np.zeros(7))
    assert all("HALTED" in s.flags for s in chain.state())      # answered after the emulator saw HaltAll
    assert chain.wait(timeout=5.0)                               # a halted chain stands
    chain.reset()
    q = chain.joint_positions()
    assert np.all(q > 0) and chain.wait(timeout=5.0)             # moved, then stands still after reset
    chain.move_to(q, 0.02)


def test_home_and_wait_detects_fault():
    r = Rig(range(1, 4), homed=False, initial_positions=[0.2, -0.1, 0.05], home_duration=0.02)
    try:
        chain = r.chain(home=True)
        chain.move_to([0.5, 0.5, 0.5], 0.6)
        r.emu.inject_error(2)
        with pytest.raises(ModuleError) as info:
            chain.wait()
        assert info.value.module == 2 and HALT_ALL in r.heard()
        with pytest.raises(RobotHalted):
            chain.home()
        chain.reset()
        chain.home()
        assert chain.wait() and np.all(chain.joint_positions() == 0.0)
    finally:
        r.close()


def test_keep_alive_refreshes_the_watchdog_only_when_enabled(rig):
    quiet = rig.chain()
    rig.heard()
    quiet.keep_alive()
    assert rig.heard() == []
    chain = rig.chain(watchdog=True, watchdog_period=0.01)
    rig.heard()
    chain.keep_alive()                                       # arms it; the refresher thread goes on
    while rig.emu.broadcasts[AllCmd.WATCHDOG_REFRESH_ALL] < 3:
        time.sleep(0.001)
    chain.close()
    heard = rig.heard()
    assert len(heard) >= 3 and set(heard) == {(0x100, b"\x07")}


# ------------------------------------------------------------------ opening, logs
def test_open_powercube_passes_only_what_was_given_to_can_bus(monkeypatch):
    channel = f"drv-cfg-{uuid.uuid4().hex}"
    seen = []
    real_bus = can.Bus

    def recording_bus(**kwargs):
        seen.append(kwargs)
        return real_bus(**kwargs)

    with EmulatedChain({"interface": "virtual", "channel": channel}, [1, 2]):
        monkeypatch.setenv("CAN_INTERFACE", "virtual")
        monkeypatch.setenv("CAN_CHANNEL", channel)
        monkeypatch.setattr(can, "Bus", recording_bus)
        with open_powercube(timeout=TIMEOUT) as chain:                     # python-can's configuration
            assert chain.module_ids == [1, 2] and chain.watchdog is False
            assert (chain.bus_info["interface"], chain.bus_info["channel"]) == ("virtual", channel)
        with open_powercube(channel=channel, bitrate=500_000, bus_options={"rx_queue_size": 64},
                            timeout=TIMEOUT, watchdog=True) as chain:
            d = chain.describe()
            assert d["bus"] == {"interface": "virtual", "channel": channel, "bitrate": 500_000} and d["watchdog"]
    assert seen == [{}, {"channel": channel, "bitrate": 500_000, "rx_queue_size": 64}]
    with pytest.raises(ValueError, match="bitrate given twice"):
        open_powercube(bitrate=1, bus_options={"bitrate": 2})


def test_open_powercube_without_an_interface_is_a_clear_error(monkeypatch, tmp_path):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(BusError, match="no usable CAN interface.*CAN_INTERFACE"):
        open_powercube(module_ids=[1])
    with pytest.raises(BusError, match="cannot open the CAN bus"):
        open_powercube("udp_multicast", "127.0.0.1", module_ids=[1])


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_can_log_is_readable_while_open_and_after_close(tmp_path, suffix):
    channel = f"drv-log-{uuid.uuid4().hex}"
    path = tmp_path / f"traffic{suffix}"
    with EmulatedChain({"interface": "virtual", "channel": channel}, range(1, 4),
                       limits=JointLimits(np.full(3, -1.0), np.full(3, 1.0), np.full(3, 2.0))):
        with open_powercube("virtual", channel, module_ids=None, can_log=path, timeout=TIMEOUT) as chain:
            assert chain.module_ids == [1, 2, 3]
            chain.move_to([0.01, 0.02, 0.03], 0.05)
            chain.keep_alive()
            while_open = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(path))]  # an abrupt stop
    read = list(can.LogReader(str(path)))
    frames = [(m.arbitration_id, bytes(m.data), m.is_rx) for m in read]
    assert while_open == [f[:2] for f in frames][:len(while_open)]  # nothing left unwritten before close
    stop = [P.decode(*f[:2]) for f in frames[len(while_open):]]      # close() waited for the step to end
    assert stop and all(m.param == Param.CUBE_STATE for m in stop)
    assert len({m.channel for m in read}) == 1                     # sent and received on one channel
    steps = [f for f in frames if P.PUT_BASE < f[0] and f[1][:2] == b"\x0B\x10"]
    acks = [f for f in frames if P.ACK_BASE < f[0] < P.GET_BASE and f[1][:2] == b"\x0B\x10"]
    assert [P.decode(f[0], f[1]).value for f in steps] == [f32(0.01), f32(0.02), f32(0.03)]
    assert sorted(P.decode(f[0], f[1]).module for f in acks) == [1, 2, 3]
    discovery = [f for f in frames if P.GET_BASE < f[0] < P.PUT_BASE and f[1] == b"\x0A\x1D"]
    assert len(discovery) == 31 + 28                              # every id asked, the 28 silent ones twice
    if suffix != ".log":                                           # the canutils format has no direction
        assert all(not f[2] for f in steps) and all(f[2] for f in acks)


def test_open_powercube_rejects_bad_log_suffix(tmp_path):
    with pytest.raises(ValueError, match="suffix"):
        open_powercube("virtual", "drv-unused", module_ids=[1], can_log=tmp_path / "x.txt")


def test_open_powercube_without_modules_times_out():
    with pytest.raises(CommunicationTimeout, match="no PowerCube module"):
        open_powercube("virtual", f"drv-empty-{uuid.uuid4().hex}", timeout=0.01, discovery_patience=0.1)


def test_bench_wire_time_of_a_cycle():
    from vservo.bench import can_cycle

    assert can_cycle.frame_bits(8) == (111, 135) and can_cycle.frame_bits(0) == (47, 55)
    result, text = can_cycle.run(quick=True)
    wire = result["wire_1mbit"]
    assert (wire["frames"], wire["bits"], wire["bits_worst_stuffing"]) == (14, 14 * 111, 14 * 135)
    assert set(result["cycle_us"]) == {"driver", "bare python-can"} and "wire time" in text
