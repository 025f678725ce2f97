"""Cia402Chain against the emulated drives on python-can's virtual bus: start-up, PDO mapping,
CSP streaming, profile moves, limits, every fault path, a foreign EDS."""
import configparser
import itertools
import math
import struct
import threading
import time

import can
import numpy as np
import pytest
from fakes import until

import hal
from hal.cia402 import DriveFault, EmulatedCia402Chain, HeartbeatLost, NodeError, SdoAbort
from hal.cia402 import od as O
from hal.cia402.statemachine import State
from hal.errors import BusError, CommunicationTimeout, LimitViolation, RobotHalted
from rigmodel.kinematics import DEFAULT_UPPER, JointLimits

CPR = 65536 * 100 / (2 * math.pi)          # the built-in EDS: 65536 increments/turn, gear 100:1
FAST = {"sdo_timeout": 0.5, "pdo_timeout": 0.5, "heartbeat_period": 0.05, "heartbeat_timeout": 0.5}
_channels = itertools.count()


class Rig:
    """Emulated drives, the driver (opened through the registry) and a listener, on one fresh channel."""

    def __init__(self, node_ids=(2, 3, 4), emu_kw=None, *, connect: bool = True, **robot_kw):
        self.channel = f"cia402-drv-test-{next(_channels)}"
        self.node_ids = list(node_ids)
        self.emu = EmulatedCia402Chain({"interface": "virtual", "channel": self.channel}, node_ids,
                                       **(emu_kw or {})).start()
        self.listener = can.Bus(interface="virtual", channel=self.channel)
        self.robot = None
        if connect:
            try:
                self.robot = self.open(**robot_kw)
            except BaseException:
                self.close()
                raise

    def open(self, **kw):
        """The driver with `FAST` timing and `kw` (a value None: the driver's default)."""
        options = {k: v for k, v in {**FAST, **kw}.items() if v is not None}
        return hal.open_robot("cia402", interface="virtual", channel=self.channel, node_ids=self.node_ids,
                              **options)

    def heard(self, skip_heartbeats=True):
        frames = []
        while (msg := self.listener.recv(0)) is not None:
            if not (skip_heartbeats and msg.arbitration_id & 0x780 == 0x700):
                frames.append((msg.arbitration_id, bytes(msg.data)))
        return frames

    def states(self):
        return self.emu.states()

    def close(self):
        if self.robot is not None:
            self.robot.close()
        self.listener.shutdown()
        self.emu.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def local(rig, nid, index, sub=None):
    """An object of emulated node `nid`, read from its own object dictionary (no bus traffic)."""
    sdo = rig.emu.drive(nid).node.sdo
    return (sdo[index] if sub is None else sdo[index][sub]).raw


def assert_all_stopped(rig, faulted=()):
    """Every node not in `faulted` in QUICK STOP ACTIVE and standing; the faulted ones in FAULT."""
    def settled():
        states = rig.states()
        return all(states[n] is (State.FAULT if n in faulted else State.QUICK_STOP_ACTIVE) for n in rig.node_ids)
    until(settled, f"quick stop of every node (states {rig.states()})")
    now = time.monotonic()
    for n in rig.node_ids:
        assert rig.emu.drive(n).motion.at(now + 1.0)[1] == 0.0


def assert_recovers(rig):
    rig.robot.reset()
    assert rig.robot.halted is None
    assert all(s is State.OPERATION_ENABLED for s in rig.states().values())
    q = rig.robot.feedback_positions() + 0.001
    rig.robot.move_to(q, 0.1)
    rig.robot.wait()   # the master's clock: an emulator starved by a loaded host may still be on its way
    until(lambda: np.allclose(rig.emu.positions(), q, rtol=0, atol=1e-6), f"the drives at {q}")


# ---------------------------------------------------------------- start-up
def test_registry_start_up_and_describe(rig):
    robot = rig.robot
    assert "cia402" in hal.backend_names() and robot.name == "cia402" and robot.realtime
    assert robot.n_joints == 3 and robot.halted is None
    default = JointLimits()
    np.testing.assert_allclose(robot.limits.upper, default.upper[:3])
    np.testing.assert_allclose(robot.limits.max_velocity, default.max_velocity[:3])        # 60°/s < 0x607F 90°/s
    np.testing.assert_allclose(robot.max_acceleration, np.full(3, math.radians(1200.0)), rtol=1e-6)
    np.testing.assert_allclose(robot.units.counts_per_radian, CPR)
    d = robot.describe()
    assert d["bus"] == {"interface": "virtual", "channel": rig.channel}          # only what was given
    assert [n["node"] for n in d["nodes"]] == [2, 3, 4] and d["nodes"][1]["serial"] == 0x1003
    assert all(s is State.OPERATION_ENABLED for s in rig.states().values())
    assert all(local(rig, n, O.MODES_DISPLAY) == 8 for n in rig.node_ids)


