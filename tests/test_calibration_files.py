"""Calibration files: OpenCV FileStorage YAML/XML and ROS camera_info intrinsics, hand–eye, flange poses."""
import copy
import dataclasses
import json
import logging

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from rigmodel import calibration_files as cf
from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import DEFAULT_HAND_EYE
from vservo.commands.features import parse_intrinsics as features_parse_intrinsics

OPENCV4_YAML = """%YAML:1.0
---
calibration_time: "Tue 04 Jun 2024 10:12:31 CEST"
nr_of_frames: 21
image_width: 640
image_height: 480
board_width: 9
board_height: 6
square_size: 2.5000000000000000e+01
flags: 0
fisheye_model: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 6.1247113200000001e+02, 0., 3.1823399999999998e+02, 0.,
       6.1033510000000001e+02, 2.4271299999999999e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -2.1340000000000001e-01, 8.7599999999999997e-02,
       1.1999999999999999e-03, -6.9999999999999999e-04,
       -1.5200000000000000e-02 ]
avg_reprojection_error: 2.1834000000000001e-01
"""

OPENCV_XML = """<?xml version="1.0"?>
<opencv_storage>
<image_width>640</image_width>
<image_height>480</image_height>
<camera_matrix type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    612.471132 0. 318.234 0. 610.3351 242.713 0. 0. 1.</data></camera_matrix>
<distortion_coefficients type_id="opencv-matrix">
  <rows>1</rows>
  <cols>8</cols>
  <dt>d</dt>
  <data>
    -0.2134 0.0876 0.0012 -0.0007 -0.0152 0.01 0.002 -0.003</data></distortion_coefficients>
</opencv_storage>
"""

ROS = {
    "image_width": 640, "image_height": 480, "camera_name": "eye_in_hand",
    "camera_matrix": {"rows": 3, "cols": 3, "data": [612.471132, 0.0, 318.234, 0.0, 610.3351, 242.713, 0.0, 0.0, 1.0]},
    "distortion_model": "plumb_bob",
    "distortion_coefficients": {"rows": 1, "cols": 5, "data": [-0.2134, 0.0876, 0.0012, -0.0007, -0.0152]},
    "rectification_matrix": {"rows": 3, "cols": 3, "data": [1, 0, 0, 0, 1, 0, 0, 0, 1]},
    "projection_matrix": {"rows": 3, "cols": 4, "data": [600.0, 0, 318.0, 0, 0, 601.0, 242.0, 0, 0, 0, 1, 0]},
}
EXPECTED = CameraIntrinsics(612.471132, 610.3351, 318.234, 242.713, 640, 480,
                            (-0.2134, 0.0876, 0.0012, -0.0007, -0.0152))


def _write_ros(tmp_path, doc, name="camera.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_reads_opencv4_calibration_yaml(tmp_path):
    path = tmp_path / "out_camera_data.yml"
    path.write_text(OPENCV4_YAML)
    assert cf.load_intrinsics(path) == EXPECTED


def test_reads_opencv_xml_with_rational_model(tmp_path):
    path = tmp_path / "camera.xml"
    path.write_text(OPENCV_XML)
    intr = cf.load_intrinsics(path)
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (612.471132, 610.3351, 318.234, 242.713,
                                                                            640, 480)
    assert intr.dist == (-0.2134, 0.0876, 0.0012, -0.0007, -0.0152, 0.01, 0.002, -0.003)


def test_reads_a_file_written_by_cv2_filestorage(tmp_path):
    """As OpenCV's calibration writes it: K and a 5×1 distortion Mat (independent of save_intrinsics)."""
    path = tmp_path / "fs.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", EXPECTED.matrix)
    fs.write("distortion_coefficients", np.array(EXPECTED.dist).reshape(5, 1))
    fs.release()
    assert cf.load_intrinsics(path) == EXPECTED


