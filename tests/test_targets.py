"""vservo.vision.targets: specs, region tracking among clutter, ROI/reference acquisition, lost frames, dots:N,
tags (with a stand-in for vservo.vision.markers' detector)."""
import math

import cv2
import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from vservo.vision import synthetic as syn
from vservo.vision.features import Features, extract_features
from vservo.vision.targets import DotsTarget, RegionTarget, TagTarget, parse_roi, parse_target

INTR = CameraIntrinsics.from_fov(320, 240, 60.0)
L_SHAPE = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 2], [0, 2]], float) * 9.0
BAR = np.array([[0, 0], [3, 0], [3, 1.6], [0, 1.6]], float) * 9.0


def place(polygon, centre, degrees=0.0):
    """The polygon's vertices with their area centroid moved to `centre` (pixels), turned by `degrees`."""
    m = syn.polygon_moments(polygon, 1)
    c = np.array([m["m10"], m["m01"]]) / m["m00"]
    t = math.radians(degrees)
    rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    return (polygon - c) @ rot.T + centre


def scene(polygons, *, shape=(240, 320), background=215, level=35, k=8):
    """Dark polygons (pixels) on a light background, rendered at 1/k px and area-averaged (anti-aliased)."""
    img = np.full((shape[0] * k, shape[1] * k), background, np.uint8)
    for pts in polygons:
        cv2.fillPoly(img, [np.round(((np.asarray(pts) + 0.5) * k - 0.5) * 16).astype(np.int32)], level, cv2.LINE_8, 4)
    return cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def disc(centre, radius, n=48):
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.c_[centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)]


#: distractors of the target's polarity and size class, fixed in the image
CLUTTER = [place(BAR, (250, 60), 30), place(L_SHAPE, (260, 180), -60), place(BAR * 1.3, (60, 190), 80),
           place(L_SHAPE * 0.9, (70, 55), 150)]


def _truth(pts):
    m = syn.polygon_moments(pts, 1)
    return np.array([m["m10"], m["m01"]]) / m["m00"]


def test_clean_image_gives_extract_features_numbers():
    """Alone in the image, a tracked region's Features equal extract_features' (same moments), frame after frame."""
    target = RegionTarget()
    for i in range(5):
        img = syn.render_target(INTR, syn.facing_pose(0.3, x=0.002 * i, y=-0.001 * i, yaw=0.4 + 0.02 * i))
        for kwargs in ({"order": 4, "corners": True, "weights": "coverage"}, {}):
            got = target.measure(img, INTR, **kwargs)
            want = extract_features(img, INTR, **kwargs)
            assert got.valid and got == want
            if "order" in kwargs:
                np.testing.assert_array_equal(got.central, want.central)
                np.testing.assert_array_equal(got.corners, want.corners)


def test_tracked_among_clutter_from_a_roi():
    """A target among similar distractors, moving ~3 px per frame over 10 frames: extract_features refuses the
    scene (ambiguous), the ROI-acquired track follows the target, centroid within 0.5 px of the truth."""
    start = np.array([150.0, 110.0])
    frames = [place(L_SHAPE, start + i * np.array([3.0, 1.5]), 10 + 2 * i) for i in range(10)]
    assert "ambiguous" in extract_features(scene([frames[0], *CLUTTER]), INTR).reason
    target = RegionTarget(roi=(120, 85, 60, 50))
    for pts in frames:
        f = target.measure(scene([pts, *CLUTTER]), INTR)
        assert f.valid, f.reason
        assert np.linalg.norm(np.array(f.centroid_px) - _truth(pts)) < 0.5


def test_acquired_by_matching_the_reference():
    """Without a ROI, the desired Features pick the target (nearest in centroid, area, shape, orientation)."""
    reference = extract_features(scene([place(L_SHAPE, (160, 120), 0)]), INTR)
    pts = place(L_SHAPE, (175, 112), 12)
    f = RegionTarget(reference=reference).measure(scene([pts, *CLUTTER]), INTR)
    assert f.valid and np.linalg.norm(np.array(f.centroid_px) - _truth(pts)) < 0.5


