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
kept.  OpenCV's CORNER_REFINE_APRILTAG would add about 2 ms a frame, CORNER_REFINE_SUBPIX nothing
measurable.

Cost.  At some tens of microseconds a tag, numpy's per-call overhead was the cost of the edge fit,
the pose and the moments, so each is one compiled call (numba, nopython, cached on disk like
`vservo.resolution.kernels`): `_refine_quad` (the profiles sampled bilinearly in double precision, the border
replicated), `_ippe_square` and `_tag_moments`.  The first use with an empty numba cache compiles
them (about 9 s on the shared 2-core machine); a process with the cache warm pays about 0.5 s of
numba start-up at its first tag.  Per 640×480 frame with one tag, after detectMarkers (unrefined,
0.7–1.2 ms), each stage adds some 10–50 µs (`vservo bench --only frontend --json`, "parts_us" of
"tags": the bookkeeping of `detect_tags`, the edge fit, the pose, `tag_features`), about twice its
cost in isolation (detectMarkers leaves the caches cold).

Pose (`Tag.T_camera_tag`, 4×4, metres), when the intrinsics and the tag size (the side of the
black square) are known: Collins & Bartoli's infinitesimal plane-based pose for a square
(`_ippe_square`: the algorithm of `cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`, whose pose it gives to
1e-6 on random views, tests/test_markers.py, and exact corners give the pose back within 1e-9,
closer than OpenCV, which goes through a rotation vector) on the corners normalized (undistorted) by the
intrinsics (`CameraIntrinsics.normalize`), in OpenCV's ArUco tag frame: origin at the tag's centre,
x right, y up, z out of the tag (towards a camera that sees it), the object points in the order
IPPE_SQUARE requires, which is the ArUco corner order: (−s/2, s/2, 0), (s/2, s/2, 0), (s/2, −s/2, 0),
(−s/2, −s/2, 0).  A point X of the tag is seen at X_c = T_camera_tag · X.  IPPE's pose is exact for
the homography through the 4 corners, which is not the least-squares pose: on a view near square-on
a tenth of a pixel of corner noise tilts it by about 0.5° (a position-based servo then dithers), so
it is refined by Gauss–Newton on the reprojection error in pixels (`_refine_pose`, 4 steps: the pose
`cv2.solvePnPRefineLM` converges to, within 1e-6 px; in the simulator the pose law's median
iterations fall from 35 to 15).

Moments (`polygon_moments`, `vservo.vision.synthetic.polygon_moments` as an array, compiled): a tag's features
are those of its quadrilateral, whose moments are exact by Green's theorem (Steger 1996): for the
polygon (x_i, y_i), i = 0…n−1 (closed), with A_i = x_i y_(i+1) − x_(i+1) y_i,

    m_pq = 1 / ((p+q+2)(p+q+1) C(p+q, p)) · Σ_i A_i Σ_(k≤p) Σ_(l≤q) C(k+l, l) C(p+q−k−l, q−l)
           · x_i^k x_(i+1)^(p−k) y_i^l y_(i+1)^(q−l),

taken with the sign that makes m00 > 0 (either orientation).  The central moments are those of
the polygon moved to its centroid (no cancellation from large coordinates).

Tag features (`tag_features`): the corners are normalized (undistorted, x = (u − c_x)/f_x) and
the moments taken of the normalized quadrilateral, which is the same as
μ_pq(normalized) = μ_pq(pixels)/(f_x^(p+1) f_y^(q+1)) without distortion (`vservo.vision.features`).
A square's second-order moments have no axis (μ20 = μ02, μ11 = 0), so α is not the moments'
axis but the direction of the tag's own x axis in the image, α = atan2(d_y, d_x) with
d = (c1 − c0) + (c2 − c3) (top and bottom sides, normalized), taken modulo π like every α
(`vservo.vision.features.wrap_half_pi`); the corners, in the tag's order, give the full turn.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache
from math import comb
from operator import attrgetter

import cv2
import numba
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.vision.features import MAX_ORDER, Features, mu_tuple, wrap_half_pi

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
#: The compiled kernels (numba, on-disk cache): numpy's error model (a division by zero gives inf/NaN,
#: which the kernels test for, rather than raising).
_JIT = {"cache": True, "error_model": "numpy"}
#: The white margin `render_tag` puts around the marker, in marker cells (the quiet zone).
QUIET_ZONE_CELLS = 2


