"""The servo pipeline: one iteration against independent kinematics, lost targets, and the closed
loop converging from seeded random starts in the simulator and through the virtual CAN bus."""
import math

import numpy as np
import pytest

from hal.powercube.driver import open_powercube
from hal.powercube.emulator import EmulatedChain
from hal.sim import SimRobot, SimScene
from rigmodel.camera import CameraIntrinsics
from vservo.commands.servo import SCENARIOS, SceneCamera, converged, pose_errors, random_start
from vservo.critic import FuzzyCritic
from rigmodel.frames import DEFAULT_HAND_EYE, se3_exp
from rigmodel.kinematics import HOME, PowerCube
from vservo.pipeline import DEFAULT_SETTINGS, STAGES, ServoLoop, ServoPipeline, build_pipeline
from vservo.resolver import CriticResolver

SMALL = CameraIntrinsics(fx=125.0, fy=125.0, cx=79.5, cy=59.5, width=160, height=120)
ARM = PowerCube()


@pytest.fixture(scope="module")
def scene():
    with SimScene(SMALL) as s:
        yield s


@pytest.fixture(scope="module")
def desired(scene):
    T_d = scene.camera_pose_above_target(0.10)
    scene.set_configuration(scene.configuration_for_camera_pose(T_d))
    cam = SceneCamera(scene, SCENARIOS["clean"])
    return T_d, cam.grab()


def riccati_resolver(task="pose"):
    """The Riccati-initialised critic of the task (independent of the shipped, trained files)."""
    jac = ARM.jacobian(HOME) if task == "pose" else ARM.position_jacobian(HOME)[1]
    return CriticResolver(FuzzyCritic.from_riccati(jac))


def make_pipeline(desired_image, **settings):
    pipe = build_pipeline({"resolver": "pinv", **settings}, SMALL, 0.10, desired_image=desired_image)
    pipe.resolver = riccati_resolver(pipe.task)
    return pipe


@pytest.mark.parametrize("task", ["pose", "position"])
def test_step_is_the_flange_motion_of_the_camera_twist(scene, desired, task):
    """e[:3] = displacement of the flange origin when the camera moves by exp(v_c·dt) (first order);
    pose task: e[3:] = the base-frame rotation (no tilt correction at the first step, which sets the
    reference); position task: e[3] = the roll about the flange z axis; dq = q_target − q."""
    T_d, image = desired
    pipe = make_pipeline(image, task=task)
    q0 = random_start(scene, T_d, np.random.default_rng(3))
    rec = pipe.step(SceneCamera(scene, SCENARIOS["clean"]).grab(), q0)
    assert rec.valid and np.any(rec.v_c)
    h = 1e-6
    T_bf = ARM.fk(q0)
    T_moved = T_bf @ DEFAULT_HAND_EYE @ se3_exp(rec.v_c * h) @ np.linalg.inv(DEFAULT_HAND_EYE)
    np.testing.assert_allclose(rec.twist_base[:3], (T_moved[:3, 3] - T_bf[:3, 3]) / h, atol=1e-6)
    np.testing.assert_allclose(rec.step[:3], rec.twist_base[:3] * pipe.dt, atol=1e-15)
    if task == "pose":
        np.testing.assert_allclose(rec.step[3:], rec.twist_base[3:] * pipe.dt, atol=1e-15)
    else:
        np.testing.assert_allclose(rec.step[3], (T_bf[:3, 2] @ rec.twist_base[3:]) * pipe.dt, atol=1e-15)
    np.testing.assert_array_equal(rec.q_target, q0 + rec.dq)
    assert set(rec.timings) == {"features", "control", "resolver"}


def test_lost_target_gives_zero_velocity_and_no_motion(desired):
    pipe = make_pipeline(desired[1])
    rec = pipe.step(np.full((SMALL.height, SMALL.width), 255, np.uint8), HOME)
    assert not rec.valid and "target lost" in rec.reason
    assert not rec.v_c.any() and not rec.dq.any() and np.isnan(rec.error).all()


def test_without_q_only_the_camera_twist(desired):
    rec = make_pipeline(desired[1]).step(desired[1])
    assert rec.valid and rec.dq is None and rec.twist_base is None
    np.testing.assert_allclose(rec.error, 0.0, atol=1e-12)


def test_build_pipeline_refuses_unknown_settings(desired):
    with pytest.raises(ValueError, match="unknown field.*gian"):
        build_pipeline({"gian": 1.0}, SMALL, 0.1, desired_image=desired[1])
    with pytest.raises(ValueError, match="desired image"):
        build_pipeline({}, SMALL, 0.1, desired_image=np.zeros((120, 160), np.uint8))
    assert set(DEFAULT_SETTINGS) >= {"gain", "dt", "resolver"}


