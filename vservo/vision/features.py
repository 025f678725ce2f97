"""Image-moment features of a planar target (Chaumette 2004; Tahri & Chaumette 2005).

Features, in normalized image coordinates (x = (u − c_x)/f_x, y = (v − c_y)/f_y):
- centroid x_g = m10/m00, y_g = m01/m00;
- area a = m00 in normalized units (= pixel area / (f_x f_y));
- orientation α = ½·atan2(2μ11, μ20 − μ02) ∈ (−π/2, π/2], defined modulo π
  (`AlphaTracker` unwraps it across frames; `full_turn_alpha` resolves it over the whole turn relative
  to a reference view from the third-order moments, unless the region is centrally symmetric:
  `is_symmetric`, `Features.symmetric`);
- and what the features of `vservo.vision.visual_features` are computed from (Tahri & Chaumette's
  normalized set and tilt invariants, the corners).
Central moments rescale as μ_pq(normalized) = μ_pq(pixels) / (f_x^(p+1) f_y^(q+1)).
`mu` holds orders 2–3 (from `cv2.moments`); with `order` > 3, `central` holds every μ_pq,
p + q ≤ order, summed over the region's mask, or over its coverage (`coverage_weights`, sub-pixel
edges; the features of `vservo.vision.visual_features` use it and need order 4).  With `corners`, the
target's 4 corners are found (`find_corners`): the mask's outline reduced to 4 vertices
(`cv2.approxPolyDP`), each side then refitted as a line through the outline points of its middle
part (`cv2.fitLine`) and the corners taken as the intersections of adjacent sides; ordered so
that the shoelace sum Σ x_i y_(i+1) − x_(i+1) y_i is positive (clockwise on the screen, y down).

Segmentation (`find_region`), built for < 3× the cost of one full-frame `cv2.moments`:
1. subsample the frame by an integer factor f (pixel (f·i, f·j)), grey it;
2. reject low contrast; threshold it (default: Otsu moved to the midpoint of the two class
   means; dark target ⇔ value ≤ t);
3. 3×3 morphological opening (removes specks narrower than ~3f pixels);
4. external contours (`segment`: every candidate, for the trackers of `vservo.vision.targets`); the
   largest is the target, refused if the runner-up is of similar area (ambiguous) or there is none;
5. (`region_of`) back at full resolution, on the region's bounding box (+2f margin) only: threshold with
   the same t, keep the pixels inside the chosen contour dilated by 2f, and take
   `cv2.moments` of that exact 0/1 mask.  A region touching the image border is refused
   (its moments would be those of a cut target).
Blobs closer than ~2f pixels to the target can leak into its mask; keep targets apart.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from math import comb

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics

NAN = float("nan")
POLARITIES = ("dark", "light")
MU_NAMES = ("mu20", "mu11", "mu02", "mu30", "mu21", "mu12", "mu03")
_MU_ORDERS = tuple((int(n[2]), int(n[3])) for n in MU_NAMES)
_OPEN_KERNEL = np.ones((3, 3), np.uint8)
MAX_ORDER = 8
WEIGHTS = ("binary", "coverage")
_BAND_KERNEL = np.ones((5, 5), np.uint8)


@dataclass(frozen=True)
class Features:
    """Moment features of one image; invalid ones carry NaN values and a reason.

    `mu` holds the normalized central moments (MU_NAMES order) when known; the full
    interaction matrix needs them, the paper's servo law does not.  `central[p, q]` = μ_pq
    (normalized) for p + q ≤ its order, when computed; `corners` (4, 2) the target's corners in
    normalized coordinates (module docstring), when found.  `m00` (pixel area), `centroid_px`
    and `bbox` (x, y, w, h in pixels) describe the segmented region.  `symmetric`: the region is
    centrally symmetric by its third-order moments (`is_symmetric`; None when not known); a fiducial
    tag's `tag_id`, pose `T_camera_target` (4×4, metres) and `corners_px` (pixels) where known."""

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
    central: np.ndarray | None = field(default=None, compare=False, repr=False)
    corners: np.ndarray | None = field(default=None, compare=False)
    symmetric: bool | None = None
    tag_id: int | None = None
    T_camera_target: np.ndarray | None = field(default=None, compare=False, repr=False)
    corners_px: np.ndarray | None = field(default=None, compare=False)

    @property
    def order(self) -> int:
        """The highest moment order known: that of `central`, 3 with `mu` only, 1 by value."""
        if self.central is not None:
            return len(self.central) - 1
        return 3 if self.mu is not None else 1

    @classmethod
    def invalid(cls, reason: str, **extras) -> Features:
        return cls(NAN, NAN, NAN, NAN, valid=False, reason=reason, **extras)

    @classmethod
    def from_values(cls, xg: float, yg: float, a: float, alpha: float) -> Features:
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
        del d["central"]
        d["mu"] = dict(zip(MU_NAMES, self.mu)) if self.mu is not None else None
        for name in ("corners", "T_camera_target", "corners_px"):
            value = getattr(self, name)
            d[name] = None if value is None else np.asarray(value, float).tolist()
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
    extras.setdefault("symmetric", is_symmetric(mu, a))
    return Features(xg, yg, a, alpha, mu=tuple(mu), **extras)


