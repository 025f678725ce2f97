"""Cia402Chain start-up in two steps (open reads only, enable after the yes), the unscaled velocity limit, a
safe close, a drive with only the mandatory objects, the heartbeat under load, the traffic log, another
master on the bus, and use after close — against the emulated drives on python-can's virtual bus."""
import itertools
import math
import threading
import time

import can
import numpy as np
import pytest
from fakes import until
from test_cia402_driver import CPR, FAST, Rig, assert_all_stopped, foreign_eds, local

from hal.cia402 import NodeError
from hal.cia402 import od as O
from hal.cia402.driver import DEFAULT_HEARTBEAT_TIMEOUT, FALLBACK_ACCELERATION_TIME
from hal.cia402.errors import SecondMaster
from hal.cia402.statemachine import State
from hal.errors import RobotClosed, RobotError, RobotHalted
from rigmodel.kinematics import JointLimits

_channels = itertools.count()
MODEL_VELOCITY = JointLimits().max_velocity[:3]


def master_frames(frames):
    """The frames only a master sends: NMT, SYNC, RPDOs, SDO requests, the master heartbeat (node 1)."""
    return [(cob, data) for cob, data in frames
            if cob in (0x000, 0x080, 0x701) or 0x200 <= cob < 0x580 or 0x600 <= cob < 0x680]


def sdo_downloads(frames):
    """SDO requests that write (client command specifier 1: initiate download, 0: download segment)."""
    return [(cob, data) for cob, data in frames if 0x600 <= cob < 0x680 and data[0] >> 5 in (0, 1)]


class Bus(Rig):
    """Emulated drives on a fresh virtual channel and a listener that hears every frame; the driver is
    opened by the test (`open`)."""

    def __init__(self, node_ids=(2, 3, 4), **emu_kw):
        super().__init__(node_ids, emu_kw, connect=False)

    def heard(self):
        return super().heard(skip_heartbeats=False)

    def fault(self, node, code=0x2310):
        self.emu.inject_emcy(node, code)
        until(lambda: self.emu.states()[node] is State.FAULT, f"node {node} in FAULT")


# ---------------------------------------------------------------- item 1: open reads, enable after the yes
def test_open_without_enable_only_reads_and_a_no_leaves_the_fault():
    with Bus() as bus:
        bus.fault(3, 0x2310)
        bus.heard()
        robot = bus.open(enable=False)
        try:
            assert not robot.enabled
            why = robot.needs_reset()
            assert "node 3: FAULT" in why and "error code 0x2310 continuous over-current" in why
            assert "node 2" not in why and "node 4" not in why
            d = robot.describe()
            assert d["backend"] == "cia402" and d["halted"] == why
            joints = {j["id"]: j for j in d["joints"]}
            assert joints[3]["state"] == "fault" and joints[3]["flags"][0] == "FAULT"
            assert joints[2]["state"] == "disabled" and joints[2]["flags"][0] == "SWITCH_ON_DISABLED"
            assert set(joints[2]) >= {"joint", "id", "position_deg", "lower_deg", "upper_deg", "max_velocity_deg_s"}
            with pytest.raises(RobotError, match="not enabled"):
                robot.move_to(robot.feedback_positions(), 0.1)
            with pytest.raises(RobotHalted, match="node 3: FAULT"):
                robot.enable(reset=False)                           # the operator said no to a reset
        finally:
            robot.close()
        sent = master_frames(bus.heard())
        assert sent and all(0x600 <= cob < 0x680 for cob, _ in sent)     # SDO requests only …
        assert sdo_downloads(sent) == []                                  # … and every one a read
        assert bus.emu.states() == {2: State.SWITCH_ON_DISABLED, 3: State.FAULT, 4: State.SWITCH_ON_DISABLED}
        assert bus.emu.drive(3).error_code == 0x2310


