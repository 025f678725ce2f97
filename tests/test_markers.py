"""vservo.vision.markers: tags rendered into a synthetic camera view at a known pose are found with the
right id, corners and pose; polygon moments are exact (cv2.moments, a fine rasterisation)."""
from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from vservo.vision import markers
from vservo.vision.features import MAX_ORDER, central_from_raw
from vservo.vision.markers import (
    APRILTAG_FAMILIES,
    Tag,
    detect_tags,
    dictionary,
    polygon_moments,
    refine_corners,
    render_tag,
    tag_alpha_row,
    tag_features,
    tag_object_points,
)

INTR = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)
SIZE = 0.05        # m, the black square
SIDE_PX = 360      # the generated marker's side (36h11: 10 cells of 36 px; 4X4: 6 cells of 60 px)
SUPERSAMPLE = 4
BACKGROUND = 150


def rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], float))[0]


def pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


FACING = rot(math.pi, 0.0, 0.0)  # the tag's z towards the camera, its y up in the image


def project(T, intr=INTR, size=SIZE) -> np.ndarray:
    """Truth: the tag's corners (ArUco order) seen by `intr` at T_camera_tag, in pixels."""
    X = tag_object_points(size) @ T[:3, :3].T + T[:3, 3]
    return intr.to_pixels(X[:, :2] / X[:, 2:])


def scene(tags, intr=INTR, kind="apriltag", family="36h11", size=SIZE) -> np.ndarray:
    """A grey view of the tags [(id, T_camera_tag)] on a uniform background: each tag image warped by
    the homography K·[r1 r2 t]·A of its pose (A: tag image pixels → tag plane metres), rendered at
    SUPERSAMPLE× and box-filtered down (anti-aliased, pixel centres at integers at both scales)."""
    S = SUPERSAMPLE
    K = np.array([[S * intr.fx, 0, S * intr.cx + (S - 1) / 2], [0, S * intr.fy, S * intr.cy + (S - 1) / 2],
                  [0, 0, 1]])
    w, h = intr.width * S, intr.height * S
    out = np.full((h, w), float(BACKGROUND))
    for tag_id, T in tags:
        src = render_tag(kind, family, tag_id, SIDE_PX)
        q = (src.shape[0] - SIDE_PX) // 2
        k = size / SIDE_PX
        A = np.array([[k, 0, -size / 2 - (q - 0.5) * k], [0, -k, size / 2 + (q - 0.5) * k], [0, 0, 1]])
        H = K @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ A
        img = cv2.warpPerspective(src.astype(np.float32), H, (w, h), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones(src.shape, np.float32), H, (w, h), flags=cv2.INTER_LINEAR)
        out = out * (1 - mask) + img * mask
    small = cv2.resize(out.astype(np.float32), (intr.width, intr.height), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)


def rotation_error_deg(R, R_true) -> float:
    return math.degrees(float(np.linalg.norm(cv2.Rodrigues(R.T @ R_true)[0])))


POSES = {
    "facing": pose(FACING, [0.0, 0.0, 0.3]),
    "off-centre": pose(FACING, [0.04, -0.03, 0.3]),
    "rolled": pose(FACING @ rot(0.0, 0.0, 2.0), [0.02, 0.01, 0.3]),
    "tilted": pose(FACING @ rot(0.5, 0.2, 0.3), [0.02, -0.01, 0.3]),
    "tilted-more": pose(FACING @ rot(-0.3, 0.6, -2.0), [-0.01, 0.02, 0.32]),
}


@pytest.mark.parametrize("name", POSES)
def test_apriltag_id_corners_and_pose_at_known_pose(name):
    T = POSES[name]
    tags = detect_tags(scene([(3, T)]), "apriltag", "36h11", intrinsics=INTR, tag_size=SIZE)
    assert [t.id for t in tags] == [3]
    tag = tags[0]
    assert np.abs(tag.corners_px - project(T)).max() < 0.3
    assert np.linalg.norm(tag.T_camera_tag[:3, 3] - T[:3, 3]) < 1e-3
    assert rotation_error_deg(tag.T_camera_tag[:3, :3], T[:3, :3]) < 0.5