SYMMETRY_TOLERANCE = 2e-3


def _third_order_complex(mu) -> tuple[complex, complex]:
    """The complex third-order central moments c21 = Σ z²z̄, c30 = Σ z³ (z = x + iy) from MU_NAMES values:
    c21 = (μ30 + μ12) + i(μ21 + μ03), c30 = (μ30 − 3μ12) + i(3μ21 − μ03).  A rotation of the
    region by θ (z → z e^(iθ)) multiplies c21 by e^(iθ) and c30 by e^(3iθ)."""
    mu30, mu21, mu12, mu03 = mu[3:7]
    return complex(mu30 + mu12, mu21 + mu03), complex(mu30 - 3.0 * mu12, 3.0 * mu21 - mu03)


def asymmetry(mu, a: float) -> float:
    """The third-order asymmetry of a region: A3 = sqrt(|c21|² + |c30|²) / a^(5/2), with c21, c30 its complex
    third-order central moments (`_third_order_complex`) and `a` its area (same units as `mu`).  Invariant to
    translation, rotation and scale; 0 for a centrally symmetric region (every odd-order central moment
    vanishes: rectangle, ellipse, parallelogram).  Exact values: 0 for a rectangle, 0.068 for an equilateral
    triangle, 0.078 for a 3×2 L, 0.044 for the tests' arrow; the binary mask of an anti-aliased 30×20 px
    rectangle measures < 4e-4 at any angle (edge quantization), an L or arrow of the same size > 0.035."""
    c21, c30 = _third_order_complex(mu)
    return math.hypot(abs(c21), abs(c30)) / a ** 2.5


def is_symmetric(mu, a: float, tolerance: float = SYMMETRY_TOLERANCE) -> bool | None:
    """Centrally symmetric by the third-order test: `asymmetry(mu, a)` < tolerance (default
    SYMMETRY_TOLERANCE = 2e-3: 5× the quantization of a 600 px rectangle's mask, 1/20 of an arrow's
    value); None when the third-order moments are not known."""
    if mu is None or len(mu) < 7 or not (a > 0):
        return None
    return bool(asymmetry(mu, a) < tolerance)


