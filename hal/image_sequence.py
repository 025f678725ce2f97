"""A folder of images, a printf file pattern or one image as a `rigmodel.camera.Camera` (`ImageSequenceCamera`).

Which files, in which order:
- one image file (a suffix of `IMAGE_SUFFIXES`): a sequence of one frame;
- a folder: every file whose suffix OpenCV's `imread` decodes (`IMAGE_SUFFIXES`, any case; hidden
  files, such as macOS's "._img.png", left out), in natural order of their names (`natural_key`:
  runs of digits compare as numbers, so img2 < img10; the rest compares case-folded; ties by the
  exact name);
- a pattern: a path whose file name holds one printf integer conversion — %d, %Nd or %0Nd, and %%
  for a literal % — as OpenCV's CAP_IMAGES reads "image.%04d.png": the files of its folder whose
  name the pattern prints for some index ≥ 0, in index order.  Unlike CAP_IMAGES, which starts at
  index 0 or 1 and stops at the first missing index, every index present is played; gaps are logged.

Frames are delivered as a video file's in playback (`hal.opencv_camera`, realtime=False): each
`grab()` reads the next file, in order, none dropped, as fast as the consumer asks (no pacing, no
timeout: files cannot stall).  `Frame.timestamp` is `time.monotonic()` when it was read,
`Frame.index` its position in the sequence (0, 1, …), `file_of(index)` its file.  After the last
frame `grab()` raises `CameraEnded` ("… ended after N frames"), and `CameraLost` once closed.

Files are read by `read(path) → image` (uint8, grey (H, W) or BGR (H, W, 3)).  The default,
`read_image_file`, is what `OpenCVCamera` applies to a file: a regular file (never a FIFO that
would block), decoded by OpenCV, bounded only by OpenCV's own limit (CV_IO_MAX_IMAGE_PIXELS);
`hal` imports nothing from `vservo`, so the CLI passes the project's bounded reader
(`vservo.outputs.safe_io.read_bgr` with `--max-image-pixels`: the size read from the header before
decoding).  A file that cannot be read or decoded is a ValueError naming the file and the frame;
so is a frame of another size than the first.  `intrinsics` is taken as `OpenCVCamera` takes it
(a `CameraIntrinsics`, a function (width, height) → CameraIntrinsics called with the first
frame's size, or None for the logged 60° field-of-view guess).
"""
from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hal.errors import CameraEnded, CameraLost
from rigmodel.calibration_files import intrinsics_arg
from rigmodel.camera import CameraIntrinsics, Frame

logger = logging.getLogger(__name__)

#: Suffixes OpenCV's imread decodes (its documented formats), compared in lower case.
IMAGE_SUFFIXES = frozenset((".bmp", ".dib", ".jpeg", ".jpg", ".jpe", ".jp2", ".png", ".webp", ".avif", ".pbm",
                            ".pgm", ".ppm", ".pxm", ".pnm", ".pfm", ".sr", ".ras", ".tiff", ".tif", ".exr", ".hdr",
                            ".pic"))
#: One printf integer conversion: %d, %Nd, %0Nd.
_CONVERSION = re.compile(r"%(0?)(\d*)d")
#: Gaps of a pattern's indices named in the log at most.
_LISTED_GAPS = 5

Reader = Callable[[Path], np.ndarray]
IntrinsicsSpec = CameraIntrinsics | Callable[[int, int], CameraIntrinsics] | None


def natural_key(name: str) -> tuple:
    """Sort key of a file name: digit runs as numbers, the rest case-folded, the exact name last.

    re.split with a capturing group alternates text and digits (text first, possibly empty),
    so every key compares text with text and numbers with numbers."""
    parts = re.split(r"(\d+)", name)
    return tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts)), name


def is_pattern(source) -> bool:
    """Whether `source` is a printf file pattern: its file name holds exactly one integer conversion
    (%d, %Nd, %0Nd; %% is a literal %), and no file of that very name exists (a video may have a %)."""
    if isinstance(source, bool) or not isinstance(source, (str, os.PathLike)):
        return False
    text = os.fspath(source)
    if "://" in text or Path(text).is_file():
        return False
    return _pattern_regex(Path(text).name) is not None


