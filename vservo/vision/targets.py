"""Targets: what the front end looks for in each frame, acquired once, then tracked.

A target is named by a spec (`parse_target`):
- `region[:dark|light]` (default `region:dark`): one segmented region (`vservo.vision.features`), `RegionTarget`;
- `dots:N[:dark|light]`: N blobs, their polygon's moments and the N points, `DotsTarget`;
- `apriltag:FAMILY[:ID]`, `aruco:DICT[:ID]`: a fiducial tag (`vservo.vision.markers`, imported on first use), `TagTarget`.

Every target has `measure(image, intrinsics, order=, corners=, weights=) -> Features` (invalid with a reason
when it is not found: a lost frame) and `reset()` (the next frame acquires again).

Acquisition (the first frame, or after `reset`): from `roi` (X, Y, W, H pixels of that frame: the candidate
regions whose centroid lies inside, the largest), else by matching `reference` (the desired Features: the
candidate minimizing |Δc|/√A_ref + |ln(A/A_ref)| + |ln(E/E_ref)| + |Δα|/(π/2), c the centroid, A the area,
E = λ₁/λ₂ the elongation and Δα the axis difference modulo π), else the only candidate (`find_region`'s rule:
the largest, refused when the runner-up is of similar size).

Tracking, after ViSP's vpDot2: the next frame's region is searched in a window centred on the previous
centroid, `window` (default 5, vpDot2's) times the previous bounding box's width and height; a candidate is
accepted when its centroid lies in the window and its area and bounding-box width and height are within
[p, 1/p] of the previous ones (p = `size_precision`, default 0.5); the nearest accepted one is taken.  None
found: a lost frame; the track keeps its last position, so the target is found again when it comes back.
Candidates are those of `vservo.vision.features.segment` (the whole frame's threshold), and the chosen one's mask
and moments are computed exactly as `extract_features` does: on an image holding only the target, the
Features are equal to `extract_features`'.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.vision.features import (
    POLARITIES,
    Candidate,
    Features,
    Region,
    central_from_raw,
    check_image,
    check_moment_options,
    features_from_central,
    find_region,
    grey,
    mu_tuple,
    prepare_image,
    region_features,
    region_of,
    segment,
    wrap_half_pi,
)

TARGET_KINDS = ("region", "dots", "apriltag", "aruco")
DEFAULT_SPEC = "region:dark"
MAX_DOTS = 32
DOT_SPAN = 6  # subsampled pixels across a tracked dot's smaller side, at least (`DotsTarget`)
NAN = float("nan")


class Target(Protocol):
    """The front end's view of what it looks for (module docstring)."""

    spec: str

    def reset(self) -> None: ...

    def measure(self, image, intrinsics: CameraIntrinsics, *, order: int = 3, corners: bool = False,
                weights: str = "binary") -> Features: ...


def parse_roi(text) -> tuple[int, int, int, int]:
    """X,Y,W,H (a string "X,Y,W,H" or 4 numbers), pixels: integers, X, Y ≥ 0, W, H ≥ 1; ValueError otherwise."""
    parts = text.split(",") if isinstance(text, str) else list(text)
    if len(parts) != 4:
        raise ValueError(f"ROI {text!r}: give X,Y,W,H (4 integers, pixels)")
    try:
        values = [float(p) for p in parts]
    except (TypeError, ValueError):
        raise ValueError(f"ROI {text!r}: X,Y,W,H must be integers (pixels)") from None
    if not all(math.isfinite(v) and v == int(v) for v in values):
        raise ValueError(f"ROI {text!r}: X,Y,W,H must be integers (pixels)")
    x, y, w, h = (int(v) for v in values)
    if x < 0 or y < 0:
        raise ValueError(f"ROI {text!r}: X and Y must be ≥ 0 (the top-left pixel)")
    if w < 1 or h < 1:
        raise ValueError(f"ROI {text!r}: W and H must be ≥ 1 pixel")
    return x, y, w, h


def check_roi(roi, width: int, height: int) -> None:
    """ValueError unless the ROI (X, Y, W, H) lies inside a width×height image."""
    x, y, w, h = roi
    if x + w > width or y + h > height:
        raise ValueError(f"ROI {x},{y},{w},{h} is not inside the {width}×{height} image "
                         f"(it reaches x = {x + w}, y = {y + h})")


def _in_roi(point, roi) -> bool:
    x, y, w, h = roi
    return x <= point[0] < x + w and y <= point[1] < y + h


