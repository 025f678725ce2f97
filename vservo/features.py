"""Image-moment features of a planar target (Chaumette 2004; Tahri & Chaumette 2005).

Features, in normalized image coordinates (x = (u − c_x)/f_x, y = (v − c_y)/f_y):
- centroid x_g = m10/m00, y_g = m01/m00;
- area a = m00 in normalized units (= pixel area / (f_x f_y));
- orientation α = ½·atan2(2μ11, μ20 − μ02) ∈ (−π/2, π/2], defined modulo π
  (`AlphaTracker` unwraps it across frames);
- optionally the normalized set of Tahri & Chaumette: a_n = Z*·sqrt(a*/a),
  x_n = a_n x_g, y_n = a_n y_g (with α), which decouples translation.
Central moments rescale as μ_pq(normalized) = μ_pq(pixels) / (f_x^(p+1) f_y^(q+1)).

Segmentation (`find_region`), built for < 3× the cost of one full-frame `cv2.moments`:
1. subsample the frame by an integer factor f (pixel (f·i, f·j)), grey it;
2. reject low contrast; threshold it (default: Otsu moved to the midpoint of the two class
   means; dark target ⇔ value ≤ t);
3. 3×3 morphological opening (removes specks narrower than ~3f pixels);
4. external contours; the largest is the target, refused if the runner-up is of
   similar area (ambiguous) or there is none;
5. back at full resolution, on the region's bounding box (+2f margin) only: threshold with
   the same t, keep the pixels inside the chosen contour dilated by 2f, and take
   `cv2.moments` of that exact 0/1 mask.  A region touching the image border is refused
   (its moments would be those of a cut target).
Blobs closer than ~2f pixels to the target can leak into its mask; keep targets apart.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics

NAN = float("nan")
POLARITIES = ("dark", "light")
MU_NAMES = ("mu20", "mu11", "mu02", "mu30", "mu21", "mu12", "mu03")
_MU_ORDERS = tuple((int(n[2]), int(n[3])) for n in MU_NAMES)
_OPEN_KERNEL = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class Features:
    """Moment features of one image; invalid ones carry NaN values and a reason.

    `mu` holds the normalized central moments (MU_NAMES order) when known; the full
    interaction matrix needs them, the servo law does not.  `m00` (pixel area),
    `centroid_px` and `bbox` (x, y, w, h in pixels) describe the segmented region."""

    xg: float
    yg: float
    a: float
    alpha: float
    valid: bool = True
    reason: str = ""
    mu: tuple[float, ...] | None = None
    m00: float = NAN
    centroid_px: tuple[float, float] = (NAN, NAN)
    bbox: tuple[int, int, int, int] | None = None
    threshold: float = NAN

    @classmethod
    def invalid(cls, reason: str, **extras) -> "Features":
        return cls(NAN, NAN, NAN, NAN, valid=False, reason=reason, **extras)

    @classmethod
    def from_values(cls, xg: float, yg: float, a: float, alpha: float) -> "Features":
        """Features given by value (e.g. a desired set from a file); checked finite with a > 0."""
        vals = {"xg": xg, "yg": yg, "a": a, "alpha": alpha}
        for name, v in vals.items():
            if not math.isfinite(v):
                raise ValueError(f"feature {name} must be finite, got {v}")
        if a <= 0:
            raise ValueError(f"feature a (area) must be > 0, got {a}")
        return cls(float(xg), float(yg), float(a), float(alpha))

    @property
    def vector(self) -> np.ndarray:
        """s = [x_g, y_g, a, α]."""
        return np.array([self.xg, self.yg, self.a, self.alpha])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mu"] = dict(zip(MU_NAMES, self.mu)) if self.mu is not None else None
        d["alpha_deg"] = math.degrees(self.alpha)
        return d


def wrap_half_pi(angle):
    """Wrap an angle (or array) into (−π/2, π/2]: α − kπ (α is an axis, defined modulo π)."""
    return math.pi / 2 - np.mod(math.pi / 2 - angle, math.pi)


class AlphaTracker:
    """Unwraps α (defined modulo π) across frames: each output is α + kπ, k chosen to be
    nearest the previous output.  NaN (target lost) passes through without resetting."""

    def __init__(self):
        self._last: float | None = None

    def reset(self) -> None:
        self._last = None

    def update(self, alpha: float) -> float:
        if not math.isfinite(alpha):
            return NAN
        if self._last is not None:
            alpha += math.pi * round((self._last - alpha) / math.pi)
        self._last = alpha
        return alpha


def normalized_features(features: Features, desired_area: float, desired_depth: float) -> np.ndarray:
    """s_n = [x_n, y_n, a_n, α], a_n = Z*·sqrt(a*/a), x_n = a_n x_g, y_n = a_n y_g (Tahri & Chaumette 2005).
    For a target parallel to the image a_n equals the current depth Z."""
    an = desired_depth * math.sqrt(desired_area / features.a)
    return np.array([an * features.xg, an * features.yg, an, features.alpha])


def features_from_central(xg: float, yg: float, a: float, mu, *, min_anisotropy: float = 0.02,
                          **extras) -> Features:
    """Features from the centroid, area and normalized central moments (MU_NAMES order).

    α is refused (invalid) when the region is nearly isotropic, i.e. when
    sqrt((μ20 − μ02)² + 4μ11²)/(μ20 + μ02) < min_anisotropy (a square or a disc has no axis)."""
    mu20, mu11, mu02 = mu[0], mu[1], mu[2]
    spread = math.hypot(mu20 - mu02, 2.0 * mu11)
    if not spread >= min_anisotropy * (mu20 + mu02):
        return Features.invalid(f"orientation undefined: region nearly isotropic "
                                f"(anisotropy {spread / (mu20 + mu02):.3g} < {min_anisotropy})", **extras)
    alpha = 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)
    return Features(xg, yg, a, alpha, mu=tuple(mu), **extras)


def features_from_moments(m, **kw) -> Features:
    """Features from raw moments m00 … m03 (a mapping, in normalized coordinates)."""
    a = m["m00"]
    if not a > 0:
        return Features.invalid(f"region has no area (m00 = {a})")
    xg, yg = m["m10"] / a, m["m01"] / a
    mu = (m["m20"] - xg * m["m10"],
          m["m11"] - xg * m["m01"],
          m["m02"] - yg * m["m01"],
          m["m30"] - 3 * xg * m["m20"] + 2 * xg * xg * m["m10"],
          m["m21"] - 2 * xg * m["m11"] - yg * m["m20"] + 2 * xg * xg * m["m01"],
          m["m12"] - 2 * yg * m["m11"] - xg * m["m02"] + 2 * yg * yg * m["m10"],
          m["m03"] - 3 * yg * m["m02"] + 2 * yg * yg * m["m01"])
    return features_from_central(xg, yg, a, mu, **kw)


@dataclass(frozen=True)
class Region:
    """The segmented target: a 0/1 uint8 mask of the ROI whose top-left pixel is (x0, y0);
    mask is None and `reason` says why when no acceptable region was found."""

    mask: np.ndarray | None
    x0: int = 0
    y0: int = 0
    threshold: float = NAN
    reason: str = ""


def check_image(image) -> tuple[np.ndarray | None, str]:
    """(uint8 image, "") or (None, reason) for a usable-but-bad image; ValueError if not an image."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise ValueError(f"image must be H×W, H×W×1, H×W×3 or H×W×4, got shape {image.shape}")
    if image.size == 0:
        raise ValueError(f"image is empty (shape {image.shape})")
    if image.dtype == np.uint8:
        return image, ""
    if image.dtype == np.bool_:
        return image.view(np.uint8) * np.uint8(255), ""
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8), ""
    if image.dtype.kind == "f":
        if not np.all(np.isfinite(image)):
            return None, "image contains NaN or infinite values"
        lo, hi = float(image.min()), float(image.max())
        if lo < 0.0 or hi > 1.0:
            return None, f"float image values must lie in [0, 1], got [{lo:.3g}, {hi:.3g}]"
        return np.round(image * 255).astype(np.uint8), ""
    return None, f"unsupported image dtype {image.dtype} (use uint8, uint16, bool or float in [0, 1])"