def test_reads_ros_camera_info(tmp_path):
    assert cf.load_intrinsics(_write_ros(tmp_path, ROS)) == EXPECTED
    rational = copy.deepcopy(ROS)
    rational["distortion_model"] = "rational_polynomial"
    rational["distortion_coefficients"] = {"rows": 1, "cols": 8, "data": [-0.2, 0.08, 0.001, 0.0, 0.01, 0.1, 0.02, 0.0]}
    assert len(cf.load_intrinsics(_write_ros(tmp_path, rational)).dist) == 8


@pytest.mark.parametrize("dist", [(), (-0.2, 0.05, 0.001, -0.002), (-0.2, 0.05, 0.001, -0.002, 0.01),
                                  (-0.2, 0.05, 0.001, -0.002, 0.01, 0.1, 0.02, 0.003),
                                  (-0.2, 0.05, 0.001, -0.002, 0.01, 0.1, 0.02, 0.003, 1e-3, -5e-4, 8e-4, 2e-4),
                                  (-0.2, 0.05, 0.001, -0.002, 0.01, 0.1, 0.02, 0.003, 1e-3, -5e-4, 8e-4, 2e-4,
                                   0.01, -0.02)])
@pytest.mark.parametrize("suffix", [".yaml", ".xml"])
def test_save_load_round_trip_exact_and_readable_by_filestorage(tmp_path, dist, suffix):
    intr = CameraIntrinsics(612.471132, 610.3351, 318.234, 242.713, 640, 480, dist)
    path = tmp_path / f"intrinsics{suffix}"
    cf.save_intrinsics(path, intr)
    assert cf.load_intrinsics(path) == intr
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), intr.matrix)
    assert fs.getNode("image_width").real() == 640
    assert fs.getNode("distortion_coefficients").mat().size == (len(dist) or 5)
    fs.release()
    assert list(tmp_path.iterdir()) == [path]              # no temporary file left behind


@pytest.mark.parametrize("n", [12, 14])
def test_thin_prism_and_tilted_models_round_trip_pixels(n):
    dist = (-0.2, 0.05, 0.001, -0.002, 0.01, 0.1, 0.02, 0.003, 1e-3, -5e-4, 8e-4, 2e-4, 0.01, -0.02)[:n]
    intr = CameraIntrinsics(500.0, 480.0, 321.0, 239.0, 640, 480, dist)
    uv = np.random.default_rng(1).uniform([40, 40], [600, 440], size=(40, 2))
    np.testing.assert_allclose(intr.to_pixels(intr.normalize(uv)), uv, atol=1e-6)
    assert intr.undistort_image(np.zeros((480, 640), np.uint8)).shape == (480, 640)


def _mutated(change):
    doc = copy.deepcopy(ROS)
    change(doc)
    return doc


@pytest.mark.parametrize("change, field", [
    (lambda d: d["camera_matrix"]["data"].__setitem__(0, -612.0), "camera_matrix': focal lengths must be > 0"),
    (lambda d: d["camera_matrix"]["data"].__setitem__(4, float("nan")), "camera_matrix.data': holds NaN"),
    (lambda d: d["camera_matrix"]["data"].__setitem__(1, 0.5), "camera_matrix' must be .* \\(no skew\\)"),
    (lambda d: d["camera_matrix"]["data"].__setitem__(2, 700.0),
     "camera_matrix': principal point \\(700, 242.713\\) lies outside"),
    (lambda d: d["camera_matrix"]["data"].pop(), "camera_matrix': rows × cols = 3×3 but data holds 8"),
    (lambda d: d["camera_matrix"].update(rows=1, cols=9), "camera_matrix' must be 3×3, got 1×9"),
    (lambda d: d["camera_matrix"]["data"].__setitem__(3, "0"), "camera_matrix.data': expected numbers, got '0'"),
    (lambda d: d.pop("image_height"), "missing field 'image_height'"),
    (lambda d: d.update(image_width=640.0), "image_width' must be a positive integer"),
    (lambda d: d.update(image_width=True), "image_width' must be a positive integer"),
    (lambda d: d.update(distortion_model="equidistant"), "distortion_model' is 'equidistant'"),
    (lambda d: d.update(distortion_model=["plumb_bob"]), "distortion_model' is \\['plumb_bob'\\]"),
    (lambda d: d.update(distortion_coefficients={"data": [0.1] * 6}), "distortion_coefficients' must hold 0, 4, 5 "),
    (lambda d: d.update(distortion_coefficients={"data": [0.1] * 8}),
     "distortion_coefficients' must hold 0, 4, 5 coefficients with distortion_model plumb_bob, got 8"),
    (lambda d: d.update(distortion_coefficients=[0.1] * 5), "distortion_coefficients' must be a mapping"),
])
def test_ros_refusals_name_the_file_and_field(tmp_path, change, field):
    path = _write_ros(tmp_path, _mutated(change))
    with pytest.raises(ValueError, match=f"camera.yaml: (field '|missing field ')?{field}"):
        cf.load_intrinsics(path)


