"""Calibration files: camera intrinsics (OpenCV FileStorage or ROS camera_info), hand–eye and flange poses.

Intrinsics are read from either layout, told apart by content:
- OpenCV FileStorage YAML or XML as OpenCV's calibration sample writes it (`%YAML:1.0` /
  `%YAML 1.2` headers, `!!opencv-matrix` tags, `<opencv_storage>`): `image_width`,
  `image_height`, `camera_matrix` (3×3), `distortion_coefficients` (n×1 or 1×n) and,
  when present, `fisheye_model` (must be 0: the fisheye model is a different formula);
  read with cv2.FileStorage (PyYAML refuses the `%YAML:1.0` header and the tags);
- ROS `camera_info` YAML (camera_calibration_parsers): `image_width`, `image_height`,
  `camera_matrix: {rows: 3, cols: 3, data: [9 numbers, row-major]}`,
  `distortion_model` (plumb_bob: 0/4/5 coefficients, rational_polynomial: 8/12/14; other
  models such as equidistant are refused), `distortion_coefficients: {data: [...]}`; read
  with PyYAML's safe loader.
Either way the values are checked by meaning: K = [[f_x, 0, c_x], [0, f_y, c_y], [0, 0, 1]]
with finite f_x, f_y > 0 and no skew, 0, 4, 5, 8, 12 or 14 finite distortion coefficients in
OpenCV's order, and nothing a real camera does not have (`rigmodel.camera.implausible`: a
field of view of 0.5°..175° along each axis, the principal point inside the image, a lens
model that neither squeezes nor stretches the image more than 4× nor folds back within the
image's inscribed ellipse);
the inline form "fx,fy,cx,cy" is checked the same way.  `save_intrinsics` writes the OpenCV
layout, `save_camera_info` the ROS one (plumb_bob, or rational_polynomial for 8 coefficients).

Hand–eye: JSON `{"T_flange_camera": [[4 numbers] × 4]}` (row-major, metres; |p| ≤ 1 m).
Flange poses: JSON `{"T_base_flange": [4×4, …]}` (metres; |p| ≤ 10 m).  Both are checked
as proper rigid transforms (`rigmodel.frames.check_transform`); the translation bounds
catch files written in millimetres.  Every file is at most `MAX_FILE_BYTES`, JSON at most
`MAX_JSON_DEPTH` containers deep; every refusal is a ValueError naming the file and the field.
A file name that is empty, a folder or missing is refused by name (ValueError, or
FileNotFoundError for a missing file).  Writes go to a temporary file in the same directory,
then replace the target (atomic).  cv2 is imported where FileStorage is used.
"""
from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from rigmodel.camera import CameraIntrinsics, implausible
from rigmodel.frames import check_transform

logger = logging.getLogger(__name__)

MAX_FILE_BYTES = 4 * 1024 * 1024
MAX_JSON_DEPTH = 8
#: The guess when no intrinsics are given: 60° horizontal field of view, square pixels, centred.
DEFAULT_HFOV_DEG = 60.0
MAX_HAND_EYE_OFFSET_M = 1.0
MAX_FLANGE_OFFSET_M = 10.0

_DIST_BY_MODEL = {"plumb_bob": (0, 4, 5), "rational_polynomial": (8, 12, 14)}
_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
_SAVE_SUFFIXES = (".yaml", ".yml", ".xml")


# --- intrinsics ----------------------------------------------------------------------------------

def load_intrinsics(path) -> CameraIntrinsics:
    """The intrinsics in an OpenCV FileStorage (YAML/XML) or ROS camera_info (YAML) file."""
    path = _existing_file(path, "intrinsics")
    text = _read_text(path)
    head = text.lstrip()[:64]
    if head.startswith(("%YAML:", "<?xml", "<opencv_storage")) or "opencv-matrix" in text:
        return _from_opencv(path, text)
    return _from_ros(path, text)