def test_opencvs_own_refinements_are_offered_and_the_apriltag_offset_applied():
    """refine="apriltag" corners come back to pixel centres at integers (the library reports them ½ px
    off: no systematic shift left); unrefined corners miss the 0.3 px that the edge fit meets."""
    T = POSES["tilted"]
    image, truth = scene([(3, T)]), project(T)
    april = detect_tags(image, "apriltag", "36h11", refine="apriltag")[0].corners_px
    assert np.abs((april - truth).mean(axis=0)).max() < 0.15
    assert np.abs(detect_tags(image, "apriltag", "36h11", refine="none")[0].corners_px - truth).max() > 0.3
    assert np.abs(detect_tags(image, "apriltag", "36h11", refine="subpix")[0].corners_px - truth).max() < 1.0
    with pytest.raises(ValueError, match="corner refinement 'cornersubpix'"):
        detect_tags(image, "apriltag", "36h11", refine="cornersubpix")


def test_defocus_and_noise():
    """A 1 px Gaussian defocus and sensor noise (σ = 3 grey levels): the corners still within 0.3 px
    (the mid-level crossing of a symmetric blur stays on the edge)."""
    rng = np.random.default_rng(5)
    T = POSES["tilted-more"]
    image = cv2.GaussianBlur(scene([(3, T)]).astype(np.float64), (0, 0), 1.0) + rng.normal(0.0, 3.0, (480, 640))
    tag = detect_tags(np.clip(np.rint(image), 0, 255).astype(np.uint8), "apriltag", "36h11")[0]
    assert np.abs(tag.corners_px - project(T)).max() < 0.3


def reference_refinement(gray: np.ndarray, corners: np.ndarray, cells: int) -> np.ndarray | None:
    """The edge-line fit as the markers module docstring states it, written independently of its compiled
    kernel: scipy's linear spline (exact bilinear, the border replicated), numpy's crossing search, the
    line the least eigenvector of each side's scatter, the corners by np.linalg.solve."""
    from scipy.ndimage import map_coordinates
    c = np.asarray(corners, float)
    side = np.roll(c, -1, axis=0) - c
    length = np.linalg.norm(side, axis=1)
    r = float(np.clip(markers.EDGE_REACH_CELLS * length.min() / cells, *markers.EDGE_REACH_PX))
    d = np.arange(-r, r + 1e-9, markers.EDGE_STEP_PX)
    lines = []
    for i in range(4):
        t = side[i] / length[i]
        n = np.array([t[1], -t[0]])
        margin = max(r + 1.0, markers.EDGE_MARGIN * length[i])
        points = []
        for s in np.linspace(margin, length[i] - margin, markers.EDGE_SAMPLES):
            base = c[i] + s * t
            xy = base + d[:, None] * n
            v = map_coordinates(gray.astype(float), [xy[:, 1], xy[:, 0]], order=1, mode="nearest")
            level = (v.min() + v.max()) / 2
            up = np.flatnonzero((v[:-1] < level) & (v[1:] >= level))
            if v.max() - v.min() < markers.EDGE_MIN_CONTRAST or not len(up):
                continue
            j = up[np.argmin(np.abs(d[up]))]
            points.append(base + (d[j] + (level - v[j]) / (v[j + 1] - v[j]) * markers.EDGE_STEP_PX) * n)
        p = np.array(points)
        for _ in range(2):                       # the fit, then the refit without the points beyond 3σ
            if len(p) < markers.EDGE_MIN_POINTS:
                return None
            centre = p.mean(axis=0)
            normal = np.linalg.eigh(np.cov((p - centre).T))[1][:, 0]
            res = np.abs((p - centre) @ normal)
            p = p[res <= max(3.0 * 1.25 * res.mean(), 0.05)]
        lines.append((normal, normal @ centre))
    return np.array([np.linalg.solve([lines[i - 1][0], lines[i][0]], [lines[i - 1][1], lines[i][1]]) for i in range(4)])