@lru_cache(maxsize=64)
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
    """(the ArucoDetector of the family with the default DetectorParameters but OpenCV's refinement for
    `refine`, the tag's side in cells: bits + 2 × border)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {"edges": cv2.aruco.CORNER_REFINE_NONE, "none": cv2.aruco.CORNER_REFINE_NONE,
                                     "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
                                     "subpix": cv2.aruco.CORNER_REFINE_SUBPIX}[refine]
    d = dictionary(kind, family)
    return cv2.aruco.ArucoDetector(d, params), d.markerSize + 2 * params.markerBorderBits


@numba.njit(**_JIT)
def _bilinear(gray, x: float, y: float) -> float:
    """The image (at least 2 × 2) at (x, y) (pixel centres at integers), bilinear in double precision,
    the border replicated (a point past the border takes the value at the border)."""
    h, w = gray.shape
    x, y = min(max(x, 0.0), w - 1.0), min(max(y, 0.0), h - 1.0)
    x0, y0 = min(int(x), w - 2), min(int(y), h - 2)
    fx, fy = x - x0, y - y0
    top = (1.0 - fx) * gray[y0, x0] + fx * gray[y0, x0 + 1]
    bottom = (1.0 - fx) * gray[y0 + 1, x0] + fx * gray[y0 + 1, x0 + 1]
    return (1.0 - fy) * top + fy * bottom


@numba.njit(**_JIT)
def _edge_offset(gray, bx: float, by: float, nx: float, ny: float, r: float, v) -> float:
    """Where the grey profile across a side at (bx, by), along its outward normal n, sampled at
    d_j = −r + j·EDGE_STEP_PX (j < len(v), the profile's buffer), crosses the middle of its extremes
    upwards (dark inside, bright outside), linearly between samples, at the crossing nearest d = 0;
    NaN when it has none or less than EDGE_MIN_CONTRAST."""
    count = len(v)
    lo, hi = math.inf, -math.inf
    for j in range(count):
        d = -r + j * EDGE_STEP_PX
        v[j] = _bilinear(gray, bx + d * nx, by + d * ny)
        lo, hi = min(lo, v[j]), max(hi, v[j])
    if hi - lo < EDGE_MIN_CONTRAST:
        return math.nan
    level = 0.5 * (lo + hi)
    best, at = math.inf, -1
    for j in range(count - 1):
        d = -r + j * EDGE_STEP_PX
        if v[j] < level and v[j + 1] >= level and abs(d) < best:
            best, at = abs(d), j
    if at < 0:
        return math.nan
    return -r + at * EDGE_STEP_PX + (level - v[at]) / (v[at + 1] - v[at]) * EDGE_STEP_PX


@numba.njit(**_JIT)
def _fit_line(px, py, w):
    """(n_x, n_y, c) of the weighted total-least-squares line n·x = c through the points (px, py),
    weights w: the normal is the least-variance direction of the weighted scatter [[a, b], [b, d]],
    at angle ½·atan2(2b, a − d) + π/2; NaNs when the weights sum to under EDGE_MIN_POINTS."""
    total, sx, sy = 0.0, 0.0, 0.0
    for k in range(len(w)):
        total, sx, sy = total + w[k], sx + w[k] * px[k], sy + w[k] * py[k]
    if not total >= EDGE_MIN_POINTS:
        return math.nan, math.nan, math.nan
    cx, cy = sx / total, sy / total
    a, b, d = 0.0, 0.0, 0.0
    for k in range(len(w)):
        qx, qy = px[k] - cx, py[k] - cy
        a, b, d = a + w[k] * qx * qx, b + w[k] * qx * qy, d + w[k] * qy * qy
    phi = 0.5 * math.atan2(2.0 * b, a - d)
    nx, ny = -math.sin(phi), math.cos(phi)
    return nx, ny, nx * cx + ny * cy


@numba.njit(**_JIT)
def _side_line(gray, ax: float, ay: float, bx: float, by: float, r: float, count: int, samples: int):
    """(n_x, n_y, c) of the edge line of the side from corner a to corner b (clockwise on the screen):
    the mid-level crossings at `samples` places, EDGE_MARGIN of the side (at least r + 1 px) from its
    corners, a line through them, refitted without the points beyond 3σ (σ = 1.25 × the mean
    absolute residual, at least 0.05/3 px); NaNs when too few points."""
    length = math.hypot(bx - ax, by - ay)
    tx, ty = (bx - ax) / length, (by - ay) / length
    nx, ny = ty, -tx                                           # outward (clockwise, y down)
    margin = max(r + 1.0, EDGE_MARGIN * length)
    px, py, w, profile = np.empty(samples), np.empty(samples), np.zeros(samples), np.empty(count)
    for k in range(samples):
        s = margin + k / (samples - 1) * (length - 2.0 * margin)
        x, y = ax + s * tx, ay + s * ty
        dc = _edge_offset(gray, x, y, nx, ny, r, profile)
        if math.isfinite(dc):
            w[k] = 1.0
        else:
            dc = 0.0
        px[k], py[k] = x + dc * nx, y + dc * ny
    lx, ly, c = _fit_line(px, py, w)
    if not math.isfinite(c):
        return lx, ly, c
    res, total, spread = np.empty(samples), 0.0, 0.0
    for k in range(samples):
        res[k] = abs(px[k] * lx + py[k] * ly - c)
        total, spread = total + w[k], spread + w[k] * res[k]
    sigma = 1.25 * spread / total
    bound = max(3.0 * sigma, 0.05)
    kept = np.empty(samples)
    dropped = False
    for k in range(samples):
        kept[k] = w[k] if res[k] <= bound else 0.0
        dropped |= kept[k] != w[k]
    return _fit_line(px, py, kept) if dropped else (lx, ly, c)


@numba.njit(**_JIT)
def _refine_quad(gray, corners, cells: int, samples: int):
    """The kernel of `refine_corners`: the refined corners (4, 2), or an empty array when it fails."""
    failed = np.empty((0, 2))
    lengths = np.empty(4)
    for i in range(4):
        j = (i + 1) % 4
        lengths[i] = math.hypot(corners[j, 0] - corners[i, 0], corners[j, 1] - corners[i, 1])
    if not lengths.min() > 2.0:
        return failed
    r = min(max(EDGE_REACH_CELLS * lengths.min() / cells, EDGE_REACH_PX[0]), EDGE_REACH_PX[1])
    count = math.ceil((2.0 * r + 1e-9) / EDGE_STEP_PX)       # the samples of −r … r (np.arange's count)
    lines = np.empty((4, 3))
    for i in range(4):
        j = (i + 1) % 4
        nx, ny, c = _side_line(gray, corners[i, 0], corners[i, 1], corners[j, 0], corners[j, 1], r, count, samples)
        if not math.isfinite(c):
            return failed
        lines[i, 0], lines[i, 1], lines[i, 2] = nx, ny, c
    out = np.empty((4, 2))
    for i in range(4):                                        # corner i: sides i − 1 and i
        h = (i + 3) % 4
        n1x, n1y, c1, n2x, n2y, c2 = lines[h, 0], lines[h, 1], lines[h, 2], lines[i, 0], lines[i, 1], lines[i, 2]
        det = n1x * n2y - n1y * n2x
        if not abs(det) > 1e-6:
            return failed
        out[i, 0], out[i, 1] = (c1 * n2y - c2 * n1y) / det, (n1x * c2 - n2x * c1) / det
    for i in range(4):
        if not (abs(out[i, 0] - corners[i, 0]) <= r + 1.0 and abs(out[i, 1] - corners[i, 1]) <= r + 1.0):
            return failed
    return out


def refine_corners(gray: np.ndarray, corners: np.ndarray, cells: int) -> np.ndarray | None:
    """The corners (4, 2, clockwise on the screen, dark inside) refined on the edges (module docstring):
    each side's edge points at the mid-level crossing of grey profiles across it (bilinear, double
    precision, the border replicated), a line fitted through them, the corners the intersections of
    adjacent lines; None when a side gives too few points, or a corner would move further than the
    profiles reach.  `gray`: (H, W), grey levels 0–255 of any real dtype (uint8 as `detect_tags` gives
    it; another dtype compiles the kernel once for it); `cells`: the tag's side in cells (bits + 2 × border)."""
    gray = np.ascontiguousarray(gray)
    if gray.ndim != 2 or min(gray.shape) < 2:
        raise ValueError(f"refine_corners: expected a grey image of at least 2 × 2 pixels, got shape {gray.shape}")
    out = _refine_quad(gray, np.asarray(corners, dtype=np.float64).reshape(4, 2), int(cells), EDGE_SAMPLES)
    return out if len(out) else None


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


