"""Camera and hand–eye calibration from views of a planar board, on OpenCV's algorithms.

Board (`Pattern`): a chessboard of COLS×ROWS *inner* corners ((COLS+1)×(ROWS+1) squares of
side `square` m), or a ChArUco board with the same corner grid and ArUco markers of side
`marker` m in its white squares.  Object frame: origin at the outer corner of the top-left
square (which is black), x along a row of corners, y down the columns, z = x × y into the
board; inner corner (i, j) is at ((i+1)·s, (j+1)·s, 0) (OpenCV's ChArUco convention).

Detection (`detect`): chessboard — cv2.findChessboardCorners (cv2.findChessboardCornersSB
when that fails or gives a misplaced corner, see `_regular_grid`), then cv2.cornerSubPix
(window half-width 0.4 × the corner spacing, 2..11 px; SB's own sub-pixel fit is not used:
on strongly tilted views in sim it biased f by almost 1 %).  The order is made canonical,
since OpenCV may return the grid mirrored or turned by 180°: (1) right-handed in the image
(the cross product of the row and the column direction is positive in u right, v down);
(2) the square diagonally outside the first corner is the black one.  (2) needs COLS + ROWS
odd (else the board looks the same turned by 180° and its pose is ambiguous: `Pattern.unambiguous`).
ChArUco — cv2.aruco.CharucoDetector; corners carry their ids, so the order is known.

Camera (`calibrate_camera`): cv2.calibrateCameraExtended on every view where the board was
found: K and distortion (k1, k2, p1, p2, k3) with OpenCV's standard deviations.  By default
k1, k2, p1, p2 are estimated and k3 = 0 (CALIB_FIX_K3), as ROS's camera_calibration does
(OpenCV's own default frees k3 too); `tangential=False` fixes p1 = p2 = 0
(CALIB_ZERO_TANGENT_DIST), `k3=True` frees k3.  Fixing a tangential term the lens has moves
the principal point instead (p1 = 0.001, p2 = −0.0008 put it 1.9 px off with them fixed).
Each estimated term is checked for identifiability (`identifiability`, rule there).
Reported: the RMS reprojection error, each view's RMS and residual vectors
(detected − reprojected, px); a view is flagged an outlier when its RMS exceeds both
`OUTLIER_FACTOR` × the median view RMS and `OUTLIER_FLOOR_PX`.

Hand–eye, eye-in-hand (`calibrate_hand_eye`): board poses T_camera_board by cv2.solvePnP
(IPPE for planar targets, then Levenberg–Marquardt refinement), flange poses T_base_flange
given; cv2.calibrateHandEye solves A X = X B for X = T_flange_camera.  Andreff's method solves
rotation and translation in one linear least-squares system whose translation rows scale
with the length unit, so its translations are handed over in millimetres (in metres the
rotation rows swamp them and the translation comes out several times worse in sim).
Consistency: the board is fixed, so every view predicts the same T_base_board,i =
T_base_flange,i · X · T_camera_board,i; its spread about the mean pose (translation mean,
rotation = the SO(3) projection of the mean matrix) is reported per view in mm and degrees.

Views (`plan_views`): poses around the present one that keep the whole board in view.
"""
from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import check_transform
from rigmodel.kinematics import rotation_log

logger = logging.getLogger(__name__)

MIN_CAMERA_VIEWS = 5
MIN_HAND_EYE_VIEWS = 3
MIN_CHARUCO_CORNERS = 6
OUTLIER_FACTOR = 3.0
OUTLIER_FLOOR_PX = 0.5
#: A term not told from zero whose 1σ uncertainty moves some pixel of the image by more than this
#: is not identified (`identifiability`).
UNIDENTIFIED_PX = 1.0
#: A term whose variance inflation factor exceeds this is confounded with the others (R² > 0.99).
MAX_VIF = 100.0
#: The intrinsic terms in calibrateCameraExtended's order (its stdDeviationsIntrinsics, first 9).
INTRINSIC_TERMS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)