def test_opencv_refusals_name_the_file_and_field(tmp_path):
    def write(**fields):
        path = tmp_path / "cam.yaml"
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        for name, value in fields.items():
            fs.write(name, value)
        fs.release()
        return path
    good = {"image_width": 640, "image_height": 480, "camera_matrix": EXPECTED.matrix,
            "distortion_coefficients": np.zeros((5, 1))}
    skewed = EXPECTED.matrix.copy()
    skewed[0, 1] = 1.0
    for fields, match in [({**good, "fisheye_model": 1}, "field 'fisheye_model' is 1"),
                          ({**good, "camera_matrix": skewed}, "field 'camera_matrix' must be"),
                          ({**good, "camera_matrix": np.eye(2)}, "field 'camera_matrix' must be 3×3"),
                          ({**good, "distortion_coefficients": np.zeros((2, 3))},
                           "field 'distortion_coefficients' must be a vector"),
                          ({**good, "image_width": 640.5}, "field 'image_width' must be an integer"),
                          ({**good, "camera_matrix": "K"}, "field 'camera_matrix' must be an opencv-matrix"),
                          ({k: v for k, v in good.items() if k != "image_height"}, "missing field 'image_height'")]:
        with pytest.raises(ValueError, match=f"cam.yaml: {match}"):
            cf.load_intrinsics(write(**fields))
    broken = tmp_path / "broken.yaml"
    broken.write_text("%YAML:1.0\n---\ncamera_matrix: [[[ : :\n")
    with pytest.raises(ValueError, match="broken.yaml: not a readable OpenCV FileStorage file"):
        cf.load_intrinsics(broken)


def test_bounded_size_and_clear_errors_for_other_files(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_bytes(b" " * (cf.MAX_FILE_BYTES + 1))
    with pytest.raises(ValueError, match="big.yaml: larger than"):
        cf.load_intrinsics(big)
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="bin.yaml: not UTF-8"):
        cf.load_intrinsics(binary)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ValueError, match="scalar.yaml: expected a camera_info mapping"):
        cf.load_intrinsics(scalar)
    with pytest.raises(ValueError, match="written as .yaml, .yml, .xml"):
        cf.save_intrinsics(tmp_path / "k.txt", EXPECTED)


def test_parse_intrinsics_inline_or_file(tmp_path):
    assert cf.parse_intrinsics("500,510,320,240", 640, 480) == CameraIntrinsics(500, 510, 320, 240, 640, 480)
    with pytest.raises(ValueError, match="needs the image size"):
        cf.parse_intrinsics("500,510,320,240")
    with pytest.raises(ValueError, match="expected four numbers"):
        cf.parse_intrinsics("500,510,x,240", 640, 480)
    path = _write_ros(tmp_path, ROS)
    assert cf.parse_intrinsics(path) == cf.parse_intrinsics(str(path), 640, 480) == EXPECTED
    with pytest.raises(ValueError, match="calibrated for 640×480 images, but the images are 320×240"):
        cf.parse_intrinsics(path, 320, 240)
    with pytest.raises(FileNotFoundError, match="no such calibration file"):
        cf.parse_intrinsics(tmp_path / "nope.yaml")