@numba.njit(**_JIT)
def _square_homography(x, h: float):
    """H (3 × 3, H22 = 1) taking the tag's corners (−h, h), (h, h), (h, −h), (−h, −h) to the normalized
    points x (4, 2): the unit square's projective map onto the quadrilateral (Heckbert 1989) after
    (X, Y) ↦ ((X + h)/2h, (h − Y)/2h); an empty array when the quadrilateral is degenerate."""
    sx, sy = x[0, 0] - x[1, 0] + x[2, 0] - x[3, 0], x[0, 1] - x[1, 1] + x[2, 1] - x[3, 1]
    dx1, dx2, dy1, dy2 = x[1, 0] - x[2, 0], x[3, 0] - x[2, 0], x[1, 1] - x[2, 1], x[3, 1] - x[2, 1]
    den = dx1 * dy2 - dx2 * dy1
    if not abs(den) > 1e-300:
        return np.empty((0, 3))
    g, k = (sx * dy2 - dx2 * sy) / den, (dx1 * sy - sx * dy1) / den
    unit = _matrix3(x[1, 0] - x[0, 0] + g * x[1, 0], x[3, 0] - x[0, 0] + k * x[3, 0], x[0, 0],
                    x[1, 1] - x[0, 1] + g * x[1, 1], x[3, 1] - x[0, 1] + k * x[3, 1], x[0, 1], g, k, 1.0)
    H = _product3(unit, _matrix3(0.5 / h, 0.0, 0.5, 0.0, -0.5 / h, 0.5, 0.0, 0.0, 1.0))
    return H / H[2, 2]


