"""OpenCV video sources as a `rigmodel.camera.Camera`: a device index, a video file or a stream URL.

`source` is an int or a string of digits (a device index, e.g. "0"), a URL with "://"
(MJPEG over HTTP, RTSP, … opened with FFmpeg: `open_timeout` bounds connecting, `timeout` each
read, so a stream stalled longer than `timeout` ends), or else a video file (or an
image-sequence pattern such as "img_%04d.png", read by OpenCV's CAP_IMAGES).  Through
`open_opencv_camera` (the registry's factory, so `hal.open_camera`), a folder of images or a
printf pattern (or one image file) is a `hal.image_sequence.ImageSequenceCamera` instead (natural
order, every index present, read by the reader given as `read=`).

How frames are delivered (`realtime`, default True for devices and streams, False for files):
- realtime=True — a grabber thread reads the capture continuously and keeps only the newest
  frame; `grab()` returns the newest frame not returned before, waiting up to `timeout` s for
  one.  Frames never queue: a loop that instead calls `VideoCapture.read()` once per iteration
  gets the oldest frame the driver or socket buffered, so when it runs slower than the camera
  it lags further behind every iteration, and a servo acting on ever older images diverges.
  A video file in this mode is read at its own frame rate (CAP_PROP_FPS), as a live camera
  would deliver it; frames the consumer is too slow for are dropped.
- realtime=False (files only) — playback: each `grab()` decodes the next frame of the file, in
  order, none dropped, as fast as the consumer asks (no pacing, no timeout: a file cannot stall).

`Frame.timestamp` is `time.monotonic()` when the frame was read from the capture (in playback,
when `grab()` read it: a file has no capture clock); `Frame.index` counts the frames read from
the source (0, 1, …; gaps are frames dropped).

`CameraLost` (naming the source) when the source cannot be opened, gives no first frame within
`open_timeout`, gives no fresh frame within `timeout`, ends ("video ended after N frames"), or
is closed.  `intrinsics` is a `CameraIntrinsics`, a function (width, height) → CameraIntrinsics
called with the first frame's size (e.g. `functools.partial(intrinsics_arg, args.intrinsics)`),
or None for the 60° field-of-view guess of `rigmodel.calibration_files.intrinsics_arg` (logged);
intrinsics for another image size are a ValueError.  OpenCV's and FFmpeg's own warnings are
silenced (our errors say what failed), unless OPENCV_LOG_LEVEL / OPENCV_FFMPEG_LOGLEVEL are set.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from hal.errors import CameraEnded, CameraLost
from hal.image_sequence import ImageSequenceCamera, is_image_source, open_image_sequence, resolve_intrinsics
from rigmodel.camera import CameraIntrinsics, Frame

logger = logging.getLogger(__name__)

#: FFmpeg's AV_LOG_QUIET; OpenCV reads it when it first uses FFmpeg, so it is set at import.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

#: Pace of a realtime video file whose frame rate OpenCV cannot tell.
FALLBACK_FPS = 30.0

IntrinsicsSpec = CameraIntrinsics | Callable[[int, int], CameraIntrinsics] | None


class OpenCVCamera:
    """A `Camera` over `cv2.VideoCapture(source)`; see the module docstring for the modes and errors."""

    def __init__(self, source, intrinsics: IntrinsicsSpec = None, *, timeout: float = 1.0,
                 realtime: bool | None = None, open_timeout: float = 5.0):
        for name, value in (("timeout", timeout), ("open_timeout", open_timeout)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"camera {source}: {name} must be a positive number of seconds, got {value!r}")
        self.kind, target = _classify(source)
        self.name = f"camera {source}"
        self.timeout, self.open_timeout = float(timeout), float(open_timeout)
        self.realtime = self.kind != "file" if realtime is None else bool(realtime)
        if not self.realtime and self.kind != "file":
            raise ValueError(f"{self.name}: realtime=False (every frame in order) is for video files; "
                             f"a {self.kind} is live")
        if "OPENCV_LOG_LEVEL" not in os.environ:
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        capture = _open(self.name, self.kind, target, self.open_timeout, self.timeout)
        fps, backend = capture.get(cv2.CAP_PROP_FPS), capture.getBackendName()
        if not self.realtime:
            self._reader = _Playback(capture, self.name)
        else:
            period = None
            if self.kind == "file":
                if not (math.isfinite(fps) and fps > 0):
                    logger.warning("%s: frame rate unknown, playing at %g fps", self.name, FALLBACK_FPS)
                    fps = FALLBACK_FPS
                period = 1.0 / fps
            self._reader = _Latest(capture, self.name, self.kind, period, self.timeout)
        self._closed = False
        self._close_lock = threading.Lock()
        self._last_loss = None
        try:
            height, width = self._reader.first_shape(self.open_timeout)[:2]
            self.intrinsics = resolve_intrinsics(intrinsics, width, height, self.name)
            self.intrinsics.check_image_size(width, height, self.name)
        except BaseException:
            self.close()
            raise
        logger.info("%s: opened (%s, backend %s): %d×%d, %.3g fps reported, %s", self.name, self.kind, backend, width,
                    height, fps, "newest frame only" if self.realtime else "every frame in order")

    def grab(self) -> Frame:
        """The newest frame not returned before (realtime) or the next frame (playback); CameraLost if none."""
        try:
            if self._closed:
                raise CameraLost(f"{self.name}: closed")
            image, stamp, index = self._reader.next(self.timeout)
        except CameraLost as exc:
            if str(exc) != self._last_loss:
                self._last_loss = str(exc)
                # the end of a file is how an offline run ends, not a fault
                (logger.info if isinstance(exc, CameraEnded) else logger.warning)("%s", exc)
            raise
        if image.dtype != np.uint8 or not (image.ndim == 2 or image.ndim == 3 and image.shape[2] == 3):
            raise ValueError(f"{self.name}: frames are {image.dtype} of shape {image.shape}, "
                             "expected uint8 grey (H, W) or BGR (H, W, 3)")
        self.intrinsics.check_image_size(image.shape[1], image.shape[0], self.name)
        return Frame(image, stamp, index)

    def close(self) -> None:
        """Stop the grabber (joined) and release the capture; safe from any thread, idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._reader.close()
        logger.info("%s: closed", self.name)

    def __enter__(self) -> OpenCVCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_opencv_camera(source, intrinsics: IntrinsicsSpec = None, timeout: float = 1.0, *,
                       read: Callable[[Path], np.ndarray] | None = None, **kwargs) -> OpenCVCamera | ImageSequenceCamera:
    """The registry's factory: for a folder, an image or a printf pattern (`hal.image_sequence.is_image_source`) an
    `ImageSequenceCamera` whose files `read` decodes; else `OpenCVCamera(source, intrinsics, timeout=…,
    realtime=…, open_timeout=…)` (`read` unused: a video, device or stream is decoded by OpenCV)."""
    if is_image_source(source):
        return open_image_sequence(source, intrinsics, timeout=timeout, read=read, **kwargs)
    return OpenCVCamera(source, intrinsics, timeout=timeout, **kwargs)