def _check_tag_size(tag_size) -> float | None:
    if tag_size is None:
        return None
    if isinstance(tag_size, bool) or not isinstance(tag_size, (int, float, np.number)) \
            or not (math.isfinite(tag_size) and tag_size > 0):
        raise ValueError(f"tag size must be a positive number of metres (the black square's side), got {tag_size!r}")
    if tag_size > 10:
        raise ValueError(f"tag size {tag_size} m: give the black square's side in metres (e.g. 0.05)")
    return float(tag_size)


def _shape(contour) -> tuple[float, float]:
    """(α, elongation λ₁/λ₂) of a contour from its second-order moments (elongation ≥ 1)."""
    import cv2
    m = cv2.moments(contour)
    if m["m00"] <= 0:
        return 0.0, 1.0
    mu20, mu11, mu02 = m["mu20"], m["mu11"], m["mu02"]
    spread = math.hypot(mu20 - mu02, 2.0 * mu11)
    lam1, lam2 = (mu20 + mu02 + spread) / 2, (mu20 + mu02 - spread) / 2
    return 0.5 * math.atan2(2.0 * mu11, mu20 - mu02), lam1 / max(lam2, 1e-12 * lam1, 1e-300)


@dataclass
class _Track:
    """A tracked region as segmented (`Candidate`) in the last frame it was seen: its centroid, pixel count
    and bounding box (x, y, w, h)."""

    centroid: tuple[float, float]
    area: float
    bbox: tuple[int, int, int, int]

    @classmethod
    def of(cls, c: Candidate) -> _Track:
        return cls(c.centroid, c.pixels, c.bbox)


def _follow(track: _Track, candidates, window: float, size_precision: float,
            taken: frozenset = frozenset()) -> int | None:
    """The index of the candidate that continues `track` (module docstring), None when none qualifies."""
    (u, v), (_, _, bw, bh) = track.centroid, track.bbox
    half_w, half_h = window * max(bw, 1) / 2, window * max(bh, 1) / 2
    p = size_precision
    best, best_d = None, math.inf
    for i, c in enumerate(candidates):
        if i in taken:
            continue
        du, dv = c.centroid[0] - u, c.centroid[1] - v
        if abs(du) > half_w or abs(dv) > half_h:
            continue
        if not all(p * old <= new <= old / p for old, new in ((track.area, c.pixels), (bw, c.bbox[2]),
                                                                (bh, c.bbox[3]))):
            continue
        d = math.hypot(du, dv)
        if d < best_d:
            best, best_d = i, d
    return best


def local_threshold(image: np.ndarray, region: Region) -> float | None:
    """The grey level halfway between a segmented region and its surround, as vpDot2 follows its dot's grey
    level: (inside + outside)/2, inside the median grey of the region's mask eroded by 1 px (the mask when
    that is empty), outside the median of its ROI's pixels beyond the mask dilated by 2 px; None when the
    ROI has no such pixels."""
    import cv2
    h, w = region.mask.shape
    g = grey(image[region.y0:region.y0 + h, region.x0:region.x0 + w])
    core = cv2.erode(region.mask, np.ones((3, 3), np.uint8))
    inside = g[(core if core.any() else region.mask) > 0]
    outside = g[cv2.dilate(region.mask, np.ones((5, 5), np.uint8)) == 0]
    if not len(outside):
        return None
    return 0.5 * (float(np.median(inside)) + float(np.median(outside)))


THRESHOLDS = ("global", "local")