def test_lost_when_occluded_then_found_again():
    target = RegionTarget(roi=(120, 85, 60, 50))
    pts = place(L_SHAPE, (150, 110), 0)
    assert target.measure(scene([pts, *CLUTTER]), INTR).valid
    lost = target.measure(scene(CLUTTER), INTR)  # the target hidden: only the distractors are left
    assert not lost.valid and "lost" in lost.reason and math.isnan(lost.xg)
    back = place(L_SHAPE, (153, 111), 3)
    f = target.measure(scene([back, *CLUTTER]), INTR)
    assert f.valid and np.linalg.norm(np.array(f.centroid_px) - _truth(back)) < 0.5
    target.reset()  # acquires again, from the ROI
    moved = place(L_SHAPE, (135, 100), 0)
    assert target.track is None
    f = target.measure(scene([moved, *CLUTTER]), INTR)
    assert f.valid and np.linalg.norm(np.array(f.centroid_px) - _truth(moved)) < 0.5
    assert "ambiguous" in RegionTarget().measure(scene([back, *CLUTTER]), INTR).reason  # no ROI: no choice


def test_a_larger_neighbour_is_not_taken_for_the_target():
    """A distractor twice as large moving into the window fails the size test; the target stays tracked."""
    target = RegionTarget(roi=(120, 85, 60, 50))
    for i in range(4):
        pts = place(BAR, (150, 110), 0)
        big = place(BAR * 1.5, (240 - 12 * i, 110), 0)  # 20 px apart at the end
        f = target.measure(scene([pts, big]), INTR)
        assert f.valid and np.linalg.norm(np.array(f.centroid_px) - _truth(pts)) < 0.5


def test_roi_is_checked():
    with pytest.raises(ValueError, match="not inside"):
        RegionTarget(roi=(300, 10, 40, 40)).measure(scene([place(BAR, (150, 110))]), INTR)
    f = RegionTarget(roi=(0, 0, 40, 40)).measure(scene([place(BAR, (150, 110))]), INTR)
    assert not f.valid and "in the ROI" in f.reason
    for bad, match in [("1,2,3", "X,Y,W,H"), ("1,2,0,4", "≥ 1"), ("-1,2,3,4", "≥ 0"), ("a,b,c,d", "integers"),
                       ("1.5,2,3,4", "integers")]:
        with pytest.raises(ValueError, match=match):
            parse_roi(bad)


def test_dots_tracked_with_a_consistent_order():
    """dots:4 moving and turning over 6 frames among a distractor bar: the 4 centroids within 0.3 px in the
    order of the first frame, Features = the exact moments of their polygon."""
    target = parse_target("dots:4")
    assert target.spec == "dots:4:dark"
    first = None
    for i in range(6):
        t = math.radians(4 * i)
        rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        centres = (np.array([[-30, -20], [30, -20], [30, 20], [-30, 20]], float) @ rot.T + (150 + 2 * i, 120 - i))
        f = target.measure(scene([disc(c, 6) for c in centres] + [place(BAR, (270, 200), 20)]), INTR, corners=True)
        assert f.valid, f.reason
        truth = np.array([_truth(disc(c, 6)) for c in centres])
        if first is None:
            first = [int(np.argmin(np.linalg.norm(truth - p, axis=1))) for p in f.corners_px]
            assert sorted(first) == [0, 1, 2, 3] and first[0] == 0  # from the top-left, clockwise
        assert np.abs(f.corners_px - truth[first]).max() < 0.3
        np.testing.assert_allclose(INTR.to_pixels(f.corners), f.corners_px, atol=1e-9)
        poly = syn.polygon_moments(f.corners_px, 1)
        assert f.m00 == pytest.approx(poly["m00"]) and f.centroid_px[0] == pytest.approx(poly["m10"] / poly["m00"])


def test_dots_lost_and_too_few():
    centres = [(120, 100), (180, 100), (180, 140), (120, 140)]
    target = DotsTarget(4)
    assert target.measure(scene([disc(c, 6) for c in centres]), INTR).valid
    f = target.measure(scene([disc(c, 6) for c in centres[:3]]), INTR)
    assert not f.valid and "dot 4 of 4" in f.reason and "lost" in f.reason
    f = DotsTarget(4).measure(scene([disc(c, 6) for c in centres[:3]]), INTR)
    assert not f.valid and "found 3" in f.reason


@pytest.mark.parametrize("spec, canonical", [("region", "region:dark"), ("region:light", "region:light"),
                                             ("REGION:Dark", "region:dark"), ("dots:5:light", "dots:5:light"),
                                             ("apriltag:36h11", "apriltag:36h11"),
                                             ("apriltag:36h11:3", "apriltag:36h11:3"),
                                             ("aruco:4x4_50:7", "aruco:4X4_50:7")])
