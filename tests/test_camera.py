"""CameraIntrinsics: validation, FOV constructor, pixel ↔ normalized round trips (with distortion)."""
import dataclasses
import math

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics, implausible


def test_from_fov_focal_and_centre():
    intr = CameraIntrinsics.from_fov(640, 480, 60.0)
    assert intr.fx == pytest.approx(320 / math.tan(math.radians(30)))
    assert intr.fy == intr.fx and (intr.cx, intr.cy) == (319.5, 239.5)
    # the image's left edge (u = −0.5) is at the half field of view
    assert math.degrees(math.atan(-intr.normalize([-0.5, 239.5])[0])) == pytest.approx(30.0)


def test_positional_order_frozen_and_matrix():
    intr = CameraIntrinsics(500.0, 510.0, 320.0, 240.0, 640, 480)
    with pytest.raises(dataclasses.FrozenInstanceError):
        intr.fx = 1.0
    np.testing.assert_array_equal(intr.matrix, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])


@pytest.mark.parametrize("kw, field", [({"fx": -1.0}, "fx"), ({"width": 0}, "width"),
                                       ({"cy": float("nan")}, "cy"), ({"dist": (0.1, 0.2)}, "dist")])
def test_bad_values_name_the_field(kw, field):
    args = dict(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    args.update(kw)
    with pytest.raises(ValueError, match=field):
        CameraIntrinsics(**args)


@pytest.mark.parametrize("dist", [(), (-0.2, 0.05, 0.001, -0.002, 0.0)])
def test_round_trip(dist):
    intr = CameraIntrinsics(500.0, 480.0, 321.0, 239.0, 640, 480, dist)
    uv = np.random.default_rng(0).uniform([20, 20], [620, 460], size=(50, 2))
    np.testing.assert_allclose(intr.to_pixels(intr.normalize(uv)), uv, atol=1e-3)


def test_distortion_moves_points_and_undistorts_image():
    intr = CameraIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480, (-0.3, 0.1, 0.0, 0.0))
    ideal = np.array([0.4, 0.3])
    assert np.linalg.norm(intr.to_pixels(ideal) - (ideal * 500 + (319.5, 239.5))) > 5.0
    image = np.zeros((480, 640), np.uint8)
    assert intr.undistort_image(image).shape == image.shape
    assert CameraIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480, (0, 0, 0, 0)).dist == ()


def test_dict_round_trip():
    intr = CameraIntrinsics.from_fov(320, 240, 50.0)
    assert CameraIntrinsics.from_dict(intr.to_dict()) == intr
    with pytest.raises(ValueError, match="cx"):
        CameraIntrinsics.from_dict({"fx": 1, "fy": 1, "cy": 1, "width": 2, "height": 2})


@pytest.mark.parametrize("intr, quantity, why", [
    (CameraIntrinsics(1e308, 500, 320, 240, 640, 480), "fx", "field of view"),
    (CameraIntrinsics(500, 0.5, 320, 240, 640, 480), "fy", "field of view"),
    (CameraIntrinsics(500, 500, 700, 240, 640, 480), "cx", "outside the 640×480 image"),
    (CameraIntrinsics(500, 500, 320, -3, 640, 480), "cy", "outside the 640×480 image"),
    (CameraIntrinsics(500, 500, 320, 240, 640, 480, (1e30, 0, 0, 0)), "dist", "k1 1e+30"),
    (CameraIntrinsics(500, 500, 320, 240, 640, 480, (-1.0, 0, 0, 0)), "dist", "folds back"),
])
def test_implausible_names_what_no_camera_has(intr, quantity, why):
    problem = implausible(intr)
    assert problem is not None and problem[0] == quantity and why in problem[1], problem


@pytest.mark.parametrize("dist", [(), (-0.2651, -0.0467, 0.0018, -0.0003, 0.2523), (0.0, 0.0, 0.001, -0.0008),
                                  (2.1, 0.5, 0, 0, 0.01, 2.4, 1.0, 0.1), (-0.28, 0.07, 0, 0)])
def test_real_lenses_are_plausible(dist):
    assert implausible(CameraIntrinsics(536.0, 536.0, 342.4, 235.5, 640, 480, dist)) is None
    assert implausible(CameraIntrinsics.from_fov(640, 480, 120.0)) is None
