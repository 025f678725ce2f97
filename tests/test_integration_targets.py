"""Targets in the servo: the settings that name them (recorded, checked by meaning), the full-turn α of a target
that is not centrally symmetric and of a tag, the tag's features in the law, the pipeline built from a spec."""
import math
import subprocess
import sys

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from vservo.loop.pipeline import build_pipeline
from vservo.settings import DEFAULTS, ServoSettings, SettingsError
from vservo.vision.control import VisualServoLaw
from vservo.vision.features import central_from_raw, features_from_central, mu_tuple
from vservo.vision.markers import Tag, tag_features, tag_object_points
from vservo.vision.synthetic import facing_pose, polygon_moments, project, render_target, target_features
from vservo.vision.targets import RegionTarget
from vservo.vision.visual_features import TiltInvariants

INTR = CameraIntrinsics.from_fov(320, 240, 60.0)
#: A planar arrow along +x (the simulator's shape, `hal.sim.shapes.arrow_outline` of 6 × 4 cm), metres.
ARROW = np.array([[0.03, 0.0], [0.006, 0.02], [0.006, 0.008], [-0.03, 0.008], [-0.03, -0.008], [0.006, -0.008],
                  [0.006, -0.02]])


def arrow_features(T_camera_target, order: int = 5):
    """Exact features of the arrow seen from T_camera_target (polygon moments, normalized coordinates)."""
    xy = project(T_camera_target, np.hstack([ARROW, np.zeros((len(ARROW), 1))]))
    raw = np.zeros((order + 1, order + 1))
    for key, v in polygon_moments(xy, order).items():
        raw[int(key[1]), int(key[2])] = v
    mu = central_from_raw(raw)
    return features_from_central(float(raw[1, 0] / raw[0, 0]), float(raw[0, 1] / raw[0, 0]), float(raw[0, 0]),
                                 mu_tuple(mu), central=mu)


