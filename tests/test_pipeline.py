"""The servo pipeline: one iteration against independent kinematics, lost targets, α tracking, the
feature sets (tilt hold for the paper's only, the position task refused for the 6-DOF ones), the
records and their convergence, the recorded-settings default, and the run figure."""
import math

import numpy as np
import pytest

from hal.sim import SimCamera, SimScene
from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials, StartDistribution
from rigmodel import load_arm
from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import DEFAULT_HAND_EYE, adjoint, se3_exp
from rigmodel.kinematics import HOME
from vservo.loop.pipeline import ServoPipeline, build_pipeline, recorded_settings
from vservo.resolution.critic import FuzzyCritic
from vservo.resolution.resolver import CriticResolver
from vservo.settings import DEFAULTS, ServoSettings

SMALL = CameraIntrinsics(fx=125.0, fy=125.0, cx=79.5, cy=59.5, width=160, height=120)
ARM = load_arm("powercube")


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
    pipe = make_pipeline(image, task=task, features="paper" if task == "position" else "moments")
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


@pytest.mark.parametrize("name", ["xarm6", "panda"])
def test_step_on_another_arm_is_its_pinv_of_the_flange_motion(name):
    """--robot: the step is resolved at the arm's n joints from its own fk and mount (base twist ×
    dt), dq = J(q)⁺ e on its 6×n Jacobian (numpy, no clamp for this small step); q of the PowerCube's
    7 refused for the xArm's 6."""
    arm = load_arm(name)
    with SimScene(SMALL, arm=arm) as scene:
        trials = SimTrials(scene, ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"]), seed=3)
        pipe = build_pipeline({"resolver": "pinv", "robot": name}, SMALL, 0.10, desired_image=trials.desired_image().image)
        q0 = trials.draw_start()
        image = trials.camera.grab().image
    rec = pipe.step(image, q0)
    assert pipe.arm.name == name and rec.valid and rec.dq.shape == (arm.n,)
    T_bf = arm.fk(q0)
    V = np.concatenate([T_bf[:3, :3] @ v for v in np.split(adjoint(arm.hand_eye) @ rec.v_c, 2)])
    np.testing.assert_allclose(rec.step, V * pipe.dt, atol=1e-15)
    np.testing.assert_allclose(rec.dq, np.linalg.pinv(arm.jacobian(q0)) @ rec.step, atol=1e-9)
    if arm.n != 7:
        with pytest.raises(ValueError, match=f"must have {arm.n} entries"):
            pipe.step(image, np.zeros(7))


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


def test_pipeline_rejects_a_bad_period(desired):
    pipe = make_pipeline(desired[1])
    with pytest.raises(ValueError, match="dt"):
        ServoPipeline(pipe.law, SMALL, pipe.resolver, dt=0.0)


def test_alpha_is_tracked_across_the_axis_wrap():
    """A target turning through 90° (α defined mod π): the recorded α keeps increasing and the
    α error stays continuous, so v_c does not flip."""
    from vservo.vision.synthetic import facing_pose, render_target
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


def test_feature_settings(desired):
    assert DEFAULTS.features == "moments"
    pipe = make_pipeline(desired[1])
    assert pipe.law.feature_set == "moments" and not pipe.law.tilt_hold
    assert make_pipeline(desired[1], features="paper").law.tilt_hold
    with pytest.raises(ValueError, match="features must be one of moments, paper, points"):
        build_pipeline({"features": "sift"}, SMALL, 0.1, desired_image=desired[1])
    with pytest.raises(ValueError, match="task position is the paper's 4-DOF law"):
        build_pipeline({"features": "points", "task": "position", "resolver": "pinv"}, SMALL, 0.1,
                       desired_image=desired[1])
    assert recorded_settings({"gain": 2.0}) == {"features": "paper", "gain": 2.0}
    pipe = build_pipeline(ServoSettings(resolver="pinv", features="paper", gain=2.0), SMALL, 0.1,
                          desired_image=desired[1])  # the settings object itself
    assert pipe.law.feature_set == "paper" and pipe.law.gain[0] == 2.0
    assert recorded_settings({"features": "points"})["features"] == "points"


@pytest.mark.parametrize("features", ["paper", "moments", "points"])
def test_tilt_hold_only_for_the_paper_set(trials, desired, features):
    """From a tilted start, the second step of the paper's set adds the tilt hold's rotation; the 6-DOF
    sets' steps are exactly the base twist × dt (their ω_x, ω_y come from the law)."""
    pipe = make_pipeline(desired[1], features=features)
    tilted = SimTrials(trials.scene, trials.camera, starts=StartDistribution(0.01, 5.0, 6.0), seed=7)
    q = tilted.draw_start()
    image = tilted.camera.grab().image
    pipe.step(image, q)
    rec = pipe.step(image, q + 0.01)  # a moved flange: the hold's reference is the first q
    assert rec.valid and rec.error.shape == (4,) and rec.feature_error.shape == (len(pipe.law.features.names),)
    held = not np.allclose(rec.step[3:], rec.twist_base[3:] * pipe.dt, rtol=0, atol=1e-15)
    assert held == (features == "paper")
    assert (abs(rec.v_c[3]) + abs(rec.v_c[4]) > 0) == (features != "paper")


@pytest.mark.parametrize("features", ["paper", "moments", "points"])
def test_the_desired_view_commands_exactly_nothing(desired, features):
    """s = s* to the bit at the desired image, whatever the α branch and corner matching: no motion."""
    rec = make_pipeline(desired[1], features=features).step(desired[1], HOME)
    assert rec.valid and not rec.feature_error.any() and not rec.v_c.any() and not rec.dq.any()


def test_converged_by_the_set_criterion(trials, desired):
    from vservo.loop.servo import Tolerances
    pipe = make_pipeline(desired[1])
    at_goal = pipe.step(desired[1], trials.desired_configuration)
    assert pipe.converged(at_goal, Tolerances()) and not at_goal.ambiguous
    pipe.reset()
    q = trials.draw_start()
    assert not pipe.converged(pipe.step(trials.camera.grab().image, q), Tolerances())


def test_plot_servo_run(tmp_path, trials, desired):
    from vservo.outputs.servo_plots import plot_servo_run
    pipe = make_pipeline(desired[1])
    q = trials.draw_start()
    image = trials.camera.grab().image
    records = [pipe.step(image, q), pipe.step(np.full_like(image, 255), q), pipe.step(desired[1], q)]
    path = tmp_path / "run.png"
    plot_servo_run(records, pipe.law.desired, SMALL, path, pose_errors=[[3.0, 2.0, 1.0], [2.0, 1.0, 0.5],
                                                                        [0.1, 0.05, 0.0]],
                   feature_names=pipe.law.features.names)
    assert path.stat().st_size > 10_000
    plot_servo_run(records, pipe.law.desired, SMALL, tmp_path / "twist.png")
    with pytest.raises(ValueError, match="one row"):
        plot_servo_run(records, pipe.law.desired, SMALL, path, pose_errors=[[1.0, 1.0]])


@pytest.mark.parametrize("step", [None, "plain", "steered"])
def test_the_critics_step_is_the_settings_or_its_files(desired, step):
    """settings.critic_step reaches the critic (None: the PowerCube's file, plain)."""
    pipe = build_pipeline({"critic_step": step}, SMALL, 0.10, desired_image=desired[1])
    assert pipe.resolver.step == (step or "plain")
