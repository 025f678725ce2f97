"""A small pinhole renderer of a planar rectangular target, and exact polygon moments.

The target is a w×h rectangle centred at the origin of its frame, in its z = 0 plane,
sides along x (w) and y (h).  Given T_camera_target (the target pose in the camera frame,
camera z forward), its corners project to x = X/Z, y = Y/Z; a pinhole image of a polygon is
the polygon of the projected corners (lines stay lines), rasterised with `cv2.fillPoly`
at 1/2^shift pixel vertex precision on a supersampled grid, pixel centres at integer coordinates.  With lens
distortion the edges are subdivided before distorting.

`polygon_moments` gives the raw moments of a simple polygon by Green's theorem
(Steger 1996): with c_k = x_k y_{k+1} − x_{k+1} y_k,
  m_pq = 1/((p+q+2)(p+q+1)·C(p+q, p)) Σ_k c_k Σ_{i≤p} Σ_{j≤q} C(i+j, i)·C(p+q−i−j, q−j)
         · x_k^i x_{k+1}^(p−i) y_k^j y_{k+1}^(q−j),
made orientation-independent (m00 > 0), for any order p + q ≤ `order`.
`target_features` turns them into `Features` carrying the central moments up to that order and
the projected corners, the exact counterpart of `vservo.vision.features.extract_features`.
"""
from __future__ import annotations

from math import comb

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import check_transform
from vservo.vision.features import Features, central_from_raw, features_from_central, mu_tuple, shoelace

DEFAULT_SIZE = (0.06, 0.04)  # metres: a 3:2 rectangle (a square has no orientation)
MAX_ORDER = 8


def target_corners(size=DEFAULT_SIZE) -> np.ndarray:
    """The 4 corners (4, 3) of the w×h target in its own frame, counter-clockwise seen from +z."""
    w, h = size
    if not (w > 0 and h > 0):
        raise ValueError(f"target size must be positive, got {size}")
    return np.array([[-w / 2, -h / 2, 0.0], [w / 2, -h / 2, 0.0], [w / 2, h / 2, 0.0], [-w / 2, h / 2, 0.0]])


def project(T_camera_target, points) -> np.ndarray:
    """Normalized image coordinates (N, 2) of target-frame points (N, 3); ValueError if any is at Z ≤ 0."""
    T = check_transform(T_camera_target, "T_camera_target")
    pc = np.asarray(points, float) @ T[:3, :3].T + T[:3, 3]
    if np.any(pc[:, 2] <= 1e-9):
        raise ValueError("target is (partly) behind the camera (a corner at Z ≤ 0)")
    return pc[:, :2] / pc[:, 2:]


def moment_orders(order: int) -> tuple[tuple[int, int], ...]:
    """(p, q) with p + q ≤ order, by total order then decreasing p: (0,0) (1,0) (0,1) (2,0) (1,1) …"""
    return tuple((p, s - p) for s in range(order + 1) for p in range(s, -1, -1))


def polygon_moments(xy, order: int = 3) -> dict[str, float]:
    """Raw moments m_pq, p + q ≤ order (≤ MAX_ORDER), of the simple polygon with vertices xy (N, 2),
    by Green's theorem; keys "m{p}{q}"."""
    xy = np.asarray(xy, float)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3:
        raise ValueError(f"polygon needs (N ≥ 3, 2) vertices, got shape {xy.shape}")
    if not (isinstance(order, int) and 0 <= order <= MAX_ORDER):
        raise ValueError(f"moment order must be an integer in 0..{MAX_ORDER}, got {order!r}")
    x0, y0 = xy[:, 0], xy[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cross = x0 * y1 - x1 * y0
    out = {}
    for p, q in moment_orders(order):
        acc = sum(comb(i + j, i) * comb(p + q - i - j, q - j) * x0**i * x1**(p - i) * y0**j * y1**(q - j)
                  for i in range(p + 1) for j in range(q + 1))
        out[f"m{p}{q}"] = float(cross @ acc) / ((p + q + 2) * (p + q + 1) * comb(p + q, p))
    if out["m00"] < 0:  # clockwise vertices
        out = {k: -v for k, v in out.items()}
    return out


def target_features(T_camera_target, size=DEFAULT_SIZE, *, order: int = 3, **kw) -> Features:
    """Exact features of the projected target: analytic moments (normalized coordinates) up to
    `order` ≥ 3 (central moments in `Features.central` when > 3) and the projected corners
    (`Features.corners`, in the order of `vservo.vision.features.find_corners`: positive shoelace sum)."""
    if not (isinstance(order, int) and 3 <= order <= MAX_ORDER):
        raise ValueError(f"moment order must be an integer in 3..{MAX_ORDER}, got {order!r}")
    corners = project(T_camera_target, target_corners(size))
    if shoelace(corners) < 0:
        corners = corners[::-1].copy()
    m = polygon_moments(corners, order)
    raw = np.zeros((order + 1, order + 1))
    for key, v in m.items():
        raw[int(key[1]), int(key[2])] = v
    if not raw[0, 0] > 0:
        return Features.invalid(f"region has no area (m00 = {raw[0, 0]})")
    mu = central_from_raw(raw)
    return features_from_central(raw[1, 0] / raw[0, 0], raw[0, 1] / raw[0, 0], raw[0, 0], mu_tuple(mu),
                                 central=mu if order > 3 else None, corners=corners, **kw)


def target_pixels(intrinsics: CameraIntrinsics, T_camera_target, size=DEFAULT_SIZE) -> np.ndarray:
    """The target's outline in pixels: its 4 corners, or 32 points per edge with lens distortion."""
    corners = target_corners(size)
    if intrinsics.dist:
        t = np.linspace(0.0, 1.0, 32, endpoint=False)[:, None]
        corners = np.concatenate([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, axis=0))])
    return intrinsics.to_pixels(project(T_camera_target, corners))


def render_target(intrinsics: CameraIntrinsics, T_camera_target, *, size=DEFAULT_SIZE,
                  colour=40, background=210, supersample: int = 4, shift: int = 8) -> np.ndarray:
    """uint8 image of the target: H×W for grey `colour`/`background`, H×W×3 if either is a BGR triple.

    The polygon is filled on a grid `supersample` times finer (pixel (u, v) covers the fine pixels
    of [u − ½, u + ½]·s) and area-averaged back, so edge pixels get their coverage fraction (an
    anti-aliased image, like a real sensor's); supersample=1 gives the bare binary `cv2.fillPoly`."""
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    s = int(supersample)
    h, w = intrinsics.height, intrinsics.width
    pts = (target_pixels(intrinsics, T_camera_target, size) + 0.5) * s - 0.5
    pts = np.round(pts * (1 << shift))
    if np.abs(pts).max() >= 2**31:
        raise ValueError("target projects too far outside the image to rasterise")
    fine = np.zeros((h * s, w * s), np.uint8)
    cv2.fillPoly(fine, [pts.astype(np.int32)], 255, lineType=cv2.LINE_8, shift=shift)
    coverage = cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA) if s > 1 else fine
    colour, background = np.asarray(colour, np.float32), np.asarray(background, np.float32)
    channels = 3 if colour.ndim or background.ndim else 1
    coverage = coverage.astype(np.float32) / 255.0
    if channels == 3:
        coverage = coverage[..., None]
    return np.round(background + (colour - background) * coverage).astype(np.uint8)


def facing_pose(depth: float, *, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """T_camera_target of a target parallel to the image at `depth`, centred at (x, y), turned by `yaw`
    about the optical axis (yaw = 0: the target's long side along the camera x axis)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = (x, y, depth)
    return T
