"""A loopback MJPEG-over-HTTP server for tests: `with MJPEGServer(render, fps=30) as server: server.url`.

Protocol (what browsers and FFmpeg's `mpjpeg` demuxer read): the reply to any GET is
`200 OK` with `Content-Type: multipart/x-mixed-replace; boundary=frame`, then one part per
frame — `--frame\\r\\nContent-Type: image/jpeg\\r\\nContent-Length: N\\r\\n\\r\\n<N bytes of JPEG>\\r\\n`.

One producer thread calls `render() -> uint8 BGR (H, W, 3) or grey (H, W) image` at `fps`
(so `render` is never called concurrently, and runs whether or not a client is connected),
JPEG-encodes it and publishes it; every connected client is sent each published frame once
(a slow client skips frames, as a real camera server does).  `frames` counts the frames
published so far: the frame of counter k is the (k+1)-th `render()` result, and
`wait_for_frames(n)` waits for the n-th (a test paces itself on the stream, not on sleeps).

Bounded: the server stops itself `max_duration` seconds after `start()`; `stop()` (or leaving
the `with` block) ends every stream — clients see the connection close — and joins all threads.
Binds 127.0.0.1 on a free port (port 0).
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

logger = logging.getLogger(__name__)

BOUNDARY = "frame"


class MJPEGServer:
    """Serve `render()` as an MJPEG stream at `fps` on http://127.0.0.1:<port>/ for at most `max_duration` s."""

    def __init__(self, render: Callable[[], np.ndarray], fps: float = 30.0, *, max_duration: float = 30.0,
                 quality: int = 90):
        if not fps > 0 or not max_duration > 0:
            raise ValueError(f"MJPEGServer: fps and max_duration must be > 0, got {fps}, {max_duration}")
        self.render, self.fps, self.max_duration, self.quality = render, float(fps), float(max_duration), int(quality)
        self.frames = 0
        self._jpeg: bytes | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._httpd: ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []
        self.error: BaseException | None = None

    @property
    def url(self) -> str:
        if self._httpd is None:
            raise RuntimeError("MJPEGServer: not started")
        return f"http://127.0.0.1:{self._httpd.server_address[1]}/stream.mjpg"

    def start(self) -> MJPEGServer:
        server = self

        class Handler(BaseHTTPRequestHandler):
            timeout = 2.0  # a client that stops reading cannot block stop() for long

            def do_GET(self):
                self.send_response(200)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                sent = 0
                try:
                    while (part := server._next_jpeg(sent)) is not None:
                        sent, jpeg = part
                        self.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                         f"Content-Length: {len(jpeg)}\r\n\r\n".encode("ascii") + jpeg + b"\r\n")
                        self.wfile.flush()
                except OSError:     # the client went away
                    pass
                self.close_connection = True

            def log_message(self, fmt, *args):
                logger.debug("mjpeg %s: " + fmt, self.address_string(), *args)

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = False   # server_close() joins the client threads
        self._httpd.block_on_close = True
        self._threads = [threading.Thread(target=self._produce, name="mjpeg-produce", daemon=True),
                         threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                          name="mjpeg-serve", daemon=True)]
        for t in self._threads:
            t.start()
        logger.info("MJPEG server on %s at %.3g fps (stops after %.3g s)", self.url, self.fps, self.max_duration)
        return self

    def _produce(self) -> None:
        """Render, encode and publish a frame every 1/fps s until stopped or max_duration is up."""
        t0 = time.monotonic()
        try:
            while not self._stop.is_set():
                ok, jpeg = cv2.imencode(".jpg", self.render(), [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                if not ok:
                    raise ValueError("MJPEGServer: cv2.imencode refused the rendered image")
                with self._cond:
                    self._jpeg = jpeg.tobytes()
                    self.frames += 1
                    self._cond.notify_all()
                next_at = t0 + self.frames / self.fps
                if next_at - t0 >= self.max_duration:
                    break
                self._stop.wait(max(0.0, next_at - time.monotonic()))
        except BaseException as exc:  # reported to the test through .error; the stream then ends
            self.error = exc
            logger.exception("MJPEG server: render failed")
        finally:
            self._stop.set()
            with self._cond:
                self._cond.notify_all()

    def _next_jpeg(self, sent: int) -> tuple[int, bytes] | None:
        """(counter, JPEG) of the first frame published after counter `sent`; None once stopped."""
        with self._cond:
            self._cond.wait_for(lambda: self._stop.is_set() or self.frames > sent)
            if self._stop.is_set():
                return None
            return self.frames, self._jpeg

    def wait_for_frames(self, count: int, timeout: float = 60.0) -> bool:
        """Wait until `count` frames have been published (True), the server stopped or `timeout` s passed."""
        with self._cond:
            return self._cond.wait_for(lambda: self.frames >= count or self._stop.is_set(), timeout) \
                and self.frames >= count

    def stop(self) -> None:
        """End every stream and join the threads (idempotent)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
        for t in self._threads:
            t.join()
        self._threads = []

    def __enter__(self) -> MJPEGServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