HAND_EYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                    "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
#: Length unit (m) the translations are handed to OpenCV in, where it matters: Andreff's single linear
#: system mixes unitless rotation rows with translation rows in that unit (module doc).
_LENGTH_UNIT = {"andreff": 1e-3}
PATTERN_KINDS = ("chessboard", "charuco")
_PATTERN_SYNTAX = ("chessboard:COLSxROWS:SQUARE_M or charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] "
                   "(COLSxROWS inner corners, lengths in metres, DICT an ArUco dictionary such as DICT_4X4_50)")


# ---------------------------------------------------------------------------- the board
@dataclass(frozen=True)
class Pattern:
    """A calibration board (module doc).  `cols`, `rows` count inner corners."""

    kind: str
    cols: int
    rows: int
    square: float
    marker: float | None = None
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self):
        if self.kind not in PATTERN_KINDS:
            raise ValueError(f"pattern kind {self.kind!r}: choose one of {', '.join(PATTERN_KINDS)}")
        if not (self.cols >= 2 and self.rows >= 2):
            raise ValueError(f"pattern: need at least 2×2 inner corners, got {self.cols}×{self.rows}")
        if not (math.isfinite(self.square) and 0 < self.square < 1):
            raise ValueError(f"pattern: square size must be in (0, 1) m, got {self.square}")
        if self.kind == "charuco":
            if self.marker is None or not 0 < self.marker < self.square:
                raise ValueError(f"charuco pattern: marker size must be in (0, square = {self.square}) m, "
                                 f"got {self.marker}")
            if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, self.dictionary):
                raise ValueError(f"charuco pattern: ArUco dictionary {self.dictionary!r} is not available "
                                 f"in this OpenCV ({cv2.__version__})")

    @classmethod
    def parse(cls, text: str) -> Pattern:
        """From "chessboard:9x6:0.025" or "charuco:9x6:0.025:0.018[:DICT_5X5_100]"."""
        parts = text.split(":")
        grid = re.fullmatch(r"(\d+)[xX](\d+)", parts[1]) if len(parts) > 1 else None
        n = {"chessboard": (3,), "charuco": (4, 5)}.get(parts[0])
        if n is None or len(parts) not in n or grid is None:
            raise ValueError(f"pattern {text!r}: expected {_PATTERN_SYNTAX}")
        try:
            lengths = [float(v) for v in parts[2:4]]
        except ValueError:
            raise ValueError(f"pattern {text!r}: sizes must be numbers (metres); expected {_PATTERN_SYNTAX}") from None
        extra = {"marker": lengths[1]} if parts[0] == "charuco" else {}
        if len(parts) == 5:
            extra["dictionary"] = parts[4]
        return cls(parts[0], int(grid[1]), int(grid[2]), lengths[0], **extra)

    def __str__(self) -> str:
        text = f"{self.kind}:{self.cols}x{self.rows}:{self.square:g}"
        return text + (f":{self.marker:g}:{self.dictionary}" if self.kind == "charuco" else "")

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def object_points(self) -> np.ndarray:
        """(cols·rows, 3) float32: corner (i, j) at index j·cols + i, at ((i+1)s, (j+1)s, 0)."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        pts = np.stack([(i.ravel() + 1) * self.square, (j.ravel() + 1) * self.square, np.zeros(i.size)], axis=1)
        return pts.astype(np.float32)

    @property
    def unambiguous(self) -> bool:
        """Whether the board's pose can be told from a view (ChArUco, or a chessboard with COLS + ROWS odd)."""
        return self.kind == "charuco" or (self.cols + self.rows) % 2 == 1

    def charuco_board(self):
        return cv2.aruco.CharucoBoard((self.cols + 1, self.rows + 1), self.square, self.marker,
                                      cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)))

    def board_image(self, px_per_square: int = 40, margin: float = 1.0) -> np.ndarray:
        """The printable board, grey uint8: the squares with a white border `margin` squares wide."""
        m = int(round(margin * px_per_square))
        w, h = (self.cols + 1) * px_per_square, (self.rows + 1) * px_per_square
        if self.kind == "charuco":
            return self.charuco_board().generateImage((w + 2 * m, h + 2 * m), marginSize=m)
        j, i = np.mgrid[0:h, 0:w] // px_per_square
        squares = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)
        return cv2.copyMakeBorder(squares, m, m, m, m, cv2.BORDER_CONSTANT, value=255)

    def board_size(self, margin: float = 1.0) -> tuple[float, float]:
        """(width, height) in metres of `board_image(…, margin)`."""
        return ((self.cols + 1 + 2 * margin) * self.square, (self.rows + 1 + 2 * margin) * self.square)

    def object_frame_on_board(self, margin: float = 1.0) -> np.ndarray:
        """T_print_object: the object frame in the frame of the printed sheet `board_image(…, margin)`
        (origin at the sheet's centre, x along its columns, y towards its top row, z out of the print)."""
        w, h = self.board_size(margin)
        T = np.diag([1.0, -1.0, -1.0, 1.0])
        T[:2, 3] = (-w / 2 + margin * self.square, h / 2 - margin * self.square)
        return T