def test_intrinsics_arg_is_a_drop_in_for_the_features_parser(caplog):
    for value in (None, "500,510,320,240"):
        assert cf.intrinsics_arg(value, 640, 480) == features_parse_intrinsics(value, 640, 480)
    with caplog.at_level(logging.WARNING):
        cf.intrinsics_arg(None, 640, 480)
    assert "60° horizontal field of view" in caplog.text
    with pytest.raises(ValueError, match="none given and the image size is not known"):
        cf.intrinsics_arg(None)


def _random_transform(seed: int, offset: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-offset, offset, 3)
    return T


def test_hand_eye_round_trip_exact(tmp_path):
    path = tmp_path / "hand_eye.json"
    for T in (DEFAULT_HAND_EYE, _random_transform(3, 0.1)):
        cf.save_hand_eye(path, T)
        np.testing.assert_array_equal(cf.load_hand_eye(path), T)
    assert set(json.loads(path.read_text())) == {"T_flange_camera"}


@pytest.mark.parametrize("doc, match", [
    ({"T_flange_camera": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()}, "T_flange_camera' rotation: det = −1"),
    ({"T_flange_camera": (np.eye(4) + np.diag([1e-3, 0, 0, 0])).tolist()}, "not orthonormal"),
    ({"T_flange_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 50.0], [0, 0, 0, 1]]}, "not millimetres"),
    ({"T_flange_camera": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "expected a 4×4 matrix"),
    ({"T_flange_camera": [[1, 0, 0, "0"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "expected numbers"),
    ({"T_flange_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]}, "last row must be"),
    ({"T_camera_flange": np.eye(4).tolist()}, "missing field 'T_flange_camera'"),
    ([np.eye(4).tolist()], "missing field 'T_flange_camera'"),
])
def test_hand_eye_refusals(tmp_path, doc, match):
    path = tmp_path / "he.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=f"he.json: .*{match}"):
        cf.load_hand_eye(path)


def test_json_depth_and_syntax_are_bounded(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text('{"T_flange_camera": ' + "[" * 20 + "]" * 20 + "}")
    with pytest.raises(ValueError, match="nested deeper than 8"):
        cf.load_hand_eye(path)
    path.write_text("[" * 100_000 + "]" * 100_000)              # past the parser's recursion limit
    with pytest.raises(ValueError, match="nested deeper than 8"):
        cf.load_hand_eye(path)
    path.write_text('{"T_flange_camera": [[1, 0, 0, 0],')
    with pytest.raises(ValueError, match="deep.json: not valid JSON"):
        cf.load_hand_eye(path)


def test_flange_poses_round_trip_and_refusals(tmp_path):
    path = tmp_path / "poses.json"
    poses = [_random_transform(s, 0.8) for s in range(5)]
    cf.save_flange_poses(path, poses)
    loaded = cf.load_flange_poses(path)
    assert len(loaded) == 5 and all(np.array_equal(a, b) for a, b in zip(loaded, poses))
    bad = [p.tolist() for p in poses]
    bad[3][0][0] = 2.0
    path.write_text(json.dumps({"T_base_flange": bad}))
    with pytest.raises(ValueError, match=r"poses.json: field 'T_base_flange'\[3\] rotation: not orthonormal"):
        cf.load_flange_poses(path)
    path.write_text(json.dumps({"T_base_flange": []}))
    with pytest.raises(ValueError, match="non-empty list"):
        cf.load_flange_poses(path)
    with pytest.raises(ValueError, match="no flange poses to write"):
        cf.save_flange_poses(path, [])
    with pytest.raises(ValueError, match=r"T_base_flange\[0\]: translation 500 m exceeds 10 m"):
        cf.save_flange_poses(path, [np.block([[np.eye(3), np.array([[500.0], [0], [0]])], [np.zeros((1, 3)), 1]])])


@pytest.mark.parametrize("change, field, why", [
    (lambda d: d["camera_matrix"]["data"].__setitem__(0, 1e308), "camera_matrix", "fx = 1e\\+308 px gives a 0°"),
    (lambda d: d["distortion_coefficients"]["data"].__setitem__(0, 1e30), "distortion_coefficients",
     "k1 1e\\+30"),
    (lambda d: d["camera_matrix"]["data"].__setitem__(2, 900.0), "camera_matrix", "principal point"),
])
def test_nonsense_intrinsics_are_refused_when_loaded_naming_file_and_field(tmp_path, change, field, why):
    ros = _write_ros(tmp_path, _mutated(change))
    with pytest.raises(ValueError, match=f"camera.yaml: field '{field}': .*{why}"):
        cf.load_intrinsics(ros)
    doc = _mutated(change)
    opencv = tmp_path / "opencv.yaml"
    fs = cv2.FileStorage(str(opencv), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array(doc["camera_matrix"]["data"]).reshape(3, 3))
    fs.write("distortion_coefficients", np.array(doc["distortion_coefficients"]["data"]).reshape(-1, 1))
    fs.release()
    with pytest.raises(ValueError, match=f"opencv.yaml: field '{field}': .*{why}"):
        cf.load_intrinsics(opencv)


@pytest.mark.parametrize("text, why", [("1e308,500,320,240", "fx = 1e\\+308"), ("500,500,320,1e9", "principal point"),
                                       ("500,-1,320,240", "fy must be > 0")])
def test_nonsense_inline_intrinsics_are_refused(text, why):
    with pytest.raises(ValueError, match=f"intrinsics '{text}': .*{why}"):
        cf.parse_intrinsics(text, 640, 480)


def test_empty_folder_and_missing_names_are_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match="intrinsics file '': an empty file name"):
        cf.parse_intrinsics("", 640, 480)
    with pytest.raises(ValueError, match=f"intrinsics file '{tmp_path}': a folder, not a file"):
        cf.parse_intrinsics(str(tmp_path), 640, 480)
    with pytest.raises(ValueError, match="hand-eye file '': an empty file name"):
        cf.load_hand_eye("")
    with pytest.raises(ValueError, match="hand-eye file '.*': a folder"):
        cf.load_hand_eye(tmp_path)
    with pytest.raises(FileNotFoundError, match="hand-eye file '.*nope.json': no such file"):
        cf.load_hand_eye(tmp_path / "nope.json")
    with pytest.raises(ValueError, match="flange poses file '.*': a folder"):
        cf.load_flange_poses(tmp_path)


@pytest.mark.parametrize("dist, model", [((), "plumb_bob"), ((-0.21, 0.087, 0.0012, -0.0007), "plumb_bob"),
                                         (EXPECTED.dist, "plumb_bob"),
                                         ((-0.2134, 0.0876, 0.0012, -0.0007, -0.0152, 0.01, 0.002, -0.003),
                                          "rational_polynomial")])
def test_camera_info_round_trip(tmp_path, dist, model):
    intr = CameraIntrinsics(612.471132, 610.3351, 318.234, 242.713, 640, 480, dist)
    path = tmp_path / "camera_info.yaml"
    cf.save_camera_info(path, intr, camera_name="eye_in_hand")
    doc = yaml.safe_load(path.read_text())
    assert doc["distortion_model"] == model and doc["camera_name"] == "eye_in_hand"
    assert doc["rectification_matrix"]["data"] == np.eye(3).ravel().tolist()
    P = np.array(doc["projection_matrix"]["data"]).reshape(3, 4)
    assert P[2].tolist() == [0, 0, 1, 0] and np.all(P[:, 3] == 0)
    padded = dataclasses.replace(intr, dist=dist + (0.0,) * (len(dist) == 4))   # plumb_bob has 5 terms
    assert cf.load_intrinsics(path) == padded     # exact: floats written as YAML reprs; none reads back as none
    assert len(doc["distortion_coefficients"]["data"]) == (8 if model == "rational_polynomial" else 5)


def test_camera_info_refuses_what_ros_cannot_name(tmp_path):
    with pytest.raises(ValueError, match="no distortion model for 12 coefficients"):
        cf.save_camera_info(tmp_path / "c.yaml", CameraIntrinsics(500, 500, 320, 240, 640, 480, (0.01,) * 12))
    with pytest.raises(ValueError, match="written as .yaml or .yml"):
        cf.save_camera_info(tmp_path / "c.xml", EXPECTED)
