"""Hardware abstraction layer: one `Robot` interface and one `Camera` interface, backends by name.

`hal` imports nothing from `vservo`; the types it shares with the algorithms (joint
limits, intrinsics, `Camera`, `Frame`) live in `rigmodel`.  The names below are loaded on
first use (PEP 562), so that `from hal import backend_names` — a command's `--help` — loads
neither numpy nor any backend.
"""
from __future__ import annotations

from hal._lazy import lazy_names
from hal.errors import (
    BusError,
    CameraLost,
    CommunicationTimeout,
    LimitViolation,
    ModuleError,
    ProtocolError,
    RobotClosed,
    RobotError,
    RobotHalted,
    UnknownBackend,
)
from hal.registry import BACKENDS, ENTRY_POINT_GROUP, backend_names, open_robot

#: Public name → the module that defines it, imported when the name is first asked for.
_LAZY = {"JointState": "hal.base", "Robot": "hal.base", "CAMERAS": "hal.cameras",
         "CAMERA_ENTRY_POINT_GROUP": "hal.cameras", "camera_names": "hal.cameras", "open_camera": "hal.cameras",
         "Camera": "rigmodel.camera", "Frame": "rigmodel.camera"}

__all__ = ["BACKENDS", "CAMERAS", "CAMERA_ENTRY_POINT_GROUP", "ENTRY_POINT_GROUP", "BusError", "Camera",
           "CameraLost", "CommunicationTimeout", "Frame", "JointState", "LimitViolation", "ModuleError",
           "ProtocolError", "Robot", "RobotClosed", "RobotError", "RobotHalted", "UnknownBackend", "backend_names",
           "camera_names", "open_camera", "open_robot"]
__getattr__, __dir__ = lazy_names(__name__, _LAZY)