# ---------------------------------------------------------------------------- images and detection
@dataclass(frozen=True)
class Detection:
    """The board in one view: pixel corners (N, 2) and their object points (N, 3), float32."""

    name: str
    corners: np.ndarray
    object_points: np.ndarray


def _grey(image: np.ndarray) -> np.ndarray:
    if image.dtype != np.uint8:
        raise ValueError(f"calibration images must be uint8, got {image.dtype}")
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)


def _canonical_chessboard(corners: np.ndarray, grey: np.ndarray, pattern: Pattern) -> np.ndarray:
    """Reorder OpenCV's corner grid (rows × cols) to the canonical order of the module doc.

    The two outer squares compared are located through the homography from grid indices to
    pixels (so strong perspective does not matter), each sampled as a 3×3 mean."""
    grid = corners.reshape(pattern.rows, pattern.cols, 2)
    du, dv = grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]
    if du[0] * dv[1] - du[1] * dv[0] < 0:
        grid = grid[:, ::-1]                     # mirrored: make it right-handed
    if pattern.unambiguous:
        j, i = np.mgrid[0:pattern.rows, 0:pattern.cols]
        H, _ = cv2.findHomography(np.stack([i.ravel(), j.ravel()], axis=1).astype(np.float32), grid.reshape(-1, 2))
        ends = np.array([[[-0.5, -0.5], [pattern.cols - 0.5, pattern.rows - 0.5]]], np.float32)
        (first, last), = cv2.perspectiveTransform(ends, H)
        if _patch_mean(grey, first) > _patch_mean(grey, last):
            grid = grid[::-1, ::-1]              # the square outside the first corner is the white one: turned by 180°
    return np.ascontiguousarray(grid.reshape(-1, 2))


def _patch_mean(grey: np.ndarray, uv) -> float:
    u, v = (int(round(float(c))) for c in uv)
    patch = grey[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2]
    return float(patch.mean()) if patch.size else 128.0


def _refined(grey: np.ndarray, corners: np.ndarray, pattern: Pattern) -> np.ndarray:
    """cv2.cornerSubPix with a window of half-width 0.4 × the smallest corner spacing (2..11 px)."""
    grid = corners.reshape(pattern.rows, pattern.cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=axis), axis=2).min() for axis in (0, 1))
    half = int(np.clip(0.4 * spacing, 2, 11))
    return cv2.cornerSubPix(grey, corners.reshape(-1, 1, 2).astype(np.float32), (half, half), (-1, -1),
                            _SUBPIX_CRITERIA).reshape(-1, 2)


def _regular_grid(corners: np.ndarray, pattern: Pattern, tolerance: float = 0.25) -> bool:
    """Every interior corner lies within `tolerance` × the local spacing of the midpoint of its
    neighbours along the row and along the column (perspective and lens bend a grid far less)."""
    g = corners.reshape(pattern.rows, pattern.cols, 2).astype(float)
    spacing = np.linalg.norm(np.diff(g, axis=1), axis=2).mean()
    along_rows = np.linalg.norm(g[:, 1:-1] - 0.5 * (g[:, :-2] + g[:, 2:]), axis=2)
    along_cols = np.linalg.norm(g[1:-1] - 0.5 * (g[:-2] + g[2:]), axis=2)
    return bool(max(along_rows.max(initial=0.0), along_cols.max(initial=0.0)) < tolerance * spacing)


