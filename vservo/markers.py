"""Fiducial markers (AprilTag and ArUco, with OpenCV's ArUco module) and exact polygon moments.

Detection (`detect_tags`): `cv2.aruco.ArucoDetector` on the grey image with the family's
dictionary (`dictionary`), which finds the quads and decodes the ids.  Corners are in pixels with
pixel centres at integer (u, v) (the OpenCV convention), in ArUco order: the tag's top-left,
top-right, bottom-right, bottom-left as printed, i.e. clockwise on the screen.

Corner refinement (`refine`).  OpenCV's own, measured on anti-aliased renders of a 5 cm tag at
0.25–0.6 m (tests/test_markers.py's scene, 16 poses): `CORNER_REFINE_APRILTAG` worst 0.53 px
(median 0.16) once its corners are taken back from the AprilTag library's convention (pixel
centres at (u + ½, v + ½), AprilRobotics/apriltag issue 121; `APRILTAG_CORNER_OFFSET`), and it is
worst on a tag seen square to the pixel grid; `CORNER_REFINE_SUBPIX` worst 0.38 px (median 0.25);
none: 1.4 px.  So the default, "edges", takes OpenCV's unrefined quad and fits each side as a
line (`refine_corners`): across the side, at EDGE_SAMPLES places, a grey profile (bilinear, every
EDGE_STEP_PX, reaching ±EDGE_REACH_CELLS of a cell so it stays within the black border and the
white margin); the edge is where the profile crosses the middle of its darkest and brightest
values (exact for a straight edge blurred by any point-symmetric kernel: defocus, the pixel's
box); a total-least-squares line through each side's points, refitted without those beyond
3σ; the corners are the intersections of adjacent lines.  Measured the same way: worst 0.15 px
(median 0.07), for AprilTag and ArUco families alike; on the simulator's exact-coverage render
(`hal.sim`, 320×240, 12 poses tilted up to 35°) worst 0.033 px, the pose within 0.07 mm / 0.16°.
When a side gives too few points (a tag cut by the image border, occluded) OpenCV's corners are
kept.  Cost on a 640×480 frame with one tag (shared 2-core machine): detectMarkers unrefined
0.75–1.1 ms, the edge fit +0.45 ms, the pose +0.06 ms, `tag_features` 0.2 ms; OpenCV's
CORNER_REFINE_APRILTAG would add about 2 ms, CORNER_REFINE_SUBPIX nothing measurable.

Pose (`Tag.T_camera_tag`, 4×4, metres), when the intrinsics and the tag size (the side of the
black square) are known: `cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)` (Collins & Bartoli's
infinitesimal plane-based pose, the square special case) with the intrinsics' distortion, in
OpenCV's ArUco tag frame: origin at the tag's centre, x right, y up, z out of the tag (towards a
camera that sees it), the object points in the order IPPE_SQUARE requires, which is the ArUco
corner order: (−s/2, s/2, 0), (s/2, s/2, 0), (s/2, −s/2, 0), (−s/2, −s/2, 0).  A point X of the
tag is seen at X_c = T_camera_tag · X.

Moments (`polygon_moments`, `vservo.synthetic.polygon_moments` as an array, vectorised): a tag's features
are those of its quadrilateral, whose moments are exact by Green's theorem (Steger 1996): for the
polygon (x_i, y_i), i = 0…n−1 (closed), with A_i = x_i y_(i+1) − x_(i+1) y_i,

    m_pq = 1 / ((p+q+2)(p+q+1) C(p+q, p)) · Σ_i A_i Σ_(k≤p) Σ_(l≤q) C(k+l, l) C(p+q−k−l, q−l)
           · x_i^k x_(i+1)^(p−k) y_i^l y_(i+1)^(q−l),

taken with the sign that makes m00 > 0 (either orientation).  The central moments are those of
the polygon moved to its centroid (no cancellation from large coordinates).

Tag features (`tag_features`): the corners are normalized (undistorted, x = (u − c_x)/f_x) and
the moments taken of the normalized quadrilateral, which is the same as
μ_pq(normalized) = μ_pq(pixels)/(f_x^(p+1) f_y^(q+1)) without distortion (`vservo.features`).
A square's second-order moments have no axis (μ20 = μ02, μ11 = 0), so α is not the moments'
axis but the direction of the tag's own x axis in the image, α = atan2(d_y, d_x) with
d = (c1 − c0) + (c2 − c3) (top and bottom sides, normalized), taken modulo π like every α
(`vservo.features.wrap_half_pi`); the corners, in the tag's order, give the full turn.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache
from math import comb

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.features import MAX_ORDER, Features, mu_tuple, wrap_half_pi

logger = logging.getLogger(__name__)

__all__ = ["APRILTAG_FAMILIES", "ARUCO_FAMILIES", "KINDS", "Tag", "detect_tags", "dictionary",
           "polygon_moments", "refine_corners", "render_tag", "tag_alpha_row", "tag_features",
           "tag_object_points"]

KINDS = ("apriltag", "aruco")
APRILTAG_FAMILIES = {"16h5", "25h9", "36h10", "36h11"}  # cv2.aruco.DICT_APRILTAG_*
#: cv2.aruco.DICT_<family> of the ArUco kind (matched without regard to case).
ARUCO_FAMILIES = tuple(f"{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)) + (
    "ARUCO_ORIGINAL", "ARUCO_MIP_36h12")
#: What CORNER_REFINE_APRILTAG's corners are shifted by, back to pixel centres at integers (module docstring):
#: without it every corner of a rendered tag sits (+0.5, +0.5) px off.
APRILTAG_CORNER_OFFSET = -0.5
#: Corner refinements of `detect_tags` (module docstring).
REFINEMENTS = ("edges", "apriltag", "subpix", "none")
#: Edge refinement: profiles reach ± this many cells across a side, clamped to this range of pixels,
#: sampled every EDGE_STEP_PX, at EDGE_SAMPLES places per side, EDGE_MARGIN of the side (at least the
#: reach + 1 px) away from its corners; a profile needs EDGE_MIN_CONTRAST grey levels, a side EDGE_MIN_POINTS.
EDGE_REACH_CELLS, EDGE_REACH_PX, EDGE_STEP_PX = 0.8, (1.5, 6.0), 0.25
EDGE_SAMPLES, EDGE_MARGIN, EDGE_MIN_CONTRAST, EDGE_MIN_POINTS = 24, 0.1, 20.0, 6
_FRACTIONS = np.linspace(0.0, 1.0, EDGE_SAMPLES)
_ROWS = np.arange(4 * EDGE_SAMPLES)
#: The white margin `render_tag` puts around the marker, in marker cells (the quiet zone).
QUIET_ZONE_CELLS = 2


def _canonical(kind: str, family: str) -> tuple[str, str]:
    """(kind, family) spelled as the tables have them; ValueError naming what is unknown."""
    kind = str(kind).lower()
    if kind not in KINDS:
        raise ValueError(f"tag kind {kind!r}: choose one of {', '.join(KINDS)}")
    family = str(family)
    names = APRILTAG_FAMILIES if kind == "apriltag" else ARUCO_FAMILIES
    for name in names:
        if name.lower() == family.lower():
            return kind, name
    raise ValueError(f"{kind} family {family!r}: choose one of {', '.join(sorted(names))}")


def dictionary(kind: str, family: str):
    """The cv2.aruco dictionary of `kind` ("apriltag"/"aruco") and `family` ("36h11", "4X4_50", …)."""
    kind, family = _canonical(kind, family)
    name = f"DICT_APRILTAG_{family}" if kind == "apriltag" else f"DICT_{family}"
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@lru_cache(maxsize=32)
def _detector(kind: str, family: str, refine: str):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {"edges": cv2.aruco.CORNER_REFINE_NONE, "none": cv2.aruco.CORNER_REFINE_NONE,
                                     "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
                                     "subpix": cv2.aruco.CORNER_REFINE_SUBPIX}[refine]
    return cv2.aruco.ArucoDetector(dictionary(kind, family), params)


_PREV = np.array([3, 0, 1, 2])   # side i−1 (from corner i−1 to corner i) of each corner i
_NEXT = np.array([1, 2, 3, 0])


def _fit_lines(pts: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(normals (4, 2), offsets (4,)) of the weighted total-least-squares lines n·x = c through each
    side's points (4, k, 2), weights (4, k): the normal is the least-variance direction of the weighted
    scatter [[a, b], [b, d]], at angle ½·atan2(2b, a − d) + π/2; None when a side has fewer than
    EDGE_MIN_POINTS points."""
    total = w.sum(axis=1)
    if not np.all(total >= EDGE_MIN_POINTS):
        return None
    x, y = pts[..., 0], pts[..., 1]
    cx, cy = (w * x).sum(axis=1) / total, (w * y).sum(axis=1) / total
    qx, qy = x - cx[:, None], y - cy[:, None]
    a, b, d = (w * qx * qx).sum(axis=1), (w * qx * qy).sum(axis=1), (w * qy * qy).sum(axis=1)
    phi = 0.5 * np.arctan2(2.0 * b, a - d)
    nx, ny = -np.sin(phi), np.cos(phi)
    return np.stack([nx, ny], axis=1), nx * cx + ny * cy


