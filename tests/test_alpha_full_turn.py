"""Full-turn orientation (vservo.vision.features.full_turn_alpha): non-symmetric shapes rotated over the whole turn
are recovered to 0.5°, a centrally symmetric rectangle stays modulo 180° and is flagged symmetric."""
import math

import cv2
import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from vservo.vision.features import Features, asymmetry, extract_features, full_turn_alpha, is_symmetric

INTR = CameraIntrinsics.from_fov(320, 240, 60.0)
L_SHAPE = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 2], [0, 2]], float)
ARROW = np.array([[0, -0.5], [2, -0.5], [2, -1.2], [3.2, 0], [2, 1.2], [2, 0.5], [0, 0.5]], float)
RECTANGLE = np.array([[0, 0], [3, 0], [3, 2], [0, 2]], float)


def draw(polygon, degrees: float, scale: float, centre=(160.0, 120.0), shape=(240, 320), supersample: int = 8):
    """A dark polygon on a light background, its vertex centroid at `centre` (pixels), turned by `degrees`
    (image axes, y down: clockwise on the screen), rendered at 1/`supersample` px and area-averaged."""
    t = math.radians(degrees)
    rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    pts = (polygon - polygon.mean(axis=0)) @ rot.T * scale + centre
    k = supersample
    img = np.full((shape[0] * k, shape[1] * k), 220, np.uint8)
    cv2.fillPoly(img, [np.round(((pts + 0.5) * k - 0.5) * 16).astype(np.int32)], 30, cv2.LINE_8, 4)
    return cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def _turn_error(measured: float, truth: float, period: float = 360.0) -> float:
    return abs((measured - truth + period / 2) % period - period / 2)


@pytest.mark.parametrize("polygon, weights", [(L_SHAPE, "binary"), (ARROW, "binary"), (ARROW, "coverage")])
def test_non_symmetric_shape_recovered_over_the_whole_turn(polygon, weights):
    ref = extract_features(draw(polygon, 20.0, 28.0), INTR, weights=weights)
    assert ref.valid and ref.symmetric is False
    for turn in range(0, 360, 15):
        f = extract_features(draw(polygon, 20.0 + turn, 28.0, centre=(150.3, 125.6)), INTR, weights=weights)
        assert f.valid and f.symmetric is False, (turn, f.reason)
        theta = math.degrees(full_turn_alpha(f, ref) - ref.alpha)
        assert -180.0 < theta <= 180.0
        assert _turn_error(theta, turn) < 0.5, (turn, theta)


def test_half_turn_alone_is_ambiguous_without_the_third_order():
    """The second-order α reads an arrow turned by 225° as 45°: what full_turn_alpha fixes."""
    ref = extract_features(draw(ARROW, 0.0, 28.0), INTR)
    f = extract_features(draw(ARROW, 225.0, 28.0), INTR)
    assert _turn_error(math.degrees(f.alpha - ref.alpha), 45.0) < 0.5
    assert _turn_error(math.degrees(full_turn_alpha(f, ref) - ref.alpha), -135.0) < 0.5


def test_symmetric_rectangle_stays_modulo_180():
    ref = extract_features(draw(RECTANGLE, 10.0, 12.0), INTR)
    assert ref.symmetric is True and asymmetry(ref.mu, ref.a) < 1e-3
    for turn in range(0, 360, 15):
        f = extract_features(draw(RECTANGLE, 10.0 + turn, 12.0, centre=(155.2, 118.9)), INTR)
        assert f.valid and f.symmetric is True
        theta = math.degrees(full_turn_alpha(f, ref) - ref.alpha)
        assert -90.0 < theta <= 90.0 and _turn_error(theta, turn, 180.0) < 0.5, (turn, theta)


def test_symmetry_unknown_without_third_order_and_invalid_gives_nan():
    assert is_symmetric(None, 1.0) is None
    values = Features.from_values(0.0, 0.0, 0.01, 0.3)
    assert values.symmetric is None
    assert full_turn_alpha(values, values) == pytest.approx(0.3)  # no third order: modulo π
    assert math.isnan(full_turn_alpha(Features.invalid("lost"), values))


def test_to_dict_holds_the_new_fields_as_json_values():
    import json
    f = Features(0.0, 0.0, 0.01, 0.2, symmetric=False, tag_id=3, T_camera_target=np.eye(4),
                 corners_px=np.zeros((4, 2)))
    d = json.loads(json.dumps(f.to_dict()))
    assert d["symmetric"] is False and d["tag_id"] == 3 and d["T_camera_target"][0] == [1, 0, 0, 0]
    assert d["corners_px"] == [[0, 0]] * 4


def test_the_symmetry_test_answers_a_python_bool_for_numpy_inputs():
    import numpy as np

    from vservo.vision.features import is_symmetric
    answer = is_symmetric(np.array([1e-3, 0.0, 5e-4, 0.0, 0.0, 0.0, 0.0]), np.float64(0.01))
    assert answer is True