def detect(image: np.ndarray, pattern: Pattern, name: str = "") -> Detection | None:
    """The board's corners in `image` (grey or BGR uint8) with sub-pixel refinement, or None if not found."""
    grey = _grey(image)
    if pattern.kind == "charuco":
        corners, ids, _, _ = cv2.aruco.CharucoDetector(pattern.charuco_board()).detectBoard(grey)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        ids = ids.ravel()
        return Detection(name, corners.reshape(-1, 2).astype(np.float32), pattern.object_points[ids])
    size = (pattern.cols, pattern.rows)
    found, corners = cv2.findChessboardCorners(grey, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                               | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if found:
        corners = _refined(grey, corners, pattern)
    if not found or not _regular_grid(corners, pattern):
        found, corners = cv2.findChessboardCornersSB(grey, size)
        if not found:
            return None
        corners = _refined(grey, corners, pattern)
        if not _regular_grid(corners, pattern):
            logger.warning("%s: chessboard corners found but the grid is irregular (a misplaced corner)",
                           name or "image")
            return None
    corners = _canonical_chessboard(corners, grey, pattern)
    return Detection(name, corners, pattern.object_points)


def detect_all(images, pattern: Pattern) -> tuple[list[Detection], list[str]]:
    """(detections in input order, names of the images where the board was not found)."""
    found, missing = [], []
    for name, image in images:
        d = detect(image, pattern, name)
        if d is None:
            logger.warning("%s: board %s not found, view skipped", name, pattern)
            missing.append(name)
        else:
            found.append(d)
    return found, missing


def require_views(detections, missing, minimum: int, what: str) -> None:
    if len(detections) < minimum:
        not_found = f"; board not found in {', '.join(missing)}" if missing else ""
        raise ValueError(f"{what} needs at least {minimum} views with the board found, got {len(detections)}"
                         f"{not_found}")


# ---------------------------------------------------------------------------- camera
@dataclass
class ViewError:
    name: str
    rms_px: float
    max_px: float
    outlier: bool
    residuals: np.ndarray = field(repr=False)   # (N, 2) detected − reprojected, px


@dataclass
class CameraCalibration:
    intrinsics: CameraIntrinsics
    rms_px: float
    views: list[ViewError]
    rvecs: list[np.ndarray] = field(repr=False)
    tvecs: list[np.ndarray] = field(repr=False)
    model: tuple[str, ...] = ("k1", "k2", "p1", "p2")     # the distortion coefficients estimated
    std: dict[str, float] = field(default_factory=dict)  # OpenCV's standard deviations of the estimates
    #: per estimated term: {"pixels": its 1σ effect on the image (px), "vif": its variance inflation}
    terms: dict[str, dict[str, float]] = field(default_factory=dict)
    unidentified: dict[str, str] = field(default_factory=dict)   # term → why it is not identifiable


    @property
    def outliers(self) -> list[str]:
        return [v.name for v in self.views if v.outlier]

    def to_dict(self) -> dict:
        k = self.intrinsics
        return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height,
                "distortion": list(k.dist) or [0.0] * 5, "model": list(self.model), "std": self.std,
                "terms": self.terms, "unidentified": self.unidentified, "rms_px": self.rms_px,
                "views": [{"image": v.name, "rms_px": v.rms_px, "max_px": v.max_px, "outlier": v.outlier}
                          for v in self.views],
                "outliers": self.outliers}


def camera_flags(tangential: bool = True, k3: bool = False) -> tuple[int, tuple[str, ...]]:
    """(cv2.calibrateCamera flags, the distortion terms they leave free) of `calibrate_camera`'s options."""
    flags = (0 if tangential else cv2.CALIB_ZERO_TANGENT_DIST) | (0 if k3 else cv2.CALIB_FIX_K3)
    return flags, ("k1", "k2") + (("p1", "p2") if tangential else ()) + (("k3",) if k3 else ())


