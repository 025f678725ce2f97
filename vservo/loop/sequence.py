"""Recorded image sequences (`vservo-sequence/1`) and video/camera frame sources.

A sequence is a directory with PNG frames and `sequence.json`:

    {"format": "vservo-sequence/1",
     "intrinsics": {"fx", "fy", "cx", "cy", "width", "height"[, "dist"]},
     "depth": Z* (m, > 0),
     "desired": {"image": "desired.png"} or {"features": {"xg", "yg", "a", "alpha"}},
     "frames": [{"file": "frame_0000.png", "t": 0.0, "q": [n angles, optional]}, ...]}

More fields may be present (`vservo servo --record` adds "servo": the loop settings, and
per frame "v_c", "dq", "valid": the commands issued live); they are kept in `meta` /
`FrameInfo.extra`, the recorded commands checked (v_c: 6 finite numbers, dq: null or n, and only
on a frame that has q; valid: true or false).  n is the number of joints of the arm the "servo" settings
record (`robot`, `base_link`, `tip_link`; a sequence that records none was made on the PowerCube).
Frames load as uint8 arrays in the project's one colour convention: grey (H, W) for 1-channel PNGs,
BGR (H, W, 3) otherwise (OpenCV's order, as cameras give it).

Validation is strict (`read_sequence`) and defensive (`vservo.outputs.safe_io`): the index is at most
`MAX_INDEX_BYTES` and `MAX_JSON_DEPTH` deep, lists at most `MAX_FRAMES` frames; every
required field is present with the right type and value; the "servo" settings pass
`validate_servo_settings`; every listed file resolves inside the sequence folder (absolute
names, `..` and links leading out are refused, with one message whatever lies outside), is
present (a folder is named as one) and a PNG whose header (checked at once, against `ImageLimits`) gives the
intrinsics' width × height, and whose byte count such an image can need; a PNG that fails
to decode is reported when loaded.  The critic the "servo" settings name (`recorded_critic`) is
confined alike: a file inside the folder, or by bare name a shipped critic (`vservo.paths.CRITIC_DIR`);
`SequenceWriter` puts a critic from elsewhere into the folder.  Each failure is a ValueError naming
the file and the field.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics, Frame
from vservo.outputs.safe_io import (
    DEFAULT_IMAGE_LIMITS,
    ImageLimits,
    image_header,
    inside_folder,
    load_json,
    quiet_opencv,
    read_bgr,
)
from vservo.vision.features import Features

FORMAT = "vservo-sequence/1"
INDEX = "sequence.json"
FEATURE_NAMES = ("xg", "yg", "a", "alpha")
MAX_INDEX_BYTES = 64 * 1024 * 1024
MAX_JSON_DEPTH = 16
MAX_FRAMES = 1_000_000
_PNG = ("PNG",)
#: The name a critic from outside the folder is recorded under (`SequenceWriter`).
RECORDED_CRITIC = "recorded_critic.npz"
#: Per-frame recorded commands: field → entries (`_recorded_command`), "joints" standing for the arm's n.
COMMAND_SIZES = {"v_c": 6, "dq": "joints"}



class SequenceEnded(EOFError):
    """`SequenceCamera.grab()` past the last frame: the end of an offline run (not a fault)."""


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
    image_limits: ImageLimits = DEFAULT_IMAGE_LIMITS
    critic: Path | None = None  # the file meta["servo"]["critic"] names (`recorded_critic`), if any

    def __len__(self) -> int:
        return len(self.frame_info)

    @property
    def has_q(self) -> bool:
        return all(f.q is not None for f in self.frame_info)

    def load(self, name: str) -> np.ndarray:
        """Decode one PNG of the sequence, grey or BGR (ValueError naming it if outside the folder,
        corrupt or of the wrong size)."""
        file = inside_folder(self.path, name, f"{self.path / INDEX}: frame file")
        return load_png(file, self.intrinsics, self.image_limits)

    def desired_image(self) -> np.ndarray | None:
        return None if self.desired_file is None else self.load(self.desired_file)

    def frames(self) -> Iterator[np.ndarray]:
        for f in self.frame_info:
            yield self.load(f.file)

    def joints(self) -> Iterator[np.ndarray]:
        for f in self.frame_info:
            yield f.q


class SequenceCamera:
    """A recorded sequence as a `rigmodel.camera.Camera`: `grab()` returns its frames in order as
    `Frame(image, t, index)` (t: the recorded time, s) and raises `SequenceEnded` after the last."""

    def __init__(self, sequence: Sequence):
        self.sequence = sequence
        self.intrinsics = sequence.intrinsics
        self.index = 0

    def grab(self) -> Frame:
        if self.index >= len(self.sequence):
            raise SequenceEnded(f"{self.sequence.path}: all {len(self.sequence)} frames replayed")
        info = self.sequence.frame_info[self.index]
        frame = Frame(self.sequence.load(info.file), info.t, self.index)
        self.index += 1
        return frame

    def close(self) -> None:
        self.index = len(self.sequence)


def _where(path: Path, field_name: str) -> str:
    return f"{path}: field {field_name!r}"


def _number(value, path: Path | str, name: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{_where(path, name)} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{_where(path, name)} must be > 0, got {value!r}")
    return float(value)


def _check_size(size: tuple[int, int], intr: CameraIntrinsics, file: Path) -> None:
    if size != (intr.width, intr.height):
        raise ValueError(f"{file}: frame is {size[0]}×{size[1]} but field 'intrinsics' gives "
                         f"width×height {intr.width}×{intr.height}")


def _listed_png(root: Path, name, index: Path, field_name: str, intr: CameraIntrinsics,
                limits: ImageLimits) -> None:
    """Check a file the index lists: a name inside the folder, a PNG of the intrinsics' size."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"{_where(index, field_name)} must be a file name, got {name!r}")
    file = inside_folder(root, name, _where(index, field_name))
    if not file.is_file():
        raise ValueError(f"{_where(index, field_name)}: frame file {root / name} {_absent(file)}")
    try:
        header = image_header(file, limits, "image", _PNG)
    except ValueError as exc:
        raise ValueError(f"{exc}, listed in {_where(index, field_name)}") from None
    _check_size((header.width, header.height), intr, root / name)


