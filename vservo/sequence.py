"""Recorded image sequences (`vservo-sequence/1`, DESIGN.md) and video/camera frame sources.

A sequence is a directory with PNG frames and `sequence.json`:

    {"format": "vservo-sequence/1",
     "intrinsics": {"fx", "fy", "cx", "cy", "width", "height"[, "dist"]},
     "depth": Z* (m, > 0),
     "desired": {"image": "desired.png"} or {"features": {"xg", "yg", "a", "alpha"}},
     "frames": [{"file": "frame_0000.png", "t": 0.0, "q": [7 angles, optional]}, ...]}

More fields may be present (`vservo servo --record` adds "servo": the loop settings, and
per frame "v_c", "dq", "valid": the commands issued live); they are kept in `meta` /
`FrameInfo.extra`.  Frames load as uint8 arrays: grey (H, W) for 1-channel PNGs, RGB
(H, W, 3) otherwise (PNG files hold RGB; OpenCV's BGR order is undone on read and write).

Validation is strict (`read_sequence`): every required field present with the right type
and value, every listed file present and a PNG (signature and IHDR checked at once) whose
size equals the intrinsics' width × height; a PNG that fails to decode is reported when
loaded.  Each failure is a ValueError naming the file and the field.
"""
from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.features import Features

FORMAT = "vservo-sequence/1"
INDEX = "sequence.json"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FEATURE_NAMES = ("xg", "yg", "a", "alpha")


@dataclass(frozen=True)
class FrameInfo:
    file: str
    t: float
    q: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Sequence:
    """A validated sequence; `frames()` yields the images in order, `joints()` their q."""

    path: Path
    intrinsics: CameraIntrinsics
    depth: float
    frame_info: list[FrameInfo]
    desired_file: str | None = None
    desired_features: Features | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frame_info)

    @property
    def has_q(self) -> bool:
        return all(f.q is not None for f in self.frame_info)

    def load(self, name: str) -> np.ndarray:
        """Decode one PNG of the sequence (ValueError naming it if corrupt or of the wrong size)."""
        return load_png(self.path / name, self.intrinsics)

    def desired_image(self) -> np.ndarray | None:
        return None if self.desired_file is None else self.load(self.desired_file)

    def frames(self) -> Iterator[np.ndarray]:
        for f in self.frame_info:
            yield self.load(f.file)

    def joints(self) -> Iterator[np.ndarray]:
        for f in self.frame_info:
            yield f.q


def _where(path: Path, field_name: str) -> str:
    return f"{path}: field {field_name!r}"


