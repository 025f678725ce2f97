"""Feature extraction: rasterised polygons against their analytic (Green's theorem) moments, bad input."""
import math

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import invert_transform, se3_exp
from vservo.vision import synthetic as syn
from vservo.vision.features import AlphaTracker, Features, coverage_weights, extract_features, wrap_half_pi

INTR = CameraIntrinsics.from_fov(640, 480, 60.0)
SIZE = (0.08, 0.05)


def test_polygon_moments_of_a_rectangle():
    w, h = 3.0, 2.0
    m = syn.polygon_moments([[1, 1], [1 + w, 1], [1 + w, 1 + h], [1, 1 + h]][::-1])  # clockwise too
    assert m["m00"] == pytest.approx(w * h)
    assert m["m10"] / m["m00"] == pytest.approx(2.5) and m["m01"] / m["m00"] == pytest.approx(2.0)
    assert m["m20"] - m["m10"] ** 2 / m["m00"] == pytest.approx(w**3 * h / 12)
    assert m["m30"] == pytest.approx(((1 + w) ** 4 - 1) / 4 * h)  # ∫x³ dx dy


def test_rasterised_moments_match_analytic_to_subpixel():
    """Random poses: centroid within 0.2 px, area within 0.3 px of boundary (|Δm00|/perimeter), α within 0.2°."""
    rng = np.random.default_rng(0)
    worst = np.zeros(3)
    for _ in range(30):
        T = syn.facing_pose(rng.uniform(0.25, 0.4), x=rng.uniform(-0.03, 0.03), y=rng.uniform(-0.03, 0.03),
                            yaw=rng.uniform(-1.5, 1.5))
        f = extract_features(syn.render_target(INTR, T, size=SIZE), INTR)
        g = syn.target_features(T, SIZE)
        assert f.valid, f.reason
        px = syn.target_pixels(INTR, T, SIZE)
        perimeter = np.linalg.norm(px - np.roll(px, -1, axis=0), axis=1).sum()
        d_centroid = np.linalg.norm(np.array(f.centroid_px) - INTR.to_pixels([g.xg, g.yg]))
        d_area = abs(f.a - g.a) * INTR.fx * INTR.fy / perimeter
        worst = np.maximum(worst, [d_centroid, d_area, math.degrees(abs(wrap_half_pi(f.alpha - g.alpha)))])
    assert worst[0] < 0.2 and worst[1] < 0.3 and worst[2] < 0.2, worst


def test_colour_light_polarity_and_alpha_convention():
    T = syn.facing_pose(0.3, yaw=0.5)
    dark = extract_features(syn.render_target(INTR, T, size=SIZE, colour=(30, 40, 50), background=(200, 210, 220)),
                            INTR)
    light = extract_features(syn.render_target(INTR, T, size=SIZE, colour=230, background=20), INTR, polarity="light")
    assert dark.valid and light.valid
    assert dark.alpha == pytest.approx(0.5, abs=0.01) and light.alpha == pytest.approx(dark.alpha, abs=1e-3)
    wrong = extract_features(syn.render_target(INTR, T, size=SIZE, colour=230, background=20), INTR)
    assert not wrong.valid and "border" in wrong.reason  # the dark "target" is the background


def _two_blobs(second_scale):
    img = syn.render_target(INTR, syn.facing_pose(0.4, x=-0.06), size=SIZE)
    other = syn.render_target(INTR, syn.facing_pose(0.4, x=0.07), size=(SIZE[0] * second_scale, SIZE[1]))
    return np.minimum(img, other)


@pytest.mark.parametrize("image, reason", [
    (np.zeros((480, 640), np.uint8), "uniform"),
    (np.full((480, 640), 255, np.uint8), "uniform"),
    (np.full((480, 640), 0.5), "uniform"),
    (np.full((480, 640), np.nan), "NaN"),
    (np.zeros((480, 640), np.int32), "dtype"),
    (np.zeros((240, 320), np.uint8), "intrinsics"),
    (syn.render_target(INTR, syn.facing_pose(0.3, x=0.16), size=SIZE), "border"),
    (syn.render_target(INTR, syn.facing_pose(0.3), size=(0.05, 0.05)), "isotropic"),
    (_two_blobs(0.9), "ambiguous"),
])
def test_bad_images_are_invalid_with_reason(image, reason):
    f = extract_features(image, INTR)
    assert not f.valid and reason in f.reason
    assert all(math.isnan(v) for v in f.vector)


