"""Fiducial tags in the simulator (`SimScene(scene_target="apriltag:36h11:0")`, `hal.sim.shapes`)."""
import math

import cv2
import numpy as np
import pytest

from hal.sim.scene import SimScene
from hal.sim.shapes import QUIET_MODULES, parse_scene_target, tag_modules
from rigmodel.kinematics import rotation_exp


def test_tag_specs():
    look = parse_scene_target("apriltag:36h11", tag_size=0.05)
    assert look.spec == "apriltag:36h11:0" and look.tag == ("apriltag", "36h11", 0) and look.module == pytest.approx(0.05 / 8)
    assert look.size[0] == pytest.approx(0.05 + 2 * QUIET_MODULES * 0.05 / 8)
    assert parse_scene_target("aruco:4X4_50:7").spec == "aruco:4X4_50:7"
    for bad, why in (("apriltag:37h11", "dictionary"), ("aruco:4X4_50:99", "ids 0..49"), ("apriltag:36h11:x", "integer"),
                     ("hexagon", "expected")):
        with pytest.raises(ValueError, match=why):
            parse_scene_target(bad)


def test_tag_marks_are_the_markers_black_modules():
    """The black runs cover exactly the black modules of cv2.aruco's marker image, row 0 at the top (y = s/2)."""
    look = parse_scene_target("apriltag:36h11:3", tag_size=0.08)
    grid = tag_modules("apriltag", "36h11", 3)
    m = look.module
    painted = np.ones_like(grid)
    for r in look.marks:
        (x0, y0), (x1, y1) = r.min(axis=0), r.max(axis=0)
        rows = slice(round((0.04 - y1) / m), round((0.04 - y0) / m))
        painted[rows, round((x0 + 0.04) / m):round((x1 + 0.04) / m)] = 0
    np.testing.assert_array_equal(painted, grid)
    assert grid[0].sum() == 0 and grid[:, 0].sum() == 0  # the black border


def _pose(scene, yaw, tilt, distance=0.12):
    T = scene.camera_pose_above_target(distance, yaw)
    T[:3, :3] = T[:3, :3] @ rotation_exp(np.array([tilt, 0.3 * tilt, 0.0]))
    T[:3, 3] = scene.target_pose()[:3, 3] - distance * T[:3, 2]
    return T


def _detect(image, dictionary):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    return [] if ids is None else list(zip(ids.ravel().tolist(), (c.reshape(4, 2) for c in corners), strict=True))


@pytest.fixture(scope="module")
def tags():
    with SimScene(scene_target="apriltag:36h11:5", exact_target=True) as fast, \
            SimScene(scene_target="apriltag:36h11:5", supersample=4) as textured:
        yield fast, textured


def test_rendered_tag_is_detected_with_its_id_corners_and_pose(tags):
    """OpenCV's detector finds id 5 at the projected ArUco-order corners (to its sub-pixel refinement's 0.35 px),
    and IPPE on them gives `T_camera_target` (the ArUco tag frame) to 1 mm / 1°; the textured pybullet render
    (4× supersampled) gives the same corners to 0.15 px."""
    fast, textured = tags
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    k = fast.intrinsics
    K = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
    h = fast.look.tag_size / 2
    square = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float32)
    for yaw, tilt in ((0.3, 0.0), (2.9, math.radians(20))):
        T = _pose(fast, yaw, tilt)
        found = _detect(fast.render(T), d)
        assert [i for i, _ in found] == [5]
        corners = found[0][1]
        np.testing.assert_allclose(corners, fast.project(fast.tag_corners(), T), atol=0.35)
        ok, rvec, tvec = cv2.solvePnP(square, corners.astype(np.float32), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        truth = fast.T_camera_target(T)
        assert ok and np.linalg.norm(tvec.ravel() - truth[:3, 3]) < 1e-3
        R = cv2.Rodrigues(rvec)[0]
        assert math.degrees(np.linalg.norm(cv2.Rodrigues(R.T @ truth[:3, :3])[0])) < 1.0
        other = _detect(textured.render(T), d)
        np.testing.assert_allclose(other[0][1], corners, atol=0.15)