def is_image_source(source) -> bool:
    """Whether `source` names an image sequence: an existing folder, an image file (`IMAGE_SUFFIXES`), or a
    printf pattern (`is_pattern`)."""
    if isinstance(source, bool) or not isinstance(source, (str, os.PathLike)):
        return False
    path = Path(os.fspath(source))
    return path.is_dir() or path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES or is_pattern(source)


def _pattern_regex(name: str) -> re.Pattern | None:
    """A regex matching the file names `name` (a printf pattern) prints, the index in group 1; None if
    `name` holds no or more than one integer conversion, or another % directive."""
    pieces, conversions, i = [], 0, 0
    while i < len(name):
        if name.startswith("%%", i):
            pieces.append(re.escape("%"))
            i += 2
            continue
        if name[i] == "%":
            m = _CONVERSION.match(name, i)
            if m is None:
                return None
            conversions += 1
            zero, width = m.group(1), int(m.group(2) or 0)
            # zero-padded to at least `width` digits, or space-padded (the exact name is checked after)
            pieces.append(rf"(\d{{{width},}})" if zero and width > 1 else r" *(\d+)")
            i = m.end()
            continue
        pieces.append(re.escape(name[i]))
        i += 1
    return re.compile("".join(pieces)) if conversions == 1 else None


def list_directory(folder: Path) -> list[Path]:
    """The image files of `folder` (`IMAGE_SUFFIXES`, not hidden), in `natural_key` order."""
    names = [e.name for e in os.scandir(folder)
             if not e.name.startswith(".") and Path(e.name).suffix.lower() in IMAGE_SUFFIXES and e.is_file()]
    return [folder / n for n in sorted(names, key=natural_key)]


def list_pattern(pattern: str) -> list[Path]:
    """The files the printf `pattern` names that exist, in index order (gaps logged)."""
    path = Path(pattern)
    folder, name = path.parent, path.name
    regex = _pattern_regex(name)
    if regex is None:
        raise ValueError(f"images {pattern}: not a printf pattern with one integer conversion (%d, %04d, …)")
    if not folder.is_dir():
        raise CameraLost(f"images {pattern}: no such folder {folder}")
    found = {}
    for entry in os.scandir(folder):
        m = regex.fullmatch(entry.name)
        if m is not None and entry.is_file():
            index = int(m.group(1))
            if name % index == entry.name:   # e.g. "img_007.png" is not %d's "img_7.png"
                found[index] = folder / entry.name
    indices = sorted(found)
    gaps = [(a + 1, b - 1) for a, b in zip(indices, indices[1:]) if b > a + 1]
    if gaps:
        shown = ", ".join(f"{lo}" if lo == hi else f"{lo}–{hi}" for lo, hi in gaps[:_LISTED_GAPS])
        more = f" and {len(gaps) - _LISTED_GAPS} more" if len(gaps) > _LISTED_GAPS else ""
        logger.warning("images %s: indices %d–%d, missing %s%s (played without them)", pattern, indices[0],
                       indices[-1], shown, more)
    return [found[i] for i in indices]


