"""Annotated run video: each camera frame with what the servo saw and wanted, written with cv2.VideoWriter.

Per frame (`RunVideo.add(image, record)`, `record` a `vservo.loop.pipeline.IterationRecord` or
anything with `index`, `features`, `error`, `valid`, `reason`):

- the current target contour (green; the outline of the pixels the moments came from: those
  within the features' bounding box on the target's side of their threshold) and the desired
  contour (magenta: from the desired image if given, else the desired features' equivalent
  ellipse, semi-axes 2·sqrt(λ) of the moment covariance);
- the centroid path so far (yellow), the desired centroid (magenta cross);
- the major axis through the centroid: direction (cos α, sin α) in normalized coordinates,
  half-length the equivalent ellipse's semi-major axis 2·sqrt(λ_max), λ_max the larger
  eigenvalue of [[μ20, μ11], [μ11, μ02]]/a;
- text: the trial (run) number, the iteration, the feature errors e = s − s* as Δx_g·f_x, Δy_g·f_y (px), Δa/a* (%),
  Δα (°), and VALID or LOST with the reason.
The trial number starts at `trial` (1 unless told, e.g. a recorded sequence's own) and goes up by
one with each new run: at `begin_trial()`, or by itself when a record's iteration index is not
above the previous record's (every run counts its iterations from 0); a new run also starts a
new centroid path.  With `trials` (the number of runs) it reads "trial n/N".
Drawing is in pixels of the undistorted image (what the features are computed on), so a
camera with lens distortion is shown undistorted.

With `third_person` (a callable returning a BGR image, e.g. `SimScene.third_person_view`)
that view is put to the right of the camera frame, scaled to its height.  It is the costly
part (a pybullet render), so it is refreshed only while the time spent on it stays within
`third_person_budget` × the time elapsed since the first frame (the run's own pace), else
the last one is shown again: its cost stays bounded on any machine.

Everything happens in `add`, in the caller's thread (a writer thread was tried: with
pybullet holding the GIL while it renders, it made simulated runs slower, not faster).

Container and codec by suffix: .mp4 → MPEG-4 Part 2 ('mp4v'), .avi → Motion JPEG ('MJPG').
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.vision.features import Features, find_region

logger = logging.getLogger(__name__)

CODECS = {".mp4": "mp4v", ".avi": "MJPG"}
CURRENT, DESIRED, PATH, TEXT, LOST = (0, 220, 0), (255, 0, 255), (0, 220, 255), (255, 255, 255), (0, 0, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _bgr(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(image)


def equivalent_ellipse(f: Features) -> tuple[float, float, float] | None:
    """(semi-major, semi-minor, α) of the region's equivalent ellipse, normalized units; None without moments."""
    if f.mu is None or not f.a > 0:
        return None
    mu20, mu11, mu02 = f.mu[0] / f.a, f.mu[1] / f.a, f.mu[2] / f.a
    root = math.hypot(mu20 - mu02, 2.0 * mu11)
    lam_max, lam_min = 0.5 * (mu20 + mu02 + root), max(0.5 * (mu20 + mu02 - root), 0.0)
    return 2.0 * math.sqrt(lam_max), 2.0 * math.sqrt(lam_min), 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)


