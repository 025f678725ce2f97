"""Pinhole camera intrinsics and pixel ↔ normalized image coordinates.

Normalized coordinates: x = (u − c_x)/f_x, y = (v − c_y)/f_y, with pixel centres at
integer (u, v) (the OpenCV convention).  Optional lens distortion uses OpenCV's model
and coefficient order (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, τx, τy]]]]) — 0, 4, 5, 8
(rational), 12 (thin prism) or 14 (tilted sensor) coefficients; with distortion,
`normalize` undistorts (cv2.undistortPoints, iterated to 1e-12) and `to_pixels` distorts (cv2.projectPoints).

`implausible(intrinsics)` says what no real camera has (the checks by meaning of every
intrinsics a user gives, see its docstring).  cv2 is imported where it is used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Protocol, runtime_checkable

import numpy as np

_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
_UNDISTORT_ITERATIONS, _UNDISTORT_EPS = 100, 1e-12
#: OpenCV's names of the distortion coefficients, in its order.
DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")
#: The field of view of a pinhole lens along an image axis, degrees (a focal length outside is refused).
FOV_RANGE_DEG = (0.5, 175.0)
#: How far lens distortion may scale a pixel's distance from the principal point (either way).
MAX_DISTORTION_SCALE = 4.0
#: Undistorting then distorting a pixel of the image must give it back within this (px).
ROUND_TRIP_PX = 0.5


@dataclass(frozen=True)
class CameraIntrinsics:
    """Focal lengths and principal point in pixels, image size in pixels, distortion."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = ()

    def __post_init__(self):
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.number)) or not math.isfinite(value):
                raise ValueError(f"CameraIntrinsics.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise ValueError(f"CameraIntrinsics.{name} must be > 0, got {getattr(self, name)}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"CameraIntrinsics.{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        dist = tuple(float(c) for c in self.dist)
        if len(dist) not in _DIST_LENGTHS or not all(math.isfinite(c) for c in dist):
            raise ValueError(f"CameraIntrinsics.dist must hold 0, 4, 5, 8, 12 or 14 finite coefficients, "
                             f"got {self.dist!r}")
        object.__setattr__(self, "dist", dist if any(dist) else ())

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float | None = None) -> CameraIntrinsics:
        """Intrinsics from a field of view: f_x = (W/2)/tan(hfov/2), f_y = f_x (square pixels)
        unless `vfov_deg` is given; principal point at the image centre ((W−1)/2, (H−1)/2)."""
        for name, fov in (("hfov_deg", hfov_deg), ("vfov_deg", vfov_deg)):
            if fov is not None and not 0.0 < fov < 180.0:
                raise ValueError(f"{name} must be in (0, 180) degrees, got {fov}")
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        fy = fx if vfov_deg is None else (height / 2.0) / math.tan(math.radians(vfov_deg) / 2.0)
        return cls(fx, fy, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    @classmethod
    def from_dict(cls, d: dict) -> CameraIntrinsics:
        """From {"fx", "fy", "cx", "cy", "width", "height"[, "dist"]} (the sequence.json layout)."""
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
        if missing:
            raise ValueError(f"intrinsics: missing field(s) {', '.join(missing)}")
        return cls(d["fx"], d["fy"], d["cx"], d["cy"], d["width"], d["height"], tuple(d.get("dist", ())))

    def to_dict(self) -> dict:
        d = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}
        if self.dist:
            d["dist"] = list(self.dist)
        return d

    @property
    def matrix(self) -> np.ndarray:
        """The 3×3 camera matrix K = [[f_x, 0, c_x], [0, f_y, c_y], [0, 0, 1]]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def normalize(self, uv) -> np.ndarray:
        """Pixels (…, 2) → normalized (…, 2), undistorting if the camera has distortion."""
        uv = np.asarray(uv, dtype=float)
        if uv.shape[-1:] != (2,):
            raise ValueError(f"normalize: expected points of shape (..., 2), got {uv.shape}")
        if self.dist:
            import cv2
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, _UNDISTORT_ITERATIONS, _UNDISTORT_EPS)
            pts = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.matrix, np.array(self.dist), None, None, None,
                                      criteria)
            return pts.reshape(uv.shape)
        return (uv - (self.cx, self.cy)) / (self.fx, self.fy)

    def to_pixels(self, xy) -> np.ndarray:
        """Normalized (…, 2) → pixels (…, 2), applying distortion if the camera has it."""
        xy = np.asarray(xy, dtype=float)
        if xy.shape[-1:] != (2,):
            raise ValueError(f"to_pixels: expected points of shape (..., 2), got {xy.shape}")
        if self.dist:
            import cv2
            pts = np.concatenate([xy.reshape(-1, 2), np.ones((xy.size // 2, 1))], axis=1)
            uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.matrix, np.array(self.dist))
            return uv.reshape(xy.shape)
        return xy * (self.fx, self.fy) + (self.cx, self.cy)

    def check_image_size(self, width: int, height: int, where: str, source: str = "the camera gives") -> None:
        """ValueError naming `where` unless images of width × height are the size these intrinsics are for."""
        if (self.width, self.height) != (width, height):
            raise ValueError(f"{where}: the intrinsics are for {self.width}×{self.height} images, "
                             f"but {source} {width}×{height}")

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """The image as an ideal pinhole camera with the same K would see it (cv2.remap)."""
        if not self.dist:
            return image
        import cv2
        map1, map2 = _undistort_maps(self)
        return cv2.remap(image, map1, map2, cv2.INTER_LINEAR)


@lru_cache(maxsize=8)
def _undistort_maps(intr: CameraIntrinsics):
    import cv2
    return cv2.initUndistortRectifyMap(intr.matrix, np.array(intr.dist), None, intr.matrix,
                                       (intr.width, intr.height), cv2.CV_16SC2)


def implausible(intr: CameraIntrinsics) -> tuple[str, str] | None:
    """(quantity, why) for the first value of `intr` that no real camera has, or None.  The rules:

    - focal lengths: the field of view along each image axis, 2·atan(W / 2f_x) and 2·atan(H / 2f_y),
      within `FOV_RANGE_DEG` (so f_x = 1e308 px, a field of view of 0°, is refused);
    - principal point inside the image: −½ ≤ c_x ≤ W − ½, −½ ≤ c_y ≤ H − ½ (pixel centres at integers);
    - distortion ("dist"), on the pixels of a 17×13 grid over the image that lie in its inscribed
      ellipse (border midpoints included; the corners are left out: calibration views seldom reach
      them, and a fitted k3 may fold back there): each pixel's undistorted distance from the
      principal point (normalized) is within a factor `MAX_DISTORTION_SCALE` of its distorted one
      (so k1 = 1e30, which squeezes the whole image into a point, is refused), and distorting the
      undistorted pixel gives it back within `ROUND_TRIP_PX` (the model is invertible there: it
      does not fold back, as k1 = −1 at f = W·0.8 does halfway to the image's edge).
    """
    for name, f, size in (("fx", intr.fx, intr.width), ("fy", intr.fy, intr.height)):
        fov = math.degrees(2.0 * math.atan(size / (2.0 * f)))
        if not FOV_RANGE_DEG[0] <= fov <= FOV_RANGE_DEG[1]:
            return name, (f"{name} = {f:g} px gives a {fov:.3g}° field of view across {size} px; a lens gives "
                          f"{FOV_RANGE_DEG[0]:g}°..{FOV_RANGE_DEG[1]:g}°")
    if not (-0.5 <= intr.cx <= intr.width - 0.5 and -0.5 <= intr.cy <= intr.height - 0.5):
        return "cx" if not -0.5 <= intr.cx <= intr.width - 0.5 else "cy", (
            f"principal point ({intr.cx:g}, {intr.cy:g}) lies outside the {intr.width}×{intr.height} image")
    problem = _distortion_problem(intr) if intr.dist else None
    return None if problem is None else ("dist", problem)


def _distortion_problem(intr: CameraIntrinsics) -> str | None:
    """Why the distortion of `intr` is no lens's (`implausible`'s rules), or None."""
    u, v = np.meshgrid(np.linspace(-0.5, intr.width - 0.5, 17), np.linspace(-0.5, intr.height - 0.5, 13))
    grid = np.stack([u.ravel(), v.ravel()], axis=1)
    half = np.array([intr.width, intr.height]) / 2.0
    grid = grid[np.sum(((grid + 0.5 - half) / half) ** 2, axis=1) <= 1.0 + 1e-9]
    pinhole = np.linalg.norm((grid - (intr.cx, intr.cy)) / (intr.fx, intr.fy), axis=1)
    model = f"the lens model ({', '.join(f'{n} {c:g}' for n, c in zip(DIST_NAMES, intr.dist) if c)})"
    with np.errstate(all="ignore"):
        xy = intr.normalize(grid)
        if not np.all(np.isfinite(xy)):
            return f"{model} gives no ray for some pixels of the {intr.width}×{intr.height} image"
        log_scale = np.log(np.linalg.norm(xy, axis=1)[pinhole > 1e-9] / pinhole[pinhole > 1e-9])
    worst = float(np.exp(log_scale[np.argmax(np.abs(log_scale))])) if log_scale.size else 1.0
    if not 1.0 / MAX_DISTORTION_SCALE <= worst <= MAX_DISTORTION_SCALE:
        return (f"{model} scales a pixel's distance from the principal point by {worst:.3g}; a lens stays "
                f"within 1/{MAX_DISTORTION_SCALE:g}..{MAX_DISTORTION_SCALE:g}")
    miss = float(np.linalg.norm(intr.to_pixels(xy) - grid, axis=1).max())
    if not miss <= ROUND_TRIP_PX:
        return (f"{model} is not invertible within the {intr.width}×{intr.height} image's inscribed ellipse (it "
                f"folds back: a pixel undistorted and distorted again moves {miss:.3g} px)")
    return None


@dataclass(frozen=True)
class Frame:
    """One camera image with the time it was captured.

    `image` is uint8, (H, W) grey or (H, W, 3) in OpenCV's BGR order: the one colour
    convention of the project, from every camera source to the feature extractor and the
    recordings.  `timestamp` is `time.monotonic()` at capture (so its age is
    `time.monotonic() − timestamp`); `index` counts the frames the source produced.
    """

    image: np.ndarray
    timestamp: float
    index: int


@runtime_checkable
class Camera(Protocol):
    """A frame source: `grab()` returns the *latest* frame (never a queued, older one).

    A source that has no fresh frame within its timeout raises an error naming it (a lost
    camera); `close()` releases the device.  `intrinsics` describes the images it returns.
    """

    intrinsics: CameraIntrinsics

    def grab(self) -> Frame: ...

    def close(self) -> None: ...
