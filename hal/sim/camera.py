"""The pybullet eye-in-hand camera as a `rigmodel.camera.Camera` (source "sim" of `hal.open_camera`).

Each `grab()` renders the scene now, so the frame is always the latest.  With `joints`
(a callable returning the arm's angles, e.g. a CAN chain's `joint_positions`) the
scene's arm is first set to those angles: the simulated camera then sees what a camera
on that arm would — hardware in the loop, across processes and buses.
"""
from __future__ import annotations

import time
from collections.abc import Callable

import cv2
import numpy as np

from hal.sim.scene import SimScene
from rigmodel.camera import Frame


class SimCamera:
    """Renders `scene` (RGB) and returns BGR frames, or grey ones with `grey=True`."""

    def __init__(self, scene: SimScene, *, joints: Callable[[], np.ndarray] | None = None, grey: bool = False,
                 owns_scene: bool = False):
        self.scene, self.joints, self.grey = scene, joints, bool(grey)
        self.intrinsics = scene.intrinsics
        self._owns_scene = owns_scene
        self._index = 0

    def grab(self) -> Frame:
        if self.joints is not None:
            self.scene.set_configuration(self.joints())
        rgb = self.scene.render()
        stamp = time.monotonic()
        image = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY if self.grey else cv2.COLOR_RGB2BGR)
        self._index += 1
        return Frame(image, stamp, self._index - 1)

    def close(self) -> None:
        if self._owns_scene:
            self.scene.close()


def open_sim_camera(*, robot=None, scene: SimScene | None = None, grey: bool = False, **scene_kwargs) -> SimCamera:
    """The sim camera: of `robot`'s own scene if it is the simulator; else of `scene` (or a new
    `SimScene(**scene_kwargs)`), rendered at `robot.joint_positions()` when a robot is given."""
    own = getattr(robot, "scene", None)
    if isinstance(own, SimScene):
        if scene is not None or scene_kwargs:
            raise ValueError("sim camera: the simulator robot brings its own scene; give no scene options")
        return SimCamera(own, grey=grey)
    owns = scene is None
    scene = scene or SimScene(**scene_kwargs)
    return SimCamera(scene, joints=None if robot is None else robot.joint_positions, grey=grey, owns_scene=owns)