@numba.njit(**_JIT)
def _matrix3(a00, a01, a02, a10, a11, a12, a20, a21, a22):
    """The 3 × 3 matrix of these entries, row by row (numba compiles nested list literals slowly)."""
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = a00, a01, a02
    out[1, 0], out[1, 1], out[1, 2] = a10, a11, a12
    out[2, 0], out[2, 1], out[2, 2] = a20, a21, a22
    return out


@numba.njit(**_JIT)
def _product3(A, B):
    """The 3 × 3 matrix product A B (loops: no BLAS call to compile)."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                out[i, j] += A[i, k] * B[k, j]
    return out


@numba.njit(**_JIT)
def _det3(a, b, c):
    """The determinant of the 3 × 3 matrix of columns a, b, c."""
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) - b[0] * (a[1] * c[2] - a[2] * c[1])
            + c[0] * (a[1] * b[2] - a[2] * b[1]))


@numba.njit(**_JIT)
def _ippe_translation(R, x, h: float):
    """t minimizing Σ_i |(R X_i + t)_xy − x_i (R X_i + t)_z|² over the tag's corners X_i (the linear
    least squares of the projection: normal equations [[4, 0, −Σu], [0, 4, −Σv], [−Σu, −Σv, Σ(u² + v²)]] t = b,
    solved by Cramer's rule) and the RMS of the reprojection x_i − π(R X_i + t) (per coordinate)."""
    P = np.empty((4, 3))
    su, sv, suv, b = 0.0, 0.0, 0.0, np.zeros(3)
    for i in range(4):
        X, Y = (-h, h, h, -h)[i], (h, h, -h, -h)[i]
        u, v = x[i, 0], x[i, 1]
        for r in range(3):
            P[i, r] = R[r, 0] * X + R[r, 1] * Y
        ru, rv = u * P[i, 2] - P[i, 0], v * P[i, 2] - P[i, 1]
        su, sv, suv = su + u, sv + v, suv + u * u + v * v
        b[0], b[1], b[2] = b[0] + ru, b[1] + rv, b[2] - u * ru - v * rv
    N = _matrix3(4.0, 0.0, -su, 0.0, 4.0, -sv, -su, -sv, suv)
    c0, c1, c2 = N[0], N[1], N[2]                              # (symmetric: the columns)
    det = _det3(c0, c1, c2)
    t = np.empty(3)
    t[0], t[1], t[2] = _det3(b, c1, c2) / det, _det3(c0, b, c2) / det, _det3(c0, c1, b) / det
    err = 0.0
    for i in range(4):
        z = P[i, 2] + t[2]
        err += ((P[i, 0] + t[0]) / z - x[i, 0]) ** 2 + ((P[i, 1] + t[1]) / z - x[i, 1]) ** 2
    return t, math.sqrt(err / 8.0)


@numba.njit(**_JIT)
def _affine_normalized(c, fx: float, fy: float, cx: float, cy: float):
    """The points c (n, 2) mapped by x = (u − c_x)/f_x, y = (v − c_y)/f_y (the identity for 1, 1, 0, 0)."""
    out = np.empty_like(c)
    for i in range(len(c)):
        out[i, 0], out[i, 1] = (c[i, 0] - cx) / fx, (c[i, 1] - cy) / fy
    return out