def calibrate_camera(detections: list[Detection], image_size: tuple[int, int], *, tangential: bool = True,
                     k3: bool = False, missing: list[str] = ()) -> CameraCalibration:
    """Intrinsics from the board views (module doc); `image_size` = (width, height) px."""
    require_views(detections, missing, MIN_CAMERA_VIEWS, "camera calibration")
    w, h = (int(v) for v in image_size)
    flags, model = camera_flags(tangential, k3)
    obj = [d.object_points for d in detections]
    img = [d.corners for d in detections]
    rms, K, dist, rvecs, tvecs, std, _, _ = cv2.calibrateCameraExtended(obj, img, (w, h), None, None, flags=flags)
    std = std.ravel()
    dist = dist.ravel()[:5]
    views = []
    for d, r, t in zip(detections, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(d.object_points, r, t, K, dist)
        res = d.corners - proj.reshape(-1, 2)
        norms = np.linalg.norm(res, axis=1)
        views.append(ViewError(d.name, float(np.sqrt(np.mean(norms ** 2))), float(norms.max()), False, res))
    median = float(np.median([v.rms_px for v in views]))
    for v in views:
        v.outlier = v.rms_px > max(OUTLIER_FACTOR * median, OUTLIER_FLOOR_PX)
        if v.outlier:
            logger.warning("%s: reprojection RMS %.3g px, an outlier (median %.3g px)", v.name, v.rms_px, median)
    intr = CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, tuple(float(c) for c in dist))
    std_named = dict(zip(INTRINSIC_TERMS, (float(v) for v in std[:9])))
    free = ("fx", "fy", "cx", "cy", *model)
    std_free = {name: std_named[name] for name in free}
    values = dict(zip(INTRINSIC_TERMS, (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *np.r_[dist, np.zeros(5)][:5])))
    terms = identifiability(detections, intr, rvecs, tvecs, std_free)
    unidentified = {}
    for name, t in terms.items():
        why = []
        if abs(values[name]) < 2 * std_free[name] and t["pixels"] > UNIDENTIFIED_PX:
            why.append(f"{values[name]:.3g} ± {std_free[name]:.3g} is not told from 0 and its 1σ moves the image "
                       f"by up to {t['pixels']:.3g} px")
        if t["vif"] > MAX_VIF:
            why.append(f"it trades off against the other terms (variance inflation {t['vif']:.3g})")
        if why:
            unidentified[name] = "; ".join(why)
            logger.info("%s is not identifiable from these views: %s", name, unidentified[name])
    return CameraCalibration(intr, float(rms), views, list(rvecs), list(tvecs), model, std_free, terms, unidentified)