@pytest.mark.parametrize("name", POSES)
def test_edge_refinement_is_the_documented_fit(name):
    """The compiled edge fit against the independent reference, from OpenCV's unrefined corners, on the
    scene, on it cropped 2 px left of the tag (profiles reaching past the image border) and cropped
    through the tag's middle: the same corners, or both refusing (the facing tag, its left side gone)."""
    image = scene([(3, POSES[name])])
    unrefined = detect_tags(image, "apriltag", "36h11", refine="none")[0].corners_px
    refused = []
    for crop in (0, int(unrefined[:, 0].min()) - 2, int(unrefined[:, 0].mean())):
        corners, cropped = unrefined - (crop, 0), image[:, crop:]
        got, expected = refine_corners(cropped, corners, 8), reference_refinement(cropped, corners, 8)
        assert (got is None) == (expected is None)
        if got is not None:
            assert np.abs(got - expected).max() < 1e-9
        refused.append(got is None)
    assert refused[:2] == [False, False] and (refused[2] or name != "facing")


def test_aruco_family_id_corners_and_pose():
    T = POSES["tilted"]
    tags = detect_tags(scene([(7, T)], kind="aruco", family="4X4_50"), "aruco", "4x4_50",
                       intrinsics=INTR, tag_size=SIZE)
    assert [t.id for t in tags] == [7]
    assert np.abs(tags[0].corners_px - project(T)).max() < 0.3
    assert np.linalg.norm(tags[0].T_camera_tag[:3, 3] - T[:3, 3]) < 1e-3
    assert rotation_error_deg(tags[0].T_camera_tag[:3, :3], T[:3, :3]) < 0.5


def _reprojection_px(R, t, corners, intr):
    P = tag_object_points(SIZE) @ R.T + t
    return float(np.sqrt(np.mean((intr.to_pixels(P[:, :2] / P[:, 2:]) - corners) ** 2)))


