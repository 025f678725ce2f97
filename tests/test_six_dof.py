"""Six-DOF servoing from wide, tilted starts: a free-flying camera (apply v_c, look again) with exact
features and with rendered, extracted ones, for the moment and the point sets; and the pipeline in the
simulator servoing a tilted start away."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import invert_transform, se3_exp
from rigmodel.kinematics import rotation_exp, rotation_log
from vservo.vision import synthetic as syn
from vservo.vision.control import VisualServoLaw
from vservo.vision.features import extract_features

INTR = CameraIntrinsics(fx=250.0, fy=250.0, cx=159.5, cy=119.5, width=320, height=240)
SIZE = (0.06, 0.04)
Z = 0.10
T_DESIRED = syn.facing_pose(Z, yaw=math.pi / 2)


def _start(rng, offset, roll_deg, tilt_deg):
    """T_camera_target of the desired camera moved by ±offset per axis, rolled ±roll, tilted ≤ tilt about a
    random in-plane axis (as `hal.sim.trials`), redrawn until the target lies 5 px inside the image."""
    T_tc_d = invert_transform(T_DESIRED)
    while True:
        roll, tilt, beta = (math.radians(rng.uniform(-roll_deg, roll_deg)), math.radians(rng.uniform(0, tilt_deg)),
                            rng.uniform(0, 2 * math.pi))
        T_tc = T_tc_d.copy()
        T_tc[:3, :3] = (T_tc_d[:3, :3] @ rotation_exp(np.array([0.0, 0.0, roll]))
                        @ rotation_exp(tilt * np.array([math.cos(beta), math.sin(beta), 0.0])))
        T_tc[:3, 3] += T_tc_d[:3, :3] @ rng.uniform(-offset, offset, 3)
        T = invert_transform(T_tc)
        try:
            px = syn.target_pixels(INTR, T, SIZE)
        except ValueError:
            continue
        if px.min() >= 5 and px[:, 0].max() <= INTR.width - 6 and px[:, 1].max() <= INTR.height - 6:
            return T


def _pose_error(T):
    """(mm, deg) of the camera against the desired one."""
    a, b = invert_transform(T), invert_transform(T_DESIRED)
    return (1e3 * float(np.linalg.norm(a[:3, 3] - b[:3, 3])),
            math.degrees(float(np.linalg.norm(rotation_log(b[:3, :3].T @ a[:3, :3])))))


def _fly(law, T, measure, steps, dt=0.1):
    """Servo the free-flying camera: each step it moves by exp(v_c·dt); returns the final pose."""
    law.reset()
    for _ in range(steps):
        out = law.compute(measure(T))
        assert out.valid, out.reason
        T = invert_transform(se3_exp(out.v_c * dt)) @ T
    return T


@pytest.mark.parametrize("name, offset, roll, tilt, runs", [("moments", 0.08, 90.0, 20.0, 60),
                                                             ("points", 0.03, 45.0, 20.0, 30)])
def test_exact_features_converge_from_wide_tilted_starts(name, offset, roll, tilt, runs):
    """With exact (analytic) features and L* constant, every start reaches the desired pose, not its
    mirror: K·dt = 0.3 per step, 60 steps."""
    desired = syn.target_features(T_DESIRED, SIZE, order=4)
    law = VisualServoLaw(desired, Z, gain=3.0, max_linear=0.2, max_angular=math.pi / 4, feature_set=name)
    rng = np.random.default_rng(11)
    worst = np.zeros(2)
    for _ in range(runs):
        T = _fly(law, _start(rng, offset, roll, tilt), lambda T: syn.target_features(T, SIZE, order=4), 60)
        worst = np.maximum(worst, _pose_error(T))
    assert worst[0] < 1e-3 and worst[1] < 1e-3, worst


def test_rendered_views_converge_within_1_mm_and_half_a_degree():
    """Rendered (1/8-px anti-aliased), extracted with coverage weights, ±90° roll and 20° tilt: the
    feature set converges (its rotation criterion at 0.4°: the servo stops as soon as the errors are
    inside, so the pose is as far as the tolerance) and the camera ends within 1 mm and 0.5°."""
    desired = extract_features(syn.render_target(INTR, T_DESIRED, size=SIZE, supersample=8), INTR, order=4,
                               corners=True, weights="coverage")
    law = VisualServoLaw(desired, Z, gain=3.0, max_linear=0.2, max_angular=math.pi / 4, feature_set="moments")
    rng = np.random.default_rng(12)
    for _ in range(8):
        T = _start(rng, 0.03, 90.0, 20.0)
        law.reset()
        for k in range(80):  # noqa: B007 (k is judged after the loop)
            f = extract_features(syn.render_target(INTR, T, size=SIZE, supersample=8), INTR, order=4,
                                 corners=True, weights="coverage")
            out = law.compute(f)
            assert out.valid, out.reason
            if law.converged(out, SimpleNamespace(centroid_px=1.0, area=0.01, alpha_deg=0.4), INTR):
                break
            T = invert_transform(se3_exp(out.v_c * 0.1)) @ T
        pos, rot = _pose_error(T)
        assert k < 79 and pos < 1.0 and rot < 0.5, (k, pos, rot)


def test_pipeline_servos_a_tilted_start_away_in_the_simulator():
    """The pybullet arm, the camera at exact pixel coverage (anti-aliased: the servo's default render), pinv
    resolver, moment features: a start tilted by 10–15° ends within 1 mm and 0.5° of the desired pose, its
    tilt servoed away."""
    from hal.sim import SimCamera, SimRobot, SimScene
    from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials, StartDistribution
    from vservo.loop.pipeline import build_pipeline
    from vservo.loop.servo import Servo, ServoConfig

    class SetServo(Servo):
        def converged(self, rec):
            return self.pipeline.converged(rec, self.config.tolerances)

    with SimScene(INTR, exact_target=True) as scene:
        camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
        trials = SimTrials(scene, camera, starts=StartDistribution(0.02, 30.0, 15.0), seed=5)
        pipe = build_pipeline({"resolver": "pinv", "features": "moments"}, INTR, 0.10,
                              desired_image=trials.desired_image().image)
        q0 = trials.draw_start()
        start_tilt = trials.outcome(q0)["tilt_deg"]
        servo = SetServo(pipe, camera, SimRobot(scene, kinematic=True), ServoConfig(max_iter=60))
        trials.place(servo.robot, q0)
        result = servo.run()
        truth = trials.outcome(servo.robot.joint_positions())
    assert start_tilt > 5.0 and result.converged
    assert truth["position_error_mm"] < 1.0 and truth["rotation_error_deg"] < 0.5, truth