def test_enable_resets_a_fault_only_when_asked():
    with Bus() as bus:
        bus.fault(3)
        with pytest.raises(RobotHalted, match="node 3: FAULT"):
            bus.open()                                              # enable=True means reset=False
        assert bus.emu.states()[3] is State.FAULT
        robot = bus.open(enable=False)
        try:
            robot.enable(reset=True)
            assert robot.enabled and robot.needs_reset() is None
            assert all(s is State.OPERATION_ENABLED for s in bus.emu.states().values())
            q = robot.feedback_positions() + 0.01
            robot.move_to(q, 0.1)
            robot.wait()
            np.testing.assert_allclose(bus.emu.positions(), q, atol=1e-6)
        finally:
            robot.close()


def test_a_quick_stopped_chain_is_named_and_not_cleared_without_reset():
    with Bus() as bus:
        robot = bus.open()
        robot.halt()
        until(lambda: all(s is State.QUICK_STOP_ACTIVE for s in bus.emu.states().values()), "quick stop")
        assert "halt() was called" in robot.needs_reset()
        robot._running = False                                 # as a fresh opening would find it
        robot._halt_reason = None
        assert "node 2: QUICK_STOP_ACTIVE" in robot.needs_reset()
        with pytest.raises(RobotHalted, match="QUICK_STOP_ACTIVE"):
            robot.enable(reset=False)
        robot.enable(reset=True)
        assert all(s is State.OPERATION_ENABLED for s in bus.emu.states().values())
        robot.close()


# ---------------------------------------------------------------- item 2: one owner of the speed fraction
def test_velocity_limit_is_the_smaller_of_model_and_0x607F_unscaled(tmp_path):
    slow = round(math.radians(30.0) * CPR)                                      # 0x607F 30°/s < model 60°/s
    path = foreign_eds(tmp_path / "slow.eds", **{"607F": slow})
    with Bus(eds=str(path)) as bus:
        robot = bus.open(eds=str(path))
        try:
            np.testing.assert_allclose(robot.limits.max_velocity, math.radians(30.0), rtol=1e-6)
        finally:
            robot.close()
        with pytest.raises(TypeError, match="max_speed"):
            bus.open(max_speed=0.5)


# ---------------------------------------------------------------- item 3: every way out is safe
def _quiet_for(bus, consumer_time, periods=4):
    """Wait until the drives' heartbeats span `periods` × `consumer_time` after now; return what was heard."""
    frames, beats, t0 = [], 0, time.monotonic()
    need = periods * consumer_time / FAST["heartbeat_period"]
    deadline = t0 + 30.0
    while beats < need:
        msg = bus.listener.recv(0.5)
        assert time.monotonic() < deadline, "the drives stopped producing heartbeats"
        if msg is not None:
            frames.append((msg.arbitration_id, bytes(msg.data)))
            beats += msg.arbitration_id == 0x700 + bus.node_ids[0]
    return frames


@pytest.mark.parametrize("how", ["after motion", "in velocity mode", "after halt", "after a fault"])
def test_close_leaves_every_drive_ready_to_switch_on_and_unfaulted(how):
    with Bus() as bus:
        robot = bus.open(heartbeat_timeout=0.2)
        q = robot.feedback_positions()
        if how == "after motion":
            robot.move_to(q + 0.004, 0.05)                     # closed mid-step
        elif how == "in velocity mode":
            robot.set_velocities([0.2, -0.1, 0.0])             # closed while moving
        elif how == "after halt":
            robot.halt()
        else:
            bus.emu.inject_emcy(4, 0x4310)
            until(lambda: robot.halted is not None, "latch")
        assert all(local(bus, n, O.CONSUMER_HEARTBEAT, 1) == (1 << 16) | 200 for n in bus.node_ids)
        robot.close()
        robot.close()                                          # idempotent
        expected = {n: State.READY_TO_SWITCH_ON for n in bus.node_ids}
        if how == "after a fault":
            expected[4] = State.FAULT                          # a fault is not reset on the way out
        until(lambda: bus.emu.states() == expected, f"drives safe (states {bus.emu.states()})")
        assert all(local(bus, n, O.CONSUMER_HEARTBEAT, 1) == 0 for n in bus.node_ids)   # as found
        assert all(bus.emu.drive(n).node.nmt.state == "PRE-OPERATIONAL" for n in bus.node_ids)
        bus.heard()
        frames = _quiet_for(bus, 0.2)                          # well over the consumer time, master silent
        assert master_frames(frames) == []
        emcy = [(cob, data) for cob, data in frames if 0x080 < cob < 0x100 and data[:2] == b"\x30\x81"]
        assert emcy == [] and bus.emu.states() == expected
        now = time.monotonic()
        assert all(bus.emu.drive(n).motion.at(now)[1] == 0.0 for n in bus.node_ids)   # standing