def full_turn_alpha(features: Features, reference: Features, *, tolerance: float = SYMMETRY_TOLERANCE) -> float:
    """α of `features` resolved over the whole turn relative to `reference` (Tahri & Chaumette 2005; ViSP's
    vpMomentAlpha): the returned α* satisfies wrap(α* − α_ref) = θ, the rotation of the target from the
    reference view to this one, θ ∈ (−π, π] (image axes, y down: positive clockwise on the screen).

    The second-order α gives θ modulo π: θ₀ = wrap_half_pi(α − α_ref).  The third-order moments pick the
    branch: the reference's c21, c30 rotated by θ₀ (`_third_order_complex`: factors e^(iθ₀), e^(3iθ₀)) are
    compared with this view's; their correlation Re(c21 · conj(c21_ref e^(iθ₀))) + Re(c30 · conj(c30_ref e^(3iθ₀)))
    is negative when the true rotation is θ₀ + π (both factors then flip sign).  When either region is
    centrally symmetric (`is_symmetric` with `tolerance`), the branch cannot be told: θ = θ₀ (modulo π, today's
    half-turn resolution).  Both features need `mu`; returns NaN when either is invalid."""
    if not (features.valid and reference.valid):
        return NAN
    theta = float(wrap_half_pi(features.alpha - reference.alpha))
    if is_symmetric(features.mu, features.a, tolerance) is False and \
            is_symmetric(reference.mu, reference.a, tolerance) is False:
        c21, c30 = _third_order_complex(features.mu)
        r21, r30 = _third_order_complex(reference.mu)
        turn = complex(math.cos(theta), math.sin(theta))
        score = (c21 * (r21 * turn).conjugate()).real + (c30 * (r30 * turn ** 3).conjugate()).real
        if score < 0:
            theta = theta - math.pi if theta > 0 else theta + math.pi
    return reference.alpha + theta


def central_from_raw(raw) -> np.ndarray:
    """Central moments from raw ones (arrays indexed [p, q], p + q ≤ N):
    μ_pq = Σ_(k≤p) Σ_(l≤q) C(p, k) C(q, l) (−x_g)^(p−k) (−y_g)^(q−l) m_kl, x_g = m10/m00, y_g = m01/m00."""
    raw = np.asarray(raw, float)
    n = len(raw) - 1
    xg, yg = raw[1, 0] / raw[0, 0], raw[0, 1] / raw[0, 0]
    mu = np.zeros_like(raw)
    for p in range(n + 1):
        for q in range(n + 1 - p):
            mu[p, q] = sum(comb(p, k) * comb(q, j) * (-xg) ** (p - k) * (-yg) ** (q - j) * raw[k, j]
                           for k in range(p + 1) for j in range(q + 1))
    mu[1, 0] = mu[0, 1] = 0.0
    return mu


def mu_tuple(central) -> tuple[float, ...]:
    """The MU_NAMES entries of a central-moment array."""
    return tuple(float(central[p, q]) for p, q in _MU_ORDERS)


def _mask_central_moments(mask: np.ndarray, x0: int, y0: int, uc: float, vc: float, order: int) -> np.ndarray:
    """μ_pq (pixels) = Σ_(u,v in mask) (u − u_c)^p (v − v_c)^q for p + q ≤ order, as [p, q] (zero above).

    Separable: rows weighted by (v − v_c)^q, then columns by (u − u_c)^p (two matrix products)."""
    h, w = mask.shape
    du = np.vander(np.arange(w) + (x0 - uc), order + 1, increasing=True)   # (w, order+1)
    dv = np.vander(np.arange(h) + (y0 - vc), order + 1, increasing=True)   # (h, order+1)
    mu = ((dv.T @ mask.astype(np.float64)) @ du).T                         # [p, q]
    k = np.arange(order + 1)
    mu[k[:, None] + k[None, :] > order] = 0.0
    mu[1, 0] = mu[0, 1] = 0.0
    return mu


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


def grey(part: np.ndarray) -> np.ndarray:
    """The grey (H×W, contiguous) view of a uint8 grey, H×W×1, BGR or BGRA image."""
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


@dataclass(frozen=True)
class Candidate:
    """One segmented region before the choice (`segment`): its outer contour in the subsampled image, and
    its area (contour area × f², what `find_region` compares), centroid (of the contour), bounding box and
    pixel count (`pixels` ≈ (A + P/2 + 1)·f², Pick's theorem for the contour through boundary pixel centres,
    A its area, P its length: the blob's pixels, which the area misses on small blobs) in full-resolution
    pixels."""

    contour: np.ndarray
    area: float
    centroid: tuple[float, float]
    bbox: tuple[int, int, int, int]
    pixels: float


