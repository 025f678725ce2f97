"""Eye-in-hand camera of the simulator: projection, target view, IK helper, image effects."""
import cv2
import numpy as np
import pybullet as p
import pytest

from hal.sim.scene import ImageEffects, SimScene, projection_matrix
from rigmodel import load_arm
from rigmodel.camera import CameraIntrinsics
from rigmodel.kinematics import HOME

#: Deliberately asymmetric: fx ≠ fy, principal point off-centre, so swapped terms show.
ODD = CameraIntrinsics(fx=170.0, fy=150.0, cx=74.3, cy=66.8, width=160, height=120)


def _dark_mask(image):
    return image.max(axis=2) < 60


def _centroid(mask):
    m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]]), m["m00"]


@pytest.fixture(scope="module")
def scene():
    with SimScene(ODD) as s:
        yield s


def test_render_gives_rgb_uint8_of_the_intrinsics_size(scene):
    image = scene.render()
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8


def test_known_point_lands_on_its_predicted_pixel(scene):
    """A small red sphere at camera-frame (X, Y, Z) appears at u = fx X/Z + cx, v = fy Y/Z + cy."""
    rng = np.random.default_rng(5)
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.002, rgbaColor=[1, 0, 0, 1], physicsClientId=scene.client)
    ball = p.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=scene.client)
    try:
        for _ in range(12):
            scene.set_configuration(HOME + rng.uniform(-0.15, 0.15, 7))
            point = np.zeros(3)
            while point[2] < 0.01:  # keep the ball clear of the target plane z = 0
                Z = rng.uniform(0.03, 0.07)
                u, v = rng.uniform([20, 20], [140, 100])  # wanted pixel, inside the image
                X_c = np.array([(u - ODD.cx) * Z / ODD.fx, (v - ODD.cy) * Z / ODD.fy, Z, 1.0])
                point = (scene.camera_pose() @ X_c)[:3]
            p.resetBasePositionAndOrientation(ball, point.tolist(), [0, 0, 0, 1], physicsClientId=scene.client)
            image = scene.render().astype(int)
            red = (image[..., 0] > 100) & (image[..., 1] < 60) & (image[..., 2] < 60)
            assert red.sum() > 20
            found, _ = _centroid(red)
            np.testing.assert_allclose(found, [u, v], atol=1.0)
            np.testing.assert_allclose(scene.project(point)[0], [u, v], atol=1e-9)
    finally:
        p.removeBody(ball, physicsClientId=scene.client)


def test_projection_matrix_maps_camera_points_to_window_coordinates():
    """OpenGL clip → window x = (ndc+1)W/2 is fx X/Z + cx; y (flipped rows) is cy + 1 + fy Y/Z."""
    P = projection_matrix(ODD, 0.01, 3.0)
    X, Y, Z = 0.03, -0.02, 0.2
    clip = P @ np.array([X, -Y, -Z, 1.0])  # OpenCV → OpenGL eye axes
    ndc = clip[:3] / clip[3]
    assert (ndc[0] + 1) * ODD.width / 2 == pytest.approx(ODD.fx * X / Z + ODD.cx)
    assert (1 - ndc[1]) * ODD.height / 2 == pytest.approx(ODD.fy * Y / Z + ODD.cy + 1.0)
    assert -1 < ndc[2] < 1


def test_default_target_seen_whole_from_above_matches_its_projection():
    """At HOME the camera is 10 cm above the default target, plane parallel: the dark
    region's centroid and area match the projected rectangle."""
    with SimScene() as s:
        np.testing.assert_allclose(s.camera_pose(), s.camera_pose_above_target(0.10, 0.0), atol=2e-5)  # HOME: 0.01°
        mask = _dark_mask(s.render())
        corners = s.project(s.target_corners())
        found, area = _centroid(mask)
        want = cv2.moments(corners.astype(np.float32))
        np.testing.assert_allclose(found, [want["m10"] / want["m00"], want["m01"] / want["m00"]], atol=0.5)
        assert area == pytest.approx(want["m00"], rel=0.02)
        assert area == pytest.approx(0.06 * 0.04 * 250**2 / 0.1**2, rel=0.02)
        ys, xs = np.nonzero(mask)
        assert xs.min() > 5 and ys.min() > 5 and xs.max() < 314 and ys.max() < 234  # whole, with a margin


