"""Exact-area target render of the simulator (`SimScene(exact_target=True)`, `hal.sim.coverage`)."""
import math

import cv2
import numpy as np
import pytest

from hal.sim.coverage import polygon_coverage
from hal.sim.scene import SimScene
from rigmodel.kinematics import rotation_exp
from vservo.vision.features import extract_features

QUAD = np.array([[10.3, 5.2], [40.7, 9.9], [35.1, 30.4], [8.2, 25.6]])


def _shoelace(v):
    w = np.roll(v, -1, axis=0)
    c = v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]
    area = c.sum() / 2
    return abs(area), np.array([(v[:, 0] + w[:, 0]) @ c, (v[:, 1] + w[:, 1]) @ c]) / (6 * area)


def test_coverage_is_the_exact_area_per_pixel():
    """Its sum is the polygon's area (either orientation), and it agrees with a 64× fine raster to its resolution."""
    c = polygon_coverage([QUAD], 0, 0, 50, 40)
    assert c.sum() == pytest.approx(_shoelace(QUAD)[0], abs=1e-9)
    np.testing.assert_allclose(polygon_coverage([QUAD[::-1]], 0, 0, 50, 40), c, atol=1e-12)
    s = 64
    fine = np.zeros((40 * s, 50 * s), np.uint8)
    cv2.fillPoly(fine, [np.round(((QUAD + 0.5) * s - 0.5) * 256).astype(np.int32)], 1, shift=8)
    np.testing.assert_allclose(c, fine.reshape(40, s, 50, s).mean(axis=(1, 3)), atol=1.5 / s)
    # a window cutting the polygon: the same pixels as in the full window
    np.testing.assert_allclose(polygon_coverage([QUAD], 20, 10, 10, 8), c[10:18, 20:30], atol=1e-12)


def test_unit_square_cells():
    """A pixel-aligned square covers whole pixels; one shifted by ½ px covers halves and quarters."""
    sq = np.array([[0.5, 0.5], [2.5, 0.5], [2.5, 2.5], [0.5, 2.5]])
    np.testing.assert_allclose(polygon_coverage([sq], 0, 0, 4, 4)[1:3, 1:3], 1.0)
    c = polygon_coverage([sq + 0.5], 0, 0, 4, 4)
    assert c[1, 1] == pytest.approx(0.25) and c[1, 2] == pytest.approx(0.5) and c[2, 2] == pytest.approx(1.0)


def _tilted(scene, yaw, tilt):
    T = scene.camera_pose_above_target(0.10, yaw)
    T[:3, :3] = T[:3, :3] @ rotation_exp(np.array([tilt, 0.5 * tilt, 0.0]))
    T[:3, 3] = scene.target_pose()[:3, 3] - 0.1 * T[:3, 2] + np.array([0.004, -0.003, 0.0])
    return T


@pytest.fixture(scope="module")
def scenes():
    with SimScene(exact_target=True) as fast, SimScene(supersample=4) as ref:
        yield fast, ref


def test_exact_render_has_the_projected_target_moments(scenes):
    """The rendered region's area and centroid are those of the projected rectangle to 1e-4 / 0.002 px."""
    fast, _ = scenes
    for yaw, tilt in ((0.3, 0.0), (-1.1, math.radians(15))):
        T = _tilted(fast, yaw, tilt)
        f = extract_features(cv2.cvtColor(fast.render(T), cv2.COLOR_RGB2GRAY), fast.intrinsics, order=4,
                             weights="coverage")
        area, centroid = _shoelace(fast.project(fast.target_outline(), T))
        assert f.valid and f.m00 / area == pytest.approx(1.0, abs=1e-4)
        np.testing.assert_allclose(f.centroid_px, centroid, atol=2e-3)


def test_exact_render_matches_the_supersampled_render(scenes):
    """Same background and target levels as the 4× supersampled pybullet render; edges within 1/16-px steps."""
    fast, ref = scenes
    T = _tilted(fast, 0.7, math.radians(10))
    a, b = fast.render(T).astype(int), ref.render(T).astype(int)
    assert a[5, 5].tolist() == b[5, 5].tolist() == [255, 255, 255]
    inside = fast.project(fast.target_outline().mean(axis=0), T)[0].round().astype(int)
    assert a[inside[1], inside[0]].tolist() == b[inside[1], inside[0]].tolist()
    assert np.abs(a - b).max() <= 255 / 16 * 4 and np.mean(a != b) < 0.03
    fa, fb = (extract_features(cv2.cvtColor(im.astype(np.uint8), cv2.COLOR_RGB2GRAY), fast.intrinsics, order=4,
                               weights="coverage") for im in (a, b))
    assert abs(fa.xg - fb.xg) * fast.intrinsics.fx < 0.1 and abs(fa.a / fb.a - 1) < 3e-3
    assert abs(fa.alpha - fb.alpha) < math.radians(0.05)


def test_exact_target_refuses_a_board():
    with pytest.raises(ValueError, match="exact_target"):
        SimScene(exact_target=True, board_image=np.zeros((8, 8), np.uint8), board_size=(0.1, 0.1))


def test_exact_render_clips_at_the_near_plane(scenes):
    """A camera 4 mm above the plate looking along it at 60° from the normal: the plate's part nearer
    than the near plane is cut off as pybullet cuts it (the same dark area to 2 %)."""
    fast, ref = scenes
    T = fast.camera_pose_above_target(0.10)
    T[:3, :3] = T[:3, :3] @ rotation_exp(np.array([math.radians(60), 0.0, 0.0]))
    T[:3, 3] = fast.target_pose()[:3, 3] + 0.004 * fast.target_pose()[:3, 2]
    depth = (np.linalg.inv(T) @ np.c_[fast.target_outline(), np.ones(4)].T)[2]
    assert depth.min() < 0.01 < depth.max()  # the pose does cut the plate
    dark = [np.count_nonzero(sc.render(T).max(axis=2) < 128) for sc in (fast, ref)]
    assert dark[0] > 1000 and dark[0] == pytest.approx(dark[1], rel=0.02)


def test_exact_render_through_a_lens():
    """With lens distortion the target is drawn on the pinhole canvas, then remapped like the rest: the same
    region as the 4× supersampled distorted render (centroid to 0.1 px, area to 0.3 %)."""
    lens = (-0.2, 0.05, 0.001, -0.001)
    with SimScene(exact_target=True, distortion=lens) as fast, SimScene(supersample=4, distortion=lens) as ref:
        T = _tilted(fast, 0.4, math.radians(8))
        fa, fb = (extract_features(cv2.cvtColor(s.render(T), cv2.COLOR_RGB2GRAY), fast.intrinsics, order=4,
                                   weights="coverage") for s in (fast, ref))
        assert fa.valid and fb.valid
        np.testing.assert_allclose(fa.centroid_px, fb.centroid_px, atol=0.1)
        assert fa.m00 / fb.m00 == pytest.approx(1.0, abs=3e-3)


def test_exact_render_clips_at_the_far_plane(scenes):
    """The dropout scenario's target 10 m below the table is beyond the far plane (3 m): not drawn, as in pybullet."""
    fast, _ = scenes
    T = fast.camera_pose_above_target(0.10)
    away = fast.target_pose()
    away[2, 3] -= 10.0
    fast.set_target_pose(away)
    try:
        assert fast.render(T).min() == 255
    finally:
        away[2, 3] += 10.0
        fast.set_target_pose(away)