def identifiability(detections: list[Detection], intr: CameraIntrinsics, rvecs, tvecs,
                    std: dict[str, float]) -> dict[str, dict[str, float]]:
    """Per estimated term θ_i (the keys of `std`, `INTRINSIC_TERMS` names): how well the views pin it.

    - pixels: σ_i · max_p ‖∂(u, v)/∂θ_i‖ over a 9×7 grid of the image's pixels p (border
      included; the derivative of cv2.projectPoints at the ray of each pixel): how far its 1σ
      uncertainty can move a pixel;
    - vif: the variance inflation factor S_ii · (S⁻¹)_ii = 1 / (1 − R_i²) of the intrinsics'
      normal matrix S = Σ_v (J_iᵀJ_i − J_iᵀJ_e (J_eᵀJ_e)⁻¹ J_eᵀJ_i) (each view's extrinsics
      eliminated; J_i, J_e the Jacobians of its reprojections in the intrinsics and in its
      rvec, tvec), R_i² the share of θ_i's effect the other terms and the poses can mimic.

    `calibrate_camera` calls θ_i not identifiable from the views when (a) vif > `MAX_VIF` (the
    normal matrix is ill-conditioned in θ_i: it trades off against the others, as k3 against
    k1, k2 when the views stay away from the image corners), or (b) |θ_i| < 2σ_i (not told from
    0) while pixels > `UNIDENTIFIED_PX` (nor pinned near 0): a tangential term the lens does not
    have is estimated as a small value with a small effect, and is identified.
    """
    names = list(std)
    cols = [6 + INTRINSIC_TERMS.index(n) for n in names]
    K, dist = intr.matrix, np.array(intr.dist or (0.0,) * 5, dtype=float)[:5]
    dist = np.r_[dist, np.zeros(5 - dist.size)]
    S = np.zeros((len(names), len(names)))
    for d, r, t in zip(detections, rvecs, tvecs, strict=True):
        _, jac = cv2.projectPoints(d.object_points, r, t, K, dist)
        Ji, Je = jac[:, cols], jac[:, :6]
        B = Ji.T @ Je
        S += Ji.T @ Ji - B @ np.linalg.solve(Je.T @ Je, B.T)
    vif = np.diag(S) * np.diag(np.linalg.pinv(S))
    u, v = np.meshgrid(np.linspace(-0.5, intr.width - 0.5, 9), np.linspace(-0.5, intr.height - 0.5, 7))
    rays = np.c_[intr.normalize(np.stack([u.ravel(), v.ravel()], axis=1)), np.ones(u.size)]
    _, jac = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    reach = np.linalg.norm(jac[:, cols].reshape(-1, 2, len(names)), axis=1).max(axis=0)
    return {n: {"pixels": float(std[n] * reach[i]), "vif": float(vif[i])} for i, n in enumerate(names)}


def plot_camera_calibration(calib: CameraCalibration, detections: list[Detection], path) -> None:
    """PNG: every detected corner over the image area with its residual vector (magnified), and
    the RMS of each view (outliers in red)."""
    from vservo.outputs.plots import plt

    k = calib.intrinsics
    res = np.concatenate([v.residuals for v in calib.views])
    scale = 0.05 * max(k.width, k.height) / max(float(np.percentile(np.linalg.norm(res, axis=1), 95)), 1e-6)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [3, 2]})
    for d, v in zip(detections, calib.views, strict=True):
        ax.plot(*d.corners.T, ".", ms=3, color="red" if v.outlier else None)
        ax.quiver(*d.corners.T, *(scale * v.residuals).T, angles="xy", scale_units="xy", scale=1, width=0.002)
    ax.set_xlim(-0.5, k.width - 0.5), ax.set_ylim(k.height - 0.5, -0.5), ax.set_aspect("equal")
    ax.set_xlabel("u (px)"), ax.set_ylabel("v (px)")
    ax.set_title(f"corners of {len(detections)} views, residuals ×{scale:.3g} (RMS {calib.rms_px:.3f} px)")
    names = [v.name for v in calib.views]
    bx.bar(range(len(names)), [v.rms_px for v in calib.views],
           color=["red" if v.outlier else "tab:blue" for v in calib.views])
    median = float(np.median([v.rms_px for v in calib.views]))
    bx.axhline(max(OUTLIER_FACTOR * median, OUTLIER_FLOOR_PX), color="red", ls="--", lw=1, label="outlier above")
    bx.legend(fontsize=8)
    bx.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
    bx.set_ylabel("view RMS (px)"), bx.set_title("reprojection error per view (red: outlier)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------- hand–eye
def _to_transform(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float))[0]
    T[:3, 3] = np.ravel(tvec)
    return T