class RunVideo:
    """Writes one annotated frame per `add`; `close()` (or the context manager) finishes the file."""

    def __init__(self, path, intrinsics: CameraIntrinsics, desired: Features, *, fps: float = 10.0,
                 desired_image: np.ndarray | None = None, polarity: str = "dark",
                 third_person: Callable[[], np.ndarray] | None = None, third_person_budget: float = 0.03,
                 clock: Callable[[], float] = time.perf_counter, trial: int = 1, trials: int | None = None):
        self.path = Path(path)
        codec = CODECS.get(self.path.suffix.lower())
        if codec is None:
            raise ValueError(f"video {self.path}: use a {' or '.join(CODECS)} file")
        if not (math.isfinite(fps) and 0 < fps <= 1000):
            raise ValueError(f"video {self.path}: fps must be in (0, 1000], got {fps}")
        if not desired.valid:
            raise ValueError(f"video {self.path}: the desired features are not valid ({desired.reason})")
        if isinstance(trial, bool) or not isinstance(trial, int) or trial < 0:
            raise ValueError(f"video {self.path}: trial must be an integer ≥ 0, got {trial!r}")
        if trials is not None and (isinstance(trials, bool) or not isinstance(trials, int) or trials < 1):
            raise ValueError(f"video {self.path}: trials must be an integer ≥ 1, got {trials!r}")
        if not 0 <= third_person_budget <= 1:
            raise ValueError(f"video: third_person_budget must be in [0, 1], got {third_person_budget}")
        self.intrinsics, self.desired, self.polarity = intrinsics, desired, polarity
        self._fourcc, self.fps = cv2.VideoWriter_fourcc(*codec), float(fps)
        self._writer: cv2.VideoWriter | None = None
        self._third_person, self._budget, self._clock = third_person, float(third_person_budget), clock
        self._side: np.ndarray | None = None
        self._side_time = 0.0        # s spent rendering the third-person view
        self._started: float | None = None
        self._path_px: list[tuple[float, float]] = []
        self.trial, self.trials = trial, trials
        self._last_index: int | None = None
        self._desired_contour = self._contour_of_image(desired_image) if desired_image is not None else None
        self.frames = 0
        self.third_person_frames = 0

    # ------------------------------------------------------------------ geometry
    def _px(self, x: float, y: float) -> tuple[float, float]:
        k = self.intrinsics
        return k.fx * x + k.cx, k.fy * y + k.cy

    def _contour_of_image(self, image: np.ndarray):
        image = self.intrinsics.undistort_image(image)
        region = find_region(image, polarity=self.polarity)
        if region.mask is None:
            return None
        contours, _ = cv2.findContours(region.mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE,
                                       offset=(region.x0, region.y0))
        return max(contours, key=cv2.contourArea) if contours else None

    def _contour_of_region(self, image: np.ndarray, f: Features):
        """The outline of the pixels the features came from: within their bounding box (2 px margin),
        those on the target's side of the features' threshold (dark ⇔ value ≤ t, as `find_region`)."""
        if f.bbox is None or not np.isfinite(f.threshold):
            return self._contour_of_image(image)
        x, y, w, h = f.bbox
        x0, y0 = max(x - 2, 0), max(y - 2, 0)
        roi = image[y0:y + h + 2, x0:x + w + 2]
        if roi.ndim == 3:
            roi = cv2.cvtColor(roi, cv2.COLOR_BGR2GRAY if roi.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        kind = cv2.THRESH_BINARY_INV if self.polarity == "dark" else cv2.THRESH_BINARY
        _, mask = cv2.threshold(roi, f.threshold, 1, kind)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
        return max(contours, key=cv2.contourArea) if contours else None

    def _ellipse_points(self, f: Features) -> np.ndarray | None:
        axes = equivalent_ellipse(f)
        if axes is None:
            return None
        A, B, alpha = axes
        t = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
        c, s = math.cos(alpha), math.sin(alpha)
        x = f.xg + A * np.cos(t) * c - B * np.sin(t) * s
        y = f.yg + A * np.cos(t) * s + B * np.sin(t) * c
        k = self.intrinsics
        return np.stack([k.fx * x + k.cx, k.fy * y + k.cy], axis=1)

    # ------------------------------------------------------------------ drawing
    def begin_trial(self, number: int | None = None) -> None:
        """The next frames are a new run: trial `number` (the next one if None), a new centroid path."""
        self.trial = self.trial + 1 if number is None else number
        self._path_px.clear()
        self._last_index = None

    def annotate(self, image: np.ndarray, record) -> np.ndarray:
        """The annotated BGR copy of one camera frame (no side view); a record whose index is not above
        the previous one's begins the next trial (module docstring)."""
        if self._last_index is not None and record.index <= self._last_index:
            self.begin_trial()
        self._last_index = record.index
        undistorted = self.intrinsics.undistort_image(image)
        out = _bgr(undistorted)
        f: Features = record.features
        self._draw_desired(out)
        if f.valid:
            contour = self._contour_of_region(undistorted, f)
            if contour is not None:
                cv2.drawContours(out, [contour], 0, CURRENT, 1, cv2.LINE_AA)
            self._path_px.append(self._px(f.xg, f.yg))
        if len(self._path_px) > 1:
            pts = np.round(np.array(self._path_px) * 16).astype(np.int32)  # 4 fractional bits
            cv2.polylines(out, [pts], False, PATH, 1, cv2.LINE_AA, shift=4)
        if f.valid:
            self._draw_axis(out, f)
        self._draw_text(out, record)
        return out

    def _draw_desired(self, out: np.ndarray) -> None:
        d = self.desired
        if self._desired_contour is not None:
            cv2.drawContours(out, [self._desired_contour], 0, DESIRED, 1, cv2.LINE_AA)
        else:
            pts = self._ellipse_points(d)
            if pts is not None:
                cv2.polylines(out, [np.round(pts * 16).astype(np.int32)], True, DESIRED, 1, cv2.LINE_AA, shift=4)
        u, v = self._px(d.xg, d.yg)
        cv2.drawMarker(out, (int(round(u)), int(round(v))), DESIRED, cv2.MARKER_CROSS, 9, 1)

    def _draw_axis(self, out: np.ndarray, f: Features) -> None:
        axes = equivalent_ellipse(f)
        half = axes[0] if axes is not None else math.sqrt(f.a)
        c, s = math.cos(f.alpha), math.sin(f.alpha)
        ends = [self._px(f.xg - half * c, f.yg - half * s), self._px(f.xg + half * c, f.yg + half * s)]
        p0, p1 = (tuple(int(round(16 * v)) for v in e) for e in ends)
        cv2.line(out, p0, p1, CURRENT, 1, cv2.LINE_AA, shift=4)
        u, v = self._px(f.xg, f.yg)
        cv2.circle(out, (int(round(u)), int(round(v))), 2, CURRENT, -1, cv2.LINE_AA)

    def _draw_text(self, out: np.ndarray, record) -> None:
        e, k = np.asarray(record.error, dtype=float), self.intrinsics
        state = "VALID" if record.valid else f"LOST: {record.reason}"
        trial = f"trial {self.trial}" + (f"/{self.trials}" if self.trials is not None else "")
        lines = [f"{trial}  iter {record.index}  {state}"]
        if np.all(np.isfinite(e)):
            lines.append(f"e_x {e[0] * k.fx:+.1f}  e_y {e[1] * k.fy:+.1f} px")
            lines.append(f"e_a {100 * e[2] / self.desired.a:+.1f}%  e_alpha {math.degrees(e[3]):+.1f} deg")
        scale = max(0.3, out.shape[1] / 800)
        step = int(16 * scale / 0.4)
        width = cv2.getTextSize(max(lines, key=len), _FONT, scale, 1)[0][0] + 8
        band = out[:step * len(lines) + 4, :width]
        band >>= 1                                            # darkened behind the text
        colour = TEXT if record.valid else LOST
        for i, line in enumerate(lines):
            cv2.putText(out, line, (4, step * (i + 1) - 2), _FONT, scale, colour, 1, cv2.LINE_8)

    # ------------------------------------------------------------------ the file
    def _side_view(self, height: int) -> np.ndarray | None:
        if self._third_person is None:
            return None
        now = self._clock()
        if self._started is None:
            self._started = now
        if self._side is None or self._side_time <= self._budget * (now - self._started):
            side = _bgr(self._third_person())
            if side.shape[0] != height:
                side = cv2.resize(side, (round(side.shape[1] * height / side.shape[0]), height),
                                  interpolation=cv2.INTER_LINEAR)
            self._side = side
            self._side_time += self._clock() - now
            self.third_person_frames += 1
        return self._side

    def add(self, image: np.ndarray, record) -> None:
        """Annotate `image` (grey or BGR uint8, the frame the record was computed on) and write it."""
        frame = self.annotate(image, record)
        side = self._side_view(frame.shape[0])
        if side is not None:
            frame = np.hstack([frame, side])
        if self._writer is None:
            h, w = frame.shape[:2]
            self._writer = cv2.VideoWriter(str(self.path), self._fourcc, self.fps, (w, h))
            if not self._writer.isOpened():
                self._writer = None
                raise OSError(f"video {self.path}: OpenCV could not open a writer ({w}×{h}, "
                              f"{self.path.suffix} codec)")
            self._size = (w, h)
        elif (frame.shape[1], frame.shape[0]) != self._size:
            raise ValueError(f"video {self.path}: frame {frame.shape[1]}×{frame.shape[0]} after "
                             f"{self._size[0]}×{self._size[1]} ones (one size per video)")
        self._writer.write(frame)
        self.frames += 1

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            logger.info("video %s: %d frames (%d third-person renders)", self.path, self.frames,
                        self.third_person_frames)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
