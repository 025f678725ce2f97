"""The pybullet eye-in-hand camera as a `rigmodel.camera.Camera` (source "sim" of `hal.open_camera`).

Two ways of delivering frames, chosen by what the scene's arm follows:

- **Synchronous** (`joints` None: the simulator's own scene, whose time the loop steps, e.g. the
  plain simulator trials and `SimRobot`): each `grab()` renders the scene now, in the caller's
  thread, so the frame is of the arm as it is and a run is the same however slow the render.
- **Hardware in the loop** (`joints` given, a callable returning the arm's angles, e.g. a CAN
  chain's `joint_positions`): the simulated camera sees what a camera on that arm would, across
  processes and buses, and delivers frames as the live camera does (`hal.opencv_camera`,
  realtime): rendered beside the loop, which takes the newest frame not returned before.  The
  render runs in a process of its own, fed by a thread of the camera: pybullet holds the
  interpreter lock through the whole of `getCameraImage` (measured: a thread beside a 1.2 s
  render of this process got almost no time), so a render in a thread, or in the loop, stops
  every thread of the process — the chain's watchdog refresh, its bus reader, a CiA 402 SYNC
  producer.  Here a render only occupies another process; the loop's thread waits for its frame
  without the lock, as it would on a camera.

Hardware in the loop, one `grab()`:

    q = joints()                          read in the caller's thread (the chain's own)
    the scene here is set to q            (checked; the third-person view follows the arm)
    ask for a render of (q, target pose, board pose)    the newest request replaces an unstarted one
    fresh_wait None (default):  wait ≤ timeout for a frame not returned before (a live camera)
    fresh_wait = W:             wait ≤ W for the frame of this q, then take the newest frame even if
                                returned before: the loop keeps its period whatever a render takes
    the scene's effects (lighting, blur, noise) applied to a frame the first time it is returned

Frames count the requests (`Frame.index`): a gap is a request whose render was overtaken, and in
the `fresh_wait` mode a repeated frame keeps its index (so a loop can tell it is not new);
`Frame.timestamp` is when its q was read (the exposure).  The first `grab()`, and the first after
`discard_frames()` (a trial's new start), waits up to `timeout` for a frame rendered from the q
it reads: a frame of where the arm was must not start a run.  `CameraLost` when no fresh frame
comes within `timeout` (default 10 s: a render on a loaded host took up to 1.3 s), when in the
`fresh_wait` mode the newest frame is older than `timeout`, or when the render process fails.
Scene changes other than the arm's angles (the target's pose in a scenario's dropout) are seen
from the next frame requested.
"""
from __future__ import annotations

import logging
import math
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from hal.errors import CameraLost
from hal.sim.scene import SimScene
from rigmodel.camera import Frame

logger = logging.getLogger(__name__)

#: Hardware in the loop: how long a grab waits for a fresh frame before the camera counts as lost.
TIMEOUT = 10.0
#: How long the render process may take to start (spawn, imports, the scene rebuilt).
START_TIMEOUT = 120.0