@numba.njit(**_JIT)
def _ippe_square(c, fx: float, fy: float, cx: float, cy: float, size: float):
    """T_camera_tag (4 × 4) of the square tag of side `size` seen at the corners c (4, 2, ArUco order),
    normalized by `_affine_normalized`: IPPE (Collins & Bartoli 2014).  With H the homography of the
    tag's plane, J its Jacobian at the tag's centre and v = (H02, H12) that centre's image, R_v a rotation taking z to the ray
    (v, 1) and B = [I₂ | −v] R_v[:, :2]: A = B⁻¹J, γ its largest singular value, R̃ = A/γ the top of
    the rotation's first two columns, completed by ±(√(1 − |r̃₁|²), √(1 − |r̃₂|²)) (signs making them
    orthogonal), R = R_v [r₁ r₂ r₁ × r₂]; t by `_ippe_translation`; of the two, the one of least
    reprojection error (the first on a tie).  An empty array when the corners are degenerate."""
    h = 0.5 * size
    x = _affine_normalized(c, fx, fy, cx, cy)
    H = _square_homography(x, h)
    if len(H) == 0:
        return np.empty((0, 4))
    vx, vy = H[0, 2], H[1, 2]
    j00, j01, j10, j11 = H[0, 0] - vx * H[2, 0], H[0, 1] - vx * H[2, 1], H[1, 0] - vy * H[2, 0], H[1, 1] - vy * H[2, 1]
    norm = math.sqrt(vx * vx + vy * vy + 1.0)
    ax, ay, az = vx / norm, vy / norm, 1.0 / norm            # R_v: about z × ray, by the angle to the ray
    w = 1.0 / (1.0 + az)
    Rv = _matrix3(1.0 - ax * ax * w, -ax * ay * w, ax, -ax * ay * w, 1.0 - ay * ay * w, ay, -ax, -ay, az)
    b00, b01, b10, b11 = Rv[0, 0] - vx * Rv[2, 0], Rv[0, 1] - vx * Rv[2, 1], Rv[1, 0] - vy * Rv[2, 0], Rv[1, 1] - vy * Rv[2, 1]
    detB = b00 * b11 - b01 * b10
    if not abs(detB) > 1e-300:
        return np.empty((0, 4))
    a00, a01 = (b11 * j00 - b01 * j10) / detB, (b11 * j01 - b01 * j11) / detB
    a10, a11 = (b00 * j10 - b10 * j00) / detB, (b00 * j11 - b10 * j01) / detB
    g00, g01, g11 = a00 * a00 + a01 * a01, a00 * a10 + a01 * a11, a10 * a10 + a11 * a11
    gamma = math.sqrt(0.5 * (g00 + g11 + math.sqrt((g00 - g11) ** 2 + 4.0 * g01 * g01)))
    if not gamma > 1e-12:
        return np.empty((0, 4))
    r00, r01, r10, r11 = a00 / gamma, a01 / gamma, a10 / gamma, a11 / gamma
    b0 = math.sqrt(max(1.0 - r00 * r00 - r10 * r10, 0.0))
    b1 = math.sqrt(max(1.0 - r01 * r01 - r11 * r11, 0.0))
    if r00 * r01 + r10 * r11 > 0.0:
        b1 = -b1
    best, T = math.inf, np.eye(4)
    for sign in (1.0, -1.0):
        R = _product3(Rv, _matrix3(r00, r01, r10 * sign * b1 - sign * b0 * r11,       # [r1 r2 r1 × r2]
                                   r10, r11, sign * b0 * r01 - r00 * sign * b1,
                                   sign * b0, sign * b1, r00 * r11 - r10 * r01))
        t, err = _ippe_translation(R, x, h)
        if err < best:
            best = err
            for i in range(3):
                T[i, 0], T[i, 1], T[i, 2], T[i, 3] = R[i, 0], R[i, 1], R[i, 2], t[i]
    return T if math.isfinite(best) else np.empty((0, 4))


#: Gauss–Newton iterations of the pose on the reprojection error (`_refine_pose`).
POSE_ITERATIONS = 4


@numba.njit(**_JIT)
def _solve6(A, b):
    """x of A x = b for a symmetric positive definite 6 × 6 A (Cholesky, loops: no LAPACK to compile);
    an empty array when A is not positive definite."""
    L = np.zeros((6, 6))
    for i in range(6):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not acc > 0.0:
                    return np.empty(0)
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    y = np.empty(6)
    for i in range(6):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    x = np.empty(6)
    for i in range(5, -1, -1):
        acc = y[i]
        for k in range(i + 1, 6):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return x