def read_image_file(path: Path) -> np.ndarray:
    """`path` decoded by OpenCV as 8-bit BGR (what CAP_IMAGES gives); ValueError naming it when it is not
    a regular file or does not decode.  No bound beyond OpenCV's own (CV_IO_MAX_IMAGE_PIXELS)."""
    import cv2
    if not path.is_file():
        raise ValueError(f"{path}: image is missing or not a regular file")
    data = np.fromfile(path, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: not an image OpenCV decodes (corrupt, or another format)")
    return image


def resolve_intrinsics(intrinsics, width: int, height: int, name: str) -> CameraIntrinsics:
    """The intrinsics of a `width` × `height` source named `name`: given, made by a function
    (width, height) → CameraIntrinsics, or, for None, `rigmodel.calibration_files.intrinsics_arg`'s
    default for that size; TypeError for anything else."""
    if intrinsics is None:
        intrinsics = intrinsics_arg(None, width, height)
    elif callable(intrinsics) and not isinstance(intrinsics, CameraIntrinsics):
        intrinsics = intrinsics(width, height)
    if not isinstance(intrinsics, CameraIntrinsics):
        raise TypeError(f"{name}: intrinsics must be a CameraIntrinsics, a function (width, height) "
                        f"→ CameraIntrinsics, or None; got {type(intrinsics).__name__}")
    return intrinsics


class ImageSequenceCamera:
    """A `Camera` over a folder of images or a printf pattern (module docstring: order, delivery, errors)."""

    def __init__(self, source, intrinsics: IntrinsicsSpec = None, *, read: Reader | None = None):
        text = os.fspath(source)
        self.name = f"images {text}"
        if Path(text).is_dir():
            self.kind, self.files = "folder", list_directory(Path(text))
            if not self.files:
                raise CameraLost(f"{self.name}: no images in the folder (files ending "
                                 f"{', '.join(sorted(IMAGE_SUFFIXES))})")
        elif is_pattern(text):
            self.kind, self.files = "pattern", list_pattern(text)
            if not self.files:
                raise CameraLost(f"{self.name}: no file matches the pattern")
        elif Path(text).is_file() and Path(text).suffix.lower() in IMAGE_SUFFIXES:
            self.kind, self.files = "image", [Path(text)]
        else:
            raise CameraLost(f"{self.name}: neither a folder, an image nor a printf pattern (e.g. image.%04d.png)")
        self._read = read or read_image_file
        self._lock = threading.Lock()
        self._next = 0
        self._closed = False
        first = self._load(0)
        height, width = first.shape[:2]
        self.intrinsics = resolve_intrinsics(intrinsics, width, height, self.name)
        self._size = (width, height)
        self._check_size(first, 0)
        self._pending: np.ndarray | None = first
        logger.info("%s: opened (%s): %d frames of %d×%d, every frame in order", self.name, self.kind,
                    len(self.files), width, height)

    def __len__(self) -> int:
        return len(self.files)

    def file_of(self, index: int) -> Path:
        """The file of frame `index` (`Frame.index`)."""
        return self.files[index]

    def _load(self, index: int) -> np.ndarray:
        path = self.files[index]
        try:
            image = self._read(path)
        except (ValueError, OSError) as exc:
            raise ValueError(f"{exc} (frame {index} of {self.name})") from None
        if (not isinstance(image, np.ndarray) or image.dtype != np.uint8
                or not (image.ndim == 2 or image.ndim == 3 and image.shape[2] == 3)):
            what = f"{image.dtype} of shape {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise ValueError(f"{self.name}: frame {index} ({path}) is {what}, expected uint8 grey (H, W) "
                             "or BGR (H, W, 3)")
        return image

    def _check_size(self, image: np.ndarray, index: int) -> None:
        h, w = image.shape[:2]
        if (w, h) != self._size:
            raise ValueError(f"{self.name}: frame {index} ({self.files[index]}) is {w}×{h}, the sequence's "
                             f"first frame {self._size[0]}×{self._size[1]}")
        self.intrinsics.check_image_size(w, h, self.name, "the files are")

    def grab(self) -> Frame:
        """The next frame in order; CameraEnded after the last, CameraLost once closed."""
        with self._lock:
            if self._closed:
                raise CameraLost(f"{self.name}: closed")
            index = self._next
            if index >= len(self.files):
                raise CameraEnded(f"{self.name}: ended after {len(self.files)} frames")
            image, self._pending = self._pending, None
            if image is None:
                image = self._load(index)
                self._check_size(image, index)
            self._next += 1
            return Frame(image, time.monotonic(), index)

    def close(self) -> None:
        """Idempotent; later grabs raise CameraLost."""
        with self._lock:
            if not self._closed:
                self._closed, self._pending = True, None
                logger.info("%s: closed after %d of %d frames", self.name, self._next, len(self.files))

    def __enter__(self) -> ImageSequenceCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_image_sequence(source, intrinsics: IntrinsicsSpec = None, timeout: float | None = None,
                        realtime: bool | None = None, open_timeout: float | None = None,
                        read: Reader | None = None) -> ImageSequenceCamera:
    """`ImageSequenceCamera(source, intrinsics, read=…)` (the registry's factory).  `timeout` and
    `open_timeout` are accepted as `OpenCVCamera`'s and unused (files cannot stall); `realtime=True`
    is refused: a sequence of files has no frame rate to pace it, every frame is played in order."""
    if realtime:
        raise ValueError(f"images {source}: realtime=True (newest frame only) is for live sources; "
                         "an image sequence plays every frame in order")
    return ImageSequenceCamera(source, intrinsics, read=read)