class SimCamera:
    """Renders `scene` (RGB) and returns BGR frames, or grey ones with `grey=True`; synchronous or
    hardware in the loop by `joints` (module doc).  `timeout` and `fresh_wait` (s, or None) are
    the hardware-in-the-loop bounds."""

    def __init__(self, scene: SimScene, *, joints: Callable[[], np.ndarray] | None = None, grey: bool = False,
                 owns_scene: bool = False, timeout: float = TIMEOUT, fresh_wait: float | None = None):
        for name, value in (("timeout", timeout), ("fresh_wait", fresh_wait)):
            if value is None and name == "fresh_wait":
                continue
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"sim camera: {name} must be a positive number of seconds, got {value!r}")
        self.scene, self.grey = scene, bool(grey)
        self.intrinsics = scene.intrinsics
        self.timeout, self.fresh_wait = float(timeout), None if fresh_wait is None else float(fresh_wait)
        self._owns_scene = owns_scene
        self._index = 0
        self._feed: _RenderFeed | None = None
        self._joints = None
        self.joints = joints

    @property
    def joints(self) -> Callable[[], np.ndarray] | None:
        """The arm's angles the scene follows (hardware in the loop), or None (synchronous)."""
        return self._joints

    @joints.setter
    def joints(self, joints: Callable[[], np.ndarray] | None) -> None:
        if joints is not None and not callable(joints):
            raise TypeError(f"sim camera: joints must be a callable returning the arm's angles, got {joints!r}")
        self._joints = joints
        if joints is not None and self._feed is None:  # started once; kept while joints is set aside
            self._feed = _RenderFeed(self.scene, self.timeout, self.fresh_wait)

    def grab(self) -> Frame:
        if self._joints is None:
            image = self.scene.render()
            stamp, index = time.monotonic(), self._index
            self._index += 1
        else:
            q = np.asarray(self._joints(), dtype=float)
            self.scene.set_configuration(q)
            image, stamp, index = self._feed.frame(q, self.scene)
        return Frame(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY if self.grey else cv2.COLOR_RGB2BGR), stamp, index)

    def discard_frames(self) -> None:
        """Hardware in the loop: the next `grab()` waits for the frame of the q it reads (module doc)."""
        if self._feed is not None:
            self._feed.discard()

    @property
    def worker_pid(self) -> int | None:
        """The render process's id (hardware in the loop), else None."""
        return None if self._feed is None else self._feed.worker.pid

    def close(self) -> None:
        """Stop the render process (if any); close the scene if this camera made it.  Idempotent."""
        if self._feed is not None:
            self._feed.close()
        if self._owns_scene:
            self.scene.close()


def open_sim_camera(*, robot=None, scene: SimScene | None = None, grey: bool = False, timeout: float = TIMEOUT,
                    **scene_kwargs) -> SimCamera:
    """The sim camera: of `robot`'s own scene if it is the simulator (synchronous); else of `scene`
    (or a new `SimScene(**scene_kwargs)`), hardware in the loop at `robot.joint_positions()` when a
    robot is given (module doc)."""
    own = getattr(robot, "scene", None)
    if isinstance(own, SimScene):
        if scene is not None or scene_kwargs:
            raise ValueError("sim camera: the simulator robot brings its own scene; give no scene options")
        return SimCamera(own, grey=grey)
    owns = scene is None
    scene = scene or SimScene(**scene_kwargs)
    try:
        return SimCamera(scene, joints=None if robot is None else robot.joint_positions, grey=grey,
                         owns_scene=owns, timeout=timeout)
    except BaseException:
        if owns:
            scene.close()
        raise


@dataclass
class _Request:
    index: int
    stamp: float
    q: np.ndarray
    target_pose: np.ndarray
    board_pose: np.ndarray | None