def test_specs_parse_to_their_canonical_form(spec, canonical):
    assert parse_target(spec).spec == canonical


def test_polarity_argument_fills_a_spec_without_one():
    assert parse_target("region", polarity="light").spec == "region:light"
    assert parse_target("dots:4", polarity="light").spec == "dots:4:light"


@pytest.mark.parametrize("spec, kwargs, match", [
    ("blob", {}, "unknown kind"), ("", {}, "target spec"), ("region:grey", {}, "region\\[:dark\\|light\\]"),
    ("region:dark:x", {}, "expected"), ("dots", {}, "number of dots"), ("dots:2", {}, "3 ≤ N"),
    ("dots:x", {}, "number of dots"), ("apriltag", {}, "FAMILY"), ("apriltag:99h9", {}, "unknown apriltag family '99h9'"),
    ("apriltag:36h11:-1", {}, "non-negative"), ("apriltag:36h11:587", {}, "ids 0–586"),
    ("aruco:5X5_1000x", {}, "unknown aruco dictionary"), ("aruco:APRILTAG_36h11", {}, "named apriltag"),
    ("region:dark", {"polarity": "light"}, "polarity given"), ("region", {"tag_size": 0.05}, "tag size applies"),
    ("apriltag:36h11", {"polarity": "dark"}, "polarity"), ("apriltag:36h11", {"tag_size": 0.0}, "positive"),
    ("apriltag:36h11", {"tag_size": float("nan")}, "positive"), ("apriltag:36h11", {"tag_size": 53}, "metres"),
    ("region", {"roi": "1,2,3"}, "X,Y,W,H"),
])
def test_bad_specs_are_refused_by_name(spec, kwargs, match):
    with pytest.raises(ValueError, match=match):
        parse_target(spec, **kwargs)


@pytest.fixture
def fake_markers(monkeypatch):
    """vservo.vision.markers with detect_tags returning the tags set in `markers.tags` (its calls in `markers.calls`)."""
    markers = pytest.importorskip("vservo.vision.markers")
    monkeypatch.setattr(markers, "tags", [], raising=False)
    monkeypatch.setattr(markers, "calls", [], raising=False)

    def detect_tags(image, kind, family, *, intrinsics=None, tag_size=None):
        markers.calls.append((kind, family, tag_size))
        return list(markers.tags)

    monkeypatch.setattr(markers, "detect_tags", detect_tags)
    return markers


def _square(c, s=20.0):
    return np.array([(c[0] - s, c[1] - s), (c[0] + s, c[1] - s), (c[0] + s, c[1] + s), (c[0] - s, c[1] + s)])


def test_tag_target_locks_on_the_only_tag_then_follows_its_id(fake_markers):
    image = np.full((240, 320), 128, np.uint8)
    T = np.eye(4)
    fake_markers.tags = [fake_markers.Tag(3, _square((100, 100)), T)]
    target = parse_target("apriltag:36h11", tag_size=0.05)
    f = target.measure(image, INTR)
    assert f.valid and f.tag_id == 3 and f.T_camera_target is T and f.corners_px.shape == (4, 2)
    assert fake_markers.calls[-1] == ("apriltag", "36h11", 0.05)
    fake_markers.tags = [fake_markers.Tag(5, _square((200, 100))), fake_markers.Tag(3, _square((110, 100)))]
    f = target.measure(image, INTR)
    assert f.valid and f.tag_id == 3 and f.centroid_px[0] == pytest.approx(110)
    fake_markers.tags = [fake_markers.Tag(5, _square((200, 100)))]
    f = target.measure(image, INTR)
    assert not f.valid and "tag 3" in f.reason and "seen: 5" in f.reason


def test_tag_target_several_tags_need_an_id_roi_or_reference(fake_markers):
    image = np.full((240, 320), 128, np.uint8)
    fake_markers.tags = [fake_markers.Tag(5, _square((200, 100))), fake_markers.Tag(3, _square((100, 100)))]
    f = parse_target("aruco:4X4_50").measure(image, INTR)
    assert not f.valid and "2 aruco:4X4_50 tags in view (ids 5, 3)" in f.reason
    assert parse_target("aruco:4X4_50:5").measure(image, INTR).tag_id == 5
    assert parse_target("aruco:4X4_50", roi="60,60,80,80").measure(image, INTR).tag_id == 3
    ref = Features(0.0, 0.0, 0.01, 0.0, tag_id=5)
    assert TagTarget("aruco", "4X4_50", reference=ref).measure(image, INTR).tag_id == 5
    assert not parse_target("aruco:4X4_50:9").measure(image, INTR).valid


