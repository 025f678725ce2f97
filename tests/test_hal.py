"""HAL: backend registry, Robot context manager, typed errors (exercised with the PowerCube backend); any arm
(the xArm 6 and the Panda) on both CAN backends: open, enable, move, limits, joint counts, acceleration."""
import contextlib
import re
import uuid

import can
import numpy as np
import pytest
from fakes import until

import hal
from hal.cia402 import EmulatedCia402Chain
from hal.errors import (
    CommunicationTimeout,
    JointCountMismatch,
    LimitViolation,
    ModuleError,
    ProtocolError,
    RobotError,
    UnknownBackend,
)
from hal.powercube import EmulatedChain, PowerCubeChain
from rigmodel.kinematics import JointLimits


def test_unknown_backend_is_a_clear_value_error():
    with pytest.raises(UnknownBackend, match="unknown robot backend 'nope'; known: cia402, powercube, sim"):
        hal.open_robot("nope")
    assert issubclass(UnknownBackend, ValueError)


def test_error_hierarchy_and_messages():
    for cls in (CommunicationTimeout, ModuleError, LimitViolation, ProtocolError, UnknownBackend):
        assert issubclass(cls, RobotError)
    err = ModuleError(3, ("ERROR", "TOW_ERROR"), "fault reported")
    assert err.module == 3 and err.flags == ("ERROR", "TOW_ERROR") and "module 3" in str(err) and "TOW_ERROR" in str(err)
    lim = LimitViolation(2, 1.5, -1.0, 1.0)
    assert (lim.joint, lim.what) == (2, "position") and "joint 2" in str(lim)


def test_open_robot_powercube_discovers_and_closes_on_exit():
    channel = "hal-test-registry"
    with EmulatedChain({"interface": "virtual", "channel": channel}, [1, 2, 3],
                       limits=JointLimits(np.full(3, -1.0), np.full(3, 1.0), np.full(3, 1.0))):
        with hal.open_robot("powercube", interface="virtual", channel=channel, timeout=0.05) as robot:
            assert isinstance(robot, hal.Robot) and isinstance(robot, PowerCubeChain)
            assert robot.module_ids == [1, 2, 3]
            robot.move_to([0.01, 0.0, -0.01], 0.02)
            assert robot.wait()
            np.testing.assert_allclose(robot.joint_positions(), [0.01, 0.0, -0.01], atol=1e-7)
            bus = robot.bus
        with pytest.raises(can.CanOperationError):               # the chain owned and shut down its bus
            bus.send(can.Message(arbitration_id=0x100, data=b"\x07", is_extended_id=False))


def test_robot_context_manager_closes_on_error():
    closed = []

    class Probe(hal.Robot):
        limits = JointLimits()
        joint_positions = lambda self: np.zeros(7)  # noqa: E731
        joint_velocities = _set_velocities = _halt = _reset = _home = state = lambda self, *a: None

        def _move_to(self, q, duration):
            raise AssertionError("the base refuses the target before the backend sees it")

        def close(self):
            closed.append(True)

    with pytest.raises(LimitViolation):
        with Probe() as robot:
            robot.move_to(np.full(7, 9.0), 100.0)
    assert closed == [True]


# ------------------------------------------------------------------ any arm: xArm 6 and Panda on both CAN backends
CIA402_FAST = {"sdo_timeout": 0.5, "pdo_timeout": 0.5, "heartbeat_period": 0.05, "heartbeat_timeout": 0.5}
#: The named joint each arm's limit tests use (0-based), and how its errors name it.
LIMIT_JOINT = {"xarm6": (3, "joint 4"), "panda": (3, "joint 4 (panda_joint4)")}


@pytest.fixture(scope="module", params=["xarm6", "panda"])
def arm(request):
    from rigmodel import load_arm
    return load_arm(request.param)


@contextlib.contextmanager
def arm_chain(backend: str, arm, enable: bool = True):
    """(emulator, robot): an emulated chain of `arm` (one module / node per joint, the model's limits, at its
    home) and the backend driving it, opened through the registry on a fresh virtual channel."""
    channel = f"hal-arm-{backend}-{uuid.uuid4().hex}"
    bus = {"interface": "virtual", "channel": channel}
    if backend == "powercube":
        emu, options = EmulatedChain(bus, arm=arm).start(), {"module_ids": range(1, arm.n + 1), "timeout": 0.05}
    else:
        emu, options = EmulatedCia402Chain(bus, arm=arm).start(), dict(CIA402_FAST)
    try:
        with hal.open_robot(backend, **bus, arm=arm, enable=enable, **options) as robot:
            yield emu, robot
    finally:
        emu.stop()


