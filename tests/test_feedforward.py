"""The feed-forward of the target's motion (`vservo.vision.control.FeedForward`), checked against the analytic
discrete loop: a free-flying camera (exact twists, `rigmodel.frames.se3_exp`) follows a target translating at
constant velocity parallel to the image (`vservo.vision.synthetic`: exact projected moments), so its image
error has a constant rate ė_t and the loop is exactly e_{k+1} = (1 − K dt) e_k + dt (ė_t − d_k)."""
import math

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import se3_exp
from rigmodel.robots import load_arm
from vservo.settings import DEFAULTS, ServoSettings, SettingsError
from vservo.vision.control import FEEDFORWARD_TAU, FeedForward, VisualServoLaw
from vservo.vision.features import Features
from vservo.vision.synthetic import facing_pose, target_features

DEPTH, V, K, DT = 0.10, 0.02, 3.0, 0.1  # m, m/s (the target along the camera's x), 1/s, s


def _features(T_base_camera, T_base_target, order: int) -> Features:
    return target_features(np.linalg.inv(T_base_camera) @ T_base_target, order=order)


def _law(feature_set: str, feedforward: bool) -> tuple[VisualServoLaw, int]:
    order = 5 if feature_set == "moments" else 3
    law = VisualServoLaw(target_features(facing_pose(DEPTH), order=order), DEPTH, gain=K, feature_set=feature_set,
                         feedforward=FeedForward(DT) if feedforward else None)
    law.reset()
    return law, order


def _target_rate(law: VisualServoLaw, order: int, h: float = 1e-6) -> np.ndarray:
    """ė_t: the rate of the set's features with the camera still and the target moving at V (central difference)."""
    at = lambda t: law.features.error(_features(np.eye(4), _moved(V * t), order))  # noqa: E731
    return (at(h) - at(-h)) / (2 * h)


def _moved(x: float) -> np.ndarray:
    T = facing_pose(DEPTH)
    T[0, 3] += x
    return T


def _follow(law: VisualServoLaw, order: int, n: int) -> np.ndarray:
    """The errors e_0 … e_{n−1} of a camera starting at the desired pose, moving by the law's twists exactly."""
    T_camera, errors = np.eye(4), []
    for k in range(n):
        out = law.compute(_features(T_camera, _moved(V * k * DT), order))
        assert out.valid and not out.saturated
        errors.append(out.error)
        T_camera = T_camera @ se3_exp(out.v_c * DT)
    return np.array(errors)


@pytest.mark.parametrize("feature_set", ["paper", "moments"])
def test_the_plain_law_lags_a_constant_image_velocity_by_its_rate_over_the_gain(feature_set):
    """e_k = (ė_t/K)(1 − (1 − K dt)^k): the recursion e_{k+1} = (1 − K dt) e_k + dt ė_t from e_0 = 0, and its steady
    state ė_t/K per feature (the target's own image rate from finite differences, not from the law)."""
    law, order = _law(feature_set, feedforward=False)
    rate = _target_rate(law, order)
    assert abs(rate[0]) > 0.01 and np.count_nonzero(np.abs(rate) > 1e-9) == 1  # x_g (or x_n) only
    errors = _follow(law, order, 60)
    k = np.arange(60)[:, None]
    np.testing.assert_allclose(errors, rate / K * (1 - (1 - K * DT) ** k), atol=1e-9 * abs(rate[0]))
    np.testing.assert_allclose(errors[-1], rate / K, atol=1e-8 * abs(rate[0]))


@pytest.mark.parametrize("feature_set", ["paper", "moments"])
def test_the_feedforward_removes_the_lag_as_the_analytic_loop_does(feature_set):
    """With the feed-forward the estimate is d_k = ė_t (1 − (1 − β)^k) (d_0 = 0: no previous frame) and
    e_{k+1} = (1 − K dt) e_k + dt (ė_t − d_k): the same trajectory from the library, and e → 0."""
    law, order = _law(feature_set, feedforward=True)
    rate, beta = _target_rate(law, order), law.feedforward.beta
    assert beta == pytest.approx(1 - math.exp(-DT / FEEDFORWARD_TAU))
    errors = _follow(law, order, 150)
    expected, e = [], np.zeros_like(rate)
    for k in range(150):
        expected.append(e)
        e = (1 - K * DT) * e + DT * (rate - rate * (1 - (1 - beta) ** k))
    np.testing.assert_allclose(errors, np.array(expected), atol=1e-8 * abs(rate[0]))
    assert np.abs(errors[-1]).max() < 1e-6 * abs(rate[0]) / K
    np.testing.assert_allclose(law.feedforward.estimate, rate, atol=1e-8 * abs(rate[0]))