def test_too_small_target_is_invalid():
    f = extract_features(syn.render_target(INTR, syn.facing_pose(1.0), size=SIZE), INTR, min_area=2000)
    assert not f.valid and "too small" in f.reason and f.m00 > 0


def test_dominant_blob_is_chosen_over_a_small_one():
    f = extract_features(_two_blobs(0.3), INTR)
    g = syn.target_features(syn.facing_pose(0.4, x=-0.06), SIZE)
    assert f.valid and f.xg == pytest.approx(g.xg, abs=0.5 / INTR.fx)


@pytest.mark.parametrize("bad", [None, [[1, 2], [3, 4]], np.zeros((4, 4, 2), np.uint8), np.zeros((0, 5), np.uint8)])
def test_not_an_image_raises(bad):
    with pytest.raises(ValueError, match="image"):
        extract_features(bad, INTR)


def test_distorted_camera_undistorts_before_measuring():
    intr = CameraIntrinsics(INTR.fx, INTR.fy, INTR.cx, INTR.cy, 640, 480, (-0.25, 0.08, 0.0, 0.0))
    T = syn.facing_pose(0.3, x=0.03, y=0.02, yaw=0.3)
    f = extract_features(syn.render_target(intr, T, size=SIZE), intr)
    g = syn.target_features(T, SIZE)
    assert f.valid and abs(f.xg - g.xg) * INTR.fx < 1.0 and abs(f.yg - g.yg) * INTR.fy < 1.0


def test_alpha_tracker_unwraps_modulo_pi():
    truth = np.linspace(0.0, 4.0, 41)
    tracker = AlphaTracker()
    out = [tracker.update(float(wrap_half_pi(a))) for a in truth]
    np.testing.assert_allclose(out, truth, atol=1e-12)
    assert math.isnan(tracker.update(float("nan"))) and tracker.update(float(wrap_half_pi(4.05))) == pytest.approx(4.05)


def test_wrap_half_pi_range():
    a = np.array([np.pi / 2, -np.pi / 2, 3 * np.pi / 2, 0.1 + 5 * np.pi])
    np.testing.assert_allclose(wrap_half_pi(a), [np.pi / 2, np.pi / 2, np.pi / 2, 0.1], atol=1e-12)


def test_polygon_moments_of_higher_order():
    w, h = 3.0, 2.0
    m = syn.polygon_moments([[1, 1], [1 + w, 1], [1 + w, 1 + h], [1, 1 + h]], order=5)
    assert m["m40"] == pytest.approx(((1 + w) ** 5 - 1) / 5 * h)  # ∫x⁴ dx dy
    assert m["m23"] == pytest.approx(((1 + w) ** 3 - 1) / 3 * ((1 + h) ** 4 - 1) / 4)
    assert len(m) == 21
    with pytest.raises(ValueError, match="order"):
        syn.polygon_moments([[0, 0], [1, 0], [0, 1]], order=9)


def _tilted_pose(rng):
    """A view tilted up to 0.2 rad, the target well inside the 640×480 image."""
    return (invert_transform(se3_exp([0.0, 0.0, 0.0, *rng.uniform(-0.2, 0.2, 2), 0.0]))
            @ syn.facing_pose(rng.uniform(0.3, 0.36), x=rng.uniform(-0.01, 0.01), y=rng.uniform(-0.01, 0.01),
                              yaw=rng.uniform(-1.5, 1.5)))