def _classify(source) -> tuple[str, int | str]:
    """("device", index) | ("stream", url) | ("file", path) for a source."""
    if isinstance(source, bool) or not isinstance(source, (int, str, os.PathLike)):
        raise ValueError(f"camera {source!r}: expected a device index, a video file or a stream URL")
    if isinstance(source, int) or isinstance(source, str) and source.strip().isdigit():
        return "device", int(source)
    text = os.fspath(source)
    if Path(text).is_dir():
        raise ValueError(f"camera {text}: a folder, not a video: open it as an image sequence "
                         "(hal.open_camera, hal.image_sequence.ImageSequenceCamera)")
    return ("stream", text) if "://" in text else ("file", text)


def _open(name: str, kind: str, target, open_timeout: float, read_timeout: float) -> cv2.VideoCapture:
    if kind == "file" and "%" not in target and not Path(target).is_file():
        raise CameraLost(f"{name}: no such video file")
    try:
        if kind == "stream":
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, round(open_timeout * 1e3),
                      cv2.CAP_PROP_READ_TIMEOUT_MSEC, round(read_timeout * 1e3)]
            capture = cv2.VideoCapture(target, cv2.CAP_FFMPEG, params)
        else:
            capture = cv2.VideoCapture(target)
    except cv2.error as exc:
        raise CameraLost(f"{name}: cv2.VideoCapture failed: {exc.err}") from None
    if not capture.isOpened():
        capture.release()
        raise CameraLost(f"{name}: cannot open " + {
            "device": f"device index {target} (no such device, or it is busy)",
            "stream": f"the stream (no answer within {open_timeout:g} s, or not a video stream OpenCV reads)",
            "file": "the file as video (not a format OpenCV's backends decode)"}[kind])
    if kind == "device":
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # fewer frames queued in the driver, where supported
    return capture


