"""HAL: backend registry, Robot context manager, typed errors (exercised with the PowerCube backend)."""
import can
import numpy as np
import pytest

import hal
from hal.errors import CommunicationTimeout, LimitViolation, ModuleError, ProtocolError, RobotError, UnknownBackend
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