def test_pdo_mapping_heartbeat_and_limits_written_by_sdo(rig):
    for j, n in enumerate(rig.node_ids):
        assert local(rig, n, O.RPDO_COMM, 1) == 0x200 + n and local(rig, n, O.RPDO_COMM, 2) == 1
        assert local(rig, n, O.TPDO_COMM, 1) == 0x180 + n and local(rig, n, O.TPDO_COMM, 2) == 1
        assert [local(rig, n, O.RPDO_MAP, k) for k in range(4)] == [3, 0x60400010, 0x607A0020, 0x60600008]
        assert [local(rig, n, O.TPDO_MAP, k) for k in range(4)] == [3, 0x60410010, 0x60640020, 0x60610008]
        assert local(rig, n, O.RPDO_COMM + 1, 1) & O.PDO_INVALID and local(rig, n, O.TPDO_COMM + 1, 1) & O.PDO_INVALID
        assert local(rig, n, O.PRODUCER_HEARTBEAT) == 50
        assert local(rig, n, O.CONSUMER_HEARTBEAT, 1) == (1 << 16) | 500        # the master, node 1
        upper = DEFAULT_UPPER[j] * CPR
        assert local(rig, n, O.SOFTWARE_POSITION_LIMIT, 1) == math.ceil(-upper)
        assert local(rig, n, O.SOFTWARE_POSITION_LIMIT, 2) == math.floor(upper)


def test_one_cycle_on_the_wire(rig):
    q = np.array([0.1, -0.2, 0.3])
    rig.robot.point_move(q, speed=1.0)
    rig.heard()
    q2 = q + np.array([0.01, -0.02, 0.0])
    rig.robot.move_to(q2, 0.05)
    frames = [f for f in rig.heard() if f[0] & 0x780 != 0x580 and f[0] & 0x780 != 0x600]   # 0x60C2 by SDO
    rpdo = {i - 0x200: struct.unpack("<HiB", d) for i, d in frames if 0x200 < i < 0x280}
    tpdo = {i - 0x180: struct.unpack("<HiB", d) for i, d in frames if 0x180 < i < 0x200}
    assert [f for f in frames if f[0] == 0x80] == [(0x80, b"")]
    assert len(frames) == 1 + 2 * len(rig.node_ids)
    for j, n in enumerate(rig.node_ids):
        assert rpdo[n] == (0x000F, round(q2[j] * CPR), 8)                 # enable operation, target, CSP
        sw, pos, mode = tpdo[n]
        assert sw & 0x6F == 0x27 and mode == 8 and abs(pos - round(q[j] * CPR)) <= 1
    assert local(rig, 2, O.INTERPOLATION_PERIOD, 1) == 50 and local(rig, 2, O.INTERPOLATION_PERIOD, 2) == -3


def test_csp_streaming_tracks_a_trajectory_in_0_1_s_steps():
    with Rig(node_ids=range(2, 9)) as rig:
        robot, T, steps = rig.robot, 0.1, 12
        q0 = robot.feedback_positions()
        amplitude = np.linspace(0.02, 0.14, 7)      # peak velocity 2π·0.14/1.2 s ≈ 0.73 rad/s < 1.05
        samples = [q0 + amplitude * np.sin(2 * np.pi * (k + 1) / steps) for k in range(steps)]
        t0 = time.monotonic()
        for k, q in enumerate(samples):
            time.sleep(max(0.0, t0 + k * T - time.monotonic()))
            robot.move_to(q, T)
        robot.wait()
        for j, n in enumerate(rig.node_ids):
            segments = list(rig.emu.drive(n).segments)[-steps:]
            assert [s[2] for s in segments] == [round(q[j] * CPR) for q in samples]      # the targets sent
            for _, start, target, period, v in segments:                                  # each one reached
                assert period == pytest.approx(T) and start + v * period == pytest.approx(target, abs=1e-6)
        np.testing.assert_allclose(rig.emu.positions(), samples[-1], atol=1e-6)
        np.testing.assert_allclose(robot.joint_positions(), samples[-1], atol=1e-6)
        assert robot.halted is None and robot.faults == []