class _RenderFeed:
    """The hardware-in-the-loop delivery (module doc): a thread handing the newest request to the
    render process (`_RenderWorker`) and keeping the newest frame."""

    def __init__(self, scene: SimScene, timeout: float, fresh_wait: float | None):
        self.timeout, self.fresh_wait = timeout, fresh_wait
        self.worker = _RenderWorker(scene)
        self._cond = threading.Condition()
        self._request: _Request | None = None     # asked for, not yet started
        self._latest: _Request | None = None      # the request of the newest frame
        self._raw: np.ndarray | None = None        # its render, effects not applied
        self._image: np.ndarray | None = None      # as returned, once it has been
        self._returned = -1                        # index of the frame returned last
        self._wait_from = 0                        # a frame of at least this index must be waited for
        self._count = 0
        self._failure: str | None = None
        self._closed = False
        self._repeats = 0
        self._thread = threading.Thread(target=self._run, name="sim camera render feed", daemon=True)
        self._thread.start()
        scene.on_close(self.close)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._request is not None or self._closed)
                if self._closed:
                    return
                request, self._request = self._request, None
            try:
                raw = self.worker.render(request.q, request.target_pose, request.board_pose)
            except Exception as exc:  # the process died or refused: every grab from now on says so
                with self._cond:
                    why = str(exc) if isinstance(exc, CameraLost) else f"{type(exc).__name__}: {exc}"
                    self._failure = f"the render process failed: {why}"
                    self._cond.notify_all()
                return
            with self._cond:
                self._latest, self._raw, self._image = request, raw, None
                self._cond.notify_all()

    def frame(self, q: np.ndarray, scene: SimScene) -> tuple[np.ndarray, float, int]:
        """(RGB image, timestamp, index) for a grab at joint angles q (module doc)."""
        with self._cond:
            if self._failure is None and self._closed:
                self._failure = "closed"
            if self._failure is not None:
                raise CameraLost(f"sim camera: {self._failure}")
            board = scene.board_pose() if scene.board_id is not None else None
            index = self._count
            self._count += 1
            self._request = _Request(index, time.monotonic(), q.copy(), scene.target_pose(), board)
            self._cond.notify_all()
            must = self._latest is None or self._returned < self._wait_from  # a frame of this q, up to timeout
            if must or self.fresh_wait is None:
                floor, wait = (self._wait_from if must else self._returned + 1), self.timeout
            else:
                floor, wait = index, self.fresh_wait
            self._cond.wait_for(lambda: self._failure is not None or
                                self._latest is not None and self._latest.index >= floor, wait)
            if self._failure is not None:
                raise CameraLost(f"sim camera: {self._failure}")
            latest = self._latest
            if latest is None or latest.index < floor and (must or self.fresh_wait is None):
                raise CameraLost(f"sim camera: no fresh frame within {self.timeout:g} s (the render is stalled)")
            age = time.monotonic() - latest.stamp
            if age > self.timeout:
                raise CameraLost(f"sim camera: the newest frame is {age:.2f} s old, more than the {self.timeout:g} s "
                                 "timeout (renders are slower than that)")
            if self._image is None:
                self._image = scene.apply_effects(self._raw)
            if latest.index == self._returned:
                self._repeats += 1
                if self._repeats == 1:
                    logger.warning("sim camera: a render took longer than fresh_wait (%g s): frame %d returned "
                                   "again (repeated frames keep their index)", self.fresh_wait, latest.index)
            self._returned = latest.index
            return self._image, latest.stamp, latest.index

    def discard(self) -> None:
        with self._cond:
            self._wait_from = self._count

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self.worker.close()
        self._thread.join(5.0)


class _RenderWorker:
    """The scene rebuilt (`SimScene.look_kwargs`) in a process of its own (`hal.sim.render_process`,
    a fresh interpreter: no fork of this threaded process, no re-import of its main script),
    rendering on request: `render(q, target_pose, board_pose)` → `render_optics()` there."""

    def __init__(self, scene: SimScene):
        from hal.sim.render_process import start
        self._process, self._conn = start(scene.look_kwargs())
        self.pid = self._process.pid
        self._lock = threading.Lock()
        try:
            if not self._conn.poll(START_TIMEOUT):
                raise CameraLost(f"sim camera: the render process did not start within {START_TIMEOUT:g} s")
            kind, value = self._conn.recv()
        except (EOFError, OSError):
            kind, value = "error", f"it exited with status {self._process.wait(5.0)}"
        except BaseException:
            self.close()
            raise
        if kind != "ready":
            self.close()
            raise CameraLost(f"sim camera: the render process did not start: {value}")

    @property
    def alive(self) -> bool:
        return self._process.poll() is None

    def render(self, q: np.ndarray, target_pose: np.ndarray, board_pose: np.ndarray | None) -> np.ndarray:
        with self._lock:
            try:
                self._conn.send((q, target_pose, board_pose))
                kind, value = self._conn.recv()  # waits without the interpreter lock
            except (EOFError, OSError):
                raise CameraLost(f"the render process ended (status {self._process.poll()})") from None
        if kind != "frame":
            raise CameraLost(value)
        return value

    def kill(self) -> None:
        """End the process at once (as a crash would)."""
        self._process.kill()
        self._process.wait()

    def close(self) -> None:
        """Ask the process to end, then end it if it does not (idempotent)."""
        if self.alive:
            try:
                self._conn.send(None)
            except OSError:
                pass
            try:
                self._process.wait(5.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        self._conn.close()