def refine_corners(gray: np.ndarray, corners: np.ndarray, cells: int) -> np.ndarray | None:
    """The corners (4, 2, clockwise on the screen, dark inside) refined on the edges (module docstring):
    each side's edge points at the mid-level crossing of grey profiles across it, a line fitted through
    them, the corners the intersections of adjacent lines; None when a side gives too few points, or a
    corner would move further than the profiles reach."""
    c = np.asarray(corners, dtype=float)
    side = c[_NEXT] - c
    length = np.sqrt((side ** 2).sum(axis=1))
    if not np.all(length > 2.0):
        return None
    t = side / length[:, None]
    n = np.stack([t[:, 1], -t[:, 0]], axis=1)                        # outward (clockwise, y down)
    r = min(max(EDGE_REACH_CELLS * float(length.min()) / cells, EDGE_REACH_PX[0]), EDGE_REACH_PX[1])
    d = np.arange(-r, r + 1e-9, EDGE_STEP_PX)
    margin = np.maximum(r + 1.0, EDGE_MARGIN * length)
    s = margin[:, None] + _FRACTIONS[None, :] * (length - 2 * margin)[:, None]       # (4, k)
    base = c[:, None, :] + s[..., None] * t[:, None, :]                             # (4, k, 2) on the side
    P = base.reshape(-1, 1, 2) + d[None, :, None] * np.repeat(n, EDGE_SAMPLES, axis=0)[:, None, :]
    height, width = gray.shape
    lo_xy = np.maximum(np.floor(c.min(axis=0) - r).astype(int) - 1, 0)        # every profile point is
    hi_xy = np.minimum(np.ceil(c.max(axis=0) + r).astype(int) + 2, (width, height))   # within r of the quad
    if np.any(hi_xy <= lo_xy):
        return None
    roi = gray[lo_xy[1]:hi_xy[1], lo_xy[0]:hi_xy[0]].astype(np.float32)   # float: bilinear values unrounded
    P = (P - lo_xy).astype(np.float32)
    v = cv2.remap(roi, P[..., 0], P[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lo, hi = v.min(axis=1), v.max(axis=1)
    level = 0.5 * (lo + hi)
    cross = (v[:, :-1] < level[:, None]) & (v[:, 1:] >= level[:, None])
    cost = np.where(cross, np.abs(d[:-1]), np.inf)
    i0 = np.argmin(cost, axis=1)
    rows = _ROWS
    ok = np.isfinite(cost[rows, i0]) & (hi - lo >= EDGE_MIN_CONTRAST)
    v0, v1 = v[rows, i0].astype(np.float64), v[rows, i0 + 1].astype(np.float64)
    dc = d[i0] + (level - v0) / np.where(v1 > v0, v1 - v0, 1.0) * EDGE_STEP_PX
    pts = (base.reshape(-1, 2) + dc[:, None] * np.repeat(n, EDGE_SAMPLES, axis=0)).reshape(4, EDGE_SAMPLES, 2)
    w = ok.reshape(4, EDGE_SAMPLES).astype(np.float64)
    fit = _fit_lines(pts, w)
    if fit is None:
        return None
    res = np.abs((pts @ fit[0][:, :, None])[..., 0] - fit[1][:, None])      # drop the points beyond 3σ
    sigma = 1.25 * (w * res).sum(axis=1) / w.sum(axis=1)                     # (σ from the mean absolute
    keep = res <= np.maximum(3.0 * sigma, 0.05)[:, None]                     # residual), refit
    if not keep[w > 0].all():
        fit = _fit_lines(pts, w * keep)
        if fit is None:
            return None
    normal, offset = fit
    n1, n2, c1, c2 = normal[_PREV], normal, offset[_PREV], offset                   # corner i: sides i−1, i
    det = n1[:, 0] * n2[:, 1] - n1[:, 1] * n2[:, 0]
    if not np.all(np.abs(det) > 1e-6):
        return None
    out = np.stack([(c1 * n2[:, 1] - c2 * n1[:, 1]) / det, (n1[:, 0] * c2 - n2[:, 0] * c1) / det], axis=1)
    if np.abs(out - c).max() > r + 1.0:
        return None
    return out


@dataclass(frozen=True)
class Tag:
    """One detected tag: its id, its corners (4, 2) in pixels (ArUco order, module docstring) and
    its pose T_camera_tag (4×4, metres, ArUco tag frame), None without intrinsics and tag size."""

    id: int
    corners_px: np.ndarray
    T_camera_tag: np.ndarray | None = None

    def to_dict(self) -> dict:
        """{"id", "corners_px": [[u, v] ×4], "T_camera_tag": 4×4 list or None} (for --json)."""
        return {"id": self.id, "corners_px": self.corners_px.tolist(),
                "T_camera_tag": None if self.T_camera_tag is None else self.T_camera_tag.tolist()}


def tag_object_points(tag_size: float) -> np.ndarray:
    """The corners in the tag frame (4, 3), in the order SOLVEPNP_IPPE_SQUARE requires (module docstring)."""
    h = tag_size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _pose(corners_px: np.ndarray, intrinsics: CameraIntrinsics, tag_size: float) -> np.ndarray | None:
    ok, rvec, tvec = cv2.solvePnP(tag_object_points(tag_size), corners_px.reshape(4, 1, 2),
                                  intrinsics.matrix, np.array(intrinsics.dist, float), flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T


def detect_tags(image, kind: str, family: str, *, intrinsics: CameraIntrinsics | None = None,
                tag_size: float | None = None, refine: str = "edges") -> list[Tag]:
    """Every tag of `kind`/`family` in `image` (grey or BGR), sorted by id (module docstring); the
    pose of each when both `intrinsics` and `tag_size` (m, the black square's side) are given.
    `refine`: "edges" (the edge-line fit, default), or OpenCV's own "apriltag", "subpix", "none"."""
    kind, family = _canonical(kind, family)
    if refine not in REFINEMENTS:
        raise ValueError(f"corner refinement {refine!r}: choose one of {', '.join(REFINEMENTS)}")
    if tag_size is not None and not (math.isfinite(tag_size) and tag_size > 0):
        raise ValueError(f"tag size must be a positive number of metres, got {tag_size}")
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise ValueError(f"detect_tags: expected a grey or colour image, got shape {image.shape}")
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    detector = _detector(kind, family, refine)
    corners, ids, _ = detector.detectMarkers(image)
    if ids is None:
        return []
    cells = detector.getDictionary().markerSize + 2 * detector.getDetectorParameters().markerBorderBits
    tags = []
    for c, tag_id in zip(corners, ids.ravel()):
        c = c.reshape(4, 2).astype(np.float64)
        if refine == "apriltag":
            c += APRILTAG_CORNER_OFFSET
        elif refine == "edges":
            refined = refine_corners(image, c, cells)
            if refined is None:
                logger.debug("%s %s tag %d: edge refinement failed, OpenCV's corners kept", kind, family, tag_id)
            else:
                c = refined
        pose = _pose(c, intrinsics, tag_size) if intrinsics is not None and tag_size is not None else None
        tags.append(Tag(int(tag_id), c, pose))
    return sorted(tags, key=lambda t: t.id)


@lru_cache(maxsize=MAX_ORDER + 1)
def _green_coefficients(order: int) -> np.ndarray:
    """C[p, q, k, l] = C(k+l, l) C(p+q−k−l, q−l) / ((p+q+2)(p+q+1) C(p+q, p)) for k ≤ p, l ≤ q,
    p + q ≤ order (zero elsewhere): Green's theorem's weights (module docstring)."""
    n = order + 1
    C = np.zeros((n, n, n, n))
    for p in range(n):
        for q in range(n - p):
            norm = (p + q + 2) * (p + q + 1) * comb(p + q, p)
            for k in range(p + 1):
                for j in range(q + 1):
                    C[p, q, k, j] = comb(k + j, j) * comb(p + q - k - j, q - j) / norm
    return C


def _raw_moments(v: np.ndarray, order: int) -> np.ndarray:
    """m[p, q] by Green's theorem, m00 > 0 either way round (the array form of
    `vservo.synthetic.polygon_moments`, vectorised: A[i, p, k] = x_i^k x_(i+1)^(p−k),
    B[i, q, l] = y_i^l y_(i+1)^(q−l), m = Σ_kl C[p, q, k, l] Σ_i cross_i A[i, p, k] B[i, q, l])."""
    x, y = v[:, 0], v[:, 1]
    x1, y1 = np.concatenate((x[1:], x[:1])), np.concatenate((y[1:], y[:1]))
    cross = x * y1 - x1 * y
    k = np.arange(order + 1)
    expo = k[:, None] - k[None, :]                       # p − k, used where k ≤ p
    valid = expo >= 0
    expo = np.where(valid, expo, 0)
    A = np.where(valid, x[:, None, None] ** k * x1[:, None, None] ** expo, 0.0)
    B = np.where(valid, y[:, None, None] ** k * y1[:, None, None] ** expo, 0.0)
    S = np.tensordot(cross, A[:, :, None, :, None] * B[:, None, :, None, :], 1)    # [p, q, k, l]
    m = (S * _green_coefficients(order)).sum(axis=(2, 3))
    return -m if m[0, 0] < 0 else m


def polygon_moments(vertices, order: int, *, central: bool = False) -> np.ndarray:
    """Exact moments of the simple polygon `vertices` (n ≥ 3, (n, 2), either orientation, not
    closed: the last vertex joins the first) as an array [p, q] for p + q ≤ `order` ≤ MAX_ORDER (zero
    above): raw m_pq = ∫∫ x^p y^q dx dy by Green's theorem (module docstring), or with `central` the
    central μ_pq (about the centroid; μ10 = μ01 = 0).  A polygon of zero area has zero moments."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
        raise ValueError(f"polygon_moments: expected n ≥ 3 vertices of shape (n, 2), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("polygon_moments: the vertices contain NaN or infinite values")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 0 <= order <= MAX_ORDER:
        raise ValueError(f"polygon_moments: order must be an integer in 0..{MAX_ORDER}, got {order!r}")
    order = int(order)
    if not central:
        return _raw_moments(v, order)
    head = _raw_moments(v, 1)
    if head[0, 0] == 0.0:
        return np.zeros((order + 1, order + 1))
    mu = _raw_moments(v - (head[1, 0] / head[0, 0], head[0, 1] / head[0, 0]), order)
    if order >= 1:
        mu[1, 0] = mu[0, 1] = 0.0
    return mu


def tag_features(tag: Tag, intrinsics: CameraIntrinsics, order: int = 3, corners: bool = True) -> Features:
    """The moment features of the tag's quadrilateral in normalized coordinates (module docstring):
    centroid, area a = m00, α of the tag's x axis (mod π), `mu` (orders 2–3), `central` (every
    μ_pq, p + q ≤ order) when order > 3, `corners` (normalized, ArUco order: positive shoelace sum,
    as `vservo.features` orders them) with `corners`; m00, centroid_px, bbox and corners_px in pixels,
    `tag_id`, `T_camera_target` (the tag's pose, when known) and `symmetric` True (a square: α's
    branch comes from the corners' order, not from the third-order moments)."""
    c_px = np.asarray(tag.corners_px, dtype=float).reshape(4, 2)
    xy = intrinsics.normalize(c_px)
    extras = {"tag_id": int(tag.id), "T_camera_target": tag.T_camera_tag, "corners_px": c_px}
    raw = _raw_moments(xy, 1)
    if intrinsics.dist:
        raw_px = _raw_moments(c_px, 1)
        m00_px, centroid_px = raw_px[0, 0], (raw_px[1, 0] / raw_px[0, 0], raw_px[0, 1] / raw_px[0, 0])
    else:   # an affine map of the normalized quadrilateral
        m00_px = raw[0, 0] * intrinsics.fx * intrinsics.fy
        centroid_px = tuple(intrinsics.to_pixels(raw[[1, 0], [0, 1]] / raw[0, 0]))
    if not m00_px >= 1.0:
        return Features.invalid(f"tag {tag.id}: its corners enclose no area (under a pixel)", **extras)
    xg, yg = raw[1, 0] / raw[0, 0], raw[0, 1] / raw[0, 0]
    mu = _raw_moments(xy - (xg, yg), max(order, 3))     # the moments about the centroid: central ones
    mu[1, 0] = mu[0, 1] = 0.0
    d = (xy[1] - xy[0]) + (xy[2] - xy[3])
    x0, y0 = np.floor(c_px.min(axis=0)).astype(int)
    x1, y1 = np.ceil(c_px.max(axis=0)).astype(int)
    return Features(float(xg), float(yg), float(raw[0, 0]), float(wrap_half_pi(math.atan2(d[1], d[0]))),
                    mu=mu_tuple(mu), m00=float(m00_px), centroid_px=(float(centroid_px[0]), float(centroid_px[1])),
                    bbox=(int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)),
                    central=mu if order > 3 else None, corners=xy if corners else None, symmetric=True, **extras)


def tag_alpha_row(features: Features, depth: float | None = None) -> np.ndarray:
    """∂α/∂v_c (6,) of a tag's α (`tag_features`: α = atan2(d_y, d_x), d = (c1 − c0) + (c2 − c3)) from
    its normalized corners: L_α = (d_x L_dy − d_y L_dx)/|d|², L_d = L_c1 − L_c0 + L_c2 − L_c3 with the
    corners' point interaction rows (`vservo.interaction.point_rows`) at their depths (where their rays
    meet the tag's plane, from `T_camera_target`, when known; else all at `depth`).  The moments' α row
    (`vservo.interaction.alpha_row`) is 0/0 for a square."""
    from vservo.interaction import point_rows
    if features.corners is None:
        raise ValueError("tag_alpha_row: the features hold no corners")
    xy = np.asarray(features.corners, float)
    if features.T_camera_target is not None:     # the ray Z·(x, y, 1) meets the tag's plane n·X = n·t
        T = np.asarray(features.T_camera_target, float)
        n = T[:3, 2]
        z = float(n @ T[:3, 3]) / (xy @ n[:2] + n[2])
    elif depth is not None:
        z = np.full(4, float(depth))
    else:
        raise ValueError("tag_alpha_row: give the depth when the features hold no pose")
    L = point_rows(xy, z).reshape(4, 2, 6)
    d = (xy[1] - xy[0]) + (xy[2] - xy[3])
    Ld = L[1] - L[0] + L[2] - L[3]
    return (d[0] * Ld[1] - d[1] * Ld[0]) / float(d @ d)


def render_tag(kind: str, family: str, tag_id: int, side_px: int, border_bits: int = 1) -> np.ndarray:
    """The tag's image (uint8, black on white): `cv2.aruco.generateImageMarker` of `side_px` pixels
    (the black square, `border_bits` cells of black border included) inside a white quiet zone of
    q = round(QUIET_ZONE_CELLS · side_px / cells) pixels on every side (cells = the family's bits +
    2·border_bits), so the image is side_px + 2q wide; a multiple of cells gives equal cells."""
    d = dictionary(kind, family)
    n_ids = d.bytesList.shape[0]
    if isinstance(tag_id, bool) or not isinstance(tag_id, (int, np.integer)) or not 0 <= tag_id < n_ids:
        raise ValueError(f"{kind} {family}: tag id must be an integer in 0..{n_ids - 1}, got {tag_id!r}")
    if isinstance(border_bits, bool) or not isinstance(border_bits, (int, np.integer)) or border_bits < 1:
        raise ValueError(f"border_bits must be an integer ≥ 1, got {border_bits!r}")
    cells = d.markerSize + 2 * border_bits
    if isinstance(side_px, bool) or not isinstance(side_px, (int, np.integer)) or side_px < cells:
        raise ValueError(f"side_px must be an integer of at least the tag's {cells} cells, got {side_px!r}")
    marker = cv2.aruco.generateImageMarker(d, int(tag_id), int(side_px), borderBits=int(border_bits))
    q = round(QUIET_ZONE_CELLS * side_px / cells)
    return cv2.copyMakeBorder(marker, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