def test_point_move_in_profile_position_then_back_to_csp(rig):
    q = np.array([0.3, -0.2, 0.1])
    rig.robot.point_move(q, speed=0.8)
    np.testing.assert_allclose(rig.emu.positions(), q, atol=1e-6)
    assert all(local(rig, n, O.MODES_DISPLAY) == 8 for n in rig.node_ids)
    velocity = 0.8 * math.radians(60.0) * CPR
    assert local(rig, 3, O.PROFILE_VELOCITY) == round(velocity)
    rig.robot.move_to(q + 0.01, 0.1)
    rig.robot.wait()
    np.testing.assert_allclose(rig.emu.positions(), q + 0.01, atol=1e-6)


def test_set_velocities_in_profile_velocity(rig):
    before = rig.emu.positions()
    rig.robot.set_velocities([0.2, -0.1, 0.0])
    assert all(local(rig, n, O.MODES_DISPLAY) == 3 for n in rig.node_ids)
    time.sleep(0.1)
    moved = rig.emu.positions() - before
    assert moved[0] > 0.01 and moved[1] < -0.005 and moved[2] == 0.0
    q = rig.robot.feedback_positions()
    rig.robot.set_velocities([0.0, 0.0, 0.0])
    rig.robot.move_to(rig.robot.step_start(), 0.1)          # back to CSP, standing
    assert all(local(rig, n, O.MODES_DISPLAY) == 8 for n in rig.node_ids)
    assert np.all(np.abs(rig.robot.feedback_positions() - q) < 0.05)


def test_limits_are_checked_before_anything_is_sent(rig):
    robot = rig.robot
    q = robot.feedback_positions()
    rig.heard()
    with pytest.raises(LimitViolation, match="joint 1: position"):
        robot.move_to(q + [3.0, 0, 0], 10.0)
    with pytest.raises(LimitViolation, match="joint 2: step velocity"):
        robot.move_to(q + [0, 0.2, 0], 0.1)                  # 2 rad/s > 60°/s
    with pytest.raises(LimitViolation, match="joint 3: step acceleration"):
        robot.move_to(q + [0, 0, 0.1], 0.1)                  # 1 rad/s from rest in 0.1 s: 10 rad/s² fine
        robot.move_to(q + [0, 0, 0.1], 0.01)                 # then stop in 10 ms: 100 rad/s² > 20.9
    with pytest.raises(LimitViolation, match="position"):
        robot.point_move(q + [0, -3.0, 0])
    frames = rig.heard()
    assert len([f for f in frames if f[0] == 0x80]) == 1    # only the one valid step went out
    assert robot.halted is None


def test_halt_quick_stops_every_node_until_reset(rig):
    rig.robot.halt()
    assert_all_stopped(rig)
    with pytest.raises(RobotHalted, match="halt"):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    assert_recovers(rig)


def test_home_moves_every_drive_to_its_index(rig):
    rig.robot.point_move([0.05, 0.03, -0.03])
    rig.robot.home()
    np.testing.assert_allclose(rig.emu.positions(), 0.0, atol=1e-9)
    np.testing.assert_allclose(rig.robot.feedback_positions(), 0.0, atol=1e-9)


def test_unreferenced_drives_refused_unless_home():
    emu_kw = {"initial_positions": [0.05, -0.03, 0.02], "referenced": False}
    with pytest.raises(NodeError, match="node 2: is not referenced.*home=True"):
        Rig(emu_kw=emu_kw)
    with Rig(emu_kw=emu_kw, home=True) as rig:
        np.testing.assert_allclose(rig.emu.positions(), 0.0, atol=1e-9)     # at the index marks
        np.testing.assert_allclose(rig.robot.feedback_positions(), 0.0, atol=1e-9)
        assert all(rig.emu.drive(n).referenced for n in rig.node_ids)


# ---------------------------------------------------------------- faults
def test_emcy_quick_stops_every_node(rig):
    rig.emu.inject_emcy(3, 0x2310)
    until(lambda: rig.robot.halted is not None, "latch")
    assert_all_stopped(rig, faulted=(3,))
    fault = rig.robot.faults[0]
    assert isinstance(fault, DriveFault) and fault.node == 3 and fault.emcy_code == 0x2310
    assert "node 3" in str(fault) and "0x2310 continuous over-current" in str(fault) and "current" in str(fault)
    with pytest.raises(RobotHalted, match="0x2310"):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    assert_recovers(rig)