def test_pose_is_opencvs_ippe_square_refined_by_least_squares():
    """The compiled pose against cv2.solvePnP(SOLVEPNP_IPPE_SQUARE) followed by cv2.solvePnPRefineLM (run to
    convergence) on random views of the tag (corners exact and with 0.1 px noise): the same least-squares
    pose (reprojection error equal to 1e-6 px, never above IPPE's own); exact corners give the pose back."""
    rng = np.random.default_rng(11)
    intr = CameraIntrinsics(600.0, 560.0, 319.5, 239.5, 640, 480)
    obj, until_converged = tag_object_points(SIZE), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-15)
    improved = 0
    for k in range(200):
        T = pose(FACING @ rot(*rng.normal(0.0, 0.6, 3)), [*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.2, 1.0)])
        corners = project(T, intr) + rng.normal(0.0, 0.1, (4, 2)) * (k % 2)
        _, rvec, tvec = cv2.solvePnP(obj, corners.reshape(4, 1, 2), intr.matrix, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        ippe = _reprojection_px(cv2.Rodrigues(rvec)[0], tvec.ravel(), corners, intr)
        rvec, tvec = cv2.solvePnPRefineLM(obj, corners.reshape(4, 1, 2), intr.matrix, None, rvec, tvec, until_converged)
        got = markers._pose(corners, intr, SIZE)
        mine, lm = _reprojection_px(got[:3, :3], got[:3, 3], corners, intr), _reprojection_px(
            cv2.Rodrigues(rvec)[0], tvec.ravel(), corners, intr)
        assert abs(mine - lm) < 1e-6 and mine <= ippe + 1e-9, (k, mine, lm, ippe)
        assert np.abs(got[:3, :3] - cv2.Rodrigues(rvec)[0]).max() < 1e-4
        assert (got[3] == [0, 0, 0, 1]).all() and np.abs(got[:3, :3] @ got[:3, :3].T - np.eye(3)).max() < 1e-12
        improved += mine < ippe - 1e-4
        if k % 2 == 0:
            assert np.abs(got - T).max() < 1e-9
    assert improved > 50  # noisy corners: the least-squares pose is not IPPE's


def test_pose_frame_is_arucos_tag_frame():
    """Origin at the centre, x right and y up in the image of a facing tag, z out towards the camera."""
    tag = detect_tags(scene([(3, POSES["facing"])]), "apriltag", "36h11", intrinsics=INTR, tag_size=SIZE)[0]
    R = tag.T_camera_tag[:3, :3]
    assert R[:, 0] @ [1, 0, 0] > 0.999 and R[:, 1] @ [0, -1, 0] > 0.999 and R[:, 2] @ [0, 0, -1] > 0.999
    c = tag.corners_px
    assert c[0, 0] < c[1, 0] and c[0, 1] < c[3, 1]  # top-left, top-right, bottom-right, bottom-left


def test_pose_undistorts_with_the_intrinsics_dist():
    """A view through a lens with distortion (the ideal view resampled at the undistorted position of
    every pixel): corners match the distorted projection, the pose is as accurate as without."""
    dist = (-0.25, 0.08, 0.0, 0.0)
    lens = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480, dist)
    T = pose(FACING @ rot(0.3, -0.2, 0.4), [0.06, 0.04, 0.3])
    ideal = scene([(3, T)])
    u, v = np.meshgrid(np.arange(640, dtype=float), np.arange(480, dtype=float))
    src = INTR.to_pixels(lens.normalize(np.stack([u, v], axis=-1))).astype(np.float32)
    image = cv2.remap(ideal, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderValue=BACKGROUND)
    tag = detect_tags(image, "apriltag", "36h11", intrinsics=lens, tag_size=SIZE)[0]
    assert np.abs(tag.corners_px - project(T, lens)).max() < 0.3
    assert np.linalg.norm(tag.T_camera_tag[:3, 3] - T[:3, 3]) < 1e-3
    assert rotation_error_deg(tag.T_camera_tag[:3, :3], T[:3, :3]) < 0.5
    plain = detect_tags(image, "apriltag", "36h11", intrinsics=INTR, tag_size=SIZE)[0]  # the lens ignored
    assert np.linalg.norm(plain.T_camera_tag[:3, 3] - T[:3, 3]) > 3e-3


def test_two_tags_both_found_sorted_by_id():
    T1, T2 = pose(FACING, [-0.05, 0.0, 0.35]), pose(FACING @ rot(0.2, 0.0, 0.5), [0.05, 0.01, 0.35])
    tags = detect_tags(scene([(11, T1), (4, T2)]), "apriltag", "36h11", intrinsics=INTR, tag_size=SIZE)
    assert [t.id for t in tags] == [4, 11]
    for tag, T in zip(tags, (T2, T1)):
        assert np.abs(tag.corners_px - project(T)).max() < 0.3
        assert np.linalg.norm(tag.T_camera_tag[:3, 3] - T[:3, 3]) < 1e-3


def test_blank_image_and_other_family_give_nothing():
    assert detect_tags(np.full((240, 320), 128, np.uint8), "apriltag", "36h11") == []
    image = scene([(3, POSES["facing"])])
    assert detect_tags(image, "aruco", "4X4_50") == []
    tag = detect_tags(image, "apriltag", "36h11")[0]   # no intrinsics, no size: no pose
    assert tag.T_camera_tag is None and tag.to_dict()["T_camera_tag"] is None