def test_a_chain_never_enabled_sends_nothing_on_close():
    with Bus() as bus:
        robot = bus.open(enable=False)
        bus.heard()
        robot.close()
        assert master_frames(bus.heard()) == []
        assert all(s is State.SWITCH_ON_DISABLED for s in bus.emu.states().values())


def test_a_drive_with_only_the_mandatory_objects_runs(caplog):
    with Bus(minimal=True) as bus:
        with caplog.at_level("INFO", logger="hal.cia402.driver"):
            robot = bus.open()
        try:
            assert "has no max acceleration 0x60C5" in caplog.text and "no heartbeat consumer 0x1016" in caplog.text
            np.testing.assert_allclose(robot.limits.max_velocity, MODEL_VELOCITY)               # no 0x607F
            np.testing.assert_allclose(robot.max_acceleration, MODEL_VELOCITY / FALLBACK_ACCELERATION_TIME)
            assert all(s is State.OPERATION_ENABLED for s in bus.emu.states().values())
            q = robot.feedback_positions()
            for k in range(1, 4):
                robot.move_to(q + 0.002 * k, 0.05)
            robot.wait()
            np.testing.assert_allclose(bus.emu.positions(), q + 0.006, atol=1e-6)
            robot.point_move(q + 0.05, speed=1.0)
            np.testing.assert_allclose(bus.emu.positions(), q + 0.05, atol=1e-6)
            with pytest.raises(NodeError, match="node 2: supported drive modes 0x00000081 lack homing"):
                robot.home()
            with pytest.raises(NodeError, match="no profile velocity mode"):
                robot.set_velocities([0.1, 0.0, 0.0])
            assert robot.halted is None
        finally:
            robot.close()
        until(lambda: all(s is State.READY_TO_SWITCH_ON for s in bus.emu.states().values()), "shut down")
        bus.heard()
        with pytest.raises(NodeError, match="lack homing, which home=True"):
            bus.open(home=True)
        assert sdo_downloads(master_frames(bus.heard())) == []                  # refused before any write


# ---------------------------------------------------------------- item 4: heartbeat under load, options
@pytest.mark.parametrize("bad", [math.nan, -1, 0, "2", True, 0.05, 70.0])
def test_heartbeat_timeout_is_validated(bad):
    with Bus() as bus, pytest.raises(ValueError, match="heartbeat_timeout"):
        bus.open(heartbeat_timeout=bad)


def test_default_heartbeat_timeout_is_sized_for_a_loaded_host():
    assert 1.5 <= DEFAULT_HEARTBEAT_TIMEOUT <= 2.0
    with Bus() as bus:
        robot = bus.open(heartbeat_timeout=None)
        try:
            assert all(local(bus, n, O.CONSUMER_HEARTBEAT, 1) == (1 << 16) | 2000 for n in bus.node_ids)
        finally:
            robot.close()


def test_streaming_while_a_cpu_bound_thread_keeps_the_process_busy():
    stop = threading.Event()

    def burn():
        x = 0
        while not stop.is_set():
            for k in range(10_000):
                x += k * k

    with Bus() as bus:
        robot = bus.open(heartbeat_timeout=0.5)
        burners = [threading.Thread(target=burn, daemon=True) for _ in range(2)]
        try:
            for t in burners:
                t.start()
            t_end = time.monotonic() + 4 * 0.5                     # several consumer periods
            _stream_unfaulted(bus, robot, lambda: time.monotonic() < t_end)
        finally:
            stop.set()
            for t in burners:
                t.join()
            robot.close()