def test_order_4_moments_and_corners_against_analytic():
    """Anti-aliased renders of tilted views, coverage weights: central moments up to order 4 within 3 % of
    a·r^(p+q) (r the radius of gyration; the rasteriser's polygon fill is ~⅛ px generous), corners within
    0.5 px."""
    rng = np.random.default_rng(3)
    for _ in range(10):
        T = _tilted_pose(rng)
        f = extract_features(syn.render_target(INTR, T, size=SIZE), INTR, order=4, corners=True, weights="coverage")
        g = syn.target_features(T, SIZE, order=4)
        assert f.valid and f.central.shape == (5, 5) and f.order == 4
        r = math.sqrt((g.central[2, 0] + g.central[0, 2]) / g.a)  # the region's radius of gyration
        for p, q in [(p, s - p) for s in range(2, 5) for p in range(s + 1)]:
            assert abs(f.central[p, q] - g.central[p, q]) < 0.03 * g.a * r ** (p + q), (p, q)
        px, truth = INTR.to_pixels(f.corners), INTR.to_pixels(g.corners)
        assert min(np.abs(np.roll(px, -k, axis=0) - truth).max() for k in range(4)) < 0.5


def test_coverage_weights_follow_the_edge_below_a_pixel():
    """Parallel views of the rectangle (true c30 = 0) at random sub-pixel offsets, rendered at 1/8 px: the tilt
    the third-order invariants s_x, s_y stand for scatters several times less with coverage weights
    than with the binary mask (which rounds every edge pixel); on a two-level image they are the mask."""
    from vservo.vision.visual_features import TiltInvariants
    intr = CameraIntrinsics(fx=250.0, fy=250.0, cx=159.5, cy=119.5, width=320, height=240)
    size = (0.06, 0.04)
    tilt = TiltInvariants(syn.target_features(syn.facing_pose(0.1, yaw=1.5), size, order=4), 0.1)
    C_inv = np.linalg.inv(tilt.L_star[:, 3:5])
    rng = np.random.default_rng(5)
    seen = {"binary": [], "coverage": []}
    for _ in range(20):
        T = syn.facing_pose(rng.uniform(0.097, 0.103), x=rng.uniform(-2e-3, 2e-3), y=rng.uniform(-2e-3, 2e-3),
                            yaw=1.5 + rng.uniform(-0.05, 0.05))
        image = syn.render_target(intr, T, size=size, supersample=8)
        for w in seen:
            seen[w].append(np.degrees(np.linalg.norm(C_inv @ tilt.value(extract_features(image, intr, order=4,
                                                                                         weights=w)))))
    assert np.max(seen["coverage"]) < 0.5 * np.max(seen["binary"]), seen
    assert np.median(seen["coverage"]) < 0.2 * np.median(seen["binary"]), seen
    mask = (syn.render_target(INTR, syn.facing_pose(0.3), size=SIZE, supersample=1) < 128).astype(np.uint8)
    grey = np.where(mask > 0, 40, 210).astype(np.uint8)
    np.testing.assert_array_equal(coverage_weights(grey, mask), mask)
    with pytest.raises(ValueError, match="weights"):
        extract_features(grey, INTR, weights="grey")
    with pytest.raises(ValueError, match="order"):
        extract_features(grey, INTR, order=2)


def test_from_values_checks():
    with pytest.raises(ValueError, match="area"):
        Features.from_values(0.0, 0.0, -1.0, 0.0)


def test_cli_features_json_and_plot(tmp_path, capsys):
    import json

    import cv2

    from vservo.cli import main
    path, plot = tmp_path / "t.png", tmp_path / "p.png"
    cv2.imwrite(str(path), syn.render_target(INTR, syn.facing_pose(0.3, yaw=0.4), size=SIZE))
    assert main(["features", str(path), "--json", "--plot", str(plot)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["features"]["valid"] and out["features"]["alpha_deg"] == pytest.approx(22.9, abs=0.3)
    assert plot.stat().st_size > 0
    assert main(["features", str(tmp_path / "missing.png")]) == 2
    assert main(["features", str(path), "--intrinsics", "1,2,3"]) == 2