def test_colour_image_and_unknown_names():
    colour = cv2.cvtColor(scene([(3, POSES["facing"])]), cv2.COLOR_GRAY2BGR)
    assert [t.id for t in detect_tags(colour, "apriltag", "36H11")] == [3]
    with pytest.raises(ValueError, match="apriltag family '36h12'"):
        detect_tags(colour, "apriltag", "36h12")
    with pytest.raises(ValueError, match="tag kind 'qr'"):
        dictionary("qr", "36h11")
    with pytest.raises(ValueError, match="tag size"):
        detect_tags(colour, "apriltag", "36h11", intrinsics=INTR, tag_size=-1.0)
    assert {f for f in APRILTAG_FAMILIES} == {"16h5", "25h9", "36h10", "36h11"}


def test_render_tag_quiet_zone_and_checks():
    img = render_tag("apriltag", "36h11", 0, 80)      # 8 cells of 10 px, 2 white cells around
    assert img.shape == (120, 120) and img.dtype == np.uint8
    assert (img[:20] == 255).all() and (img[:, -20:] == 255).all()
    assert (img[20:30, 20:100] == 0).all()              # the black border row
    assert [t.id for t in detect_tags(img, "apriltag", "36h11")] == [0]
    assert render_tag("apriltag", "36h11", 0, 101).shape == (151, 151)
    with pytest.raises(ValueError, match="at least"):
        render_tag("apriltag", "36h11", 0, 7)
    with pytest.raises(ValueError, match="tag id"):
        render_tag("aruco", "4X4_50", 50, 60)


# ---------------------------------------------------------------- polygon moments

POLYGONS = {
    "quad": np.array([[10.3, 12.1], [61.7, 8.4], [70.2, 55.9], [14.8, 49.3]]),
    "concave": np.array([[5.0, 5.0], [60.0, 10.0], [30.0, 25.0], [55.0, 60.0], [8.0, 45.0]]),
    "triangle": np.array([[0.0, 0.0], [40.0, 0.0], [0.0, 30.0]]),
}


@pytest.mark.parametrize("name", POLYGONS)
def test_polygon_moments_match_cv2_moments_of_the_contour(name):
    v = POLYGONS[name]
    m = cv2.moments(v.astype(np.float32).reshape(-1, 1, 2))
    raw = polygon_moments(v, 3)
    mu = polygon_moments(v, 3, central=True)
    for p in range(4):
        for q in range(4 - p):
            assert raw[p, q] == pytest.approx(m[f"m{p}{q}"], rel=1e-5)
            if p + q >= 2:
                assert mu[p, q] == pytest.approx(m[f"mu{p}{q}"], rel=1e-4, abs=1e-6 * m["m00"] ** (1 + (p + q) / 2))
    assert polygon_moments(v[::-1], 3) == pytest.approx(raw)   # either orientation