class _Segmented:
    """What region and dots targets share: polarity, acquisition options, the tracking rule, the threshold:
    "global" (every frame's own, `segment`'s Otsu midpoint) or "local" (after acquisition, the mean of the
    tracked regions' `local_threshold`s in the previous frame where they were found)."""

    def __init__(self, polarity: str, roi, reference: Features | None, window: float, size_precision: float,
                 downscale: int | None, threshold: str):
        if threshold not in THRESHOLDS:
            raise ValueError(f"threshold must be one of {THRESHOLDS}, got {threshold!r}")
        self.threshold = threshold
        self._level: float | None = None
        self._auto_downscale: int | None = None  # a factor chosen from the track (dots), None: segment's
        if polarity not in POLARITIES:
            raise ValueError(f"target polarity must be one of {POLARITIES}, got {polarity!r}")
        if not (math.isfinite(window) and window >= 1):
            raise ValueError(f"tracking window must be ≥ 1 (times the target's size), got {window}")
        if not (0 < size_precision <= 1):
            raise ValueError(f"size precision must be in (0, 1], got {size_precision}")
        self.polarity = polarity
        self.roi = None if roi is None else parse_roi(roi)
        self.reference = reference
        self.window, self.size_precision, self.downscale = float(window), float(size_precision), downscale

    def _frame(self, image, intrinsics: CameraIntrinsics, order: int, weights: str):
        """(image, segmentation, candidates of positive area, "") or (…, reason) when the frame is unusable."""
        check_moment_options(order, weights)
        image, reason = prepare_image(image, intrinsics)
        if image is None:
            return None, None, (), reason
        if self.roi is not None:
            check_roi(self.roi, intrinsics.width, intrinsics.height)
        seg = segment(image, polarity=self.polarity,
                      downscale=self.downscale if self.downscale is not None else self._auto_downscale,
                      threshold=self._level if self.threshold == "local" else None)
        return image, seg, tuple(c for c in seg.candidates if c.area > 0), seg.reason

    def _follow_level(self, image: np.ndarray, regions) -> None:
        """With the local threshold, the next frame's from the regions found in this one."""
        if self.threshold == "local":
            levels = [t for t in (local_threshold(image, r) for r in regions) if t is not None]
            if levels:
                self._level = float(np.mean(levels))

    def _lost(self, track: _Track, what: str = "target") -> str:
        u, v = track.centroid
        return f"{what} lost: no {self.polarity} region like it near its last position ({u:.0f}, {v:.0f}) px"


class RegionTarget(_Segmented):
    """`region[:dark|light]`: one segmented region, acquired then tracked (module docstring)."""

    def __init__(self, polarity: str = "dark", *, roi=None, reference: Features | None = None, window: float = 5.0,
                 size_precision: float = 0.5, downscale: int | None = None, min_area: float = 30.0,
                 min_anisotropy: float = 0.02, similar_ratio: float = 0.5, threshold: str = "global"):
        super().__init__(polarity, roi, reference, window, size_precision, downscale, threshold)
        self.spec = f"region:{polarity}"
        self.min_area, self.min_anisotropy, self.similar_ratio = min_area, min_anisotropy, similar_ratio
        self._track: _Track | None = None

    def reset(self) -> None:
        self._track, self._level = None, None

    @property
    def track(self) -> _Track | None:
        """The current track (None before acquisition)."""
        return self._track

    def _acquire(self, image, seg, candidates, intrinsics) -> tuple[Candidate | None, str]:
        if self.roi is not None:
            inside = [c for c in candidates if _in_roi(c.centroid, self.roi)]
            if not inside:
                x, y, w, h = self.roi
                return None, f"no {self.polarity} region in the ROI {x},{y},{w},{h}"
            return inside[0], ""  # candidates are sorted largest first
        if self.reference is not None and self.reference.valid:
            if not candidates:
                return None, f"no {self.polarity} target region found (threshold {seg.threshold:.0f})"
            return min(candidates, key=lambda c: self._mismatch(c, intrinsics)), ""
        region = find_region(image, polarity=self.polarity, downscale=self.downscale,
                             similar_ratio=self.similar_ratio)
        if region.mask is None:
            return None, region.reason
        return candidates[0], ""

    def _mismatch(self, c: Candidate, intrinsics: CameraIntrinsics) -> float:
        ref = self.reference
        u, v = ref.xg * intrinsics.fx + intrinsics.cx, ref.yg * intrinsics.fy + intrinsics.cy
        area = ref.a * intrinsics.fx * intrinsics.fy
        alpha, elongation = _shape(c.contour)
        cost = math.hypot(c.centroid[0] - u, c.centroid[1] - v) / math.sqrt(area) + abs(math.log(c.area / area))
        if ref.mu is not None:
            mu20, mu11, mu02 = ref.mu[:3]
            spread = math.hypot(mu20 - mu02, 2.0 * mu11)
            ref_elongation = (mu20 + mu02 + spread) / max(mu20 + mu02 - spread, 1e-12 * (mu20 + mu02))
            cost += abs(math.log(elongation / ref_elongation))
        if math.isfinite(ref.alpha):
            cost += abs(float(wrap_half_pi(alpha - ref.alpha))) / (math.pi / 2)
        return cost

    def measure(self, image, intrinsics: CameraIntrinsics, *, order: int = 3, corners: bool = False,
                weights: str = "binary") -> Features:
        """The tracked region's Features in this frame (module docstring); invalid with a reason when lost."""
        image, seg, candidates, reason = self._frame(image, intrinsics, order, weights)
        if reason:
            return Features.invalid(reason, threshold=NAN if seg is None else seg.threshold)
        if self._track is None:
            chosen, reason = self._acquire(image, seg, candidates, intrinsics)
        else:
            i = _follow(self._track, candidates, self.window, self.size_precision)
            chosen, reason = (None, self._lost(self._track)) if i is None else (candidates[i], "")
        if chosen is None:
            return Features.invalid(reason, threshold=seg.threshold)
        region = region_of(image, seg, chosen)
        f = region_features(image, region, intrinsics, polarity=self.polarity, min_area=self.min_area,
                            min_anisotropy=self.min_anisotropy, order=order, corners=corners, weights=weights)
        if region.mask is not None:
            self._track = _Track.of(chosen)
            self._follow_level(image, [region])
        return f