def test_a_rendered_tag_is_found_with_its_corners_and_pose():
    """A rendered AprilTag (vservo.vision.markers.render_tag) pasted at a known place: its id, corners within 0.3 px,
    the depth of its pose from the tag size; a second tag in view then needs the ID."""
    markers = pytest.importorskip("vservo.vision.markers")
    image = np.full((240, 320), 160, np.uint8)
    tile = markers.render_tag("apriltag", "36h11", 3, 80)
    q = (tile.shape[0] - 80) // 2
    image[40:40 + tile.shape[0], 60:60 + tile.shape[1]] = tile
    f = parse_target("apriltag:36h11", tag_size=0.05).measure(image, INTR)
    assert f.valid and f.tag_id == 3, f.reason
    x0, y0 = 60 + q - 0.5, 40 + q - 0.5
    truth = np.array([[x0, y0], [x0 + 80, y0], [x0 + 80, y0 + 80], [x0, y0 + 80]])
    assert np.abs(f.corners_px - truth).max() < 0.3
    assert f.T_camera_target[2, 3] == pytest.approx(INTR.fx * 0.05 / 80, rel=0.01)
    other = markers.render_tag("apriltag", "36h11", 7, 60)
    image[130:130 + other.shape[0], 200:200 + other.shape[1]] = other
    assert "ids 3, 7" in parse_target("apriltag:36h11").measure(image, INTR).reason
    assert parse_target("apriltag:36h11:7").measure(image, INTR).tag_id == 7


def _lit_plate(level):
    """Four light dots on a plate of grey `level` (the lighting on it changes), the room around it at 60."""
    img = np.full((240, 320), 60, np.uint8)
    img[60:190, 80:250] = level
    plate = scene([disc(c, 5) for c in [(110, 90), (220, 90), (220, 160), (110, 160)]], background=0, level=220)
    return np.maximum(img, plate + 30)


def test_dots_follow_their_grey_level_as_the_light_changes():
    """The plate brightens from 60 to 170 grey levels: each frame's global threshold soon takes the plate for
    dots (every dot lost); the local threshold (the dots' and the plate's levels, vpDot2's rule) keeps them."""
    levels = range(60, 171, 10)
    local, global_ = DotsTarget(4, "light"), DotsTarget(4, "light", threshold="global")
    found = {"local": 0, "global": 0}
    truth = np.array([(110, 90), (220, 90), (220, 160), (110, 160)], float)
    for level in levels:
        img = _lit_plate(level)
        for name, target in (("local", local), ("global", global_)):
            f = target.measure(img, INTR)
            if f.valid and np.abs(f.corners_px - truth).max() < 0.3:
                found[name] += 1
    assert found == {"local": len(levels), "global": found["global"]} and found["global"] < len(levels) / 2, found


def test_small_dots_are_tracked_at_full_resolution():
    """Dots 6 px across at 640×480 (the default subsampling by 4 erases them after acquisition from a closer
    view): the factor follows the dots' size."""
    intr = CameraIntrinsics.from_fov(640, 480, 60.0)
    target = DotsTarget(4)
    for radius in (14, 12, 10, 8.5, 7, 6, 5, 4.2, 3.5, 3):
        centres = [(250, 200), (390, 200), (390, 300), (250, 300)]
        f = target.measure(scene([disc(c, radius) for c in centres], shape=(480, 640), k=4), intr)
        assert f.valid, (radius, f.reason)
        assert np.abs(f.corners_px - np.array(centres)).max() < 0.3


def test_region_with_the_local_threshold_follows_a_light_change():
    """A light target on a plate that brightens: the global threshold soon merges them (lost), the local one
    (RegionTarget(threshold="local")) keeps the target's centroid."""
    bar = place(BAR, (165, 125), 20)
    truth = _truth(bar)
    local, global_ = RegionTarget("light", threshold="local"), RegionTarget("light")
    found = {"local": 0, "global": 0}
    for level in range(60, 171, 10):
        img = np.full((240, 320), 60, np.uint8)
        img[60:190, 80:250] = level
        img = np.maximum(img, scene([bar], background=0, level=220) + 30)
        for name, target in (("local", local), ("global", global_)):
            f = target.measure(img, INTR)
            found[name] += bool(f.valid and np.linalg.norm(np.array(f.centroid_px) - truth) < 0.5)
    assert found["local"] == 12 and found["global"] < 6, found