def save_intrinsics(path, intrinsics: CameraIntrinsics) -> None:
    """Write `intrinsics` as OpenCV FileStorage (.yaml/.yml → YAML, .xml → XML), in the layout
    `load_intrinsics` and OpenCV's calibration tools read; no distortion is written as 5 zeros."""
    import cv2
    path = Path(path)
    if path.suffix.lower() not in _SAVE_SUFFIXES:
        raise ValueError(f"{path}: intrinsics are written as {', '.join(_SAVE_SUFFIXES)}, not {path.suffix!r}")
    fs = cv2.FileStorage(path.suffix.lower(), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(intrinsics.width))
    fs.write("image_height", int(intrinsics.height))
    fs.write("camera_matrix", intrinsics.matrix)
    fs.write("distortion_coefficients", np.array(intrinsics.dist or (0.0,) * 5, dtype=float).reshape(-1, 1))
    _write_text(path, fs.releaseAndGetString())


def save_camera_info(path, intrinsics: CameraIntrinsics, camera_name: str = "camera") -> None:
    """Write `intrinsics` as ROS camera_info YAML (camera_calibration_parsers' layout, which
    `load_intrinsics` reads): plumb_bob with 5 coefficients (none or 4 are padded with zeros), or
    rational_polynomial for 8; the thin-prism and tilted models (12, 14) have no ROS name and are
    refused.  The rectification is the identity and the projection matrix that of
    cv2.getOptimalNewCameraMatrix(K, D, size, alpha=0), as ROS's monocular camera_calibration writes."""
    import cv2
    import yaml
    path = Path(path)
    if path.suffix.lower() not in (".yaml", ".yml"):
        raise ValueError(f"{path}: camera_info is written as .yaml or .yml, not {path.suffix!r}")
    dist = list(intrinsics.dist) or [0.0] * 5
    if len(dist) in (4, 5):
        model, dist = "plumb_bob", dist + [0.0] * (5 - len(dist))
    elif len(dist) == 8:
        model = "rational_polynomial"
    else:
        raise ValueError(f"{path}: ROS camera_info has no distortion model for {len(dist)} coefficients "
                         "(plumb_bob: 5, rational_polynomial: 8); write the OpenCV format instead")
    size = (intrinsics.width, intrinsics.height)
    P, _ = cv2.getOptimalNewCameraMatrix(intrinsics.matrix, np.array(dist), size, 0.0, size)
    matrix = lambda rows, cols, data: {"rows": rows, "cols": cols, "data": [float(v) for v in np.ravel(data)]}
    doc = {"image_width": intrinsics.width, "image_height": intrinsics.height, "camera_name": camera_name,
           "camera_matrix": matrix(3, 3, intrinsics.matrix), "distortion_model": model,
           "distortion_coefficients": matrix(1, len(dist), dist), "rectification_matrix": matrix(3, 3, np.eye(3)),
           "projection_matrix": matrix(3, 4, np.c_[P, np.zeros(3)])}
    _write_text(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def parse_intrinsics(text_or_path, width: int | None = None, height: int | None = None) -> CameraIntrinsics:
    """Intrinsics from the inline form "fx,fy,cx,cy" (pixels; needs `width` and `height`) or a
    calibration file (`load_intrinsics`; when `width`/`height` are given they must match the file's)."""
    text = str(text_or_path)
    parts = text.split(",")
    if len(parts) == 4 and not Path(text).is_file():
        try:
            fx, fy, cx, cy = (float(v) for v in parts)
        except ValueError:
            raise ValueError(f"intrinsics {text!r}: expected four numbers fx,fy,cx,cy or a calibration file") from None
        if width is None or height is None:
            raise ValueError(f"intrinsics {text!r}: the inline form fx,fy,cx,cy needs the image size, "
                             "which is not known here; give a calibration file (it holds the size)")
        try:
            intr = CameraIntrinsics(fx, fy, cx, cy, width, height)
        except ValueError as exc:
            raise ValueError(f"intrinsics {text!r}: {exc}") from None
        problem = implausible(intr)
        if problem is not None:
            raise ValueError(f"intrinsics {text!r}: {problem[1]}")
        return intr
    if text and not Path(text).exists():
        raise FileNotFoundError(f"intrinsics {text!r}: no such calibration file (nor four numbers fx,fy,cx,cy)")
    intr = load_intrinsics(text)
    for name, want, have in (("width", width, intr.width), ("height", height, intr.height)):
        if want is not None and want != have:
            raise ValueError(f"{text}: calibrated for {intr.width}×{intr.height} images, "
                             f"but the images are {width}×{height} ({name} differs)")
    return intr


def intrinsics_arg(value: str | None, width: int | None = None, height: int | None = None) -> CameraIntrinsics:
    """A CLI `--intrinsics` value: a calibration file, "fx,fy,cx,cy" for a width×height image, or
    None for the guess `CameraIntrinsics.from_fov(width, height, DEFAULT_HFOV_DEG)` (logged as a warning).

    Drop-in for `vservo.commands.features.parse_intrinsics(text, width, height)`; with the size
    left out it suits `OpenCVCamera(intrinsics=functools.partial(intrinsics_arg, value))`,
    which calls it with the first frame's size."""
    if value is not None:
        return parse_intrinsics(value, width, height)
    if width is None or height is None:
        raise ValueError("intrinsics: none given and the image size is not known, so none can be guessed")
    intr = CameraIntrinsics.from_fov(width, height, DEFAULT_HFOV_DEG)
    logger.warning("no camera intrinsics given: assuming a %g° horizontal field of view, square pixels and the "
                   "principal point at the centre (fx = fy = %.1f px for %d×%d images); calibrate for accuracy",
                   DEFAULT_HFOV_DEG, intr.fx, width, height)
    return intr


def _from_opencv(path: Path, text: str) -> CameraIntrinsics:
    import cv2
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as exc:  # this binding reports parse errors as SystemError
        cause = exc.__cause__ or exc
        raise ValueError(f"{path}: not a readable OpenCV FileStorage file: {str(cause).strip()}") from None
    try:
        fisheye = fs.getNode("fisheye_model")
        if not fisheye.empty() and fisheye.real() != 0:
            raise ValueError(f"{path}: field 'fisheye_model' is {fisheye.real():g}; the fisheye (equidistant) "
                             "model is not supported, only OpenCV's pinhole model")
        width, height = (_fs_int(fs, path, name) for name in ("image_width", "image_height"))
        K = _fs_matrix(fs, path, "camera_matrix")
        dist = _fs_matrix(fs, path, "distortion_coefficients")
    finally:
        fs.release()
    if dist.size and 1 not in dist.shape:
        raise ValueError(f"{path}: field 'distortion_coefficients' must be a vector, got a {dist.shape} matrix")
    return _build(path, K, dist.ravel(), width, height, model=None)


def _fs_int(fs, path: Path, name: str) -> int:
    node = fs.getNode(name)
    if node.empty():
        raise ValueError(f"{path}: missing field '{name}'")
    if not node.isInt():
        raise ValueError(f"{path}: field '{name}' must be an integer")
    return int(node.real())


def _fs_matrix(fs, path: Path, name: str) -> np.ndarray:
    import cv2
    node = fs.getNode(name)
    if node.empty():
        raise ValueError(f"{path}: missing field '{name}'")
    try:
        mat = node.mat() if node.isMap() else None
    except cv2.error as exc:
        raise ValueError(f"{path}: field '{name}': malformed opencv-matrix ({exc.err})") from None
    if mat is None:
        raise ValueError(f"{path}: field '{name}' must be an opencv-matrix (rows, cols, dt, data)")
    return np.asarray(mat, dtype=float)


def _from_ros(path: Path, text: str) -> CameraIntrinsics:
    try:
        import yaml
    except ModuleNotFoundError:
        raise ValueError(f"{path}: reading ROS camera_info YAML needs PyYAML (pip install pyyaml)") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML: {exc}") from None
    except RecursionError:
        raise ValueError(f"{path}: YAML nested too deeply") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a camera_info mapping (image_width, camera_matrix, ...), "
                         "or an OpenCV FileStorage file")
    for name in ("image_width", "image_height", "camera_matrix", "distortion_coefficients"):
        if name not in doc:
            raise ValueError(f"{path}: missing field '{name}'")
    model = doc.get("distortion_model")
    if model is not None and (not isinstance(model, str) or model not in _DIST_BY_MODEL):
        raise ValueError(f"{path}: field 'distortion_model' is {model!r}; supported: {', '.join(_DIST_BY_MODEL)}")
    K = _ros_matrix(path, doc, "camera_matrix", shape=(3, 3))
    dist = _ros_matrix(path, doc, "distortion_coefficients")
    return _build(path, K, dist, doc["image_width"], doc["image_height"], model)