def test_statusword_fault_without_emcy(rig, monkeypatch):
    drive = rig.emu.drive(4)
    monkeypatch.setattr(drive.node.emcy, "send", lambda *a, **k: None)      # the EMCY is lost
    drive.fault(0x4310)
    with pytest.raises(DriveFault) as info:
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    assert info.value.node == 4 and info.value.error_code == 0x4310 and "FAULT" in info.value.flags
    assert "0x4310 excess temperature, drive" in str(info.value)
    assert_all_stopped(rig, faulted=(4,))
    monkeypatch.undo()
    assert_recovers(rig)


def test_following_error_quick_stops_every_node(rig):
    rig.emu.inject_following_error(2)
    q = rig.robot.feedback_positions()
    with pytest.raises((RobotHalted, DriveFault)):
        for _ in range(40):
            q = q + [0.05, 0.0, 0.0]
            rig.robot.move_to(q, 0.1)
            time.sleep(0.1)
    until(lambda: rig.robot.halted is not None, "latch")
    assert_all_stopped(rig, faulted=(2,))
    assert any(isinstance(f, DriveFault) and f.node == 2 and "0x8611 following error" in str(f)
               for f in rig.robot.faults)
    assert_recovers(rig)


def test_heartbeat_loss_quick_stops_every_node():
    with Rig(heartbeat_timeout=0.3) as rig:
        _heartbeat_loss(rig)


def _heartbeat_loss(rig):
    rig.emu.stop_heartbeat(4)
    until(lambda: rig.robot.halted is not None, "latch")
    assert isinstance(rig.robot.faults[0], HeartbeatLost) and rig.robot.faults[0].node == 4
    assert_all_stopped(rig)
    with pytest.raises(RobotHalted, match="node 4: no heartbeat"):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    with pytest.raises(HeartbeatLost, match="node 4"):
        rig.robot.reset()                                     # still silent: the reset fails
    rig.emu.restore_heartbeat(4)
    assert_recovers(rig)


def test_sdo_abort_quick_stops_every_node(rig):
    rig.emu.inject_sdo_abort(3, index=O.POSITION_ACTUAL, code=0x06060000)
    with pytest.raises(SdoAbort) as info:
        rig.robot.joint_positions()
    assert info.value.node == 3 and info.value.index == O.POSITION_ACTUAL and info.value.abort_code == 0x06060000
    assert "node 3" in str(info.value) and "hardware error" in str(info.value)
    assert_all_stopped(rig)
    with pytest.raises(RobotHalted):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    assert_recovers(rig)


def test_error_frame_is_a_bus_error(rig):
    rig.listener.send(can.Message(arbitration_id=0, is_error_frame=True, data=b"\x00" * 8))
    until(lambda: rig.robot.halted is not None, "latch")
    assert isinstance(rig.robot.faults[0], BusError)
    assert_all_stopped(rig)
    assert_recovers(rig)


def test_refused_send_is_a_bus_error(rig, monkeypatch):
    def refuse(*args, **kwargs):
        raise can.CanOperationError("transmit buffer full")
    monkeypatch.setattr(rig.robot.network.bus, "send", refuse)
    with pytest.raises(BusError, match="transmit buffer full"):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    assert rig.robot.halted is not None
    monkeypatch.undo()
    with pytest.raises(RobotHalted):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    assert_recovers(rig)


class _WatchedLock:
    """The chain's lock, telling when a thread other than its holder starts waiting for it."""

    def __init__(self, lock):
        self.lock, self.waiting = lock, threading.Event()

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            self.waiting.set()
        return self.lock.__enter__()

    def __exit__(self, *exc):
        return self.lock.__exit__(*exc)


def test_a_quick_stop_requested_before_a_reset_is_not_sent_after_it(rig):
    """A background fault asks the monitor for a quick stop; the monitor waits for the lock while a reset
    holds it.  The reset clears the request: the chain it enabled must not be quick-stopped afterwards."""
    robot = rig.robot
    watched = robot._lock = _WatchedLock(robot._lock)
    with watched.lock:
        robot._background_fault(BusError("cannot send the master heartbeat: transmit buffer full"))
        assert watched.waiting.wait(10), "the monitor did not ask for the lock"
        robot.reset()
    assert_recovers(rig)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")   # the receive thread dies
def test_failing_receive_thread_is_a_bus_error(rig, monkeypatch):
    def broken(timeout=None):
        raise can.CanOperationError("interface gone")
    monkeypatch.setattr(rig.robot.network.bus, "recv", broken)
    until(lambda: rig.robot.halted is not None, "latch")
    assert isinstance(rig.robot.faults[0], BusError) and "interface gone" in str(rig.robot.faults[0])
    assert_all_stopped(rig)                                  # the quick stop still went out