def _stream_unfaulted(bus, robot, going) -> None:
    """Stream small 50 ms steps while `going()`, then: no halt, no fault, every drive enabled, no error code."""
    q, k = robot.feedback_positions(), 0
    while going():
        k += 1
        robot.move_to(q + 0.0005 * np.sin(0.2 * k), 0.05)
        robot.wait()
    assert robot.halted is None and robot.faults == []
    assert all(s is State.OPERATION_ENABLED for s in bus.emu.states().values())
    assert all(bus.emu.drive(n).error_code == 0 for n in bus.node_ids)


def _hold_interpreter(seconds):
    """Hold the interpreter lock for about `seconds` (one C call, `sum(range(n))`, linear in n, sized just
    before by a probe under the host's load of the moment), as a render or a long C computation in
    another thread can: every thread of the process, the heartbeat's too, stalls."""
    probe = 500_000
    t0 = time.perf_counter()
    sum(range(probe))
    sum(range(int(probe * seconds / (time.perf_counter() - t0))))


def test_streaming_survives_the_host_stalling_for_most_of_a_second():
    def stall_three_times():                        # a render-like load: a long stall, then the host runs
        for _ in range(3):
            _hold_interpreter(0.8)                  # longer than the old consumer time 0.5 s, well under 2 s
            time.sleep(0.5)

    with Bus() as bus:
        robot = bus.open(heartbeat_timeout=None)    # the default consumer time
        stalls = threading.Thread(target=stall_three_times, daemon=True)
        try:
            stalls.start()
            _stream_unfaulted(bus, robot, stalls.is_alive)
        finally:
            stalls.join()
            robot.close()


def test_can_log_records_the_traffic_both_ways(tmp_path):
    log = tmp_path / "bus.asc"
    with Bus() as bus:
        robot = bus.open(can_log=str(log))
        robot.move_to(robot.feedback_positions() + 0.001, 0.05)
        robot.close()
    frames = list(can.LogReader(str(log)))
    sent = {msg.arbitration_id for msg in frames if not msg.is_rx}
    received = {msg.arbitration_id for msg in frames if msg.is_rx}
    assert {0x000, 0x080, 0x202, 0x701, 0x602} <= sent         # sent (Tx): NMT, SYNC, RPDO, heartbeat, SDO
    assert {0x182, 0x582, 0x702} <= received                   # received (Rx): TPDO, SDO answer, heartbeat
    with Bus() as bus, pytest.raises(ValueError, match="suffix"):
        bus.open(can_log=str(tmp_path / "bus.txt"))


# ---------------------------------------------------------------- item 5: another master
@pytest.mark.parametrize("frame, cob_text", [
    (can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), "SYNC (COB-ID 0x080)"),
    (can.Message(arbitration_id=0x203, data=bytes(7), is_extended_id=False), "RPDO1 of node 3 (COB-ID 0x203)"),
    (can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False), "NMT command 0x01 for every node"),
])
def test_another_master_on_the_bus_halts_the_chain(frame, cob_text):
    with Bus() as bus:
        robot = bus.open()
        try:
            robot.move_to(robot.feedback_positions() + 0.001, 0.05)
            assert robot.halted is None                        # our own traffic is not foreign
            bus.listener.send(frame)
            until(lambda: robot.halted is not None, "latch")
            assert "another master on the bus" in robot.halted and cob_text in robot.halted
            assert isinstance(robot.faults[0], SecondMaster) and robot.faults[0].cob_id == frame.arbitration_id
            with pytest.raises(RobotHalted, match="another master"):
                robot.move_to(robot.feedback_positions(), 0.1)
            if frame.arbitration_id != 0x000:
                assert_all_stopped(bus)
        finally:
            robot.close()


