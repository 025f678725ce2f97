"""OpenCVCamera over a loopback MJPEG stream and over video files: newest frame, order, loss, errors."""
import functools
import logging
import socket
import threading
import time

import cv2
import numpy as np
import pytest
from mjpeg_server import MJPEGServer

import hal
from hal.errors import CameraLost
from hal.opencv_camera import OpenCVCamera, open_opencv_camera
from rigmodel.calibration_files import intrinsics_arg
from rigmodel.camera import CameraIntrinsics

W, H, BLOCK = 256, 48, 16   # 16 bit blocks of 16×16 px: aligned to JPEG's blocks, so they survive compression


def counter_image(k: int) -> np.ndarray:
    """A BGR image whose top row of blocks spells k in binary (white = 1), least significant bit first."""
    image = np.full((H, W, 3), 128, np.uint8)
    for bit in range(W // BLOCK):
        image[:BLOCK, bit * BLOCK:(bit + 1) * BLOCK] = 255 if k >> bit & 1 else 0
    return image


def read_counter(image: np.ndarray) -> int:
    grey = image if image.ndim == 2 else image.mean(axis=2)
    means = grey[:BLOCK].reshape(BLOCK, W // BLOCK, BLOCK).mean(axis=(0, 2))
    return int(sum(1 << bit for bit, m in enumerate(means) if m > 128))


class Counter:
    """render() for the server: frame k shows k."""

    def __init__(self, stall_after: int | None = None):
        self.count, self.stall_after, self.release = 0, stall_after, threading.Event()

    def __call__(self) -> np.ndarray:
        if self.stall_after is not None and self.count >= self.stall_after:
            self.release.wait()
        self.count += 1
        return counter_image(self.count - 1)


def write_video(path, n: int, fps: float) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for k in range(n):
        writer.write(counter_image(k))
    writer.release()


def test_counter_encoding_survives_jpeg():
    for k in (0, 1, 37, 1000, 65535):
        ok, jpeg = cv2.imencode(".jpg", counter_image(k), [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert read_counter(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)) == k


def test_stream_grab_returns_the_newest_frame_not_a_queued_one():
    """Server at 100 fps, consumer after every 5 frames published: a plain read() per grab would fall
    ~5 frames further behind on every grab; the grabber keeps the lag to the frames in flight.  The
    consumer paces itself on the server's frames, and the timeout is generous: a loaded host may
    keep the server from its next frame for a second."""
    render = Counter()
    with MJPEGServer(render, fps=100, max_duration=60) as server, OpenCVCamera(server.url, timeout=10.0) as cam:
        assert cam.intrinsics.width == W and cam.intrinsics.height == H
        counters, lags, frames = [], [], []
        for _ in range(12):
            frame = cam.grab()
            newest = server.frames - 1              # the newest frame the server has published
            counters.append(read_counter(frame.image))
            lags.append(newest - counters[-1])
            frames.append(frame)
            assert server.wait_for_frames(newest + 1 + 5), "the server stopped"
    assert frame.image.shape == (H, W, 3) and frame.image.dtype == np.uint8
    assert all(b > a for a, b in zip(counters, counters[1:])), counters
    assert max(lags) <= 5, lags    # measured ≤ 3, also under load; a plain read() per grab: +4 per grab
    assert all(b.timestamp > a.timestamp for a, b in zip(frames, frames[1:]))
    assert all(b.index > a.index for a, b in zip(frames, frames[1:]))
    assert all(f.timestamp <= time.monotonic() for f in frames)


def test_stopped_server_is_camera_lost_naming_the_url():
    with MJPEGServer(Counter(), fps=50, max_duration=20) as server, OpenCVCamera(server.url, timeout=0.5) as cam:
        cam.grab()
        server.stop()
        with pytest.raises(CameraLost, match=f"camera {server.url}: .*(ended|no fresh frame)"):
            for _ in range(50):          # at most the frame that was in flight, then the loss
                cam.grab()


def test_stalled_stream_is_camera_lost_after_the_timeout():
    """Frames 0…19 read with a generous timeout (a loaded host may delay one by a second), then the
    server stalls: the grab that waits `timeout` (now 0.3 s) for a fresh frame is CameraLost."""
    render = Counter(stall_after=20)
    with MJPEGServer(render, fps=50, max_duration=60) as server:
        try:
            with OpenCVCamera(server.url, timeout=10.0) as cam:
                while read_counter(cam.grab().image) < 19:   # frames 0…19, then the server stalls
                    pass
                cam.timeout = 0.3
                with pytest.raises(CameraLost, match=r"no fresh frame within 0\.3 s"):
                    cam.grab()
                render.release.set()  # the grabber's read returns: close() joins it at once
        finally:
            render.release.set()


def test_close_wakes_a_waiting_grab_and_joins_the_grabber():
    """close() from another thread ends a grab() waiting on a stalled stream at once (not after its
    10 s timeout); the grabber, blocked in read() until the stream resumes, is then joined."""
    render = Counter(stall_after=20)   # FFmpeg reads a few frames while opening
    with MJPEGServer(render, fps=50, max_duration=20) as server:
        try:
            cam = OpenCVCamera(server.url, timeout=10.0)
            while read_counter(cam.grab().image) < 19:
                pass
            closer = threading.Timer(0.2, cam.close)
            closer.start()
            with pytest.raises(CameraLost, match="closed"):
                cam.grab()
        finally:
            render.release.set()
        closer.join()
        assert not any(t.name == f"grabber {cam.name}" for t in threading.enumerate())
        cam.close()                                         # idempotent
        with pytest.raises(CameraLost, match="closed"):
            cam.grab()


def test_video_file_plays_every_frame_in_order_then_ends(tmp_path):
    path = tmp_path / "count.avi"
    write_video(path, 30, 25.0)
    with hal.open_camera(str(path)) as cam:            # the registry's OpenCV path; files default to playback
        assert isinstance(cam, OpenCVCamera) and not cam.realtime
        frames = [cam.grab() for _ in range(30)]
        with pytest.raises(CameraLost, match=r"count\.avi: video ended after 30 frames"):
            cam.grab()
    assert [read_counter(f.image) for f in frames] == list(range(30))
    assert [f.index for f in frames] == list(range(30))
    assert all(b.timestamp > a.timestamp for a, b in zip(frames, frames[1:]))


def test_realtime_video_file_drops_frames_for_a_slow_consumer(tmp_path):
    path = tmp_path / "fast.avi"
    write_video(path, 60, 200.0)
    counters = []
    with OpenCVCamera(path, realtime=True) as cam:
        with pytest.raises(CameraLost, match="video ended after 60 frames"):
            while True:
                frame = cam.grab()
                counters.append(read_counter(frame.image))
                assert frame.index == counters[-1]          # index counts the frames read from the file
                time.sleep(0.03)
    assert all(b > a for a, b in zip(counters, counters[1:])) and len(counters) < 30, counters


def test_intrinsics_given_checked_guessed_or_from_a_function(tmp_path, caplog):
    path = tmp_path / "v.avi"
    write_video(path, 3, 25.0)
    with pytest.raises(ValueError, match="intrinsics are for 640×480 images, but the camera gives 256×48"):
        OpenCVCamera(path, CameraIntrinsics.from_fov(640, 480, 60.0))
    with caplog.at_level(logging.WARNING):
        with OpenCVCamera(path) as cam:
            assert cam.intrinsics == CameraIntrinsics.from_fov(W, H, 60.0)
    assert "60° horizontal field of view" in caplog.text
    with open_opencv_camera(path, functools.partial(intrinsics_arg, "200,210,127,23")) as cam:
        assert cam.intrinsics == CameraIntrinsics(200.0, 210.0, 127.0, 23.0, W, H)
    given = CameraIntrinsics(150.0, 150.0, 127.5, 23.5, W, H)
    with OpenCVCamera(str(path), given) as cam:
        assert cam.intrinsics is given and cam.grab().image.shape == (H, W, 3)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("make, match", [
    (lambda tmp: tmp / "missing.avi", "missing.avi: no such video file"),
    (lambda tmp: (tmp / "text.avi").write_text("not a video") and tmp / "text.avi", "cannot open the file as video"),
    (lambda tmp: f"http://127.0.0.1:{_closed_port()}/stream.mjpg", "cannot open the stream"),
    (lambda tmp: "99", "camera 99: cannot open device index 99"),
])
def test_bad_source_is_camera_lost_with_a_clear_message(tmp_path, make, match):
    with pytest.raises(CameraLost, match=match):
        OpenCVCamera(make(tmp_path), timeout=0.5, open_timeout=1.0)


def test_bad_options_are_value_errors(tmp_path):
    with pytest.raises(ValueError, match="realtime=False .* for video files"):
        OpenCVCamera("http://127.0.0.1:1/x", realtime=False)
    with pytest.raises(ValueError, match="timeout must be a positive number"):
        OpenCVCamera(tmp_path / "x.avi", timeout=0)
    with pytest.raises(ValueError, match="expected a device index"):
        OpenCVCamera(True)