def _grey(part: np.ndarray) -> np.ndarray:
    if part.ndim == 2:
        return np.ascontiguousarray(part)
    if part.shape[2] == 1:
        return np.ascontiguousarray(part[:, :, 0])
    code = cv2.COLOR_BGR2GRAY if part.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
    return cv2.cvtColor(np.ascontiguousarray(part), code)


def _otsu_midpoint(grey: np.ndarray, kind: int) -> float:
    """Otsu's threshold moved to the midpoint of the two class means (one isodata step).

    Otsu alone may land anywhere in the empty gap of a two-level image; the midpoint makes
    an anti-aliased edge pixel count as target exactly when at least half covered."""
    t, binary = cv2.threshold(grey, 0, 1, kind | cv2.THRESH_OTSU)
    n, n_in = grey.size, cv2.countNonZero(binary)
    if n_in in (0, n):
        return t
    mean_all, mean_in = cv2.mean(grey)[0], cv2.mean(grey, binary)[0]
    mean_out = (mean_all * n - mean_in * n_in) / (n - n_in)
    return 0.5 * (mean_in + mean_out)


def find_region(image: np.ndarray, *, polarity: str = "dark", threshold: float | None = None,
                downscale: int | None = None, min_contrast: float = 16.0, similar_ratio: float = 0.5) -> Region:
    """Segment the target (see the module docstring).  `image` must be uint8, grey or BGR(A).

    downscale: the subsampling factor f (default: round(width/160), at least 1);
    similar_ratio: refuse when the second-largest region has ≥ this fraction of the largest's area."""
    if polarity not in POLARITIES:
        raise ValueError(f"polarity must be one of {POLARITIES}, got {polarity!r}")
    h, w = image.shape[:2]
    f = max(1, round(w / 160)) if downscale is None else int(downscale)
    if f < 1:
        raise ValueError(f"downscale must be ≥ 1, got {downscale}")
    small = _grey(image[::f, ::f])
    lo, hi, _, _ = cv2.minMaxLoc(small)
    if hi - lo < min_contrast:
        return Region(None, reason=f"uniform image: contrast {hi - lo:.0f} < {min_contrast:.0f} grey levels")
    kind = cv2.THRESH_BINARY_INV if polarity == "dark" else cv2.THRESH_BINARY
    if threshold is None:
        t = _otsu_midpoint(small, kind)
    t, binary = cv2.threshold(small, t if threshold is None else threshold, 1, kind)
    binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, _OPEN_KERNEL)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    areas = sorted(((cv2.contourArea(c), i) for i, c in enumerate(contours)), reverse=True)
    if not areas or areas[0][0] <= 0:
        return Region(None, threshold=t, reason=f"no {polarity} target region found (threshold {t:.0f})")
    if len(areas) > 1 and areas[1][0] >= similar_ratio * areas[0][0]:
        return Region(None, threshold=t, reason=f"ambiguous target: {len(areas)} regions, the two largest of "
                                                f"similar size ({areas[0][0] * f * f:.0f} and {areas[1][0] * f * f:.0f} px)")
    contour = contours[areas[0][1]]
    bx, by, bw, bh = cv2.boundingRect(contour)
    # ROI in small pixels with a 2-pixel margin, then its full-resolution extent
    sx0, sy0 = max(bx - 2, 0), max(by - 2, 0)
    sx1, sy1 = min(bx + bw + 2, small.shape[1]), min(by + bh + 2, small.shape[0])
    x0, y0, x1, y1 = sx0 * f, sy0 * f, min(sx1 * f, w), min(sy1 * f, h)
    keep = np.zeros((sy1 - sy0, sx1 - sx0), np.uint8)
    cv2.drawContours(keep, [contour], 0, 1, thickness=cv2.FILLED, offset=(-sx0, -sy0))
    cv2.drawContours(keep, [contour], 0, 1, thickness=5, offset=(-sx0, -sy0))  # dilate by 2 small px
    if f > 1:
        keep = cv2.resize(keep, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)[:y1 - y0, :x1 - x0]
    _, mask = cv2.threshold(_grey(image[y0:y1, x0:x1]), t, 1, kind)
    mask = cv2.bitwise_and(mask, keep)
    if ((x0 == 0 and mask[:, 0].any()) or (y0 == 0 and mask[0].any())
            or (x1 == w and mask[:, -1].any()) or (y1 == h and mask[-1].any())):
        return Region(None, threshold=t, reason="target touches the image border (cut off)")
    return Region(mask, x0, y0, t)