def _absent(file: Path) -> str:
    """Why `file` is not a file to read: "is a folder, not a PNG file" or "is missing"."""
    return "is a folder, not a PNG file" if file.is_dir() else "is missing"


def load_png(file: Path, intrinsics: CameraIntrinsics | None = None,
             limits: ImageLimits = DEFAULT_IMAGE_LIMITS) -> np.ndarray:
    """uint8 grey (H, W) or BGR (H, W, 3) image of a PNG file (header and size checked first,
    `vservo.outputs.safe_io.read_bgr`); ValueError naming the file if it cannot be decoded."""
    if not Path(file).is_file():
        raise ValueError(f"{file}: frame file {_absent(Path(file))}")
    image = read_bgr(file, limits, "frame", _PNG)
    if intrinsics is not None:
        _check_size((image.shape[1], image.shape[0]), intrinsics, Path(file))
    return image


def save_png(file: Path, image: np.ndarray) -> None:
    """Write a uint8 grey or BGR image as PNG (maximum compression)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"{file}: can only save uint8 grey or BGR images, got {image.dtype} {image.shape}")
    with quiet_opencv():
        ok = cv2.imwrite(str(file), image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise OSError(f"{file}: could not write the PNG")


def _q(value, index: Path, name: str, joints: int) -> np.ndarray:
    if not isinstance(value, list) or len(value) != joints:
        raise ValueError(f"{_where(index, name)} must be a list of {joints} joint angles, got {value!r}")
    return np.array([_number(v, index, f"{name}[{j}]") for j, v in enumerate(value)])


def _recorded_command(fr: dict, name: str, index: Path, where: str, joints: int) -> None:
    """A frame's recorded command `name` (COMMAND_SIZES, `joints` entries for dq): a list of that many finite
    numbers; dq may be null, and a dq list needs the frame's q (the step is resolved at it)."""
    value = fr[name]
    if name == "dq" and value is None:
        return
    size = joints if COMMAND_SIZES[name] == "joints" else COMMAND_SIZES[name]
    if not isinstance(value, list) or len(value) != size:
        kind = f"null or a list of {size} numbers" if name == "dq" else f"a list of {size} numbers"
        raise ValueError(f"{_where(index, f'{where}.{name}')} must be {kind}, got {value!r}")
    for i, v in enumerate(value):
        _number(v, index, f"{where}.{name}[{i}]")
    if name == "dq" and "q" not in fr:
        raise ValueError(f"{_where(index, f'{where}.dq')} is recorded without {where}.q (the step it was "
                         "resolved at)")


def _frame_extra(fr: dict, index: Path, where: str, joints: int) -> dict:
    """The frame's fields beyond file, t and q, the recorded commands and validity checked."""
    for name in COMMAND_SIZES:
        if name in fr:
            _recorded_command(fr, name, index, where, joints)
    if "valid" in fr and not isinstance(fr["valid"], bool):
        raise ValueError(f"{_where(index, f'{where}.valid')} must be true or false, got {fr['valid']!r}")
    return {k: v for k, v in fr.items() if k not in ("file", "t", "q")}


def recorded_critic(root: Path, name: str | None, where: str) -> Path | None:
    """The critic file a recording's servo.critic `name` stands for, confined as frames are: a file
    inside the folder `root` (absolute names, `..` and links leading out refused, `inside_folder`), or
    for a bare name with nothing of that name in the folder, the shipped critic of that name
    (`vservo.paths.CRITIC_DIR`).  None for no critic; ValueError starting with `where` otherwise."""
    from vservo.paths import CRITIC_DIR
    if name is None:
        return None
    local = root / name
    if Path(name).name == name and not os.path.lexists(local):
        if (CRITIC_DIR / name).is_file():
            return CRITIC_DIR / name
        shipped = ", ".join(sorted(p.name for p in CRITIC_DIR.glob("*.npz")))
        raise ValueError(f"{where} = {name!r} names no file in {root} and no shipped critic ({shipped})")
    file = inside_folder(root, name, where)
    if not file.is_file():
        raise ValueError(f"{where} = {name!r}: {root / name} {'is a folder' if file.is_dir() else 'is missing'}, "
                         "not a critic file")
    return file