@dataclass(frozen=True)
class Segmentation:
    """Steps 1–4 of the module docstring without the choice: every external contour, largest first (ties:
    the later one first), the threshold t, the factor f; `reason` says why there is none (uniform image)."""

    candidates: tuple[Candidate, ...]
    threshold: float
    downscale: int
    polarity: str
    reason: str = ""


def segment(image: np.ndarray, *, polarity: str = "dark", threshold: float | None = None,
            downscale: int | None = None, min_contrast: float = 16.0) -> Segmentation:
    """Every candidate region of `image` (uint8, grey or BGR(A)): steps 1–4 of the module docstring, the
    contours sorted by decreasing area; `find_region` chooses among them, a `vservo.vision.targets` tracker too."""
    if polarity not in POLARITIES:
        raise ValueError(f"polarity must be one of {POLARITIES}, got {polarity!r}")
    w = image.shape[1]
    f = max(1, round(w / 160)) if downscale is None else int(downscale)
    if f < 1:
        raise ValueError(f"downscale must be ≥ 1, got {downscale}")
    small = grey(image[::f, ::f])
    lo, hi, _, _ = cv2.minMaxLoc(small)
    if hi - lo < min_contrast:
        return Segmentation((), NAN, f, polarity,
                            f"uniform image: contrast {hi - lo:.0f} < {min_contrast:.0f} grey levels")
    kind = cv2.THRESH_BINARY_INV if polarity == "dark" else cv2.THRESH_BINARY
    if threshold is None:
        t = _otsu_midpoint(small, kind)
    t, binary = cv2.threshold(small, t if threshold is None else threshold, 1, kind)
    binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, _OPEN_KERNEL)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    areas = sorted(((cv2.contourArea(c), i) for i, c in enumerate(contours)), reverse=True)
    candidates = []
    for area, i in areas:
        bx, by, bw, bh = cv2.boundingRect(contours[i])
        m = cv2.moments(contours[i])
        centre = ((m["m10"] / m["m00"], m["m01"] / m["m00"]) if m["m00"] > 0
                  else (bx + (bw - 1) / 2, by + (bh - 1) / 2))
        pixels = (area + cv2.arcLength(contours[i], True) / 2 + 1) * f * f
        candidates.append(Candidate(contours[i], area * f * f, (centre[0] * f, centre[1] * f),
                                    (bx * f, by * f, bw * f, bh * f), pixels))
    return Segmentation(tuple(candidates), t, f, polarity)


def region_of(image: np.ndarray, segmentation: Segmentation, candidate: Candidate) -> Region:
    """Step 5 of the module docstring for one candidate of `segment(image, …)`: its exact full-resolution
    0/1 mask, refused when it touches the image border."""
    f, t, contour = segmentation.downscale, segmentation.threshold, candidate.contour
    kind = cv2.THRESH_BINARY_INV if segmentation.polarity == "dark" else cv2.THRESH_BINARY
    h, w = image.shape[:2]
    sh, sw = (h + f - 1) // f, (w + f - 1) // f  # the subsampled image's shape
    bx, by, bw, bh = cv2.boundingRect(contour)
    # ROI in small pixels with a 2-pixel margin, then its full-resolution extent
    sx0, sy0 = max(bx - 2, 0), max(by - 2, 0)
    sx1, sy1 = min(bx + bw + 2, sw), min(by + bh + 2, sh)
    x0, y0, x1, y1 = sx0 * f, sy0 * f, min(sx1 * f, w), min(sy1 * f, h)
    keep = np.zeros((sy1 - sy0, sx1 - sx0), np.uint8)
    cv2.drawContours(keep, [contour], 0, 1, thickness=cv2.FILLED, offset=(-sx0, -sy0))
    cv2.drawContours(keep, [contour], 0, 1, thickness=5, offset=(-sx0, -sy0))  # dilate by 2 small px
    if f > 1:
        keep = cv2.resize(keep, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)[:y1 - y0, :x1 - x0]
    _, mask = cv2.threshold(grey(image[y0:y1, x0:x1]), t, 1, kind)
    mask = cv2.bitwise_and(mask, keep)
    if ((x0 == 0 and mask[:, 0].any()) or (y0 == 0 and mask[0].any())
            or (x1 == w and mask[:, -1].any()) or (y1 == h and mask[-1].any())):
        return Region(None, threshold=t, reason="target touches the image border (cut off)")
    return Region(mask, x0, y0, t)