def test_camera_pose_above_target_geometry(scene):
    """R = [x_t, −y_t, −z_t]·Rz(yaw): optical axis onto the plane, yaw about the optical axis."""
    T_t = scene.target_pose()
    T0 = scene.camera_pose_above_target(0.12, yaw=0.0)
    T = scene.camera_pose_above_target(0.12, yaw=0.4)
    np.testing.assert_allclose(T[:3, 3], T_t[:3, 3] + 0.12 * T_t[:3, 2])
    np.testing.assert_allclose(T0[:3, :3], T_t[:3, :3] @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    c, s = np.cos(0.4), np.sin(0.4)
    np.testing.assert_allclose(T[:3, :3], T0[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_configuration_for_camera_pose_reaches_random_reachable_poses(scene):
    rng = np.random.default_rng(7)
    arm = load_arm("powercube")
    for _ in range(10):
        q_true = np.clip(HOME + rng.uniform(-0.4, 0.4, 7), arm.limits.lower, arm.limits.upper)
        scene.set_configuration(q_true)
        wanted = scene.camera_pose()
        q = scene.configuration_for_camera_pose(wanted, HOME)
        assert arm.limits.contains(q)
        scene.set_configuration(q)
        np.testing.assert_allclose(scene.camera_pose(), wanted, atol=1e-6)
    for height, yaw in [(0.10, 0.0), (0.15, 1.0), (0.2, -2.0)]:
        q = scene.configuration_for_camera_pose(scene.camera_pose_above_target(height, yaw), HOME)
        scene.set_configuration(q)
        np.testing.assert_allclose(scene.camera_pose(), scene.camera_pose_above_target(height, yaw), atol=1e-6)


def test_unreachable_camera_pose_raises(scene):
    far = np.eye(4)
    far[:3, 3] = (2.0, 0.0, 0.5)
    with pytest.raises(ValueError, match="not reachable"):
        scene.configuration_for_camera_pose(far, HOME)


def test_effects_are_seeded_and_do_what_they_say():
    plain = ImageEffects()
    with SimScene(ODD) as s:
        clean = s.render()
    noisy = []
    for seed in (3, 3, 4):
        with SimScene(ODD, seed=seed, effects=ImageEffects(noise_std=5.0, gain=0.8)) as s:
            noisy.append(s.render().astype(float))
    np.testing.assert_array_equal(noisy[0], noisy[1])
    assert np.abs(noisy[0] - noisy[2]).max() > 0
    background = ~_dark_mask(clean) & (clean.min(axis=2) == 255)
    assert noisy[0][background].mean() == pytest.approx(0.8 * 255, abs=0.5)
    assert noisy[0][background].std() == pytest.approx(5.0, rel=0.1)
    rng = np.random.default_rng(0)
    assert plain.identity and np.array_equal(plain.apply(clean, rng), clean)
    lap = lambda im: cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()
    assert lap(ImageEffects(blur_sigma=1.5).apply(clean, rng)) < 0.3 * lap(clean)
    ramp = ImageEffects(gradient=0.2, gain=0.7).apply(clean, rng)
    assert ramp[:, -5:][background[:, -5:]].mean() > ramp[:, :5][background[:, :5]].mean() + 40
    with pytest.raises(ValueError, match="noise_std"):
        ImageEffects(noise_std=-1.0)


def test_set_effects_changes_later_renders(scene):
    before = scene.render()
    scene.set_effects(gain=0.5)
    try:
        after = scene.render()
    finally:
        scene.set_effects(gain=1.0)
    assert after.mean() < 0.6 * before.mean()


def test_distractors_are_seeded_and_off_the_target():
    positions = []
    for _ in range(2):
        with SimScene(distractors=4, seed=11) as s:
            assert len(s.distractor_ids) == 4
            xyz = np.array([p.getBasePositionAndOrientation(b, physicsClientId=s.client)[0] for b in s.distractor_ids])
            positions.append(xyz)
            d = np.linalg.norm(xyz[:, :2] - s.target_pose()[:2, 3], axis=1)
            assert np.all((d >= 0.10) & (d <= 0.25))
    np.testing.assert_array_equal(positions[0], positions[1])


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="distortion"):
        SimScene(CameraIntrinsics(100.0, 100.0, 50.0, 40.0, 100, 80, dist=(0.1, 0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="target_size"):
        SimScene(target_size=(0.06, -0.01))
    with SimScene() as s:
        with pytest.raises(ValueError, match="joint 2"):
            s.set_configuration(np.array([0, 3.0, 0, 0, 0, 0, 0]))
        with pytest.raises(ValueError, match="target pose"):
            s.set_target_pose(np.eye(3))
