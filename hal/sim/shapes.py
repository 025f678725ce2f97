"""What the simulator's target looks like: a rectangle, an arrow, or a fiducial tag (`scene_target`).

Every target lies in its target plane (the target frame of `hal.sim.scene`: origin on the plane,
z along its normal towards the camera, x along the first side of its bounding size).  A look is a
*plate* (a polygon filled with the target colour, or the tag's white) and, for a tag, *marks*
(the black modules, drawn over the plate), all in target-frame metres — the exact outline the
scene's exact-area render (`hal.sim.coverage`) projects, and the ground truth of its corners.

- ``rectangle``: the plate is the `size` rectangle, centred on the origin (the default target).
- ``arrow``: a planar arrow pointing along +x inside the `size` bounding box, centred on it: a head
  (the triangle from x = x_h to the tip at x = L/2, base width W) on a shaft (x from −L/2 to x_h,
  width `ARROW_SHAFT`·W), x_h = L/2 − `ARROW_HEAD`·L.  Not centrally symmetric: its third-order
  moments fix its orientation over the whole turn.
- ``apriltag:FAMILY[:ID]`` / ``aruco:DICT[:ID]`` (ID 0 by default): the marker of OpenCV's ArUco
  dictionary (`cv2.aruco.generateImageMarker`, one-module black border), `tag_size` m the side of its
  black square, on a white plate `QUIET_MODULES` modules wider on every side.  The target frame is
  OpenCV's ArUco tag frame: origin at the tag's centre, x towards the marker image's right (columns),
  y towards its top row, z out of the tag; its corners in ArUco order (top-left, top-right,
  bottom-right, bottom-left of the marker image) are (−s/2, s/2), (s/2, s/2), (s/2, −s/2), (−s/2, −s/2).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SHAPES = ("rectangle", "arrow")
TAG_KINDS = ("apriltag", "aruco")
APRILTAG_FAMILIES = ("16h5", "25h9", "36h10", "36h11")
ARROW_HEAD, ARROW_SHAFT = 0.4, 0.4
QUIET_MODULES = 2
TEXTURE_PX_PER_MODULE = 8


@dataclass(frozen=True)
class TargetLook:
    """A scene target (module doc).  `size` (2,) is the bounding box of the plate (m); `tag` is
    (kind, family, id) for a tag, with `tag_size` its black square's side; `texture` the plate's
    image for pybullet (grey uint8, rows from the top of the marker image), None for a plain colour."""

    spec: str
    plate: np.ndarray
    marks: tuple[np.ndarray, ...] = ()
    size: tuple[float, float] = (0.0, 0.0)
    tag: tuple[str, str, int] | None = None
    tag_size: float | None = None
    texture: np.ndarray | None = None

    @property
    def symmetric(self) -> bool:
        """Whether the look is centrally symmetric (its orientation known modulo 180° only)."""
        return self.spec == "rectangle"

    @property
    def module(self) -> float:
        """A tag's module side (m): `tag_size` over the marker's modules per side (border included)."""
        if self.tag is None:
            raise ValueError(f"scene target {self.spec!r} is not a tag")
        return self.tag_size / (len(self.texture) // TEXTURE_PX_PER_MODULE - 2 * QUIET_MODULES)

    def tag_corners(self) -> np.ndarray:
        """(4, 2) target-frame corners of a tag's black square in ArUco order (module doc)."""
        if self.tag is None:
            raise ValueError(f"scene target {self.spec!r} is not a tag")
        h = self.tag_size / 2
        return np.array([[-h, h], [h, h], [h, -h], [-h, -h]])


def arrow_outline(size) -> np.ndarray:
    """(7, 2) vertices of the arrow (module doc), counter-clockwise about +z, starting at the tip."""
    L, W = (float(v) for v in size)
    xh, w = L / 2 - ARROW_HEAD * L, ARROW_SHAFT * W / 2
    return np.array([[L / 2, 0.0], [xh, W / 2], [xh, w], [-L / 2, w], [-L / 2, -w], [xh, -w], [xh, -W / 2]])