@numba.njit(**_JIT)
def _refine_pose(T, x, h: float, fx: float, fy: float):
    """T refined in place by Gauss–Newton on the reprojection error of the tag's 4 corners in pixels,
    r_i = (f_x (X_i/Z_i − x_i), f_y (Y_i/Z_i − y_i)), (X, Y, Z)_i = R P_i + t: each step solves
    (JᵀJ) δ = −Jᵀr for the camera-frame twist δ = (ω, v) (∂X/∂δ = [−[X]× | I]) and applies
    R ← exp([ω]×) R, t ← exp([ω]×) t + v; `POSE_ITERATIONS` steps at most, fewer once |δ| < 1e-12.
    IPPE's pose is exact for the homography through the 4 corners, not the least-squares pose: near
    a square-on view the difference is degrees of tilt for a tenth of a pixel of corner noise."""
    for _ in range(POSE_ITERATIONS):
        JtJ, Jtr = np.zeros((6, 6)), np.zeros(6)
        for i in range(4):
            P0, P1 = (-h, h, h, -h)[i], (h, h, -h, -h)[i]
            X = T[0, 0] * P0 + T[0, 1] * P1 + T[0, 3]
            Y = T[1, 0] * P0 + T[1, 1] * P1 + T[1, 3]
            Z = T[2, 0] * P0 + T[2, 1] * P1 + T[2, 3]
            if not Z > 0.0:
                return
            ru, rv = fx * (X / Z - x[i, 0]), fy * (Y / Z - x[i, 1])
            gu0, gu2 = fx / Z, -fx * X / (Z * Z)          # ∂r_u/∂(X, Z); ∂r_u/∂Y = 0
            gv1, gv2 = fy / Z, -fy * Y / (Z * Z)
            # rows ∂r/∂(ω, v): g · [−[X]× | I], with −[X]× = [[0, Z, −Y], [−Z, 0, X], [Y, −X, 0]]
            ju = (gu2 * Y, gu0 * Z - gu2 * X, -gu0 * Y, gu0, 0.0, gu2)
            jv = (-gv1 * Z + gv2 * Y, -gv2 * X, gv1 * X, 0.0, gv1, gv2)
            for a in range(6):
                Jtr[a] += ju[a] * ru + jv[a] * rv
                for b in range(6):
                    JtJ[a, b] += ju[a] * ju[b] + jv[a] * jv[b]
        d = _solve6(JtJ, -Jtr)
        if len(d) == 0:
            return
        w0, w1, w2 = d[0], d[1], d[2]
        angle = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if angle > 1e-12:
            k0, k1, k2 = w0 / angle, w1 / angle, w2 / angle
            c, s = math.cos(angle), math.sin(angle)
            C = 1.0 - c
            E = _matrix3(c + k0 * k0 * C, k0 * k1 * C - k2 * s, k0 * k2 * C + k1 * s,
                         k1 * k0 * C + k2 * s, c + k1 * k1 * C, k1 * k2 * C - k0 * s,
                         k2 * k0 * C - k1 * s, k2 * k1 * C + k0 * s, c + k2 * k2 * C)
            M = np.empty((3, 4))
            for r in range(3):
                for col in range(4):
                    M[r, col] = E[r, 0] * T[0, col] + E[r, 1] * T[1, col] + E[r, 2] * T[2, col]
            T[:3, :] = M
        T[0, 3] += d[3]
        T[1, 3] += d[4]
        T[2, 3] += d[5]
        if angle < 1e-12 and abs(d[3]) + abs(d[4]) + abs(d[5]) < 1e-12:
            return


def _normalizing(corners_px: np.ndarray, intrinsics: CameraIntrinsics) -> tuple:
    """(corners, f_x, f_y, c_x, c_y) for a kernel that normalizes by `_affine_normalized`: the pixel
    corners and the intrinsics without distortion; with it the undistorted normalized corners
    (`CameraIntrinsics.normalize`) and the identity."""
    if intrinsics.dist:
        return np.ascontiguousarray(intrinsics.normalize(corners_px)), 1.0, 1.0, 0.0, 0.0
    return np.ascontiguousarray(corners_px, dtype=np.float64), intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy


def _pose(corners_px: np.ndarray, intrinsics: CameraIntrinsics, tag_size: float) -> np.ndarray | None:
    """T_camera_tag of the tag seen at `corners_px`: IPPE on its normalized (undistorted:
    `CameraIntrinsics.normalize`) corners (`_ippe_square`, the algorithm of OpenCV's
    SOLVEPNP_IPPE_SQUARE), refined on the reprojection error (`_refine_pose`, as
    `cv2.solvePnPRefineLM` would); None when they are degenerate."""
    c, fx, fy, cx, cy = _normalizing(corners_px, intrinsics)
    T = _ippe_square(c, fx, fy, cx, cy, float(tag_size))
    if not len(T):
        return None
    _refine_pose(T, _affine_normalized(c, fx, fy, cx, cy), 0.5 * float(tag_size), intrinsics.fx, intrinsics.fy)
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
    detector, cells = _detector(kind, family, refine)
    corners, ids, _ = detector.detectMarkers(image)
    if ids is None:
        return []
    image = np.ascontiguousarray(image)      # (a marker found: at least 2 × 2, as `refine_corners` needs)
    tags = []
    for c, tag_id in zip(np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2), ids.ravel().tolist()):
        if refine == "apriltag":
            c += APRILTAG_CORNER_OFFSET
        elif refine == "edges":
            refined = _refine_quad(image, c, cells, EDGE_SAMPLES)      # `refine_corners`
            if len(refined):
                c = refined
            else:
                logger.debug("%s %s tag %d: edge refinement failed, OpenCV's corners kept", kind, family, tag_id)
        pose = _pose(c, intrinsics, tag_size) if intrinsics is not None and tag_size is not None else None
        tags.append(Tag(tag_id, c, pose))
    return sorted(tags, key=attrgetter("id"))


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


#: Green's weights up to MAX_ORDER (those of a lower order are the same entries).
_GREEN = _green_coefficients(MAX_ORDER)


@numba.njit(**_JIT)
def _green_moments(v, order: int, C, ox: float, oy: float):
    """m[p, q], p + q ≤ order (zero above), of the polygon v (n, 2) moved by −(ox, oy), by Green's
    theorem (module docstring) with the weights C = `_GREEN`: m_pq = Σ_i A_i Σ_kg C[p, q, k, g] x_i^k
    x_(i+1)^(p−k) y_i^g y_(i+1)^(q−g), m00 > 0 either way round (the compiled
    `vservo.vision.synthetic.polygon_moments`)."""
    n, size = len(v), order + 1
    m = np.zeros((size, size))
    xa, xb, ya, yb = np.ones(size), np.ones(size), np.ones(size), np.ones(size)     # powers 0 … order
    for i in range(n):
        j = (i + 1) % n
        x0, y0, x1, y1 = v[i, 0] - ox, v[i, 1] - oy, v[j, 0] - ox, v[j, 1] - oy
        area = x0 * y1 - x1 * y0
        for e in range(1, size):
            xa[e], xb[e], ya[e], yb[e] = xa[e - 1] * x0, xb[e - 1] * x1, ya[e - 1] * y0, yb[e - 1] * y1
        for p in range(size):
            for q in range(size - p):
                s = 0.0
                for k in range(p + 1):
                    for g in range(q + 1):
                        s += C[p, q, k, g] * xa[k] * xb[p - k] * ya[g] * yb[q - g]
                m[p, q] += area * s
    return -m if m[0, 0] < 0 else m


@numba.njit(**_JIT)
def _central(v, order: int, C):
    """(head, μ): the raw moments of order ≤ 1 of the polygon v (n, 2) and its central moments
    μ[p, q], p + q ≤ order, those of the polygon moved to its centroid (no cancellation from large
    coordinates; μ10 = μ01 = 0; all zero for a polygon of zero area)."""
    head = _green_moments(v, 1, C, 0.0, 0.0)
    if head[0, 0] == 0.0:
        return head, np.zeros((order + 1, order + 1))
    mu = _green_moments(v, order, C, head[1, 0] / head[0, 0], head[0, 1] / head[0, 0])
    if order >= 1:
        mu[1, 0] = mu[0, 1] = 0.0
    return head, mu


