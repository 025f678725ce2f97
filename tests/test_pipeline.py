"""The servo pipeline: one iteration against independent kinematics, lost targets, α tracking."""
import math

import numpy as np
import pytest

from hal.sim import SimCamera, SimScene
from hal.sim.trials import SimTrials, ScenarioCamera, SCENARIOS
from rigmodel.camera import CameraIntrinsics
from vservo.critic import FuzzyCritic
from rigmodel.frames import DEFAULT_HAND_EYE, se3_exp
from rigmodel.kinematics import HOME, PowerCube
from vservo.pipeline import DEFAULT_SETTINGS, ServoPipeline, build_pipeline
from vservo.resolver import CriticResolver

SMALL = CameraIntrinsics(fx=125.0, fy=125.0, cx=79.5, cy=59.5, width=160, height=120)
ARM = PowerCube()


@pytest.fixture(scope="module")
def scene():
    with SimScene(SMALL) as s:
        yield s


@pytest.fixture(scope="module")
def trials(scene):
    return SimTrials(scene, ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"]), seed=3)


@pytest.fixture(scope="module")
def desired(trials):
    return trials.desired_pose, trials.desired_image().image


def riccati_resolver(task="pose"):
    """The Riccati-initialised critic of the task (independent of the shipped, trained files)."""
    jac = ARM.jacobian(HOME) if task == "pose" else ARM.position_jacobian(HOME)[1]
    return CriticResolver(FuzzyCritic.from_riccati(jac))


def make_pipeline(desired_image, **settings):
    pipe = build_pipeline({"resolver": "pinv", **settings}, SMALL, 0.10, desired_image=desired_image)
    pipe.resolver = riccati_resolver(pipe.task)
    return pipe


@pytest.mark.parametrize("task", ["pose", "position"])
def test_step_is_the_flange_motion_of_the_camera_twist(trials, desired, task):
    """e[:3] = displacement of the flange origin when the camera moves by exp(v_c·dt) (first order);
    pose task: e[3:] = the base-frame rotation (no tilt correction at the first step, which sets the
    reference); position task: e[3] = the roll about the flange z axis; dq = q_target − q."""
    T_d, image = desired
    pipe = make_pipeline(image, task=task)
    q0 = trials.draw_start()
    rec = pipe.step(trials.camera.grab().image, q0)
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


def test_pipeline_rejects_a_bad_period(desired):
    pipe = make_pipeline(desired[1])
    with pytest.raises(ValueError, match="dt"):
        ServoPipeline(pipe.law, SMALL, pipe.resolver, dt=0.0)


def test_alpha_is_tracked_across_the_axis_wrap():
    """A target turning through 90° (α defined mod π): the recorded α keeps increasing and the
    α error stays continuous, so v_c does not flip."""
    from vservo.synthetic import facing_pose, render_target
    intr = CameraIntrinsics.from_fov(320, 240, 60.0)
    desired = render_target(intr, facing_pose(0.10, yaw=math.radians(80)))
    pipe = build_pipeline({}, intr, 0.10, desired_image=desired)
    yaws = np.radians(np.arange(80.0, 101.0, 4.0))
    frames = [render_target(intr, facing_pose(0.10, yaw=y)) for y in yaws]
    recs = [pipe.step(f) for f in frames]
    alpha = np.array([r.features.alpha for r in recs])
    assert np.all(np.diff(alpha) > 0) and alpha[-1] > math.pi / 2
    np.testing.assert_allclose(np.unwrap(alpha, period=math.pi), alpha)
    e_alpha = np.array([r.error[3] for r in recs])
    assert np.all(np.diff(e_alpha) > 0) and abs(e_alpha[-1] - math.radians(20)) < math.radians(1)