def reached(emu, q) -> bool:
    return bool(np.allclose(emu.positions(), q, rtol=0, atol=1e-5))


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_a_chain_of_the_arms_joints_opens_enables_and_moves_within_the_models_limits(backend, arm):
    with arm_chain(backend, arm, enable=False) as (emu, robot):
        assert not robot.enabled and robot.n_joints == arm.n and robot.joint_names == arm.joint_names
        lim = robot.limits                                   # the model's, rounded inwards (float32 / increments)
        assert np.all(lim.lower >= arm.limits.lower) and np.all(lim.upper <= arm.limits.upper)
        np.testing.assert_allclose(lim.lower, arm.limits.lower, rtol=0, atol=1e-6)
        np.testing.assert_allclose(lim.upper, arm.limits.upper, rtol=0, atol=1e-6)
        np.testing.assert_allclose(lim.max_velocity, arm.limits.max_velocity, rtol=1e-6)
        np.testing.assert_allclose(robot.joint_positions(), arm.home, rtol=0, atol=1e-5)   # the emulator at home
        robot.enable()
        q = arm.home + 0.02 * np.where(np.arange(arm.n) % 2 == 0, 1.0, -1.0)   # 0.2 rad/s, 2 rad/s² from rest
        robot.move_to(q, 0.1)
        robot.wait()
        until(lambda: reached(emu, q), f"the {arm.name} chain at {q}")


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_a_move_past_a_limit_is_refused_naming_the_joint_and_nothing_moves(backend, arm):
    j, label = LIMIT_JOINT[arm.name]
    with arm_chain(backend, arm) as (emu, robot):
        start = emu.positions()
        q = arm.home.copy()
        q[j] = arm.limits.upper[j] + 0.01
        with pytest.raises(LimitViolation, match=re.escape(f"{label}: position")) as refused:
            robot.move_to(q, 100.0)
        assert (refused.value.joint, refused.value.name) == (j + 1, arm.joint_names[j])
        q[j] = arm.home[j] + 0.5                                              # 5 rad/s, past every velocity limit
        with pytest.raises(LimitViolation, match=re.escape(f"{label}: step velocity")):
            robot.move_to(q, 0.1)
        np.testing.assert_allclose(emu.positions(), start, rtol=0, atol=1e-6)   # 1 µrad: a drive's increment


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_a_chain_of_another_length_than_the_model_is_refused_naming_both_counts(backend, arm):
    word, first = ("modules", 1) if backend == "powercube" else ("nodes", 2)
    ids = list(range(first, first + arm.n - 1))
    with pytest.raises(JointCountMismatch, match=f"^{backend}: {arm.n - 1} {word}, the arm model '{arm.name}' "
                                                 f"has {arm.n} joints$") as refused:
        hal.open_robot(backend, interface="virtual", channel=f"hal-count-{uuid.uuid4().hex}",
                       **{"module_ids" if backend == "powercube" else "node_ids": ids}, arm=arm)
    assert (refused.value.found, refused.value.expected) == (arm.n - 1, arm.n)
    emulator = EmulatedChain if backend == "powercube" else EmulatedCia402Chain
    with pytest.raises(JointCountMismatch, match=f"^emulator: {arm.n + 1} {word}, the arm model"):
        emulator({"interface": "virtual", "channel": "hal-count-emu"}, range(first, first + arm.n + 1), arm=arm)


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_the_panda_s_acceleration_limit_holds_between_the_steps_of_a_stream(backend):
    """Panda joint 2: 7.5 rad/s².  From rest, 0.1 rad in 0.1 s implies 10 rad/s²: refused.  A stream of 0.25 s
    steps, as each backend takes one (the PowerCube queues the next step behind the running one; CiA 402 drives
    take one per period: `wait()` for its end), each sent within the 0.125 s after its predecessor's end that it
    follows it in: 1.5 rad/s from rest (6 rad/s²) is sent, its continuation at the same velocity too, but
    reversing to −1.5 rad/s from where the next step starts (12 rad/s²) is not."""
    from rigmodel import load_arm
    panda = load_arm("panda")
    with arm_chain(backend, panda) as (emu, robot):
        np.testing.assert_allclose(robot.limits.max_acceleration, panda.limits.max_acceleration, rtol=1e-6)
        np.testing.assert_allclose(robot.max_acceleration, panda.limits.max_acceleration, rtol=1e-6)
        joint2 = np.eye(panda.n)[1]
        with pytest.raises(LimitViolation, match=re.escape("joint 2 (panda_joint2): step acceleration 10")):
            robot.move_to(panda.home + 0.1 * joint2, 0.1)
        step, period = 0.375 * joint2, (robot.wait if backend == "cia402" else lambda: None)
        robot.move_to(panda.home + step, 0.25)
        period()
        robot.move_to(panda.home + 2 * step, 0.25)
        period()
        with pytest.raises(LimitViolation, match=re.escape("joint 2 (panda_joint2): step acceleration -12")):
            robot.move_to(robot.step_start() - step, 0.25)
        robot.wait()
        until(lambda: reached(emu, panda.home + 2 * step), "the Panda at the end of the stream")
