"""The simulator's non-symmetric target (`SimScene(scene_target="arrow")`, `hal.sim.shapes`)."""
import math

import cv2
import numpy as np
import pytest

from hal.sim.scene import SimScene
from hal.sim.shapes import ARROW_HEAD, ARROW_SHAFT, arrow_outline, parse_scene_target
from vservo.vision.features import extract_features


def test_arrow_outline_is_the_stated_polygon():
    v = arrow_outline((0.06, 0.04))
    assert v.shape == (7, 2) and v[0].tolist() == [0.03, 0.0]  # tip first, on +x
    np.testing.assert_allclose(v.min(axis=0), [-0.03, -0.02])
    np.testing.assert_allclose(v.max(axis=0), [0.03, 0.02])
    w = np.roll(v, -1, axis=0)
    area = 0.5 * np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1])
    head, shaft = 0.5 * ARROW_HEAD * 0.06 * 0.04, (1 - ARROW_HEAD) * 0.06 * ARROW_SHAFT * 0.04
    assert area == pytest.approx(head + shaft)  # counter-clockwise: positive
    assert not parse_scene_target("arrow").symmetric and parse_scene_target("rectangle").symmetric


@pytest.fixture(scope="module")
def arrows():
    with SimScene(scene_target="arrow", exact_target=True) as fast, SimScene(scene_target="arrow", supersample=4) as ref:
        yield fast, ref


def _features(scene, T):
    return extract_features(cv2.cvtColor(scene.render(T), cv2.COLOR_RGB2GRAY), scene.intrinsics, order=4,
                            weights="coverage")


def _skew(f):
    """μ30 of the region in its principal-axis frame (normalized units)."""
    c = f.central
    t = 0.5 * math.atan2(2 * c[1, 1], c[2, 0] - c[0, 2])
    ct, st = math.cos(t), math.sin(t)
    return t, ct ** 3 * c[3, 0] + 3 * ct ** 2 * st * c[2, 1] + 3 * ct * st ** 2 * c[1, 2] + st ** 3 * c[0, 3]


def test_arrow_orientation_is_readable_over_the_full_turn(arrows):
    """Seen square-on at 12 camera rolls over the whole turn, the principal axis is the projected tip
    direction modulo 180° (to 0.05°) and the third-order moment along it says which way (always the same sign
    relative to the tip): the image is not centrally symmetric."""
    fast, _ = arrows
    for yaw in np.radians(np.arange(-165.0, 180.0, 30.0)):
        T = fast.camera_pose_above_target(0.10, yaw)
        f = _features(fast, T)
        uv = fast.project(fast.target_outline(), T)
        tip = math.atan2(*(uv[0] - f.centroid_px)[::-1])
        axis, skew = _skew(f)
        resolved = axis if math.cos(axis - tip) > 0 else axis + math.pi
        assert math.degrees(abs(math.remainder(resolved - tip, 2 * math.pi))) < 0.05
        assert skew * math.cos(axis - tip) < 0 and abs(skew) > 1e-3 * f.central[2, 0] ** 1.5


def test_arrow_render_matches_its_pybullet_mesh(arrows):
    """The exact outline and the pybullet mesh (4× supersampled) give the same region to 0.1 px / 0.3 %."""
    fast, ref = arrows
    T = fast.camera_pose_above_target(0.11, 2.5)
    fa, fb = _features(fast, T), _features(ref, T)
    np.testing.assert_allclose(fa.centroid_px, fb.centroid_px, atol=0.1)
    assert fa.m00 / fb.m00 == pytest.approx(1.0, abs=3e-3)