def inside(v: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The even–odd rule: is each point (x, y) inside the polygon v?"""
    out = np.zeros(x.shape, bool)
    for (xa, ya), (xb, yb) in zip(v, np.roll(v, -1, axis=0)):
        if ya != yb:
            spans = (ya > y) != (yb > y)
            out ^= spans & (x < xa + (y - ya) * (xb - xa) / (yb - ya))
    return out


@pytest.mark.parametrize("name", POLYGONS)
def test_polygon_moments_match_a_fine_rasterisation_to_order_6(name):
    """The filled polygon sampled at the centres of a 1/S grid: Σ x^p y^q / S² within 1e-3 of m_pq."""
    v = POLYGONS[name]
    S = 12
    g = (np.arange(int(v.max() * S) + 1) + 0.5) / S
    x, y = np.meshgrid(g, g)
    keep = inside(v, x, y)
    x, y = x[keep], y[keep]
    raw = polygon_moments(v, 6)
    for p in range(7):
        for q in range(7 - p):
            sampled = float(np.sum(x ** p * y ** q)) / S ** 2
            assert sampled == pytest.approx(raw[p, q], rel=1e-3)
    scale = np.abs(v).max()
    mu = polygon_moments(v, 6, central=True)
    assert mu == pytest.approx(central_from_raw(raw), rel=1e-6, abs=1e-9 * raw[0, 0] * scale ** 6)


def test_polygon_moments_checks():
    with pytest.raises(ValueError, match="n ≥ 3"):
        polygon_moments([[0, 0], [1, 1]], 2)
    with pytest.raises(ValueError, match="order"):
        polygon_moments(POLYGONS["quad"], 9)
    with pytest.raises(ValueError, match="NaN"):
        polygon_moments([[0, 0], [1, math.nan], [0, 1]], 2)
    assert not polygon_moments([[0, 0], [1, 1], [2, 2]], 3, central=True).any()  # no area


# ---------------------------------------------------------------- tag features

def test_tag_features_are_the_normalized_quadrilaterals():
    T = POSES["tilted"]
    corners = project(T)
    intr = CameraIntrinsics(600.0, 560.0, 319.5, 239.5, 640, 480)
    f = tag_features(Tag(3, corners, T), intr, order=4)
    assert f.valid
    mu_px = polygon_moments(corners, 4, central=True)
    raw_px = polygon_moments(corners, 1)
    assert f.a == pytest.approx(raw_px[0, 0] / (intr.fx * intr.fy), rel=1e-12)
    assert f.m00 == pytest.approx(raw_px[0, 0])
    assert f.xg == pytest.approx((raw_px[1, 0] / raw_px[0, 0] - intr.cx) / intr.fx, rel=1e-12)
    assert f.yg == pytest.approx((raw_px[0, 1] / raw_px[0, 0] - intr.cy) / intr.fy, rel=1e-12)
    for p in range(5):
        for q in range(5 - p):
            if p + q >= 2:
                expected = mu_px[p, q] / (intr.fx ** (p + 1) * intr.fy ** (q + 1))
                assert f.central[p, q] == pytest.approx(expected, rel=1e-9, abs=1e-14)
    assert f.mu[0] == pytest.approx(f.central[2, 0]) and f.mu[3] == pytest.approx(f.central[3, 0])
    assert f.corners == pytest.approx(intr.normalize(corners))
    x, y = f.corners[:, 0], f.corners[:, 1]
    assert float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)) > 0   # vservo.vision.features' corner order
    assert f.bbox[0] <= corners[:, 0].min() and f.bbox[0] + f.bbox[2] - 1 >= corners[:, 0].max()
    assert f.tag_id == 3 and f.T_camera_target is T and f.corners_px == pytest.approx(corners)
    assert f.symmetric is True
    g = tag_features(Tag(3, corners), intr, order=3, corners=False)
    assert g.central is None and g.corners is None and g.T_camera_target is None
    flat = tag_features(Tag(5, np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])), intr)
    assert not flat.valid and "no area" in flat.reason and flat.tag_id == 5


def test_tag_features_with_a_lens_take_the_pixel_area_of_the_corners():
    lens = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480, (-0.25, 0.08, 0.0, 0.0))
    corners = project(POSES["tilted"], lens)
    f = tag_features(Tag(3, corners), lens, order=4)
    raw_px = polygon_moments(corners, 1)
    assert f.m00 == pytest.approx(raw_px[0, 0]) and f.centroid_px[0] == pytest.approx(raw_px[1, 0] / raw_px[0, 0])
    undistorted = lens.normalize(corners)
    assert f.a == pytest.approx(polygon_moments(undistorted, 0)[0, 0], rel=1e-12)
    assert f.central == pytest.approx(polygon_moments(undistorted, 4, central=True), rel=1e-9, abs=1e-15)


def random_polygon(rng, n: int) -> np.ndarray:
    """A simple (star-shaped) polygon of n vertices: sorted angles, random radii, somewhere in a 600 px frame."""
    angles = np.sort(rng.uniform(0.0, 2 * math.pi, n))
    radii = rng.uniform(5.0, 60.0, n)
    return rng.uniform(0.0, 600.0, 2) + np.column_stack([radii * np.cos(angles), radii * np.sin(angles)])


@pytest.mark.parametrize("n", [3, 4, 5, 9])
def test_polygon_moments_agree_with_vservo_synthetic(n):
    """The compiled Green's theorem against `vservo.vision.synthetic.polygon_moments` (numpy, its own sums), on
    random polygons (and the concave one of POLYGONS), every order up to MAX_ORDER, either orientation;
    the central moments against `central_from_raw` of those raw moments, taken about the centroid."""
    from vservo.vision.synthetic import polygon_moments as moments_dict
    rng = np.random.default_rng(n)
    for v in [random_polygon(rng, n) for _ in range(5)] + ([POLYGONS["concave"]] if n == 5 else []):
        scale = np.abs(v).max()
        raw = polygon_moments(v[::-1] if rng.random() < 0.5 else v, MAX_ORDER)
        for key, value in moments_dict(v, MAX_ORDER).items():
            p, q = int(key[1]), int(key[2])
            assert raw[p, q] == pytest.approx(value, rel=1e-12, abs=1e-12 * raw[0, 0] * scale ** (p + q))
        centred = v - raw[[1, 0], [0, 1]] / raw[0, 0]
        shifted = moments_dict(centred, MAX_ORDER)
        reference = central_from_raw(np.array([[shifted.get(f"m{p}{q}", 0.0) for q in range(MAX_ORDER + 1)]
                                               for p in range(MAX_ORDER + 1)]))
        size = np.abs(centred).max()
        orders = np.add.outer(np.arange(MAX_ORDER + 1), np.arange(MAX_ORDER + 1))
        assert np.all(np.abs(polygon_moments(v, MAX_ORDER, central=True) - reference)
                      <= 1e-11 * raw[0, 0] * size ** orders)


@pytest.mark.parametrize("roll_deg", [-170.0, -95.0, -30.0, 0.0, 45.0, 89.0, 135.0])
def test_tag_alpha_follows_the_tags_roll_mod_pi(roll_deg):
    """A facing tag rolled by θ about the optical axis: α = θ modulo π, from the tag's own x axis."""
    T = pose(FACING @ rot(0.0, 0.0, math.radians(roll_deg)), [0.01, 0.0, 0.3])
    f = tag_features(Tag(0, project(T)), INTR)
    # the tag's x axis turns by −θ on the screen (y down) for a roll θ about its z (towards the camera)
    wrapped = math.remainder(f.alpha + math.radians(roll_deg), math.pi)
    assert abs(wrapped) < 1e-9


@pytest.mark.parametrize("name", ["facing", "tilted", "tilted-more"])
def test_tag_alpha_row_matches_finite_differences(name):
    """α̇ = L_α v_c: the camera moved by exp(±h e_k) (T_camera_tag ← exp(∓h e_k)·T_camera_tag)."""
    from rigmodel.frames import se3_exp
    T = POSES[name]
    f = tag_features(Tag(0, project(T), T), INTR)
    row = tag_alpha_row(f)
    h = 1e-6
    for k in range(6):
        step = np.zeros(6)
        step[k] = h
        alphas = [tag_features(Tag(0, project(se3_exp(-sign * step) @ T)), INTR).alpha for sign in (1, -1)]
        assert math.remainder(alphas[0] - alphas[1], math.pi) / (2 * h) == pytest.approx(row[k], abs=1e-5)
    if name == "facing":   # parallel: the depth alone gives the same row, ∂α/∂ω_z = −1
        plain = tag_alpha_row(replace(f, T_camera_target=None), depth=T[2, 3])
        assert plain == pytest.approx(row, abs=1e-9) and row[5] == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="depth"):
        tag_alpha_row(replace(f, T_camera_target=None))