def validate_servo_settings(settings, where: str = "servo settings") -> dict:
    """The servo loop settings checked by meaning by `vservo.settings.ServoSettings.from_recording`
    (the fields, their ranges and choices, "features" taken as "paper" when absent): a ValueError
    starting with `where` and naming the field otherwise.  Returns a new dict of the given fields
    with plain Python values (floats, lists)."""
    from vservo.settings import ServoSettings

    checked = ServoSettings.from_recording(settings, where).to_dict()
    return {name: checked[name] for name in settings}


def recorded_joints(servo: dict) -> int:
    """The number of joints of the arm recorded servo settings name (`vservo.settings.ServoSettings.arm`; the
    PowerCube when they name none), what a frame's q and dq hold."""
    from vservo.settings import ServoSettings

    return ServoSettings.from_recording(servo).arm().n


def read_sequence(directory, image_limits: ImageLimits = DEFAULT_IMAGE_LIMITS) -> Sequence:
    """Open and validate the sequence in `directory` (see the module docstring)."""
    root = Path(directory)
    index = root / INDEX
    if not index.is_file():
        raise ValueError(f"{index}: missing (not a vservo sequence directory)")
    doc = load_json(index, max_bytes=MAX_INDEX_BYTES, max_depth=MAX_JSON_DEPTH, what="sequence index")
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
    image_limits.check(intr.width, intr.height, _where(index, "intrinsics"))
    depth = _number(doc["depth"], index, "depth", positive=True)

    desired = doc["desired"]
    desired_file = desired_features = None
    if not isinstance(desired, dict) or not ({"image", "features"} & desired.keys()):
        raise ValueError(f"{_where(index, 'desired')} must be an object with 'image' or 'features'")
    if "image" in desired:
        desired_file = desired["image"]
        _listed_png(root, desired_file, index, "desired.image", intr, image_limits)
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

    meta = {k: v for k, v in doc.items() if k not in ("format", "intrinsics", "depth", "desired", "frames")}
    critic = None
    if "servo" in meta:
        meta["servo"] = validate_servo_settings(meta["servo"], _where(index, "servo"))
        critic = recorded_critic(root, meta["servo"].get("critic"), _where(index, "servo.critic"))
    joints = recorded_joints(meta.get("servo", {}))
    frames = doc["frames"]
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{_where(index, 'frames')} must be a non-empty list")
    if len(frames) > MAX_FRAMES:
        raise ValueError(f"{_where(index, 'frames')} lists {len(frames):,} frames, "
                         f"more than the {MAX_FRAMES:,} allowed")
    infos = []
    for i, fr in enumerate(frames):
        where = f"frames[{i}]"
        if not isinstance(fr, dict):
            raise ValueError(f"{_where(index, where)} must be an object")
        for k in ("file", "t"):
            if k not in fr:
                raise ValueError(f"{_where(index, f'{where}.{k}')} is missing")
        t = _number(fr["t"], index, f"{where}.t")
        q = _q(fr["q"], index, f"{where}.q", joints) if "q" in fr else None
        _listed_png(root, fr["file"], index, f"{where}.file", intr, image_limits)
        infos.append(FrameInfo(fr["file"], t, q, _frame_extra(fr, index, where, joints)))
    return Sequence(root, intr, depth, infos, desired_file, desired_features, meta, image_limits, critic)


def _critic_reference(root: Path, critic: str) -> str:
    """What a recording names its servo.critic by: the bare name of a shipped critic, else the
    critic's file copied into the folder `root` as RECORDED_CRITIC (what `recorded_critic` accepts)."""
    from vservo.paths import CRITIC_DIR
    from vservo.resolution.resolver import shipped_critic
    file = shipped_critic(critic).resolve()
    if file.parent == CRITIC_DIR.resolve():
        return file.name
    if not file.is_file():
        raise ValueError(f"SequenceWriter: critic {critic} is not a file")
    shutil.copyfile(file, root / RECORDED_CRITIC)
    return RECORDED_CRITIC


class SequenceWriter:
    """Writes a sequence: `add(image, t, q=None, **extra)` per frame, `close()` writes sequence.json.

    The desired set is an image (saved as desired.png) or a `Features`; `meta` adds top-level fields.
    A critic `meta["servo"]["critic"]` names is recorded by its shipped name or copied into the
    folder (`_critic_reference`), so that the sequence replays wherever it is moved."""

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
        servo = self.doc.get("servo")
        if isinstance(servo, dict) and servo.get("critic") is not None:
            self.doc["servo"] = {**servo, "critic": _critic_reference(self.root, servo["critic"])}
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
