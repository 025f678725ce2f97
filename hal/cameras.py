"""Camera sources by name, as robots are (`hal.base`): `open_camera(source, …)`.

`source` is a registered name — "sim" (the pybullet eye-in-hand camera) or one added
through the entry-point group `vservo.cameras` — or anything OpenCV's `VideoCapture`
opens: a device index ("0"), a video file, or a stream URL (MJPEG over HTTP, RTSP).
Every source returns `rigmodel.camera.Frame`s, the latest one on each `grab()`.

`open_camera("sim", robot=arm)`: with the simulator robot, its own scene rendered at each grab;
with any other robot (a CAN chain), a scene of its own (`SimScene` keywords, e.g. `intrinsics=`)
rendered at the chain's joint angles in a process of its own — hardware in the loop, delivered
as a live camera delivers frames (`hal.sim.camera`).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from hal.registry import _load, _registry

if TYPE_CHECKING:
    from rigmodel.camera import Camera

#: Built-in named sources: name → "module:factory".
CAMERAS: dict[str, str] = {
    "sim": "hal.sim.camera:open_sim_camera",
    "opencv": "hal.opencv_camera:open_opencv_camera",
}
CAMERA_ENTRY_POINT_GROUP = "vservo.cameras"


def camera_names() -> list[str]:
    return sorted(_registry(CAMERAS, CAMERA_ENTRY_POINT_GROUP))


def open_camera(source: str, **kwargs) -> Camera:
    """A named source with its options, or an OpenCV source (index, file or URL) with `opencv`'s options."""
    registry = _registry(CAMERAS, CAMERA_ENTRY_POINT_GROUP)
    if source in registry:
        return _load(registry, source, "camera")(**kwargs)
    return _load(registry, "opencv", "camera")(source=source, **kwargs)