@numba.njit(**_JIT)
def _tag_moments(c_px, c, fx: float, fy: float, cx: float, cy: float, affine: bool, order: int, C):
    """The numbers of `tag_features` from the pixel corners c_px (4, 2) and the corners c normalized
    by `_affine_normalized` (`_normalizing`): (xy (4, 2) normalized, μ (normalized, order), a, x_g, y_g,
    atan2(d_y, d_x), pixel m00, u_g, v_g, and the pixel bounds floor(u_min), floor(v_min), ceil(u_max),
    ceil(v_max)).  The pixel area and centroid: with `affine` (no distortion) the images of the
    normalized ones, else those of c_px themselves."""
    xy = _affine_normalized(c, fx, fy, cx, cy)
    head, mu = _central(xy, order, C)
    a = head[0, 0]
    xg, yg = head[1, 0] / a, head[0, 1] / a
    if affine:
        m00, ug, vg = a * fx * fy, xg * fx + cx, yg * fy + cy
    else:
        px = _green_moments(c_px, 1, C, 0.0, 0.0)
        m00, ug, vg = px[0, 0], px[1, 0] / px[0, 0], px[0, 1] / px[0, 0]
    angle = math.atan2((xy[1, 1] - xy[0, 1]) + (xy[2, 1] - xy[3, 1]), (xy[1, 0] - xy[0, 0]) + (xy[2, 0] - xy[3, 0]))
    lo0, lo1, hi0, hi1 = c_px[:, 0].min(), c_px[:, 1].min(), c_px[:, 0].max(), c_px[:, 1].max()
    return (xy, mu, a, xg, yg, angle, m00, ug, vg,
            math.floor(lo0), math.floor(lo1), math.ceil(hi0), math.ceil(hi1))


def polygon_moments(vertices, order: int, *, central: bool = False) -> np.ndarray:
    """Exact moments of the simple polygon `vertices` (n ≥ 3, (n, 2), either orientation, not
    closed: the last vertex joins the first) as an array [p, q] for p + q ≤ `order` ≤ MAX_ORDER (zero
    above): raw m_pq = ∫∫ x^p y^q dx dy by Green's theorem (module docstring), or with `central` the
    central μ_pq (about the centroid; μ10 = μ01 = 0).  A polygon of zero area has zero moments."""
    v = np.ascontiguousarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
        raise ValueError(f"polygon_moments: expected n ≥ 3 vertices of shape (n, 2), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("polygon_moments: the vertices contain NaN or infinite values")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 0 <= order <= MAX_ORDER:
        raise ValueError(f"polygon_moments: order must be an integer in 0..{MAX_ORDER}, got {order!r}")
    if central:
        return _central(v, int(order), _GREEN)[1]
    return _green_moments(v, int(order), _GREEN, 0.0, 0.0)


def tag_features(tag: Tag, intrinsics: CameraIntrinsics, order: int = 3, corners: bool = True) -> Features:
    """The moment features of the tag's quadrilateral in normalized coordinates (module docstring):
    centroid, area a = m00, α of the tag's x axis (mod π), `mu` (orders 2–3), `central` (every
    μ_pq, p + q ≤ order ≤ MAX_ORDER) when order > 3, `corners` (normalized, ArUco order: positive
    shoelace sum, as `vservo.vision.features` orders them) with `corners`; m00, centroid_px, bbox and
    corners_px in pixels, `tag_id`, `T_camera_target` (the tag's pose, when known) and `symmetric`
    True (a square: α's branch comes from the corners' order, not from the third-order moments)."""
    if not order <= MAX_ORDER:
        raise ValueError(f"tag_features: order must be at most {MAX_ORDER}, got {order!r}")
    c_px = np.ascontiguousarray(tag.corners_px, dtype=np.float64).reshape(4, 2)
    extras = {"tag_id": int(tag.id), "T_camera_target": tag.T_camera_tag, "corners_px": c_px}
    xy, mu, a, xg, yg, angle, m00_px, ug, vg, u0, v0, u1, v1 = _tag_moments(
        c_px, *_normalizing(c_px, intrinsics), not intrinsics.dist, max(order, 3), _GREEN)
    if not m00_px >= 1.0:
        return Features.invalid(f"tag {tag.id}: its corners enclose no area (under a pixel)", **extras)
    return Features(xg, yg, a, float(wrap_half_pi(angle)), mu=mu_tuple(mu), m00=m00_px, centroid_px=(ug, vg),
                    bbox=(u0, v0, u1 - u0 + 1, v1 - v0 + 1), central=mu if order > 3 else None,
                    corners=xy if corners else None, symmetric=True, **extras)


def tag_alpha_row(features: Features, depth: float | None = None) -> np.ndarray:
    """∂α/∂v_c (6,) of a tag's α (`tag_features`: α = atan2(d_y, d_x), d = (c1 − c0) + (c2 − c3)) from
    its normalized corners: L_α = (d_x L_dy − d_y L_dx)/|d|², L_d = L_c1 − L_c0 + L_c2 − L_c3 with the
    corners' point interaction rows (`vservo.vision.interaction.point_rows`) at their depths (where their rays
    meet the tag's plane, from `T_camera_target`, when known; else all at `depth`).  The moments' α row
    (`vservo.vision.interaction.alpha_row`) is 0/0 for a square."""
    from vservo.vision.interaction import point_rows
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