def board_pose(detection: Detection, intrinsics: CameraIntrinsics) -> np.ndarray:
    """T_camera_board of one view: cv2.solvePnP (IPPE, then LM refinement) with the intrinsics' distortion."""
    K, dist = intrinsics.matrix, np.array(intrinsics.dist or (0.0,) * 4)
    ok, rvec, tvec = cv2.solvePnP(detection.object_points, detection.corners, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError(f"{detection.name}: solvePnP found no board pose")
    rvec, tvec = cv2.solvePnPRefineLM(detection.object_points, detection.corners, K, dist, rvec, tvec)
    return _to_transform(rvec, tvec)


def mean_pose(poses) -> np.ndarray:
    """Mean of rigid transforms: mean translation; rotation = the SO(3) projection of the mean matrix."""
    poses = np.asarray(poses)
    U, _, Vt = np.linalg.svd(poses[:, :3, :3].mean(axis=0))
    T = np.eye(4)
    T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    T[:3, 3] = poses[:, :3, 3].mean(axis=0)
    return T


@dataclass
class HandEyeCalibration:
    T_flange_camera: np.ndarray
    method: str
    T_base_board: np.ndarray                 # mean board pose in the base frame
    names: list[str]
    spread_mm: np.ndarray                    # per view: |t_i − t̄|
    spread_deg: np.ndarray                   # per view: angle of R̄ᵀR_i

    def to_dict(self) -> dict:
        rms = lambda a: float(np.sqrt(np.mean(a ** 2)))
        return {"method": self.method, "T_flange_camera": self.T_flange_camera, "T_base_board": self.T_base_board,
                "views": len(self.names),
                "consistency": {"rms_mm": rms(self.spread_mm), "max_mm": float(self.spread_mm.max()),
                                "rms_deg": rms(self.spread_deg), "max_deg": float(self.spread_deg.max()),
                                "per_view": [{"image": n, "mm": float(a), "deg": float(b)} for n, a, b
                                             in zip(self.names, self.spread_mm, self.spread_deg, strict=True)]}}


def calibrate_hand_eye(T_base_flange, T_camera_board, *, method: str = "tsai", names=None) -> HandEyeCalibration:
    """X = T_flange_camera from paired flange and board poses (module doc), by cv2.calibrateHandEye."""
    if method not in HAND_EYE_METHODS:
        raise ValueError(f"hand-eye method {method!r}: choose one of {', '.join(HAND_EYE_METHODS)}")
    A = [check_transform(T, f"T_base_flange[{i}]") for i, T in enumerate(T_base_flange)]
    B = [check_transform(T, f"T_camera_board[{i}]") for i, T in enumerate(T_camera_board)]
    if len(A) != len(B):
        raise ValueError(f"hand-eye: {len(A)} flange poses but {len(B)} board poses")
    if len(A) < MIN_HAND_EYE_VIEWS:
        raise ValueError(f"hand-eye calibration needs at least {MIN_HAND_EYE_VIEWS} views, got {len(A)}")
    unit = _LENGTH_UNIT.get(method, 1.0)
    R, t = cv2.calibrateHandEye([T[:3, :3] for T in A], [T[:3, 3] / unit for T in A],
                                [T[:3, :3] for T in B], [T[:3, 3] / unit for T in B], method=HAND_EYE_METHODS[method])
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t.ravel() * unit
    if not np.all(np.isfinite(X)):
        raise ValueError(f"hand-eye ({method}): no solution; are the views' rotations varied enough?")
    boards = np.array([a @ X @ b for a, b in zip(A, B, strict=True)])
    mean = mean_pose(boards)
    spread_mm = 1e3 * np.linalg.norm(boards[:, :3, 3] - mean[:3, 3], axis=1)
    spread_deg = np.degrees(np.linalg.norm(rotation_log(mean[:3, :3].T @ boards[:, :3, :3]), axis=-1))
    names = list(names) if names is not None else [str(i) for i in range(len(A))]
    return HandEyeCalibration(X, method, mean, names, spread_mm, spread_deg)


def plot_hand_eye(calib: HandEyeCalibration, path) -> None:
    """The per-view consistency residuals (module doc): each view's board pose in the base against
    the mean, translation |t_i − t̄| in mm and rotation angle of R̄ᵀR_i in degrees, side by side."""
    from vservo.outputs.plots import plt

    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 0.35 * len(calib.names) + 4), 4.5))
    for ax, values, unit, what in ((axes[0], calib.spread_mm, "mm", "translation"),
                                   (axes[1], calib.spread_deg, "°", "rotation")):
        rms = float(np.sqrt(np.mean(values ** 2)))
        ax.bar(range(len(values)), values, color="tab:blue")
        ax.axhline(rms, color="black", ls="--", lw=1, label=f"RMS {rms:.3g} {unit}")
        ax.set_xticks(range(len(values)), calib.names, rotation=90, fontsize=7)
        ax.set_ylabel(f"{what} residual ({unit})")
        ax.set_title(f"board pose in the base: {what} per view")
        ax.legend(fontsize=8)
    fig.suptitle(f"hand-eye consistency ({calib.method}, {len(calib.names)} views)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------- views
def plan_views(T_base_camera, T_camera_board, pattern: Pattern, intrinsics: CameraIntrinsics, n: int,
               rng: np.random.Generator, *, tilt_deg: float = 50.0, roll_deg: float = 30.0,
               depth_range: tuple[float, float] = (0.85, 1.25), shift: float = 0.2, margin_px: float = 15.0,
               accept: Callable[[np.ndarray], object] | None = None,
               tries: int = 30) -> list[tuple[np.ndarray, object]]:
    """Up to `n` camera poses (base frame) for calibration views of a board seen now at `T_camera_board`,
    each predicted (pinhole `intrinsics`) to show every corner `margin_px` inside the image and
    accepted by `accept(T)` (e.g. reachable by the arm: it returns what to keep, or None to refuse).

    With P the board's centre and D its distance now, view k turns about the image-plane axis at
    azimuth β_k = k·137.5° + U(±15°) (the golden angle: any first views are spread all round) by a tilt
    τ ~ U(½, 1)·`tilt_deg`, rolls by ψ ~ U(±`roll_deg`) about the optical axis, stands at d ~
    U(`depth_range`)·D from P and aims at P moved by U(±`shift`)·d in the present image plane:

        R = R_0 · exp(τ[cos β, sin β, 0]) · Rz(ψ),   p = P + R_0[Δx, Δy, 0] − d·R e_z

    A draw refused is drawn again at the same azimuth with the tilt bound shrunk by 10 %, up to
    `tries` times, then the azimuth is given up.  Returns [(T_base_camera, accept's value)].
    """
    T0 = check_transform(T_base_camera, "camera pose")
    T_cb = check_transform(T_camera_board, "board pose")
    corners = pattern.object_points.astype(float)
    P_cam = (T_cb @ np.append(corners.mean(axis=0), 1.0))[:3]
    if not P_cam[2] > 0:
        raise ValueError("plan_views: the board is behind the camera")
    R0, P, D = T0[:3, :3], T0[:3, :3] @ P_cam + T0[:3, 3], float(np.linalg.norm(P_cam))
    board_base = corners @ (T0 @ T_cb)[:3, :3].T + (T0 @ T_cb)[:3, 3]
    K = intrinsics.matrix
    views = []
    for k in range(n):
        beta = math.radians(137.5 * k + rng.uniform(-15.0, 15.0))
        for attempt in range(tries):
            tau = math.radians(tilt_deg) * 0.9 ** attempt * rng.uniform(0.5, 1.0)
            psi = math.radians(rng.uniform(-roll_deg, roll_deg))
            d = D * rng.uniform(*depth_range)
            R = R0 @ _rotation([tau * math.cos(beta), tau * math.sin(beta), 0.0]) @ _rotation([0.0, 0.0, psi])
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = P + R0 @ np.array([*rng.uniform(-shift, shift, 2) * d, 0.0]) - d * R[:, 2]
            X = (board_base - T[:3, 3]) @ R                      # the corners in the candidate camera frame
            if not np.all(X[:, 2] > 0):
                continue
            uv = K[:2, :2] @ (X[:, :2] / X[:, 2:]).T + K[:2, 2:]
            if not (uv.min() >= margin_px and np.all(uv[0] <= intrinsics.width - 1 - margin_px)
                    and np.all(uv[1] <= intrinsics.height - 1 - margin_px)):
                continue
            value = T if accept is None else accept(T)
            if value is not None:
                views.append((T, value))
                break
        else:
            logger.info("plan_views: no acceptable view at azimuth %.0f°", math.degrees(beta) % 360)
    return views


def _rotation(phi) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(phi, dtype=float))[0]