def test_missing_tpdo_is_a_communication_timeout(rig, monkeypatch):
    monkeypatch.setattr(rig.emu.drive(3), "on_sync", lambda now: None)   # node 3 ignores SYNC
    with pytest.raises(CommunicationTimeout, match="no TPDO from node.s. 3 within"):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    states = rig.states()
    assert states[2] is State.QUICK_STOP_ACTIVE and states[4] is State.QUICK_STOP_ACTIVE
    with pytest.raises(RobotHalted, match="no TPDO"):
        rig.robot.move_to(rig.robot.feedback_positions(), 0.1)
    monkeypatch.undo()
    assert_recovers(rig)


# ---------------------------------------------------------------- another EDS, bad configuration
def foreign_eds(path, **changes):
    """The built-in EDS with other defaults: {section: value}."""
    eds = configparser.RawConfigParser()
    eds.optionxform = str
    eds.read(O.EDS_FILE)
    for section, value in changes.items():
        eds.set(section, "DefaultValue", str(value))
    with open(path, "w") as f:
        eds.write(f)
    return path


MILLIDEGREES = {   # 360 000 increments per turn through a 1:1 gear; limits in millidegrees
    "608Fsub1": 360000, "6091sub1": 1, "607Dsub1": -170000, "607Dsub2": 170000, "607F": 90000, "6081": 30000,
    "6083": 180000, "6084": 180000, "6085": 720000, "60C5": 1200000, "60C6": 1200000, "6065": 2000, "6067": 10,
    "6099sub1": 20000, "609A": 180000, "1018sub1": "0x00001234", "1018sub2": "0x00000042",
    # other PDO defaults: RPDO1 controlword + mode, TPDO1 event-driven, TPDO2 valid on every SYNC
    "1600sub0": 2, "1600sub2": "0x60600008", "1800sub2": 254, "1801sub1": "$NODEID+0x00000280",
    "1801sub2": 1, "1A01sub1": "0x60640020",
}


def test_drives_with_an_eds_the_driver_has_not_seen(tmp_path):
    path = foreign_eds(tmp_path / "other.eds", **MILLIDEGREES)
    with Rig(emu_kw={"eds": str(path), "initial_positions": np.radians([10.0, -20.0, 30.0])}) as rig:
        robot = rig.robot
        np.testing.assert_allclose(robot.units.counts_per_radian, 360000 / (2 * math.pi))
        np.testing.assert_allclose(robot.feedback_positions(), np.radians([10.0, -20.0, 30.0]), atol=1e-5)
        assert robot.describe()["nodes"][0]["vendor_id"] == 0x1234
        assert all(local(rig, n, O.TPDO_COMM + 1, 1) & O.PDO_INVALID for n in rig.node_ids)   # TPDO2 disabled
        assert local(rig, 2, O.SOFTWARE_POSITION_LIMIT, 2) == math.floor(math.degrees(DEFAULT_UPPER[0]) * 1000)
        rig.heard()
        q = np.radians([11.0, -19.0, 29.0])
        robot.move_to(q, 0.1)
        assert len([f for f in rig.heard() if 0x180 < f[0] < 0x200 or 0x280 < f[0] < 0x300]) == 3
        robot.wait()
        np.testing.assert_allclose(rig.emu.positions(), q, atol=1e-5)
        robot.point_move(np.radians([12.0, -18.0, 28.0]), speed=1.0)
        np.testing.assert_allclose(rig.emu.positions(), np.radians([12.0, -18.0, 28.0]), atol=1e-5)


def test_a_drive_of_another_profile_is_refused(tmp_path):
    path = foreign_eds(tmp_path / "io.eds", **{"1000": "0x00000191"})
    with pytest.raises(NodeError, match="node 2: device type 0x00000191 is not a CiA 402 drive"):
        Rig(emu_kw={"eds": str(path)})


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="node ids must be distinct"):
        Rig(node_ids=(2, 2))
    with pytest.raises(ValueError, match="master id 2"):
        Rig(master_id=2)
    with pytest.raises(ValueError, match="EDS file 'nope.eds' does not exist"):
        Rig(eds="nope.eds")
    with pytest.raises(TypeError, match="max_speed"):    # the servo loop scales the limits, once
        Rig(max_speed=0.5)