class _Latest:
    """A thread reading `capture` continuously (every `period` s if given); only the newest frame is kept."""

    def __init__(self, capture: cv2.VideoCapture, name: str, kind: str, period: float | None, stall: float):
        self._capture, self._name, self._kind, self._period = capture, name, kind, period
        self._stall = stall               # a stream's read() gives up after `stall` s
        self._cond = threading.Condition()
        self._frame: tuple[np.ndarray, float, int] | None = None
        self._returned = -1
        self._failure: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"grabber {name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        count, failure, t0 = 0, None, time.monotonic()
        try:
            while not self._stop.is_set():
                ok, image = self._capture.read()
                stamp = time.monotonic()
                if not ok:
                    failure = {"device": "the device stopped delivering", "file": "video ended",
                               "stream": f"the stream ended, or stalled for {self._stall:g} s,"}[self._kind]
                    failure += f" after {count} frames"
                    break
                with self._cond:
                    self._frame = (image, stamp, count)
                    self._cond.notify_all()
                count += 1
                if self._period is not None:
                    self._stop.wait(max(0.0, t0 + count * self._period - time.monotonic()))
        except cv2.error as exc:
            failure = f"read failed after {count} frames: {exc.err}"
        finally:
            self._capture.release()
            with self._cond:
                self._failure = self._failure or failure or "closed"
                self._cond.notify_all()

    def _fresh(self) -> bool:
        return self._frame is not None and self._frame[2] > self._returned

    def first_shape(self, timeout: float) -> tuple[int, ...]:
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None or self._failure is not None, timeout)
            if self._frame is not None:
                return self._frame[0].shape
            raise CameraLost(f"{self._name}: opened, but {self._failure or f'no frame within {timeout:g} s'}")

    def next(self, timeout: float) -> tuple[np.ndarray, float, int]:
        with self._cond:
            self._cond.wait_for(lambda: self._fresh() or self._failure is not None, timeout)
            if self._fresh():
                self._returned = self._frame[2]
                return self._frame
            if self._failure is not None:
                raise CameraLost(f"{self._name}: {self._failure}")
            raise CameraLost(f"{self._name}: no fresh frame within {timeout:g} s")

    def close(self) -> None:
        self._stop.set()
        with self._cond:                       # wake a waiting grab() now, not when read() returns
            self._failure = self._failure or "closed"
            self._cond.notify_all()
        self._thread.join(self._stall + 1.0)
        if self._thread.is_alive():
            logger.warning("%s: the grabber is still blocked in read(); it releases the capture when that returns",
                           self._name)


class _Playback:
    """Every frame of a video file in order, decoded on demand (realtime=False)."""

    def __init__(self, capture: cv2.VideoCapture, name: str):
        self._capture, self._name = capture, name
        self._lock = threading.Lock()
        self._pending: np.ndarray | None = None   # the first frame, read early for its size
        self._count = 0

    def _read(self) -> np.ndarray:
        try:
            ok, image = self._capture.read()
        except cv2.error as exc:
            raise CameraLost(f"{self._name}: read failed after {self._count} frames: {exc.err}") from None
        if not ok:
            raise CameraEnded(f"{self._name}: video ended after {self._count} frames")
        return image

    def first_shape(self, timeout: float) -> tuple[int, ...]:
        with self._lock:
            self._pending = self._read()
            return self._pending.shape

    def next(self, timeout: float) -> tuple[np.ndarray, float, int]:
        with self._lock:
            if self._capture is None:
                raise CameraLost(f"{self._name}: closed")
            image, self._pending = self._pending, None
            if image is None:
                image = self._read()
            self._count += 1
            return image, time.monotonic(), self._count - 1

    def close(self) -> None:
        with self._lock:
            if self._capture is not None:
                self._capture.release()
                self._capture = None