def tag_view(yaw: float, depth: float = 0.1, size: float = 0.05, tag_id: int = 0):
    """Tag features of a tag facing the camera at `depth`, turned by `yaw` about the optical axis (its pose:
    the ArUco tag frame, z towards the camera)."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[2, 3] = depth
    corners = INTR.to_pixels(project(T, tag_object_points(size)))
    return tag_features(Tag(tag_id, corners, T), INTR, order=4, corners=True)


# ------------------------------------------------------------------ settings
def test_a_target_and_law_are_recorded_and_read_back():
    s = ServoSettings(target="apriltag:36h11:0", tag_size=0.05, law="pbvs")
    assert s.features == "points"  # a tag's default: its 4 corners
    d = s.to_dict()
    assert (d["target"], d["tag_size"], d["law"], d["roi"]) == ("apriltag:36h11:0", 0.05, "pbvs", None)
    assert ServoSettings.from_recording(d).to_dict() == d
    region = ServoSettings(target="region", roi="10,20,30,40")
    assert (region.target, region.roi, region.polarity) == ("region:dark", (10, 20, 30, 40), "dark")
    assert ServoSettings.from_recording(region.to_dict()).roi == (10, 20, 30, 40)
    assert ServoSettings(target="region:light").polarity == "light"


def test_an_old_recording_means_the_untracked_region_and_the_image_law():
    old = ServoSettings.from_recording({"polarity": "dark", "task": "pose"})
    assert (old.target, old.roi, old.tag_size, old.law, old.features) == (None, None, None, "ibvs", "paper")
    assert (DEFAULTS.target, DEFAULTS.law, DEFAULTS.features) == (None, "ibvs", "moments")


@pytest.mark.parametrize("fields, field, words", [
    ({"law": "pbvs"}, "law", "needs a tag target"),
    ({"target": "apriltag:36h11", "law": "pbvs"}, "law", "without tag_size"),
    ({"target": "apriltag:36h11", "features": "moments"}, "features", "a tag is a square"),
    ({"target": "region", "tag_size": 0.05}, "tag_size", "applies to a tag target"),
    ({"tag_size": 0.05}, "tag_size", "no target is given"),
    ({"target": "apriltag:36h11", "tag_size": -1}, "tag_size", "in (0, 10]"),
    ({"target": "blob"}, "target", "'blob': unknown kind 'blob'"),
    ({"target": "region", "roi": "1,2"}, "roi", "give X,Y,W,H"),
    ({"target": 3}, "target", "must be null or a target spec"),
])
def test_refused_target_settings_name_the_field(fields, field, words):
    with pytest.raises(SettingsError) as err:
        ServoSettings(**fields)
    assert err.value.field == field and words in str(err.value), str(err.value)


def test_the_settings_parse_no_target_until_one_is_given():
    code = ("import sys, vservo.settings as s; s.ServoSettings(); "
            "print('vservo.vision.targets' in sys.modules, 'cv2' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


# ------------------------------------------------------------------ full-turn α in the law
@pytest.mark.parametrize("feature_set", ["moments", "paper"])
@pytest.mark.parametrize("degrees", [170.0, -170.0, 120.0, 30.0])
def test_a_non_symmetric_target_is_turned_back_the_shorter_way_over_the_whole_turn(feature_set, degrees):
    """The arrow rolled by θ about the optical axis: the α error is θ itself (not θ modulo 180°, which reads
    −10° for 170° and would turn the camera 190° the wrong way), ω_z follows its sign, and the derotated
    shape moments see no tilt (a pure roll asks for no ω_x, ω_y)."""
    desired = arrow_features(facing_pose(0.1))
    assert desired.symmetric is False
    law = VisualServoLaw(desired, 0.1, feature_set=feature_set)
    theta = math.radians(degrees)
    out = law.compute(arrow_features(facing_pose(0.1, yaw=theta)))
    assert out.valid and abs(out.error[-1] - theta) < 1e-9 and abs(out.moment_error[3] - theta) < 1e-9
    assert np.sign(out.v_c[5]) == np.sign(theta) and abs(out.v_c[5]) > 0.1
    if feature_set == "moments":
        assert np.abs(out.error[3:11]).max() < 1e-12  # the 8 shape moments
        assert np.abs(out.v_c[3:5]).max() < 1e-9 * abs(out.v_c[5])


def test_the_derotated_shape_moments_have_the_interaction_of_finite_differences():
    """L of [x_n, y_n, a_n, c21, c30, c31, c40 (re, im), α] of the arrow at a 170° roll, against the features' change when the
    camera moves by each twist axis for 1e-6 s."""
    from rigmodel.kinematics import rotation_exp
    law = VisualServoLaw(arrow_features(facing_pose(0.1)), 0.1)
    T0 = facing_pose(0.1, x=0.01, yaw=math.radians(170))
    f0 = arrow_features(T0)
    L = law.features.interaction(f0, "current")
    base = law.features.error(f0)
    h = 1e-6
    for k in range(6):
        M = np.eye(4)
        M[:3, :3] = rotation_exp(np.eye(6)[k, 3:] * h)
        M[:3, 3] = np.eye(6)[k, :3] * h
        moved = law.features.error(arrow_features(np.linalg.inv(M) @ T0))
        np.testing.assert_allclose((moved - base) / h, L[:, k], atol=2e-4, err_msg=f"twist axis {k}")


def test_the_rectangle_keeps_its_half_turn_resolution():
    """Centrally symmetric: 170° is −10° as before, s_x, s_y not derotated (today's law exactly)."""
    desired = target_features(facing_pose(0.1), order=4)
    law = VisualServoLaw(desired, 0.1)
    assert desired.symmetric and not law.features.alpha.full_turn and isinstance(law.features.tilt, TiltInvariants)
    out = law.compute(target_features(facing_pose(0.1, yaw=math.radians(170)), order=4))
    assert abs(out.error[-1] - math.radians(-10)) < 1e-9 and out.v_c[5] < 0


# ------------------------------------------------------------------ a tag in the law
@pytest.mark.parametrize("degrees", [170.0, -170.0, 60.0])
def test_a_tag_is_servoed_on_its_corners_in_their_own_order(degrees):
    """A tag rolled by θ: the points set matches its corners by their identity (the whole turn), α's error is
    θ and ω_z has its sign; the paper's set takes α's row from the corners (a square's moments have none)."""
    desired = tag_view(0.0)
    theta = math.radians(degrees)
    for name in ("points", "paper"):
        law = VisualServoLaw(desired, 0.1, feature_set=name)
        out = law.compute(tag_view(theta))
        assert out.valid and np.all(np.isfinite(out.v_c)), name
        assert abs(out.moment_error[3] - theta) < 1e-9 and np.sign(out.v_c[5]) == np.sign(theta), name


def test_a_square_tag_refuses_the_moment_set():
    with pytest.raises(ValueError, match="anisotropic"):
        VisualServoLaw(tag_view(0.0), 0.1, feature_set="moments")


# ------------------------------------------------------------------ the pipeline from a spec
def test_the_default_target_is_todays_extraction_and_a_spec_is_tracked():
    desired = render_target(INTR, facing_pose(0.10, yaw=0.3))
    assert build_pipeline({"resolver": "pinv"}, INTR, 0.1, desired_image=desired).target is None
    tracked = build_pipeline({"resolver": "pinv", "target": "region", "roi": "100,60,120,120"}, INTR, 0.1,
                             desired_image=desired)
    assert isinstance(tracked.target, RegionTarget) and tracked.target.roi == (100, 60, 120, 120)
    assert tracked.target.reference is tracked.law.desired
    with pytest.raises(ValueError, match="not inside the 320×240 image"):
        build_pipeline({"resolver": "pinv", "target": "region", "roi": "300,60,120,120"}, INTR, 0.1,
                       desired_image=desired)


def test_a_tag_pipeline_takes_its_depth_from_the_tag_and_pbvs_its_pose():
    desired = tag_view(0.0, depth=0.12)
    ibvs = build_pipeline({"resolver": "pinv", "target": "apriltag:36h11:0", "tag_size": 0.05}, INTR, 0.3,
                          desired_features=desired)
    assert ibvs.law.feature_set == "points" and ibvs.law.depth == pytest.approx(0.12)
    pbvs = build_pipeline({"resolver": "pinv", "target": "apriltag:36h11:0", "tag_size": 0.05, "law": "pbvs"},
                          INTR, 0.3, desired_features=desired)
    assert pbvs.law.feature_set == "pbvs"
    out = pbvs.law.compute(tag_view(math.radians(170), depth=0.12))  # θu: the camera's roll, −170°
    assert out.valid and out.v_c[5] > 0 and abs(out.error[5] + math.radians(170)) < 1e-9