def find_region(image: np.ndarray, *, polarity: str = "dark", threshold: float | None = None,
                downscale: int | None = None, min_contrast: float = 16.0, similar_ratio: float = 0.5) -> Region:
    """Segment the target (see the module docstring).  `image` must be uint8, grey or BGR(A).

    downscale: the subsampling factor f (default: round(width/160), at least 1);
    similar_ratio: refuse when the second-largest region has ≥ this fraction of the largest's area."""
    seg = segment(image, polarity=polarity, threshold=threshold, downscale=downscale, min_contrast=min_contrast)
    if seg.reason:
        return Region(None, reason=seg.reason)
    t, areas = seg.threshold, [c.area for c in seg.candidates]
    if not areas or areas[0] <= 0:
        return Region(None, threshold=t, reason=f"no {polarity} target region found (threshold {t:.0f})")
    if len(areas) > 1 and areas[1] >= similar_ratio * areas[0]:
        return Region(None, threshold=t, reason=f"ambiguous target: {len(areas)} regions, the two largest of "
                                                f"similar size ({areas[0]:.0f} and {areas[1]:.0f} px)")
    return region_of(image, seg, seg.candidates[0])


def coverage_weights(grey: np.ndarray, mask: np.ndarray, polarity: str = "dark") -> np.ndarray:
    """Per-pixel target coverage (float32) of the ROI `grey` whose segmented 0/1 `mask` is given:
    1 inside the mask eroded by 2 px, 0 outside it dilated by 2 px, and in that edge band
    w = clip((I − b)/(t − b), 0, 1), t and b the mean levels of the target (the eroded mask) and of
    the background (outside the dilated mask).  An edge pixel that a real sensor (or an
    anti-aliased render) shows partly covered counts by its coverage, so the moments follow the
    edge to a fraction of a pixel; on an aliased two-level image the weights are the mask."""
    inner = cv2.erode(mask, _BAND_KERNEL)
    outer = cv2.dilate(mask, _BAND_KERNEL)
    if not inner.any() or outer.all():
        return mask.astype(np.float32)
    t = cv2.mean(grey, inner)[0]
    b = cv2.mean(grey, 1 - outer)[0]
    if abs(t - b) < 1.0 or (t < b) != (polarity == "dark"):
        return mask.astype(np.float32)
    w = np.clip((grey.astype(np.float32) - b) / (t - b), 0.0, 1.0)
    return np.where(inner > 0, np.float32(1.0), w * outer).astype(np.float32)


