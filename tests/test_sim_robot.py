"""SimRobot behind the hal.Robot interface: motion, limits, halt, lifetime, registry."""
import numpy as np
import pybullet as p
import pytest

import hal
from hal.sim import SimRobot, SimScene, open_sim
from rigmodel.kinematics import HOME


@pytest.fixture
def robot():
    with open_sim() as r:
        yield r


@pytest.fixture
def kin_robot():
    with open_sim(kinematic=True) as r:
        yield r


def test_open_robot_sim_gives_a_robot_with_a_camera():
    with hal.open_robot("sim", distractors=2) as r:
        assert isinstance(r, SimRobot) and isinstance(r, hal.Robot)
        camera = hal.open_camera("sim", robot=r)
        k = camera.intrinsics
        frame = camera.grab()
        assert frame.image.shape == (k.height, k.width, 3) and frame.image.dtype == np.uint8  # BGR
        np.testing.assert_allclose(r.joint_positions(), HOME, atol=1e-12)
        assert len(r.scene.distractor_ids) == 2


def test_context_manager_closes_the_client():
    with open_sim() as r:
        client = r.scene.client
        assert p.isConnected(physicsClientId=client)
    assert not p.isConnected(physicsClientId=client)
    r.close()  # idempotent


def test_dynamic_move_to_reaches_the_target(robot):
    q = HOME + np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.1, 0.3])
    robot.move_to(q, 1.0)
    np.testing.assert_allclose(robot.joint_positions(), q, atol=5e-4)  # tracking lag at the end of the ramp
    robot.wait()
    np.testing.assert_allclose(robot.joint_positions(), q, atol=1e-4)
    assert np.abs(robot.joint_velocities()).max() < 1e-3


def test_small_servo_steps_are_tracked(robot):
    q = robot.joint_positions()
    for _ in range(10):
        q = q + np.full(7, 0.01)
        robot.move_to(q, 1 / 30)
    np.testing.assert_allclose(robot.joint_positions(), q, atol=2e-4)


def test_kinematic_move_to_is_exact(kin_robot):
    q = HOME + np.linspace(-0.3, 0.3, 7)
    kin_robot.move_to(q, 1.0)
    np.testing.assert_array_almost_equal(kin_robot.joint_positions(), q, decimal=12)


@pytest.mark.parametrize("kinematic", [False, True])
def test_targets_past_the_limits_are_refused_before_moving(kinematic):
    with open_sim(kinematic=kinematic) as r:
        q = HOME.copy()
        q[3] = r.limits.upper[3] + 0.01
        with pytest.raises(hal.LimitViolation, match="joint 4") as info:
            r.move_to(q, 100.0)
        assert info.value.joint == 4 and info.value.what == "position"
        np.testing.assert_allclose(r.joint_positions(), HOME, atol=1e-12)


def test_too_fast_moves_are_refused(robot):
    q = HOME.copy()
    q[0] += 0.5  # 0.5 rad in 0.1 s = 5 rad/s > 60°/s
    with pytest.raises(hal.LimitViolation, match="velocity") as info:
        robot.move_to(q, 0.1)
    assert info.value.joint == 1
    with pytest.raises(hal.LimitViolation, match="joint 2"):
        robot.set_velocities([0, 2.0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(robot.joint_positions(), HOME, atol=1e-9)


def test_bad_commands_are_named(robot):
    with pytest.raises(ValueError, match="7 finite"):
        robot.move_to(np.zeros(6), 1.0)
    with pytest.raises(ValueError, match="duration"):
        robot.move_to(HOME, 0.0)


def test_velocity_mode_integrates_and_stops_at_the_limit(kin_robot):
    qd = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    kin_robot.set_velocities(qd)
    kin_robot.advance(0.5)
    np.testing.assert_allclose(kin_robot.joint_positions(), HOME + 0.5 * qd, atol=1e-9)
    kin_robot.advance(5.0)  # θ7 runs into its upper limit and stays there
    assert kin_robot.joint_positions()[6] == pytest.approx(kin_robot.limits.upper[6])
    assert kin_robot.joint_velocities()[6] == 0.0


def test_dynamic_velocity_mode_moves_at_the_commanded_rate(robot):
    qd = np.array([0.2, 0.0, -0.1, 0.0, 0.0, 0.0, 0.0])
    robot.set_velocities(qd)
    robot.advance(0.5)
    np.testing.assert_allclose(robot.joint_positions(), HOME + 0.5 * qd, atol=2e-3)


def test_halt_refuses_motion_until_reset(robot):
    robot.halt()
    assert all("halted" in s.flags for s in robot.state())
    with pytest.raises(hal.RobotHalted, match="halt\\(\\) was called"):
        robot.move_to(HOME, 1.0)
    robot.reset()
    robot.move_to(HOME, 1.0)
    assert not any(s.flags for s in robot.state())


def test_home_returns_to_home(robot):
    robot.move_to(HOME + 0.2, 1.0)
    robot.home()
    np.testing.assert_allclose(robot.joint_positions(), HOME, atol=1e-4)


def test_open_sim_on_an_existing_scene():
    scene = SimScene()
    with open_sim(scene=scene, kinematic=True) as r:
        assert r.scene is scene
    assert not scene.connected
    with SimScene() as other, pytest.raises(ValueError, match="either scene"):
        open_sim(scene=other, distractors=1)