def _order_around(points: np.ndarray) -> np.ndarray:
    """The indices of `points` (N, 2, pixels) by increasing angle about their mean (clockwise on the screen,
    y down: a positive shoelace sum), starting from the point nearest the top-left (smallest u + v)."""
    d = points - points.mean(axis=0)
    order = np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind="stable")
    start = int(np.argmin(points[order] @ [1.0, 1.0]))
    return np.roll(order, -start)


def polygon_features(points_px, intrinsics: CameraIntrinsics, order: int = 3, **extras) -> Features:
    """Features of the polygon through `points_px` (N ≥ 3, pixels, in order): its exact moments in normalized
    coordinates (Green's theorem, `vservo.vision.synthetic.polygon_moments`), central ones up to `order` when > 3."""
    from vservo.vision.synthetic import polygon_moments
    px = np.asarray(points_px, float)
    xy = (px - (intrinsics.cx, intrinsics.cy)) / (intrinsics.fx, intrinsics.fy)
    moments = polygon_moments(xy, max(order, 3))
    n = max(order, 3)
    raw = np.zeros((n + 1, n + 1))
    for key, value in moments.items():
        raw[int(key[1]), int(key[2])] = value
    if not raw[0, 0] > 0:
        return Features.invalid("degenerate polygon (zero area)", **extras)
    central = central_from_raw(raw)
    xg, yg = raw[1, 0] / raw[0, 0], raw[0, 1] / raw[0, 0]
    m00 = raw[0, 0] * intrinsics.fx * intrinsics.fy
    centroid = (xg * intrinsics.fx + intrinsics.cx, yg * intrinsics.fy + intrinsics.cy)
    if order > 3:
        extras["central"] = central
    return features_from_central(xg, yg, raw[0, 0], mu_tuple(central), m00=m00, centroid_px=centroid, **extras)