def _ros_matrix(path: Path, doc: dict, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """The `data` of a {rows, cols, data} matrix field (row-major), checked against rows × cols and `shape`."""
    field = doc[name]
    if not isinstance(field, dict) or "data" not in field:
        raise ValueError(f"{path}: field '{name}' must be a mapping with 'data' (and 'rows', 'cols')")
    data = np.array(_flat_numbers(field["data"], f"{path}: field '{name}.data'"))
    rows, cols = field.get("rows"), field.get("cols")
    if rows is not None or cols is not None:
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (rows, cols)):
            raise ValueError(f"{path}: field '{name}': 'rows' and 'cols' must both be non-negative integers")
        if rows * cols != data.size:
            raise ValueError(f"{path}: field '{name}': rows × cols = {rows}×{cols} but data holds {data.size} numbers")
        if shape is not None and (rows, cols) != shape:
            raise ValueError(f"{path}: field '{name}' must be {shape[0]}×{shape[1]}, got {rows}×{cols}")
    if shape is None:
        return data
    if data.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: field '{name}.data' must hold {shape[0] * shape[1]} numbers "
                         f"({shape[0]}×{shape[1]}, row-major), got {data.size}")
    return data.reshape(shape)


def _build(path: Path, K: np.ndarray, dist: np.ndarray, width, height, model: str | None) -> CameraIntrinsics:
    """CameraIntrinsics from K, distortion and size after the checks by meaning (module docstring)."""
    for name, value in (("image_width", width), ("image_height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{path}: field '{name}' must be a positive integer, got {value!r}")
    if K.shape != (3, 3):
        raise ValueError(f"{path}: field 'camera_matrix' must be 3×3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{path}: field 'camera_matrix' holds NaN or infinite entries")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{path}: field 'camera_matrix': focal lengths must be > 0, got fx={fx:g}, fy={fy:g}")
    if K[0, 1] != 0 or K[1, 0] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
        raise ValueError(f"{path}: field 'camera_matrix' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                         f"(no skew), got {K.tolist()}")
    allowed = _DIST_BY_MODEL.get(model, _DIST_LENGTHS)
    if dist.size not in allowed:
        what = f"with distortion_model {model}" if model else "in OpenCV's order"
        raise ValueError(f"{path}: field 'distortion_coefficients' must hold {', '.join(map(str, allowed))} "
                         f"coefficients {what}, got {dist.size}")
    if not np.all(np.isfinite(dist)):
        raise ValueError(f"{path}: field 'distortion_coefficients' holds NaN or infinite entries")
    intr = CameraIntrinsics(float(fx), float(fy), float(cx), float(cy), width, height, tuple(dist.tolist()))
    problem = implausible(intr)
    if problem is not None:
        field = "distortion_coefficients" if problem[0] == "dist" else "camera_matrix"
        raise ValueError(f"{path}: field '{field}': {problem[1]}")
    return intr


# --- hand–eye and flange poses -------------------------------------------------------------------

def load_hand_eye(path) -> np.ndarray:
    """T_flange_camera (4×4, metres) from `{"T_flange_camera": [[…], …]}`."""
    path = _existing_file(path, "hand-eye")
    return _transform(_load_json(path, "T_flange_camera"), f"{path}: field 'T_flange_camera'", MAX_HAND_EYE_OFFSET_M)


def save_hand_eye(path, T) -> None:
    """Write T_flange_camera (checked as a rigid transform, metres) as `load_hand_eye` reads it."""
    path = Path(path)
    T = _transform(np.asarray(T, dtype=float).tolist(), f"{path}: T_flange_camera", MAX_HAND_EYE_OFFSET_M)
    _write_text(path, _json_document("T_flange_camera", T.tolist()))


def load_flange_poses(path) -> list[np.ndarray]:
    """The T_base_flange list (4×4 each, metres) of `{"T_base_flange": [4×4, …]}` (at least one pose)."""
    path = _existing_file(path, "flange poses")
    poses = _load_json(path, "T_base_flange")
    if not isinstance(poses, list) or not poses:
        raise ValueError(f"{path}: field 'T_base_flange' must be a non-empty list of 4×4 matrices")
    return [_transform(T, f"{path}: field 'T_base_flange'[{i}]", MAX_FLANGE_OFFSET_M) for i, T in enumerate(poses)]


def save_flange_poses(path, poses: Iterable) -> None:
    """Write a non-empty list of T_base_flange (rigid transforms, metres) as `load_flange_poses` reads it."""
    path = Path(path)
    poses = [_transform(np.asarray(T, dtype=float).tolist(), f"{path}: T_base_flange[{i}]", MAX_FLANGE_OFFSET_M)
             for i, T in enumerate(poses)]
    if not poses:
        raise ValueError(f"{path}: no flange poses to write")
    _write_text(path, _json_document("T_base_flange", [T.tolist() for T in poses]))


def _transform(value, name: str, max_offset: float) -> np.ndarray:
    """A 4×4 rigid transform from nested lists of numbers, its translation at most `max_offset` m."""
    if not (isinstance(value, list) and len(value) == 4 and all(isinstance(r, list) and len(r) == 4 for r in value)):
        raise ValueError(f"{name}: expected a 4×4 matrix (4 rows of 4 numbers, row-major)")
    T = check_transform(np.array(_flat_numbers([x for r in value for x in r], name)).reshape(4, 4), name)
    offset = float(np.linalg.norm(T[:3, 3]))
    if offset > max_offset:
        raise ValueError(f"{name}: translation {offset:.4g} m exceeds {max_offset:g} m; "
                         "the file must be in metres (not millimetres)")
    return T


def _flat_numbers(value, name: str) -> list[float]:
    if not isinstance(value, list):
        raise ValueError(f"{name}: expected a list of numbers, got {type(value).__name__}")
    bad = [v for v in value if isinstance(v, bool) or not isinstance(v, (int, float))]
    if bad:
        raise ValueError(f"{name}: expected numbers, got {bad[0]!r}")
    if not all(math.isfinite(v) for v in value):
        raise ValueError(f"{name}: holds NaN or infinite entries")
    return [float(v) for v in value]


def _load_json(path: Path, field: str):
    text = _read_text(path)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested deeper than {MAX_JSON_DEPTH} levels") from None
    if _depth(doc) > MAX_JSON_DEPTH:
        raise ValueError(f"{path}: JSON nested deeper than {MAX_JSON_DEPTH} levels")
    if not isinstance(doc, dict) or field not in doc:
        raise ValueError(f"{path}: missing field '{field}' (expected a JSON object holding it)")
    return doc[field]


def _depth(doc) -> int:
    """Nesting depth of JSON containers (a bare number is 0), stopping once past MAX_JSON_DEPTH."""
    deepest, stack = 0, [(doc, 1)]
    while stack and deepest <= MAX_JSON_DEPTH:
        obj, depth = stack.pop()
        if isinstance(obj, (dict, list)):
            deepest = max(deepest, depth)
            stack.extend((v, depth + 1) for v in (obj.values() if isinstance(obj, dict) else obj))
    return deepest


def _json_document(field: str, value: list) -> str:
    """`{"field": value}` with one matrix row per line (floats as repr: exact round trip)."""
    def fmt(obj, level: int) -> str:
        if isinstance(obj, list) and obj and isinstance(obj[0], list):
            pad = "  " * (level + 1)
            return "[\n" + ",\n".join(pad + fmt(o, level + 1) for o in obj) + "\n" + "  " * level + "]"
        return json.dumps(obj)
    return "{\n  " + json.dumps(field) + ": " + fmt(value, 1) + "\n}\n"


# --- bounded, atomic file access -------------------------------------------------------------------

def _existing_file(path, what: str) -> Path:
    """`path` as a Path if it names a file; an empty name or a folder is a ValueError, a missing
    file FileNotFoundError, each naming `what` (intrinsics, hand-eye, …) and the path."""
    name = os.fspath(path)
    if not name:
        raise ValueError(f"{what} file '': an empty file name")
    path = Path(name)
    if path.is_dir():
        raise ValueError(f"{what} file {name!r}: a folder, not a file")
    if not path.exists():
        raise FileNotFoundError(f"{what} file {name!r}: no such file")
    return path


def _read_text(path: Path) -> str:
    with open(path, "rb") as f:
        data = f.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise ValueError(f"{path}: larger than {MAX_FILE_BYTES} bytes, too large for a calibration file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start})") from None


def _write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