def _number(value, path: Path, name: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{_where(path, name)} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{_where(path, name)} must be > 0, got {value!r}")
    return float(value)


def _png_size(file: Path, index: Path, name: str) -> tuple[int, int]:
    """(width, height) from the PNG signature and IHDR chunk, without decoding."""
    if not file.is_file():
        raise ValueError(f"{_where(index, name)}: frame file {file} is missing")
    with open(file, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError(f"{file}: not a PNG file (bad signature or header), listed in {_where(index, name)}")
    return struct.unpack(">II", head[16:24])


def _check_size(size: tuple[int, int], intr: CameraIntrinsics, file: Path) -> None:
    if size != (intr.width, intr.height):
        raise ValueError(f"{file}: frame is {size[0]}×{size[1]} but field 'intrinsics' gives "
                         f"width×height {intr.width}×{intr.height}")


def load_png(file: Path, intrinsics: CameraIntrinsics | None = None) -> np.ndarray:
    """uint8 grey (H, W) or RGB (H, W, 3) image of a PNG file; ValueError if it cannot be decoded."""
    if not Path(file).is_file():
        raise ValueError(f"{file}: frame file is missing")
    data = np.fromfile(str(file), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or image.dtype != np.uint8:
        raise ValueError(f"{file}: corrupt or unsupported PNG (could not decode an 8-bit image)")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if intrinsics is not None:
        _check_size((image.shape[1], image.shape[0]), intrinsics, Path(file))
    return image


def save_png(file: Path, image: np.ndarray) -> None:
    """Write a uint8 grey or RGB image as PNG (maximum compression)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"{file}: can only save uint8 grey or RGB images, got {image.dtype} {image.shape}")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(file), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{file}: could not write the PNG")


def _q(value, index: Path, name: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 7:
        raise ValueError(f"{_where(index, name)} must be a list of 7 joint angles, got {value!r}")
    return np.array([_number(v, index, f"{name}[{j}]") for j, v in enumerate(value)])


def read_sequence(directory) -> Sequence:
    """Open and validate the sequence in `directory` (see the module docstring)."""
    root = Path(directory)
    index = root / INDEX
    if not index.is_file():
        raise ValueError(f"{index}: missing (not a vservo sequence directory)")
    try:
        doc = json.loads(index.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{index}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{index}: the top level must be an object")
    for name in ("format", "intrinsics", "depth", "desired", "frames"):
        if name not in doc:
            raise ValueError(f"{_where(index, name)} is missing")
    if doc["format"] != FORMAT:
        raise ValueError(f"{_where(index, 'format')} must be {FORMAT!r}, got {doc['format']!r}")
    if not isinstance(doc["intrinsics"], dict):
        raise ValueError(f"{_where(index, 'intrinsics')} must be an object")
    try:
        intr = CameraIntrinsics.from_dict(doc["intrinsics"])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{_where(index, 'intrinsics')}: {exc}") from None
    depth = _number(doc["depth"], index, "depth", positive=True)

    desired = doc["desired"]
    desired_file = desired_features = None
    if not isinstance(desired, dict) or not ({"image", "features"} & desired.keys()):
        raise ValueError(f"{_where(index, 'desired')} must be an object with 'image' or 'features'")
    if "image" in desired:
        desired_file = desired["image"]
        if not isinstance(desired_file, str) or not desired_file:
            raise ValueError(f"{_where(index, 'desired.image')} must be a file name, got {desired_file!r}")
        _check_size(_png_size(root / desired_file, index, "desired.image"), intr, root / desired_file)
    else:
        fd = desired["features"]
        if not isinstance(fd, dict):
            raise ValueError(f"{_where(index, 'desired.features')} must be an object")
        for k in FEATURE_NAMES:
            if k not in fd:
                raise ValueError(f"{_where(index, f'desired.features.{k}')} is missing")
        vals = [_number(fd[k], index, f"desired.features.{k}") for k in FEATURE_NAMES]
        try:
            desired_features = Features.from_values(*vals)
        except ValueError as exc:
            raise ValueError(f"{_where(index, 'desired.features')}: {exc}") from None

    frames = doc["frames"]
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{_where(index, 'frames')} must be a non-empty list")
    infos = []
    for i, fr in enumerate(frames):
        where = f"frames[{i}]"
        if not isinstance(fr, dict):
            raise ValueError(f"{_where(index, where)} must be an object")
        for k in ("file", "t"):
            if k not in fr:
                raise ValueError(f"{_where(index, f'{where}.{k}')} is missing")
        if not isinstance(fr["file"], str) or not fr["file"]:
            raise ValueError(f"{_where(index, f'{where}.file')} must be a file name, got {fr['file']!r}")
        t = _number(fr["t"], index, f"{where}.t")
        q = _q(fr["q"], index, f"{where}.q") if "q" in fr else None
        _check_size(_png_size(root / fr["file"], index, f"{where}.file"), intr, root / fr["file"])
        extra = {k: v for k, v in fr.items() if k not in ("file", "t", "q")}
        infos.append(FrameInfo(fr["file"], t, q, extra))
    meta = {k: v for k, v in doc.items() if k not in ("format", "intrinsics", "depth", "desired", "frames")}
    return Sequence(root, intr, depth, infos, desired_file, desired_features, meta)


class SequenceWriter:
    """Writes a sequence: `add(image, t, q=None, **extra)` per frame, `close()` writes sequence.json.

    The desired set is an image (saved as desired.png) or a `Features`; `meta` adds top-level fields."""

    def __init__(self, directory, intrinsics: CameraIntrinsics, depth: float, *, desired_image=None,
                 desired_features: Features | None = None, meta: dict | None = None):
        if (desired_image is None) == (desired_features is None):
            raise ValueError("SequenceWriter: give exactly one of desired_image and desired_features")
        self.root = Path(directory)
        self.root.mkdir(parents=True, exist_ok=True)
        self.doc = {"format": FORMAT, "intrinsics": intrinsics.to_dict(), "depth": float(depth)}
        if desired_image is not None:
            save_png(self.root / "desired.png", desired_image)
            self.doc["desired"] = {"image": "desired.png"}
        else:
            self.doc["desired"] = {"features": {k: float(getattr(desired_features, k)) for k in FEATURE_NAMES}}
        self.doc.update(meta or {})
        self.doc["frames"] = []

    def add(self, image, t: float, q=None, **extra) -> str:
        name = f"frame_{len(self.doc['frames']):04d}.png"
        save_png(self.root / name, image)
        entry = {"file": name, "t": float(t)}
        if q is not None:
            entry["q"] = [float(v) for v in q]
        entry.update(extra)
        self.doc["frames"].append(entry)
        return name

    def close(self) -> Path:
        path = self.root / INDEX
        path.write_text(json.dumps(self.doc, indent=1))
        return path

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class VideoFrames:
    """Frames of a video file or a live camera (cv2.VideoCapture), as RGB uint8 arrays.

    `source`: a file path or a camera index.  Iterating yields frames until the stream
    ends; `grab()` returns the next frame or raises OSError.  Frames whose size differs
    from the intrinsics raise ValueError."""

    def __init__(self, source, intrinsics: CameraIntrinsics | None = None):
        if isinstance(source, (str, Path)) and not Path(source).is_file():
            raise ValueError(f"{source}: video file is missing")
        self.source, self.intrinsics = source, intrinsics
        self.capture = cv2.VideoCapture(source if isinstance(source, int) else str(source))
        if not self.capture.isOpened():
            raise OSError(f"{source}: cv2.VideoCapture could not open it")

    def _read(self) -> np.ndarray | None:
        ok, frame = self.capture.read()
        if not ok:
            return None
        if self.intrinsics is not None:
            _check_size((frame.shape[1], frame.shape[0]), self.intrinsics, Path(str(self.source)))
        return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if frame.ndim == 3 else frame

    def grab(self) -> np.ndarray:
        frame = self._read()
        if frame is None:
            raise OSError(f"{self.source}: no more frames")
        return frame

    def __iter__(self) -> Iterator[np.ndarray]:
        while (frame := self._read()) is not None:
            yield frame

    def close(self) -> None:
        self.capture.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