class DotsTarget(_Segmented):
    """`dots:N[:dark|light]`: N blobs, each tracked (module docstring); Features: the moments of their polygon
    (in the acquisition's order: clockwise on the screen from the top-left dot, kept by tracking), `corners` the
    N dot centroids (normalized), `corners_px` (pixels).  A regular polygon of dots (the classic square) has
    isotropic second-order moments, so its α is ill-defined: `min_anisotropy` defaults to 0 (always valid) and
    such a target is meant for the points feature set.

    Acquisition considers the candidates no more elongated than `max_elongation` (λ₁/λ₂ of their contour's
    second-order moments, default 6: an axis ratio of 2.4, a disc seen 65° from its normal; lines and edges
    are left out), compared by their pixel counts, and takes N of them (inside `roi` when given): the
    nearest, one by one, to `reference`'s
    `corners_px` when it has N of them, else the N most alike in size (`_similar`), refused when fewer than N
    are found or when more than N fit.  Without a `downscale`, the subsampling factor of the frames after
    acquisition is the default one (`vservo.vision.features.segment`) reduced until the smallest dot spans at least
    DOT_SPAN subsampled pixels across (small dots vanish in the 3×3 opening otherwise).  The threshold is
    "local" by default (`_Segmented`): the dots' grey level and that of the plate around them."""

    def __init__(self, count: int, polarity: str = "dark", *, roi=None, reference: Features | None = None,
                 window: float = 5.0, size_precision: float = 0.5, downscale: int | None = None,
                 min_anisotropy: float = 0.0, similar_ratio: float = 0.5, max_elongation: float = 6.0,
                 threshold: str = "local"):
        super().__init__(polarity, roi, reference, window, size_precision, downscale, threshold)
        if not max_elongation >= 1:
            raise ValueError(f"max_elongation must be ≥ 1 (λ₁/λ₂ of a dot), got {max_elongation}")
        self.max_elongation = float(max_elongation)
        if isinstance(count, bool) or not isinstance(count, int) or not 3 <= count <= MAX_DOTS:
            raise ValueError(f"dots:N needs 3 ≤ N ≤ {MAX_DOTS} dots (a polygon), got {count!r}")
        self.count = count
        self.spec = f"dots:{count}:{polarity}"
        self.min_anisotropy, self.similar_ratio = min_anisotropy, similar_ratio
        self._tracks: list[_Track] | None = None

    def reset(self) -> None:
        self._tracks, self._level, self._auto_downscale = None, None, None

    def _acquire(self, candidates) -> tuple[list[int] | None, str]:
        n = self.count
        pool = list(range(len(candidates)))
        if self.roi is not None:
            pool = [i for i in pool if _in_roi(candidates[i].centroid, self.roi)]
        ref = self.reference
        if ref is not None and ref.corners_px is not None and len(ref.corners_px) == n:
            chosen: list[int] = []
            for point in np.asarray(ref.corners_px, float):
                left = [i for i in pool if i not in chosen]
                if not left:
                    break
                chosen.append(min(left, key=lambda i: math.dist(candidates[i].centroid, point)))
        elif len(pool) >= n:
            chosen = self._similar(candidates, pool)
            if isinstance(chosen, str):
                return None, chosen
        else:
            chosen = pool
        if len(chosen) < n:
            where = " in the ROI" if self.roi is not None else ""
            return None, f"found {len(chosen)} {self.polarity} dots{where}, need {n}"
        centres = np.array([candidates[i].centroid for i in chosen])
        return [chosen[k] for k in _order_around(centres)], ""

    def _similar(self, candidates, pool: list[int]) -> list[int] | str:
        """The N candidates of `pool` (sorted by decreasing area) most alike in size: the run of N consecutive
        ones with the smallest area ratio largest/smallest, refused (a reason) when that ratio exceeds
        1/similar_ratio or when a neighbour of the run would fit in it as well (ambiguous)."""
        n, areas, limit = self.count, [candidates[i].pixels for i in pool], 1.0 / self.similar_ratio
        s = min(range(len(pool) - n + 1), key=lambda k: areas[k] / areas[k + n - 1])
        if areas[s] / areas[s + n - 1] > limit:
            return f"no {n} {self.polarity} dots of similar size among {len(pool)} regions"
        if (s > 0 and areas[s - 1] / areas[s + n - 1] <= limit) or \
                (s + n < len(pool) and areas[s] / areas[s + n] <= limit):
            return (f"ambiguous dots: more than {n} {self.polarity} regions of similar size "
                    f"({len(pool)} regions): give a ROI")
        return pool[s:s + n]

    def measure(self, image, intrinsics: CameraIntrinsics, *, order: int = 3, corners: bool = False,
                weights: str = "binary") -> Features:
        """The dots' polygon Features in this frame; invalid with a reason when a dot is lost."""
        image, seg, candidates, reason = self._frame(image, intrinsics, order, weights)
        if reason:
            return Features.invalid(reason, threshold=NAN if seg is None else seg.threshold)
        if self._tracks is None:
            candidates = sorted((c for c in candidates if _shape(c.contour)[1] <= self.max_elongation),
                                key=lambda c: -c.pixels)
            chosen, reason = self._acquire(candidates)
        else:
            chosen, taken = [], set()
            for k, track in enumerate(self._tracks):
                i = _follow(track, candidates, self.window, self.size_precision, frozenset(taken))
                if i is None:
                    chosen, reason = None, self._lost(track, f"dot {k + 1} of {self.count}")
                    break
                chosen.append(i)
                taken.add(i)
        if chosen is None:
            return Features.invalid(reason, threshold=seg.threshold)
        dots, regions = [], []
        for k, i in enumerate(chosen):
            regions.append(region_of(image, seg, candidates[i]))
            f = region_features(image, regions[-1], intrinsics, polarity=self.polarity, min_area=1.0,
                                min_anisotropy=0.0, weights=weights)
            if f.bbox is None or not math.isfinite(f.m00):
                return Features.invalid(f"dot {k + 1} of {self.count}: {f.reason}", threshold=seg.threshold)
            dots.append(f)
        self._tracks = [_Track.of(candidates[i]) for i in chosen]
        self._follow_level(image, regions)
        if self.downscale is None:  # the smallest dot spans ≥ DOT_SPAN subsampled pixels across
            side = min(min(f.bbox[2], f.bbox[3]) for f in dots)
            self._auto_downscale = max(1, min(max(1, round(image.shape[1] / 160)), side // DOT_SPAN))
        points = np.array([f.centroid_px for f in dots])
        x0, y0 = (min(f.bbox[j] for f in dots) for j in (0, 1))
        x1, y1 = (max(f.bbox[j] + f.bbox[j + 2] for f in dots) for j in (0, 1))
        normalized = (points - (intrinsics.cx, intrinsics.cy)) / (intrinsics.fx, intrinsics.fy)
        return polygon_features(points, intrinsics, order, bbox=(x0, y0, x1 - x0, y1 - y0), threshold=seg.threshold,
                                corners=normalized if corners else None, corners_px=points,
                                min_anisotropy=self.min_anisotropy)


class TagTarget:
    """`apriltag:FAMILY[:ID]` / `aruco:DICT[:ID]`: a fiducial tag (`vservo.vision.markers.detect_tags`, imported on
    first use).  Without an ID the tag is acquired as the only one in view (inside `roi` when given; that of
    `reference.tag_id` when the reference has one), then followed by its id.  Features: those of its
    quadrilateral (`vservo.vision.markers.tag_features`) with `tag_id`, `T_camera_target` (with `tag_size`) and
    `corners_px`."""

    def __init__(self, kind: str, family: str, tag_id: int | None = None, *, tag_size: float | None = None,
                 roi=None, reference: Features | None = None):
        if kind not in ("apriltag", "aruco"):
            raise ValueError(f"tag kind must be apriltag or aruco, got {kind!r}")
        self.kind, self.family, self.tag_id = kind, family, tag_id
        self.tag_size = _check_tag_size(tag_size)
        self.roi = None if roi is None else parse_roi(roi)
        self.reference = reference
        self.spec = f"{kind}:{family}" + ("" if tag_id is None else f":{tag_id}")
        self._locked: int | None = tag_id

    def reset(self) -> None:
        self._locked = self.tag_id

    def detect(self, image, intrinsics: CameraIntrinsics | None = None) -> list:
        """Every tag of this family in view (`vservo.vision.markers.detect_tags`), as `vservo.vision.markers.Tag`s."""
        from vservo.vision import markers
        return markers.detect_tags(image, self.kind, self.family, intrinsics=intrinsics, tag_size=self.tag_size)

    def measure(self, image, intrinsics: CameraIntrinsics, *, order: int = 3, corners: bool = False,
                weights: str = "binary") -> Features:
        """The tag's Features in this frame; invalid with a reason when it is not in view."""
        from vservo.vision import markers
        check_moment_options(order, weights)
        if self.roi is not None:
            check_roi(self.roi, intrinsics.width, intrinsics.height)
        checked, reason = check_image(image)
        if checked is None:
            return Features.invalid(reason)
        h, w = checked.shape[:2]
        if (w, h) != (intrinsics.width, intrinsics.height):
            return Features.invalid(f"image is {w}×{h} but the intrinsics are for "
                                    f"{intrinsics.width}×{intrinsics.height}")
        tags = self.detect(checked, intrinsics)
        if self._locked is None:
            pool = tags if self.roi is None else [t for t in tags
                                                  if _in_roi(np.asarray(t.corners_px).mean(axis=0), self.roi)]
            ref_id = None if self.reference is None else self.reference.tag_id
            if ref_id is not None:
                pool = [t for t in pool if t.id == ref_id]
            if not pool:
                where = " in the ROI" if self.roi is not None else ""
                return Features.invalid(f"no {self.spec} tag in view{where}")
            if len(pool) > 1:
                ids = ", ".join(str(t.id) for t in pool)
                return Features.invalid(f"{len(pool)} {self.spec} tags in view (ids {ids}): name one "
                                        f"({self.spec}:ID) or give a ROI")
            self._locked = pool[0].id
        tag = next((t for t in tags if t.id == self._locked), None)
        if tag is None:
            seen = ", ".join(str(t.id) for t in tags) or "none"
            return Features.invalid(f"tag {self._locked} ({self.kind}:{self.family}) not in view (seen: {seen})")
        f = markers.tag_features(tag, intrinsics, order=order, corners=corners)
        return replace(f, tag_id=tag.id, T_camera_target=tag.T_camera_tag,
                       corners_px=np.asarray(tag.corners_px, float))


def _tag_family(kind: str, family: str, spec: str) -> str:
    """The family as `vservo.vision.markers` spells it (APRILTAG_FAMILIES / ARUCO_FAMILIES, matched regardless of case)."""
    from vservo.vision import markers
    names = markers.APRILTAG_FAMILIES if kind == "apriltag" else markers.ARUCO_FAMILIES
    for name in names:
        if name.lower() == family.lower():
            return name
    if kind == "aruco" and family.lower().startswith("apriltag"):
        raise ValueError(f"target {spec!r}: AprilTag dictionaries are named apriltag:FAMILY (e.g. apriltag:36h11)")
    what = "family" if kind == "apriltag" else "dictionary"
    raise ValueError(f"target {spec!r}: unknown {kind} {what} {family!r} (one of {', '.join(sorted(names))})")


def _tag_id(kind: str, family: str, text: str, spec: str) -> int:
    """The ID of a tag spec: an integer within the dictionary's ids."""
    from vservo.vision import markers
    if not text.isdigit():
        raise ValueError(f"target {spec!r}: the tag ID must be a non-negative integer, got {text!r}")
    size = markers.dictionary(kind, family).bytesList.shape[0]
    if int(text) >= size:
        raise ValueError(f"target {spec!r}: the {kind}:{family} dictionary has ids 0–{size - 1}, got {text}")
    return int(text)


def parse_target(spec: str, *, polarity: str | None = None, roi=None, tag_size: float | None = None,
                 reference: Features | None = None) -> Target:
    """The target named by `spec` (module docstring); ValueError naming the problem.

    `polarity`: that of a region/dots spec that names none (a spec's own must agree); `roi` (X,Y,W,H) acquires
    in that part of the first frame; `tag_size` (metres, tags only) gives the tags' poses; `reference` (the
    desired Features) acquires by matching."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"target spec must be one of {', '.join(TARGET_KINDS)} (e.g. {DEFAULT_SPEC}), got {spec!r}")
    parts = spec.strip().split(":")
    kind = parts[0].lower()
    if kind not in TARGET_KINDS:
        raise ValueError(f"target {spec!r}: unknown kind {parts[0]!r} (one of {', '.join(TARGET_KINDS)})")
    if polarity is not None and polarity not in POLARITIES:
        raise ValueError(f"polarity must be one of {POLARITIES}, got {polarity!r}")
    if kind in ("region", "dots"):
        if tag_size is not None:
            raise ValueError(f"target {spec!r}: a tag size applies to apriltag/aruco targets only")
        args = parts[1:]
        count = None
        if kind == "dots":
            if not args or not args[0].isdigit():
                raise ValueError(f"target {spec!r}: give the number of dots, dots:N[:dark|light] (e.g. dots:4)")
            count = int(args.pop(0))
        if len(args) > 1 or (args and args[0].lower() not in POLARITIES):
            form = "region[:dark|light]" if kind == "region" else "dots:N[:dark|light]"
            raise ValueError(f"target {spec!r}: expected {form}")
        own = args[0].lower() if args else None
        if own is not None and polarity is not None and own != polarity:
            raise ValueError(f"target {spec!r} is {own} but the polarity given is {polarity}")
        pol = own or polarity or "dark"
        if kind == "region":
            return RegionTarget(pol, roi=roi, reference=reference)
        return DotsTarget(count, pol, roi=roi, reference=reference)
    if polarity is not None:
        raise ValueError(f"target {spec!r}: a polarity (--dark/--light) applies to region/dots targets only")
    if len(parts) not in (2, 3) or not parts[1]:
        example = "apriltag:36h11[:ID]" if kind == "apriltag" else "aruco:4X4_50[:ID]"
        raise ValueError(f"target {spec!r}: expected {kind}:{'FAMILY' if kind == 'apriltag' else 'DICT'}[:ID] "
                         f"(e.g. {example})")
    family = _tag_family(kind, parts[1], spec)
    tag_id = _tag_id(kind, family, parts[2], spec) if len(parts) == 3 else None
    return TagTarget(kind, family, tag_id, tag_size=tag_size, roi=roi, reference=reference)