def find_corners(region: Region, density: np.ndarray | None = None, *, epsilon: float = 0.02,
                 trim: float = 0.15) -> np.ndarray | None:
    """The 4 corners (pixels, (4, 2)) of the quadrilateral target in `region`, or None when its outline
    is not a convex quadrilateral (module docstring; `epsilon`: approxPolyDP tolerance as a fraction of
    the perimeter; `trim`: the fraction of each side left out at either end for the line fit).

    Each outline point p (a boundary pixel centre of the mask) is moved to where the target's
    coverage (`density`, the ROI's weights; the mask if None) crosses ½ on the way to its
    neighbour q one pixel outward (the axis step nearest the side's outward normal):
    p + t (q − p), t = (w_p − ½)/(w_p − w_q) clipped to [0, 1] (t = ½ on a two-level image: the pixel
    border).  The side's line is fitted to those points."""
    if region.mask is None:
        return None
    contours, _ = cv2.findContours(region.mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    outline = max(contours, key=cv2.contourArea)
    quad = cv2.approxPolyDP(outline, epsilon * cv2.arcLength(outline, True), True)
    if len(quad) != 4 or not cv2.isContourConvex(quad):
        return None
    w = region.mask.astype(np.float32) if density is None else density
    h, wd = w.shape
    pts = outline[:, 0, :]
    n = len(pts)
    index = np.abs(pts[:, None, :] - quad[None, :, 0, :]).sum(axis=2).argmin(axis=0)
    vertices = quad[:, 0, :].astype(float)
    normals = (np.roll(vertices, -1, axis=0) - vertices) @ np.array([[0.0, -1.0], [1.0, 0.0]])
    normals *= np.sign(np.sum(normals * (vertices - vertices.mean(axis=0)), axis=1))[:, None]  # outward
    x_step = np.abs(normals[:, 0]) >= np.abs(normals[:, 1])
    steps = np.where(x_step[:, None], [[1, 0]], [[0, 1]]) * np.sign(np.where(x_step, normals[:, 0], normals[:, 1]))[:, None]
    spans = (np.roll(index, -1) - index) % n
    sides = [(index[i] + np.arange(int(trim * spans[i]), spans[i] - int(trim * spans[i]) + 1)) % n for i in range(4)]
    if min(len(side) for side in sides) < 2:
        return None
    side_of = np.concatenate([np.full(len(side), i) for i, side in enumerate(sides)])
    p = pts[np.concatenate(sides)]
    step = steps[side_of].astype(p.dtype)
    q = p + step
    inside = (q[:, 0] >= 0) & (q[:, 0] < wd) & (q[:, 1] >= 0) & (q[:, 1] < h)
    wp = w[p[:, 1], p[:, 0]]
    wq = np.where(inside, w[np.clip(q[:, 1], 0, h - 1), np.clip(q[:, 0], 0, wd - 1)], 0.0)
    edge = (p + np.clip((wp - 0.5) / np.maximum(wp - wq, 1e-6), 0.0, 1.0)[:, None] * step).astype(np.float32)
    lines = []  # (a, b, c): a x + b y = c, (a, b) the unit normal
    for i in range(4):
        vx, vy, px, py = (float(v) for v in cv2.fitLine(edge[side_of == i], cv2.DIST_L2, 0, 0.01, 0.01).ravel())
        lines.append((-vy, vx, -vy * px + vx * py))
    corners = []
    for (a1, b1, c1), (a2, b2, c2) in zip(lines[-1:] + lines[:-1], lines):
        det = a1 * b2 - a2 * b1  # sine of the angle between adjacent sides
        if abs(det) < 1e-6:
            return None
        corners.append(((c1 * b2 - c2 * b1) / det, (a1 * c2 - a2 * c1) / det))
    corners = np.array(corners) + (region.x0, region.y0)
    return corners if shoelace(corners) > 0 else corners[::-1].copy()


def shoelace(points) -> float:
    """Σ x_i y_(i+1) − x_(i+1) y_i over the closed polygon (twice its signed area)."""
    x, y = np.asarray(points, float).T
    return float(x @ np.roll(y, -1) - np.roll(x, -1) @ y)


def extract_features(image, intrinsics: CameraIntrinsics, *, polarity: str = "dark",
                     threshold: float | None = None, downscale: int | None = None, min_area: float = 30.0,
                     min_contrast: float = 16.0, similar_ratio: float = 0.5,
                     min_anisotropy: float = 0.02, order: int = 3, corners: bool = False,
                     weights: str = "binary") -> Features:
    """Moment features [x_g, y_g, a, α] of the planar target in `image` (see the module docstring);
    with `order` > 3 also the central moments up to that order, with `corners` the target's corners
    (None in the result when its outline is no quadrilateral; the features stay valid); `weights`
    "binary" (the mask, the paper's) or "coverage" (`coverage_weights`: sub-pixel edges).

    Returns invalid `Features` (NaN, with a reason) for an unusable image: wrong dtype, NaN,
    size not matching the intrinsics, uniform, no/ambiguous/cut/too small (< min_area px)/isotropic
    region.  Raises ValueError only if `image` is not an image array at all.
    With lens distortion in `intrinsics` the frame is undistorted first (cv2.remap)."""
    check_moment_options(order, weights)
    image, reason = prepare_image(image, intrinsics)
    if image is None:
        return Features.invalid(reason)
    region = find_region(image, polarity=polarity, threshold=threshold, downscale=downscale,
                         min_contrast=min_contrast, similar_ratio=similar_ratio)
    return region_features(image, region, intrinsics, polarity=polarity, min_area=min_area,
                           min_anisotropy=min_anisotropy, order=order, corners=corners, weights=weights)


def check_moment_options(order: int, weights: str) -> None:
    """ValueError unless `order` is an integer in 3..MAX_ORDER and `weights` one of WEIGHTS."""
    if not (isinstance(order, int) and 3 <= order <= MAX_ORDER):
        raise ValueError(f"moment order must be an integer in 3..{MAX_ORDER}, got {order!r}")
    if weights not in WEIGHTS:
        raise ValueError(f"moment weights must be one of {WEIGHTS}, got {weights!r}")


def prepare_image(image, intrinsics: CameraIntrinsics) -> tuple[np.ndarray | None, str]:
    """(the uint8 image undistorted by `intrinsics`, "") or (None, reason) when unusable (`check_image`, or a
    size other than the intrinsics'); ValueError if `image` is not an image array."""
    image, reason = check_image(image)
    if image is None:
        return None, reason
    h, w = image.shape[:2]
    if (w, h) != (intrinsics.width, intrinsics.height):
        return None, f"image is {w}×{h} but the intrinsics are for {intrinsics.width}×{intrinsics.height}"
    return intrinsics.undistort_image(image), ""


def region_features(image: np.ndarray, region: Region, intrinsics: CameraIntrinsics, *, polarity: str = "dark",
                    min_area: float = 30.0, min_anisotropy: float = 0.02, order: int = 3, corners: bool = False,
                    weights: str = "binary") -> Features:
    """The features of a segmented `region` of the `prepare_image`d `image` (`extract_features`' options);
    invalid with the region's reason when it has no mask."""
    if region.mask is None:
        return Features.invalid(region.reason, threshold=region.threshold)
    density = region.mask
    if weights == "coverage":
        mh, mw = region.mask.shape
        roi = grey(image[region.y0:region.y0 + mh, region.x0:region.x0 + mw])
        density = coverage_weights(roi, region.mask, polarity)
    m = cv2.moments(density)
    m00 = m["m00"]
    uc, vc = m["m10"] / m00 + region.x0, m["m01"] / m00 + region.y0
    bx, by, bw, bh = cv2.boundingRect(region.mask)
    bbox = (region.x0 + bx, region.y0 + by, bw, bh)
    extras = {"m00": m00, "centroid_px": (uc, vc), "bbox": bbox, "threshold": region.threshold}
    if m00 < min_area:
        return Features.invalid(f"target too small: {m00:.0f} px < {min_area:.0f} px", **extras)
    fx, fy = intrinsics.fx, intrinsics.fy
    if order > 3:
        k = np.arange(order + 1)
        scale = fx ** (k[:, None] + 1) * fy ** (k[None, :] + 1)
        extras["central"] = _mask_central_moments(density, region.x0, region.y0, uc, vc, order) / scale
    if corners:
        px = find_corners(region, density if weights == "coverage" else None)
        extras["corners"] = None if px is None else (px - (intrinsics.cx, intrinsics.cy)) / (fx, fy)
    mu = tuple(m[name] / (fx ** (p + 1) * fy ** (q + 1)) for name, (p, q) in zip(MU_NAMES, _MU_ORDERS))
    return features_from_central((uc - intrinsics.cx) / fx, (vc - intrinsics.cy) / fy, m00 / (fx * fy), mu,
                                 min_anisotropy=min_anisotropy, **extras)