def test_image_noise_on_a_still_target_is_filtered_to_the_stated_fraction():
    """White noise of std σ on e, nothing moving: the raw rate (e_k − e_{k−1})/dt has the std √2 σ/dt, the
    estimate the std (β/dt) σ √(2/(2 − β)) = `noise_fraction` of it (0.13 at dt = 0.1 s, τ = 0.5 s)."""
    ff, sigma = FeedForward(DT), 1e-3
    rng = np.random.default_rng(7)
    e = sigma * rng.standard_normal((40_000, 6))
    estimates = np.array([ff.update(ek, np.eye(6), np.zeros(6)).copy() for ek in e])[1000:]  # settled
    raw = np.diff(e, axis=0) / DT
    assert ff.noise_fraction == pytest.approx(ff.beta / math.sqrt(2 - ff.beta)) and ff.noise_fraction < 0.14
    np.testing.assert_allclose(raw.std(axis=0), math.sqrt(2) * sigma / DT, rtol=0.02)
    np.testing.assert_allclose(estimates.std(axis=0), ff.beta / DT * sigma * math.sqrt(2 / (2 - ff.beta)), rtol=0.05)
    assert np.all(estimates.std(axis=0) <= 1.05 * ff.noise_fraction * raw.std(axis=0))


def test_a_lost_target_restarts_the_estimate():
    law, order = _law("paper", feedforward=True)
    errors = _follow(law, order, 5)
    assert np.any(law.feedforward.estimate != 0) and np.any(errors[-1] != 0)
    lost = law.compute(Features.invalid("gone"))
    assert not lost.valid and lost.feedforward is None and law.feedforward.estimate is None
    back = law.compute(_features(np.eye(4), _moved(0.001), order))
    assert back.valid and not np.any(back.feedforward)  # no previous error: no rate yet
    np.testing.assert_allclose(back.v_c, VisualServoLaw(law.desired, DEPTH, gain=K, feature_set="paper")
                               .compute(_features(np.eye(4), _moved(0.001), order)).v_c, atol=0)


def test_the_pipeline_takes_the_executed_twist_from_the_joint_angles():
    """ξ from FK of q_{k−1}, q_k and the mount: for a small joint step it is the camera body twist of the tip's
    base-frame twist J dq/dt (moved to the camera centre and into its axes)."""
    from vservo.loop.pipeline import ServoPipeline
    arm = load_arm("powercube")
    law, _ = _law("moments", feedforward=True)
    pipe = ServoPipeline(law, CameraIntrinsics(250.0, 250.0, 159.5, 119.5, 320, 240), dt=DT, arm=arm)
    q0 = arm.home + 0.1
    dq = 1e-6 * np.array([1.0, -2.0, 0.5, 3.0, -1.0, 2.0, 1.5])
    assert pipe._executed_twist(q0) is None  # the run's first q
    twist = pipe._executed_twist(q0 + dq)
    T_tip, J = arm.fk_jacobian(q0)
    T_cam = T_tip @ arm.hand_eye
    v_tip, w = (J @ dq / DT)[:3], (J @ dq / DT)[3:]
    R = T_cam[:3, :3]
    expected = np.concatenate([R.T @ (v_tip + np.cross(w, T_cam[:3, 3] - T_tip[:3, 3])), R.T @ w])
    np.testing.assert_allclose(twist, expected, rtol=1e-4, atol=1e-9)
    pipe.reset()
    assert pipe._executed_twist(q0) is None


def test_the_setting_is_recorded_checked_and_given_to_the_image_law():
    from vservo.loop.pipeline import build_pipeline
    s = ServoSettings(feedforward=True)
    assert s.to_dict()["feedforward"] is True and ServoSettings.from_dict(s.to_dict()).feedforward is True
    assert DEFAULTS.feedforward is False and ServoSettings.from_recording({}).feedforward is False  # older recordings
    with pytest.raises(SettingsError, match="feedforward must be true or false"):
        ServoSettings(feedforward=1)
    with pytest.raises(SettingsError, match="pbvs has no feed-forward") as exc:
        ServoSettings(target="apriltag:36h11:0", tag_size=0.05, law="pbvs", feedforward=True)
    assert exc.value.field == "feedforward"
    intr = CameraIntrinsics(250.0, 250.0, 159.5, 119.5, 320, 240)
    desired = target_features(facing_pose(DEPTH), order=5)
    for settings, dt in ((s, 0.1), (ServoSettings(feedforward=True, dt=0.05, resolver="pinv"), 0.05)):
        assert build_pipeline(settings, intr, DEPTH, desired_features=desired).law.feedforward.dt == dt
    assert build_pipeline(DEFAULTS, intr, DEPTH, desired_features=desired).law.feedforward is None
