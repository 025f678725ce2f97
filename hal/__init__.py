"""Hardware abstraction layer: one `Robot` interface, backends chosen by name."""
from hal.base import BACKENDS, JointState, Robot, open_robot
from hal.errors import (CommunicationTimeout, LimitViolation, ModuleError, ProtocolError, RobotError,
                        UnknownBackend)

__all__ = ["BACKENDS", "JointState", "Robot", "open_robot", "CommunicationTimeout", "LimitViolation",
           "ModuleError", "ProtocolError", "RobotError", "UnknownBackend"]