def extract_features(image, intrinsics: CameraIntrinsics, *, polarity: str = "dark",
                     threshold: float | None = None, downscale: int | None = None, min_area: float = 30.0,
                     min_contrast: float = 16.0, similar_ratio: float = 0.5,
                     min_anisotropy: float = 0.02) -> Features:
    """Moment features [x_g, y_g, a, α] of the planar target in `image` (see the module docstring).

    Returns invalid `Features` (NaN, with a reason) for an unusable image: wrong dtype, NaN,
    size not matching the intrinsics, uniform, no/ambiguous/cut/too small (< min_area px)/isotropic
    region.  Raises ValueError only if `image` is not an image array at all.
    With lens distortion in `intrinsics` the frame is undistorted first (cv2.remap)."""
    image, reason = check_image(image)
    if image is None:
        return Features.invalid(reason)
    h, w = image.shape[:2]
    if (w, h) != (intrinsics.width, intrinsics.height):
        return Features.invalid(f"image is {w}×{h} but the intrinsics are for "
                                f"{intrinsics.width}×{intrinsics.height}")
    image = intrinsics.undistort_image(image)
    region = find_region(image, polarity=polarity, threshold=threshold, downscale=downscale,
                         min_contrast=min_contrast, similar_ratio=similar_ratio)
    if region.mask is None:
        return Features.invalid(region.reason, threshold=region.threshold)
    m = cv2.moments(region.mask)
    m00 = m["m00"]
    uc, vc = m["m10"] / m00 + region.x0, m["m01"] / m00 + region.y0
    bx, by, bw, bh = cv2.boundingRect(region.mask)
    bbox = (region.x0 + bx, region.y0 + by, bw, bh)
    extras = {"m00": m00, "centroid_px": (uc, vc), "bbox": bbox, "threshold": region.threshold}
    if m00 < min_area:
        return Features.invalid(f"target too small: {m00:.0f} px < {min_area:.0f} px", **extras)
    fx, fy = intrinsics.fx, intrinsics.fy
    mu = tuple(m[name] / (fx ** (p + 1) * fy ** (q + 1)) for name, (p, q) in zip(MU_NAMES, _MU_ORDERS))
    return features_from_central((uc - intrinsics.cx) / fx, (vc - intrinsics.cy) / fy, m00 / (fx * fy), mu,
                                 min_anisotropy=min_anisotropy, **extras)
