"""Hardware abstraction layer: one `Robot` interface and one `Camera` interface, backends by name.

`hal` imports nothing from `vservo`; the types it shares with the algorithms (joint
limits, intrinsics, `Camera`, `Frame`) live in `rigmodel`.
"""
from hal.base import BACKENDS, ENTRY_POINT_GROUP, JointState, Robot, backend_names, open_robot
from hal.cameras import CAMERA_ENTRY_POINT_GROUP, CAMERAS, camera_names, open_camera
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
from rigmodel.camera import Camera, Frame

__all__ = ["BACKENDS", "CAMERAS", "CAMERA_ENTRY_POINT_GROUP", "ENTRY_POINT_GROUP", "BusError", "Camera",
           "CameraLost", "CommunicationTimeout", "Frame", "JointState", "LimitViolation", "ModuleError",
           "ProtocolError", "Robot", "RobotClosed", "RobotError", "RobotHalted", "UnknownBackend", "backend_names",
           "camera_names", "open_camera", "open_robot"]