def test_echoes_of_our_own_frames_are_not_another_master():
    with Bus() as bus:
        robot = bus.open(bus_options={"receive_own_messages": True})
        try:
            q = robot.feedback_positions()
            for k in range(1, 6):
                robot.move_to(q + 0.001 * k, 0.05)
            robot.wait()
            robot.joint_positions()
            assert robot.halted is None and robot.faults == []
        finally:
            robot.close()


def test_a_stop_raised_inside_a_send_that_went_out_leaves_its_echo_ours():
    """A SIGINT handled in the main thread once python-can has put the frame on the bus: its echo must not be
    taken for another master's frame; a send the bus refuses excuses nothing."""
    from hal.cia402.driver import _Traffic

    class OutThenStopped:
        def send(self, msg):
            raise KeyboardInterrupt  # the frame is out; the signal lands before send returns

    class Refusing:
        def send(self, msg):
            raise can.CanOperationError("bus off")

    frame = can.Message(arbitration_id=0x206, data=b"\x0f\x00", is_extended_id=False)
    network = type("Network", (), {"send_lock": threading.Lock(), "bus": OutThenStopped()})()
    traffic = _Traffic(network, None, echo=True)
    with pytest.raises(KeyboardInterrupt):
        traffic.send(frame)
    assert traffic.is_echo(frame) and not traffic.is_echo(frame)  # excused once
    network.bus = Refusing()
    with pytest.raises(can.CanOperationError):
        traffic.send(frame)
    assert not traffic.is_echo(frame)


# ---------------------------------------------------------------- item 17: timeouts, use after close
def test_wait_refuses_nonsense_timeouts():
    with Rig() as rig:
        for bad in (math.nan, -1, "x", math.inf):
            with pytest.raises(ValueError, match="wait: timeout"):
                rig.robot.wait(bad)
        assert rig.robot.wait(0.5) is True


def test_every_call_after_close_is_refused():
    with Rig() as rig:
        robot = rig.robot
        robot.close()
        calls = [robot.joint_positions, robot.joint_velocities, robot.feedback_positions, robot.state, robot.wait,
                 robot.keep_alive, robot.describe, robot.needs_reset, robot.enable, robot.halt, robot.reset,
                 robot.home, lambda: robot.move_to(np.zeros(3), 0.1), lambda: robot.set_velocities(np.zeros(3)),
                 lambda: robot.point_move(np.zeros(3))]
        for call in calls:
            with pytest.raises(RobotClosed, match="cia402: the chain is closed"):
                call()


def test_two_masters_on_one_bus_both_halt():
    with Bus() as bus:
        first, second = bus.open(), None
        try:
            # its NMT commands are foreign to the first, the first's quick stop to it; on a loaded machine the
            # second may instead find the drives already quick-stopped by the first: refused either way
            with pytest.raises(RobotError, match="another master on the bus|QUICK STOP ACTIVE: not cleared"):
                second = bus.open()
                second.move_to(second.feedback_positions(), 0.1)
            if second is not None:
                second.close()
            until(lambda: first.halted is not None, "latch")
            assert "another master on the bus: NMT command 0x82" in first.halted
            with pytest.raises(RobotHalted, match="COB-ID 0x000"):
                first.move_to(first.feedback_positions(), 0.1)
        finally:
            first.close()


def test_a_start_up_refused_midway_leaves_the_drives_safe():
    with Bus(initial_positions=[0.05, -0.03, 0.02], referenced=False) as bus:
        with pytest.raises(NodeError, match=r"node 2: is not referenced .*, nor node\(s\) 3, 4; .*home=True"):
            bus.open()                                   # enabled in homing mode, then refused
        until(lambda: all(s is State.READY_TO_SWITCH_ON for s in bus.emu.states().values()), "shut down")
        assert all(local(bus, n, O.CONSUMER_HEARTBEAT, 1) == 0 for n in bus.node_ids)