def _servo(pipe, loop, T_d, scene, max_iter=60):
    for rec in loop.run(max_iter):
        if converged(rec, pipe.law.desired.a, SMALL):
            return rec.index + 1, pose_errors(scene.camera_pose(), T_d)
    pytest.fail(f"no convergence in {max_iter} iterations (last error {rec.error})")


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_closed_loop_converges_to_the_desired_pose(scene, desired, seed):
    """Pose task: the features converge and the camera ends within 1 mm and 0.5° of the desired pose."""
    T_d, image = desired
    pipe = make_pipeline(image)
    random_start(scene, T_d, np.random.default_rng(seed))  # places the arm
    start_pos, _, _ = pose_errors(scene.camera_pose(), T_d)
    loop = ServoLoop(pipe, robot=SimRobot(scene, kinematic=True), frames=SceneCamera(scene, SCENARIOS["clean"]))
    n, (pos, rot, tilt) = _servo(pipe, loop, T_d, scene)
    assert n < 60 and start_pos > 10.0
    assert pos < 1.0 and rot < 0.5


def test_position_task_lets_the_tilt_drift(scene, desired):
    """The paper's 3-D task + tool roll: features converge, the uncommanded tilt stays (few mm, few °)."""
    T_d, image = desired
    pipe = make_pipeline(image, task="position")
    random_start(scene, T_d, np.random.default_rng(2))
    loop = ServoLoop(pipe, robot=SimRobot(scene, kinematic=True), frames=SceneCamera(scene, SCENARIOS["clean"]))
    n, (pos, rot, tilt) = _servo(pipe, loop, T_d, scene)
    assert rot > 0.5 and abs(tilt - rot) < 0.1


def test_loop_records_every_stage_and_holds_still_when_lost(scene, desired):
    T_d, image = desired
    scene.set_configuration(random_start(scene, T_d, np.random.default_rng(4)))
    robot = SimRobot(scene, kinematic=True)
    cam = SceneCamera(scene, SCENARIOS["dropout"])
    seen = []
    loop = ServoLoop(make_pipeline(image), robot=robot, frames=cam, on_iteration=lambda r, im: seen.append(im.shape))
    recs = list(loop.run(8))
    cam.restart()  # put the target back for the other tests
    assert [r.index for r in recs] == list(range(8)) and seen == [(120, 160)] * 8
    assert all(set(r.timings) == set(STAGES) for r in recs)
    assert [r.valid for r in recs] == [True] * 5 + [False] * 3
    np.testing.assert_array_equal(recs[-1].q, recs[-2].q)  # no motion while the target is lost


def test_offline_loop_ends_with_its_frames(desired):
    pipe = make_pipeline(desired[1])
    recs = list(ServoLoop(pipe, frames=[desired[1]] * 3, joints=[HOME] * 3).run())
    assert len(recs) == 3 and all(r.dq is not None and not r.dq.any() for r in recs)


def test_closed_loop_through_the_virtual_can_bus(scene, desired):
    """The same loop, the arm being the PowerCube driver talking to the emulated chain;
    the emulator's joint angles place the simulated camera."""
    T_d, image = desired
    pipe = make_pipeline(image)
    q0 = random_start(scene, T_d, np.random.default_rng(1))
    channel = "test-pipeline-can"
    with EmulatedChain({"interface": "virtual", "channel": channel}, range(1, 8), initial_positions=q0,
                       poll_interval=0.005) as emu:
        with open_powercube("virtual", channel=channel, module_ids=list(range(1, 8))) as chain:
            cam = SceneCamera(scene, SCENARIOS["clean"], configuration=emu.positions)
            loop = ServoLoop(pipe, robot=chain, frames=cam, move_duration=0.005)
            n, (pos, rot, tilt) = _servo(pipe, loop, T_d, scene)
            np.testing.assert_allclose(emu.positions(), chain.joint_positions(), atol=1e-6)
    assert n < 40 and pos < 10.0 and math.isfinite(rot)


def test_pipeline_rejects_a_bad_period(desired):
    pipe = make_pipeline(desired[1])
    with pytest.raises(ValueError, match="dt"):
        ServoPipeline(pipe.law, SMALL, pipe.resolver, dt=0.0)
    with pytest.raises(ValueError, match="robot or a frame source"):
        ServoLoop(pipe)


def test_alpha_is_tracked_across_the_axis_wrap():
    """A target turning through 90° (α defined mod π): the recorded α keeps increasing and the
    α error stays continuous, so v_c does not flip."""
    from vservo.synthetic import facing_pose, render_target
    intr = CameraIntrinsics.from_fov(320, 240, 60.0)
    desired = render_target(intr, facing_pose(0.10, yaw=math.radians(80)))
    pipe = build_pipeline({}, intr, 0.10, desired_image=desired)
    yaws = np.radians(np.arange(80.0, 101.0, 4.0))
    frames = [render_target(intr, facing_pose(0.10, yaw=y)) for y in yaws]
    recs = list(ServoLoop(pipe, frames=frames).run())
    alpha = np.array([r.features.alpha for r in recs])
    assert np.all(np.diff(alpha) > 0) and alpha[-1] > math.pi / 2
    np.testing.assert_allclose(np.unwrap(alpha, period=math.pi), alpha)
    e_alpha = np.array([r.error[3] for r in recs])
    assert np.all(np.diff(e_alpha) > 0) and abs(e_alpha[-1] - math.radians(20)) < math.radians(1)