def tag_dictionary(kind: str, family: str):
    """The cv2.aruco dictionary of "apriltag" + 16h5/25h9/36h10/36h11 or "aruco" + e.g. 4X4_50."""
    name = f"DICT_APRILTAG_{family}" if kind == "apriltag" else f"DICT_{family.upper()}"
    if kind not in TAG_KINDS or (kind == "apriltag" and family not in APRILTAG_FAMILIES) \
            or (kind == "aruco" and family.upper().startswith("APRILTAG")) or not hasattr(cv2.aruco, name):
        raise ValueError(f"scene target: no {kind} dictionary {family!r} (AprilTag families "
                         f"{', '.join(APRILTAG_FAMILIES)}; ArUco e.g. 4X4_50, 6X6_250, ARUCO_ORIGINAL)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def tag_modules(kind: str, family: str, tag_id: int) -> np.ndarray:
    """The marker's module grid ((n+2)², 1 white, 0 black; its border black), row 0 at the top."""
    d = tag_dictionary(kind, family)
    n = d.markerSize + 2
    if not 0 <= tag_id < d.bytesList.shape[0]:
        raise ValueError(f"scene target: {kind}:{family} has ids 0..{d.bytesList.shape[0] - 1}, got {tag_id}")
    return (cv2.aruco.generateImageMarker(d, tag_id, n, borderBits=1) > 127).astype(np.uint8)


def _rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def parse_scene_target(spec: str, size=(0.06, 0.04), tag_size: float = 0.05) -> TargetLook:
    """The look of `spec` (module doc); ValueError naming what is wrong."""
    if not isinstance(spec, str):
        raise ValueError(f"scene target: expected a name, got {spec!r}")
    L, W = (float(v) for v in size)
    if spec == "rectangle":
        return TargetLook(spec, _rectangle(-L / 2, -W / 2, L / 2, W / 2), size=(L, W))
    if spec == "arrow":
        return TargetLook(spec, arrow_outline((L, W)), size=(L, W))
    parts = spec.split(":")
    if parts[0] not in TAG_KINDS or len(parts) not in (2, 3):
        raise ValueError(f"scene target {spec!r}: expected {', '.join(SHAPES)}, apriltag:FAMILY[:ID] or aruco:DICT[:ID]")
    try:
        tag_id = int(parts[2]) if len(parts) == 3 else 0
    except ValueError:
        raise ValueError(f"scene target {spec!r}: the tag id must be an integer") from None
    if not (isinstance(tag_size, (int, float)) and np.isfinite(tag_size) and tag_size > 0):
        raise ValueError(f"scene target {spec!r}: tag_size must be a positive length (m), got {tag_size!r}")
    grid = tag_modules(parts[0], parts[1], tag_id)
    n = grid.shape[0]
    module = tag_size / n
    half = tag_size / 2 + QUIET_MODULES * module
    marks = []
    for r in range(n):  # black runs of each module row, as rectangles (x right, y up: row 0 at y = s/2)
        row = np.concatenate([[1], grid[r], [1]])
        starts = np.flatnonzero((row[1:-1] == 0) & (row[:-2] == 1))
        ends = np.flatnonzero((row[1:-1] == 0) & (row[2:] == 1)) + 1
        y1 = tag_size / 2 - r * module
        marks += [_rectangle(-tag_size / 2 + a * module, y1 - module, -tag_size / 2 + b * module, y1)
                  for a, b in zip(starts, ends, strict=True)]
    padded = np.pad(grid, QUIET_MODULES, constant_values=1) * 255
    texture = np.kron(padded, np.ones((TEXTURE_PX_PER_MODULE, TEXTURE_PX_PER_MODULE), np.uint8)).astype(np.uint8)
    canonical = f"{parts[0]}:{parts[1]}:{tag_id}"
    return TargetLook(canonical, _rectangle(-half, -half, half, half), tuple(marks), (2 * half, 2 * half),
                      (parts[0], parts[1], tag_id), float(tag_size), texture)
